"""Trajectory tracking: the hover task with its fixed goal replaced by a moving reference.

Everything but the target is the hover task's (vehicle, delay, box, reward weights, domain
randomisation, auto-reset, compilation). The task overrides the target hooks of
:class:`~quadtorch.tasks.HoverTask`:

* ``ref`` (per episode): the reference's parameters (a phase, or the waypoints), drawn at reset;
* :meth:`target`: reference position and velocity at the step's time; the reward is the hover
  reward of the tracking error (position and velocity relative to the reference);
* :meth:`target_observation`: the reference position at the ``preview`` times ahead relative to the
  vehicle (and, in the state observation, the velocity error), placed before the last actions;
* episodes start within ``start_spread`` of the reference's start, at its velocity.

``python train.py task=track`` (``task/reference=figure8 | circle | waypoints``) trains on it; the
evaluation reports the tracking RMSE and the share of the time within ``eval.tracking_tol``.
"""
from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError
from quadtorch.tasks.hover import HoverTask, TaskState, _number
from quadtorch.tasks.references import make_reference
from quadtorch.tasks.registry import register_task


@register_task("track")
class TrackTask(HoverTask):
    moving_target = True

    def __init__(self, task_cfg: Mapping[str, Any], quad_cfg: Mapping[str, Any], camera_cfg: Mapping[str, Any] | None,
                 num_envs: int, *args, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                 **kwargs):
        self.reference = make_reference(task_cfg.get("reference"), torch.device(device), dtype)
        self.reference_noise_dim = self.reference.noise_dim
        preview = task_cfg.get("preview")
        if not isinstance(preview, (list, tuple)) or not preview or \
                not all(isinstance(h, (int, float)) and not isinstance(h, bool) and h >= 0 for h in preview):
            raise ConfigError("task.preview", f"must be a non-empty list of times >= 0 (s), got {preview!r}")
        self.preview = [float(h) for h in preview]
        self.start_spread = _number(task_cfg, "start_spread", strict=False)
        self.position_bound = _number(task_cfg, "obs_position_bound")
        super().__init__(task_cfg, quad_cfg, camera_cfg, num_envs, *args, device=device, dtype=dtype, **kwargs)
        points = self.reference.points()
        if points is not None:
            lo, hi = self.box_low + self.start_spread, self.box_high - self.start_spread
            if not bool(((points > lo) & (points < hi)).all()):
                raise ConfigError("task.reference", "leaves the world box (shrunk by task.start_spread)")

    # ------------------------------------------------------------------ target hooks
    def target(self, t: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
        return self.reference.at(t.to(self.dtype) * self.dt, ref)

    def target_observation(self, state: TaskState, privileged: bool) -> Tensor:
        tau = state.t.to(self.dtype) * self.dt
        q = state.quad
        parts = [self.reference.at(tau + h, state.ref)[0] - q.p for h in self.preview]
        if privileged:
            parts.append(self.reference.at(tau, state.ref)[1] - q.v)
        return torch.cat(parts, dim=-1)

    def target_observation_scale(self, privileged: bool) -> tuple[Tensor, Tensor]:
        t = dict(device=self.device, dtype=self.dtype)
        scale = [torch.full((3 * len(self.preview),), 1.0 / self.position_bound, **t)]
        if privileged:
            scale.append(torch.full((3,), 1.0 / self.v_bound, **t))
        scale = torch.cat(scale)
        return scale, torch.zeros_like(scale)

    def draw_reference(self, uniform: Tensor) -> Tensor:
        return self.reference.draw(uniform)

    def start_position(self, p_box: Tensor, uniform: Tensor, ref: Tensor) -> Tensor:
        p0, _ = self.reference.at(torch.zeros_like(uniform[:, 0]), ref)
        return p0 + self.start_spread * (2.0 * uniform - 1.0)

    def start_velocity(self, v_noise: Tensor, ref: Tensor) -> Tensor:
        _, v0 = self.reference.at(torch.zeros_like(v_noise[:, 0]), ref)
        return v0 + v_noise

    def _initial_state(self, p, R, v, omega, thrust_scale, drag_scale, ref: Tensor | None = None,
                       wind: Tensor | None = None, vehicle: Tensor | None = None) -> TaskState:
        if ref is None:         # a state given by pose (state_from): the reference of mid-range noise
            ref = self.reference.draw(torch.full((p.shape[0], self.reference.noise_dim), 0.5, device=p.device,
                                                 dtype=p.dtype))
        return super()._initial_state(p, R, v, omega, thrust_scale, drag_scale, ref, wind, vehicle)
