"""Surrogate gradients: full model forward, simple-model Jacobians backward.

``SurrogateStep`` advances the full model over one control interval (one or more
sub-intervals, each under its own delayed command) without building an autograd graph. Its
backward applies, sub-interval by sub-interval in reverse, the simple model's vector-Jacobian
product at the saved (state, input) of that sub-interval (paper, "Fast Surrogate Gradients").
Saved memory per control step is one attitude and one command per sub-interval: it does not
grow with the number of 1 ms integration steps.
"""
from __future__ import annotations

import torch
from torch import Tensor

from quadtorch.dynamics.full import QuadState, full_interval
from quadtorch.dynamics.params import QuadrotorParams
from quadtorch.dynamics.simple import simple_step_vjp


class SurrogateStep(torch.autograd.Function):
    """``(p, R, v, omega, commands, motor, acc, thrust_scale, drag_scale) -> next state``.

    ``commands`` is ``[N, K, 4]``, one command per sub-interval; ``substeps[k]`` integration
    steps of length ``sim_dt`` run under ``commands[:, k]``. Gradients reach ``p, R, v`` and
    ``commands``; rotor speeds and acceleration carry none; the returned body rate takes the
    gradient of ``omega_next = commands[:, -1, 1:]``.
    """

    @staticmethod
    def forward(ctx, p: Tensor, R: Tensor, v: Tensor, omega: Tensor, commands: Tensor, motor: Tensor,
                acc: Tensor, thrust_scale: Tensor, drag_scale: Tensor, params: QuadrotorParams,
                substeps: tuple[int, ...], sim_dt: float):
        state = QuadState(p, R, v, omega, motor, acc)
        starts = []
        for k, n in enumerate(substeps):
            starts.append(state.R)
            state = full_interval(state, commands[:, k], n, thrust_scale, drag_scale, params, sim_dt)
        ctx.save_for_backward(torch.stack(starts, dim=1), commands)
        ctx.durations = tuple(n * sim_dt for n in substeps)
        ctx.mark_non_differentiable(state.motor, state.acc)
        return state.p, state.R, state.v, state.omega, state.motor, state.acc

    @staticmethod
    def backward(ctx, g_p, g_R, g_v, g_omega, _g_motor, _g_acc):
        R_starts, commands = ctx.saved_tensors
        grads = [None] * len(ctx.durations)
        for k in range(len(ctx.durations) - 1, -1, -1):
            g_p, g_R, g_v, g_u = simple_step_vjp(R_starts[:, k], commands[:, k], ctx.durations[k], g_p, g_R, g_v)
            grads[k] = g_u
        last = grads[-1]
        grads[-1] = torch.cat((last[..., :1], last[..., 1:] + g_omega), dim=-1)
        return g_p, g_R, g_v, None, torch.stack(grads, dim=1), None, None, None, None, None, None, None


def surrogate_step(state: QuadState, commands: Tensor, thrust_scale: Tensor, drag_scale: Tensor,
                   params: QuadrotorParams, substeps: tuple[int, ...], sim_dt: float) -> QuadState:
    """Functional wrapper of :class:`SurrogateStep` on a :class:`QuadState`."""
    out = SurrogateStep.apply(state.p, state.R, state.v, state.omega, commands, state.motor, state.acc,
                              thrust_scale, drag_scale, params, tuple(substeps), float(sim_dt))
    return QuadState(*out)
