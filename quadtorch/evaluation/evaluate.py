"""Evaluation shared by every algorithm: fixed, seeded initial states, deterministic actions."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError
from quadtorch.tasks import HoverTask
from quadtorch.tasks.runner import Stepper

Policy = Callable[[Tensor], Tensor]


@dataclass
class EvalResult:
    """Metrics of one evaluation and the trajectories used for plots."""

    mean_return: float
    success_rate: float
    crash_rate: float
    final_position_error: float
    seconds: float
    positions: Tensor = field(repr=False)      # [T + 1, n_plot, 3]
    position_error: Tensor = field(repr=False)  # [T + 1, N] |p - goal|, frozen at a crash
    crashed: Tensor = field(repr=False)        # [N] bool
    settle_time: Tensor = field(repr=False, default=None)  # [N] s until stable to the end (inf: never)
    wall_time_s: float = 0.0
    targets: Tensor | None = field(repr=False, default=None)  # [T + 1, n_plot, 3] target positions (plots)
    attitudes: Tensor | None = field(repr=False, default=None)  # [T + 1, n_plot, 3, 3] (videos)
    tracking: bool = False          # the task's target moves: report tracking error metrics
    tracking_rmse: float = float("nan")    # RMS over the episode of |p - target| (mean over episodes), m
    tracking_share: float = float("nan")   # share of the steps within eval.tracking_tol of the target

    @property
    def settled_rate(self) -> float:
        """Share of episodes that end within the position and speed tolerances and stay there."""
        return float(torch.isfinite(self.settle_time).float().mean())

    def settle_time_quantile(self, q: float) -> float:
        """Quantile ``q`` of the time to stable over the settled episodes (nan when none settled)."""
        ok = self.settle_time[torch.isfinite(self.settle_time)]
        return float(torch.quantile(ok.double(), q)) if ok.numel() else float("nan")

    def metrics(self, suffix: str = "") -> dict[str, float]:
        tracking = {f"tracking_rmse{suffix}": self.tracking_rmse,
                    f"tracking_share{suffix}": self.tracking_share} if self.tracking else {}
        return {**tracking,
            f"eval_return{suffix}": self.mean_return,
            f"success_rate{suffix}": self.success_rate,
            f"crash_rate{suffix}": self.crash_rate,
            f"final_position_error{suffix}": self.final_position_error,
            f"settled_rate{suffix}": self.settled_rate,
            f"settle_time_median_s{suffix}": self.settle_time_quantile(0.5),
            f"settle_time_p90_s{suffix}": self.settle_time_quantile(0.9),
        }


def settle_times(position_error: Tensor, speed: Tensor, crashed: Tensor, position_tol: float, velocity_tol: float,
                 dt: float) -> Tensor:
    """Time ``[N]`` from which position error and speed (``[T + 1, N]``, one row per policy step)
    stay below the tolerances until the end; ``inf`` for crashed episodes and those that never do."""
    unstable = (position_error >= position_tol) | (speed >= velocity_tol)
    unstable[-1] |= crashed
    T = position_error.shape[0] - 1
    steps = torch.arange(T + 1, device=position_error.device).unsqueeze(1)
    last_bad = torch.where(unstable, steps, torch.full_like(steps, -1)).amax(dim=0)
    return torch.where(last_bad < T, (last_bad + 1).to(position_error.dtype) * dt,
                       torch.full_like(position_error[0], float("inf")))


_NOISE_SEED = 1000     # offset of the evaluation's noise stream from eval.seed


class Evaluator:
    """Flies a policy on a fixed evaluation set and reports return, success, crashes, errors.

    The return is the SPEC's: the sum of per-step rewards ``dt r_t`` until the episode ends, a crash
    adding its step cost times the time left. Success (no crash, and at the end of the episode
    position error, speed and tilt below the configured tolerances) is defined in
    ``conf/eval/default.yaml``. The time to stable of an episode is the time from which position
    error and speed stay below those tolerances until its end (``inf`` if they never do);
    ``eval.init=throw`` measures recovery from the throw distribution. Errors are measured against
    the task's target (:meth:`~quadtorch.tasks.HoverTask.target_errors`: the goal when hovering, the
    reference when tracking); a task with a moving target also gets the tracking RMSE and the share
    of the steps within ``eval.tracking_tol`` of it (a crashed episode is outside from its crash on).

    The evaluator runs its own loop on the task's pure interface: it owns the generators and the
    compiled step (``eval.compile``; ``null`` follows ``compile``, the run's setting).
    """

    def __init__(self, eval_cfg: Mapping[str, Any], make_task: Callable[..., HoverTask], compile: bool = False):
        self.cfg = eval_cfg
        for key in ("num_envs", "seed", "init", "seconds", "long_seconds", "success"):
            if key not in eval_cfg:
                raise ConfigError(f"eval.{key}", "missing")
        n = int(eval_cfg["num_envs"])
        if n < 1:
            raise ConfigError("eval.num_envs", f"must be positive, got {n}")
        self._make_task = make_task
        self._compile = bool(compile if eval_cfg.get("compile") is None else eval_cfg["compile"])
        self._task: HoverTask | None = None
        self._stepper: Stepper | None = None
        self._initial = None
        self.num_envs = n
        s = eval_cfg["success"]
        self.position_tol = float(s["position_tol"])
        self.velocity_tol = float(s["velocity_tol"])
        self.cos_tilt_tol = math.cos(math.radians(float(s["tilt_tol_deg"])))
        self.plot_envs = int(eval_cfg.get("plot_envs", 16))
        self.tracking_tol = float(eval_cfg.get("tracking_tol", 0.2))

    def task(self, seconds: float) -> HoverTask:
        """The evaluation task (one for every episode length: its length is a tensor, no recompile)."""
        if self._task is None:
            self._task = self._make_task(num_envs=self.num_envs, grad="none")
            self._stepper = Stepper(self._task, compile=self._compile)
            self._initial = {}
        steps = int(round(seconds / self._task.dt))
        if steps < 1:
            raise ConfigError("eval.seconds", f"must be at least one policy step, got {seconds}")
        self._task.episode_steps = steps
        return self._task

    def initial_states(self, init: str):
        """The fixed initial states of distribution ``init``: each drawn once, from its own seed
        (``eval.seed``, plus the distribution's index for the others), so every set is the same
        whatever was evaluated before."""
        from quadtorch.tasks.hover import DISTRIBUTIONS
        if init not in DISTRIBUTIONS:
            raise ConfigError("eval.init", f"must be one of {DISTRIBUTIONS}, got {init!r}")
        if init not in self._initial:
            task = self._task
            g = torch.Generator(device=task.device).manual_seed(int(self.cfg["seed"]) + DISTRIBUTIONS.index(init))
            task.draw_noise(task.num_envs, "default", g)   # one reset's draw skipped: the sets of every release
            self._initial[init] = self._stepper.reset(g, init=init)
        return self._initial[init]

    @torch.no_grad()
    def run(self, policy: Policy, seconds: float | None = None, init: str | None = None) -> EvalResult:
        """Fly ``policy`` for ``seconds`` (``eval.seconds``) from the fixed initial states of ``init``
        (``eval.init``)."""
        start = time.perf_counter()
        seconds = float(self.cfg["seconds"] if seconds is None else seconds)
        task = self.task(seconds)
        state = self.initial_states(str(self.cfg["init"] if init is None else init))
        # observation noise and gusts (if any): the same draw every run
        g = torch.Generator(device=task.device).manual_seed(int(self.cfg["seed"]) + _NOISE_SEED)
        n, T = task.num_envs, task.episode_steps
        obs = task.observe(state)
        alive = torch.ones(n, dtype=torch.bool, device=task.device)
        ret = torch.zeros(n, dtype=task.dtype, device=task.device)
        k = min(self.plot_envs, n)
        positions = [state.quad.p[:k].clone()]
        targets = [task.target_positions(state)[:k].clone()]
        attitudes = [state.quad.R[:k].clone()]
        e, sp = task.target_errors(state)
        err, speed, inside = [e], [sp], [e < self.tracking_tol]
        for _ in range(T):
            state, out = self._stepper.step(state, policy(obs), g, auto_reset=False)   # ended episodes stay ended
            ret = ret + torch.where(alive, out.reward, torch.zeros_like(out.reward))
            alive = alive & ~out.terminated
            obs = out.obs
            e, sp = task.target_errors(state)
            positions.append(torch.where(alive[:k, None], out.next_quad.p[:k], positions[-1]))
            targets.append(task.target_positions(state)[:k])
            attitudes.append(torch.where(alive[:k, None, None], out.next_quad.R[:k], attitudes[-1]))
            err.append(torch.where(alive, e, err[-1]))
            speed.append(torch.where(alive, sp, speed[-1]))
            inside.append(alive & (e < self.tracking_tol))
        q = state.quad
        success = alive & (err[-1] < self.position_tol) & (speed[-1] < self.velocity_tol) & \
            (q.R[:, 2, 2] > self.cos_tilt_tol)
        err_t = torch.stack(err)
        settle = settle_times(err_t, torch.stack(speed), ~alive, self.position_tol, self.velocity_tol, task.dt)
        tracking = bool(task.moving_target)
        return EvalResult(
            mean_return=float(ret.mean()),
            success_rate=float(success.float().mean()),
            crash_rate=float((~alive).float().mean()),
            final_position_error=float(err_t[-1].mean()),
            seconds=seconds,
            positions=torch.stack(positions).cpu(),
            position_error=err_t.cpu(),
            crashed=(~alive).cpu(),
            settle_time=settle.cpu(),
            wall_time_s=time.perf_counter() - start,
            targets=torch.stack(targets).cpu(),
            attitudes=torch.stack(attitudes).cpu(),
            tracking=tracking,
            tracking_rmse=float(err_t.square().mean(0).sqrt().mean()),
            tracking_share=float(torch.stack(inside).float().mean()),
        )
