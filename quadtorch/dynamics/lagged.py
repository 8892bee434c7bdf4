"""Lagged simple model: the simple model plus the rate loop and rotor lag, for the backward pass.

The simple model (:mod:`quadtorch.dynamics.simple`) assumes that a command acts at once:
``omega = omega_cmd`` and thrust ``= c_cmd`` from the first instant of a control step. In the
full model the 1 kHz rate controller (gain ``K``) drives the rotors, whose speeds follow their
commands with the time constant ``tau`` (``motor_time_constant``). Linearised, each body axis is
the second-order loop

    d omega / dt = alpha,   d alpha / dt = (K (omega_cmd - omega) - alpha) / tau,

(``alpha`` the angular acceleration that the rotor thrusts produce; about the yaw axis the rotor
reaction torque adds ``rho (K (omega_cmd - omega) - alpha)`` to ``d omega / dt`` at once, with
``rho = J_r / (2 tau k_f kappa w_hover)``, 1.6 for the example vehicle) and the mass-normalised
thrust follows ``s c_cmd`` to first order, ``dc/dt = (s c_cmd - c) / tau`` (``s`` the episode's
thrust-coefficient scale). For the example vehicle (``K = 20``, ``tau = 33 ms``) the rate loop
has a natural frequency of 25 rad/s and a damping of 0.6: after one 20 ms step the body rate
has reached about 10 % of its command, which the simple model puts at 100 %.

:class:`LagCoefficients` discretises these linear systems exactly (matrix exponential) for each
sub-interval length. One step of the lagged model then is the simple model driven by the
*mean* thrust and body rate of the sub-interval, so its vector-Jacobian product
(:func:`lagged_step_vjp`) is the simple model's plus a few linear maps. The full state carries
``(omega, rotor speeds)``; ``(c, alpha)`` are read off the rotor speeds by the allocation
(:func:`thrust_and_alpha`), a bijection for positive rotor speeds, so gradients reach the full
state's body rate and rotor speeds with their own meaning. Gyroscopic and rotor-reaction
torques, drag, the thrust scale in the rate loop and the rotor limits are left out: the model stays one step per sub-interval.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from quadtorch.dynamics.full import rotor_wrench
from quadtorch.dynamics.params import QuadrotorParams
from quadtorch.dynamics.simple import simple_step, simple_step_vjp


@dataclass(frozen=True)
class LagCoefficients:
    """Exact discretisation of the linearised rate loop and thrust lag over ``h`` seconds.

    Per body axis (tensors ``[3]``): ``omega' = w_w omega + w_a alpha + w_u omega_cmd``,
    ``alpha' = a_w omega + a_a alpha + a_u omega_cmd`` and the mean rate over the interval
    ``omega_bar = m_w omega + m_a alpha + m_u omega_cmd``. Thrust (floats):
    ``c' = e c + (1 - e) s c_cmd`` and ``c_bar = e_m c + (1 - e_m) s c_cmd``.
    """

    h: float
    w_w: Tensor
    w_a: Tensor
    w_u: Tensor
    a_w: Tensor
    a_a: Tensor
    a_u: Tensor
    m_w: Tensor
    m_a: Tensor
    m_u: Tensor
    e: float
    e_m: float

    @classmethod
    def from_params(cls, P: QuadrotorParams, h: float) -> "LagCoefficients":
        tau = float(P.motor_time_constant)
        K = P.rate_gains.detach().to("cpu", torch.float64)
        # state (omega, alpha, omega_cmd, integral of omega) of each axis
        # yaw: the rotor reaction torque J_r dw/dt adds rho (tau_cmd - tau) at once, with rho the ratio
        # of reaction to drag torque per unit of rotor acceleration, linearised at hover
        rho = torch.zeros(3, dtype=torch.float64)
        rho[2] = P.rotor_inertia / (tau * 2.0 * P.thrust_coefficient * P.kappa * P.hover_motor_speed)
        M = torch.zeros(3, 4, 4, dtype=torch.float64)
        M[:, 0, 0] = -rho * K
        M[:, 0, 1] = 1.0 - rho
        M[:, 0, 2] = rho * K
        M[:, 1, 0] = -K / tau
        M[:, 1, 1] = -1.0 / tau
        M[:, 1, 2] = K / tau
        M[:, 3, 0] = 1.0
        E = torch.linalg.matrix_exp(M * h)
        dev, dt = P.rate_gains.device, P.rate_gains.dtype

        def col(i: int, j: int, scale: float = 1.0) -> Tensor:
            return (E[:, i, j] * scale).to(dev, dt)

        e = math.exp(-h / tau)
        return cls(h=h, w_w=col(0, 0), w_a=col(0, 1), w_u=col(0, 2), a_w=col(1, 0), a_a=col(1, 1), a_u=col(1, 2),
                   m_w=col(3, 0, 1 / h), m_a=col(3, 1, 1 / h), m_u=col(3, 2, 1 / h),
                   e=e, e_m=tau * (1.0 - e) / h)

    @classmethod
    def table(cls, P: QuadrotorParams, sim_dt: float, n_substeps: int) -> "LagCoefficients":
        """The coefficients of every sub-interval length ``k sim_dt``, ``k = 0 .. n_substeps``, stacked:
        every field a tensor with ``n_substeps + 1`` rows (``h``, ``e``, ``e_m``: ``[K, 1]``, the rest
        ``[K, 3]``); row 0 is the empty sub-interval (identity maps, mean = initial value).
        :meth:`select` picks one row per environment (a command delay drawn per episode)."""
        ref = P.rate_gains
        one, zero = torch.ones(3, dtype=ref.dtype, device=ref.device), torch.zeros(3, dtype=ref.dtype, device=ref.device)
        rows = [cls(0.0, one, zero, zero, zero, one, zero, one, zero, zero, 1.0, 1.0)]
        rows += [cls.from_params(P, k * sim_dt) for k in range(1, n_substeps + 1)]
        fields = {}
        for name in cls.__dataclass_fields__:
            vals = [getattr(r, name) for r in rows]
            fields[name] = torch.stack(vals) if isinstance(vals[0], Tensor) else \
                torch.tensor(vals, dtype=ref.dtype, device=ref.device).unsqueeze(-1)
        return cls(**fields)

    def select(self, index: Tensor) -> "LagCoefficients":
        """Row ``index[i]`` of a :meth:`table` for environment ``i`` (fields ``[N, 1]`` / ``[N, 3]``)."""
        return LagCoefficients(**{name: getattr(self, name)[index] for name in self.__dataclass_fields__})


def thrust_and_alpha(motor: Tensor, thrust_scale: Tensor, P: QuadrotorParams) -> tuple[Tensor, Tensor]:
    """Mass-normalised collective thrust ``[N, 1]`` and angular acceleration ``[N, 3]`` of the rotors."""
    wrench = rotor_wrench(motor, thrust_scale, P)
    return wrench[..., :1] / P.mass, wrench[..., 1:] * P.inertia_inv


def thrust_and_alpha_vjp(motor: Tensor, thrust_scale: Tensor, P: QuadrotorParams, g_c: Tensor, g_alpha: Tensor
                         ) -> Tensor:
    """Gradient w.r.t. the rotor speeds of :func:`thrust_and_alpha`."""
    g_wrench = torch.cat((g_c / P.mass, g_alpha * P.inertia_inv), dim=-1)
    g_f = (g_wrench.unsqueeze(-1) * P.allocation).sum(-2)                  # A^T g
    return g_f * (2.0 * P.thrust_coefficient) * thrust_scale * motor


def thrust_and_alpha_vjp_inverse(motor: Tensor, thrust_scale: Tensor, P: QuadrotorParams, g_motor: Tensor
                                 ) -> tuple[Tensor, Tensor]:
    """The ``(g_c, g_alpha)`` whose :func:`thrust_and_alpha_vjp` is ``g_motor`` (inverse transpose map)."""
    g_f = g_motor / ((2.0 * P.thrust_coefficient) * thrust_scale * motor)
    g_wrench = (g_f.unsqueeze(-1) * P.allocation_inv).sum(-2)             # A^-T g
    return g_wrench[..., :1] * P.mass, g_wrench[..., 1:] * P.inertia


def _mean_input(co: LagCoefficients, omega: Tensor, alpha: Tensor, c: Tensor, u: Tensor, s: Tensor) -> Tensor:
    c_cmd, w_cmd = u[..., :1], u[..., 1:]
    c_bar = co.e_m * c + (1.0 - co.e_m) * s * c_cmd
    w_bar = co.m_w * omega + co.m_a * alpha + co.m_u * w_cmd
    return torch.cat((c_bar, w_bar), dim=-1)


def lagged_step(p: Tensor, R: Tensor, v: Tensor, omega: Tensor, alpha: Tensor, c: Tensor, u: Tensor, s: Tensor,
                co: LagCoefficients, gravity: float) -> tuple[Tensor, ...]:
    """One step of the lagged model (differentiable by autograd): ``(p, R, v, omega, alpha, c)'``."""
    c_cmd, w_cmd = u[..., :1], u[..., 1:]
    p_next, R_next, v_next = simple_step(p, R, v, _mean_input(co, omega, alpha, c, u, s), co.h, gravity)
    omega_next = co.w_w * omega + co.w_a * alpha + co.w_u * w_cmd
    alpha_next = co.a_w * omega + co.a_a * alpha + co.a_u * w_cmd
    c_next = co.e * c + (1.0 - co.e) * s * c_cmd
    return p_next, R_next, v_next, omega_next, alpha_next, c_next


def lagged_step_vjp(R: Tensor, omega: Tensor, alpha: Tensor, c: Tensor, u: Tensor, s: Tensor, co: LagCoefficients,
                    g_p: Tensor, g_R: Tensor, g_v: Tensor, g_omega: Tensor, g_alpha: Tensor, g_c: Tensor
                    ) -> tuple[Tensor, ...]:
    """Gradients w.r.t. ``(p, R, v, omega, alpha, c, u)`` of :func:`lagged_step` at its inputs."""
    u_bar = _mean_input(co, omega, alpha, c, u, s)
    g_p, g_R, g_v, g_bar = simple_step_vjp(R, u_bar, co.h, g_p, g_R, g_v)
    g_cbar, g_wbar = g_bar[..., :1], g_bar[..., 1:]
    g_omega_in = co.w_w * g_omega + co.a_w * g_alpha + co.m_w * g_wbar
    g_alpha_in = co.w_a * g_omega + co.a_a * g_alpha + co.m_a * g_wbar
    g_wcmd = co.w_u * g_omega + co.a_u * g_alpha + co.m_u * g_wbar
    g_c_in = co.e * g_c + co.e_m * g_cbar
    g_ccmd = s * ((1.0 - co.e) * g_c + (1.0 - co.e_m) * g_cbar)
    return g_p, g_R, g_v, g_omega_in, g_alpha_in, g_c_in, torch.cat((g_ccmd, g_wcmd), dim=-1)


class LaggedStep(torch.autograd.Function):
    """The lagged model with its hand-written backward (for gradchecks)."""

    @staticmethod
    def forward(ctx, p, R, v, omega, alpha, c, u, s, co: LagCoefficients, gravity: float):
        ctx.save_for_backward(R, omega, alpha, c, u, s)
        ctx.co = co
        with torch.no_grad():
            return lagged_step(p, R, v, omega, alpha, c, u, s, co, gravity)

    @staticmethod
    def backward(ctx, g_p, g_R, g_v, g_omega, g_alpha, g_c):
        R, omega, alpha, c, u, s = ctx.saved_tensors
        grads = lagged_step_vjp(R, omega, alpha, c, u, s, ctx.co, g_p, g_R, g_v, g_omega, g_alpha, g_c)
        return (*grads, None, None, None)
