"""Hover / recovery task: reset distributions, observations, reward, termination.

:class:`HoverTask` is a definition of the task for a batch of ``num_envs`` vehicles, pure over
tensors: ``state = task.reset(generator, n)`` draws initial states and
``state, out = task.step(state, action, generator)`` advances them by one policy step (auto-reset
from ``generator``). The task holds no episode state, generator or compiled code; whoever runs the
loop owns those (:mod:`quadtorch.tasks.runner`: a :class:`~quadtorch.tasks.runner.Stepper` compiles
the step's tensor core, a :class:`~quadtorch.tasks.runner.TaskEnv` is a stateful batch).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Mapping, NamedTuple

import torch
from torch import Tensor

from quadtorch.dynamics import QuadrotorDynamics, QuadrotorParams, QuadState, delay_schedule
from quadtorch.dynamics.model import check_grad_mode, split_commands
from quadtorch.dynamics.params import rate_loop_spectral_radius
from quadtorch.errors import ConfigError, NonFiniteError
from quadtorch.sensors import DoubleSphereCamera
from quadtorch.tasks.episode import EpisodeLength
from quadtorch.tasks.noise import FeatureGate, ObservationNoise
from quadtorch.tasks.observation import ObservationEncoder
from quadtorch.tasks.registry import register_task
from quadtorch.tasks.reward import HoverReward
from quadtorch.tasks.settings import read_floats
from quadtorch.tasks.vehicle import ThrustDragRandomization, VehicleRandomization
from quadtorch.tasks.wind import Wind
from quadtorch.utils.rotations import euler_zyx_to_matrix

OBS_MODES = ("state", "features")
FEATURE_HISTORIES = ("frames", "differences")
DISTRIBUTIONS = ("default", "throw")
INIT_MODES = DISTRIBUTIONS + ("mix",)   # mix: each episode from one distribution, drawn by task.init_mix
# random numbers per environment and reset: p (3), yaw/pitch/roll (3), thrust (1), drag (3) uniform
# (+ 1 that picks the distribution of a mix); v (3), omega (3) normal
_N_UNIFORM = 10
_N_NORMAL = 6


class TaskState(NamedTuple):
    """Everything that evolves in the hover task, batched over environments."""

    quad: QuadState
    u_hist: Tensor        # [N, H, 4] past actions, u_hist[:, j] = action issued j + 1 steps ago
    features: Tensor      # [N, F, M, 2] normalised feature coordinates, newest first (F = 0 for state obs)
    t: Tensor             # [N] steps since the episode began
    thrust_scale: Tensor  # [N, 1]
    drag_scale: Tensor    # [N, 3]
    # [N, K] per-episode parameters of the task's target (hover: K = 0; track: the reference); the
    # default lets checkpoints written before this field existed unpickle (conform_state fills it)
    ref: Tensor | None = None
    obs_noise: Tensor | None = None   # [N, 9] this step's state-observation noise (0 wide when off), see tasks/noise.py
    wind: Tensor | None = None        # [N, 6] the episode's constant force and the gusts, N (0 wide when off), tasks/wind.py
    vehicle: Tensor | None = None     # [N, 9] the episode's vehicle scales and delay (0 wide when off), tasks/vehicle.py


class StepOutput(NamedTuple):
    obs: Tensor           # [N, obs_dim] observation after the step (after the reset where done)
    reward: Tensor        # [N] dt * r_t (+ crash cost), differentiable
    terminated: Tensor    # [N] bool, crashed
    truncated: Tensor     # [N] bool, episode length reached without a crash
    next_quad: QuadState  # state reached by the step, before any automatic reset


@dataclass(frozen=True)
class InitDistribution:
    margin: float
    tilt_scale: float
    vel_std: float
    omega_std: float

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any], prefix: str) -> "InitDistribution":
        vals = {}
        for key in cls.__dataclass_fields__:
            if key not in cfg:
                raise ConfigError(f"{prefix}.{key}", "missing")
            v = cfg[key]
            if not isinstance(v, (int, float)) or v < 0:
                raise ConfigError(f"{prefix}.{key}", f"must be a non-negative number, got {v!r}")
            vals[key] = float(v)
        return cls(**vals)

    def parameters(self, uniform: Tensor) -> tuple[float, float, float, float]:
        return self.margin, self.tilt_scale, self.vel_std, self.omega_std


class InitMixture:
    """Each episode from one of the named distributions, with the weights of ``task.init_mix``
    (``{default: 0.5, throw: 0.5}``); the extra uniform column of the reset noise picks it."""

    def __init__(self, weights: dict[str, float], dists: Mapping[str, InitDistribution],
                 device: torch.device, dtype: torch.dtype):
        self.weights = dict(weights)
        names = [k for k, w in weights.items() if w > 0]
        total = sum(weights.values())
        cum = torch.tensor([sum(weights[k] for k in names[:i + 1]) / total for i in range(len(names))],
                           device=device, dtype=dtype)
        self._edges = cum[:-1]                         # component i covers (edge_{i-1}, edge_i]
        self._table = torch.tensor([[dists[k].margin, dists[k].tilt_scale, dists[k].vel_std, dists[k].omega_std]
                                    for k in names], device=device, dtype=dtype)

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None, dists: Mapping[str, InitDistribution],
                    device: torch.device, dtype: torch.dtype) -> "InitMixture":
        if cfg is None:
            raise ConfigError("task.init_mix", "missing (weights of the initial distributions for task.init=mix)")
        weights = {}
        for name, w in dict(cfg).items():
            if name not in dists:
                raise ConfigError(f"task.init_mix.{name}", f"not an initial distribution; one of {tuple(dists)}")
            if not isinstance(w, (int, float)) or isinstance(w, bool) or w < 0:
                raise ConfigError(f"task.init_mix.{name}", f"must be a non-negative weight, got {w!r}")
            weights[name] = float(w)
        if not sum(weights.values()) > 0:
            raise ConfigError("task.init_mix", f"needs a positive weight, got {weights}")
        return cls(weights, dists, device, dtype)

    def parameters(self, uniform: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per-environment ``(margin [N, 1], tilt [N], vel_std [N, 1], omega_std [N, 1])``."""
        idx = (uniform[:, 10:11] > self._edges).sum(-1)
        par = self._table[idx]
        return par[:, 0:1], par[:, 1], par[:, 2:3], par[:, 3:4]


def _number(cfg: Mapping[str, Any], key: str, prefix: str = "task", integer: bool = False,
            minimum: float = 0.0, strict: bool = True) -> float | int:
    """``cfg[key]`` as a finite number (an integer where ``integer``) above ``minimum`` (or equal to it
    where not ``strict``), else a :class:`ConfigError` naming ``prefix.key``."""
    v = cfg.get(key)
    kind = "an integer" if integer else "a number"
    ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok_type or not math.isfinite(v):
        raise ConfigError(f"{prefix}.{key}", f"must be {kind}, got {v!r}")
    if v < minimum or (strict and v == minimum):
        raise ConfigError(f"{prefix}.{key}", f"must be {'above' if strict else 'at least'} {minimum:g}, got {v!r}")
    return int(v) if integer else float(v)


def map_state(fn, state: TaskState, *others: TaskState) -> TaskState:
    """``fn`` over the tensors of a :class:`TaskState` (and the matching tensors of ``others``)."""
    quad = QuadState(*(fn(*xs) for xs in zip(state.quad, *(o.quad for o in others))))
    rest = [fn(*xs) for xs in zip(state[1:], *(o[1:] for o in others))]
    return TaskState(quad, *rest)


def merge_states(mask: Tensor, new: TaskState, old: TaskState) -> TaskState:
    """Row-wise ``where(mask, new, old)`` over every tensor of a :class:`TaskState`."""
    def pick(a: Tensor, b: Tensor) -> Tensor:
        return torch.where(mask.reshape(mask.shape[0], *([1] * (a.dim() - 1))), a, b)
    return map_state(pick, new, old)


@register_task("hover")
class HoverTask:
    """Batched hover task on the full quadrotor model.

    Args:
        task_cfg: the ``task`` config (``conf/task/hover.yaml``).
        quad_cfg: the ``quadrotor`` config (``conf/quadrotor/*.yaml``).
        camera_cfg: the ``camera`` config (needed for ``obs="features"``).
        num_envs: number of environments ``N``.
        obs: ``"state"`` (27 values) or ``"features"`` (82 values).
        grad: ``"simple"`` (surrogate gradients of the simple model), ``"lagged"`` (surrogate
            gradients of the simple model with rate loop and rotor lag), ``"full"`` (autodiff
            through the 1 kHz model) or ``"none"``.
        delay: command delay in seconds; ``None`` takes ``task_cfg.delay``.
        randomize: per-episode domain randomisation; ``None`` takes ``task_cfg.randomize``.

    ``num_envs`` is the default batch of :meth:`reset`; :meth:`step` takes any batch.
    """

    moving_target = False        # the target is the fixed goal (evaluation: no tracking metrics)

    def __init__(self, task_cfg: Mapping[str, Any], quad_cfg: Mapping[str, Any], camera_cfg: Mapping[str, Any] | None,
                 num_envs: int, obs: str = "state", grad: str = "simple", device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, delay: float | None = None, randomize: bool | None = None):
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ConfigError("num_envs", f"must be a positive integer, got {num_envs!r}")
        if obs not in OBS_MODES:
            raise ConfigError("obs", f"must be one of {OBS_MODES}, got {obs!r}")
        check_grad_mode(grad)
        if dtype not in (torch.float32, torch.float64):
            raise ConfigError("dtype", f"must be torch.float32 or torch.float64, got {dtype!r}")
        self.num_envs = num_envs
        self.obs_mode = obs
        self.device = torch.device(device)
        self.dtype = dtype
        t = dict(device=self.device, dtype=dtype)

        self.params = QuadrotorParams.from_config(quad_cfg, device=self.device, dtype=dtype)
        self.dt = _number(task_cfg, "dt")
        self.sim_dt = _number(task_cfg, "sim_dt")
        delay = task_cfg.get("delay") if delay is None else delay
        if delay is None:
            raise ConfigError("task.delay", "no command delay given (set task.delay or obs.delay)")
        self.delay = _number({"delay": delay}, "delay", strict=False)
        episode_s = _number(task_cfg, "episode_steps", integer=True) * self.dt
        if self.delay >= episode_s:
            raise ConfigError("task.delay", f"a command delay of {self.delay:g} s is not shorter than the "
                                            f"{episode_s:g} s episode (task.episode_steps x task.dt)")
        rho = rate_loop_spectral_radius(self.params, self.sim_dt)
        if not rho < 1.0:
            raise ConfigError("quadrotor.rate_gains", f"{self.params.rate_gains.tolist()} make the body-rate loop "
                                                      f"unstable at task.sim_dt = {self.sim_dt:g} s (spectral radius "
                                                      f"{rho:.3f} >= 1); lower the gains or the integration step")
        self.schedule = delay_schedule(self.delay, self.dt, self.sim_dt)
        self.dynamics = QuadrotorDynamics(self.params, self.schedule, grad)
        self.episode = EpisodeLength(int(task_cfg["episode_steps"]), self.device)
        randomize = bool(task_cfg["randomize"] if randomize is None else randomize)
        rnd = task_cfg["randomization"]
        self.scales = ThrustDragRandomization.from_config(rnd, randomize)
        vehicle = VehicleRandomization.from_config(rnd, self.sim_dt)
        self.vehicle_rand = vehicle if randomize else VehicleRandomization()
        heaviest = self.params.mass * self.params.gravity * self.vehicle_rand.mass_scale[1]
        weakest = self.scales.thrust_scale[0] if randomize else 1.0
        lift = 4 * self.params.max_rotor_thrust * weakest
        if lift <= heaviest:
            key = "task.randomization.mass_scale" if self.vehicle_rand.mass_scale[1] > 1.0 else \
                "task.randomization.thrust_scale" if weakest < 1.0 else "quadrotor.thrust_max"
            raise ConfigError(key, f"four rotors give at most {lift:.3g} N, which cannot lift the "
                                   f"{heaviest:.3g} N vehicle")
        self._check_randomized_rate_loop()
        if self.vehicle_rand.delay is not None and self.vehicle_rand.delay[1] >= episode_s:
            raise ConfigError("task.randomization.delay", f"a command delay of {self.vehicle_rand.delay[1]:g} s is "
                                                          f"not shorter than the {episode_s:g} s episode")
        self.box_low = torch.tensor(read_floats(task_cfg, "box_low", 3), **t)
        self.box_high = torch.tensor(read_floats(task_cfg, "box_high", 3), **t)
        if not bool((self.box_high > self.box_low).all()):
            raise ConfigError("task.box_high", "must exceed task.box_low on every axis")
        self.goal = torch.tensor(read_floats(task_cfg, "goal", 3), **t)
        if not bool(((self.goal > self.box_low) & (self.goal < self.box_high)).all()):
            raise ConfigError("task.goal", "must lie inside the world box")
        init = task_cfg["init"]
        if init not in INIT_MODES:
            raise ConfigError("task.init", f"must be one of {INIT_MODES}, got {init!r}")
        self.init = init
        self.init_distributions: dict[str, Any] = {
            name: InitDistribution.from_config(task_cfg["init_distributions"][name], f"task.init_distributions.{name}")
            for name in DISTRIBUTIONS
        }
        for name, dist in self.init_distributions.items():
            if not bool((self.box_high - self.box_low > 2 * dist.margin).all()):
                raise ConfigError(f"task.init_distributions.{name}.margin", "leaves no room inside the world box")
        self.init_distributions["mix"] = InitMixture.from_config(task_cfg.get("init_mix"), self.init_distributions,
                                                                 device=self.device, dtype=dtype)
        self.reward_fn = HoverReward.from_config(task_cfg["reward"])
        self.check_finite = bool(task_cfg.get("check_finite", True))

        # action bounds [c, wx, wy, wz]
        c_lo, c_hi = self.params.collective_thrust_bounds
        if "rate_limits" in quad_cfg:
            rates = read_floats(quad_cfg, "rate_limits", 3, "quadrotor")
            rates_key = "quadrotor.rate_limits"
        else:                                 # configs stored before the limits moved to the vehicle
            rates = read_floats(task_cfg["action"], "rate_limits", 3, "task.action")
            rates_key = "task.action.rate_limits"
        if any(r <= 0 for r in rates):
            raise ConfigError(rates_key, f"must be positive, got {rates}")
        self.action_low = torch.tensor([c_lo] + [-r for r in rates], **t)
        self.action_high = torch.tensor([c_hi] + rates, **t)
        self.u_hover = torch.tensor([self.params.gravity, 0.0, 0.0, 0.0], **t)
        self.v_bound = _number(task_cfg, "obs_velocity_bound")
        self.n_actions_obs = _number(task_cfg, "action_history", integer=True, strict=False)
        self._substeps = self.dynamics.substeps
        self._delay_steps = round(self.delay / self.sim_dt)
        # a drawn delay of n intervals and a remainder needs the commands issued n and n + 1 steps back
        drawn = 1 if self.vehicle_rand.delay is None else self.vehicle_rand.delay_steps(self.sim_dt)[1] // self._substeps + 2
        self.history = max(self.schedule.history, self.n_actions_obs, 1, drawn)

        feats = task_cfg["features"]
        self.feature_points = torch.tensor([[float(x), float(y), 0.0] for x, y in feats], **t)
        self.n_frames = _number(task_cfg, "feature_frames", integer=True) if obs == "features" else 0
        if obs == "features":
            if camera_cfg is None:
                raise ConfigError("camera", "obs='features' needs a camera config")
            self.camera = DoubleSphereCamera.from_config(camera_cfg, device=self.device, dtype=dtype)
        else:
            self.camera = DoubleSphereCamera.from_config(camera_cfg, device=self.device, dtype=dtype) \
                if camera_cfg is not None else None
        target_dim = self.target_observation_scale(privileged=obs == "state")[0].numel()
        if obs == "state":
            self.obs_dim = 3 + 9 + 3 + target_dim + 4 * self.n_actions_obs
        else:
            self.obs_dim = self.n_frames * self.feature_points.shape[0] * 2 + target_dim + 4 * self.n_actions_obs

        for key in ("feature_history", "feature_difference_gain"):
            if key not in task_cfg:
                raise ConfigError(f"task.{key}", "missing")
        self.feature_history = str(task_cfg["feature_history"])
        if self.feature_history not in FEATURE_HISTORIES:
            raise ConfigError("task.feature_history", f"must be one of {FEATURE_HISTORIES}, got {self.feature_history!r}")
        self.difference_gain = float(task_cfg["feature_difference_gain"])
        if not self.difference_gain > 0:
            raise ConfigError("task.feature_difference_gain", f"must be positive, got {self.difference_gain}")
        self.noise = ObservationNoise.from_config(task_cfg.get("noise"))
        self.wind = Wind.from_config(task_cfg.get("wind"))
        self.gate = FeatureGate.from_config(task_cfg.get("feature_gate"))
        if self.gate.active and obs == "features" and self.n_frames < 2:
            raise ConfigError("task.feature_gate.hold", "holds a reading from the previous frame: needs task.feature_frames >= 2")
        self._obs_noise_dim = self.noise.state_dim(obs)
        self.encoder = ObservationEncoder(*self.observation_affine(), self.observation_mix())

    # ------------------------------------------------------------------ set-up helpers
    @property
    def grad(self) -> str:
        return self.dynamics.grad

    @grad.setter
    def grad(self, mode: str) -> None:
        self.dynamics.grad = check_grad_mode(mode)

    @property
    def episode_steps(self) -> int:
        return self.episode.steps

    @episode_steps.setter
    def episode_steps(self, steps: int) -> None:
        self.episode.steps = steps

    @property
    def hover_motor_speed(self) -> float:
        return self.params.hover_motor_speed

    # ------------------------------------------------------------------ reset
    def draw_noise(self, n: int, init: str, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """The ``(uniform, normal)`` numbers of ``n`` resets (:meth:`reset_from_noise` maps them)."""
        return self.step_draws_from(self._draw(self._draw_plan(n, init, True, False), generator), True, False)[0]

    def _draw_plan(self, n: int, init: str, reset: bool, noise: bool) -> tuple[tuple[bool, tuple[int, ...]], ...]:
        """The random draws of one step, in their order, ``(normal, shape)`` each (``torch.randn`` where
        ``normal``, else ``torch.rand``): a reset's where ``reset``, then the observation noise and the
        gusts where ``noise`` (each where it is on). Built once per argument set (a step draws every policy step)."""
        plans, key = self.__dict__.setdefault("_draw_plans", {}), (n, init, reset, noise)
        if (plan := plans.get(key)) is not None:
            return plan
        plan = []
        if reset:
            # the pure distributions keep their random stream; a task's reference draws the last columns
            plan += [(False, (n, _N_UNIFORM + (1 if init == "mix" else 0) + self.reference_noise_dim)),
                     (True, (n, _N_NORMAL))]
            if self.wind.active:                  # drawn after the rest: the initial states stay those without wind
                plan.append((True, (n, self.wind.dim)))
            if self.vehicle_rand.active:          # uniform numbers, carried behind the normal ones
                plan.append((False, (n, self.vehicle_rand.dim)))
        if noise:
            plan += self.noise.plan(self.obs_mode, n, self.feature_points.shape[0])
            if self.wind.gusting:
                plan.append((True, (n, 3)))
        plan = plans[key] = tuple(plan)
        return plan

    def _draw(self, plan: tuple[tuple[bool, tuple[int, ...]], ...], generator: torch.Generator | None) -> list[Tensor]:
        kw = dict(generator=generator, device=self.device, dtype=self.dtype)
        return [torch.randn(*shape, **kw) if normal else torch.rand(*shape, **kw) for normal, shape in plan]

    def step_draws_from(self, draws: list[Tensor], reset: bool = True, noise: bool = True):
        """:meth:`draw_step`'s nested tuples ``(reset noise, observation noise, gusts)`` from the draws of
        its plan (:meth:`step_draw_plan`), each with the same leading dimensions (one step's ``[N, ...]``
        or many steps' ``[T, N, ...]``); ``None`` for what is not drawn."""
        it = iter(draws)
        reset_noise = obs_rand = gusts = None
        if reset:
            u, g = next(it), next(it)
            if self.wind.active:
                g = torch.cat((g, next(it)), -1)
            if self.vehicle_rand.active:
                g = torch.cat((g, next(it)), -1)
            reset_noise = (u, g)
        if noise:
            obs_rand = self.noise.from_draws(self.obs_mode, it)
            gusts = next(it) if self.wind.gusting else None
        return reset_noise, obs_rand, gusts

    def step_draw_plan(self, n: int, init: str) -> tuple[tuple[bool, tuple[int, ...]], ...]:
        """The draws of :meth:`draw_step` with a generator and automatic resets, in its order:
        ``(normal, shape)`` each, ``torch.randn`` where ``normal``, else ``torch.rand`` (what a loop
        owner draws for many steps at once: :meth:`~quadtorch.tasks.runner.Stepper.rollout`)."""
        return self._draw_plan(n, init, True, True)

    def reset_from_noise(self, uniform: Tensor, normal: Tensor, dist: "InitDistribution | InitMixture") -> TaskState:
        """Initial states from uniform ``[N, 10]`` (``[N, 11]`` for a mixture) and normal ``[N, 6]`` noise."""
        margin, tilt, vel_std, omega_std = dist.parameters(uniform)
        lo = self.box_low + margin
        hi = self.box_high - margin
        ref = self.draw_reference(uniform[:, uniform.shape[1] - self.reference_noise_dim:])
        p = self.start_position(lo + (hi - lo) * uniform[:, 0:3], uniform[:, 0:3], ref)
        yaw = math.pi * (2.0 * uniform[:, 3] - 1.0)
        pitch = tilt * math.pi * (2.0 * uniform[:, 4] - 1.0)
        roll = tilt * math.pi * (2.0 * uniform[:, 5] - 1.0)
        R = euler_zyx_to_matrix(yaw, pitch, roll)
        v = self.start_velocity(vel_std * normal[:, 0:3], ref)
        omega = omega_std * normal[:, 3:6]
        thrust_scale, drag_scale = self.scales.draw(uniform[:, 6:10])
        w = _N_NORMAL + self.wind.dim
        vehicle = self.vehicle_rand.initial(normal[:, w:], self._delay_steps, self.sim_dt) if self.vehicle_rand.active \
            else None
        return self._initial_state(p, R, v, omega, thrust_scale, drag_scale, ref,
                                   self.wind.initial(normal[:, _N_NORMAL:w]) if self.wind.active else None, vehicle)

    # the start of an episode, where a task's target shapes it (hover: the box, at rest)
    reference_noise_dim = 0      # uniform numbers per reset that draw_reference takes (the last columns)

    def draw_reference(self, uniform: Tensor) -> Tensor:
        """Per-episode target parameters ``[N, K]`` (``TaskState.ref``) from uniform noise; hover: none."""
        return uniform.new_zeros(uniform.shape[0], 0)

    def start_position(self, p_box: Tensor, uniform: Tensor, ref: Tensor) -> Tensor:
        """Initial position from ``p_box`` (uniform in the box shrunk by the margin) or the unit
        ``uniform`` ``[N, 3]`` it was drawn from; hover: ``p_box``."""
        return p_box

    def start_velocity(self, v_noise: Tensor, ref: Tensor) -> Tensor:
        """Initial velocity from the distribution's noise; hover: the noise."""
        return v_noise

    def _initial_state(self, p, R, v, omega, thrust_scale, drag_scale, ref: Tensor | None = None,
                       wind: Tensor | None = None, vehicle: Tensor | None = None) -> TaskState:
        n = p.shape[0]
        t = dict(device=self.device, dtype=self.dtype)
        motor = torch.full((n, 4), self.params.hover_motor_speed, **t)
        quad = QuadState(p, R, v, omega, motor, torch.zeros(n, 3, **t))
        u_hist = self.u_hover.expand(n, self.history, 4).clone()
        if self.n_frames:
            frame, _ = self.camera.observe(self.feature_points, p, R)
            features = frame.unsqueeze(1).expand(n, self.n_frames, *frame.shape[1:]).clone()
        else:
            features = torch.zeros(n, 0, self.feature_points.shape[0], 2, **t)
        if ref is None:
            ref = torch.zeros(n, 0, **t)
        return TaskState(quad, u_hist, features, torch.zeros(n, dtype=torch.long, device=self.device),
                         thrust_scale, drag_scale, ref, torch.zeros(n, self._obs_noise_dim, **t),
                         torch.zeros(n, self.wind.dim, **t) if wind is None else wind,
                         self._nominal_vehicle(n) if vehicle is None else vehicle)

    def _nominal_vehicle(self, n: int) -> Tensor:
        """``TaskState.vehicle`` of the nominal vehicle and delay (``[N, 0]`` without randomisation)."""
        t = dict(device=self.device, dtype=self.dtype)
        if not self.vehicle_rand.active:
            return torch.zeros(n, 0, **t)
        row = torch.ones(self.vehicle_rand.dim, **t)
        row[-1] = float(self._delay_steps)
        return row.expand(n, -1).clone()

    def _check_randomized_rate_loop(self) -> None:
        """The body-rate loop must settle for every vehicle the ranges allow (highest gain, both
        ends of the motor time constant; the controller's inertia is the nominal one, so the loop
        gain scales with gain / inertia)."""
        vr = self.vehicle_rand
        if not vr.scales_vehicle:
            return
        gain = vr.rate_gain_scale[1] / vr.inertia_scale[0]
        for tau in vr.motor_time_constant_scale:
            P = replace(self.params, rate_gains=self.params.rate_gains * gain,
                        motor_time_constant=self.params.motor_time_constant * tau)
            rho = rate_loop_spectral_radius(P, self.sim_dt)
            if not rho < 1.0:
                raise ConfigError("task.randomization.rate_gain_scale",
                                  f"a gain scale of {vr.rate_gain_scale[1]:g} (inertia scale {vr.inertia_scale[0]:g}, "
                                  f"motor time constant scale {tau:g}) makes the body-rate loop unstable at "
                                  f"task.sim_dt = {self.sim_dt:g} s (spectral radius {rho:.3f} >= 1)")

    def reset(self, generator: torch.Generator, n: int | None = None, init: str | None = None) -> TaskState:
        """Pure reset: ``n`` (default ``num_envs``) initial states of the ``init`` distribution
        (default: the task's) drawn from ``generator`` (:meth:`draw_noise`, mapped by
        :meth:`reset_from_noise`)."""
        init = self.init if init is None else init
        if init not in INIT_MODES:
            raise ConfigError("init", f"must be one of {INIT_MODES}, got {init!r}")
        uniform, normal = self.draw_noise(self.num_envs if n is None else n, init, generator)
        return self.reset_from_noise(uniform, normal, self.init_distributions[init])

    def state_from(self, p: Tensor, R: Tensor, v: Tensor | None = None, omega: Tensor | None = None) -> TaskState:
        """A task state from given poses (and velocities), without randomisation (nominal vehicle)."""
        t = dict(device=self.device, dtype=self.dtype)
        p = torch.as_tensor(p, **t)
        R = torch.as_tensor(R, **t)
        n = p.shape[0]
        v = torch.zeros(n, 3, **t) if v is None else torch.as_tensor(v, **t)
        omega = torch.zeros(n, 3, **t) if omega is None else torch.as_tensor(omega, **t)
        for name, x, shape in (("p", p, (n, 3)), ("R", R, (n, 3, 3)), ("v", v, (n, 3)), ("omega", omega, (n, 3))):
            if tuple(x.shape) != shape:
                raise ValueError(f"{name}: expected shape {list(shape)}, got {list(x.shape)}")
            if not bool(torch.isfinite(x).all()):
                raise NonFiniteError(f"{name}: reset state contains NaN or Inf")
        eye = torch.eye(3, **t)
        if not bool(torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-4)):
            raise ValueError("R: reset attitudes must be rotation matrices (R R^T = I)")
        if not bool((torch.linalg.det(R) > 0).all()):
            raise ValueError("R: reset attitudes must be rotations (det R = +1), not reflections")
        return self._initial_state(p, R, v, omega, torch.ones(n, 1, **t), torch.ones(n, 3, **t))

    # ------------------------------------------------------------------ observation
    @staticmethod
    def _to_unit(low: Tensor, high: Tensor) -> tuple[Tensor, Tensor]:
        """``(scale, offset)`` mapping ``[low, high]`` to ``[-1, 1]``."""
        scale = 2.0 / (high - low)
        return scale, -1.0 - low * scale

    def scale_actions(self, u: Tensor) -> Tensor:
        scale, offset = self._to_unit(self.action_low, self.action_high)
        return u * scale + offset

    def scale_position(self, p: Tensor) -> Tensor:
        scale, offset = self._to_unit(self.box_low, self.box_high)
        return p * scale + offset

    def raw_observation(self, state: TaskState) -> Tensor:
        """Unscaled observation ``[N, obs_dim]``: physical units (state) or normalised pixels (features)."""
        if self.obs_mode == "state":
            return self._state_observation(state, *ObservationNoise.apply_state(
                state.quad.p, state.quad.R, state.quad.v, state.obs_noise))
        n = state.t.shape[0]
        actions = state.u_hist[:, : self.n_actions_obs].reshape(n, -1)
        return torch.cat((state.features.reshape(n, -1), self.target_observation(state, privileged=False), actions),
                         dim=-1)

    def raw_state_observation(self, state: TaskState) -> Tensor:
        """The state task's unscaled observation ``[p, vec(R), v, target block, last actions]`` in any
        obs mode (what a state-based teacher policy flies on, see :mod:`quadtorch.algorithms.distill`;
        the target block is empty for hover); always noise-free."""
        q = state.quad
        return self._state_observation(state, q.p, q.R, q.v)

    def _state_observation(self, state: TaskState, p: Tensor, R: Tensor, v: Tensor) -> Tensor:
        n = state.t.shape[0]
        return torch.cat((p, R.reshape(n, 9), v, self.target_observation(state, privileged=True),
                          state.u_hist[:, : self.n_actions_obs].reshape(n, -1)), dim=-1)

    def target_observation(self, state: TaskState, privileged: bool) -> Tensor:
        """The task's view of its target ``[N, K]``, placed before the last actions in both
        observations (``privileged``: the state observation, else the feature one). Hover: nothing,
        the goal is fixed; a tracking task shows the reference relative to the vehicle."""
        return state.quad.p.new_zeros(state.quad.p.shape[0], 0)

    def target_observation_scale(self, privileged: bool) -> tuple[Tensor, Tensor]:
        """``(scale, offset)`` of :meth:`target_observation` into the policy's observation."""
        empty = torch.zeros(0, device=self.device, dtype=self.dtype)
        return empty, empty

    def observation_affine(self) -> tuple[Tensor, Tensor]:
        """``(scale, offset)`` with ``observation = raw * scale + offset``, each ``[obs_dim]``.

        State: p scaled to the box, vec(R) (row-major) as is, v / ``obs_velocity_bound``;
        features: as produced by the camera; actions: scaled by the action bounds. Everything
        nominal lies in ``[-1, 1]``.
        """
        t = dict(device=self.device, dtype=self.dtype)
        a_scale, a_offset = self._to_unit(self.action_low, self.action_high)
        parts_s, parts_o = [], []
        if self.obs_mode == "state":
            p_scale, p_offset = self._to_unit(self.box_low, self.box_high)
            parts_s += [p_scale, torch.ones(9, **t), torch.full((3,), 1.0 / self.v_bound, **t)]
            parts_o += [p_offset, torch.zeros(9, **t), torch.zeros(3, **t)]
        else:
            n_feat = self.n_frames * self.feature_points.shape[0] * 2
            parts_s.append(torch.ones(n_feat, **t))
            parts_o.append(torch.zeros(n_feat, **t))
        target_scale, target_offset = self.target_observation_scale(privileged=self.obs_mode == "state")
        parts_s.append(target_scale)
        parts_o.append(target_offset)
        parts_s += [a_scale] * self.n_actions_obs
        parts_o += [a_offset] * self.n_actions_obs
        return torch.cat(parts_s), torch.cat(parts_o)

    def observation_mix(self) -> Tensor | None:
        """Linear map ``[obs_dim, obs_dim]`` applied after the affine (``None``: identity).

        With ``task.feature_history: differences`` the feature history is shown as the newest
        frame followed by ``feature_difference_gain * (frame_k - frame_{k+1})`` for the older
        frames: the same 70 values re-expressed, but the image motion (velocity, rotation) that
        consecutive frames differ by becomes an input of its own instead of a tiny difference
        between two nearly equal inputs, which gradient steps on the first layer hardly resolve.
        """
        if self.obs_mode != "features" or self.feature_history == "frames":
            return None
        t = dict(device=self.device, dtype=self.dtype)
        m = self.feature_points.shape[0] * 2                 # values per frame
        W = torch.eye(self.obs_dim, **t)
        for k in range(1, self.n_frames):                    # row block k: gain * (frame_{k-1} - frame_k)
            rows = slice(k * m, (k + 1) * m)
            W[rows, rows] = 0.0
            W[rows, (k - 1) * m:k * m] = self.difference_gain * torch.eye(m, **t)
            W[rows, k * m:(k + 1) * m] = -self.difference_gain * torch.eye(m, **t)
        return W

    def observe(self, state: TaskState) -> Tensor:
        """Observation ``[N, obs_dim]`` of a task state (differentiable): the raw observation through
        the task's :attr:`encoder` (:meth:`observation_affine`, then :meth:`observation_mix`)."""
        return self.encoder(self.raw_observation(state))

    def state_targets(self, state: TaskState) -> Tensor:
        """The 15-value regression target of pretraining: ``[p scaled to the box, vec(R), v / v_bound]``."""
        q = state.quad
        n = q.p.shape[0]
        return torch.cat((self.scale_position(q.p), q.R.reshape(n, 9), q.v / self.v_bound), dim=-1)

    # ------------------------------------------------------------------ target
    def target(self, t: Tensor, ref: Tensor) -> tuple[Tensor, Tensor | None]:
        """Where the vehicle should be at step ``t`` ``[N]`` of its episode: ``(position, velocity)``
        (broadcastable to ``[N, 3]``; velocity ``None``: at rest). Hover: the fixed goal; a task with a
        moving target (:mod:`quadtorch.tasks.track`) overrides it, reading its per-episode ``ref``."""
        return self.goal, None

    def target_errors(self, state: TaskState) -> tuple[Tensor, Tensor]:
        """Distance to the target position and speed relative to the target velocity, ``[N]`` each
        (what evaluation success and the time to stable are measured on)."""
        p_target, v_target = self.target(state.t, state.ref)
        q = state.quad
        v_err = q.v if v_target is None else q.v - v_target
        return (q.p - p_target).norm(dim=-1), v_err.norm(dim=-1)

    def target_positions(self, state: TaskState) -> Tensor:
        """Target position of every environment ``[N, 3]`` (plots)."""
        p_target, _ = self.target(state.t, state.ref)
        return p_target.expand_as(state.quad.p)

    # ------------------------------------------------------------------ step
    def clip_action(self, action: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def step_core(self, state: TaskState, action: Tensor, noise: tuple[Tensor, Tensor] | None,
                  grad: str | None = None, obs_rand: tuple[Tensor, Tensor] | None = None,
                  wind_rand: Tensor | None = None, init: str | None = None
                  ) -> tuple[TaskState, Tensor, Tensor, Tensor, Tensor, QuadState]:
        """Pure step: ``(state, action, reset noise or None) -> (state', obs', reward, terminated, truncated, quad')``.

        ``noise`` is the ``(uniform, normal)`` draw of :meth:`draw_noise`: the environments that end
        restart from the initial states it maps to (in the same compiled graph as the step).
        ``grad``: the gradient mode of this step (``None``: the task's). ``obs_rand``: the
        observation noise's draw (:meth:`ObservationNoise.from_draws`), ``None`` when it is off;
        ``wind_rand``: the gusts' normal numbers ``[N, 3]`` (``None``: no gusts). ``init``: the
        distribution the ended episodes restart from (``None``: the task's)."""
        u = self.clip_action(action)
        u_prev = state.u_hist[:, 0]
        hist = torch.cat((u.unsqueeze(1), state.u_hist[:, :-1]), dim=1)          # hist[:, j] = u_{t-j}
        vr, vehicle, split = self.vehicle_rand, None, None
        if vr.delay is None:
            commands = torch.stack([hist[:, lag] for lag in self.schedule.lags], dim=1)
        else:
            commands, split = split_commands(hist, VehicleRandomization.delay_of(state.vehicle), self._substeps)
        if vr.scales_vehicle:
            vehicle = VehicleRandomization.params(self.params, state.vehicle)
        mass = self.params.mass if vehicle is None else vehicle.mass
        quad = self.dynamics.step(state.quad, commands, state.thrust_scale, state.drag_scale, grad,
                                  Wind.acceleration(state.wind, mass), split, vehicle)

        finite = torch.isfinite(quad.p).all(-1) & torch.isfinite(quad.v).all(-1) & \
            torch.isfinite(quad.R).flatten(1).all(-1) & torch.isfinite(quad.omega).all(-1)
        inside = ((quad.p >= self.box_low) & (quad.p <= self.box_high)).all(-1)
        terminated = ~(inside & finite)
        t_next = state.t + 1
        truncated = self.episode.truncated(t_next, terminated)

        p_target, v_target = self.target(t_next, state.ref)
        v_err = quad.v if v_target is None else quad.v - v_target
        rate = self.reward_fn.rate(quad.p, v_err, quad.omega, u, u_prev, p_target, self.u_hover)
        rate = torch.where(finite, rate, torch.zeros_like(rate))
        reward = self.dt * rate
        if self.reward_fn.crash_penalty:
            time_left = self.episode.steps_left(t_next).to(self.dtype) * self.dt
            reward = reward + torch.where(terminated, rate.detach() * time_left, torch.zeros_like(rate))

        if self.n_frames:
            frame, _ = self.camera.observe(self.feature_points, quad.p, quad.R)
            features = torch.cat((frame.unsqueeze(1), state.features[:, :-1]), dim=1)
        else:
            features = state.features
        nxt = TaskState(quad, hist, features, t_next, state.thrust_scale, state.drag_scale, state.ref,
                        state.obs_noise, self.wind.advance(state.wind, wind_rand, self.dt), state.vehicle)
        if noise is not None:
            dist = self.init_distributions[self.init if init is None else init]
            fresh = self.reset_from_noise(noise[0], noise[1], dist)
            done = terminated | truncated
            nxt = merge_states(done, fresh, nxt)
        if obs_rand is not None:              # measured, not true: the newest frame, or this step's state noise
            if self.obs_mode == "state":
                nxt = nxt._replace(obs_noise=self.noise.state_noise(obs_rand[0]))
            else:
                size = (self.camera.width, self.camera.height)
                frame = self.noise.noisy_frame(nxt.features[:, 0], obs_rand[0], obs_rand[1], size)
                if self.gate.active:          # the detector pipeline's hold of lost or implausible readings
                    frame = self.gate.apply(frame, nxt.features[:, 1], self.noise.dropout_value)
                nxt = nxt._replace(features=torch.cat((frame.unsqueeze(1), nxt.features[:, 1:]), dim=1))
        return nxt, self.observe(nxt), reward, terminated, truncated, quad

    def step(self, state: TaskState, action: Tensor, generator: torch.Generator | None = None,
             grad: str | None = None, auto_reset: bool | None = None, init: str | None = None, core=None
             ) -> tuple[TaskState, StepOutput]:
        """Pure step: ``(state, action) -> (next state, output)``.

        With ``auto_reset`` (default: when a ``generator`` is given) the episodes that end restart
        from initial states drawn from ``generator``; otherwise they are left where they ended (the
        caller decides), from the ``init`` distribution (``None``: the task's). Observation noise, when
        configured, is drawn from ``generator`` too. ``grad`` is the gradient mode of this step
        (``None``: the task's own). ``core``: the function that computes the step from its inputs and
        draws (default :meth:`step_core`; a :class:`~quadtorch.tasks.runner.Stepper` passes its
        compiled copy)."""
        n = state.t.shape[0]
        auto_reset = generator is not None if auto_reset is None else bool(auto_reset)
        if generator is None and (auto_reset or self.noise.active(self.obs_mode) or self.wind.gusting):
            raise ValueError("generator: needed for " + ("auto-reset" if auto_reset else "the observation noise or gusts"))
        self.check_action(action, n)
        if self.check_finite and not bool(torch.isfinite(action).all()):
            bad = (~torch.isfinite(action)).any(-1).nonzero().flatten().tolist()
            raise NonFiniteError(f"action: NaN or Inf in environments {bad[:10]}")
        if grad is not None:
            check_grad_mode(grad)
        if (self.grad if grad is None else grad) == "none":
            action = action.detach()          # grad="none": no graph at all, not even through the action terms
        init = self.init if init is None else init
        if init not in INIT_MODES:
            raise ConfigError("init", f"must be one of {INIT_MODES}, got {init!r}")
        noise, obs_rand, wind_rand = self.draw_step(n, init, generator, auto_reset)
        nxt, obs, reward, terminated, truncated, quad = (self.step_core if core is None else core)(
            state, action, noise, grad, obs_rand, wind_rand, None if init == self.init else init)
        return nxt, StepOutput(obs, reward, terminated, truncated, quad)

    def check_action(self, action: Tensor, n: int) -> None:
        """Refuse, naming ``action``, an action batch of another shape than ``[n, 4]``, dtype or device."""
        if action.shape != (n, 4):
            raise ValueError(f"action: expected shape [{n}, 4], got {list(action.shape)}")
        if action.dtype != self.dtype or action.device != self.device:
            raise ValueError(f"action: expected dtype {self.dtype} on {self.device}, got {action.dtype} on {action.device}")

    def draw_step(self, n: int, init: str, generator: torch.Generator | None, auto_reset: bool = True):
        """One step's random numbers, in the order :meth:`step` draws them: the reset noise
        (``None`` without ``auto_reset``), the observation noise and the gusts (each ``None`` when off,
        and without a generator)."""
        noise = generator is not None
        return self.step_draws_from(self._draw(self._draw_plan(n, init, auto_reset, noise), generator), auto_reset,
                                    noise)

    def conform_state(self, state: TaskState) -> TaskState:
        """A stored state (a checkpoint's snapshot) on this task's device and dtype, with the
        fields of older snapshots filled in; pure."""
        ref = self.reset(torch.Generator(device=self.device).manual_seed(0), n=1)   # the fields' widths
        n = state.t.shape[0]
        if state.ref is None:                 # a snapshot of before the task's ``ref`` field (hover: empty)
            state = state._replace(ref=ref.ref.expand(n, -1).clone())
        if state.obs_noise is None:           # ... or of before the observation noise, or the wind
            state = state._replace(obs_noise=torch.zeros_like(ref.obs_noise[:1]).expand(n, -1).clone())
        if state.wind is None:
            state = state._replace(wind=torch.zeros_like(ref.wind[:1]).expand(n, -1).clone())
        if state.vehicle is None:
            state = state._replace(vehicle=self._nominal_vehicle(n))
        return map_state(lambda x, r: x.to(device=r.device, dtype=r.dtype), state, ref)


def copy_state(state: TaskState) -> TaskState:
    """A detached copy of ``state`` (for a checkpoint)."""
    return map_state(lambda x: x.detach().clone(), state)


def detach_state(state: TaskState) -> TaskState:
    """``state`` without its autograd history (the start of a new training window)."""
    return map_state(lambda x: x.detach(), state)
