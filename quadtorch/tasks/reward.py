"""The paper's Huber reward (SPEC.md, "Reward")."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError


def huber_norm(x: Tensor, delta: float = 1.0) -> Tensor:
    """Huber loss of the Euclidean norm of ``x`` over the last axis, finite gradient at 0.

    ``0.5 |x|^2`` for ``|x| <= delta``, ``delta (|x| - 0.5 delta)`` beyond.
    """
    sq = (x * x).sum(-1)
    inside = sq <= delta * delta
    norm = torch.sqrt(torch.where(inside, torch.ones_like(sq), sq))
    return torch.where(inside, 0.5 * sq, delta * (norm - 0.5 * delta))


@dataclass(frozen=True)
class HoverReward:
    """Weights of the reward terms; values come from ``task.reward`` in ``conf/task/hover.yaml``."""

    position: float
    position_scale: float
    velocity: float
    body_rate: float
    action: float
    action_change: float
    huber_delta: float
    crash_penalty: bool

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], prefix: str = "task.reward") -> "HoverReward":
        kwargs = {}
        for key in cls.__dataclass_fields__:
            if key not in cfg:
                raise ConfigError(f"{prefix}.{key}", "missing")
            value = cfg[key]
            if key == "crash_penalty":
                if not isinstance(value, bool):
                    raise ConfigError(f"{prefix}.{key}", f"must be true or false, got {value!r}")
            elif not isinstance(value, (int, float)) or value < 0:
                raise ConfigError(f"{prefix}.{key}", f"must be a non-negative number, got {value!r}")
            kwargs[key] = value
        unknown = set(cfg) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"{prefix}.{sorted(unknown)[0]}", "unknown reward key")
        return cls(**kwargs)

    def rate(self, p: Tensor, v: Tensor, omega: Tensor, u: Tensor, u_prev: Tensor, goal: Tensor,
             u_hover: Tensor) -> Tensor:
        """Instantaneous reward ``r_t`` (per second); the per-step reward is ``dt r_t``."""
        d = self.huber_delta
        return -(
            self.position * huber_norm(self.position_scale * (p - goal), d)
            + self.velocity * huber_norm(v, d)
            + self.body_rate * huber_norm(omega, d)
            + self.action * huber_norm(u - u_hover, d)
            + self.action_change * huber_norm(u - u_prev, d)
        )
