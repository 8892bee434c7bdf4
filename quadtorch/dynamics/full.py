"""Full quadrotor model: 1 kHz body-rate controller, rotor lag, drag, rigid body.

One sub-step follows the order of SPEC.md ("Full model"): controller -> rotor thrusts from the
current rotor speeds -> body drag -> rigid-body update (explicit Euler, exact exponential map
for the attitude) -> exact first-order rotor step. All tensors are batched ``[N, ...]``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from quadtorch.dynamics.params import QuadrotorParams
from quadtorch.utils.rotations import cross, exp_so3, mat_t_vec, matmul3, matvec


class QuadState(NamedTuple):
    """Full simulation state of a batch of vehicles."""

    p: Tensor       # [N, 3] position, world frame
    R: Tensor       # [N, 3, 3] body -> world rotation
    v: Tensor       # [N, 3] velocity, world frame
    omega: Tensor   # [N, 3] body rates, body frame
    motor: Tensor   # [N, 4] rotor speeds, rad/s
    acc: Tensor     # [N, 3] last linear acceleration, world frame

    def detach(self) -> "QuadState":
        return QuadState(*(t.detach() for t in self))


def rate_controller(omega: Tensor, c_cmd: Tensor, omega_cmd: Tensor, P: QuadrotorParams) -> Tensor:
    """Body-rate controller and motor mixer: returns the commanded rotor speeds ``[N, 4]``."""
    J = P.inertia
    Jw = J * omega
    tau = J * P.rate_gains * (omega_cmd - omega) + cross(omega, Jw)
    wrench = torch.cat((c_cmd * P.mass, tau), dim=-1)                     # [N, 4]
    f_cmd = (wrench.unsqueeze(-2) * P.allocation_inv).sum(-1)              # A^-1 wrench
    f_cmd = torch.clamp(f_cmd, P.thrust_min, P.thrust_max)
    w_cmd = torch.sqrt(f_cmd / P.thrust_coefficient)
    return torch.clamp(w_cmd, P.motor_speed_min, P.motor_speed_max)


def rotor_wrench(motor: Tensor, thrust_scale: Tensor, P: QuadrotorParams) -> Tensor:
    """``[f_T, tau_x, tau_y, tau_z]`` ``[N, 4]`` of the rotor thrusts at speeds ``motor`` (randomised thrust coefficient)."""
    f = P.thrust_coefficient * thrust_scale * motor * motor                # [N, 4]
    return (f.unsqueeze(-2) * P.allocation).sum(-1)                        # A f


def full_substep(state: QuadState, command: Tensor, thrust_scale: Tensor, drag_scale: Tensor,
                 P: QuadrotorParams, dt: float, external: Tensor | None = None) -> QuadState:
    """Advance the full model by one integration step ``dt`` under ``command = [c, wx, wy, wz]``;
    ``external`` ``[N, 3]``: an extra world-frame acceleration (wind), ``None`` for none."""
    p, R, v, omega, w, _ = state
    c_cmd = command[..., :1]
    omega_cmd = command[..., 1:]
    # 1. low-level controller (with its own model of the vehicle where that is randomised)
    w_cmd = rate_controller(omega, c_cmd, omega_cmd, P if P.controller is None else P.controller)
    # 2. rotor thrusts from the current rotor speeds (randomised thrust coefficient)
    wrench = rotor_wrench(w, thrust_scale, P)
    f_T = wrench[..., :1]
    tau = wrench[..., 1:]
    # 3. body-frame drag (randomised per axis)
    v_B = mat_t_vec(R, v)
    f_drag = -(P.drag_coefficient * drag_scale) * v_B * torch.abs(v_B)
    # rotor reaction torque from the rotor acceleration
    dw = (w_cmd - w) / P.motor_time_constant
    tau_rotor_z = P.rotor_inertia * (dw * P.directions).sum(-1, keepdim=True)
    tau_rotor = torch.cat((torch.zeros_like(tau_rotor_z), torch.zeros_like(tau_rotor_z), tau_rotor_z), dim=-1)
    # 4. rigid body
    f_body = f_drag + torch.cat((torch.zeros_like(f_T), torch.zeros_like(f_T), f_T), dim=-1)
    acc = matvec(R, f_body) / P.mass
    acc = torch.cat((acc[..., :2], acc[..., 2:] - P.gravity), dim=-1)
    if external is not None:
        acc = acc + external
    J = P.inertia
    omega_dot = P.inertia_inv * (tau - cross(omega, J * omega) + tau_rotor)
    p_next = p + dt * v
    R_next = matmul3(R, exp_so3(dt * omega))
    v_next = v + dt * acc
    omega_next = omega + dt * omega_dot
    # 5. exact first-order rotor step
    tau_m = P.motor_time_constant
    decay = torch.exp(-dt / tau_m) if isinstance(tau_m, Tensor) else math.exp(-dt / tau_m)
    w_next = w_cmd + (w - w_cmd) * decay
    w_next = torch.clamp(w_next, P.motor_speed_min, P.motor_speed_max)
    return QuadState(p_next, R_next, v_next, omega_next, w_next, acc)


def reorthonormalize(R: Tensor) -> Tensor:
    """One Newton step of the polar decomposition, ``R (3 I - R^T R) / 2``.

    The exponential map keeps ``R`` on SO(3) only up to rounding: in float32 the error of
    ``R R^T - I`` grows systematically (about 4e-4 after 10 s at 1 kHz). This step removes the
    drift quadratically and is the identity (value and tangent-space derivative) on SO(3).
    """
    return 1.5 * R - 0.5 * matmul3(R, matmul3(R.transpose(-1, -2), R))


def full_interval(state: QuadState, command: Tensor, n_substeps: int, thrust_scale: Tensor,
                  drag_scale: Tensor, P: QuadrotorParams, dt: float, external: Tensor | None = None) -> QuadState:
    """``n_substeps`` full-model steps under one constant command (attitude re-orthonormalised at the end)."""
    for _ in range(n_substeps):
        state = full_substep(state, command, thrust_scale, drag_scale, P, dt, external)
    return state._replace(R=reorthonormalize(state.R))


def full_interval_split(state: QuadState, before: Tensor, after: Tensor, split: Tensor, n_substeps: int,
                        thrust_scale: Tensor, drag_scale: Tensor, P: QuadrotorParams, dt: float,
                        external: Tensor | None = None, keep_split: bool = True
                        ) -> tuple[QuadState, QuadState | None]:
    """One control interval of ``n_substeps`` full-model steps whose command changes at a step of
    its own in every environment: steps ``j < split`` ``[N]`` run on ``before`` ``[N, 4]``, the
    rest on ``after`` (a command delay drawn per episode). Returns the state at the end of the
    interval (attitude re-orthonormalised) and, with ``keep_split`` (what the surrogate backward
    needs), the state each environment had at its split (else ``None``)."""
    mid = state if keep_split else None
    for j in range(n_substeps):
        if j and keep_split:
            at = split == j
            mid = QuadState(*(torch.where(at.reshape(-1, *[1] * (a.dim() - 1)), a, b) for a, b in zip(state, mid)))
        command = torch.where((split > j).unsqueeze(-1), before, after)
        state = full_substep(state, command, thrust_scale, drag_scale, P, dt, external)
    return state._replace(R=reorthonormalize(state.R)), mid
