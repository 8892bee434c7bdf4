"""Differentiable double-sphere camera (Usenko, Demmel, Cremers, 3DV 2018).

Projects world points into a camera mounted at the body origin. Every pose gives finite
pixel coordinates and finite gradients; the divisions are guarded so that neither branch of a
``torch.where`` sees NaN.

A point is *valid* (seen by a real camera) when it lies in front of the camera, inside the
double-sphere cone and inside the image. What the observation holds for the others is the
``out_of_view`` setting:

* ``project`` (default, what the authors' reference code observes): the double-sphere
  projection itself, also beyond the image border. For ``alpha > 0.5`` the model maps the whole
  sphere of directions into a bounded region (about [-2.1, 2.1] in normalised coordinates for
  the example camera), so the value stays finite and informative when the features leave the
  image, and the gradient flows. Values are clipped to ``[-project_bound, project_bound]`` and a
  point where the formula is undefined (denominator <= 0, possible for ``alpha <= 0.5``) gets
  ``invalid_value``.
* ``mask``: a realistic detector. Invalid points get ``invalid_value`` and no gradient.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError

_EPS = 1e-9
_TINY = 1e-30
OUT_OF_VIEW_MODES = ("project", "mask")


def world_to_camera(points: Tensor, p: Tensor, R: Tensor, R_cam_body: Tensor) -> Tensor:
    """``R_CB R^T (P - p)``: world points ``[M, 3]`` in the camera frames of poses ``p [..., 3]``,
    ``R [..., 3, 3]`` (body to world), ``[..., M, 3]``."""
    d = points.unsqueeze(0) - p.unsqueeze(-2)                          # [..., M, 3]
    M = torch.matmul(R_cam_body, R.transpose(-1, -2))                  # [..., 3, 3] world -> camera
    return (M.unsqueeze(-3) * d.unsqueeze(-2)).sum(-1)


@dataclass(frozen=True)
class DoubleSphereCamera:
    xi: float
    alpha: float
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    R_cam_body: Tensor          # [3, 3]
    invalid_value: float
    out_of_view: str            # project | mask (module docstring)
    project_bound: float

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], device="cpu", dtype=torch.float32, prefix: str = "camera"):
        for key in ("xi", "alpha", "fx", "fy", "cx", "cy", "width", "height", "R_cam_body", "invalid_value",
                    "out_of_view", "project_bound"):
            if key not in cfg:
                raise ConfigError(f"{prefix}.{key}", "missing")
        alpha = float(cfg["alpha"])
        if not 0.0 <= alpha <= 1.0:
            raise ConfigError(f"{prefix}.alpha", f"must lie in [0, 1], got {alpha}")
        for key in ("fx", "fy", "width", "height"):
            if not float(cfg[key]) > 0:
                raise ConfigError(f"{prefix}.{key}", f"must be positive, got {cfg[key]!r}")
        R = torch.tensor([[float(x) for x in row] for row in cfg["R_cam_body"]], dtype=torch.float64)
        if R.shape != (3, 3) or not torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-9) \
                or abs(torch.linalg.det(R).item() - 1.0) > 1e-9:
            raise ConfigError(f"{prefix}.R_cam_body", "must be a 3x3 rotation matrix")
        mode = str(cfg["out_of_view"])
        if mode not in OUT_OF_VIEW_MODES:
            raise ConfigError(f"{prefix}.out_of_view", f"must be one of {OUT_OF_VIEW_MODES}, got {mode!r}")
        bound = float(cfg["project_bound"])
        if not bound > 0:
            raise ConfigError(f"{prefix}.project_bound", f"must be positive, got {bound!r}")
        return cls(float(cfg["xi"]), alpha, float(cfg["fx"]), float(cfg["fy"]), float(cfg["cx"]), float(cfg["cy"]),
                   int(cfg["width"]), int(cfg["height"]), R.to(device=device, dtype=dtype),
                   float(cfg["invalid_value"]), mode, bound)

    @property
    def _w2(self) -> float:
        a = self.alpha
        w1 = a / (1.0 - a) if a <= 0.5 else (1.0 - a) / a
        return (w1 + self.xi) / math.sqrt(2.0 * w1 * self.xi + self.xi ** 2 + 1.0)

    def project_camera(self, X: Tensor) -> tuple[Tensor, Tensor]:
        """Pixel coordinates ``[..., 2]`` and validity ``[...]`` of camera-frame points ``[..., 3]``."""
        uv, valid, _ = self._project(X)
        return uv, valid

    def _project(self, X: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Pixels, validity and where the projection formula is defined (``den > 0``)."""
        # The projection and its validity are invariant to the scale of X: normalise by the largest
        # component (held constant, which leaves the gradient exact) so that squares cannot overflow
        # (float32 at ~1e19 m) or underflow.
        scale = torch.clamp(X.detach().abs().amax(-1, keepdim=True), min=_TINY)
        x, y, z = (X / scale).unbind(-1)
        d1 = torch.sqrt(torch.clamp(x * x + y * y + z * z, min=_EPS))
        zs = self.xi * d1 + z
        d2 = torch.sqrt(torch.clamp(x * x + y * y + zs * zs, min=_EPS))
        den = self.alpha * d2 + (1.0 - self.alpha) * zs
        defined = den > _EPS
        den_safe = torch.where(defined, den, torch.ones_like(den))
        u = self.fx * x / den_safe + self.cx
        v = self.fy * y / den_safe + self.cy
        valid = defined & (z > 0) & (z > -self._w2 * d1) & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        return torch.stack((u, v), dim=-1), valid, defined

    def world_to_camera(self, points: Tensor, p: Tensor, R: Tensor) -> Tensor:
        """``R_CB R^T (P - p)`` for world points ``[M, 3]`` and poses ``[N, 3]``, ``[N, 3, 3]``: ``[N, M, 3]``."""
        return world_to_camera(points, p, R, self.R_cam_body)

    def normalized(self, uv: Tensor, keep: Tensor) -> Tensor:
        """Pixels to ``[-1, 1]`` by the image size (clipped to ``project_bound``); points where
        ``keep`` is false get ``invalid_value``."""
        size = torch.tensor([self.width, self.height], dtype=uv.dtype, device=uv.device)
        n = torch.clamp(uv / size * 2.0 - 1.0, -self.project_bound, self.project_bound)
        return torch.where(keep.unsqueeze(-1), n, torch.full_like(n, self.invalid_value))

    def observe(self, points: Tensor, p: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
        """Observed normalised coordinates ``[N, M, 2]`` (``out_of_view`` decides what invalid points
        show) and validity ``[N, M]`` of world points seen from poses."""
        uv, valid, defined = self._project(self.world_to_camera(points, p, R))
        return self.normalized(uv, valid if self.out_of_view == "mask" else defined), valid
