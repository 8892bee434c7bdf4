"""The control-step dynamics used by tasks: full model forward, chosen gradient mode."""
from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from quadtorch.dynamics.delay import DelaySchedule
from quadtorch.dynamics.full import QuadState, full_interval
from quadtorch.dynamics.lagged import LagCoefficients
from quadtorch.dynamics.params import QuadrotorParams
from quadtorch.dynamics.surrogate import surrogate_step
from quadtorch.errors import ConfigError

GradMode = Literal["simple", "lagged", "full", "none"]
GRAD_MODES = ("simple", "lagged", "full", "none")
SURROGATE_MODES = ("simple", "lagged")
DIFFERENTIABLE_MODES = (*SURROGATE_MODES, "full")   # the modes that give simulator gradients


def check_grad_mode(grad: str, key: str = "grad") -> str:
    if grad not in GRAD_MODES:
        raise ConfigError(key, f"must be one of {GRAD_MODES}, got {grad!r}")
    return grad


class QuadrotorDynamics:
    """One policy step of the full model with a command delay and a gradient mode.

    * ``simple``: full model forward, simple-model Jacobians backward (:class:`SurrogateStep`);
    * ``lagged``: full model forward, Jacobians of the simple model with the rate loop and
      rotor lag (:mod:`quadtorch.dynamics.lagged`) backward;
    * ``full``: autograd through every 1 ms integration step;
    * ``none``: no graph at all.
    """

    def __init__(self, params: QuadrotorParams, schedule: DelaySchedule, grad: GradMode = "simple"):
        self.params = params
        self.schedule = schedule
        self.grad = check_grad_mode(grad)
        self.lags = tuple(LagCoefficients.from_params(params, h) for h in schedule.durations)

    def step(self, state: QuadState, commands: Tensor, thrust_scale: Tensor, drag_scale: Tensor,
             grad: GradMode | None = None, external: Tensor | None = None) -> QuadState:
        """``commands``: ``[N, K, 4]``, the delayed command of each sub-interval of the schedule;
        ``grad``: the gradient mode of this step (``None``: the default given at construction);
        ``external``: an extra world-frame acceleration ``[N, 3]`` (wind; no gradient reaches it)."""
        P, sched = self.params, self.schedule
        grad = self.grad if grad is None else grad
        if grad in SURROGATE_MODES:
            lags = self.lags if grad == "lagged" else None
            return surrogate_step(state, commands, thrust_scale, drag_scale, P, sched.substeps, sched.sim_dt, lags,
                                  external)
        if grad == "none":
            with torch.no_grad():
                return self._full(state.detach(), commands.detach(), thrust_scale, drag_scale, external)
        return self._full(state, commands, thrust_scale, drag_scale, external)

    def _full(self, state, commands, thrust_scale, drag_scale, external=None) -> QuadState:
        for k, n in enumerate(self.schedule.substeps):
            state = full_interval(state, commands[:, k], n, thrust_scale, drag_scale, self.params, self.schedule.sim_dt,
                                  external)
        return state
