"""Lagged simple model: its Jacobians, its physics against the full model, the lagged surrogate."""
from __future__ import annotations

import math

import pytest
import torch

from conftest import hover_state, random_full_state, random_rotations
from quadtorch.dynamics import QuadState, delay_schedule, full_interval, surrogate_step
from quadtorch.dynamics.lagged import (LagCoefficients, LaggedStep, lagged_step, thrust_and_alpha, thrust_and_alpha_vjp,
                                       thrust_and_alpha_vjp_inverse)

F64 = torch.float64


def _inputs(seed: int, omega_scale: float, n: int = 3):
    gen = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=gen, dtype=F64)
    R = random_rotations(n, gen)
    v = torch.randn(n, 3, generator=gen, dtype=F64)
    omega = omega_scale * torch.randn(n, 3, generator=gen, dtype=F64)
    alpha = 10.0 * torch.randn(n, 3, generator=gen, dtype=F64)
    c = 9.81 + torch.randn(n, 1, generator=gen, dtype=F64)
    u = torch.cat((9.81 + torch.randn(n, 1, generator=gen, dtype=F64),
                   omega_scale * torch.randn(n, 3, generator=gen, dtype=F64)), dim=-1)
    s = 1.0 + 0.05 * torch.rand(n, 1, generator=gen, dtype=F64)
    return [x.requires_grad_() for x in (p, R, v, omega, alpha, c, u)], s


@pytest.mark.parametrize("omega_scale", [2.0, 0.0])
@pytest.mark.parametrize("h", [0.02, 0.01])
def test_lagged_step_gradcheck(params64, omega_scale, h):
    co = LagCoefficients.from_params(params64, h)
    xs, s = _inputs(1, omega_scale)
    fn = lambda *a: LaggedStep.apply(*a, s, co, 9.81)  # noqa: E731
    assert torch.autograd.gradcheck(fn, tuple(xs), eps=1e-6, atol=1e-8)


def test_lagged_hand_vjp_equals_autograd(params64):
    co = LagCoefficients.from_params(params64, 0.02)
    xs, s = _inputs(2, 1.0)
    gen = torch.Generator().manual_seed(3)
    outs_a = LaggedStep.apply(*xs, s, co, 9.81)
    cot = [torch.randn(o.shape, generator=gen, dtype=F64) for o in outs_a]
    ga = torch.autograd.grad(outs_a, xs, cot)
    gb = torch.autograd.grad(lagged_step(*xs, s, co, 9.81), xs, cot)
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_lag_coefficients_integrate_the_linear_loop(params64):
    """The matrix exponential against a fine explicit integration of the same linear ODE."""
    P = params64
    h = 0.02
    co = LagCoefficients.from_params(P, h)
    K, tau = P.rate_gains, P.motor_time_constant
    rho = torch.tensor([0.0, 0.0, P.rotor_inertia / (tau * 2 * P.thrust_coefficient * P.kappa * P.hover_motor_speed)],
                       dtype=F64)
    w0, a0, u = torch.tensor([0.3, -0.2, 0.5], dtype=F64), torch.tensor([4.0, 1.0, -2.0], dtype=F64), \
        torch.tensor([1.0, -0.5, 0.8], dtype=F64)
    w, a, integral = w0.clone(), a0.clone(), torch.zeros(3, dtype=F64)
    n = 20000
    dt = h / n
    for _ in range(n):
        e = K * (u - w) - a
        integral = integral + dt * w
        w, a = w + dt * ((1 - rho) * a + rho * K * (u - w)), a + dt * e / tau
    assert torch.allclose(co.w_w * w0 + co.w_a * a0 + co.w_u * u, w, atol=1e-4)
    assert torch.allclose(co.a_w * w0 + co.a_a * a0 + co.a_u * u, a, atol=1e-3)
    assert torch.allclose(co.m_w * w0 + co.m_a * a0 + co.m_u * u, integral / h, atol=1e-4)
    # thrust: first order with the rotor time constant
    e = math.exp(-h / tau)
    assert co.e == pytest.approx(e) and co.e_m == pytest.approx(tau * (1 - e) / h)


def test_lagged_model_tracks_the_full_model_response(params64):
    """Body rates and thrust of the full model (1 kHz controller, rotors) under a step command
    from hover, against the lagged model run at the 20 ms policy step."""
    P = params64
    st = hover_state(1, P)
    one, drag = torch.ones(1, 1, dtype=F64), torch.ones(1, 3, dtype=F64)
    cmd = torch.tensor([[11.0, 1.0, -0.5, 0.3]], dtype=F64)
    co = LagCoefficients.from_params(P, 0.02)
    c, alpha = thrust_and_alpha(st.motor, one, P)
    omega = st.omega
    worst_rate = worst_thrust = 0.0
    simple_first_step = None
    for k in range(15):
        st = full_interval(st, cmd, 20, one, drag, P, 0.001)
        _, _, _, omega, alpha, c = lagged_step(st.p, st.R, st.v, omega, alpha, c, cmd, one, co, P.gravity)
        c_full, _ = thrust_and_alpha(st.motor, one, P)
        worst_rate = max(worst_rate, float((omega - st.omega).abs().max()))
        worst_thrust = max(worst_thrust, float((c - c_full).abs().max()))
        if k == 0:
            simple_first_step = float((cmd[:, 1:] - st.omega).abs().max())   # simple model: omega = omega_cmd
    # command steps of 0.3-1 rad/s and 1.2 m/s^2: the lagged model stays within 2 % of them
    assert worst_rate < 0.02, worst_rate
    assert worst_thrust < 0.03, worst_thrust
    assert simple_first_step > 0.4        # the simple model's instant rate is far off after one step


def test_thrust_and_alpha_vjp_inverse_is_the_inverse_map(params64):
    P = params64
    gen = torch.Generator().manual_seed(4)
    motor = P.hover_motor_speed * (1 + 0.2 * torch.rand(5, 4, generator=gen, dtype=F64))
    s = 1 + 0.05 * torch.rand(5, 1, generator=gen, dtype=F64)
    g_motor = torch.randn(5, 4, generator=gen, dtype=F64)
    g_c, g_a = thrust_and_alpha_vjp_inverse(motor, s, P, g_motor)
    assert torch.allclose(thrust_and_alpha_vjp(motor, s, P, g_c, g_a), g_motor, rtol=1e-10, atol=1e-12)
    # and the forward VJP is autograd's
    m = motor.clone().requires_grad_()
    c, a = thrust_and_alpha(m, s, P)
    (g,) = torch.autograd.grad((c * g_c).sum() + (a * g_a).sum(), m)
    assert torch.allclose(g, g_motor, rtol=1e-10, atol=1e-12)


def test_lagged_surrogate_forward_is_full_and_backward_is_lagged_model(params64):
    """Two control steps (with the 30 ms delay split): the forward pass equals the full model bit
    for bit; the gradients w.r.t. the initial (p, R, v, omega, rotor speeds) and all commands equal
    autograd through the lagged model linearised at the full model's own states."""
    P = params64
    sched = delay_schedule(0.03, 0.02, 0.001)
    lags = tuple(LagCoefficients.from_params(P, h) for h in sched.durations)
    n = 3
    s0 = random_full_state(n, P, 5)
    gen = torch.Generator().manual_seed(6)
    cmds = torch.cat((9.81 + torch.randn(n, 2, 2, 1, generator=gen, dtype=F64),
                      torch.randn(n, 2, 2, 3, generator=gen, dtype=F64)), dim=-1)    # [N, step, sub, 4]
    ts = torch.tensor([[1.0], [0.96], [1.05]], dtype=F64)
    ds = torch.tensor([[1.0, 1.0, 1.0], [0.6, 1.2, 1.4], [1.5, 0.5, 1.0]], dtype=F64)

    starts = [s0]
    for t in range(2):
        for k, nk in enumerate(sched.substeps):
            starts.append(full_interval(starts[-1], cmds[:, t, k], nk, ts, ds, P, sched.sim_dt))

    leaves = [x.clone().requires_grad_() for x in (s0.p, s0.R, s0.v, s0.omega, s0.motor)]
    c_sur = cmds.clone().requires_grad_()
    st = QuadState(*leaves[:4], leaves[4], s0.acc)
    for t in range(2):
        st = surrogate_step(st, c_sur[:, t], ts, ds, P, sched.substeps, sched.sim_dt, lags)
    for name, a, b in zip(QuadState._fields, st, starts[-1]):
        assert torch.equal(a, b), name
    assert st.motor.requires_grad and st.omega.requires_grad and not st.acc.requires_grad
    gen = torch.Generator().manual_seed(7)
    cot = [torch.randn(x.shape, generator=gen, dtype=F64) for x in (st.p, st.R, st.v, st.omega, st.motor)]

    def loss(*xs):
        return sum((g * x).sum() for g, x in zip(cot, xs))

    g_sur = torch.autograd.grad(loss(st.p, st.R, st.v, st.omega, st.motor), (*leaves, c_sur))

    # reference: straight-through chain of the lagged model; (c, alpha) read off the rotor speeds
    r = [x.clone().requires_grad_() for x in (s0.p, s0.R, s0.v, s0.omega, s0.motor)]
    c_ref = cmds.clone().requires_grad_()
    p, R, v, w = r[:4]
    c, a = thrust_and_alpha(r[4], ts, P)
    i = 0
    for t in range(2):
        for k in range(len(sched.substeps)):
            y = lagged_step(p, R, v, w, a, c, c_ref[:, t, k], ts, lags[k], P.gravity)
            i += 1
            c_t, a_t = thrust_and_alpha(starts[i].motor, ts, P)
            target = (starts[i].p, starts[i].R, starts[i].v, starts[i].omega, a_t, c_t)
            p, R, v, w, a, c = (yi + (ti - yi).detach() for yi, ti in zip(y, target))
    # rotor speeds at the end: the inverse of the (c, alpha) map, linearised at the final speeds
    m_end = starts[-1].motor
    f_lin = 2.0 * P.thrust_coefficient * ts * m_end
    wrench_g = torch.cat((c * P.mass, a * P.inertia), dim=-1)
    dm = (torch.linalg.solve(P.allocation, wrench_g.unsqueeze(-1)).squeeze(-1)) / f_lin
    motor_ref = m_end + dm - dm.detach()
    g_ref = torch.autograd.grad(loss(p, R, v, w, motor_ref), (*r, c_ref))
    for name, x, y in zip(("p", "R", "v", "omega", "motor", "commands"), g_sur, g_ref):
        assert torch.allclose(x, y, rtol=1e-9, atol=1e-10), name


def test_lagged_gradient_is_closer_to_full_than_simple(params64):
    """Gradient of a 0.6 s open-loop cost w.r.t. the command sequence, from hover."""
    from conftest import make_task
    grads = {}
    for mode in ("simple", "lagged", "full"):
        task = make_task(num_envs=4, grad=mode, dtype=F64, seed=3)
        task.reset()
        gen = torch.Generator().manual_seed(8)
        actions = (task.u_hover + torch.cat((torch.randn(30, 4, 1, generator=gen, dtype=F64),
                                             0.5 * torch.randn(30, 4, 3, generator=gen, dtype=F64)), -1)
                   ).requires_grad_()
        total = 0.0
        for t in range(30):
            total = total + task.step(actions[t]).reward.sum()
        (grads[mode],) = torch.autograd.grad(total, actions)
    cos = {m: float(torch.nn.functional.cosine_similarity(grads[m].flatten(), grads["full"].flatten(), dim=0))
           for m in ("simple", "lagged")}
    assert cos["lagged"] > 0.99, cos
    assert cos["lagged"] > cos["simple"], cos
