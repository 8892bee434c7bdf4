"""The task registry and the trajectory-tracking task (references, reward, observation, resets, training)."""
from __future__ import annotations

import json
import math

import pytest
import torch

from quadtorch.config import compose_task, load_config, make_env, make_task
from quadtorch.tasks.runner import TaskEnv
from quadtorch.errors import ConfigError
from quadtorch.evaluation import Evaluator
from quadtorch.tasks import HoverTask, TrackTask, task_class, task_names
from quadtorch.tasks.references import make_reference
from quadtorch.training import Run

from conftest import make_task as make_test_task

FAST = ["compile=false", "progress=false", "eval.video=false", "eval.num_envs=16", "policy.hidden=[64,64]", "threads=2",
        "task.sim_dt=0.005", "eval.long_seconds=3.0"]
D64 = dict(device=torch.device("cpu"), dtype=torch.float64)


def _ref(kind: str, **over):
    cfg = {k: v for k, v in load_config([f"task=track", f"task/reference={kind}"]).task.reference.items()}
    cfg.update(over)
    return make_reference(cfg, **D64)


# ---------------------------------------------------------------------------------- registry
def test_tasks_are_built_by_name():
    assert {"hover", "track"} <= set(task_names())
    assert task_class("hover") is HoverTask and task_class("track") is TrackTask
    with pytest.raises(ConfigError, match="task.name"):
        task_class("hoover")
    cfg = load_config(["task=track", "compile=false"])
    task = make_task(cfg, num_envs=3)
    assert isinstance(task, TrackTask) and task.name == "track" and task.delay == 0.03
    assert make_task(load_config(["task=track", "obs=features", "compile=false"]), num_envs=2).delay == 0.05
    assert type(make_task(load_config(["compile=false"]), num_envs=2)) is HoverTask


def test_delay_follows_the_observation_by_interpolation():
    assert load_config([]).task.delay == 0.03
    assert load_config(["obs=features"]).task.delay == 0.05
    assert load_config(["obs=features", "task.delay=0.02"]).task.delay == 0.02


# ---------------------------------------------------------------------------------- references
@pytest.mark.parametrize("kind", ["figure8", "circle", "waypoints"])
def test_reference_velocity_is_the_derivative_of_its_position(kind):
    ref = _ref(kind)
    g = torch.Generator().manual_seed(0)
    r = ref.draw(torch.rand(64, ref.noise_dim, generator=g, dtype=torch.float64))
    tau = 8.0 * torch.rand(64, generator=g, dtype=torch.float64)
    h = 1e-6
    p_plus, _ = ref.at(tau + h, r)
    p_minus, _ = ref.at(tau - h, r)
    _, v = ref.at(tau, r)
    fd = (p_plus - p_minus) / (2 * h)
    if kind == "waypoints":     # corners: the one-sided derivative jumps; compare away from them
        ok = ((p_plus - p_minus).norm(dim=-1) / (2 * h) - v.norm(dim=-1)).abs() < 1e-6
        assert ok.float().mean() > 0.9
        fd, v = fd[ok], v[ok]
    torch.testing.assert_close(fd, v, atol=1e-5, rtol=1e-5)


def test_figure8_and_circle_speed_and_size():
    f8 = _ref("figure8", random_phase=False)
    s = torch.linspace(0, 2 * math.pi / f8.omega, 2001, dtype=torch.float64)
    zero = torch.zeros(s.shape[0], 1, dtype=torch.float64)
    p, v = f8.at(s, zero)
    assert float(v.norm(dim=-1).max()) == pytest.approx(1.0, rel=1e-6)       # 1 m/s peak
    assert float(p[:, 0].max() - p[:, 0].min()) == pytest.approx(2.0, rel=1e-4)  # 2 m across
    assert float(p[:, 1].max() - p[:, 1].min()) == pytest.approx(1.0, rel=1e-4)
    torch.testing.assert_close(p[:, 2], torch.ones_like(p[:, 2]))
    c = _ref("circle", speed=2.0, radius=0.5)
    p, v = c.at(s, zero)
    torch.testing.assert_close(v.norm(dim=-1), torch.full_like(s, 2.0))
    torch.testing.assert_close((p[:, :2]).norm(dim=-1), torch.full_like(s, 0.5))


def test_waypoints_are_flown_in_order_at_constant_speed_then_held():
    wp = _ref("waypoints", count=3, speed=2.0)
    pts = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 2.0, 1.0]], dtype=torch.float64)   # 1 m, then 2 m
    for tau, want_p, want_v in ((0.25, [0.5, 0, 1], [2, 0, 0]), (0.75, [1, 0.5, 1], [0, 2, 0]),
                                (1.5, [1, 2, 1], [0, 0, 0]), (10.0, [1, 2, 1], [0, 0, 0])):
        p, v = wp.at(torch.tensor([tau], dtype=torch.float64), pts)
        torch.testing.assert_close(p[0], torch.tensor(want_p, dtype=torch.float64))
        torch.testing.assert_close(v[0], torch.tensor(want_v, dtype=torch.float64))


@pytest.mark.parametrize("over, key", [({"type": "spiral"}, "task.reference.type"),
                                       ({"speed": 0}, "task.reference.speed"),
                                       ({"size": [2.0]}, "task.reference.size"),
                                       ({"center": [0.0, 0.0, 2.9]}, "task.reference")])
def test_bad_references_are_refused_by_name(over, key):
    cfg = {k: v for k, v in load_config(["task=track"]).task.reference.items()}
    cfg.update(over)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        compose_task("track", task_overrides={"reference": cfg}, num_envs=2)


# ---------------------------------------------------------------------------------- the task
def _track(obs="state", ref="figure8", n=8, **kw):
    return TaskEnv(compose_task("track", obs, num_envs=n, overrides=[f"task/reference={ref}"], dtype=torch.float64,
                                randomize=False, **kw))


@pytest.mark.parametrize("ref", ["figure8", "circle", "waypoints"])
def test_episodes_start_at_the_reference(ref):
    task = _track(ref=ref, n=64, init="default")
    s = task.state
    p0, v0 = task.reference.at(torch.zeros(64, dtype=torch.float64), s.ref)
    assert float((s.quad.p - p0).abs().max()) <= task.start_spread + 1e-12
    assert float((s.quad.v - v0).norm(dim=-1).mean()) < 0.3          # the default distribution's 0.1 m/s noise
    assert s.ref.shape == (64, task.reference.ref_dim)


def test_reward_is_the_hover_reward_of_the_tracking_error():
    task = _track(n=4)
    hover = make_test_task(4, dtype=torch.float64)
    # put the vehicle exactly on the reference of the next step, at its velocity, and compare the
    # step's reward with the hover reward whose goal sits there and whose velocity is the error
    u = task.u_hover.expand(4, 4).contiguous()
    before = task.state
    out = task.step(u, auto_reset=False)
    p_ref, v_ref = task.reference.at(task.state.t.to(torch.float64) * task.dt, task.state.ref)
    q = out.next_quad
    want = task.dt * task.reward_fn.rate(q.p, q.v - v_ref, q.omega, u, before.u_hist[:, 0], p_ref, task.u_hover)
    torch.testing.assert_close(out.reward, want)
    assert hover.moving_target is False and task.moving_target is True


def test_observation_holds_the_reference_preview_relative_to_the_vehicle():
    for obs in ("state", "features"):
        task = _track(obs=obs, n=5)
        s = task.state
        raw = task.raw_observation(s)
        k = len(task.preview)
        start = 15 if obs == "state" else task.n_frames * 14
        tau = s.t.to(torch.float64) * task.dt
        for i, h in enumerate(task.preview):
            want = task.reference.at(tau + h, s.ref)[0] - s.quad.p
            torch.testing.assert_close(raw[:, start + 3 * i:start + 3 * i + 3], want)
        extra = 3 * k + (3 if obs == "state" else 0)       # the velocity error only in the state observation
        assert task.obs_dim == raw.shape[1] == (15 if obs == "state" else 70) + extra + 12
        scale, _ = task.observation_affine()
        torch.testing.assert_close(scale[start:start + 3 * k], torch.full((3 * k,), 1 / task.position_bound,
                                                                          dtype=torch.float64))


def test_auto_reset_draws_a_new_reference_and_keeps_the_batch_finite():
    task = _track(ref="waypoints", n=6)
    task.episode_steps = 3
    first = task.state.ref.clone()
    for _ in range(3):
        out = task.step(task.u_hover.expand(6, 4).contiguous())
    assert out.truncated.all() and not torch.equal(task.state.ref, first)
    assert torch.isfinite(out.obs).all()


def test_gradients_flow_from_the_tracking_reward_to_the_actions():
    task = _track(n=3, grad="simple")
    u = task.u_hover.expand(3, 4).clone().requires_grad_(True)
    ret = sum(task.step(u + 0.0, auto_reset=False).reward.sum() for _ in range(3))
    ret.backward()
    assert u.grad is not None and torch.isfinite(u.grad).all() and u.grad.abs().sum() > 0


def test_evaluation_reports_tracking_metrics_only_for_moving_targets():
    cfg = load_config(["task=track", "compile=false", "eval.num_envs=8", "task.sim_dt=0.005"])
    ev = Evaluator(cfg.eval, lambda **kw: make_task(cfg, **kw))
    hold = lambda obs: ev._task.u_hover.expand(obs.shape[0], 4)                                 # noqa: E731
    res = ev.run(hold, seconds=1.0)
    m = res.metrics()
    assert {"tracking_rmse", "tracking_share"} <= set(m) and res.targets.shape == (51, 8, 3)
    err = (res.positions - res.targets).norm(dim=-1)          # the plotted episodes: error to the reference
    flying = ~res.crashed[:8].expand(51, 8)
    torch.testing.assert_close(err[flying], res.position_error[:, :8][flying])
    assert 0 < m["tracking_rmse"] < 3 and 0 <= m["tracking_share"] <= 1
    hover_cfg = load_config(["compile=false", "eval.num_envs=8", "task.sim_dt=0.005"])
    hev = Evaluator(hover_cfg.eval, lambda **kw: make_task(hover_cfg, **kw))
    assert "tracking_rmse" not in hev.run(lambda obs: hev._task.u_hover.expand(obs.shape[0], 4), seconds=0.2).metrics()


@pytest.mark.parametrize("obs", ["state", "features"])
def test_train_py_task_track_end_to_end(tmp_path, obs):
    extra = ["teacher.enabled=false"] if obs == "features" else []     # BPTT on features from scratch: fast
    cfg = load_config(FAST + ["task=track", f"obs={obs}", "num_envs=8", "iterations=2", "eval.every=2", *extra])
    summary = Run(cfg, tmp_path).train()
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["task"] == "track"
    for key in ("tracking_rmse", "tracking_share", "tracking_rmse_10s", "tracking_share_10s"):
        assert math.isfinite(summary[key]), key
    exported = torch.jit.load(str(tmp_path / "policy.pt"))
    task = make_env(cfg, num_envs=4, grad="none")
    with torch.no_grad():
        assert exported(task.raw_observation(task.state)).shape == (4, 4)


def test_run_folders_name_the_task():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from quadtorch.config import config_dir
    from quadtorch.training import register_resolvers
    register_resolvers()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        for over, folder in (([], "outputs/bptt_state/"), (["task=track"], "outputs/bptt_state_track/")):
            cfg = compose("config", overrides=over, return_hydra_config=True)
            assert str(cfg.hydra.run.dir).startswith(folder)
    GlobalHydra.instance().clear()
