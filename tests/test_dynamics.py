"""Dynamics: parameters, full model, simple model, surrogate gradients, delay, physics."""
from __future__ import annotations

import math

import pytest
import torch

from conftest import exp_ref, hover_state, load_group, make_task, random_full_state, random_rotations, skew_ref
from quadtorch.dynamics import (QuadrotorDynamics, QuadrotorParams, QuadState, SimpleStep, SurrogateStep,
                                delay_schedule, full_interval, full_substep, native, simple_step, surrogate_step)
from quadtorch.errors import ConfigError
from quadtorch.utils.rotations import exp_so3

F64 = torch.float64


# ------------------------------------------------------------------------------- parameters
def test_params_match_spec(params64):
    P = params64
    A = torch.tensor([
        [1.0, 1.0, 1.0, 1.0],
        [-0.04, 0.04, -0.04, 0.04],          # y_i
        [-0.04, 0.04, 0.04, -0.04],          # -x_i
        [-0.008, -0.008, 0.008, 0.008],      # kappa * (-1, -1, 1, 1)
    ], dtype=F64)
    assert torch.allclose(P.allocation, A, atol=1e-15)
    assert torch.allclose(P.allocation_inv @ A, torch.eye(4, dtype=F64), atol=1e-12)
    assert P.thrust_min == pytest.approx(2.0e-7 * 150.0 ** 2)
    lo, hi = P.collective_thrust_bounds
    assert lo == pytest.approx(4 * 2.0e-7 * 150 ** 2 / 0.2) and hi == pytest.approx(4 * 3.5 / 0.2)
    assert P.hover_motor_speed == pytest.approx(math.sqrt(0.2 * 9.81 / (4 * 2.0e-7)))
    assert torch.allclose(P.drag_coefficient, 0.5 * 1.2 * 1.04 * torch.tensor([1e-3, 1e-3, 1e-2], dtype=F64))
    assert torch.equal(P.directions, torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=F64))


# ------------------------------------------------------------------------------- full model
def _ref_substep(p, R, v, w, motor, cmd, ts, ds, q: dict, dt: float):
    """One full-model sub-step of SPEC.md for one vehicle, written out with matrices."""
    m = q["mass"]
    J = torch.diag(torch.tensor(q["inertia"], dtype=F64))
    K = torch.diag(torch.tensor(q["rate_gains"], dtype=F64))
    kf = q["thrust_coefficient"]
    xy = q["rotor_positions"]
    dirs = torch.tensor(q["rotor_directions"], dtype=F64)
    A = torch.tensor([[1.0] * 4, [r[1] for r in xy], [-r[0] for r in xy], [q["kappa"] * d for d in q["rotor_directions"]]],
                     dtype=F64)
    f_min, f_max = kf * q["motor_speed_min"] ** 2, q["thrust_max"]
    c, w_des = cmd[0], cmd[1:]
    tau_cmd = J @ K @ (w_des - w) + torch.linalg.cross(w, J @ w)
    f_cmd = torch.linalg.solve(A, torch.cat((torch.stack([c * m]), tau_cmd)))
    f_cmd = f_cmd.clamp(f_min, f_max)
    w_cmd = torch.sqrt(f_cmd / kf).clamp(q["motor_speed_min"], q["motor_speed_max"])
    f = kf * ts * motor ** 2
    wrench = A @ f
    vB = R.T @ v
    drag = q["drag"]
    k_d = 0.5 * drag["air_density"] * torch.tensor(drag["drag_coefficients"], dtype=F64) * \
        torch.tensor(drag["frontal_areas"], dtype=F64) * ds
    f_drag = -k_d * vB * vB.abs()
    dw = (w_cmd - motor) / q["motor_time_constant"]
    tau_rot = torch.tensor([0.0, 0.0, q["rotor_inertia"] * float((dirs * dw).sum())], dtype=F64)
    g = torch.tensor([0.0, 0.0, -q["gravity"]], dtype=F64)
    acc = g + R @ (torch.tensor([0.0, 0.0, float(wrench[0])], dtype=F64) + f_drag) / m
    p_n = p + dt * v
    R_n = R @ exp_ref(dt * w)
    v_n = v + dt * acc
    w_n = w + dt * torch.linalg.solve(J, wrench[1:] - torch.linalg.cross(w, J @ w) + tau_rot)
    motor_n = (w_cmd + (motor - w_cmd) * math.exp(-dt / q["motor_time_constant"])).clamp(
        q["motor_speed_min"], q["motor_speed_max"])
    return p_n, R_n, v_n, w_n, motor_n, acc


def test_full_substep_matches_hand_written_model(params64, quad_cfg):
    gen = torch.Generator().manual_seed(1)
    n = 4
    p = torch.randn(n, 3, generator=gen, dtype=F64)
    R = random_rotations(n, gen)
    v = 3.0 * torch.randn(n, 3, generator=gen, dtype=F64)
    w = 2.0 * torch.randn(n, 3, generator=gen, dtype=F64)
    motor = 300.0 + 3000.0 * torch.rand(n, 4, generator=gen, dtype=F64)
    motor[0, 0] = 150.0
    cmd = torch.tensor([[9.81, 0.5, -1.0, 2.0], [20.0, -6.0, 6.0, -4.0], [0.09, 0.0, 0.0, 0.0], [70.0, 6.0, 6.0, 4.0]],
                       dtype=F64)
    ts = torch.tensor([[1.0], [0.95], [1.05], [1.02]], dtype=F64)
    ds = 0.5 + torch.rand(n, 3, generator=gen, dtype=F64)
    out = full_substep(QuadState(p, R, v, w, motor, torch.zeros(n, 3, dtype=F64)), cmd, ts, ds, params64, 0.001)
    for i in range(n):
        ref = _ref_substep(p[i], R[i], v[i], w[i], motor[i], cmd[i], ts[i, 0], ds[i], quad_cfg, 0.001)
        for name, a, b in zip(QuadState._fields, out, ref):
            assert torch.allclose(a[i], b, rtol=1e-11, atol=1e-11), (name, i, a[i], b)


# ------------------------------------------------------------------------------- rotations
def test_exp_so3_matches_matrix_exponential():
    gen = torch.Generator().manual_seed(0)
    phis = torch.cat((torch.randn(8, 3, generator=gen, dtype=F64) * 2.0,
                      torch.randn(4, 3, generator=gen, dtype=F64) * 1e-5,
                      torch.zeros(1, 3, dtype=F64)))
    E = exp_so3(phis)
    for i in range(phis.shape[0]):
        assert torch.allclose(E[i], exp_ref(phis[i]), atol=1e-13)


@pytest.mark.parametrize("scale", [1.5, 1e-4])
def test_exp_so3_gradcheck(scale):
    gen = torch.Generator().manual_seed(2)
    phi = (scale * torch.randn(5, 3, generator=gen, dtype=F64)).requires_grad_()
    assert torch.autograd.gradcheck(exp_so3, (phi,), eps=1e-6, atol=1e-8)


# ------------------------------------------------------------------------------- simple model
def _simple_inputs(seed: int, omega_scale: float, n: int = 3):
    gen = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=gen, dtype=F64)
    R = random_rotations(n, gen)
    v = torch.randn(n, 3, generator=gen, dtype=F64)
    u = torch.cat((9.81 + torch.randn(n, 1, generator=gen, dtype=F64),
                   omega_scale * torch.randn(n, 3, generator=gen, dtype=F64)), dim=-1)
    return [x.requires_grad_() for x in (p, R, v, u)]


@pytest.mark.parametrize("omega_scale", [2.0, 1e-4, 0.0])
@pytest.mark.parametrize("h", [0.02, 0.01])
def test_simple_step_gradcheck(omega_scale, h):
    p, R, v, u = _simple_inputs(3, omega_scale)
    fn = lambda p, R, v, u: SimpleStep.apply(p, R, v, u, h, 9.81)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (p, R, v, u), eps=1e-6, atol=1e-8)


def test_simple_step_forward_is_spec_model():
    p, R, v, u = (x.detach() for x in _simple_inputs(4, 2.0, n=2))
    h = 0.02
    p2, R2, v2 = SimpleStep.apply(p, R, v, u, h, 9.81)
    for i in range(2):
        assert torch.allclose(p2[i], p[i] + h * v[i], atol=1e-14)
        acc = torch.tensor([0.0, 0.0, -9.81], dtype=F64) + R[i] @ torch.stack([torch.zeros((), dtype=F64)] * 2 + [u[i, 0]])
        assert torch.allclose(v2[i], v[i] + h * acc, atol=1e-14)
        assert torch.allclose(R2[i], R[i] @ exp_ref(h * u[i, 1:]), atol=1e-13)


def test_simple_step_hand_vjp_equals_autograd():
    p, R, v, u = _simple_inputs(5, 1.0)
    gen = torch.Generator().manual_seed(9)
    cot = [torch.randn(3, 3, generator=gen, dtype=F64), torch.randn(3, 3, 3, generator=gen, dtype=F64),
           torch.randn(3, 3, generator=gen, dtype=F64)]
    out_a = SimpleStep.apply(p, R, v, u, 0.02, 9.81)
    ga = torch.autograd.grad(out_a, (p, R, v, u), cot)
    out_b = simple_step(p, R, v, u, 0.02, 9.81)
    gb = torch.autograd.grad(out_b, (p, R, v, u), cot)
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------------------- surrogate
def test_surrogate_forward_equals_full_and_backward_equals_simple_model(params64):
    P = params64
    sched = delay_schedule(0.03, 0.02, 0.001)
    assert sched.lags == (2, 1) and sched.substeps == (10, 10)
    n = 3
    s0 = random_full_state(n, P, 11)
    gen = torch.Generator().manual_seed(12)
    cmds = torch.cat((9.81 + 2.0 * torch.randn(n, 2, 1, generator=gen, dtype=F64),
                      torch.randn(n, 2, 3, generator=gen, dtype=F64)), dim=-1)
    ts = torch.tensor([[1.0], [0.97], [1.04]], dtype=F64)
    ds = torch.tensor([[1.0, 1.0, 1.0], [0.6, 1.2, 1.4], [1.5, 0.5, 1.0]], dtype=F64)

    # the full model, sub-interval by sub-interval
    starts = [s0]
    for k, nk in enumerate(sched.substeps):
        starts.append(full_interval(starts[-1], cmds[:, k], nk, ts, ds, P, sched.sim_dt))
    full_end = starts[-1]

    # surrogate: forward bitwise equal to the full model
    leaves = [x.clone().requires_grad_() for x in (s0.p, s0.R, s0.v, s0.omega)]
    c_sur = cmds.clone().requires_grad_()
    out = surrogate_step(QuadState(*leaves, s0.motor, s0.acc), c_sur, ts, ds, P, sched.substeps, sched.sim_dt)
    for name, a, b in zip(QuadState._fields, out, full_end):
        assert torch.equal(a, b), name
    assert not out.motor.requires_grad and not out.acc.requires_grad

    gen = torch.Generator().manual_seed(13)
    g_p, g_R, g_v, g_w = (torch.randn(x.shape, generator=gen, dtype=F64) for x in (out.p, out.R, out.v, out.omega))

    def loss(p, R, v, w):
        return (g_p * p).sum() + (g_R * R).sum() + (g_v * v).sum() + (g_w * w).sum()

    grads_sur = torch.autograd.grad(loss(out.p, out.R, out.v, out.omega), (*leaves, c_sur), allow_unused=True)

    # reference: autograd through the simple model, each sub-interval linearised at the full
    # model's own start state (straight-through: value of the full model, Jacobian of the simple one)
    r_leaves = [x.clone().requires_grad_() for x in (s0.p, s0.R, s0.v)]
    c_ref = cmds.clone().requires_grad_()
    x = tuple(r_leaves)
    for k, nk in enumerate(sched.substeps):
        assert torch.equal(x[1], starts[k].R)
        y = simple_step(*x, c_ref[:, k], nk * sched.sim_dt, P.gravity)
        target = (starts[k + 1].p, starts[k + 1].R, starts[k + 1].v)
        x = tuple(yi + (ti - yi).detach() for yi, ti in zip(y, target))
    omega_ref = full_end.omega + c_ref[:, -1, 1:] - c_ref[:, -1, 1:].detach()
    grads_ref = torch.autograd.grad(loss(*x, omega_ref), (*r_leaves, c_ref))

    for name, a, b in zip(("p", "R", "v"), grads_sur[:3], grads_ref[:3]):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12), name
    assert grads_sur[3] is None or torch.count_nonzero(grads_sur[3]) == 0      # omega_in carries no gradient
    assert torch.allclose(grads_sur[4], grads_ref[3], rtol=1e-10, atol=1e-12)


def test_surrogate_omega_gradient_goes_to_last_command(params64):
    P = params64
    sched = delay_schedule(0.03, 0.02, 0.001)
    s0 = random_full_state(2, P, 21)
    cmds = torch.tensor([[[9.81, 0.1, 0.2, 0.3], [10.0, -0.5, 0.4, 1.0]]] * 2, dtype=F64, requires_grad=True)
    one = torch.ones(2, 1, dtype=F64)
    out = SurrogateStep.apply(s0.p, s0.R, s0.v, s0.omega, cmds, s0.motor, s0.acc, one, torch.ones(2, 3, dtype=F64),
                              P, sched.substeps, sched.sim_dt)
    (g,) = torch.autograd.grad(out[3].sum(), cmds)
    expected = torch.zeros_like(cmds)
    expected[:, -1, 1:] = 1.0
    assert torch.equal(g, expected)


# ------------------------------------------------------------------------------- full-mode gradient
@pytest.mark.parametrize("native_mode", ["on", "off"])
def test_full_mode_rollout_gradcheck(params64, native_mode):
    """Two control steps of ``grad=full`` against finite differences: through the C++ kernel's
    backward (``on``) and through autograd of the torch code (``off``)."""
    if native_mode == "on" and not native.prepare():
        pytest.skip("no C++ compiler builds the native full model here")
    P = params64
    sched = delay_schedule(0.0, 0.005, 0.001)            # 5 sub-steps per control step, no delay
    dyn = QuadrotorDynamics(P, sched, grad="full")
    n = 2
    s0 = hover_state(n, P)
    gen = torch.Generator().manual_seed(31)
    p = s0.p + 0.1 * torch.randn(n, 3, generator=gen, dtype=F64)
    R = random_rotations(n, gen, scale=0.2)
    v = 0.5 * torch.randn(n, 3, generator=gen, dtype=F64)
    w = 0.3 * torch.randn(n, 3, generator=gen, dtype=F64)
    motor = 1.0 + 0.05 * torch.randn(n, 4, generator=gen, dtype=F64)   # rotor speeds / hover speed
    u = torch.tensor([9.81, 0.0, 0.0, 0.0], dtype=F64) + \
        torch.tensor([0.5, 0.3, 0.3, 0.3], dtype=F64) * torch.randn(n, 2, 1, 4, generator=gen, dtype=F64)
    ts = torch.tensor([[1.0], [1.03]], dtype=F64)
    ds = torch.tensor([[1.0, 1.0, 1.0], [0.7, 1.3, 1.1]], dtype=F64)

    def rollout(p, R, v, w, motor, u):
        s = QuadState(p, R, v, w, motor * P.hover_motor_speed, torch.zeros(n, 3, dtype=F64))
        for k in range(2):
            s = dyn.step(s, u[:, k], ts, ds)
        return torch.cat((s.p, s.R.flatten(1), s.v, s.omega, s.motor / P.hover_motor_speed), dim=-1)

    inputs = [x.clone().requires_grad_() for x in (p, R, v, w, motor, u)]
    with native.using(native_mode):
        assert torch.autograd.gradcheck(rollout, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_grad_none_builds_no_graph(params64):
    P = params64
    dyn = QuadrotorDynamics(P, delay_schedule(0.0, 0.005, 0.001), grad="none")
    s0 = hover_state(2, P)
    s0 = s0._replace(p=s0.p.clone().requires_grad_())
    u = torch.tensor([[[10.0, 0.1, 0.0, 0.0]]] * 2, dtype=F64, requires_grad=True)
    out = dyn.step(s0, u, torch.ones(2, 1, dtype=F64), torch.ones(2, 3, dtype=F64))
    assert not any(t.requires_grad for t in out)


# ------------------------------------------------------------------------------- delay schedule
@pytest.mark.parametrize("delay,lags,substeps", [
    (0.0, (0,), (20,)), (0.03, (2, 1), (10, 10)), (0.05, (3, 2), (10, 10)), (0.02, (1,), (20,)),
    (0.005, (1, 0), (5, 15)),
])
def test_delay_schedule(delay, lags, substeps):
    s = delay_schedule(delay, 0.02, 0.001)
    assert s.lags == lags and s.substeps == substeps and s.history == max(lags) + 1


def test_delay_schedule_rejects_non_multiple():
    with pytest.raises(ConfigError) as e:
        delay_schedule(0.0305, 0.02, 0.001)
    assert e.value.key == "task.delay"
    with pytest.raises(ConfigError):
        delay_schedule(-0.01, 0.02, 0.001)


def test_thrust_step_acts_after_delay():
    task = make_task(1, grad="none", delay=0.03, dtype=F64)
    P = task.params
    p0 = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    task.reset(state=task.state_from(p0, torch.eye(3, dtype=F64).unsqueeze(0)))
    s0 = task.state.quad
    u_step = torch.tensor([[15.0, 0.0, 0.0, 0.0]], dtype=F64)
    hover = task.u_hover.unsqueeze(0)
    ts, ds = torch.ones(1, 1, dtype=F64), torch.ones(1, 3, dtype=F64)
    out0 = task.step(u_step, auto_reset=False)
    # step 0 (t = 0 .. 0.02 s): both sub-intervals still run the (hover) commands issued before t = 0
    s1 = full_interval(full_interval(s0, hover, 10, ts, ds, P, 0.001), hover, 10, ts, ds, P, 0.001)
    for a, b in zip(out0.next_quad, s1):
        assert torch.equal(a, b)
    assert abs(float(s1.p[0, 2]) - 1.0) < 1e-9
    out1 = task.step(hover.clone(), auto_reset=False)
    # step 1 (t = 0.02 .. 0.04 s): first 10 ms on the command of two steps back (hover), then u_step
    mid = full_interval(s1, hover, 10, ts, ds, P, 0.001)
    s2 = full_interval(mid, u_step, 10, ts, ds, P, 0.001)
    for a, b in zip(out1.next_quad, s2):
        assert torch.equal(a, b)
    assert abs(float(mid.p[0, 2]) - 1.0) < 1e-9 and abs(float(mid.v[0, 2])) < 1e-9   # nothing before t = 0.03 s
    assert float(s2.motor.mean()) > P.hover_motor_speed + 50.0                        # the step acts after 0.03 s


# ------------------------------------------------------------------------------- physics
def test_hover_holds_position():
    task = make_task(2, grad="none", delay=0.03)
    p0 = torch.tensor([[0.0, 0.0, 1.0], [1.0, -2.0, 2.0]])
    R0 = torch.stack((torch.eye(3), rot_z32(0.7)))
    task.reset(state=task.state_from(p0, R0))
    hover = task.u_hover.expand(2, 4).clone()
    for _ in range(100):                                   # 2 s
        out = task.step(hover, auto_reset=False)
    q = task.state.quad
    assert float((q.p - p0).norm(dim=-1).max()) < 1e-3
    assert float(q.v.norm(dim=-1).max()) < 1e-3
    assert not out.terminated.any()


def rot_z32(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_free_fall_at_minimum_thrust(params64):
    P = params64
    dt = 0.001
    s = hover_state(1, P, z=2.0)
    s = s._replace(motor=torch.full((1, 4), P.motor_speed_min, dtype=F64))
    c_min = P.collective_thrust_bounds[0]
    cmd = torch.tensor([[c_min, 0.0, 0.0, 0.0]], dtype=F64)
    n = 500
    out = full_interval(s, cmd, n, torch.ones(1, 1, dtype=F64), torch.zeros(1, 3, dtype=F64), P, dt)
    a = P.gravity - 4 * P.thrust_min / P.mass              # net downward acceleration (rotors at minimum)
    z_expected = 2.0 - a * dt * dt * n * (n - 1) / 2       # explicit Euler of z'' = -a
    assert float(out.p[0, 2]) == pytest.approx(z_expected, abs=1e-9)
    assert float(out.p[0, 2]) == pytest.approx(2.0 - 0.5 * 9.81 * (n * dt) ** 2, abs=0.02)
    assert float(out.v[0, 2]) == pytest.approx(-a * n * dt, rel=1e-9)
    assert torch.allclose(out.p[0, :2], torch.zeros(2, dtype=F64), atol=1e-12)


def test_minimum_thrust_from_hover_rotor_lag(params64):
    P = params64
    s = hover_state(1, P, z=2.0)
    c_min = P.collective_thrust_bounds[0]
    cmd = torch.tensor([[c_min, 0.0, 0.0, 0.0]], dtype=F64)
    ones, zeros = torch.ones(1, 1, dtype=F64), torch.zeros(1, 3, dtype=F64)
    early = full_substep(s, cmd, ones, zeros, P, 0.001)
    assert float(early.acc[0, 2]) > -0.01                  # rotors still at hover speed: no fall yet
    late = full_interval(s, cmd, 300, ones, zeros, P, 0.001)   # ~9 rotor time constants
    a = P.gravity - 4 * P.thrust_min / P.mass
    assert float(late.acc[0, 2]) == pytest.approx(-a, abs=2e-3)
    assert torch.allclose(late.motor, torch.full((1, 4), P.motor_speed_min, dtype=F64), atol=0.5)


def test_yaw_rate_command_tracked(params64):
    P = params64
    dyn = QuadrotorDynamics(P, delay_schedule(0.0, 0.02, 0.001), grad="none")
    s = hover_state(1, P)
    cmd = torch.tensor([[[9.81, 0.0, 0.0, 1.0]]], dtype=F64)
    ones = torch.ones(1, 1, dtype=F64)
    for _ in range(50):                                    # 1 s
        s = dyn.step(s, cmd, ones, torch.ones(1, 3, dtype=F64))
    assert float(s.omega[0, 2]) == pytest.approx(1.0, rel=0.02)
    assert float(s.omega[0, :2].abs().max()) < 1e-6
    assert abs(float(s.p[0, 2]) - 1.0) < 0.01
    # the attitude turned about body z by about the integral of the yaw rate
    yaw = math.atan2(float(s.R[0, 1, 0]), float(s.R[0, 0, 0]))
    assert 0.8 < yaw < 1.0


@pytest.mark.parametrize("dtype,tol,seconds", [(torch.float32, 1e-5, 10.0), (F64, 1e-12, 2.0)])
def test_rotation_stays_orthonormal(dtype, tol, seconds):
    P = QuadrotorParams.from_config(load_group("quadrotor", "example"), dtype=dtype)
    dyn = QuadrotorDynamics(P, delay_schedule(0.0, 0.02, 0.001), grad="none")
    s = hover_state(3, P, dtype=dtype)
    cmd = torch.tensor([[9.81, 1.0, -0.5, 2.0], [9.81, 3.0, 2.0, -1.0], [12.0, -5.0, 5.0, 3.5]], dtype=dtype)
    cmd = cmd.unsqueeze(1)
    ones = torch.ones(3, 1, dtype=dtype)
    for _ in range(int(round(seconds / 0.02))):
        s = dyn.step(s, cmd, ones, torch.ones(3, 3, dtype=dtype))
    err = (s.R @ s.R.transpose(-1, -2) - torch.eye(3, dtype=dtype)).flatten(1).norm(dim=-1)
    assert float(err.max()) < tol
    assert torch.allclose(s.omega, cmd[:, 0, 1:], atol=1e-3)   # the rates were actually tracked
    assert torch.isfinite(s.p).all()


def test_drag_opposes_body_velocity(params64):
    P = params64
    s = hover_state(1, P)
    s = s._replace(v=torch.tensor([[4.0, 0.0, 0.0]], dtype=F64))
    hover = torch.tensor([[9.81, 0.0, 0.0, 0.0]], dtype=F64)
    out = full_substep(s, hover, torch.ones(1, 1, dtype=F64), torch.ones(1, 3, dtype=F64), P, 0.001)
    k = 0.5 * 1.2 * 1.04 * 1e-3
    assert float(out.acc[0, 0]) == pytest.approx(-k * 16.0 / 0.2, rel=1e-9)
    out2 = full_substep(s, hover, torch.ones(1, 1, dtype=F64), torch.full((1, 3), 1.5, dtype=F64), P, 0.001)
    assert float(out2.acc[0, 0]) == pytest.approx(-1.5 * k * 16.0 / 0.2, rel=1e-9)


def test_skew_ref_sanity():
    w = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    x = torch.tensor([-0.5, 0.1, 2.0], dtype=F64)
    assert torch.allclose(skew_ref(w) @ x, torch.linalg.cross(w, x))


# ------------------------------------------------------------------------------- compiled blocks
def _block_case(P, n=8, seed=3):
    """A randomised batch (vehicle scales, wind, thrust and drag scales) and two commands."""
    g = torch.Generator().manual_seed(seed)
    s = random_full_state(n, P, seed)
    u = lambda: torch.cat((9.81 + torch.randn(n, 1, generator=g, dtype=F64), torch.randn(n, 3, generator=g, dtype=F64)), -1)
    Ps = P.scaled(1 + 0.2 * torch.rand(n, 1, generator=g, dtype=F64), 1 + 0.2 * torch.rand(n, 3, generator=g, dtype=F64),
                  1 + 0.2 * torch.rand(n, 1, generator=g, dtype=F64), 1 + 0.2 * torch.rand(n, 3, generator=g, dtype=F64))
    ts = 1 + 0.05 * torch.randn(n, 1, generator=g, dtype=F64)
    ds = 1 + 0.2 * torch.rand(n, 3, generator=g, dtype=F64)
    ext = 0.3 * torch.randn(n, 3, generator=g, dtype=F64)
    split = torch.randint(0, 12, (n,), generator=g)
    return s, u(), u(), split, ts, ds, Ps, ext


def test_compiled_interval_runs_blocks_as_one_reused_region_with_the_eager_values(params64):
    """Compiled, a control interval runs its integration steps as blocks of one nested compile region
    (compile time of one block, not of every step unrolled): 11 steps are two calls of the region
    plus one step inline, in both interval kinds, and the traced graph gives the eager values (float64).
    The compiled gradients: tests/test_slow.py (inductor)."""
    from torch._dynamo.testing import EagerAndRecordGraphs

    from quadtorch.dynamics.full import full_interval_split

    s, before, after, split, ts, ds, Ps, ext = _block_case(params64)
    both = lambda *a: (*full_interval(*a[:8]), *sum(full_interval_split(*a[:1], *a[8:]), ()))
    args = (s, before, 11, ts, ds, Ps, 0.001, ext, before, after, split, 11, ts, ds, Ps, 0.001, ext)
    torch._dynamo.reset()
    rec = EagerAndRecordGraphs()
    with native.using("off"):            # the torch code (the kernel replaces it where no graph is needed)
        out = torch.compile(both, backend=rec, fullgraph=True)(*args)
        ref = both(*args)
    (graph,) = rec.graphs
    calls = [n for n in graph.graph.nodes if n.op == "call_function" and "invoke_subgraph" in str(n.target)]
    assert len(calls) == 4                                   # 2 blocks per interval
    assert len({n.args[0].target for n in calls}) == 2       # one region per interval kind, reused
    for x, y in zip(out, ref):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    torch._dynamo.reset()
