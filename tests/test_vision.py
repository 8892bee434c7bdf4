"""The feature trainer (privileged teacher -> DAgger -> BPTT on features), the throw evaluation and
the exported feature policy flown from its input contract."""
from __future__ import annotations

import math
from functools import partial
from pathlib import Path

import pytest
import torch

from quadtorch.config import load_config, make_task
from quadtorch.errors import ConfigError
from quadtorch.evaluation import Evaluator
from quadtorch.evaluation.evaluate import settle_times
from quadtorch.training import Run, teacher_config
from quadtorch.utils.checkpoint import load_checkpoint

# small, eager, fast (see test_training.FAST)
FAST = ["compile=false", "progress=false", "eval.video=false", "eval.num_envs=16", "threads=2", "task.sim_dt=0.005",
        "eval.long_seconds=3.0"]
TINY = ["algo=bptt", "obs=features", "num_envs=8", "iterations=2", "eval.every=1", "policy.hidden=[32,32]",
        "teacher.config.num_envs=8", "teacher.config.iterations=3", "teacher.config.policy.hidden=[32,32]",
        "distill.num_envs=8", "distill.rounds=2", "distill.epochs=2", "distill.batch_size=64",
        "distill.episode_steps=40", "task.episode_steps=60", "algo.window=30"]


def _cfg(*overrides: str):
    return load_config(FAST + TINY + list(overrides))


def test_feature_default_is_the_teacher_student_recipe_and_paper_is_one_switch():
    cfg = load_config(["algo=bptt", "obs=features"])
    assert cfg.teacher.enabled and not cfg.pretrain.enabled and cfg.task.init == "mix"
    paper = load_config(["algo=bptt", "obs=features", "scale=paper"])
    assert not paper.teacher.enabled and paper.pretrain.enabled
    assert list(paper.policy.hidden) == [1024, 1024] and paper.num_envs == 1000 and paper.iterations == 2000
    assert paper.pretrain.envs * paper.pretrain.steps == 100_000 and paper.pretrain.epochs == 500
    assert load_config(["scale=paper"]).num_envs == 1000


def test_teacher_config_is_the_run_on_the_state_with_the_feature_delay():
    cfg = load_config(["algo=bptt", "obs=features", "quadrotor=heavy", "seed=5"])
    t = teacher_config(cfg)
    assert t.obs.type == "state" and t.obs.delay == pytest.approx(cfg.obs.delay) == pytest.approx(0.05)
    assert t.quadrotor.mass == cfg.quadrotor.mass and t.seed == 5
    assert list(t.policy.hidden) == list(cfg.teacher.config.policy.hidden)
    assert t.algo.grad == cfg.teacher.config.algo.grad and t.num_envs == cfg.teacher.config.num_envs
    assert t.algo.lr_decay_iterations == t.iterations         # the interpolation follows the teacher's budget
    assert not t.teacher.enabled and not t.pretrain.enabled and t.export


def test_the_teachers_warm_start_is_the_papers_task_then_the_runs_own():
    """teacher.warm_start: the first teacher run is the teacher on the paper's task (no wind, the
    randomisation of the hover task), the second the teacher on the run's task from its weights."""
    from quadtorch.training import warm_start_configs

    cfg = load_config(["obs=features", "realism=robust_features"])
    assert cfg.teacher.warm_start.enabled and not load_config(["obs=features"]).teacher.warm_start.enabled
    first, second = warm_start_configs(cfg, Path("/runs/x/teacher_nominal"))
    hover = load_config([])
    assert first.task.wind.force_std == first.task.wind.gust_std == 0.0
    assert first.task.randomization == hover.task.randomization and first.get("init_policy") is None
    t = teacher_config(cfg)
    assert second.task == t.task and second.policy == t.policy and second.obs == t.obs
    assert second.init_policy == "/runs/x/teacher_nominal/checkpoint.pt"
    assert second.iterations == cfg.teacher.warm_start.iterations and second.algo.lr == cfg.teacher.warm_start.lr
    assert second.algo.lr_decay_iterations == second.iterations        # the cosine follows the fine-tuning


def test_a_warm_started_teacher_trains_twice_and_counts_both(tmp_path):
    s = Run(_cfg("task.wind.gust_std=0.1", "teacher.warm_start.enabled=true", "teacher.warm_start.iterations=2",
                 "iterations=0"), tmp_path).train()
    nominal = load_checkpoint(tmp_path / "teacher_nominal" / "checkpoint.pt")
    teacher = load_checkpoint(tmp_path / "teacher" / "checkpoint.pt")
    assert nominal["config"]["task"]["wind"]["gust_std"] == 0.0 and nominal["iteration"] == 3
    assert teacher["config"]["task"]["wind"]["gust_std"] == 0.1 and teacher["iteration"] == 2
    assert teacher["config"]["init_policy"] == str(tmp_path / "teacher_nominal" / "checkpoint.pt")
    rows = (tmp_path / "curve.csv").read_text().splitlines()
    assert int(rows[2].split(",")[2]) == (3 + 2) * 8 * 150 + 8 * 40      # both teacher runs' samples, one round
    assert "teacher_nominal_eval_return" in s and s["teacher_policy"] == str(tmp_path / "teacher" / "policy.pt")


@pytest.fixture(scope="module")
def feature_run(tmp_path_factory):
    """One tiny run of the whole feature trainer, shared by the tests below."""
    out = tmp_path_factory.mktemp("features")
    cfg = _cfg()
    run = Run(cfg, out)
    return cfg, run, run.train(), out


def test_feature_run_end_to_end(feature_run):
    _, _, s, out = feature_run
    rows = (out / "curve.csv").read_text().splitlines()
    phases = [r.split(",")[0] for r in rows[1:]]
    assert phases == ["init", "distill", "distill", "bptt", "bptt"]
    steps = [int(r.split(",")[2]) for r in rows[1:]]
    assert steps[0] == 0 and steps[1] == 3 * 8 * 150 + 8 * 40       # the teacher's samples count (3 s episodes)
    assert steps == sorted(steps) and s["env_steps"] == steps[-1]
    for key in ("teacher_eval_return", "teacher_time_s", "distill_time_s", "distill_pairs", "bptt_time_s",
                "eval_time_s", "compile_time_s", "total_time_s", "success_rate_throw", "crash_rate_throw",
                "settle_time_median_s_throw"):
        assert key in s, key
    assert s["distill_pairs"] == 2 * 8 * 40
    for name in ("teacher/policy.pt", "teacher/summary.json", "policy.pt", "trajectories_throw.png", "checkpoint.pt"):
        assert (out / name).stat().st_size > 0, name
    exported = torch.jit.load(str(out / "policy.pt"))
    assert exported.obs_scale.numel() == 82                          # only the paper's feature observation


def test_default_recipe_ends_with_the_distilled_policy_and_its_geometric_layer(tmp_path):
    """The default (iterations=0): no BPTT stage, no BPTT compile; the exported policy is the
    distilled one, with the geometric pose layer inside, and reads exactly the 82 feature values."""
    from quadtorch.policies.geometry import FeaturePoseInputs
    assert load_config(["algo=bptt", "obs=features"]).iterations == 0
    assert load_config(["algo=bptt", "obs=features"]).policy.geometry.enabled
    cfg = _cfg("iterations=0")
    run = Run(cfg, tmp_path / "run")
    s = run.train()
    assert s["iterations"] == 0 and s["bptt_time_s"] == 0.0 and s["compile_time_s"] == 0.0
    assert s["distill_rounds"] == 2 and isinstance(run.policy.inputs, FeaturePoseInputs)
    exported = torch.jit.load(str(tmp_path / "run" / "policy.pt"))
    assert exported.obs_scale.numel() == 82
    assert (tmp_path / "run" / "checkpoint.pt").stat().st_size > 0     # evaluate and sweep read it
    task = make_task(cfg, num_envs=16, grad="none")
    state = task.reset(torch.Generator().manual_seed(0), init="throw")
    obs = task.observe(state)
    with torch.no_grad():                  # the file reads the raw observation of the contract
        torch.testing.assert_close(exported(task.raw_observation(state)),
                                   run.policy(obs).clamp(task.action_low, task.action_high), atol=1e-5, rtol=0)
    with pytest.raises(Exception):
        exported(torch.zeros(2, 81))


def test_distilled_policy_flies_like_the_trained_one_from_the_contract(feature_run):
    """The exported file, fed observations assembled from its docstring alone (not the task's
    observation code), flies exactly as the trained policy does in the project's evaluation."""
    from quadtorch.evaluation.contract import fly_exported

    cfg, run, _, out = feature_run
    exported = torch.jit.load(str(out / "policy.pt"))
    ev = Evaluator(cfg.eval, partial(make_task, cfg))
    res = ev.run(run.policy, seconds=1.0, init="throw")
    task = make_task(cfg, num_envs=int(cfg.eval.num_envs), grad="none")
    flown = fly_exported(exported, task, "features", ev.initial_states("throw"), 50)
    torch.testing.assert_close(flown["return"].mean(), torch.tensor(res.mean_return), rtol=1e-4, atol=1e-4)
    assert torch.equal(flown["crashed"], res.crashed)


def test_teacher_policy_can_be_given_and_must_be_a_state_policy(feature_run, tmp_path):
    _, _, _, out = feature_run
    s = Run(_cfg(f"teacher.policy={out / 'teacher' / 'policy.pt'}", "iterations=1"), tmp_path / "given").train()
    assert "teacher_time_s" not in s and s["distill_rounds"] == 2
    assert not (tmp_path / "given" / "teacher").exists()
    with pytest.raises(ConfigError) as e:
        Run(_cfg(f"teacher.policy={out / 'policy.pt'}"), tmp_path / "bad").train()
    assert e.value.key == "teacher.policy" and "82" in str(e.value)


def test_settle_times():
    T, dt = 4, 0.5
    err = torch.tensor([[1.0, 1.0, 0.1, 0.1],
                        [0.5, 0.1, 0.1, 0.1],
                        [0.1, 0.1, 0.5, 0.1],
                        [0.1, 0.1, 0.1, 0.1],
                        [0.1, 0.1, 0.1, 0.1]])
    speed = torch.zeros(T + 1, 4)
    speed[4, 3] = 1.0                                                # too fast at the very end: never stable
    crashed = torch.tensor([False, False, False, False])
    st = settle_times(err, speed, crashed, 0.3, 0.2, dt)
    assert st.tolist() == [1.0, 0.5, 1.5, math.inf]
    assert settle_times(err, torch.zeros(T + 1, 4), torch.tensor([True, False, False, False]), 0.3, 0.2, dt)[0] == math.inf


def test_throw_evaluation_sets_are_fixed_and_distinct():
    cfg = load_config(FAST)
    ev = Evaluator(cfg.eval, partial(make_task, cfg))
    ev.task(3.0)
    d, t = ev.initial_states("default"), ev.initial_states("throw")
    assert t.quad.v.std() > 5 * d.quad.v.std()
    again = Evaluator(cfg.eval, partial(make_task, cfg))
    again.task(3.0)
    assert torch.equal(again.initial_states("throw").quad.p, t.quad.p)   # the order of requests does not matter
    assert torch.equal(again.initial_states("default").quad.p, d.quad.p)
    with pytest.raises(ConfigError):
        ev.initial_states("mix")


def test_evaluate_cli_from_throws_and_the_exported_contract(tmp_path):
    from quadtorch import evaluate

    Run(load_config(FAST + ["num_envs=8", "iterations=1", "eval.every=1", "policy.hidden=[32,32]"]), tmp_path).train()
    report = evaluate.main([f"checkpoint={tmp_path / 'checkpoint.pt'}", "eval.init=throw", "eval.num_envs=8",
                            "eval.long_seconds=2.0", f"out={tmp_path / 'throw'}"])
    assert {"success_rate", "crash_rate", "settled_rate", "settle_time_median_s"} <= set(report["2s"])
    assert (tmp_path / "throw" / "trajectories_2s.png").stat().st_size > 0
    flown = evaluate.main([f"policy={tmp_path / 'policy.pt'}", "eval.num_envs=8", "eval.long_seconds=2.0",
                           "task.sim_dt=0.005"])
    assert flown["observation"] == "state" and 0.0 <= flown["2s"]["success_rate"] <= 1.0
    with pytest.raises(SystemExit):
        evaluate.main([f"policy={tmp_path / 'checkpoint.pt'}"])


def test_feature_run_resumes_its_bptt_stage_exactly(tmp_path):
    """The BPTT stage of the recipe runs windows shorter than its episodes: a resumed run goes on with
    the episodes in flight and ends where the uninterrupted one does."""
    common = ["eval.every=1", "checkpoint_every=1", "algo.lr_decay_iterations=2", "eval.throw=false"]
    full = Run(_cfg(*common, "iterations=2"), tmp_path / "full").train()
    Run(_cfg(*common, "iterations=1"), tmp_path / "part").train()
    res = Run(_cfg(*common, "iterations=2", f"resume={tmp_path / 'part' / 'checkpoint.pt'}"), tmp_path / "res").train()
    assert res["final_eval_return"] == full["final_eval_return"]
    assert res["env_steps"] == full["env_steps"] and res["distill_pairs"] == full["distill_pairs"]
