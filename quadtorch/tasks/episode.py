"""Episode length: when an episode that has not crashed ends, and the time its crash cost counts.

A component of a task (``task.episode``), like the initial distributions, the noise and the wind.
The length is a tensor, so that changing it (the evaluator's 3 s and 10 s episodes) does not
recompile a compiled step.
"""
from __future__ import annotations

import torch
from torch import Tensor

from quadtorch.errors import ConfigError


class EpisodeLength:
    """Episodes of ``steps`` policy steps (``task.episode_steps``)."""

    def __init__(self, steps: int, device: torch.device):
        self._steps = torch.zeros((), dtype=torch.long, device=device)
        self.steps = steps

    @property
    def steps(self) -> int:
        return int(self._steps)

    @steps.setter
    def steps(self, steps: int) -> None:
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
            raise ConfigError("task.episode_steps", f"must be a positive integer, got {steps!r}")
        self._steps.fill_(steps)

    def truncated(self, t_next: Tensor, terminated: Tensor) -> Tensor:
        """``[N]`` bool: the length reached at step ``t_next`` without a crash."""
        return (t_next >= self._steps) & ~terminated

    def steps_left(self, t_next: Tensor) -> Tensor:
        """``[N]`` policy steps from ``t_next`` to the end of the episode (0 past it)."""
        return (self._steps - t_next).clamp(min=0)
