"""Observation noise: what a motion-capture system or a feature detector adds to the truth.

Off by default (every level 0: the paper's task). The random numbers are drawn once per step
from the step's generator (the draws of :meth:`ObservationNoise.plan`) and applied inside the pure step
(:meth:`ObservationNoise.apply`), so a seed fixes them and the step stays one compiled graph.
The reward, termination and the privileged teacher's observation use the true state.

* State observation: Gaussian noise on the position (m), a small random rotation of the attitude
  (rad, per axis) and Gaussian noise on the velocity (m/s), drawn afresh each step
  (``TaskState.obs_noise``).
* Feature observation: Gaussian pixel noise (px, converted to the normalised coordinates by the
  image size), per-feature dropout (the lost feature reads ``dropout_value`` in both
  coordinates) and outliers (a reading uniform over the image), applied to each new frame as it
  enters the frame history, so the history holds what the camera measured.

The first observation of an episode (before its first step) is noise-free.

:class:`FeatureGate` (``task.feature_gate``, off by default) is what a detector pipeline does
with such readings before the policy sees them: a feature whose new reading is lost (it reads
``dropout_value``) or jumped further than ``max_jump`` from its previous reading keeps the previous
one. The frame history then holds the gated readings, as the onboard pipeline would hand them on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError
from quadtorch.tasks.settings import read_settings
from quadtorch.utils.rotations import exp_so3

STATE_KEYS = ("position", "attitude", "velocity")
FEATURE_KEYS = ("pixel", "dropout", "outlier")
STATE_NOISE_DIM = 9          # p (3), rotation vector (3), v (3)


@dataclass(frozen=True)
class ObservationNoise:
    position: float = 0.0        # m, std per axis
    attitude: float = 0.0        # rad, std per axis of the rotation applied to R
    velocity: float = 0.0        # m/s, std per axis
    pixel: float = 0.0           # px, std per image coordinate
    dropout: float = 0.0         # probability per feature and frame
    dropout_value: float = 0.0   # normalised coordinates of a lost feature
    outlier: float = 0.0         # probability per feature and frame

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, prefix: str = "task.noise") -> "ObservationNoise":
        noise = read_settings(cls, cfg, prefix, signed=("dropout_value",))
        for key in ("dropout", "outlier"):
            if getattr(noise, key) > 1:
                raise ConfigError(f"{prefix}.{key}", f"is a probability, must lie in [0, 1], got {getattr(noise, key)}")
        return noise

    def active(self, obs_mode: str) -> bool:
        """Whether any noise applies to this observation mode."""
        keys = STATE_KEYS if obs_mode == "state" else FEATURE_KEYS
        return any(getattr(self, k) > 0 for k in keys)

    def state_dim(self, obs_mode: str) -> int:
        """Width of ``TaskState.obs_noise``."""
        return STATE_NOISE_DIM if obs_mode == "state" and self.active("state") else 0

    def plan(self, obs_mode: str, n: int, n_points: int) -> list[tuple[bool, tuple[int, ...]]]:
        """A step's random draws, ``(normal, shape)`` each (``torch.randn`` where ``normal``, else
        ``torch.rand``), in their order; none when no noise applies."""
        if not self.active(obs_mode):
            return []
        if obs_mode == "state":
            return [(True, (n, STATE_NOISE_DIM))]
        return [(True, (n, n_points, 2)), (False, (n, n_points, 4))]

    def from_draws(self, obs_mode: str, draws: Iterator[Tensor]) -> tuple[Tensor, Tensor | None] | None:
        """The step's random numbers ``(normal, uniform)`` (``None`` when no noise applies), taken from
        ``draws``, the numbers of :meth:`plan` in its order."""
        if not self.active(obs_mode):
            return None
        if obs_mode == "state":
            return next(draws), None
        return next(draws), next(draws)

    def state_noise(self, normal: Tensor) -> Tensor:
        """``[N, 9]`` noise of the state observation from standard normal numbers."""
        return torch.cat((normal[:, 0:3] * self.position, normal[:, 3:6] * self.attitude,
                          normal[:, 6:9] * self.velocity), dim=-1)

    def noisy_frame(self, frame: Tensor, normal: Tensor, uniform: Tensor, image_size: tuple[int, int]) -> Tensor:
        """A measured frame ``[N, M, 2]`` (normalised coordinates) from the true one."""
        if self.pixel > 0:
            frame = frame + torch.stack((normal[..., 0] * (2.0 * self.pixel / image_size[0]),
                                         normal[..., 1] * (2.0 * self.pixel / image_size[1])), dim=-1)
        if self.outlier > 0:
            wild = 2.0 * uniform[..., 2:4] - 1.0
            frame = torch.where((uniform[..., 1] < self.outlier).unsqueeze(-1), wild, frame)
        if self.dropout > 0:
            lost = (uniform[..., 0] < self.dropout).unsqueeze(-1)
            frame = torch.where(lost, torch.full_like(frame, self.dropout_value), frame)
        return frame

    @staticmethod
    def apply_state(p: Tensor, R: Tensor, v: Tensor, noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The measured ``(p, R, v)`` from the true ones and ``TaskState.obs_noise``."""
        if noise.shape[-1] == 0:
            return p, R, v
        return p + noise[:, 0:3], torch.matmul(R, exp_so3(noise[:, 3:6])), v + noise[:, 6:9]


@dataclass(frozen=True)
class FeatureGate:
    hold: bool = False           # gate the readings (false: pass them on, the paper's task)
    max_jump: float = 0.0        # normalised units per frame; 0: no jump test (only lost readings are held)

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, prefix: str = "task.feature_gate") -> "FeatureGate":
        cfg = {} if cfg is None else dict(cfg)
        for key in cfg:
            if key not in cls.__dataclass_fields__:
                raise ConfigError(f"{prefix}.{key}", f"unknown setting; known: {sorted(cls.__dataclass_fields__)}")
        hold, jump = cfg.get("hold", False), cfg.get("max_jump", 0.0)
        if not isinstance(hold, bool):
            raise ConfigError(f"{prefix}.hold", f"must be true or false, got {hold!r}")
        if isinstance(jump, bool) or not isinstance(jump, (int, float)) or not math.isfinite(jump) or jump < 0:
            raise ConfigError(f"{prefix}.max_jump", f"must be a finite number >= 0, got {jump!r}")
        return cls(hold, float(jump))

    @property
    def active(self) -> bool:
        return self.hold

    def apply(self, frame: Tensor, previous: Tensor, dropout_value: float) -> Tensor:
        """The gated new frame ``[N, M, 2]`` from the measured one and the previous gated frame."""
        bad = (frame == dropout_value).all(-1)
        if self.max_jump > 0:
            bad = bad | ((frame - previous).abs().amax(-1) > self.max_jump)
        return torch.where(bad.unsqueeze(-1), previous, frame)
