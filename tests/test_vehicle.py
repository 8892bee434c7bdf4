"""Per-episode vehicle randomisation and command delay (quadtorch/tasks/vehicle.py).

The delay drawn per episode runs every environment's control interval with its own switch point
(:func:`split_commands`, :func:`full_interval_split`); these tests hold it to the fixed-delay
schedule it generalises, value by value and gradient by gradient, and check the full-model
derivative by finite differences in float64.
"""
from __future__ import annotations

import pytest
import torch

from quadtorch.dynamics import QuadrotorParams, QuadState, delay_schedule
from quadtorch.dynamics.full import full_interval_split
from quadtorch.dynamics.model import QuadrotorDynamics, split_commands
from quadtorch.errors import ConfigError
from quadtorch.tasks.vehicle import VehicleRandomization
from quadtorch.utils.rotations import exp_so3, vee_antisym
from tests.conftest import make_task

DT, SIM_DT, SUB = 0.02, 0.001, 20
DELAYS = (0.0, 0.007, 0.02, 0.03, 0.047, 0.06)     # one per environment: whole and split intervals
BASE = {"thrust_scale": [0.95, 1.05], "drag_scale": [0.5, 1.5]}
WIDE = {**BASE, "mass_scale": [0.8, 1.2], "inertia_scale": [0.8, 1.2], "motor_time_constant_scale": [0.8, 1.25],
        "rate_gain_scale": [0.8, 1.2], "delay": [0.02, 0.08]}


def _params(quad_cfg):
    return QuadrotorParams.from_config(quad_cfg, dtype=torch.float64)


def _state(P, n, seed=1):
    g = torch.Generator().manual_seed(seed)
    t = dict(dtype=torch.float64)
    return QuadState(torch.randn(n, 3, generator=g, **t), exp_so3(0.3 * torch.randn(n, 3, generator=g, **t)),
                     torch.randn(n, 3, generator=g, **t), 0.5 * torch.randn(n, 3, generator=g, **t),
                     P.hover_motor_speed + 50 * torch.randn(n, 4, generator=g, **t), torch.zeros(n, 3, **t))


def _history(n, seed=2):
    g = torch.Generator().manual_seed(seed)
    scale = torch.tensor([2.0, 1.0, 1.0, 1.0], dtype=torch.float64)
    return torch.tensor([9.81, 0, 0, 0], dtype=torch.float64) + scale * torch.randn(n, 5, 4, generator=g,
                                                                                     dtype=torch.float64)


def test_split_commands_follow_the_delay_schedule():
    hist = _history(len(DELAYS))
    steps = torch.tensor([round(d / SIM_DT) for d in DELAYS])
    commands, split = split_commands(hist, steps, SUB)
    for i, d in enumerate(DELAYS):
        sched = delay_schedule(d, DT, SIM_DT)
        if len(sched.lags) == 1:              # a whole number of intervals: the newer command all along
            assert int(split[i]) == 0
            assert torch.equal(commands[i, 1], hist[i, sched.lags[0]])
        else:
            assert int(split[i]) == sched.substeps[0]
            assert torch.equal(commands[i, 0], hist[i, sched.lags[0]])
            assert torch.equal(commands[i, 1], hist[i, sched.lags[1]])


def _tangent(R, g_R):
    """The part of an attitude gradient that acts on SO(3) (the rest has no meaning there)."""
    return vee_antisym(R.transpose(-1, -2) @ g_R)


@pytest.mark.parametrize("grad", ["simple", "lagged", "full"])
def test_mixed_delays_in_one_batch_equal_the_fixed_delay_schedules(quad_cfg, grad):
    """Each environment with its own delay gives the forward values and the gradients (of the
    surrogate or of the full model) that the fixed schedule of that delay gives."""
    P = _params(quad_cfg)
    n = len(DELAYS)
    s0, hist = _state(P, n), _history(n)
    ones = torch.ones(n, 1, dtype=torch.float64), torch.ones(n, 3, dtype=torch.float64)
    weights = [torch.randn_like(x) for x in s0]
    steps = torch.tensor([round(d / SIM_DT) for d in DELAYS])

    def run(dyn, split_mode, rows):
        leaves = [x[rows].clone().requires_grad_(True) for x in s0[:5]]
        h = hist[rows].clone().requires_grad_(True)
        st = QuadState(*leaves, s0.acc[rows])
        if split_mode:
            commands, split = split_commands(h, steps[rows], SUB)
            out = dyn.step(st, commands, ones[0][rows], ones[1][rows], split=split)
        else:
            commands = torch.stack([h[:, lag] for lag in dyn.schedule.lags], dim=1)
            out = dyn.step(st, commands, ones[0][rows], ones[1][rows])
        loss = sum((o * w[rows]).sum() for o, w in zip(out[:5], weights[:5]))
        g = torch.autograd.grad(loss, [h, *leaves], allow_unused=True)
        return out, g, leaves[1]

    dyn = QuadrotorDynamics(P, delay_schedule(0.03, DT, SIM_DT), grad)
    out_b, g_b, R_b = run(dyn, True, slice(None))
    for i, d in enumerate(DELAYS):
        ref = QuadrotorDynamics(P, delay_schedule(d, DT, SIM_DT), grad)
        out_r, g_r, R_r = run(ref, False, slice(i, i + 1))
        for a, b in zip(out_r[:5], out_b[:5]):
            torch.testing.assert_close(b[i:i + 1], a, atol=1e-12, rtol=0)
        torch.testing.assert_close(g_b[0][i:i + 1], g_r[0], atol=1e-12, rtol=0)      # the commands
        for k, (a, b) in enumerate(zip(g_r[1:], g_b[1:])):
            if a is None:
                assert b is None or not b[i].any()
            elif k == 1:                      # attitude: compared on SO(3)
                torch.testing.assert_close(_tangent(R_b[i:i + 1], b[i:i + 1]), _tangent(R_r, a), atol=1e-10, rtol=0)
            else:
                torch.testing.assert_close(b[i:i + 1], a, atol=1e-10, rtol=0)


def test_full_model_split_interval_gradcheck(quad_cfg):
    """Finite differences (float64) of the full model over an interval whose command switches at a
    different integration step in each environment."""
    P = _params(quad_cfg)
    s0 = _state(P, 3)
    split = torch.tensor([0, 4, 9])
    ones = torch.ones(3, 1, dtype=torch.float64), torch.ones(3, 3, dtype=torch.float64)

    def f(before, after, v):
        st = s0._replace(v=v)
        out, _ = full_interval_split(st, before, after, split, 10, ones[0], ones[1], P, SIM_DT)
        return out.p, out.v, out.omega, out.motor

    h = _history(3)
    inputs = (h[:, 1].clone().requires_grad_(True), h[:, 0].clone().requires_grad_(True),
              s0.v.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


def test_unit_scales_are_the_nominal_vehicle_and_the_controller_keeps_nominal_mass(quad_cfg):
    P = _params(quad_cfg)
    n = 2
    s0 = _state(P, n)._replace(v=torch.zeros(n, 3, dtype=torch.float64), omega=torch.zeros(n, 3, dtype=torch.float64),
                               R=torch.eye(3, dtype=torch.float64).expand(n, 3, 3).clone(),
                               motor=torch.full((n, 4), P.hover_motor_speed, dtype=torch.float64))
    ones = torch.ones(n, 1, dtype=torch.float64), torch.ones(n, 3, dtype=torch.float64)
    dyn = QuadrotorDynamics(P, delay_schedule(0.0, DT, SIM_DT), "none")
    hover = torch.tensor([[P.gravity, 0.0, 0.0, 0.0]], dtype=torch.float64).expand(n, 1, 4)
    nominal = dyn.step(s0, hover, *ones)
    same = dyn.step(s0, hover, *ones, params=P.scaled(ones[0], ones[1], ones[0], ones[1]))
    for a, b in zip(nominal, same):
        assert torch.equal(a, b)
    # a heavier vehicle at the nominal hover command sinks with g (1 - 1/scale): its controller
    # converts the mass-normalised thrust with the nominal mass
    heavy = dyn.step(s0, hover, *ones, params=P.scaled(torch.full((n, 1), 1.25, dtype=torch.float64), ones[1],
                                                        ones[0], ones[1]))
    expected = -DT * P.gravity * (1 - 1 / 1.25)
    torch.testing.assert_close(heavy.v[:, 2], torch.full((n,), expected, dtype=torch.float64), rtol=0.05, atol=0)
    assert nominal.v[:, 2].abs().max() < 1e-3 * abs(expected)


def test_task_draws_within_the_ranges_reproducibly_and_off_changes_nothing():
    n = 4000
    task = make_task(n, randomize=True, task_overrides={"randomization": WIDE})
    veh = task.state.vehicle
    assert veh.shape == (n, 9)
    for cols, (lo, hi) in ((slice(0, 1), WIDE["mass_scale"]), (slice(1, 4), WIDE["inertia_scale"]),
                           (slice(4, 5), WIDE["motor_time_constant_scale"]), (slice(5, 8), WIDE["rate_gain_scale"])):
        x = veh[:, cols]
        assert bool((x >= lo).all() and (x <= hi).all())
        assert abs(float(x.mean()) - (lo + hi) / 2) < 0.01
    delays = veh[:, 8]
    assert set(delays.unique().long().tolist()) == set(range(20, 81))      # every whole step of [20, 80] ms
    assert torch.equal(delays, delays.round())
    assert task.history == 80 // SUB + 2
    again = make_task(n, randomize=True, task_overrides={"randomization": WIDE})
    assert torch.equal(again.state.vehicle, veh)
    # the initial states are drawn before the vehicle: the same as without the randomisation
    plain = make_task(n, randomize=True)
    assert plain.state.vehicle.shape == (n, 0)
    assert torch.equal(plain.state.quad.p, task.state.quad.p)
    # and auto-reset draws new vehicles for the episodes that end
    task.episode_steps = 1
    task.step(task.u_hover.expand(n, 4).contiguous())
    assert not torch.equal(task.state.vehicle, veh)


def test_drawn_delay_acts_in_the_task():
    """A command change reaches the vehicle after each environment's own delay."""
    n = 2
    fixed = {**BASE, "thrust_scale": [1.0, 1.0], "drag_scale": [1.0, 1.0], "delay": [0.02, 0.06]}
    task = make_task(n, randomize=True, task_overrides={"randomization": fixed})
    state = task.state_from(torch.tensor([[0.0, 0.0, 1.0]] * n), torch.eye(3).expand(n, 3, 3))
    state = state._replace(vehicle=torch.tensor([[1.0] * 8 + [20.0], [1.0] * 8 + [60.0]]))
    up = task.u_hover.expand(n, 4).clone()
    up[:, 0] += 5.0
    vz = []
    for _ in range(4):
        state, _ = task.task.step(state, up, auto_reset=False)
        vz.append(state.quad.v[:, 2].clone())
    # the 20 ms vehicle feels the push from the second step on, the 60 ms one only from the fourth
    assert vz[0][0].abs() < 1e-3 and vz[1][0] > 0.01
    assert vz[2][1].abs() < 1e-3 and vz[3][1] > 0.01


@pytest.mark.parametrize("key,value,match", [
    ("mass_scale", [1.2, 0.8], "low <= high"),
    ("inertia_scale", [0.0, 1.0], "positive"),
    ("delay", [0.02, 0.0305], "multiple of the integration step"),
    ("delay", [0.0, 10.0], "shorter than"),
    ("rate_gain_scale", [1.0, 200.0], "unstable"),
    ("mass_scale", [1.0, 20.0], "cannot lift"),
])
def test_bad_ranges_are_refused_by_name(key, value, match):
    with pytest.raises(ConfigError, match=f"task.randomization.{key}.*{match}"):
        make_task(2, randomize=True, task_overrides={"randomization": {**BASE, key: value}})


def test_randomisation_is_off_without_randomize():
    task = make_task(2, randomize=False, task_overrides={"randomization": WIDE})
    assert not task.vehicle_rand.active and task.state.vehicle.shape == (2, 0)
    assert VehicleRandomization.from_config(None, SIM_DT) == VehicleRandomization()
