"""Rotation helpers on batched tensors.

Everything is written with broadcasting element-wise arithmetic rather than ``bmm`` so that
``torch.compile`` fuses it into the surrounding kernels; shapes are ``[..., 3]`` for vectors and
``[..., 3, 3]`` for matrices.
"""
from __future__ import annotations

import torch
from torch import Tensor

# Below this squared angle the Rodrigues coefficients switch to their Taylor series; both
# branches stay finite so gradients through ``torch.where`` never see NaN.
_SMALL_ANGLE_SQ = 1e-6


def cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product of ``[..., 3]`` vectors."""
    a1, a2, a3 = a.unbind(-1)
    b1, b2, b3 = b.unbind(-1)
    return torch.stack((a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1), dim=-1)


def skew(w: Tensor) -> Tensor:
    """``[w]x`` such that ``skew(w) @ x == cross(w, x)``."""
    w1, w2, w3 = w.unbind(-1)
    z = torch.zeros_like(w1)
    return torch.stack(
        (
            torch.stack((z, -w3, w2), dim=-1),
            torch.stack((w3, z, -w1), dim=-1),
            torch.stack((-w2, w1, z), dim=-1),
        ),
        dim=-2,
    )


def matvec(R: Tensor, x: Tensor) -> Tensor:
    """``R @ x`` for ``[..., 3, 3]`` and ``[..., 3]``."""
    return (R * x.unsqueeze(-2)).sum(-1)


def mat_t_vec(R: Tensor, x: Tensor) -> Tensor:
    """``R^T @ x`` for ``[..., 3, 3]`` and ``[..., 3]``."""
    return (R * x.unsqueeze(-1)).sum(-2)


def matmul3(A: Tensor, B: Tensor) -> Tensor:
    """``A @ B`` for batched 3x3 matrices, as a fusible broadcast-and-sum."""
    return (A.unsqueeze(-1) * B.unsqueeze(-3)).sum(-2)


def _rodrigues_coefficients(theta_sq: Tensor, small_sq: float = _SMALL_ANGLE_SQ) -> tuple[Tensor, Tensor]:
    """``sin(t)/t`` and ``(1 - cos t)/t^2`` with a Taylor branch below ``small_sq`` (an argument, not
    the global, so that TorchScript compiles it: the geometric layer's pose refinement uses it)."""
    small = theta_sq < small_sq
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = torch.sqrt(safe_sq)
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / safe_sq)
    return a, b


def exp_so3(phi: Tensor) -> Tensor:
    """Exact exponential map ``exp([phi]x)`` (Rodrigues' formula) for ``[..., 3]`` vectors."""
    theta_sq = (phi * phi).sum(-1, keepdim=True).unsqueeze(-1)
    a, b = _rodrigues_coefficients(theta_sq)
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + a * K + b * matmul3(K, K)


def right_jacobian_so3(phi: Tensor) -> Tensor:
    """Right Jacobian ``J_r(phi)`` of SO(3): ``exp(phi + d) ~= exp(phi) exp(J_r(phi) d)``."""
    theta_sq = (phi * phi).sum(-1, keepdim=True).unsqueeze(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = torch.sqrt(safe_sq)
    # (1 - cos t)/t^2 and (t - sin t)/t^3
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / safe_sq)
    c = torch.where(small, 1.0 / 6.0 - theta_sq / 120.0, (theta - torch.sin(theta)) / (safe_sq * theta))
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye - b * K + c * matmul3(K, K)


def vee_antisym(M: Tensor) -> Tensor:
    """``a`` such that ``<M, [x]x> = a . x`` (Frobenius inner product with a skew matrix)."""
    return torch.stack(
        (M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]), dim=-1
    )


def euler_zyx_to_matrix(yaw: Tensor, pitch: Tensor, roll: Tensor) -> Tensor:
    """Body-to-world rotation ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cr, sr = torch.cos(roll), torch.sin(roll)
    return torch.stack(
        (
            torch.stack((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr), dim=-1),
            torch.stack((sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr), dim=-1),
            torch.stack((-sp, cp * sr, cp * cr), dim=-1),
        ),
        dim=-2,
    )


def matrix_to_euler_zyx(R: Tensor) -> Tensor:
    """Inverse of :func:`euler_zyx_to_matrix`: ``[..., 3]`` as (roll, pitch, yaw)."""
    pitch = torch.asin(torch.clamp(-R[..., 2, 0], -1.0, 1.0))
    roll = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack((roll, pitch, yaw), dim=-1)
