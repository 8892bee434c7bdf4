"""The vehicle's pose from the image of known ground features (a planar homography).

The inverse of what :class:`~quadtorch.sensors.camera.DoubleSphereCamera` observes: each
feature's normalised coordinates are unprojected to a bearing in the camera frame, the bearings
of the (coplanar, ``z = 0``) ground points determine the homography ``H ~ [m1 m2 t]`` with
``X_cam = M (P - p)``, ``M = R_cam_body R^T`` (direct linear transform, smallest eigenvector of
``A^T A``), and ``M``, ``p`` follow from its columns. Pure, batched, differentiable functions;
exact (to float rounding) for noise-free observations of points the projection keeps injective
(in front of the double-sphere cone); least squares under pixel noise.
"""
from __future__ import annotations

import torch
from torch import Tensor

from quadtorch.sensors.camera import DoubleSphereCamera

# squarings of the eigenvector solve: other directions damped by ((c - lambda_1) / c)^(2^40)
SQUARINGS = 40



def unproject(normalized: Tensor, xi: float, alpha: float, fx: float, fy: float, cx: float, cy: float,
              width: float, height: float) -> Tensor:
    """Unit bearings ``[..., 3]`` in the camera frame of normalised image coordinates ``[..., 2]``
    (as :meth:`DoubleSphereCamera.normalized` gives them) of the double-sphere camera with these
    intrinsics (Usenko et al. 2018, the closed-form inverse). Beyond the model's domain
    (``r^2 > 1 / (2 alpha - 1)``) the radius is clamped to its edge."""
    mx = ((normalized[..., 0] + 1.0) * (width / 2.0) - cx) / fx
    my = ((normalized[..., 1] + 1.0) * (height / 2.0) - cy) / fy
    r2 = mx * mx + my * my
    if alpha > 0.5:
        r2 = torch.clamp(r2, max=(1.0 - 1e-6) / (2.0 * alpha - 1.0))
    mz = (1.0 - alpha * alpha * r2) / (alpha * torch.sqrt(torch.clamp(1.0 - (2.0 * alpha - 1.0) * r2, min=1e-9))
                                      + 1.0 - alpha)
    k = (mz * xi + torch.sqrt(torch.clamp(mz * mz + (1.0 - xi * xi) * r2, min=1e-9))) / (mz * mz + r2)
    X = torch.stack((k * mx, k * my, k * mz - xi), dim=-1)
    return X / torch.linalg.vector_norm(X, dim=-1, keepdim=True).clamp(min=1e-9)


def camera_unproject(camera: DoubleSphereCamera, normalized: Tensor) -> Tensor:
    """:func:`unproject` with ``camera``'s intrinsics."""
    return unproject(normalized, camera.xi, camera.alpha, camera.fx, camera.fy, camera.cx, camera.cy,
                     float(camera.width), float(camera.height))


def smallest_eigenvector(S: Tensor, squarings: int = SQUARINGS) -> Tensor:
    """Unit eigenvector ``[..., K]`` of the smallest eigenvalue of symmetric positive semi-definite
    ``S [..., K, K]`` by repeated squaring of ``tr(S) I - S`` (normalised each time): matrix
    products only, so that the layer exports to ONNX and to plain C, and its gradient has no
    ``1 / (lambda_i - lambda_j)`` of the unused eigenpairs. After ``squarings`` the other
    directions are damped by ``((c - lambda_1) / c)^(2^squarings)``."""
    K = S.shape[-1]
    eye = torch.eye(K, dtype=S.dtype, device=S.device)
    B = S.diagonal(dim1=-2, dim2=-1).sum(-1).unsqueeze(-1).unsqueeze(-1) * eye - S
    for _ in range(squarings):
        B = B @ B
        B = B / B.diagonal(dim1=-2, dim2=-1).sum(-1).unsqueeze(-1).unsqueeze(-1).clamp(min=1e-30)
    # B is now about v v^T: its largest column is v, up to sign and scale.
    col = B.diagonal(dim1=-2, dim2=-1).argmax(-1, keepdim=True)             # [..., 1]
    v = torch.gather(B, -1, col.unsqueeze(-2).expand_as(B[..., :1])).squeeze(-1)
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp(min=1e-30)


def pose_from_ground_points(bearings: Tensor, points: Tensor, R_cam_body: Tensor,
                            squarings: int = SQUARINGS) -> tuple[Tensor, Tensor]:
    """Position ``p [..., 3]`` and attitude ``R [..., 3, 3]`` (body to world) of the vehicle that
    sees the ground points ``points [M, 3]`` (``z = 0``, at least 4, not collinear) along the
    camera-frame unit bearings ``bearings [..., M, 3]``."""
    x, y = points[:, 0], points[:, 1]
    bx, by, bz = bearings.unbind(-1)                       # [..., M]
    zero = torch.zeros_like(bx)
    # b x (H q) = 0, two rows per point, unknowns h = vec(H) row-major (q = [x, y, 1]).
    row1 = torch.stack((zero, zero, zero, -bz * x, -bz * y, -bz, by * x, by * y, by), dim=-1)
    row2 = torch.stack((bz * x, bz * y, bz, zero, zero, zero, -bx * x, -bx * y, -bx), dim=-1)
    A = torch.cat((row1, row2), dim=-2)                    # [..., 2M, 9]
    h = smallest_eigenvector(A.transpose(-1, -2) @ A, squarings)          # [..., 9]
    H = h.unflatten(-1, (3, 3))
    h1, h2, h3 = H[..., 0], H[..., 1], H[..., 2]
    s = 0.5 * (torch.linalg.vector_norm(h1, dim=-1) + torch.linalg.vector_norm(h2, dim=-1))
    # The sign: the points lie in front of the camera along their bearings.
    Xc = h1.unsqueeze(-2) * x.unsqueeze(-1) + h2.unsqueeze(-2) * y.unsqueeze(-1) + h3.unsqueeze(-2)   # [..., M, 3]
    sign = torch.where((Xc * bearings).sum(-1).sum(-1) >= 0, 1.0, -1.0).to(s)
    s = torch.where(s > 1e-30, s, torch.full_like(s, 1e-30)) * sign
    s = s.unsqueeze(-1)
    m1, m2, t = h1 / s, h2 / s, h3 / s
    # Nearest-rotation by Gram-Schmidt (smooth; a polar SVD's gradient divides by sigma_i - sigma_j ~ 0).
    e1 = m1 / torch.linalg.vector_norm(m1, dim=-1, keepdim=True).clamp(min=1e-30)
    m2 = m2 - (m2 * e1).sum(-1, keepdim=True) * e1
    e2 = m2 / torch.linalg.vector_norm(m2, dim=-1, keepdim=True).clamp(min=1e-30)
    M = torch.stack((e1, e2, torch.linalg.cross(e1, e2)), dim=-1)   # world -> camera (columns)
    R = M.transpose(-1, -2) @ R_cam_body.to(M)             # body -> world: M = R_cb R^T
    p = -(M.transpose(-1, -2) @ t.unsqueeze(-1)).squeeze(-1)
    return p, R
