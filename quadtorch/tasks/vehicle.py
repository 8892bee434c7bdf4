"""Per-episode randomisation of the vehicle beyond thrust and drag, and of the command delay.

Off by default (every range ``[1, 1]``, ``delay: null``: the paper's task). Each episode draws,
uniformly in its range, a scale of the mass, of each principal inertia, of the motor time
constant and of each rate-controller gain, and a command delay in whole integration steps; they
live in ``TaskState.vehicle`` (``[N, 9]``: mass, inertia (3), motor time constant, gains (3),
delay in integration steps; ``[N, 0]`` when off).

* The full model simulates the drawn vehicle; its rate controller and mixer keep the nominal mass
  and inertia (a flight controller is tuned to the nominal vehicle) and run the drawn gains
  (:meth:`QuadrotorParams.scaled`).
* The drawn delay replaces ``task.delay``: each environment's control interval switches from
  the older to the newer command at its own integration step (:func:`split_commands`), exact for
  every drawn value.
* The surrogate backward stays the cheap model of the nominal vehicle (its sub-interval lengths
  follow the drawn delay), so the gradient costs what it did.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.dynamics import QuadrotorParams
from quadtorch.errors import ConfigError
from quadtorch.tasks.settings import read_range

SCALE_KEYS = ("mass_scale", "inertia_scale", "motor_time_constant_scale", "rate_gain_scale")
_WIDTHS = (1, 3, 1, 3)          # columns of each scale in TaskState.vehicle
DIM = sum(_WIDTHS) + 1          # + the delay in integration steps


@dataclass(frozen=True)
class ThrustDragRandomization:
    """The paper's per-episode randomisation (``task.randomize``): a rotor-thrust scale and a drag
    scale per axis, uniform in ``task.randomization.thrust_scale`` / ``drag_scale``; off: ones."""
    thrust_scale: tuple[float, float] = (1.0, 1.0)
    drag_scale: tuple[float, float] = (1.0, 1.0)
    active: bool = False

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], active: bool) -> "ThrustDragRandomization":
        return cls(read_range(cfg, "thrust_scale", "task.randomization"),
                   read_range(cfg, "drag_scale", "task.randomization"), bool(active))

    def draw(self, uniform: Tensor) -> tuple[Tensor, Tensor]:
        """``(thrust scale [N, 1], drag scale [N, 3])`` from uniform numbers ``[N, 4]``."""
        if not self.active:
            return uniform.new_ones(uniform.shape[0], 1), uniform.new_ones(uniform.shape[0], 3)
        (tlo, thi), (dlo, dhi) = self.thrust_scale, self.drag_scale
        return tlo + (thi - tlo) * uniform[:, 0:1], dlo + (dhi - dlo) * uniform[:, 1:4]


@dataclass(frozen=True)
class VehicleRandomization:
    mass_scale: tuple[float, float] = (1.0, 1.0)
    inertia_scale: tuple[float, float] = (1.0, 1.0)              # per axis
    motor_time_constant_scale: tuple[float, float] = (1.0, 1.0)
    rate_gain_scale: tuple[float, float] = (1.0, 1.0)            # per axis
    delay: tuple[float, float] | None = None                     # s; None: the task's fixed delay

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, sim_dt: float,
                    prefix: str = "task.randomization") -> "VehicleRandomization":
        """The ranges of ``task.randomization`` (missing keys: off, as in configs stored before them)."""
        cfg = {} if cfg is None else cfg
        vals = {key: read_range(cfg, key, prefix) if key in cfg else (1.0, 1.0) for key in SCALE_KEYS}
        for key in SCALE_KEYS:
            if vals[key][0] <= 0:
                raise ConfigError(f"{prefix}.{key}", f"scales must be positive, got {list(vals[key])}")
        delay = None if cfg.get("delay") is None else read_range(cfg, "delay", prefix)
        if delay is not None:
            for s in delay:
                if abs(s / sim_dt - round(s / sim_dt)) > 1e-6:
                    raise ConfigError(f"{prefix}.delay", f"{s} s is not a multiple of the integration step {sim_dt} s")
        return cls(**vals, delay=delay)

    @property
    def active(self) -> bool:
        return self.delay is not None or self.scales_vehicle

    @property
    def scales_vehicle(self) -> bool:
        """Whether any vehicle scale is drawn (not only the delay)."""
        return any(getattr(self, k) != (1.0, 1.0) for k in SCALE_KEYS)

    @property
    def dim(self) -> int:
        """Width of ``TaskState.vehicle`` and of the reset's uniform draw."""
        return DIM if self.active else 0

    def delay_steps(self, sim_dt: float) -> tuple[int, int]:
        """The drawn delay's range in integration steps."""
        lo, hi = self.delay
        return round(lo / sim_dt), round(hi / sim_dt)

    def initial(self, uniform: Tensor, nominal_delay_steps: int, sim_dt: float) -> Tensor:
        """``TaskState.vehicle`` ``[N, 9]`` of new episodes from uniform numbers ``[N, 9]``."""
        cols, i = [], 0
        for key, w in zip(SCALE_KEYS, _WIDTHS):
            lo, hi = getattr(self, key)
            cols.append(lo + (hi - lo) * uniform[:, i:i + w])
            i += w
        if self.delay is None:
            cols.append(torch.full_like(uniform[:, i:], float(nominal_delay_steps)))
        else:                                 # whole steps, each value of [lo, hi] equally likely
            lo, hi = self.delay_steps(sim_dt)
            cols.append(torch.floor(lo + (hi - lo + 1) * uniform[:, i:]).clamp(max=hi))
        return torch.cat(cols, dim=-1)

    @staticmethod
    def params(nominal: QuadrotorParams, vehicle: Tensor) -> QuadrotorParams:
        """The batch of vehicles of ``TaskState.vehicle`` (:meth:`QuadrotorParams.scaled`)."""
        return nominal.scaled(vehicle[:, 0:1], vehicle[:, 1:4], vehicle[:, 4:5], vehicle[:, 5:8])

    @staticmethod
    def delay_of(vehicle: Tensor) -> Tensor:
        """Each environment's command delay in integration steps ``[N]`` (long)."""
        return vehicle[:, 8].round().long()
