"""No silent wrong results: bad values refused by name, resume exact or refused, damaged
checkpoints refused, a stopped run resumable (issue #10)."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from quadtorch.config import load_config
from quadtorch.errors import ConfigError
from quadtorch.evaluate import load_policy
from quadtorch.training import Run
from quadtorch.utils.checkpoint import load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parent.parent
FAST = ["compile=false", "progress=false", "eval.video=false", "eval.num_envs=16", "policy.hidden=[32,32]", "threads=2",
        "task.sim_dt=0.005", "eval.long_seconds=1.0", "eval.throw=false"]


def _cfg(*overrides: str):
    return load_config(FAST + list(overrides))


@pytest.mark.parametrize("override,key", [
    # physically impossible settings
    ("quadrotor.thrust_coefficient=1e-9", "quadrotor.thrust_coefficient"),
    ("quadrotor.rate_gains=[5000,5000,5000]", "quadrotor.rate_gains"),
    ("task.delay=10.0", "task.delay"),
    ("task.obs_velocity_bound=0", "task.obs_velocity_bound"),
    ("task.obs_velocity_bound=-2.0", "task.obs_velocity_bound"),
    ("task.sim_dt=0", "task.sim_dt"),
    ("quadrotor.drag.drag_coefficients=[-1,-1,-1]", "quadrotor.drag.drag_coefficients"),
    ("task.randomization.thrust_scale=[0,0]", "task.randomization.thrust_scale"),
    # messages that named the wrong key or none
    ("task.dt=0", "task.dt"), ("task.dt=fast", "task.dt"), ("algo.grad=foo", "algo.grad"),
    ("eval.init=foo", "eval.init"), ("device=cpu:5", "device"), ("device=meta", "device"),
    ("task.action_history=-1", "task.action_history"), ("obs=features task.feature_frames=0", "task.feature_frames"),
])
def test_impossible_or_mistyped_settings_are_refused_by_name(tmp_path, override, key):
    with pytest.raises(ConfigError) as e:
        Run(_cfg("num_envs=2", "iterations=1", *override.split()), tmp_path).train()
    assert str(e.value).startswith(key + ":"), str(e.value)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("short")
    Run(_cfg("num_envs=4", "iterations=2", "eval.every=2", "seed=1"), out).train()
    return out


@pytest.mark.parametrize("override,changed", [
    ("seed=7", "seed"), ("num_envs=5", "num_envs"), ("algo.grad=full", "algo.grad"),
    ("policy.activation=tanh", "policy.activation"), ("quadrotor=heavy", "quadrotor.mass"),
    ("obs=features", "obs.type"), ("native=false", "native"),
])
def test_resume_refuses_a_changed_configuration(tmp_path, short_run, override, changed):
    with pytest.raises(ConfigError) as e:
        Run(_cfg("num_envs=4", "iterations=3", "eval.every=2", "seed=1", f"resume={short_run / 'checkpoint.pt'}",
                 override), tmp_path).train()
    assert str(e.value).startswith("resume:") and changed in str(e.value), str(e.value)


def test_a_checkpoint_from_before_the_native_kernel_resumes_on_the_torch_code_only():
    """Runs stored before the `native` key ran the torch full model: resuming one with the C++
    kernel would change its numbers, so only native=false counts as unchanged."""
    from omegaconf import OmegaConf

    from quadtorch.training import resume_changes

    stored = OmegaConf.to_container(load_config([]), resolve=True)
    del stored["native"]
    assert [c for c in resume_changes(stored, load_config([])) if c.startswith("native:")]
    assert resume_changes(stored, load_config(["native=false"])) == []


def test_a_checkpoint_from_before_the_window_loop_resumes_one_call_per_step_only():
    """BPTT runs stored before `algo.loop` stepped one call at a time: resuming one with the
    one-call window would change its numbers by rounding, so only algo.loop=step is unchanged."""
    from omegaconf import OmegaConf

    from quadtorch.training import resume_changes

    stored = OmegaConf.to_container(load_config([]), resolve=True)
    del stored["algo"]["loop"]
    assert resume_changes(stored, load_config([])) == []
    assert resume_changes(stored, load_config(["algo.loop=block"])) == ["algo.loop: 'step' -> 'block'"]


def test_algo_loop_auto_counts_on_resume_as_the_loop_it_runs():
    """`algo.loop=auto` is compared on resume as the loop it runs (compiled on the CPU: the window as
    one call at one or two environments, else one call per step): a run stored with `step` resumes
    under `auto` at 100 environments, and at one environment it is refused, naming the loop."""
    from omegaconf import OmegaConf

    from quadtorch.training import resume_changes

    refused = ["algo.loop: 'step' -> 'block'"]
    for envs, auto_is in ((100, "step"), (1, "block")):
        stored = OmegaConf.to_container(load_config([f"num_envs={envs}", "algo.loop=step"]), resolve=True)
        assert resume_changes(stored, load_config([f"num_envs={envs}"])) == ([] if auto_is == "step" else refused)
        stored["algo"]["loop"] = "auto"
        assert resume_changes(stored, load_config([f"num_envs={envs}", "algo.loop=block"])) == (
            refused if auto_is == "step" else [])
    stored = OmegaConf.to_container(load_config(["num_envs=1", "compile=false"]), resolve=True)
    assert resume_changes(stored, load_config(["num_envs=1", "compile=false", "algo.loop=step"])) == []


def test_a_checkpoint_from_before_chunks_resumes_one_call_per_step_only():
    """BPTT runs stored before `algo.chunk` ran one compiled call per step: resuming one with chunks
    would change its numbers by rounding, so only algo.chunk=1 is unchanged."""
    from omegaconf import OmegaConf

    from quadtorch.training import resume_changes

    stored = OmegaConf.to_container(load_config([]), resolve=True)
    del stored["algo"]["chunk"]
    assert resume_changes(stored, load_config([])) == []
    assert resume_changes(stored, load_config(["algo.chunk=10"])) == ["algo.chunk: 1 -> 10"]


def test_a_change_of_products_is_refused_on_resume_as_this_machine_resolves_them(monkeypatch):
    """`products` changes the policy's numbers by rounding: a resume that multiplies otherwise is
    refused. `auto` counts as what it chooses on this machine; a run stored before the key
    multiplied with BLAS."""
    from omegaconf import OmegaConf

    from quadtorch.dynamics import native
    from quadtorch.training import resume_changes

    for onednn in (True, False):
        monkeypatch.setattr(native, "_onednn_by_default", lambda: onednn)
        monkeypatch.setattr(native, "onednn_available", lambda: True)
        auto_is = "onednn" if onednn else "blas"
        stored = OmegaConf.to_container(load_config([]), resolve=True)
        assert resume_changes(stored, load_config([f"products={auto_is}"])) == []
        other = "blas" if onednn else "onednn"
        assert resume_changes(stored, load_config([f"products={other}"])) == [f"products: {auto_is!r} -> {other!r}"]
        del stored["products"]
        assert resume_changes(stored, load_config(["products=blas"])) == []
        assert bool(resume_changes(stored, load_config([]))) == onednn


def test_init_policy_starts_from_a_runs_weights_and_this_runs_task(tmp_path, short_run):
    """Fine-tuning: the network's weights come from the checkpoint, the buffers (the hover command
    of this vehicle) from this run's task, and nothing else (optimizer, counters) carries over."""
    ckpt = load_checkpoint(short_run / "checkpoint.pt")
    src = ckpt["algorithm"]["policy"]
    src["u_hover"] = src["u_hover"] + 1.0               # a buffer of another task: not carried over
    save_checkpoint(tmp_path / "source.pt", ckpt)
    run = Run(_cfg("num_envs=4", "iterations=1", "eval.every=1", "seed=3", "quadrotor=heavy",
                   f"init_policy={tmp_path / 'source.pt'}"), tmp_path / "ft")
    for name, p in run.policy.named_parameters():
        assert torch.equal(p.detach(), src[name]), name
    fresh = Run(_cfg("num_envs=4", "iterations=1", "seed=3", "quadrotor=heavy"), tmp_path / "fresh")
    assert torch.equal(run.policy.u_hover, fresh.policy.u_hover)
    s = run.train()
    assert s["iterations"] == 1 and s["init_policy"] == str(tmp_path / "source.pt")


@pytest.mark.parametrize("override,message", [
    ("policy.hidden=[16,16]", "another network"), ("obs=features", "'state' observations"),
    ("algo=ppo", "not algo=ppo"), ("<missing>", "no checkpoint"),
])
def test_init_policy_refuses_what_does_not_fit(tmp_path, short_run, override, message):
    path = tmp_path / "none.pt" if override == "<missing>" else short_run / "checkpoint.pt"
    extra = [] if override == "<missing>" else override.split()
    with pytest.raises(ConfigError) as e:
        Run(_cfg("num_envs=2", "iterations=1", f"init_policy={path}", *extra), tmp_path / "run").train()
    assert str(e.value).startswith("init_policy:") and message in str(e.value), str(e.value)


def test_a_checkpoint_from_before_fine_tuning_resumes_as_started_fresh():
    """Runs stored before `init_policy` and `teacher.warm_start` started from a fresh network and
    an unwarmed teacher: unchanged as such, changed if the warm start is turned on."""
    from omegaconf import OmegaConf

    from quadtorch.training import resume_changes

    stored = OmegaConf.to_container(load_config(["obs=features"]), resolve=True)
    del stored["init_policy"], stored["teacher"]["warm_start"]
    assert resume_changes(stored, load_config(["obs=features"])) == []
    assert resume_changes(stored, load_config(["obs=features", "teacher.warm_start.enabled=true"])) == [
        "teacher.warm_start.enabled: False -> True"]


def test_resume_may_extend_a_run(tmp_path, short_run):
    s = Run(_cfg("num_envs=4", "iterations=3", "eval.every=2", "seed=1", "progress=true",
                 f"resume={short_run / 'checkpoint.pt'}"), tmp_path).train()
    assert s["iterations"] == 3


def _damaged(tmp_path: Path, short_run: Path) -> dict[str, Path]:
    good = (short_run / "checkpoint.pt").read_bytes()
    files = {"empty": b"", "truncated": good[: len(good) // 2], "text": b"not a checkpoint\n"}
    # one byte changed inside the stored payload (a tensor's data), the archive itself stays valid
    outer = torch.load(short_run / "checkpoint.pt", weights_only=True)
    data = bytearray(outer["payload"])
    data[len(data) // 2] ^= 0x01
    outer["payload"] = bytes(data)
    torch.save(outer, tmp_path / "flipped.pt")
    paths = {"flipped": tmp_path / "flipped.pt", "exported policy": short_run / "policy.pt"}
    for name, content in files.items():
        paths[name] = tmp_path / f"{name}.pt"
        paths[name].write_bytes(content)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    paths["other torch file"] = tmp_path / "other.pt"
    return paths


def test_damaged_checkpoints_are_refused_naming_the_file(tmp_path, short_run):
    for name, path in _damaged(tmp_path, short_run).items():
        with pytest.raises(ConfigError) as e:
            Run(_cfg("num_envs=4", "iterations=3", "seed=1", f"resume={path}"), tmp_path / "run").train()
        assert str(e.value).startswith("resume:") and str(path) in str(e.value), (name, str(e.value))
        with pytest.raises(ConfigError) as e:
            load_policy(path)
        assert str(e.value).startswith("checkpoint:"), (name, str(e.value))
    assert "exported policy" in str(pytest.raises(ConfigError, load_checkpoint, short_run / "policy.pt").value)


def test_checkpoint_round_trip_and_no_tmp_left(tmp_path):
    payload = {"algorithm": {"w": torch.arange(5.0)}, "config": {"seed": 0}}
    save_checkpoint(tmp_path / "c.pt", payload)
    assert torch.equal(load_checkpoint(tmp_path / "c.pt")["algorithm"]["w"], payload["algorithm"]["w"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]


@pytest.mark.parametrize("mode", [["algo.window=10", "task.episode_steps=25"], ["algo=ppo", "algo.frames_per_env=10"]],
                         ids=["bptt-window-shorter-than-episode", "ppo"])
def test_resume_continues_episodes_in_flight_exactly(tmp_path, mode):
    common = ["num_envs=4", "eval.every=1", "checkpoint_every=1", "seed=2", "algo.lr_decay_iterations=3", *mode]
    full = Run(_cfg(*common, "iterations=3"), tmp_path / "full").train()
    Run(_cfg(*common, "iterations=2"), tmp_path / "part").train()
    res = Run(_cfg(*common, "iterations=3", f"resume={tmp_path / 'part' / 'checkpoint.pt'}"), tmp_path / "res").train()
    assert res["final_eval_return"] == full["final_eval_return"]
    assert res["env_steps"] == full["env_steps"]


def test_sigterm_leaves_a_resumable_checkpoint_and_stray_tmp_files_go(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / ".checkpoint.pt.99999.tmp").write_bytes(b"half a write")       # a killed write of an earlier run
    cmd = [sys.executable, str(ROOT / "train.py"), *FAST, "num_envs=4", "iterations=100000", "eval.every=100000",
           "checkpoint_every=100000", f"hydra.run.dir={out}"]
    p = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "tb").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.5)
    time.sleep(3.0)                                     # some iterations in
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143, err[-2000:]
    assert "resume=" in err and "Traceback" not in err, err[-2000:]
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["iteration"] >= 1
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))
    assert not (out / ".lock").exists()


def test_torchrl_env_validates_what_comes_in():
    from tensordict import TensorDict

    from quadtorch.envs import QuadrotorHoverEnv
    with pytest.raises(ConfigError, match="task_overrides.episode_step"):
        QuadrotorHoverEnv(num_envs=2, task_overrides={"episode_step": 10})
    env = QuadrotorHoverEnv(num_envs=2)
    flip = torch.diag(torch.tensor([1.0, 1.0, -1.0])).expand(2, 3, 3)      # orthogonal, but a reflection
    with pytest.raises(ValueError, match="det R"):
        env.reset(TensorDict({"p": torch.tensor([[0.0, 0.0, 1.0]] * 2), "R": flip}, batch_size=[2]), set_state=True)
    for bad in (torch.ones(2, 3, dtype=torch.bool), torch.ones(2, 1)):
        with pytest.raises(ValueError, match="_reset"):
            env.reset(TensorDict({"_reset": bad}, batch_size=[2]))
    td = env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    assert td["observation"].shape == (2, 27)


def test_a_run_too_large_for_memory_is_refused_with_the_estimate(tmp_path, monkeypatch):
    import quadtorch.training as training
    cfg = _cfg("num_envs=1000000", "iterations=1")
    assert training.estimate_memory_bytes(cfg) > 100 * 2**30
    with pytest.raises(ConfigError, match=r"num_envs: 1000000 environments need about \d+\.\d GiB"):
        Run(cfg, tmp_path).train()
    monkeypatch.setattr(training, "available_memory_bytes", lambda device: 2**30)
    with pytest.raises(ConfigError, match="num_envs"):
        Run(_cfg("num_envs=20000", "iterations=1"), tmp_path).train()
    small = _cfg("num_envs=4", "iterations=1")
    assert training.estimate_memory_bytes(small) < 0.01 * 2**30


@pytest.mark.parametrize("override,key", [
    ("eval.num_envs=abc", "eval.num_envs"), ("algo.lr=fast", "algo.lr"), ("num_envs=1.5", "num_envs"),
    ("algo=bptt obs=features distill.rounds=0", "distill.rounds"),
])
def test_text_or_fractions_where_numbers_belong_are_refused_by_name(tmp_path, override, key):
    with pytest.raises(ConfigError) as e:
        Run(load_config(FAST + ["iterations=1", "num_envs=2"] + override.split()), tmp_path).train()
    assert str(e.value).startswith(key + ":"), str(e.value)
