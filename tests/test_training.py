"""Trainer tests: short runs that must learn, pretraining, resume, Hydra composition, bad input."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from quadtorch.config import load_config, make_env, make_task
from quadtorch.tasks.runner import TaskEnv
from quadtorch.errors import ConfigError
from quadtorch.training import Run, validate_config

ROOT = Path(__file__).resolve().parent.parent

# small, eager, fast: every test here runs in seconds on 2 cores
# (5 ms integration steps keep the eager full model cheap; the delay 0.03 s stays a multiple of it)
FAST = ["compile=false", "progress=false", "eval.video=false", "eval.num_envs=32", "policy.hidden=[64,64]", "threads=2",
        "task.sim_dt=0.005", "eval.long_seconds=3.0"]


def _cfg(*overrides: str):
    return load_config(FAST + list(overrides))


def _curve(out: Path) -> list[dict]:
    with open(out / "curve.csv") as f:
        return list(csv.DictReader(f))


def test_bptt_short_run_learns_and_writes_outputs(tmp_path):
    # the default distribution and no boundary cost: 32 envs of the default's throw mix are too noisy for 20 iterations
    cfg = _cfg("num_envs=32", "iterations=20", "eval.every=10", "algo.lr=1e-2", "policy.hidden=[256,256]",
               "task.init=default", "algo.boundary.weight=0", "eval.video=true")
    summary = Run(cfg, tmp_path).train()
    curve = _curve(tmp_path)
    assert [int(r["iteration"]) for r in curve] == [0, 10, 20]
    returns = [float(r["eval_return"]) for r in curve]
    # the evaluation set is fixed and deterministic: any rise is learning, not noise (here, with the
    # default lagged surrogate: +0.49 and +0.75; simple +0.58 and +1.15; full +0.58 and +1.0)
    assert returns[1] > returns[0] + 0.3 and returns[2] > returns[0] + 0.6, f"BPTT did not learn: {returns}"
    assert summary["final_eval_return"] == pytest.approx(returns[-1])
    assert summary["env_steps"] == 20 * 32 * 150
    assert summary["loop"] == "step"            # algo.loop=auto as it ran (eager: one call per step)
    for key in ("final_eval_return", "success_rate", "crash_rate", "env_steps", "wall_time_s", "algo", "obs",
                "video_time_s", "export_time_s"):
        assert key in summary
    # every phase timed, none twice: the phases sum to at most the process's time since Run()
    phases = [summary[f"{k}_time_s"] for k in ("setup", "compile", "bptt", "eval", "figure", "video", "export",
                                               "checkpoint")]
    assert all(t > 0 for t in phases) and sum(phases) <= summary["total_time_s"], summary
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["algo"] == "bptt" and on_disk["obs"] == "state"
    for name in ("trajectories.png", "trajectories_10s.png", "trajectories_10s.mp4", "checkpoint.pt", "policy.pt",
                 "policy.pt2", "policy.onnx", "policy.h"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    # TensorBoard holds the video too: an animated gif of the 10 s evaluation
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0}).Reload()
    (video,) = events.Images("eval/video_10s")
    assert video.encoded_image_string[:6] in (b"GIF89a", b"GIF87a") and video.step == summary["env_steps"]
    # the exported controller flies from raw observations with its scaling inside
    exported = torch.jit.load(str(tmp_path / "policy.pt"))
    task = make_env(cfg, num_envs=4, grad="none")
    raw = task.raw_observation(task.state)
    with torch.no_grad():
        u_exp = exported(raw)
    assert u_exp.shape == (4, 4)
    assert torch.all(u_exp <= task.action_high + 1e-6) and torch.all(u_exp >= task.action_low - 1e-6)


def test_exported_policy_matches_trained_policy(tmp_path):
    cfg = _cfg("num_envs=8", "iterations=2", "eval.every=2")
    run = Run(cfg, tmp_path)
    run.train()
    exported = torch.jit.load(str(tmp_path / "policy.pt"))
    task = TaskEnv(run.task)
    with torch.no_grad():
        expected = task.clip_action(run.policy(task.observe(task.state)))
        got = exported(task.raw_observation(task.state))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_resume_equals_uninterrupted_run(tmp_path):
    common = ["num_envs=8", "eval.every=2", "checkpoint_every=2", "algo.lr_decay_iterations=4", "seed=3"]
    full = Run(_cfg(*common, "iterations=4"), tmp_path / "full")
    s_full = full.train()
    Run(_cfg(*common, "iterations=2"), tmp_path / "part").train()
    ckpt = tmp_path / "part" / "checkpoint.pt"
    resumed = Run(_cfg(*common, "iterations=4", f"resume={ckpt}"), tmp_path / "resumed")
    s_res = resumed.train()
    for a, b in zip(full.policy.parameters(), resumed.policy.parameters()):
        assert torch.equal(a, b)
    assert s_res["final_eval_return"] == s_full["final_eval_return"]
    assert s_res["env_steps"] == s_full["env_steps"]
    assert [r["eval_return"] for r in _curve(tmp_path / "full")] == [r["eval_return"] for r in _curve(tmp_path / "resumed")]


def test_same_seed_same_run(tmp_path):
    a = Run(_cfg("num_envs=8", "iterations=2", "eval.every=2", "export=false"), tmp_path / "a").train()
    b = Run(_cfg("num_envs=8", "iterations=2", "eval.every=2", "export=false"), tmp_path / "b").train()
    assert a["final_eval_return"] == b["final_eval_return"]


def test_pretraining_lowers_regression_loss_and_transfers_trunk(tmp_path):
    from quadtorch.algorithms.pretrain import pretrain_policy

    cfg = _cfg("obs=features", "scale=paper", "num_envs=100", "pretrain.envs=16", "pretrain.steps=40", "pretrain.epochs=15",
               "pretrain.batch_size=128", "policy.hidden=[128,128]")
    task = make_task(cfg, num_envs=16, grad="none")
    run = Run(cfg, tmp_path)
    policy = run.policy
    head_before = policy.head.weight.clone()
    trunk_before = [p.clone() for p in policy.trunk.parameters()]
    res = pretrain_policy(policy, task, cfg.pretrain, generator=torch.Generator().manual_seed(0))
    assert res.dataset_size == 16 * 40
    assert res.final_loss < 0.5 * res.initial_loss, (res.initial_loss, res.final_loss)
    assert res.losses[-1] < res.losses[0]
    assert any(not torch.equal(a, b) for a, b in zip(trunk_before, policy.trunk.parameters()))
    # fresh output layer: hover bias, small weights
    torch.testing.assert_close(policy.head.bias.detach(), task.u_hover)
    assert policy.head.weight.abs().max() < 0.01
    assert not torch.equal(head_before, policy.head.weight)


def test_features_run_pretrains_then_trains(tmp_path):
    cfg = _cfg("obs=features", "scale=paper", "num_envs=8", "iterations=2", "eval.every=2", "pretrain.envs=8",
               "pretrain.steps=20", "pretrain.epochs=2", "pretrain.batch_size=64")
    s = Run(cfg, tmp_path).train()
    assert s["obs"] == "features" and s["pretrain_dataset"] == 160
    assert s["pretrain_final_loss"] < s["pretrain_initial_loss"]


@pytest.mark.parametrize("algo", ["bptt", "ppo"])
@pytest.mark.parametrize("obs", ["state", "features"])
@pytest.mark.parametrize("quad", ["example", "heavy"])
def test_every_config_combination_composes(algo, obs, quad):
    cfg = load_config([f"algo={algo}", f"obs={obs}", f"quadrotor={quad}", "compile=false"])
    validate_config(cfg)
    assert cfg.algo.name == algo and cfg.obs.type == obs
    task = make_env(cfg, num_envs=2, grad="none")
    assert task.obs_dim == (27 if obs == "state" else 82)
    task.step(task.u_hover.expand(2, 4).contiguous())


def test_obs_specific_defaults():
    assert list(load_config(["obs=features", "scale=paper"]).policy.hidden) == [1024, 1024]
    assert load_config(["obs=features", "scale=paper"]).pretrain.enabled
    assert load_config(["obs=features", "scale=paper"]).algo.lr == pytest.approx(1e-3)
    assert load_config(["obs=features"]).teacher.enabled
    assert not load_config([]).pretrain.enabled and "teacher" not in load_config([])


@pytest.mark.parametrize("override,key", [
    ("num_envs=0", "num_envs"), ("iterations=-3", "iterations"), ("device=tpu", "device"),
    ("dtype=float16", "dtype"), ("policy.hidden=[]", "policy.hidden"), ("algo.grad=none", "algo.grad"),
    ("algo.lr=-1.0", "algo.lr"), ("task.delay=0.0305", "task.delay"), ("quadrotor.mass=-1", "quadrotor.mass"),
    ("algo.lr_schedule=linear", "algo.lr_schedule"), ("algo.loop=blocks", "algo.loop"), ("resume=/nonexistent/ckpt.pt", "resume"),
    ("algo.chunk=0", "algo.chunk"), ("algo.chunk=7", "algo.chunk"), ("algo.chunk=2.5", "algo.chunk"),
    ("algo.loop=block algo.chunk=10", "algo.chunk"),
    ("compile=no", "compile"), ("task.randomize=off", "task.randomize"), ("progress=nope", "progress"),
    ("eval.throw=1", "eval.throw"),
    ("obs=features teacher.warm_start.enabled=yes", "teacher.warm_start.enabled"),
    ("obs=features teacher.warm_start.iterations=0", "teacher.warm_start.iterations"),
    ("obs=features teacher.warm_start.lr=0", "teacher.warm_start.lr"),
])
def test_bad_values_fail_at_start_naming_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError) as e:
        Run(_cfg(*override.split()), tmp_path).train()
    assert str(e.value).startswith(key), str(e.value)


def test_algo_loop_auto_runs_the_window_as_one_call_where_that_is_faster():
    """`algo.loop=auto` (the default) runs BPTT's window as one call compiled on the CPU at one or
    two environments with one call per step's chunk, else one call per step: eager, at three
    environments, with chunks, and where the one-call window would be refused (grad=full through the
    torch code), where `block` itself is refused naming the key."""
    from quadtorch.algorithms.bptt import BPTT, resolved_loop
    from quadtorch.dynamics import native
    from quadtorch.training import build_policy

    def loop(*overrides):
        cfg = _cfg(*overrides)
        task = make_task(cfg)
        return BPTT(cfg, task, build_policy(cfg, task)).loop
    assert load_config([]).algo.loop == "auto"
    assert [loop("compile=true", f"num_envs={n}") for n in (1, 2, 3)] == ["block", "block", "step"]
    assert loop("compile=false", "num_envs=1") == "step"
    assert loop("compile=true", "num_envs=1", "algo.window=10", "algo.chunk=2") == "step"
    assert loop("compile=true", "num_envs=1", "algo.loop=step") == "step"
    with native.using(native.mode()):
        assert loop("compile=true", "num_envs=1", "native=false", "algo.grad=full") == "step"
    assert resolved_loop("auto", True, torch.device("cuda"), 1) == "step"
    assert resolved_loop("block", False, torch.device("cpu"), 100) == "block"
    # the feature policy's pose inputs (a fixed input layer): the one-call window is refused, naming
    # the layer; auto runs one call per step
    features = ("compile=true", "num_envs=1", "obs=features", "policy.geometry.enabled=true")
    assert loop(*features) == "step"
    with pytest.raises(ConfigError, match="algo.loop: block: .*policy input layer"):
        loop(*features, "algo.loop=block")


@pytest.mark.parametrize("grad", ["algo.grad=full", "algo.grad_full_from=3"])
def test_block_loop_with_full_gradients_through_the_torch_code_fails_at_start(tmp_path, grad):
    """algo.loop=block compiled with grad=full (from the start or later) needs the C++ kernel's
    backward: with native=false (or off the CPU) it is refused before training, naming the key."""
    from quadtorch.dynamics import native
    with native.using(native.mode()), pytest.raises(ConfigError) as e:
        Run(_cfg("compile=true", "native=false", "algo.loop=block", grad), tmp_path).train()
    assert str(e.value).startswith("algo.loop: block: a compiled one-call window with grad=full"), str(e.value)


def test_chunks_with_the_full_models_torch_code_fail_at_start(tmp_path):
    """algo.chunk above 1, compiled, where the full model runs as torch code (native=false, or off
    the CPU) is refused before training, naming the key."""
    from quadtorch.dynamics import native
    with native.using(native.mode()), pytest.raises(ConfigError) as e:
        Run(_cfg("compile=true", "native=false", "algo.chunk=10"), tmp_path).train()
    assert str(e.value).startswith("algo.chunk: 10: compiled chunks need the C++ full model"), str(e.value)


def test_unknown_key_fails_in_train_py(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "no_such_key=1", f"hydra.run.dir={tmp_path}"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode != 0
    assert "no_such_key" in r.stderr


def test_bad_value_fails_in_train_py_with_readable_message(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "num_envs=0", f"hydra.run.dir={tmp_path}"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2
    assert "num_envs: must be a positive integer" in r.stderr
    assert "Traceback" not in r.stderr


def test_evaluate_module_flies_a_checkpoint(tmp_path):
    from quadtorch import evaluate

    Run(_cfg("num_envs=8", "iterations=1", "eval.every=1", "export=false"), tmp_path).train()
    report = evaluate.main([f"checkpoint={tmp_path / 'checkpoint.pt'}", "eval.num_envs=8", "eval.long_seconds=4.0",
                            f"out={tmp_path / 'ev'}"])
    assert set(report) == {"3s", "4s"}
    assert 0.0 <= report["4s"]["success_rate"] <= 1.0
    assert (tmp_path / "ev" / "trajectories_4s.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        evaluate.main([f"checkpoint={tmp_path / 'missing.pt'}"])


@pytest.mark.parametrize("history", ["differences", "frames"])
def test_exported_feature_policy_applies_the_history_mix(tmp_path, history):
    """The exported module takes raw frames and applies scaling and the feature-history mix itself."""
    from quadtorch.policies import MLPPolicy, export_policy

    cfg = load_config(["obs=features", "compile=false", f"task.feature_history={history}"])
    task = make_env(cfg, num_envs=3, grad="none")
    torch.manual_seed(0)
    policy = MLPPolicy(task.obs_dim, [32], task.u_hover, out_init_scale=1.0)
    exported = torch.jit.load(export_policy(policy, task, str(tmp_path / "p.pt")))
    a = task.u_hover.expand(3, 4) + torch.tensor([[1.0, 0.5, -0.5, 0.2]])
    for _ in range(5):                                   # distinct frames in the history
        task.step(a, auto_reset=False)
    with torch.no_grad():
        expected = task.clip_action(policy(task.observe(task.state)))
        got = exported(task.raw_observation(task.state))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_a_run_folder_has_one_owner(tmp_path):
    """Two runs in one folder would overwrite each other's summary, curve and checkpoint: the second
    is refused, naming the folder; a lock left by a process that no longer exists is taken over."""
    import os
    import socket

    from quadtorch.training import RunLock

    first = RunLock(tmp_path)
    with pytest.raises(ConfigError) as e:
        Run(_cfg("num_envs=4", "iterations=1"), tmp_path).train()
    assert e.value.key == "hydra.run.dir" and str(tmp_path) in str(e.value)
    first.release()
    assert not (tmp_path / ".lock").exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / ".lock").write_text(f"{socket.gethostname()} {int(dead.stdout)}")   # a killed run's lock
    Run(_cfg("num_envs=4", "iterations=1", "eval.every=1", "export=false"), tmp_path).train()
    assert not (tmp_path / ".lock").exists()
    (tmp_path / ".lock").write_text(f"{socket.gethostname()} {os.getpid()}")        # a live one
    with pytest.raises(ConfigError):
        RunLock(tmp_path)


def test_runs_started_in_the_same_second_get_their_own_folders():
    """The run folder's name ends with ${run_id:}: process id and a random token, one per process."""
    code = ("from omegaconf import OmegaConf; from quadtorch.training import register_resolvers; "
            "register_resolvers(); print(OmegaConf.create({'d': '${run_id:}'}).d)")
    ids = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() for _ in range(2)}
    assert len(ids) == 2 and all(ids)
    conf = (ROOT / "conf" / "config.yaml").read_text()
    assert "%H-%M-%S}_${run_id:}" in conf and conf.count("${run_id:}") == 2       # run and sweep folders
