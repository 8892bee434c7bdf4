"""Hover task: reward, termination, truncation, resets, seeding, observations, config errors, rollouts."""
from __future__ import annotations

import contextlib
import math
import unittest.mock

import pytest
import torch
from torch.utils._pytree import tree_flatten

from conftest import ds_project_ref, huber_ref, load_group, make_task, reward_rate_ref, rot_z, world_to_camera_ref
from quadtorch.dynamics import native
from quadtorch.errors import ConfigError, NonFiniteError
from quadtorch.policies import MLPPolicy
from quadtorch.tasks import HoverReward, HoverTask, huber_norm
from quadtorch.tasks.runner import Stepper, episode_generator, later_step_flags, with_requires_grad
from quadtorch.utils.rotations import matrix_to_euler_zyx

F64 = torch.float64
DT = 0.02


# ------------------------------------------------------------------------------- reward
def test_huber_norm_values_and_gradients():
    x = torch.tensor([[0.3, 0.4], [3.0, 4.0], [0.6, 0.8], [0.0, 0.0]], dtype=F64, requires_grad=True)
    h = huber_norm(x)
    assert torch.allclose(h, torch.tensor([0.125, 4.5, 0.5, 0.0], dtype=F64))
    (g,) = torch.autograd.grad(h.sum(), x)
    assert torch.isfinite(g).all()
    assert torch.allclose(g[0], x[0].detach())                 # inside: d(0.5|x|^2) = x
    assert torch.allclose(g[1], torch.tensor([0.6, 0.8], dtype=F64))   # outside: x / |x|
    assert torch.equal(g[3], torch.zeros(2, dtype=F64))         # finite (zero) at the origin


def test_huber_norm_second_order_finite_at_zero():
    x = torch.zeros(1, 3, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(huber_norm(x).sum(), x, create_graph=True)
    (gg,) = torch.autograd.grad(g.sum(), x)
    assert torch.isfinite(gg).all()


def test_reward_rate_hand_computed():
    rf = HoverReward.from_config(load_group("task", "hover")["reward"])
    goal = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    u_hover = torch.tensor([9.81, 0.0, 0.0, 0.0], dtype=F64)
    p = torch.tensor([[0.1, 0.0, 1.0], [1.0, 1.0, 2.0]], dtype=F64)
    v = torch.tensor([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0]], dtype=F64)
    w = torch.tensor([[0.0, 0.5, 0.0], [0.0, 0.0, 0.0]], dtype=F64)
    u = torch.tensor([[10.81, 0.0, 0.0, 0.0], [9.81, 0.0, 0.0, 0.0]], dtype=F64)
    u_prev = torch.tensor([[10.81, 2.0, 0.0, 0.0], [9.81, 0.0, 0.0, 0.0]], dtype=F64)
    r = rf.rate(p, v, w, u, u_prev, goal, u_hover)
    # row 0: |5 dp| = 0.5 -> 0.125; |v| = 5 -> 4.5; |w| = 0.5 -> 0.125; |du_h| = 1 -> 0.5; |du| = 2 -> 1.5
    r0 = -(0.2 * 0.125 + 0.1 * 4.5 + 0.1 * 0.125 + 0.5 * 0.5 + 0.01 * 1.5)
    # row 1: |5 dp| = 5 sqrt(3) -> 5 sqrt(3) - 0.5, the rest zero
    r1 = -0.2 * (5.0 * math.sqrt(3.0) - 0.5)
    assert r[0].item() == pytest.approx(r0, abs=1e-12)
    assert r[1].item() == pytest.approx(r1, abs=1e-12)


def test_reward_config_validation():
    cfg = load_group("task", "hover")["reward"]
    with pytest.raises(ConfigError) as e:
        HoverReward.from_config(dict(cfg, velocity=-1.0))
    assert e.value.key == "task.reward.velocity"


def _set_state(task: HoverTask, p, R=None, v=None, omega=None):
    p = torch.as_tensor(p, dtype=task.dtype)
    n = p.shape[0]
    R = torch.eye(3, dtype=task.dtype).expand(n, 3, 3).clone() if R is None else R
    task.reset(state=task.state_from(p, R, v, omega))


@pytest.mark.parametrize("grad", ["simple", "lagged", "full"])
def test_step_reward_is_dt_times_rate(grad):
    task = make_task(3, grad=grad, delay=0.03, dtype=F64)
    _set_state(task, [[0.2, -0.1, 1.1], [1.0, 1.0, 2.0], [-2.0, 0.5, 0.6]],
               v=[[0.5, 0.0, -0.2], [0.0, 1.0, 0.0], [2.0, 2.0, 1.0]],
               omega=[[0.1, 0.2, -0.3], [0.0, 0.0, 0.0], [1.0, -1.0, 0.5]])
    u_hover = task.u_hover
    actions = [u_hover + torch.tensor(d, dtype=F64) for d in
               ([[0.3, 0.2, 0.0, -0.1], [2.4, 0.0, 0.0, 3.2], [0.0, 0.5, 0.5, 0.5]],
                [[1.0, -0.2, 0.1, 0.0], [-2.0, 0.3, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])]
    u_prev = u_hover.expand(3, 4)
    for k, a in enumerate(actions):
        a = a.clone().requires_grad_()
        out = task.step(a, auto_reset=False)
        q = out.next_quad
        for i in range(3):
            r = reward_rate_ref(q.p[i].tolist(), q.v[i].tolist(), q.omega[i].tolist(), a[i].tolist(), u_prev[i].tolist())
            assert out.reward[i].item() == pytest.approx(DT * r, rel=1e-10, abs=1e-13)
        if k == 0:
            # with the 0.03 s delay the state of step 0 does not depend on this action: only the action
            # terms do, d r / du = -(0.5 + 0.01) dH(u - u_hover) (u_prev = u_hover)
            (g,) = torch.autograd.grad(out.reward.sum(), a)
            x = (a - u_hover).detach()
            dH = torch.where(x.norm(dim=-1, keepdim=True) <= 1.0, x, x / x.norm(dim=-1, keepdim=True))
            assert torch.allclose(g, -DT * 0.51 * dH, rtol=1e-10, atol=1e-14)
        u_prev = a.detach()
        assert not out.terminated.any() and not out.truncated.any()
    assert torch.equal(task.state.t, torch.full((3,), 2))


def test_actions_are_clipped():
    task = make_task(1, grad="none", delay=0.0, dtype=F64)
    _set_state(task, [[0.0, 0.0, 1.0]])
    big = torch.tensor([[1000.0, 100.0, -100.0, 50.0]], dtype=F64)
    out = task.step(big, auto_reset=False)
    u = task.state.u_hist[0, 0]
    assert torch.allclose(u, torch.tensor([70.0, 6.0, -6.0, 4.0], dtype=F64))
    r = reward_rate_ref(out.next_quad.p[0].tolist(), out.next_quad.v[0].tolist(), out.next_quad.omega[0].tolist(),
                        u.tolist(), task.u_hover.tolist())
    assert out.reward.item() == pytest.approx(DT * r, rel=1e-10)


def test_crash_terminates_and_adds_detached_cost_once():
    task = make_task(3, grad="simple", delay=0.03, dtype=F64, randomize=True)
    _set_state(task, [[0.0, 0.0, 0.002], [4.999, 0.0, 1.0], [0.0, 0.0, 1.0]],
               v=[[0.0, 0.0, -1.0], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    a = (task.u_hover + torch.tensor([0.5, 0.2, 0.0, 0.0], dtype=F64)).expand(3, 4).clone().requires_grad_()
    out = task.step(a, auto_reset=True)
    assert out.terminated.tolist() == [True, True, False]
    assert not out.truncated.any()
    q = out.next_quad.detach()
    assert float(q.p[0, 2]) < 0.0 and float(q.p[1, 0]) > 5.0
    q = out.next_quad
    for i in range(3):
        r = reward_rate_ref(q.p[i].tolist(), q.v[i].tolist(), q.omega[i].tolist(), a[i].tolist(), task.u_hover.tolist())
        time_left = (150 - 1) * DT if i < 2 else 0.0
        assert out.reward[i].item() == pytest.approx(DT * r + r * time_left, rel=1e-10)
    # the crash cost carries no gradient: all three rows have the same d reward / d action
    (g,) = torch.autograd.grad(out.reward.sum(), a)
    assert torch.allclose(g[0], g[2]) and torch.allclose(g[1], g[2]) and g.abs().sum() > 0
    # the crashed rows started a new episode (t = 0, inside the box), the other kept going
    assert task.state.t.tolist() == [0, 0, 1]
    p = task.state.quad.p
    assert ((p[:2] >= task.box_low + 0.5) & (p[:2] <= task.box_high - 0.5)).all()
    # ... so the next step carries no crash cost any more
    out2 = task.step(task.u_hover.expand(3, 4).clone(), auto_reset=True)
    assert not out2.terminated[:2].any()
    assert (out2.reward[:2].abs() < 2 * DT * 10).all()


def test_crash_on_leaving_box_top():
    task = make_task(1, grad="none", delay=0.0, dtype=F64)
    _set_state(task, [[0.0, 0.0, 2.999]], v=[[0.0, 0.0, 3.0]])
    out = task.step(task.u_hover.expand(1, 4).clone(), auto_reset=False)
    assert out.terminated.tolist() == [True]


def test_truncation_at_episode_steps_and_auto_reset():
    task = make_task(2, grad="none", delay=0.03)
    assert task.episode_steps == 150
    _set_state(task, [[0.0, 0.0, 1.0], [1.0, 1.0, 1.5]])
    hover = task.u_hover.expand(2, 4).clone()
    for k in range(149):
        out = task.step(hover, auto_reset=True)
        assert not out.truncated.any() and not out.terminated.any()
    assert task.state.t.tolist() == [149, 149]
    out = task.step(hover, auto_reset=True)
    assert out.truncated.tolist() == [True, True] and not out.terminated.any()
    assert task.state.t.tolist() == [0, 0]
    # the returned observation is that of the new episode
    assert torch.allclose(out.obs, task.observe(task.state))
    assert not torch.allclose(task.state.quad.p, out.next_quad.p)
    assert torch.allclose(out.next_quad.p, torch.tensor([[0.0, 0.0, 1.0], [1.0, 1.0, 1.5]]), atol=1e-3)


def test_truncation_without_auto_reset_keeps_state():
    task = make_task(2, grad="none", delay=0.03)
    _set_state(task, [[0.0, 0.0, 1.0], [1.0, 1.0, 1.5]])
    task.state = task.state._replace(t=torch.tensor([148, 10]))
    hover = task.u_hover.expand(2, 4).clone()
    out = task.step(hover, auto_reset=False)
    assert out.truncated.tolist() == [False, False]
    out = task.step(hover, auto_reset=False)
    assert out.truncated.tolist() == [True, False]
    assert task.state.t.tolist() == [150, 12]


# ------------------------------------------------------------------------------- resets
@pytest.mark.parametrize("init,tilt,vel,omega", [("default", 0.1, 0.1, 0.1), ("throw", 0.3, 2.0, 2.0)])
def test_reset_distribution_bounds(init, tilt, vel, omega):
    task = make_task(1, grad="none", randomize=True, dtype=F64)
    n = 4000
    s = task.sample_initial(n=n, init=init)
    q = s.quad
    lo, hi = task.box_low + 0.5, task.box_high - 0.5
    assert ((q.p >= lo) & (q.p <= hi)).all()
    assert torch.allclose(q.p.amin(0), lo, atol=0.05) and torch.allclose(q.p.amax(0), hi, atol=0.05)
    eye = torch.eye(3, dtype=F64)
    assert torch.allclose(q.R @ q.R.transpose(-1, -2), eye.expand(n, 3, 3), atol=1e-12)
    rpy = matrix_to_euler_zyx(q.R)
    bound = tilt * math.pi
    assert (rpy[:, :2].abs() <= bound + 1e-9).all()
    assert (rpy[:, :2].abs().amax(0) > 0.95 * bound).all()
    assert rpy[:, 2].abs().max() > 0.95 * math.pi
    assert q.v.std().item() == pytest.approx(vel, rel=0.05)
    assert q.omega.std().item() == pytest.approx(omega, rel=0.05)
    assert torch.allclose(q.motor, torch.full((n, 4), math.sqrt(0.2 * 9.81 / (4 * 2e-7)), dtype=F64))
    assert torch.equal(q.acc, torch.zeros(n, 3, dtype=F64))
    assert torch.equal(s.t, torch.zeros(n, dtype=torch.long))
    assert torch.equal(s.u_hist, task.u_hover.expand(n, task.history, 4))
    assert ((s.thrust_scale >= 0.95) & (s.thrust_scale <= 1.05)).all()
    assert ((s.drag_scale >= 0.5) & (s.drag_scale <= 1.5)).all()
    assert s.thrust_scale.max() - s.thrust_scale.min() > 0.09
    assert (s.drag_scale.amax(0) - s.drag_scale.amin(0) > 0.9).all()


def test_reset_without_randomization_is_nominal():
    task = make_task(1, grad="none", randomize=False)
    s = task.sample_initial(n=500)
    assert torch.equal(s.thrust_scale, torch.ones(500, 1))
    assert torch.equal(s.drag_scale, torch.ones(500, 3))


def test_task_init_from_config():
    task = make_task(1, grad="none", task_overrides={"init": "throw"})
    s = task.sample_initial(n=3000)
    assert s.quad.v.std().item() == pytest.approx(2.0, rel=0.1)


def test_init_mix_draws_each_episode_from_one_distribution():
    task = make_task(1, grad="none", dtype=F64,
                     task_overrides={"init": "mix", "init_mix": {"default": 0.25, "throw": 0.75}})
    n = 8000
    s = task.sample_initial(n=n)
    speed = s.quad.v.norm(dim=-1)
    # default: |v| ~ 0.1 chi(3) (below 0.6 with probability 1 - 1e-6); throw: 2 chi(3) (above 0.6 w.p. 0.99)
    throw_share = (speed > 0.6).double().mean().item()
    assert throw_share == pytest.approx(0.75 * 0.99, abs=0.02)
    tilt_bound = 0.1 * math.pi
    rpy = matrix_to_euler_zyx(s.quad.R)
    calm = speed < 0.3
    assert (rpy[calm, :2].abs() <= tilt_bound + 1e-9).float().mean() > 0.99   # default rows keep the default tilt
    # all weight on one distribution is that distribution
    only = make_task(1, grad="none", dtype=F64, task_overrides={"init": "mix", "init_mix": {"default": 1.0}})
    assert only.sample_initial(n=n).quad.v.std().item() == pytest.approx(0.1, rel=0.05)


def test_pure_distributions_keep_their_random_stream():
    """Adding the mixture must not change what the default and throw draws were before it."""
    task = make_task(1, grad="none", dtype=F64, seed=3)
    task.seed(3)
    u = torch.rand(6, 10, generator=torch.Generator().manual_seed(3), dtype=F64)
    p = task.sample_initial(n=6, init="default").quad.p
    lo, hi = task.box_low + 0.5, task.box_high - 0.5
    torch.testing.assert_close(p, lo + (hi - lo) * u[:, 0:3])


@pytest.mark.parametrize("mix,key", [({"default": -1.0}, "task.init_mix.default"), ({"drop": 1.0}, "task.init_mix.drop"),
                                     ({"default": 0.0, "throw": 0.0}, "task.init_mix")])
def test_init_mix_validation(mix, key):
    with pytest.raises(ConfigError) as e:
        make_task(1, grad="none", task_overrides={"init": "mix", "init_mix": mix})
    assert e.value.key == key


def test_auto_reset_draws_from_the_mix():
    task = make_task(64, grad="none", task_overrides={"init": "mix", "init_mix": {"throw": 1.0}, "episode_steps": 2})
    task.step(task.u_hover.expand(64, 4).clone())
    out = task.step(task.u_hover.expand(64, 4).clone())
    assert out.truncated.any() or out.terminated.any()
    assert task.state.quad.v.std().item() > 1.0             # every fresh episode is a throw


def _rollout(task: HoverTask, steps: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    obs = [task.observe(task.state)]
    for _ in range(steps):
        a = task.u_hover + torch.randn(task.num_envs, 4, generator=gen, dtype=task.dtype) * torch.tensor([3.0, 2.0, 2.0, 1.0])
        out = task.step(a, auto_reset=True)
        obs += [out.obs, out.reward, task.state.thrust_scale]
    return obs


def test_same_seed_same_rollout_different_seed_differs():
    a = _rollout(make_task(4, grad="none", randomize=True, seed=7, task_overrides={"init": "throw"}), 25)
    b = _rollout(make_task(4, grad="none", randomize=True, seed=7, task_overrides={"init": "throw"}), 25)
    c = _rollout(make_task(4, grad="none", randomize=True, seed=8, task_overrides={"init": "throw"}), 25)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not torch.equal(a[0], c[0])
    assert not all(torch.equal(x, y) for x, y in zip(a, c))


def test_seed_method_reproduces_initial_states():
    task = make_task(3, grad="none", randomize=True)
    task.seed(123)
    s1 = task.sample_initial()
    task.seed(123)
    s2 = task.sample_initial()
    assert torch.equal(s1.quad.p, s2.quad.p) and torch.equal(s1.drag_scale, s2.drag_scale)


@pytest.mark.parametrize("grad", ["simple", "lagged", "full"])
def test_partial_reset_keeps_autograd_history(grad):
    task = make_task(3, grad=grad, delay=0.0, dtype=F64)
    _set_state(task, [[0.0, 0.0, 1.0], [0.5, 0.5, 1.2], [-0.5, 0.2, 0.8]])
    a0 = (task.u_hover + torch.tensor([1.0, 0.3, -0.2, 0.1], dtype=F64)).expand(3, 4).clone().requires_grad_()
    task.step(a0, auto_reset=False)
    task.reset(mask=torch.tensor([True, False, False]))
    assert task.state.t.tolist() == [0, 1, 1]
    out = task.step(task.u_hover.expand(3, 4).clone(), auto_reset=False)
    (g,) = torch.autograd.grad(out.reward.sum(), a0, retain_graph=True)
    assert torch.isfinite(g).all()
    assert torch.count_nonzero(g[0]) == 0            # the reset row forgot its past
    assert (g[1:].abs().sum(-1) > 0).all()           # the other rows still reach their actions
    # the position of the kept rows depends on a0 through the dynamics (not only via u_prev)
    (gp,) = torch.autograd.grad(out.next_quad.p[1:].sum(), a0)
    assert gp[1:].abs().sum() > 0


def test_detach_cuts_history():
    task = make_task(2, grad="simple", delay=0.0, dtype=F64)
    a = task.u_hover.expand(2, 4).clone().requires_grad_()
    task.step(a, auto_reset=False)
    assert task.state.quad.p.requires_grad
    task.detach_()
    assert not task.state.quad.p.requires_grad and not task.state.u_hist.requires_grad


def test_grad_none_builds_no_graph():
    task = make_task(2, grad="none", delay=0.03)
    a = (task.u_hover + 1.0).expand(2, 4).clone().requires_grad_()
    out = task.step(a, auto_reset=False)
    assert not out.reward.requires_grad and not out.obs.requires_grad
    assert not task.state.quad.p.requires_grad and not task.state.u_hist.requires_grad


def test_given_reset_state_validation():
    task = make_task(2, grad="none")
    with pytest.raises(NonFiniteError):
        task.state_from(torch.tensor([[0.0, 0.0, float("nan")], [0.0, 0.0, 1.0]]), torch.eye(3).expand(2, 3, 3))
    with pytest.raises(ValueError, match="R"):
        task.state_from(torch.zeros(2, 3), 2.0 * torch.eye(3).expand(2, 3, 3))


# ------------------------------------------------------------------------------- observations
def test_observation_dims():
    for obs, dim in (("state", 27), ("features", 82)):
        task = make_task(2, obs=obs, grad="none")
        assert task.obs_dim == dim
        assert task.observe(task.state).shape == (2, dim)
        out = task.step(task.u_hover.expand(2, 4).clone())
        assert out.obs.shape == (2, dim)


def test_state_observation_scaling():
    task = make_task(2, obs="state", grad="none", delay=0.0, dtype=F64)
    R1 = rot_z(0.4)
    p = torch.tensor([[0.0, 0.0, 1.5], [5.0, -5.0, 3.0]], dtype=F64)
    v = torch.tensor([[10.0, -5.0, 0.0], [0.0, 1.0, -20.0]], dtype=F64)
    task.reset(state=task.state_from(p, torch.stack((torch.eye(3, dtype=F64), R1)), v))
    obs = task.observe(task.state)
    c_lo, c_hi = 4 * 2e-7 * 150 ** 2 / 0.2, 4 * 3.5 / 0.2
    c_hover = 2 * (9.81 - c_lo) / (c_hi - c_lo) - 1
    hover_scaled = [c_hover, 0.0, 0.0, 0.0]
    exp0 = [0.0, 0.0, 0.0] + torch.eye(3, dtype=F64).flatten().tolist() + [1.0, -0.5, 0.0] + hover_scaled * 3
    exp1 = [1.0, -1.0, 1.0] + R1.flatten().tolist() + [0.0, 0.1, -2.0] + hover_scaled * 3
    assert torch.allclose(obs, torch.tensor([exp0, exp1], dtype=F64), atol=1e-12)
    # after a step the newest action comes first, scaled by the action bounds
    a = torch.tensor([[c_hi, 6.0, -6.0, 0.0], [c_lo, -3.0, 3.0, 2.0]], dtype=F64)
    out = task.step(a, auto_reset=False)
    assert torch.allclose(out.obs[:, 15:19], torch.tensor([[1.0, 1.0, -1.0, 0.0], [-1.0, -0.5, 0.5, 0.5]], dtype=F64),
                          atol=1e-12)
    assert torch.allclose(out.obs[:, 19:27], torch.tensor([hover_scaled * 2] * 2, dtype=F64), atol=1e-12)
    q = out.next_quad
    assert torch.allclose(out.obs[:, :3], 2 * (q.p - task.box_low) / (task.box_high - task.box_low) - 1, atol=1e-12)
    assert torch.allclose(out.obs[:, 3:12], q.R.reshape(2, 9), atol=1e-12)
    assert torch.allclose(out.obs[:, 12:15], q.v / 10.0, atol=1e-12)


def test_feature_observation_values():
    cam = load_group("camera", "example")
    feats = load_group("task", "hover")["features"]
    task = make_task(1, obs="features", grad="none", delay=0.05, dtype=F64, task_overrides={"feature_history": "frames"})
    p = torch.tensor([[0.1, -0.2, 1.0]], dtype=F64)
    R = rot_z(0.3).unsqueeze(0)
    task.reset(state=task.state_from(p, R))

    def expected(p, R):
        out = []
        for x, y in feats:
            u, v, ok = ds_project_ref(world_to_camera_ref([x, y, 0.0], p, R, cam), cam)
            assert ok
            out += [u / 1280 * 2 - 1, v / 1280 * 2 - 1]
        return torch.tensor(out, dtype=F64)

    obs = task.observe(task.state)[0]
    f0 = expected(p[0], R[0])
    assert (f0 != -1.0).all()                               # all 7 features visible from here
    assert torch.allclose(obs[:70], f0.repeat(5), atol=1e-10)   # 5 identical frames after a reset
    out = task.step(task.u_hover.expand(1, 4).clone() + torch.tensor([[2.0, 1.0, 0.0, 0.0]], dtype=F64),
                    auto_reset=False)
    q = out.next_quad
    f1 = expected(q.p[0], q.R[0])
    assert torch.allclose(out.obs[0, :14], f1, atol=1e-10)
    assert torch.allclose(out.obs[0, 14:70], f0.repeat(4), atol=1e-10)
    assert torch.allclose(out.obs[0, 70:74], task.scale_actions(task.state.u_hist[:, 0])[0], atol=1e-12)


def test_feature_history_differences():
    """``differences``: newest frame, then gain * (frame_k - frame_k+1); actions untouched."""
    kw = dict(obs="features", grad="none", delay=0.05, dtype=F64, seed=3)
    frames = make_task(2, **kw, task_overrides={"feature_history": "frames"})
    diffs = make_task(2, **kw, task_overrides={"feature_history": "differences", "feature_difference_gain": 10.0})
    assert diffs.feature_history == "differences" and frames.observation_mix() is None
    a = frames.u_hover.expand(2, 4) + torch.tensor([[1.0, 0.5, -0.5, 0.2], [-1.0, -0.3, 0.4, 0.0]], dtype=F64)
    for _ in range(4):                      # fill the history with distinct frames
        o_f = frames.step(a, auto_reset=False).obs
        o_d = diffs.step(a, auto_reset=False).obs
    f = o_f[:, :70].reshape(2, 5, 14)
    assert torch.allclose(o_d[:, :14], f[:, 0], atol=1e-12)
    assert torch.allclose(o_d[:, 14:70].reshape(2, 4, 14), 10.0 * (f[:, :-1] - f[:, 1:]), atol=1e-10)
    assert torch.allclose(o_d[:, 70:], o_f[:, 70:], atol=1e-12)
    assert (o_d[:, 14:70].abs() > 1e-4).any()
    with pytest.raises(ConfigError) as e:
        make_task(1, obs="features", grad="none", task_overrides={"feature_history": "deltas"})
    assert e.value.key == "task.feature_history"


@pytest.mark.parametrize("obs", ["state", "features"])
def test_the_observation_encoder_is_what_the_task_observes_through(obs):
    """One object maps the raw observation to the policy's (affine, then the history mix): the task
    observes through it and it inverts exactly."""
    task = make_task(3, obs=obs, grad="none", delay=0.05, dtype=F64, seed=2)
    a = task.u_hover.expand(3, 4) + torch.tensor([[1.0, 0.5, -0.5, 0.2]], dtype=F64)
    for _ in range(3):
        task.step(a, auto_reset=False)
    raw = task.raw_observation(task.state)
    enc = task.encoder
    assert enc.dim == task.obs_dim and (enc.mix is None) == (obs == "state")
    assert torch.equal(task.observe(task.state), enc(raw))
    torch.testing.assert_close(enc.to_raw(enc(raw)), raw, atol=1e-10, rtol=0)


@pytest.mark.parametrize("mode", ["project", "mask"])
def test_feature_observation_finite_when_upside_down(mode):
    task = make_task(2, obs="features", grad="simple", delay=0.05, cam_overrides={"out_of_view": mode},
                     task_overrides={"feature_history": "frames"})
    p = torch.tensor([[0.0, 0.0, 1.0], [0.5, 0.5, 0.0]])
    R = torch.stack((torch.diag(torch.tensor([1.0, -1.0, -1.0])), torch.eye(3)))
    task.reset(state=task.state_from(p, R))
    a = task.u_hover.expand(2, 4).clone().requires_grad_()
    out = task.step(a, auto_reset=False)
    assert torch.isfinite(out.obs).all()
    if mode == "mask":
        assert torch.equal(out.obs[0, :70], torch.full((70,), -1.0))
    else:
        assert (out.obs[0, :70].abs() < 2.2).all() and (out.obs[0, :70] != -1.0).all()
    (g,) = torch.autograd.grad(out.obs.sum() + out.reward.sum(), a)
    assert torch.isfinite(g).all()


@pytest.mark.parametrize("mode", ["project", "mask"])
def test_off_image_features_in_the_observation(mode):
    """From a far corner of the initial box the pattern is off the image. ``project`` keeps the
    projection (different for different positions, with a gradient to the action), ``mask``
    shows (-1, -1) and no gradient."""
    task = make_task(2, obs="features", grad="simple", delay=0.0, dtype=F64, cam_overrides={"out_of_view": mode},
                     task_overrides={"feature_history": "frames"})
    p = torch.tensor([[-4.5, -4.5, 0.5], [-4.0, -4.5, 0.5]], dtype=F64)
    task.reset(state=task.state_from(p, torch.eye(3, dtype=F64).expand(2, 3, 3)))
    _, valid = task.camera.observe(task.feature_points, p, torch.eye(3, dtype=F64).expand(2, 3, 3))
    assert not valid.any()
    a = task.u_hover.expand(2, 4).clone() + torch.tensor([0.0, 0.5, 0.5, 0.0], dtype=F64)
    a.requires_grad_()
    out = task.step(a, auto_reset=False)
    feats = out.obs[:, :14]
    (g,) = torch.autograd.grad(feats.sum(), a)
    if mode == "mask":
        assert torch.equal(feats, torch.full_like(feats, -1.0)) and torch.count_nonzero(g) == 0
    else:
        assert (feats[0] - feats[1]).abs().max() > 0.01 and torch.count_nonzero(g) > 0


# ------------------------------------------------------------------------------- bad input / config
def test_non_finite_action_raises():
    task = make_task(2, grad="simple")
    for bad in (float("nan"), float("inf"), -float("inf")):
        a = task.u_hover.expand(2, 4).clone()
        a[1, 2] = bad
        with pytest.raises(NonFiniteError, match="action"):
            task.step(a)


def test_wrong_action_shape_or_dtype_raises():
    task = make_task(2, grad="simple")
    with pytest.raises(ValueError, match="action"):
        task.step(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="action"):
        task.step(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="action"):
        task.step(torch.zeros(2, 4, dtype=F64))


@pytest.mark.parametrize("kwargs,key", [
    (dict(obs="pixels"), "obs"),
    (dict(grad="exact"), "grad"),
    (dict(delay=0.0305), "task.delay"),
    (dict(delay=-0.01), "task.delay"),
    (dict(num_envs=0), "num_envs"),
    (dict(dtype=torch.float16), "dtype"),
])
def test_invalid_task_arguments(kwargs, key):
    args = dict(num_envs=2, obs="state", grad="simple", delay=0.03)
    args.update(kwargs)
    with pytest.raises(ConfigError) as e:
        HoverTask(load_group("task", "hover"), load_group("quadrotor", "example"), load_group("camera", "example"),
                  **args)
    assert e.value.key == key
    assert key in str(e.value)


@pytest.mark.parametrize("group,change,key", [
    ("quadrotor", {"mass": -0.2}, "quadrotor.mass"),
    ("quadrotor", {"inertia": [1e-4, 1e-4]}, "quadrotor.inertia"),
    ("quadrotor", {"thrust_max": 0.1}, "quadrotor.thrust_max"),
    ("quadrotor", {"motor_speed_min": 5000.0}, "quadrotor.motor_speed_min"),
    ("quadrotor", {"rate_limits": [6.0, 0.0, 4.0]}, "quadrotor.rate_limits"),
    ("quadrotor", {"rate_limits": [6.0, 6.0]}, "quadrotor.rate_limits"),
    ("task", {"sim_dt": 0.003}, "task.dt"),
    ("task", {"init": "drop"}, "task.init"),
    ("task", {"goal": [0.0, 0.0, 5.0]}, "task.goal"),
    ("task", {"episode_steps": 0}, "task.episode_steps"),
])
def test_invalid_configs_name_the_key(group, change, key):
    task_cfg = load_group("task", "hover")
    quad_cfg = load_group("quadrotor", "example")
    (task_cfg if group == "task" else quad_cfg).update(change)
    with pytest.raises(ConfigError) as e:
        HoverTask(task_cfg, quad_cfg, load_group("camera", "example"), 2, delay=0.03)
    assert e.value.key == key
    assert str(e.value).startswith(key)


def test_huber_ref_sanity():
    assert huber_ref([0.6, 0.8]) == pytest.approx(0.5) and huber_ref([3, 4]) == pytest.approx(4.5)


def test_task_full_gradient_gradcheck():
    """Two control steps of HoverTask(grad="full") against finite differences (float64, 5 ms sub-steps,
    delay 0.01 s = two sub-intervals per step, near-hover actions so that no clipping is active)."""
    task = make_task(2, grad="full", delay=0.01, dtype=F64, task_overrides={"sim_dt": 0.005})
    assert task.schedule.lags == (1, 0) and task.schedule.substeps == (2, 2)
    p0 = torch.tensor([[0.1, -0.2, 1.1], [0.5, 0.3, 0.9]], dtype=F64)
    R0 = torch.stack((rot_z(0.3), rot_z(-1.0)))
    v0 = torch.tensor([[0.3, -0.2, 0.1], [-0.4, 0.2, 0.3]], dtype=F64)
    w0 = torch.tensor([[0.2, -0.1, 0.3], [0.1, 0.2, -0.2]], dtype=F64)
    start = task.state_from(p0, R0, v0, w0)
    gen = torch.Generator().manual_seed(4)
    a = task.u_hover + torch.tensor([0.5, 0.3, 0.3, 0.3], dtype=F64) * torch.randn(2, 2, 4, generator=gen, dtype=F64)

    def two_steps(a):
        task.reset(state=start)
        outs = [task.step(a[:, k], auto_reset=False) for k in range(2)]
        return torch.cat([torch.cat((o.reward.unsqueeze(-1), o.obs[:, :15]), dim=-1) for o in outs], dim=-1)

    assert torch.autograd.gradcheck(two_steps, (a.requires_grad_(),), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_snapshot_from_before_the_ref_field_unpickles_and_restores():
    """Checkpoints of earlier versions pickled a six-field TaskState: they must load and resume."""
    import io
    import pickle

    from quadtorch.tasks.hover import TaskState

    task = make_task(num_envs=3)
    snap = task.state_snapshot()
    old = TaskState.__new__(TaskState, *snap[:6])          # what unpickling an old snapshot calls
    restored = pickle.loads(pickle.dumps(old))
    assert restored.ref is None
    other = make_task(num_envs=3)
    other.restore_state(restored)
    assert torch.equal(other.state.quad.p, snap.quad.p)
    assert other.state.ref.shape == snap.ref.shape
    buf = io.BytesIO()
    torch.save({"s": old}, buf)
    buf.seek(0)
    assert torch.load(buf, weights_only=False)["s"].ref is None


# ------------------------------------------------------------------ the pure interface
def _states_equal(a, b) -> bool:
    from quadtorch.tasks.hover import map_state
    same = []
    map_state(lambda x, y: same.append(torch.equal(x, y)) or x, a, b)
    return all(same)


def test_the_task_holds_no_state_and_reset_and_step_change_nothing_in_it():
    env = make_task(num_envs=3, obs="features", randomize=True)
    task = env.task
    assert not any(hasattr(task, k) for k in ("state", "generator", "compiled"))
    before = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in vars(task).items()}
    s = task.reset(torch.Generator().manual_seed(0))
    for _ in range(3):
        s, _ = task.step(s, task.u_hover.expand(3, 4).clone(), torch.Generator().manual_seed(1))
    assert set(vars(task)) == set(before)
    for k, v in vars(task).items():
        assert torch.equal(v, before[k]) if isinstance(v, torch.Tensor) else v is before[k], k
    # the stateful batch forwards the task's attributes, and its stepper is the task's step
    assert env.obs_dim == task.obs_dim and env.u_hover is task.u_hover and not env.compiled
    s0 = task.reset(torch.Generator().manual_seed(2))
    a, out_a = Stepper(task).step(s0, task.u_hover.expand(3, 4).clone(), torch.Generator().manual_seed(4))
    b, out_b = task.step(s0, task.u_hover.expand(3, 4).clone(), torch.Generator().manual_seed(4))
    assert _states_equal(a, b) and torch.equal(out_a.obs, out_b.obs)


def test_a_window_start_carries_the_grad_flags_of_later_steps_and_changes_no_gradient():
    """BPTT's compiled step sees one requires_grad pattern (dynamo guards on it): the window's start
    gets the flags a step's output has; values and the action gradients stay the same."""
    from quadtorch.tasks.runner import requires_grad_flags, with_requires_grad
    task = make_task(num_envs=3, obs="features", grad="lagged").task
    s0 = task.reset(torch.Generator().manual_seed(0))
    u = (task.u_hover.expand(3, 4) + 0.1).requires_grad_()
    s1, _ = task.step(s0, u, None, "lagged")
    flags = requires_grad_flags(s1)
    assert any(flags) and not all(flags) and not any(requires_grad_flags(s0))
    marked = with_requires_grad(s0, flags)
    assert requires_grad_flags(marked) == flags and _states_equal(marked, s0)
    grads = []
    for start in (s0, marked):
        a = u.detach().clone().requires_grad_()
        s, out = task.step(start, a, None, "lagged")
        (out.reward.sum() + task.step(s, a * 1.01, None, "lagged")[1].reward.sum()).backward()
        grads.append(a.grad)
    assert torch.equal(grads[0], grads[1])


def test_episode_generator_starts_where_a_stateful_batch_stands():
    """A loop's generator (BPTT, DAgger, pretraining) continues the stream a :class:`TaskEnv` of the same
    seed continues after its first reset: seeded runs keep their episodes."""
    env = make_task(num_envs=5, randomize=True, seed=11)
    g = episode_generator(env.task, 11)
    assert torch.equal(g.get_state(), env.generator.get_state())


def test_initial_state_is_pure_and_seeded_by_its_generator():
    task = make_task(num_envs=4, randomize=True)
    before, rng = task.state, task.generator.get_state()
    a = task.task.reset(torch.Generator().manual_seed(3))
    b = task.task.reset(torch.Generator().manual_seed(3), init="throw")
    c = task.task.reset(torch.Generator().manual_seed(3), n=7)
    assert task.state is before and torch.equal(task.generator.get_state(), rng)
    assert _states_equal(a, task.task.reset(torch.Generator().manual_seed(3)))
    assert not torch.equal(a.quad.v, b.quad.v)
    assert c.quad.p.shape == (7, 3)
    with pytest.raises(ConfigError, match="init"):
        task.task.reset(torch.Generator(), init="sideways")


def test_transition_is_pure_and_matches_the_stateful_step():
    task = make_task(num_envs=3)
    s0 = task.task.reset(torch.Generator().manual_seed(1))
    u = task.u_hover.expand(3, 4).clone() + 0.1
    s1, out = task.task.step(s0, u)                       # no generator: no reset
    assert task.state is not s1 and int(s1.t.max()) == 1
    task.reset(state=s0)
    ref = task.step(u, auto_reset=False)
    assert _states_equal(task.state, s1)
    assert torch.equal(ref.obs, out.obs) and torch.equal(ref.reward, out.reward)
    with pytest.raises(ValueError, match="action"):
        task.task.step(s0, u[:2])


def test_transition_auto_resets_from_the_given_generator_only():
    task = make_task(num_envs=2, task_overrides={"episode_steps": 2})
    s0, _ = task.task.step(task.task.reset(torch.Generator().manual_seed(1)), task.u_hover.expand(2, 4).clone())
    u = task.u_hover.expand(2, 4).clone()
    rng = task.generator.get_state()
    s1, out = task.task.step(s0, u, torch.Generator().manual_seed(9))
    assert bool(out.truncated.all()) and int(s1.t.max()) == 0      # every episode ended and restarted
    s1b, _ = task.task.step(s0, u, torch.Generator().manual_seed(9))
    assert _states_equal(s1, s1b)
    assert torch.equal(task.generator.get_state(), rng)              # the task's own stream untouched
    s2, _ = task.task.step(s0, u)
    assert int(s2.t.min()) == 2                                      # without one: left where it ended


def test_bptt_holds_its_own_state_and_generator():
    from quadtorch.algorithms.bptt import BPTT
    from quadtorch.config import load_config
    from quadtorch.training import build_policy

    cfg = load_config(["algo=bptt", "obs=features", "compile=false", "num_envs=3", "algo.window=2",
                       "task.episode_steps=4", "policy.hidden=[8]"])
    env = make_task(num_envs=3, obs="features", grad="lagged")
    task = env.task
    algo = BPTT(cfg, task, build_policy(cfg, task))
    state, rng = env.state, env.generator.get_state()
    algo.train_iteration(0)
    assert env.state is state and torch.equal(env.generator.get_state(), rng)
    assert int(algo.state.t.max()) == 2
    snap = algo.state_dict()
    assert "task_state" in snap                       # the next window continues these episodes
    algo.train_iteration(1)
    assert int(algo.state.t.max()) == 4


def test_rate_limits_are_the_vehicles_and_old_configs_still_load():
    task_cfg, quad_cfg = load_group("task", "hover"), load_group("quadrotor", "example")
    assert "action" not in task_cfg
    quad_cfg["rate_limits"] = [3.0, 2.0, 1.0]
    task = HoverTask(task_cfg, quad_cfg, None, 2, delay=0.03)
    assert task.action_high[1:].tolist() == [3.0, 2.0, 1.0] and task.action_low[1:].tolist() == [-3.0, -2.0, -1.0]
    del quad_cfg["rate_limits"]                        # a config stored by an earlier version
    task_cfg["action"] = {"rate_limits": [6.0, 6.0, 4.0]}
    old = HoverTask(task_cfg, quad_cfg, None, 2, delay=0.03)
    assert old.action_high[1:].tolist() == [6.0, 6.0, 4.0]


# ---------------------------------------------------------------- rollout: many steps in one call
def _step_by_step(env, steps: int, policy=None, action=None):
    """The steps of a rollout one call each: the last observation, the summed rewards and the ended episodes."""
    reward = torch.zeros(env.num_envs)
    terminated = truncated = torch.zeros(env.num_envs, dtype=torch.int64)
    for _ in range(steps):
        out = env.step(policy(env.task.observe(env.state)) if policy is not None else action)
        reward = reward + out.reward
        terminated, truncated = terminated + out.terminated.long(), truncated + out.truncated.long()
    return out.obs, reward, terminated, truncated


@pytest.mark.parametrize("obs, overrides", [
    ("state", {"noise": {"position": 0.01}}),
    ("features", {"noise": {"pixel": 1.0, "dropout": 0.1}, "wind": {"force_std": 0.05, "gust_std": 0.05}}),
])
def test_rollout_is_stepping_one_by_one(obs, overrides):
    """Eagerly, a rollout gives the states, observations, rewards and resets of as many single
    steps from the same generator, bit for bit (noise, gusts and resets included)."""
    torch.manual_seed(0)
    a, b = (make_task(num_envs=5, obs=obs, randomize=True, task_overrides=overrides, seed=3) for _ in range(2))
    for env in (a, b):
        env.episode_steps = 7                 # several resets inside the rollout
    policy = MLPPolicy(a.obs_dim, [16], a.u_hover)
    with torch.no_grad():
        want_obs, want_reward, want_terminated, want_truncated = _step_by_step(a, 20, policy)
        got_obs, record = b.rollout(20, policy)
    assert torch.equal(got_obs, want_obs) and torch.equal(record.reward, want_reward)
    assert torch.equal(record.terminated, want_terminated) and torch.equal(record.truncated, want_truncated)
    assert (want_terminated + want_truncated).sum() >= 10
    for x, y in zip(tree_flatten(a.state)[0], tree_flatten(b.state)[0]):
        assert (x is None and y is None) or torch.equal(x, y)
    assert torch.equal(a.generator.get_state(), b.generator.get_state())


def test_compiled_rollout_agrees_with_the_eager_one():
    """Compiled, the loop is one graph (the policy inside, its products of 3 rows as inductor's own
    loops on the CPU); its values are the eager ones to float rounding."""
    from torch._dynamo.utils import counters
    torch.manual_seed(0)
    eager, compiled = make_task(num_envs=3, grad="none", seed=1), make_task(num_envs=3, grad="none", seed=1, compile=True)
    for env in (eager, compiled):
        env.episode_steps = 6
    policy = MLPPolicy(eager.obs_dim, [16], eager.u_hover)
    before = dict(counters["inductor"])
    with torch.no_grad():
        want_obs, want = eager.rollout(15, policy)
        got_obs, got = compiled.rollout(15, policy)
    grew = lambda key: counters["inductor"][key] > before.get(key, 0)
    assert grew("decompose_addmm") or grew("fxgraph_cache_hit")     # a cache hit compiles nothing
    torch.testing.assert_close(got_obs, want_obs, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got.reward, want.reward, rtol=1e-4, atol=1e-6)
    assert torch.equal(got.truncated, want.truncated) and torch.equal(want.truncated, torch.full((3,), 2))


@pytest.mark.parametrize("choice", ["onednn", "blas"])
def test_compiled_rollout_of_a_large_batch_runs_the_policy_op_with_onednn_only(choice, monkeypatch):
    """Without a gradient (the one-call rollout) the policy's ReLU layers run as the native op only
    with oneDNN's products and from ``MLP_MIN_ROWS`` rows on; the rollout's values are the eager
    ones to float rounding either way."""
    if not native.prepare():
        pytest.skip("no C++ compiler builds the native kernels here")
    before = native.products()
    native.use_products(choice)
    try:
        n = native.MLP_MIN_ROWS
        x = torch.randn(n, 6)
        params = tuple(torch.randn(4, 6, requires_grad=True) for _ in range(1))
        with torch.no_grad(), monkeypatch.context() as m:
            m.setattr(torch.compiler, "is_compiling", lambda: True)
            assert native.fused_mlp(x, params) == (choice == "onednn" and native.onednn_products())
            assert not native.fused_mlp(x[:-1], params)
        torch.manual_seed(0)
        eager, compiled = (make_task(num_envs=n, grad="none", seed=1, compile=c) for c in (False, True))
        policy = MLPPolicy(eager.obs_dim, [64, 64], eager.u_hover)
        with torch.no_grad():
            want_obs, want = eager.rollout(12, policy)
            got_obs, got = compiled.rollout(12, policy)
        torch.testing.assert_close(got_obs, want_obs, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(got.reward, want.reward, rtol=1e-4, atol=1e-6)
    finally:
        native.use_products(before)


def test_loops_of_one_or_two_environments_compile_their_kernels_serial(monkeypatch):
    """A one-call loop (rollout or BPTT window) of at most two environments on the CPU is compiled
    with every kernel on one thread (its own torch.compile, keyed by the batch size); larger batches
    and other devices keep inductor's threading, one compile for every size. A window's backward
    loop on the CPU has inductor's C++ wrapper and, at one or two environments, every product of the
    layers' widths decomposed (the weight gradients' outer products) and its long loops threaded
    again; elsewhere inductor's own. Its forward loop has the C++ wrapper too."""
    from quadtorch.tasks import runner
    assert runner._loop_options(torch.device("cpu"), rows=2)["cpp.min_chunk_size"] == runner._CPU_SERIAL_CHUNK
    for device, rows in ((torch.device("cpu"), 3), (torch.device("cpu"), None), (torch.device("cuda"), 1)):
        assert "cpp.min_chunk_size" not in runner._loop_options(device, rows=rows)
    wide = runner._CPU_WINDOW_BACKWARD_PRODUCT_ROWS
    assert runner._backward_options(torch.device("cpu"), 2) == (
        {**runner._CPU_WINDOW_BACKWARD_OPTIONS, "cpp.min_chunk_size": runner._CPU_WINDOW_BACKWARD_CHUNK,
         "post_grad_fusion_options": {"decompose_mm_pass": {"cpu_max_first_dimension_decomposition": wide}}}, wide)
    assert runner._backward_options(torch.device("cpu"), None) == (runner._CPU_WINDOW_BACKWARD_OPTIONS, None)
    assert runner._CPU_WINDOW_BACKWARD_OPTIONS["cpp_wrapper"]
    assert runner._backward_options(torch.device("cuda"), 1) == ({}, None)
    seen = []

    class Compiled(Exception):
        pass

    def spy(fn, dynamic, options, backward=None, product_rows=None, forward=None, frozen=False):   # keeps the options; the loop does not run
        seen.append((fn.__name__, options.get("cpp.min_chunk_size")))
        if fn.__name__ == "_window_loop":
            assert backward["cpp_wrapper"] and product_rows == (wide if options.get("cpp.min_chunk_size") else None)
            assert forward == runner._CPU_WINDOW_BACKWARD_OPTIONS          # the forward loop's C++ wrapper too
            # the policy's weights frozen in the loop at one or two environments, its backward without in-place buffers
            assert frozen == bool(options.get("cpp.min_chunk_size"))
            assert (backward.get("inplace_buffers") is False) == frozen
        else:
            assert backward is None and forward is None and not frozen

        def stop(*args):
            raise Compiled
        return stop
    monkeypatch.setattr(runner, "_compile", spy)
    policy = None
    for n in (1, 1, 2, 3, 5):
        env = make_task(num_envs=n, grad="simple", seed=0, compile=True)
        policy = policy or MLPPolicy(env.obs_dim, [16], env.u_hover)
        with pytest.raises(Compiled):
            env.rollout(2, policy)
        with pytest.raises(Compiled):
            env.stepper.window(env.state, 2, env.generator, policy, "simple")
    serial = runner._CPU_SERIAL_CHUNK
    assert seen == [("_rollout_block", serial), ("_window_loop", serial)] * 3 + [("_rollout_block", None),
                                                                              ("_window_loop", None)] * 2
    seen.clear()          # the last stepper (5 rows, compiled for any size) on batches of 1, 3, 1 and 2 rows
    for n in (1, 3, 1, 2):
        with pytest.raises(Compiled):
            env.stepper.rollout(env.stepper.reset(env.generator, n), 2, env.generator, policy)
    assert seen == [("_rollout_block", serial)] * 2
    assert sorted(env.stepper._blocks, key=str) == [1, 2, None]


def _window_case(compile: bool, grad: str = "simple", envs: int = 4):
    torch.manual_seed(0)
    env = make_task(num_envs=envs, grad=grad, randomize=True, seed=2, compile=compile)
    env.episode_steps = 5                     # resets inside the window: the return stops at each episode's end
    policy = MLPPolicy(env.obs_dim, [16], env.u_hover)
    stepper, task = env.stepper, env.task
    start = with_requires_grad(env.state, later_step_flags(task, env.state, policy, grad))
    cost = lambda p: 0.1 * p.square().sum(-1)
    return env, policy, stepper, start, cost


def _window_grads(policy, ret):
    (-ret.mean()).backward()
    grads = [q.grad.clone() for q in policy.parameters()]
    for q in policy.parameters():
        q.grad = None
    return grads


@pytest.mark.parametrize("grad", ["simple", pytest.param("full", marks=pytest.mark.slow)])
def test_window_loop_gives_the_returns_and_gradients_of_single_steps(grad):
    """The BPTT window's loop (Stepper.window, compiled: one while_loop, its backward another) has
    the returns and final state of single steps bit for bit when run eagerly, and their policy
    gradients to rounding (the loop's backward sums the steps' parameter gradients in another order)."""
    env, policy, stepper, start, cost = _window_case(compile=False, grad=grad)
    g = env.generator.get_state()
    want_state, want = stepper.window(start, 8, env.generator, policy, grad, cost)      # eager: single steps
    want_grads = _window_grads(policy, want)
    after = env.generator.get_state()
    env.generator.set_state(g)
    draws = stepper._draws(4, 8, env.generator)
    got_state, got, bad = stepper._window_loop(start, 8, draws, policy, grad, cost)     # the loop, uncompiled
    assert torch.equal(got, want) and not bad.any()
    assert torch.equal(env.generator.get_state(), after)
    for x, y in zip(tree_flatten(got_state)[0], tree_flatten(want_state)[0]):
        assert (x is None and y is None) or torch.equal(x, y)
    for a, b in zip(_window_grads(policy, got), want_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-12)
    assert any(b.abs().sum() > 0 for b in want_grads)


def _fresh_process_caches():
    """What a new process finds: inductor's and AOTAutograd's caches on disk (a fresh folder), no
    graph in memory."""
    from torch._inductor.utils import fresh_cache
    torch._dynamo.reset()
    return fresh_cache()


def test_compile_caches_key_a_loops_body():
    """The stepper's backend admits torch's while loop to inductor's FX graph cache
    (runner._CACHEABLE_OPS): a loop compiled again in a new process comes from the cache, and one
    whose body differs, its condition and carries the same, is compiled anew, not taken from it."""
    from torch._dynamo.utils import counters
    from torch._higher_order_ops.while_loop import while_loop
    from quadtorch.tasks import runner

    def loop(k):
        def f(x):
            return while_loop(lambda i, y: i < 3, lambda i, y: (i + 1, y * k), (torch.zeros((), dtype=torch.int64), x))[1]
        return torch.compile(f, backend=runner._backend({}))
    x = torch.rand(5)
    with _fresh_process_caches():
        for k, cached in ((2.0, False), (3.0, False), (2.0, True)):
            torch._dynamo.reset()
            counters.clear()
            torch.testing.assert_close(loop(k)(x), x * k ** 3)
            assert (counters["inductor"]["fxgraph_cache_hit"], counters["inductor"]["fxgraph_cache_miss"]) == (cached, not cached)
            assert counters["inductor"]["fxgraph_cache_bypass"] == 0
    torch._dynamo.reset()


def test_compiled_window_comes_from_the_compile_caches_bit_for_bit():
    """BPTT's compiled window step, the surrogate's ``torch.autograd.Function`` inside, is admitted to
    AOTAutograd's cache (runner._cacheable): compiled again in a new process its forward and backward
    come from the caches, with the returns and policy gradients of the first compile bit for bit."""
    from torch._dynamo.utils import counters
    runs = []
    with _fresh_process_caches():
        for _ in range(2):
            torch._dynamo.reset()
            counters.clear()
            compiled, policy, cstepper, cstart, cost = _window_case(compile=True)      # the same seeds
            _, got = cstepper.window(cstart, 6, compiled.generator, policy, "simple", cost, one_call=False)
            runs.append((got.detach(), _window_grads(policy, got), dict(counters["aot_autograd"])))
    torch._dynamo.reset()
    (ret0, grads0, first), (ret1, grads1, second) = runs
    assert first.get("autograd_cache_miss") == 1 and not first.get("autograd_cache_bypass")
    assert second.get("autograd_cache_hit") == 1 and not second.get("autograd_cache_miss")
    assert torch.equal(ret0, ret1) and all(torch.equal(a, b) for a, b in zip(grads0, grads1))


def _differentiated_loop(backend):
    """A compiled loop differentiated through torch's ``while_loop`` autograd, whose forward graph
    holds the loop that keeps every step's carry (``while_loop_stack_output``); ``n`` steps."""
    from torch._higher_order_ops.while_loop import while_loop

    def f(x, w, n):
        def body(i, y, z, s):         # z: a transposed carry, whose steps are kept as they are laid out
            return i + 1, torch.sin(y * w) + 0.5 * y.flip(0), torch.cos(z) * w[:, None], s + y.sum() + z[0].sum()
        carry = (torch.zeros((), dtype=torch.int64), x, (2 * x).t(), x.new_zeros(()))
        i, y, _, s = while_loop(lambda i, *_: i < n, body, carry)
        return i, y, s
    return torch.compile(f, backend=backend)


def _loop_results(f, x, w, n):
    x, w = x.clone().requires_grad_(), w.clone().requires_grad_()
    with torch._dynamo.config.patch(capture_scalar_outputs=True):      # the loop's count sizes the stored carries
        _, y, s = f(x, w, torch.tensor(n))
    (y.square().sum() + s).backward()
    return y.detach(), s.detach(), x.grad, w.grad


def test_window_forward_loop_in_the_cpp_wrapper():
    """On the CPU the one-call window's forward graph is compiled with inductor's C++ wrapper
    (runner._forward_options), which torch 2.13 refuses for the loop that keeps every step's carry;
    quadtorch's code generator (quadtorch.utils.inductor_loops) writes it: the loop's values and
    gradients are those of the eager loop, at several steps and at none (the start's carry kept),
    and the compile caches do not hand its graphs to a compile of the same loop without it."""
    from torch._dynamo.utils import counters
    from torch._inductor.utils import run_and_get_code
    from quadtorch.tasks import runner
    assert runner._forward_options(torch.device("cpu")).get("cpp_wrapper") is True
    torch.manual_seed(0)
    x, w = torch.randn(6, 3), torch.randn(3)
    with _fresh_process_caches():
        plain = _differentiated_loop(runner._backend({}, forward={"cpp_wrapper": True}))
        with pytest.raises(Exception, match="NYI cpp wrapper for while_loop_stack_output"):
            with unittest.mock.patch.object(runner.inductor_loops, "stack_output_cpp_wrapper", contextlib.nullcontext):
                _loop_results(plain, x, w, 4)
        torch._dynamo.reset()
        compiled = _differentiated_loop(runner._backend({}, forward={"cpp_wrapper": True}))
        results, (code, *_) = run_and_get_code(_loop_results, compiled, x, w, 4)
        assert "aoti_torch_new_tensor_handle" in code and "_steps0" in code     # the generated C++ loop
        for n, got in ((4, results), (0, _loop_results(compiled, x, w, 0))):
            for a, b in zip(got, _loop_results(_differentiated_loop("eager"), x, w, n)):
                torch.testing.assert_close(a, b)
        # the caches key the generated loop apart: the same loop without it is not taken from them
        torch._dynamo.reset()
        counters.clear()
        _loop_results(_differentiated_loop(runner._backend({})), x, w, 4)
        assert counters["aot_autograd"]["autograd_cache_miss"] >= 1 and not counters["aot_autograd"]["autograd_cache_hit"]
    torch._dynamo.reset()


@pytest.mark.parametrize("grad, envs", [("simple", 1), ("lagged", 1), pytest.param("full", 1, marks=pytest.mark.slow),
                                        pytest.param("simple", 4, marks=pytest.mark.slow),
                                        pytest.param("full", 4, marks=pytest.mark.slow)])
def test_compiled_window_agrees_with_single_steps(grad, envs):
    """Compiled (inductor), the window's returns and gradients are those of
    single steps to rounding; with ``full`` through the C++ kernel's backward, whose gradients the
    loop's backward carries from step to step. At one environment the backward loop's products
    are inductor's decomposed ones, in its C++ wrapper (runner._backward_options), and the policy's
    weights are frozen in the loop, their gradients from one backward pass after it
    (quadtorch.tasks.frozen_policy; with in-place buffers, inductor got the lagged surrogate's wrong)."""
    from quadtorch.tasks import runner
    assert runner.frozen_policy_weights(torch.device("cpu"), envs, MLPPolicy(3, [4], torch.zeros(4))) == (envs <= 2)
    eager, policy, stepper, start, cost = _window_case(compile=False, grad=grad, envs=envs)
    compiled, _, cstepper, cstart, _ = _window_case(compile=True, grad=grad, envs=envs)
    _, want = stepper.window(start, 8, eager.generator, policy, grad, cost)
    _, got = cstepper.window(cstart, 8, compiled.generator, policy, grad, cost)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    for a, b in zip(_window_grads(policy, got), _window_grads(policy, want)):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-6)


@pytest.mark.slow
def test_compiled_window_differentiates_the_full_models_torch_code_as_eager_steps():
    """``grad=full`` through the full model's torch code (``native=false``; CUDA always), compiled
    by inductor (slow: the full model's backward): the per-step window's returns and gradients are
    the eager ones to rounding. With inductor's buffer reuse and in-place writes, its plan for the
    integration steps' region backward gave NaN gradients here (the stepper compiles grad=full
    without them, full.GRAD_COMPILE_OPTIONS)."""
    with native.using("off"):
        eager, policy, stepper, start, cost = _window_case(compile=False, grad="full")
        compiled, _, cstepper, cstart, _ = _window_case(compile=True, grad="full")
        _, want = stepper.window(start, 8, eager.generator, policy, "full", cost, one_call=False)
        _, got = cstepper.window(cstart, 8, compiled.generator, policy, "full", cost, one_call=False)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    for a, b in zip(_window_grads(policy, got), _window_grads(policy, want)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("fused", [False, True])
def test_compiled_window_step_compiles_once_and_agrees_with_eager_steps(fused, monkeypatch):
    """BPTT's default window (``one_call=False``): compiled, each step is one graph with the policy
    inside, compiled once for the whole window (its start has a later step's grad flags, its return
    starts requiring grad), with the returns and policy gradients of eager steps to rounding; also
    with the policy's layers as the C++ op (``fused``: what batches of ``MLP_MIN_ROWS`` get)."""
    from torch._dynamo.utils import counters
    if fused:
        if not native.prepare():
            pytest.skip("no C++ compiler builds the native kernels here")
        monkeypatch.setattr(native, "mlp_min_rows", lambda grad=True, dtype=None: 1)
    eager, policy, stepper, start, cost = _window_case(compile=False)
    compiled, _, cstepper, cstart, _ = _window_case(compile=True)
    _, want = stepper.window(start, 6, eager.generator, policy, "simple", cost, one_call=False)
    before = counters["stats"]["unique_graphs"]
    _, got = cstepper.window(cstart, 6, compiled.generator, policy, "simple", cost, one_call=False)
    assert counters["stats"]["unique_graphs"] - before == 1
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    for a, b in zip(_window_grads(policy, got), _window_grads(policy, want)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("grad,fused", [("simple", False), ("lagged", True)])
def test_compiled_window_in_chunks_agrees_with_eager_steps(grad, fused, monkeypatch):
    """``chunk`` steps per compiled call (BPTT's ``algo.chunk``): each chunk one graph whose steps are
    one region traced once (dynamo reuses it for the chunk's later steps) and a shorter last chunk a
    graph of its own; the returns and policy gradients of eager steps to rounding, the random numbers
    those of single steps (the generator ends where theirs does), and a non-finite action named after
    the chunks as after single steps; also with the policy's layers as the C++ op (``fused``)."""
    from torch._dynamo.utils import compilation_time_metrics, counters
    if not native.prepare():
        pytest.skip("no C++ compiler builds the native kernels here (chunks need them)")
    if fused:
        monkeypatch.setattr(native, "mlp_min_rows", lambda grad=True, dtype=None: 1)
    eager, policy, stepper, start, cost = _window_case(compile=False, grad=grad)
    compiled, _, cstepper, cstart, _ = _window_case(compile=True, grad=grad)
    _, want = stepper.window(start, 5, eager.generator, policy, grad, cost, one_call=False)
    before = counters["stats"]["unique_graphs"]
    traced = len(compilation_time_metrics.get("invoke_subgraph_trace", []))
    reused = len(compilation_time_metrics.get("invoke_subgraph_reuse_stamp_out", []))
    _, got = cstepper.window(cstart, 5, compiled.generator, policy, grad, cost, one_call=False, chunk=2)
    assert counters["stats"]["unique_graphs"] - before == 2           # chunks of 2, 2 and 1 steps
    # the step traced once per graph and reused for the chunk of 2's second step
    assert len(compilation_time_metrics["invoke_subgraph_trace"]) - traced == 2
    assert len(compilation_time_metrics["invoke_subgraph_reuse_stamp_out"]) - reused == 1
    assert torch.equal(compiled.generator.get_state(), eager.generator.get_state())
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    for a, b in zip(_window_grads(policy, got), _window_grads(policy, want)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
    with torch.no_grad():
        policy.net[-1].bias[0] = float("nan")  # the same graphs: every action non-finite
    with pytest.raises(NonFiniteError, match=r"environments \[0, 1, 2, 3\]"):
        cstepper.window(cstart, 4, compiled.generator, policy, grad, cost, one_call=False, chunk=2)
    assert counters["stats"]["unique_graphs"] - before == 2


def test_window_refuses_bad_arguments_and_names_a_non_finite_action():
    env, policy, stepper, start, _ = _window_case(compile=False)
    with pytest.raises(ValueError, match="steps"):
        stepper.window(start, 0, env.generator, policy, "simple")
    with pytest.raises(ValueError, match="grad"):
        stepper.window(start, 3, env.generator, policy, "none")
    with pytest.raises(ValueError, match="action"):
        stepper.window(start, 3, env.generator, lambda obs: policy(obs)[:, :3], "simple")

    def broken(obs):                          # environment 2 gets NaN actions
        u = policy(obs)
        return torch.where(torch.arange(4).unsqueeze(-1) == 2, float("nan"), u)
    with pytest.raises(NonFiniteError, match=r"environments \[2\]"):
        stepper.window(start, 3, env.generator, broken, "simple")
    # compiled as one call, grad=full needs the kernel's backward: refused before anything compiles
    with native.using("off"), pytest.raises(ValueError, match="one_call: .* needs the C\\+\\+ kernel's backward"):
        Stepper(env.task, compile=True).window(start, 3, env.generator, policy, "full")
    for chunk in (0, 1.5, True):
        with pytest.raises(ValueError, match="chunk: must be a whole number"):
            stepper.window(start, 3, env.generator, policy, "simple", one_call=False, chunk=chunk)
    with pytest.raises(ValueError, match="chunk: 2 steps per call needs one_call=False"):
        stepper.window(start, 3, env.generator, policy, "simple", chunk=2)
    for grad in ("simple", "full"):       # the full model's torch code: refused before anything compiles
        with native.using("off"), pytest.raises(ValueError, match="chunk: compiled chunks need the C\\+\\+ full model"):
            Stepper(env.task, compile=True).window(start, 3, env.generator, policy, grad, one_call=False, chunk=2)


def test_rollout_refuses_bad_arguments_and_names_a_non_finite_action():
    env = make_task(num_envs=3, grad="none")
    hover = env.u_hover.expand(3, 4).clone()
    with pytest.raises(ValueError, match="steps"):
        env.rollout(0, action=hover)
    with pytest.raises(ValueError, match="policy, action"):
        env.rollout(5)
    with pytest.raises(ValueError, match="action"):
        env.rollout(5, action=hover[:2])

    def broken(obs):                          # environment 1 gets NaN actions
        u = hover.clone()
        u[1] = float("nan")
        return u
    with pytest.raises(NonFiniteError, match=r"environments \[1\]"):
        env.rollout(4, broken)
    assert torch.isfinite(env.state.quad.p).all()    # the crashed vehicle restarted, the batch is clean


def test_the_steppers_inductor_options_per_device_and_gradient_mode():
    """What every compiled graph of the Stepper gets: no per-call size assertions on every device; on
    the CPU the vector ISAs the CPU reports (no check builds), and scalar code for the per-step graph;
    grad=full's buffer options where a graph may differentiate the full model's torch code."""
    from quadtorch.dynamics.full import GRAD_COMPILE_OPTIONS
    from quadtorch.tasks.runner import _loop_options, _step_options

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert _step_options(cpu, "lagged") == {"size_asserts": False, "cpp.vec_isa_ok": True, "cpp.simdlen": 1}
    assert _step_options(cuda, "lagged") == {"size_asserts": False}
    assert _step_options(cuda, "full") == {"size_asserts": False, **GRAD_COMPILE_OPTIONS}
    loop = _loop_options(cpu, "full", cpp_wrapper=True)
    assert loop["size_asserts"] is False and loop["cpp.vec_isa_ok"] is True and loop["cpp_wrapper"] is True
    assert all(loop[k] == v for k, v in GRAD_COMPILE_OPTIONS.items()) and "cpp.simdlen" not in loop
    assert _loop_options(cuda) == {"size_asserts": False}


def test_a_compiled_graph_whose_kernel_build_failed_is_called_once_more():
    """A graph traced during the C++ kernel's background build whose build then failed raises
    ``native.BuildFailed`` once; the stepper calls it again (which traces the torch code, test_native);
    other errors pass through."""
    from quadtorch.dynamics import native
    from quadtorch.tasks.runner import _rerun_on_failed_build

    calls = []

    def graph(x):
        calls.append(x)
        if len(calls) == 1:
            raise native.BuildFailed("simulated")
        return x + 1

    assert _rerun_on_failed_build(graph)(1) == 2 and calls == [1, 1]

    def broken(x):
        raise RuntimeError("another fault")

    with pytest.raises(RuntimeError, match="another fault"):
        _rerun_on_failed_build(broken)(1)
