"""Full quadrotor model: 1 kHz body-rate controller, rotor lag, drag, rigid body.

One sub-step follows the order of SPEC.md ("Full model"): controller -> rotor thrusts from the
current rotor speeds -> body drag -> rigid-body update (explicit Euler, exact exponential map
for the attitude) -> exact first-order rotor step. All tensors are batched ``[N, ...]``.

On the CPU, :func:`full_interval` and :func:`full_interval_split` run the same model in the C++
kernel of :mod:`quadtorch.dynamics.native` (the configuration's ``native``): forward only where no
autograd graph is needed, with the kernel's hand-written backward where a gradient flows to the
state or the commands (``grad=full``). A change to the model here must be made there too, forward
and backward (tests/test_native.py compares the two).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from quadtorch.dynamics import native
from quadtorch.dynamics.params import QuadrotorParams
from quadtorch.utils.rotations import _SMALL_ANGLE_SQ, _rodrigues_coefficients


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


# The model runs on the components of the state, each an ``[N]`` tensor ("structure of arrays"):
# every operation then is one element-wise loop over the batch, which torch.compile fuses into a
# few vectorised loops, where the ``[N, 3]`` / ``[N, 3, 3]`` layout of ``QuadState`` leaves inner
# loops over 3 elements (measured in docs/benchmarks.md). The state is unpacked once per control
# interval and packed again at its end.

def _last(x):
    """A per-vehicle scalar (float, ``[]``, or ``[N, 1]`` where randomised) broadcastable to ``[N]``."""
    return x[..., 0] if isinstance(x, Tensor) and x.dim() > 1 else x


def _axes(x: Tensor) -> tuple:
    """The components of ``[..., k]`` along its last axis."""
    return x.unbind(-1)


def _matrix(M: Tensor) -> tuple:
    """The rows of ``[..., r, c]``, each a tuple of its components."""
    return tuple(_axes(row) for row in M.unbind(-2))


def _unpack(state: QuadState) -> tuple:
    p, R, v, omega, motor, acc = state
    return _axes(p), _matrix(R), _axes(v), _axes(omega), _axes(motor), _axes(acc)


def _pack(x: tuple) -> QuadState:
    p, R, v, omega, motor, acc = x
    return QuadState(torch.stack(p, -1), torch.stack([torch.stack(r, -1) for r in R], -2), torch.stack(v, -1),
                     torch.stack(omega, -1), torch.stack(motor, -1), torch.stack(acc, -1))


class _Controller(NamedTuple):
    """The rate controller's model of the vehicle, as components."""

    C: QuadrotorParams
    J: tuple
    K: tuple                 # rate gains
    A_inv: tuple             # mixer rows
    mass: Tensor | float


class _Vehicle(NamedTuple):
    """The constants of one interval's integration steps, as components (read once per interval)."""

    P: QuadrotorParams       # the simulated vehicle (its float bounds and constants)
    J: tuple                 # inertia per body axis
    J_inv: tuple
    A: tuple                 # allocation matrix, rows: rotor thrusts -> [f_T, tau_x, tau_y, tau_z]
    directions: tuple
    kf_s: Tensor             # thrust coefficient x the episode's thrust scale [N]
    kd: tuple                # drag coefficient x the episode's drag scale, per body axis
    mass: Tensor | float
    tau: Tensor | float      # motor time constant
    decay: Tensor | float    # exp(-dt / tau)
    external: tuple | None   # extra world-frame acceleration per axis
    ctrl: _Controller


def _controller(C: QuadrotorParams) -> _Controller:
    return _Controller(C, _axes(C.inertia), _axes(C.rate_gains), _matrix(C.allocation_inv),
                       _last(C.mass))


def _vehicle(P: QuadrotorParams, thrust_scale: Tensor, drag_scale: Tensor, dt: float, external: Tensor | None
             ) -> _Vehicle:
    tau = _last(P.motor_time_constant)
    decay = torch.exp(-dt / tau) if isinstance(tau, Tensor) else math.exp(-dt / tau)
    return _Vehicle(P, _axes(P.inertia), _axes(P.inertia_inv), _matrix(P.allocation),
                    _axes(P.directions), P.thrust_coefficient * _last(thrust_scale),
                    _axes(P.drag_coefficient * drag_scale), _last(P.mass), tau, decay,
                    None if external is None else _axes(external),
                    _controller(P if P.controller is None else P.controller))


def _cross(a, b) -> tuple:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _dot(row, x):
    out = row[0] * x[0]
    for j in range(1, len(x)):
        out = out + row[j] * x[j]
    return out


def _rows(M: tuple, x) -> tuple:
    """``M @ x`` for a constant matrix given as rows of components."""
    return tuple(_dot(row, x) for row in M)


def _rate_controller(omega, c_cmd, omega_cmd, C: _Controller) -> tuple:
    """Body-rate controller and motor mixer on components: the commanded rotor speeds (4 ``[N]``)."""
    J, K, P = C.J, C.K, C.C
    gyro = _cross(omega, tuple(J[i] * omega[i] for i in range(3)))
    wrench = (c_cmd * C.mass,) + tuple(J[i] * K[i] * (omega_cmd[i] - omega[i]) + gyro[i] for i in range(3))
    f_cmd = _rows(C.A_inv, wrench)                                       # A^-1 wrench
    return tuple(torch.clamp(torch.sqrt(torch.clamp(f, P.thrust_min, P.thrust_max) / P.thrust_coefficient),
                             P.motor_speed_min, P.motor_speed_max) for f in f_cmd)


def rate_controller(omega: Tensor, c_cmd: Tensor, omega_cmd: Tensor, P: QuadrotorParams) -> Tensor:
    """Body-rate controller and motor mixer: returns the commanded rotor speeds ``[N, 4]``."""
    return torch.stack(_rate_controller(_axes(omega), c_cmd[..., 0], _axes(omega_cmd), _controller(P)), -1)


def rotor_wrench(motor: Tensor, thrust_scale: Tensor, P: QuadrotorParams) -> Tensor:
    """``[f_T, tau_x, tau_y, tau_z]`` ``[N, 4]`` of the rotor thrusts at speeds ``motor`` (randomised thrust coefficient)."""
    f = P.thrust_coefficient * thrust_scale * motor * motor                # [N, 4]
    return (f.unsqueeze(-2) * P.allocation).sum(-1)                        # A f


def _exp_so3(phi) -> tuple:
    """Rodrigues' formula on components: ``exp([phi]x)`` as 3 rows of 3 (see rotations.exp_so3)."""
    a, b = _rodrigues_coefficients(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    x, y, z = phi
    # I + a [phi]x + b [phi]x^2, with [phi]x^2 = phi phi^T - |phi|^2 I
    return ((1.0 - b * (y * y + z * z), b * (x * y) - a * z, b * (x * z) + a * y),
            (b * (x * y) + a * z, 1.0 - b * (x * x + z * z), b * (y * z) - a * x),
            (b * (x * z) - a * y, b * (y * z) + a * x, 1.0 - b * (x * x + y * y)))


def _transpose(M) -> tuple:
    return tuple(zip(*M))


def _matmul(A, B) -> tuple:
    return tuple(_rows(_transpose(B), row) for row in A)


def _substep(x: tuple, c_cmd, omega_cmd, V: _Vehicle, dt: float) -> tuple:
    """One integration step on components (the order of SPEC.md, see :func:`full_substep`)."""
    p, R, v, omega, w, _ = x
    P = V.P
    # 1. low-level controller (with its own model of the vehicle where that is randomised)
    w_cmd = _rate_controller(omega, c_cmd, omega_cmd, V.ctrl)
    # 2. rotor thrusts from the current rotor speeds (randomised thrust coefficient)
    f_T, tau_x, tau_y, tau_z = _rows(V.A, tuple(V.kf_s * w[r] * w[r] for r in range(4)))
    # 3. body-frame drag (randomised per axis): v_B = R^T v
    v_B = _rows(_transpose(R), v)
    f_body = tuple(-V.kd[i] * v_B[i] * torch.abs(v_B[i]) for i in range(3))
    f_body = (f_body[0], f_body[1], f_body[2] + f_T)
    # rotor reaction torque from the rotor acceleration
    tau_rotor_z = P.rotor_inertia * _dot(V.directions, tuple((w_cmd[r] - w[r]) / V.tau for r in range(4)))
    # 4. rigid body
    acc = tuple(a / V.mass for a in _rows(R, f_body))
    acc = (acc[0], acc[1], acc[2] - P.gravity)
    if V.external is not None:
        acc = tuple(acc[i] + V.external[i] for i in range(3))
    gyro = _cross(omega, tuple(V.J[i] * omega[i] for i in range(3)))
    torque = (tau_x - gyro[0], tau_y - gyro[1], tau_z - gyro[2] + tau_rotor_z)
    omega_dot = tuple(V.J_inv[i] * torque[i] for i in range(3))
    p_next = tuple(p[i] + dt * v[i] for i in range(3))
    R_next = _matmul(R, _exp_so3(tuple(dt * o for o in omega)))
    v_next = tuple(v[i] + dt * acc[i] for i in range(3))
    omega_next = tuple(omega[i] + dt * omega_dot[i] for i in range(3))
    # 5. exact first-order rotor step
    w_next = tuple(torch.clamp(w_cmd[r] + (w[r] - w_cmd[r]) * V.decay, P.motor_speed_min, P.motor_speed_max)
                   for r in range(4))
    return p_next, R_next, v_next, omega_next, w_next, acc


def full_substep(state: QuadState, command: Tensor, thrust_scale: Tensor, drag_scale: Tensor,
                 P: QuadrotorParams, dt: float, external: Tensor | None = None) -> QuadState:
    """Advance the full model by one integration step ``dt`` under ``command = [c, wx, wy, wz]``;
    ``external`` ``[N, 3]``: an extra world-frame acceleration (wind), ``None`` for none."""
    c = _axes(command)
    return _pack(_substep(_unpack(state), c[0], c[1:], _vehicle(P, thrust_scale, drag_scale, dt, external), dt))


def _reorthonormalize(R) -> tuple:
    RRtR = _matmul(R, _matmul(_transpose(R), R))
    return tuple(tuple(1.5 * R[i][j] - 0.5 * RRtR[i][j] for j in range(3)) for i in range(3))


def reorthonormalize(R: Tensor) -> Tensor:
    """One Newton step of the polar decomposition, ``R (3 I - R^T R) / 2``.

    The exponential map keeps ``R`` on SO(3) only up to rounding: in float32 the error of
    ``R R^T - I`` grows systematically (about 4e-4 after 10 s at 1 kHz). This step removes the
    drift quadratically and is the identity (value and tangent-space derivative) on SO(3).
    """
    return torch.stack([torch.stack(r, -1) for r in _reorthonormalize(_matrix(R))], -2)


# A control interval is a few dozen integration steps. Compiled, they run as blocks of ``_BLOCK``
# steps, one region (``torch.compiler.nested_compile_region``) that inductor compiles once and
# calls once per block: compile time of one block instead of all steps unrolled, and each call a
# few fused loops over the batch. Eager, the region is a plain function call.
_BLOCK = 5


def _steps(x: tuple, c_cmd, omega_cmd, V: _Vehicle, dt: float, n: int) -> tuple:
    for _ in range(n):
        x = _substep(x, c_cmd, omega_cmd, V, dt)
    return x


def _steps_split(x: tuple, mid: tuple | None, rel: Tensor, before: tuple, after: tuple, V: _Vehicle, dt: float,
                 n: int) -> tuple:
    """``n`` steps whose command is ``before`` while ``k < rel`` and ``after`` from then on; ``mid``
    (where kept) takes the state at step ``k == rel``."""
    for k in range(n):
        if mid is not None:
            mid = _tree_where(rel == k, x, mid)
        now = rel > k
        c = tuple(torch.where(now, b, a) for b, a in zip(before, after))
        x = _substep(x, c[0], c[1:], V, dt)
    return x, mid


_steps_region = torch.compiler.nested_compile_region(_steps)
_steps_split_region = torch.compiler.nested_compile_region(_steps_split)

# Inductor's options for a compiled graph that differentiates through the regions above (grad=full
# on the torch code: CUDA, or native=false): torch 2.13's inductor misplans the buffers of a
# region's backward where it reuses them or writes in place, and such a graph gave wrong gradients
# (NaN in training; docs/benchmarks.md, "Levers measured in session 25").
# ``torch.compile(fn, options=GRAD_COMPILE_OPTIONS)``; quadtorch's Stepper passes them for grad=full.
GRAD_COMPILE_OPTIONS = {"allow_buffer_reuse": False, "inplace_buffers": False}


class _CanonicalGrad(torch.autograd.Function):
    """The identity whose backward gives its gradients one memory layout (fresh, contiguous).

    A compiled region's backward is traced once per layout of the gradients reaching it. They come
    from the next block or from the interval's end in different layouts, so block calls traced and
    compiled backwards of their own (torch warns: "invoke_subgraph traced multiple backward
    graphs"); with one layout, each region kind has one backward (docs/benchmarks.md, session 19)."""

    @staticmethod
    def forward(ctx, *xs):
        return tuple(x.view_as(x) for x in xs)

    @staticmethod
    def backward(ctx, *gs):
        return tuple(None if g is None else g.clone(memory_format=torch.contiguous_format) for g in gs)


def _canonical(tree):
    """``tree``'s tensors through :class:`_CanonicalGrad` where a compiled graph records gradients."""
    if not (torch.compiler.is_compiling() and torch.is_grad_enabled()):
        return tree
    leaves, spec = torch.utils._pytree.tree_flatten(tree)
    at = [i for i, x in enumerate(leaves) if isinstance(x, Tensor)]
    out = _CanonicalGrad.apply(*(leaves[i] for i in at))
    for i, x in zip(at, out):
        leaves[i] = x
    return torch.utils._pytree.tree_unflatten(leaves, spec)


def _fresh(tree):
    """A copy of every tensor of ``tree`` where compiling: a region's inputs must not alias one
    another (the components are views of one tensor)."""
    if not torch.compiler.is_compiling():
        return tree
    if isinstance(tree, tuple):
        items = tuple(_fresh(t) for t in tree)
        return type(tree)(*items) if hasattr(tree, "_fields") else items
    return tree.clone() if isinstance(tree, Tensor) else tree


def full_interval(state: QuadState, command: Tensor, n_substeps: int, thrust_scale: Tensor,
                  drag_scale: Tensor, P: QuadrotorParams, dt: float, external: Tensor | None = None) -> QuadState:
    """``n_substeps`` full-model steps under one constant command (attitude re-orthonormalised at the end)."""
    if native.applicable(*state, command, thrust_scale, drag_scale):
        return _native(state, command, command, None, n_substeps, thrust_scale, drag_scale, P, dt, external, False)[0]
    if (end := _native_grad(state, command, command, None, n_substeps, thrust_scale, drag_scale, P, dt,
                            external)) is not None:
        return end
    V = _fresh(_vehicle(P, thrust_scale, drag_scale, dt, external))
    c = _fresh(_axes(command))
    x = _fresh(_unpack(state))
    for _ in range(n_substeps // _BLOCK):
        x = _canonical(_steps_region(x, c[0], c[1:], V, dt, _BLOCK))
    x = _steps(x, c[0], c[1:], V, dt, n_substeps % _BLOCK)
    return _pack(x[:1] + (_reorthonormalize(x[1]),) + x[2:])


def full_interval_segments(state: QuadState, commands: Tensor, substeps: tuple[int, ...], thrust_scale: Tensor,
                           drag_scale: Tensor, P: QuadrotorParams, dt: float, external: Tensor | None = None,
                           keep_starts: bool = True) -> tuple[QuadState, list[QuadState]]:
    """A control interval of consecutive segments: ``substeps[k]`` steps under ``commands[:, k]``
    ``[N, K, 4]``, each a :func:`full_interval` (re-orthonormalised at its end). Returns the end
    state and the state at the start of every segment (an empty list without ``keep_starts``).
    Two segments (a fixed command delay) run in the kernel as one call of the same values, bit for
    bit, where it runs, with its backward where a gradient flows (without ``keep_starts``)."""
    two = len(substeps) == 2 and substeps[0] > 0 and substeps[1] > 0
    if two and native.applicable(*state, commands, thrust_scale, drag_scale):
        end, mid = _native(state, commands[:, 0], commands[:, 1], None, sum(substeps), thrust_scale, drag_scale, P,
                           dt, external, True, split_at=substeps[0])
        return end, [state, mid] if keep_starts else []
    if two and not keep_starts and (end := _native_grad(state, commands[:, 0], commands[:, 1], None, sum(substeps),
                                                        thrust_scale, drag_scale, P, dt, external,
                                                        split_at=substeps[0])) is not None:
        return end, []
    starts = []
    for k, n in enumerate(substeps):
        starts.append(state)
        state = full_interval(state, commands[:, k], n, thrust_scale, drag_scale, P, dt, external)
    return state, starts if keep_starts else []


def full_interval_split(state: QuadState, before: Tensor, after: Tensor, split: Tensor, n_substeps: int,
                        thrust_scale: Tensor, drag_scale: Tensor, P: QuadrotorParams, dt: float,
                        external: Tensor | None = None, keep_split: bool = True
                        ) -> tuple[QuadState, QuadState | None]:
    """One control interval of ``n_substeps`` full-model steps whose command changes at a step of
    its own in every environment: steps ``j < split`` ``[N]`` run on ``before`` ``[N, 4]``, the
    rest on ``after`` (a command delay drawn per episode). Returns the state at the end of the
    interval (attitude re-orthonormalised) and, with ``keep_split`` (what the surrogate backward
    needs), the state each environment had at its split (else ``None``)."""
    if native.applicable(*state, before, after, thrust_scale, drag_scale):
        return _native(state, before, after, split, n_substeps, thrust_scale, drag_scale, P, dt, external, keep_split)
    if not keep_split and (end := _native_grad(state, before, after, split, n_substeps, thrust_scale, drag_scale, P,
                                               dt, external)) is not None:
        return end, None
    V = _fresh(_vehicle(P, thrust_scale, drag_scale, dt, external))
    before, after = _fresh(_axes(before)), _fresh(_axes(after))
    x = _fresh(_unpack(state))
    mid = _fresh(x) if keep_split else None
    j = 0
    while j < n_substeps:
        n = min(_BLOCK, n_substeps - j)
        x, mid = _canonical((_steps_split_region if n == _BLOCK else _steps_split)(x, mid, split - j, before, after, V,
                                                                                  dt, n))
        j += n
    return _pack(x[:1] + (_reorthonormalize(x[1]),) + x[2:]), None if mid is None else _pack(mid)


def _tree_where(mask: Tensor, a, b):
    if isinstance(a, tuple):
        return tuple(_tree_where(mask, x, y) for x, y in zip(a, b))
    return torch.where(mask, a, b)


def _native_parameters(P: QuadrotorParams, thrust_scale: Tensor, drag_scale: Tensor, dt: float,
                       external: Tensor | None, like: Tensor) -> tuple[Tensor, Tensor]:
    """The kernel's per-vehicle parameter rows ``[N, VEHICLE_WIDTH]`` and constants ``[CONSTANT_WIDTH]``."""
    n = like.shape[0]
    C = P if P.controller is None else P.controller
    columns = ((P.thrust_coefficient * thrust_scale, 1), (P.drag_coefficient * drag_scale, 3), (P.mass, 1),
               (P.inertia, 3), (P.inertia_inv, 3), (P.motor_time_constant, 1),
               (0.0 if external is None else external, 3), (C.inertia, 3), (C.rate_gains, 3), (C.mass, 1))
    # Python numbers become tensors through new_full, not torch.tensor: a traced torch.tensor is a
    # constant of the graph, which inductor cannot pass into a while_loop's body (Stepper.rollout)
    vehicle = torch.cat([torch.broadcast_to(x.to(like.dtype), (n, w)) if isinstance(x, Tensor) else like.new_full((n, w), float(x))
                         for x, w in columns], -1)
    scalars = (C.thrust_coefficient, C.thrust_min, C.thrust_max, P.motor_speed_min, P.motor_speed_max,
               P.rotor_inertia, P.gravity, dt, _SMALL_ANGLE_SQ)
    constants = torch.cat((P.allocation.reshape(16), C.allocation_inv.reshape(16), P.directions,
                           *(like.new_full((1,), float(x)) for x in scalars)))
    return vehicle, constants


def _native(state: QuadState, before: Tensor, after: Tensor, split: Tensor | None, n_substeps: int,
            thrust_scale: Tensor, drag_scale: Tensor, P: QuadrotorParams, dt: float, external: Tensor | None,
            keep_split: bool, split_at: int | None = None) -> tuple[QuadState, QuadState | None]:
    """The interval in the C++ kernel (:mod:`quadtorch.dynamics.native`): no autograd graph.
    ``split_at``: the step where every vehicle changes from ``before`` to ``after``, the attitude
    re-orthonormalised there (two consecutive intervals in one call)."""
    vehicle, constants = _native_parameters(P, thrust_scale, drag_scale, dt, external, state.p)
    end, mid = native.full_interval_op(*state, before, after, split, vehicle, constants, n_substeps, keep_split,
                                       -1 if split_at is None else split_at, split_at is not None)
    return QuadState(*native.state_rows(end)), QuadState(*native.state_rows(mid)) if keep_split else None


class _NativeInterval(torch.autograd.Function):
    """The kernel's interval with the kernel's backward: the gradient autograd through the torch
    code gives (``grad=full``), at a fraction of its cost and of its compile time, and with only
    the inputs saved (the backward runs the interval again)."""

    @staticmethod
    def forward(ctx, p, R, v, omega, motor, acc, before, after, split, vehicle, constants, n_substeps, split_at,
                renorm):
        end, _ = native.full_interval_op(p, R, v, omega, motor, acc, before, after, split, vehicle, constants,
                                         n_substeps, False, split_at, renorm)
        ctx.save_for_backward(p, R, v, omega, motor, acc, before, after, split, vehicle, constants)
        ctx.args = (n_substeps, split_at, renorm)
        return end

    @staticmethod
    def backward(ctx, grad):
        g = native.full_interval_vjp_op(*ctx.saved_tensors, *ctx.args, grad)
        w = native.STATE_WIDTH
        # compact gradients, as the inputs' own: a while_loop's backward (algo.loop=block) carries
        # them from step to step and requires the layout to stay the same
        grads = (*native.state_rows(g[:, :w]), g[:, w:w + 4], g[:, w + 4:])
        return tuple(x.clone(memory_format=torch.contiguous_format) for x in grads) + (None,) * 6


def _native_grad(state: QuadState, before: Tensor, after: Tensor, split: Tensor | None, n_substeps: int,
                 thrust_scale: Tensor, drag_scale: Tensor, P: QuadrotorParams, dt: float, external: Tensor | None,
                 split_at: int | None = None) -> QuadState | None:
    """The interval in the C++ kernel with its backward where a gradient flows through it to the
    state or the commands only; ``None`` where the kernel cannot run it (not enabled, not a CPU
    tensor of float32/64) or a gradient would reach the vehicle's parameters (the torch code then)."""
    if not native.differentiable(*state, before, after):
        return None
    vehicle, constants = _native_parameters(P, thrust_scale, drag_scale, dt, external, state.p)
    if vehicle.requires_grad or constants.requires_grad:
        return None
    end = _NativeInterval.apply(*state, before, after, split, vehicle, constants, n_substeps,
                                -1 if split_at is None else split_at, split_at is not None)
    return QuadState(*native.state_rows(end))
