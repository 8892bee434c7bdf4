"""Shared fixtures and independent reference implementations for the simulator tests.

The reference functions below are written from the formulas of SPEC.md with plain (per-row,
``@``-based) torch/math code, independently of the library's batched implementations.
"""
from __future__ import annotations

import copy
import math

import pytest
import torch

from quadtorch.config import as_container, compose_task, group_config, load_config
from quadtorch.dynamics import QuadrotorParams, QuadState
from quadtorch.tasks import HoverTask
from quadtorch.tasks.runner import TaskEnv



# ---------------------------------------------------------------------------------- configs
_CFG_CACHE: dict[tuple[str, str], dict] = {}


def load_group(group: str, name: str) -> dict:
    """A fresh (deep-copied) plain dict of ``conf/<group>/<name>.yaml``."""
    key = (group, name)
    if key not in _CFG_CACHE:            # a task config interpolates the observation's delay: compose it
        cfg = load_config([f"task={name}"]).task if group == "task" else group_config(group, name)
        _CFG_CACHE[key] = as_container(cfg)
    return copy.deepcopy(_CFG_CACHE[key])


@pytest.fixture
def task_cfg() -> dict:
    return load_group("task", "hover")


@pytest.fixture
def quad_cfg() -> dict:
    return load_group("quadrotor", "example")


@pytest.fixture
def cam_cfg() -> dict:
    return load_group("camera", "example")


def make_task(num_envs: int = 2, obs: str = "state", grad: str = "simple", dtype=torch.float32,
              delay: float | None = None, randomize: bool = False, seed: int = 0,
              task_overrides: dict | None = None, quad_overrides: dict | None = None,
              cam_overrides: dict | None = None, device: str | torch.device = "cpu", compile: bool = False,
              task: str = "hover") -> TaskEnv:
    """A task from the YAML configs through the library's one construction path, as a stateful batch
    (:class:`~quadtorch.tasks.runner.TaskEnv`: ``.task`` is the pure task; eager unless ``compile``)."""
    extra = {} if delay is None else {"delay": delay}
    pure = compose_task(task, obs, num_envs=num_envs, task_overrides=task_overrides, quad_overrides=quad_overrides,
                        cam_overrides=cam_overrides, grad=grad, dtype=dtype, randomize=randomize, device=device,
                        **extra)
    return TaskEnv(pure, seed=seed, compile=compile)


@pytest.fixture
def params64() -> QuadrotorParams:
    return QuadrotorParams.from_config(load_group("quadrotor", "example"), dtype=torch.float64)


@pytest.fixture
def params32() -> QuadrotorParams:
    return QuadrotorParams.from_config(load_group("quadrotor", "example"), dtype=torch.float32)


def hover_state(n: int, P: QuadrotorParams, dtype=torch.float64, z: float = 1.0) -> QuadState:
    t = dict(dtype=dtype)
    p = torch.zeros(n, 3, **t)
    p[:, 2] = z
    return QuadState(p, torch.eye(3, **t).expand(n, 3, 3).clone(), torch.zeros(n, 3, **t), torch.zeros(n, 3, **t),
                     torch.full((n, 4), P.hover_motor_speed, **t), torch.zeros(n, 3, **t))


def random_full_state(n: int, P: QuadrotorParams, seed: int) -> QuadState:
    """A random full state near 1 m height: tilted attitudes, rotor speeds within 10% of hover."""
    gen = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=gen, dtype=torch.float64) + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    R = random_rotations(n, gen, scale=0.5)
    v = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    w = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    motor = P.hover_motor_speed * (1.0 + 0.1 * torch.randn(n, 4, generator=gen, dtype=torch.float64))
    return QuadState(p, R, v, w, motor, torch.zeros(n, 3, dtype=torch.float64))


# ---------------------------------------------------------------------------------- math refs
def skew_ref(w: torch.Tensor) -> torch.Tensor:
    x, y, z = (float(a) for a in w)
    return torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=w.dtype)


def exp_ref(phi: torch.Tensor) -> torch.Tensor:
    """exp([phi]x) by the generic matrix exponential (independent of Rodrigues)."""
    return torch.linalg.matrix_exp(skew_ref(phi))


def rot_z(angle: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def rot_x(angle: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=dtype)


def rot_y(angle: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=dtype)


def huber_ref(x) -> float:
    """Huber (delta 1) of the Euclidean norm, plain Python."""
    n = math.sqrt(sum(float(a) ** 2 for a in x))
    return 0.5 * n * n if n <= 1.0 else n - 0.5


def reward_rate_ref(p, v, omega, u, u_prev, goal=(0.0, 0.0, 1.0), g=9.81) -> float:
    """r_t of SPEC.md ("Reward"), plain Python on one environment."""
    u_hover = (g, 0.0, 0.0, 0.0)
    return -(0.2 * huber_ref([5.0 * (float(a) - b) for a, b in zip(p, goal)])
             + 0.1 * huber_ref(v) + 0.1 * huber_ref(omega)
             + 0.5 * huber_ref([float(a) - b for a, b in zip(u, u_hover)])
             + 0.01 * huber_ref([float(a) - float(b) for a, b in zip(u, u_prev)]))


def ds_project_ref(X, cam: dict) -> tuple[float, float, bool]:
    """Double-sphere projection of one camera-frame point, plain Python (SPEC.md "Camera")."""
    x, y, z = (float(a) for a in X)
    xi, alpha = cam["xi"], cam["alpha"]
    d1 = math.sqrt(x * x + y * y + z * z)
    d2 = math.sqrt(x * x + y * y + (xi * d1 + z) ** 2)
    den = alpha * d2 + (1.0 - alpha) * (xi * d1 + z)
    w1 = alpha / (1.0 - alpha) if alpha <= 0.5 else (1.0 - alpha) / alpha
    w2 = (w1 + xi) / math.sqrt(2.0 * w1 * xi + xi * xi + 1.0)
    if den <= 0:
        return float("nan"), float("nan"), False
    u = cam["fx"] * x / den + cam["cx"]
    v = cam["fy"] * y / den + cam["cy"]
    valid = z > 0 and z > -w2 * d1 and 0 <= u < cam["width"] and 0 <= v < cam["height"]
    return u, v, valid


def world_to_camera_ref(P, p, R, cam: dict) -> torch.Tensor:
    R_cb = torch.tensor(cam["R_cam_body"], dtype=torch.float64)
    return R_cb @ R.to(torch.float64).T @ (torch.as_tensor(P, dtype=torch.float64) - p.to(torch.float64))


def random_rotations(n: int, gen: torch.Generator, dtype=torch.float64, scale: float = math.pi) -> torch.Tensor:
    from quadtorch.utils.rotations import exp_so3
    phi = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2 - 1) * scale
    return exp_so3(phi).to(dtype)
