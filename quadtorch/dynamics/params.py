"""Vehicle parameters as tensors, built from a ``conf/quadrotor/*.yaml`` mapping."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError

_REQUIRED = (
    "mass", "inertia", "rotor_positions", "rotor_directions", "thrust_coefficient",
    "motor_speed_min", "motor_speed_max", "motor_time_constant", "rotor_inertia", "kappa",
    "thrust_max", "rate_gains", "drag", "gravity",
)


def _positive(cfg: Mapping[str, Any], key: str, prefix: str) -> float:
    value = cfg[key]
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{prefix}.{key}", f"must be a positive number, got {value!r}")
    return float(value)


def _vector(cfg: Mapping[str, Any], key: str, prefix: str, length: int, positive: bool = True) -> list[float]:
    value = cfg[key]
    try:
        vals = [float(x) for x in value]
    except TypeError:
        raise ConfigError(f"{prefix}.{key}", f"must be a list of {length} numbers, got {value!r}") from None
    if len(vals) != length or not all(math.isfinite(x) for x in vals):
        raise ConfigError(f"{prefix}.{key}", f"must be a list of {length} finite numbers, got {value!r}")
    if positive and any(x <= 0 for x in vals):
        raise ConfigError(f"{prefix}.{key}", f"entries must be positive, got {value!r}")
    return vals


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical constants of one vehicle and the quantities derived from them.

    All tensors live on one device in one dtype. Rotor order is (fr, bl, br, fl).
    """

    mass: float
    gravity: float
    inertia: Tensor          # [3] diagonal of J
    inertia_inv: Tensor      # [3]
    rate_gains: Tensor       # [3] K of the body-rate controller
    allocation: Tensor       # [4, 4] A: rotor thrusts -> [f_T, tau_x, tau_y, tau_z]
    allocation_inv: Tensor   # [4, 4]
    directions: Tensor       # [4] spin directions
    thrust_coefficient: float
    thrust_min: float
    thrust_max: float
    motor_speed_min: float
    motor_speed_max: float
    motor_time_constant: float
    rotor_inertia: float
    kappa: float             # yaw (drag) torque per unit rotor thrust, m
    drag_coefficient: Tensor  # [3] 0.5 rho C_d A_f per body axis
    # the flight controller's model of the vehicle (mass and inertia of the rate controller and
    # mixer, its gains); None: the vehicle itself. Differs where the vehicle is randomised.
    controller: "QuadrotorParams | None" = None

    @property
    def hover_motor_speed(self) -> float:
        return math.sqrt(self.mass * self.gravity / (4.0 * self.thrust_coefficient))

    @property
    def max_rotor_thrust(self) -> float:
        """The most thrust one rotor gives: ``thrust_max``, or less where the top motor speed caps it."""
        return min(self.thrust_max, self.thrust_coefficient * self.motor_speed_max ** 2)

    @property
    def collective_thrust_bounds(self) -> tuple[float, float]:
        """Mass-normalised collective thrust range ``[4 f_min / m, 4 f_max / m]``."""
        return 4.0 * self.thrust_min / self.mass, 4.0 * self.thrust_max / self.mass

    def scaled(self, mass: Tensor, inertia: Tensor, motor_time_constant: Tensor, rate_gains: Tensor
               ) -> "QuadrotorParams":
        """A batch of vehicles around this one (per-episode randomisation): the scales ``mass``
        ``[N, 1]``, ``inertia`` ``[N, 3]`` and ``motor_time_constant`` ``[N, 1]`` change the
        physical vehicle, ``rate_gains`` ``[N, 3]`` the gains of its rate controller, which keeps
        the nominal mass and inertia in its mixer (a flight controller knows the nominal vehicle,
        not the true one). The full model reads the batched fields by broadcasting; the derived
        scalars (:attr:`hover_motor_speed`, the thrust bounds) stay the nominal ones."""
        J = self.inertia * inertia
        controller = replace(self, rate_gains=self.rate_gains * rate_gains)
        return replace(self, mass=self.mass * mass, inertia=J, inertia_inv=1.0 / J,
                       motor_time_constant=self.motor_time_constant * motor_time_constant, controller=controller)

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], device: torch.device | str = "cpu",
                    dtype: torch.dtype = torch.float32, prefix: str = "quadrotor") -> "QuadrotorParams":
        for key in _REQUIRED:
            if key not in cfg:
                raise ConfigError(f"{prefix}.{key}", "missing")
        mass = _positive(cfg, "mass", prefix)
        gravity = _positive(cfg, "gravity", prefix)
        inertia = _vector(cfg, "inertia", prefix, 3)
        gains = _vector(cfg, "rate_gains", prefix, 3)
        kf = _positive(cfg, "thrust_coefficient", prefix)
        w_min = _positive(cfg, "motor_speed_min", prefix)
        w_max = _positive(cfg, "motor_speed_max", prefix)
        if w_min >= w_max:
            raise ConfigError(f"{prefix}.motor_speed_min", f"must be below motor_speed_max ({w_min} >= {w_max})")
        tau_m = _positive(cfg, "motor_time_constant", prefix)
        j_rotor = _positive(cfg, "rotor_inertia", prefix)
        kappa = _positive(cfg, "kappa", prefix)
        f_max = _positive(cfg, "thrust_max", prefix)
        f_min = cfg.get("thrust_min")
        f_min = kf * w_min ** 2 if f_min is None else float(f_min)
        if not 0 <= f_min < f_max:
            raise ConfigError(f"{prefix}.thrust_min", f"must lie in [0, thrust_max), got {f_min}")
        if 4 * f_max <= mass * gravity:
            raise ConfigError(f"{prefix}.thrust_max", "four rotors at thrust_max cannot lift the vehicle")
        positions = cfg["rotor_positions"]
        if len(positions) != 4:
            raise ConfigError(f"{prefix}.rotor_positions", "must list 4 rotors (fr, bl, br, fl)")
        xy = [_vector({"p": p}, "p", f"{prefix}.rotor_positions[{i}]", 2, positive=False) for i, p in enumerate(positions)]
        dirs = _vector(cfg, "rotor_directions", prefix, 4, positive=False)
        if any(d not in (-1.0, 1.0) for d in dirs):
            raise ConfigError(f"{prefix}.rotor_directions", f"entries must be -1 or +1, got {dirs}")
        drag = cfg["drag"]
        for key in ("air_density", "drag_coefficients", "frontal_areas"):
            if key not in drag:
                raise ConfigError(f"{prefix}.drag.{key}", "missing")
        rho = _positive(drag, "air_density", f"{prefix}.drag")
        cd = _vector(drag, "drag_coefficients", f"{prefix}.drag", 3, positive=False)
        area = _vector(drag, "frontal_areas", f"{prefix}.drag", 3, positive=False)
        for key, vals in (("drag_coefficients", cd), ("frontal_areas", area)):
            if any(x < 0 for x in vals):      # negative drag pumps energy in: a NaN some seconds later
                raise ConfigError(f"{prefix}.drag.{key}", f"entries must not be negative, got {vals}")
        if 4 * min(f_max, kf * w_max ** 2) <= mass * gravity:
            raise ConfigError(f"{prefix}.thrust_coefficient", f"four rotors at motor_speed_max give "
                                                              f"{4 * kf * w_max ** 2:.3g} N (thrust_coefficient x "
                                                              f"motor_speed_max^2), which cannot lift the vehicle")

        A = torch.tensor(
            [
                [1.0, 1.0, 1.0, 1.0],
                [p[1] for p in xy],
                [-p[0] for p in xy],
                [kappa * d for d in dirs],  # SPEC: kappa * (-1, -1, 1, 1) for these spin directions
            ],
            dtype=torch.float64,
        )
        if torch.linalg.matrix_rank(A) < 4:
            raise ConfigError(f"{prefix}.rotor_positions", "allocation matrix is singular for this rotor layout")
        A_inv = torch.linalg.inv(A)
        t = dict(device=device, dtype=dtype)
        return cls(
            mass=mass,
            gravity=gravity,
            inertia=torch.tensor(inertia, **t),
            inertia_inv=1.0 / torch.tensor(inertia, **t),
            rate_gains=torch.tensor(gains, **t),
            allocation=A.to(**t),
            allocation_inv=A_inv.to(**t),
            directions=torch.tensor(dirs, **t),
            thrust_coefficient=kf,
            thrust_min=f_min,
            thrust_max=f_max,
            motor_speed_min=w_min,
            motor_speed_max=w_max,
            motor_time_constant=tau_m,
            rotor_inertia=j_rotor,
            kappa=kappa,
            drag_coefficient=0.5 * rho * torch.tensor(cd, **t) * torch.tensor(area, **t),
        )


def rate_loop_spectral_radius(P: QuadrotorParams, sim_dt: float) -> float:
    """Spectral radius of the linearised 1 kHz body-rate loop as the full model integrates it (Euler
    for the rates, exact first-order rotor lag): per axis ``[w, a] -> [w + dt a, e a - (1 - e) K w]``
    with ``e = exp(-dt / tau)``. Below 1: the loop settles; at or above 1 it diverges."""
    e = math.exp(-sim_dt / P.motor_time_constant)
    rho = 0.0
    for k in P.rate_gains.detach().cpu().double().tolist():
        m = torch.tensor([[1.0, sim_dt], [-(1.0 - e) * k, e]], dtype=torch.float64)
        rho = max(rho, float(torch.linalg.eigvals(m).abs().max()))
    return rho
