"""The control-step dynamics used by tasks: full model forward, chosen gradient mode."""
from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from quadtorch.dynamics import native
from quadtorch.dynamics.delay import DelaySchedule
from quadtorch.dynamics.full import QuadState, full_interval_segments, full_interval_split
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
        self.substeps = sum(schedule.substeps)          # integration steps per control interval
        self.lag_table = LagCoefficients.table(params, schedule.sim_dt, self.substeps)
        # the C++ full model is built (or being built, in a thread) before any graph that calls it is traced
        native.prepare(background=True)

    def step(self, state: QuadState, commands: Tensor, thrust_scale: Tensor, drag_scale: Tensor,
             grad: GradMode | None = None, external: Tensor | None = None, split: Tensor | None = None,
             params: QuadrotorParams | None = None) -> QuadState:
        """``commands``: ``[N, K, 4]``, the delayed command of each sub-interval of the schedule;
        ``grad``: the gradient mode of this step (``None``: the default given at construction);
        ``external``: an extra world-frame acceleration ``[N, 3]`` (wind; no gradient reaches it).

        Per-episode randomisation: ``split`` ``[N]`` (a delay of each environment's own, see
        :func:`split_commands`) replaces the schedule, ``commands`` then ``[N, 2, 4]``;
        ``params`` (:meth:`QuadrotorParams.scaled`) is the vehicle the full model simulates, while
        the surrogate backward stays the nominal vehicle's."""
        P, sched = self.params, self.schedule
        grad = self.grad if grad is None else grad
        if grad in SURROGATE_MODES:
            lags = self.lags if grad == "lagged" else None
            return surrogate_step(state, commands, thrust_scale, drag_scale, P, sched.substeps, sched.sim_dt, lags,
                                  external, split, params, self.lag_table)
        if grad == "none":
            with torch.no_grad():
                return self._full(state.detach(), commands.detach(), thrust_scale, drag_scale, external, split, params)
        return self._full(state, commands, thrust_scale, drag_scale, external, split, params)

    def _full(self, state, commands, thrust_scale, drag_scale, external=None, split=None, params=None) -> QuadState:
        P = self.params if params is None else params
        if split is not None:
            return full_interval_split(state, commands[:, 0], commands[:, 1], split, self.substeps, thrust_scale,
                                       drag_scale, P, self.schedule.sim_dt, external, keep_split=False)[0]
        return full_interval_segments(state, commands, self.schedule.substeps, thrust_scale, drag_scale, P,
                                      self.schedule.sim_dt, external, keep_starts=False)[0]


def split_commands(history: Tensor, delay_steps: Tensor, substeps: int) -> tuple[Tensor, Tensor]:
    """The commands of one control interval under a delay of each environment's own.

    ``history[:, j]`` is the command issued ``j`` steps back (this step's at 0); ``delay_steps``
    ``[N]`` the delay in integration steps, ``substeps`` per control interval. With
    ``delay = n substeps + r`` the first ``r`` integration steps run on the command issued ``n + 1``
    steps back and the rest on the one issued ``n`` back (:func:`delay_schedule`, per environment).
    Returns ``commands`` ``[N, 2, 4]`` (those two, gathered: differentiable) and ``split`` = ``r``."""
    n = torch.div(delay_steps, substeps, rounding_mode="floor")
    r = delay_steps - n * substeps
    idx = torch.stack((n + 1, n), dim=1).clamp(max=history.shape[1] - 1)
    commands = torch.gather(history, 1, idx.unsqueeze(-1).expand(-1, -1, history.shape[-1]))
    return commands, r
