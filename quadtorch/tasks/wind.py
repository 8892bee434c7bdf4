"""Wind: an external force on the vehicle, constant per episode plus gusts.

Off by default (both levels 0: the paper's task). Each episode draws a constant world-frame force
``F0 ~ N(0, force_std^2)`` per axis; gusts ``G`` follow an Ornstein-Uhlenbeck process with
stationary standard deviation ``gust_std`` and correlation time ``gust_time``, started from its
stationary distribution and advanced once per policy step (``G' = a G + sqrt(1 - a^2) gust_std xi``,
``a = exp(-dt / gust_time)``). The force acts in the full model as the extra acceleration
``(F0 + G) / m``; the surrogate backward does not see it (the cheap models know no disturbance).
The random numbers come from the task's reset draw (``F0``, ``G`` at the start) and from the
step's generator (``xi``), so a seed fixes them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError
from quadtorch.tasks.settings import read_settings


@dataclass(frozen=True)
class Wind:
    force_std: float = 0.0       # N, per world axis, the episode's constant force
    gust_std: float = 0.0        # N, per world axis, stationary std of the gusts
    gust_time: float = 1.0       # s, correlation time of the gusts

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, prefix: str = "task.wind") -> "Wind":
        wind = read_settings(cls, cfg, prefix)
        if not wind.gust_time > 0:
            raise ConfigError(f"{prefix}.gust_time", f"must be positive, got {wind.gust_time}")
        return wind

    @property
    def active(self) -> bool:
        return self.force_std > 0 or self.gust_std > 0

    @property
    def gusting(self) -> bool:
        return self.gust_std > 0

    @property
    def dim(self) -> int:
        """Width of ``TaskState.wind`` (``[F0, G]``) and of the reset's normal draw."""
        return 6 if self.active else 0

    def initial(self, normal: Tensor) -> Tensor:
        """``[N, 6]`` ``[F0, G]`` of new episodes from standard normal numbers ``[N, 6]``."""
        return torch.cat((normal[:, 0:3] * self.force_std, normal[:, 3:6] * self.gust_std), dim=-1)

    def advance(self, wind: Tensor, normal: Tensor | None, dt: float) -> Tensor:
        """The wind of the next step (the gusts advanced by one step of ``dt``)."""
        if normal is None:
            return wind
        a = math.exp(-dt / self.gust_time)
        gust = a * wind[:, 3:6] + math.sqrt(1.0 - a * a) * self.gust_std * normal
        return torch.cat((wind[:, 0:3], gust), dim=-1)

    @staticmethod
    def acceleration(wind: Tensor, mass: float) -> Tensor | None:
        """The world-frame acceleration ``(F0 + G) / m`` ``[N, 3]`` (``None`` without wind)."""
        if wind.shape[-1] == 0:
            return None
        return (wind[:, 0:3] + wind[:, 3:6]) / mass
