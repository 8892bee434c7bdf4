"""Surrogate gradients: full model forward, a cheap model's Jacobians backward.

``SurrogateStep`` advances the full model over one control interval (one or more
sub-intervals, each under its own delayed command) without building an autograd graph. Its
backward applies, sub-interval by sub-interval in reverse, the vector-Jacobian product of a
cheap model at the saved state and input of that sub-interval (paper, "Fast Surrogate
Gradients"):

* ``lags is None``: the simple model of the paper (:mod:`quadtorch.dynamics.simple`, state
  ``p, R, v``). Rotor speeds carry no gradient and the body rate the reward penalises takes
  its gradient as if ``omega_next = omega_cmd`` of the last sub-interval.
* ``lags`` given (one :class:`LagCoefficients` per sub-interval): the lagged simple model
  (:mod:`quadtorch.dynamics.lagged`), which also carries the body rate and, through the
  rotor speeds, the thrust and angular acceleration.

Saved memory per control step is a few vectors per sub-interval: it does not grow with the
number of 1 ms integration steps.
"""
from __future__ import annotations

import torch
from torch import Tensor

from quadtorch.dynamics.full import QuadState, full_interval_segments, full_interval_split
from quadtorch.dynamics.lagged import (LagCoefficients, lagged_step_vjp, thrust_and_alpha, thrust_and_alpha_vjp,
                                       thrust_and_alpha_vjp_inverse)
from quadtorch.dynamics.params import QuadrotorParams
from quadtorch.dynamics.simple import simple_step_vjp


class SurrogateStep(torch.autograd.Function):
    """``(p, R, v, omega, commands, motor, acc, thrust_scale, drag_scale) -> next state``.

    ``external`` (an extra world-frame acceleration, wind) acts in the forward pass only: the
    backward stays the cheap model's, which knows no disturbance.

    ``commands`` is ``[N, K, 4]``, one command per sub-interval; ``substeps[k]`` integration
    steps of length ``sim_dt`` run under ``commands[:, k]``. Gradients reach ``p, R, v`` and
    ``commands`` (and, with ``lags``, ``omega`` and ``motor``); the acceleration carries none.

    A command delay drawn per episode: ``split`` ``[N]`` gives each environment its own point in
    the interval of ``sum(substeps)`` steps where ``commands[:, 1]`` takes over from
    ``commands[:, 0]``; the backward then runs the cheap model over the two sub-intervals of
    that environment's lengths (the lagged model's coefficients from ``lag_table``,
    :meth:`LagCoefficients.table`; ``lags`` only switches it on). ``sim_params``: the parameters
    the forward pass simulates (randomised per episode, :meth:`QuadrotorParams.scaled`); the
    backward keeps ``params``, the nominal vehicle, so the gradient's cost does not change.
    """

    @staticmethod
    def forward(ctx, p: Tensor, R: Tensor, v: Tensor, omega: Tensor, commands: Tensor, motor: Tensor,
                acc: Tensor, thrust_scale: Tensor, drag_scale: Tensor, params: QuadrotorParams,
                substeps: tuple[int, ...], sim_dt: float, lags: tuple[LagCoefficients, ...] | None = None,
                external: Tensor | None = None, split: Tensor | None = None,
                sim_params: QuadrotorParams | None = None, lag_table: LagCoefficients | None = None):
        state = QuadState(p, R, v, omega, motor, acc)
        sim = params if sim_params is None else sim_params
        saved = []
        if split is None:
            state, starts = full_interval_segments(state, commands, substeps, thrust_scale, drag_scale, sim, sim_dt,
                                                   external)
            for sub in starts:
                saved += [sub.R] if lags is None else [sub.R, sub.omega, sub.motor]
            ctx.durations = tuple(n * sim_dt for n in substeps)
        else:
            n = sum(substeps)
            start = state
            state, mid = full_interval_split(state, commands[:, 0], commands[:, 1], split, n, thrust_scale,
                                             drag_scale, sim, sim_dt, external)
            for sub in (start, mid):
                saved += [sub.R] if lags is None else [sub.R, sub.omega, sub.motor]
            h0 = split.unsqueeze(-1).to(p.dtype) * sim_dt
            ctx.durations = (h0, n * sim_dt - h0)
            if lags is not None:
                lags = (lag_table.select(split), lag_table.select(n - split))
        if lags is not None:
            saved.append(state.motor)
        ctx.save_for_backward(commands, thrust_scale, *saved)
        ctx.params = params
        ctx.lags = lags
        if lags is None:
            ctx.mark_non_differentiable(state.motor, state.acc)
        else:
            ctx.mark_non_differentiable(state.acc)
        return state.p, state.R, state.v, state.omega, state.motor, state.acc

    @staticmethod
    def backward(ctx, g_p, g_R, g_v, g_omega, g_motor, _g_acc):
        commands, s, *saved = ctx.saved_tensors
        K = len(ctx.durations)
        grads = [None] * K
        if ctx.lags is None:
            for k in range(K - 1, -1, -1):
                g_p, g_R, g_v, g_u = simple_step_vjp(saved[k], commands[:, k], ctx.durations[k], g_p, g_R, g_v)
                grads[k] = g_u
            last = grads[-1]
            grads[-1] = torch.cat((last[..., :1], last[..., 1:] + g_omega), dim=-1)
            g_omega_in = g_motor_in = None
        else:
            P = ctx.params
            # (autograd hands unused outputs zero gradients: ctx.materialize_grads is on)
            g_c, g_alpha = thrust_and_alpha_vjp_inverse(saved[-1], s, P, g_motor)
            for k in range(K - 1, -1, -1):
                R, omega, motor = saved[3 * k: 3 * k + 3]
                c, alpha = thrust_and_alpha(motor, s, P)
                g_p, g_R, g_v, g_omega, g_alpha, g_c, g_u = lagged_step_vjp(
                    R, omega, alpha, c, commands[:, k], s, ctx.lags[k], g_p, g_R, g_v, g_omega, g_alpha, g_c)
                grads[k] = g_u
            g_omega_in = g_omega
            g_motor_in = thrust_and_alpha_vjp(saved[2], s, P, g_c, g_alpha)
        return (g_p, g_R, g_v, g_omega_in, torch.stack(grads, dim=1), g_motor_in,
                None, None, None, None, None, None, None, None, None, None, None)


def surrogate_step(state: QuadState, commands: Tensor, thrust_scale: Tensor, drag_scale: Tensor,
                   params: QuadrotorParams, substeps: tuple[int, ...], sim_dt: float,
                   lags: tuple[LagCoefficients, ...] | None = None, external: Tensor | None = None,
                   split: Tensor | None = None, sim_params: QuadrotorParams | None = None,
                   lag_table: LagCoefficients | None = None) -> QuadState:
    """Functional wrapper of :class:`SurrogateStep` on a :class:`QuadState`."""
    out = SurrogateStep.apply(state.p, state.R, state.v, state.omega, commands, state.motor, state.acc,
                              thrust_scale, drag_scale, params, tuple(substeps), float(sim_dt), lags, external,
                              split, sim_params, lag_table)
    return QuadState(*out)
