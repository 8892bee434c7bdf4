"""The vehicle's pose from the image of known ground features (a planar homography).

The inverse of what :class:`~quadtorch.sensors.camera.DoubleSphereCamera` observes: each
feature's normalised coordinates are unprojected to a bearing in the camera frame, the bearings
of the (coplanar, ``z = 0``) ground points determine the homography ``H ~ [m1 m2 t]`` with
``X_cam = M (P - p)``, ``M = R_cam_body R^T`` (direct linear transform, smallest eigenvector of
``A^T A``), and ``M``, ``p`` follow from its columns. Pure, batched, differentiable functions;
exact (to float rounding) for noise-free observations of points the projection keeps injective
(in front of the double-sphere cone). Under pixel noise the linear solve weighs the points by
their depth and is badly conditioned in some views; :func:`refine_pose` then minimises the
bearing error itself (Gauss-Newton), which is what the noise is added to.
"""
from __future__ import annotations

import torch
from torch import Tensor

from quadtorch.sensors.camera import DoubleSphereCamera
from quadtorch.utils.rotations import exp_so3, skew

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


def bearing_errors(X: Tensor, bearings: Tensor) -> Tensor:
    """Per-point error ``[..., M]`` (chord length of unit vectors, about the angle in rad) between
    the directions of camera-frame points ``X [..., M, 3]`` and the observed bearings."""
    X = X / torch.linalg.vector_norm(X, dim=-1, keepdim=True).clamp(min=1e-12)
    return torch.linalg.vector_norm(X - bearings, dim=-1)


def _to_camera(M: Tensor, points: Tensor, p: Tensor) -> Tensor:
    """``M (P - p)``: ground points ``[m, 3]`` in the camera frame of world-to-camera ``M [..., 3, 3]``
    at ``p [..., 3]``: ``[..., m, 3]``."""
    return (M.unsqueeze(-3) @ (points - p.unsqueeze(-2)).unsqueeze(-1)).squeeze(-1)


def solve_spd(H: Tensor, g: Tensor) -> Tensor:
    """``H^-1 g`` for symmetric positive definite ``H [..., K, K]`` and ``g [..., K]`` by Cholesky,
    written out with element-wise operations (small ``K``): it exports to ONNX and to C, where
    ``torch.linalg.solve`` does not."""
    K = H.shape[-1]
    zero = torch.zeros_like(g[..., 0])
    L: list[list[Tensor]] = []                            # L[i][j], j <= i (zeros above)
    for i in range(K):
        L.append([zero for _ in range(K)])
    for j in range(K):
        d = H[..., j, j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        L[j][j] = torch.sqrt(d.clamp(min=1e-30))
        for i in range(j + 1, K):
            e = H[..., i, j]
            for k in range(j):
                e = e - L[i][k] * L[j][k]
            L[i][j] = e / L[j][j]
    y: list[Tensor] = []
    for i in range(K):                                    # L y = g
        e = g[..., i]
        for k in range(i):
            e = e - L[i][k] * y[k]
        y.append(e / L[i][i])
    x: list[Tensor] = [zero for _ in range(K)]
    for i in range(K - 1, -1, -1):                        # L^T x = y
        e = y[i]
        for k in range(i + 1, K):
            e = e - L[k][i] * x[k]
        x[i] = e / L[i][i]
    return torch.stack(x, dim=-1)


def refine_pose(bearings: Tensor, points: Tensor, p: Tensor, R: Tensor, R_cam_body: Tensor,
                iterations: int) -> tuple[Tensor, Tensor]:
    """``(p, R)`` after ``iterations`` Gauss-Newton steps on the squared bearing error
    ``sum_i |normalize(M (P_i - p)) - b_i|^2`` (``M = R_cam_body R^T``) from the linear estimate
    ``(p, R)``; the rotation is updated on the left, ``M <- exp([w]x) M``. A step is kept only
    where it lowers that error (a view the linear solve got badly wrong stays so, and its bearing
    residual flags it), so the result is never worse than the start."""
    R_cb = R_cam_body.to(R)
    M = R_cb @ R.transpose(-1, -2)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    damping = 1e-9 * torch.eye(6, dtype=R.dtype, device=R.device)
    cost = bearing_errors(_to_camera(M, points, p), bearings).square().sum(-1)
    for _ in range(iterations):
        X = _to_camera(M, points, p)                                                       # [..., m, 3]
        n = torch.linalg.vector_norm(X, dim=-1, keepdim=True).clamp(min=1e-12)
        u = X / n
        P = (eye - u.unsqueeze(-1) * u.unsqueeze(-2)) / n.unsqueeze(-1)                 # d normalize / dX
        J = torch.cat((-(P @ skew(X)), -(P @ M.unsqueeze(-3))), dim=-1)                # [..., m, 3, 6]: (w, p)
        J = J.flatten(-3, -2)
        r = (u - bearings).flatten(-2)
        H = J.transpose(-1, -2) @ J + damping
        step = -solve_spd(H, (J.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1))
        M_new = exp_so3(step[..., :3]) @ M
        p_new = p + step[..., 3:]
        cost_new = bearing_errors(_to_camera(M_new, points, p_new), bearings).square().sum(-1)
        better = cost_new < cost
        M = torch.where(better.unsqueeze(-1).unsqueeze(-1), M_new, M)
        p = torch.where(better.unsqueeze(-1), p_new, p)
        cost = torch.where(better, cost_new, cost)
    return p, M.transpose(-1, -2) @ R_cb
