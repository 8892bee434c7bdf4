"""Reference trajectories of the tracking task: pure functions of time and per-episode parameters.

A reference draws its per-episode parameters ``ref [N, K]`` from uniform noise once per episode
(:meth:`Reference.draw`) and gives the reference position and velocity at time ``tau [N]`` s into
the episode (:meth:`Reference.at`), batched and differentiable-free (the reference is data, not a
decision). Each is one YAML of ``conf/task/reference/``, chosen with ``task/reference=<name>``.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError
from quadtorch.tasks.hover import _number
from quadtorch.tasks.settings import read_floats


P = "task.reference"      # the config prefix of every key read here


class Reference(ABC):
    """Base of the references: ``noise_dim`` uniform numbers per episode make ``ref [N, ref_dim]``."""

    noise_dim = 0
    ref_dim = 0

    @abstractmethod
    def draw(self, uniform: Tensor) -> Tensor:
        """Per-episode parameters ``[N, ref_dim]`` from uniform noise ``[N, noise_dim]``."""

    @abstractmethod
    def at(self, tau: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
        """Reference position and velocity ``[N, 3]`` at ``tau [N]`` s into the episode."""

    def points(self) -> Tensor | None:
        """Every position the reference can take, ``[M, 3]`` (``None``: drawn per episode), for the
        check that it stays inside the world box."""
        return None


class _Periodic(Reference):
    """A closed curve ``center + shape(omega tau + phase)``; the phase is drawn per episode (or 0)."""

    noise_dim = 1
    ref_dim = 1

    def __init__(self, cfg: Mapping[str, Any], device: torch.device, dtype: torch.dtype):
        self.center = torch.tensor(read_floats(cfg, "center", 3, P), device=device, dtype=dtype)
        self.speed = _number(cfg, "speed", P)
        self.random_phase = bool(cfg.get("random_phase", True))

    def draw(self, uniform: Tensor) -> Tensor:
        return 2.0 * math.pi * uniform if self.random_phase else torch.zeros_like(uniform)

    def points(self) -> Tensor:
        s = torch.linspace(0.0, 2.0 * math.pi, 257, device=self.center.device, dtype=self.center.dtype)
        p, _ = self.shape(s)
        return self.center + p

    def at(self, tau: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
        s = self.omega * tau + ref[:, 0]
        p, dp = self.shape(s)
        return self.center + p, self.omega * dp

    @abstractmethod
    def shape(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """The unit-rate curve and its derivative at parameter ``s [N]``, ``[N, 3]`` each."""


class Figure8(_Periodic):
    """Lemniscate of Gerono in a horizontal plane: ``x = a sin s``, ``y = (b / 2) sin 2s`` with
    ``size = [2a, b]``; its speed peaks (``speed``) where it crosses the center."""

    def __init__(self, cfg: Mapping[str, Any], device: torch.device, dtype: torch.dtype):
        super().__init__(cfg, device, dtype)
        sx, sy = read_floats(cfg, "size", 2, P)
        if not (sx > 0 and sy > 0):
            raise ConfigError(f"{P}.size", f"must be positive, got {[sx, sy]}")
        self.a, self.b = sx / 2.0, sy
        self.omega = self.speed / math.hypot(self.a, self.b)

    def shape(self, s: Tensor) -> tuple[Tensor, Tensor]:
        z = torch.zeros_like(s)
        p = torch.stack((self.a * torch.sin(s), 0.5 * self.b * torch.sin(2.0 * s), z), dim=-1)
        dp = torch.stack((self.a * torch.cos(s), self.b * torch.cos(2.0 * s), z), dim=-1)
        return p, dp


class Circle(_Periodic):
    """A horizontal circle of ``radius`` flown at constant ``speed``."""

    def __init__(self, cfg: Mapping[str, Any], device: torch.device, dtype: torch.dtype):
        super().__init__(cfg, device, dtype)
        self.radius = _number(cfg, "radius", P)
        self.omega = self.speed / self.radius

    def shape(self, s: Tensor) -> tuple[Tensor, Tensor]:
        z = torch.zeros_like(s)
        r = self.radius
        return (torch.stack((r * torch.cos(s), r * torch.sin(s), z), dim=-1),
                torch.stack((-r * torch.sin(s), r * torch.cos(s), z), dim=-1))


class Waypoints(Reference):
    """``count`` waypoints drawn per episode uniformly in ``[low, high]``, joined by straight
    segments flown at constant ``speed`` from the first one; the reference stops at the last."""

    def __init__(self, cfg: Mapping[str, Any], device: torch.device, dtype: torch.dtype):
        self.count = _number(cfg, "count", P, integer=True, minimum=2, strict=False)
        self.low = torch.tensor(read_floats(cfg, "low", 3, P), device=device, dtype=dtype)
        self.high = torch.tensor(read_floats(cfg, "high", 3, P), device=device, dtype=dtype)
        if not bool((self.high >= self.low).all()):
            raise ConfigError(f"{P}.high", "must be at least task.reference.low on every axis")
        self.speed = _number(cfg, "speed", P)
        self.noise_dim = self.ref_dim = 3 * self.count

    def draw(self, uniform: Tensor) -> Tensor:
        n = uniform.shape[0]
        return (self.low + (self.high - self.low) * uniform.reshape(n, self.count, 3)).reshape(n, -1)

    def points(self) -> Tensor:                   # the corners of the region (convex: holds every segment)
        lo, hi = self.low, self.high
        return torch.stack([torch.where(torch.tensor([(i >> k) & 1 for k in range(3)], device=lo.device) > 0, hi, lo)
                            for i in range(8)])

    def at(self, tau: Tensor, ref: Tensor) -> tuple[Tensor, Tensor]:
        w = ref.reshape(ref.shape[0], self.count, 3)
        seg = w[:, 1:] - w[:, :-1]                               # [N, K-1, 3]
        length = seg.norm(dim=-1)                                # [N, K-1]
        ends = torch.cumsum(length, dim=-1)                      # arc length at each segment's end
        s = (self.speed * tau).unsqueeze(-1)                     # [N, 1]
        j = (s >= ends).sum(-1).clamp(max=self.count - 2)        # the segment flown now
        start = (ends - length).gather(1, j.unsqueeze(1))
        lj = length.gather(1, j.unsqueeze(1))
        frac = ((s - start) / lj.clamp(min=1e-9)).clamp(0.0, 1.0)
        idx = j.view(-1, 1, 1).expand(-1, 1, 3)
        a, d = w.gather(1, idx).squeeze(1), seg.gather(1, idx).squeeze(1)
        moving = (s < ends[:, -1:]).to(w.dtype)                  # after the last waypoint: at rest
        v = moving * self.speed * d / lj.clamp(min=1e-9)
        return a + frac * d, v


REFERENCES = {"figure8": Figure8, "circle": Circle, "waypoints": Waypoints}


def make_reference(cfg: Mapping[str, Any], device: torch.device, dtype: torch.dtype) -> Reference:
    """The reference named by ``cfg["type"]`` (``conf/task/reference/*.yaml``)."""
    kind = cfg.get("type") if isinstance(cfg, Mapping) else None
    if kind not in REFERENCES:
        raise ConfigError(f"{P}.type", f"must be one of {sorted(REFERENCES)}, got {kind!r}")
    return REFERENCES[kind](cfg, device, dtype)
