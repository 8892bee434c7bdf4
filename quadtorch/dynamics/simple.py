"""Simple quadrotor model (paper, eq. 1) and its hand-derived vector-Jacobian product.

State ``(p, R, v)``, input ``u = (c, omega)`` with ``c`` the mass-normalised collective thrust:

    p' = p + h v,   v' = v + h (g + R (0, 0, c)),   R' = R exp(h [omega]x).

The surrogate step uses :func:`simple_step_vjp` as the backward pass of the full model;
:class:`SimpleStep` wraps the pair so ``torch.autograd.gradcheck`` can test it.
"""
from __future__ import annotations

import torch
from torch import Tensor

from quadtorch.utils.rotations import exp_so3, mat_t_vec, matmul3, right_jacobian_so3, vee_antisym


def simple_step(p: Tensor, R: Tensor, v: Tensor, u: Tensor, h: float, gravity: float) -> tuple[Tensor, Tensor, Tensor]:
    """One explicit step of length ``h`` of the simple model (differentiable by autograd)."""
    c = u[..., :1]
    omega = u[..., 1:]
    p_next = p + h * v
    acc = R[..., :, 2] * c
    acc = torch.cat((acc[..., :2], acc[..., 2:] - gravity), dim=-1)
    v_next = v + h * acc
    R_next = matmul3(R, exp_so3(h * omega))
    return p_next, R_next, v_next


def simple_step_vjp(R: Tensor, u: Tensor, h: float, g_p: Tensor, g_R: Tensor, g_v: Tensor
                    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gradients w.r.t. ``(p, R, v, u)`` of :func:`simple_step` at ``(R, u)``.

    Uses ``d(R exp(h w)) = dR exp(h w) + R exp(h w) [J_r(h w) h dw]x`` for the attitude.
    """
    c = u[..., :1]
    omega = u[..., 1:]
    phi = h * omega
    E = exp_so3(phi)
    # R' = R E
    g_R_in = matmul3(g_R, E.transpose(-1, -2))
    R_next = matmul3(R, E)
    a = vee_antisym(matmul3(R_next.transpose(-1, -2), g_R))        # <g_R, R' [x]x> = a . x
    g_omega = h * mat_t_vec(right_jacobian_so3(phi), a)             # J_r^T a
    # v' = v + h (g + c R e3)
    g_c = h * (R[..., :, 2] * g_v).sum(-1, keepdim=True)
    g_R_in = g_R_in + torch.cat((torch.zeros_like(g_R_in[..., :2]), (h * c * g_v).unsqueeze(-1)), dim=-1)
    # p' = p + h v
    g_v_in = g_v + h * g_p
    return g_p, g_R_in, g_v_in, torch.cat((g_c, g_omega), dim=-1)


class SimpleStep(torch.autograd.Function):
    """The simple model with its hand-written backward (for gradchecks and reuse)."""

    @staticmethod
    def forward(ctx, p, R, v, u, h: float, gravity: float):
        ctx.save_for_backward(R, u)
        ctx.h = h
        with torch.no_grad():
            return simple_step(p, R, v, u, h, gravity)

    @staticmethod
    def backward(ctx, g_p, g_R, g_v):
        R, u = ctx.saved_tensors
        gp, gR, gv, gu = simple_step_vjp(R, u, ctx.h, g_p, g_R, g_v)
        return gp, gR, gv, gu, None, None
