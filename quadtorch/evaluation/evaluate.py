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
    wall_time_s: float = 0.0

    def metrics(self, suffix: str = "") -> dict[str, float]:
        return {
            f"eval_return{suffix}": self.mean_return,
            f"success_rate{suffix}": self.success_rate,
            f"crash_rate{suffix}": self.crash_rate,
            f"final_position_error{suffix}": self.final_position_error,
        }


class Evaluator:
    """Flies a policy on a fixed evaluation set and reports return, success, crashes, errors.

    The return is the SPEC's: the sum of per-step rewards ``dt r_t`` until the episode ends, a crash
    adding its step cost times the time left. Success (no crash, and at the end of the episode
    position error, speed and tilt below the configured tolerances) is defined in
    ``conf/eval/default.yaml``.
    """

    def __init__(self, eval_cfg: Mapping[str, Any], make_task: Callable[..., HoverTask]):
        self.cfg = eval_cfg
        for key in ("num_envs", "seed", "init", "seconds", "long_seconds", "success"):
            if key not in eval_cfg:
                raise ConfigError(f"eval.{key}", "missing")
        n = int(eval_cfg["num_envs"])
        if n < 1:
            raise ConfigError("eval.num_envs", f"must be positive, got {n}")
        self._make_task = make_task
        self._task: HoverTask | None = None
        self._initial = None
        self.num_envs = n
        s = eval_cfg["success"]
        self.position_tol = float(s["position_tol"])
        self.velocity_tol = float(s["velocity_tol"])
        self.cos_tilt_tol = math.cos(math.radians(float(s["tilt_tol_deg"])))
        self.plot_envs = int(eval_cfg.get("plot_envs", 16))

    def task(self, seconds: float) -> HoverTask:
        """The evaluation task (one for every episode length: its length is a tensor, no recompile)."""
        if self._task is None:
            self._task = self._make_task(num_envs=self.num_envs, grad="none", seed=int(self.cfg["seed"]))
            self._initial = self._task.sample_initial(init=self.cfg["init"])
        steps = int(round(seconds / self._task.dt))
        if steps < 1:
            raise ConfigError("eval.seconds", f"must be at least one policy step, got {seconds}")
        self._task.episode_steps = steps
        return self._task

    @torch.no_grad()
    def run(self, policy: Policy, seconds: float | None = None) -> EvalResult:
        start = time.perf_counter()
        seconds = float(self.cfg["seconds"] if seconds is None else seconds)
        task = self.task(seconds)
        task.reset(state=self._initial)
        n, T = task.num_envs, task.episode_steps
        obs = task.observe(task.state)
        alive = torch.ones(n, dtype=torch.bool, device=task.device)
        ret = torch.zeros(n, dtype=task.dtype, device=task.device)
        k = min(self.plot_envs, n)
        positions = [task.state.quad.p[:k].clone()]
        err = [(task.state.quad.p - task.goal).norm(dim=-1)]
        for _ in range(T):
            out = task.step(policy(obs), auto_reset=False)
            ret = ret + torch.where(alive, out.reward, torch.zeros_like(out.reward))
            alive = alive & ~out.terminated
            obs = out.obs
            positions.append(torch.where(alive[:k, None], out.next_quad.p[:k], positions[-1]))
            err.append(torch.where(alive, (out.next_quad.p - task.goal).norm(dim=-1), err[-1]))
        q = task.state.quad
        success = alive & ((q.p - task.goal).norm(dim=-1) < self.position_tol) & \
            (q.v.norm(dim=-1) < self.velocity_tol) & (q.R[:, 2, 2] > self.cos_tilt_tol)
        err_t = torch.stack(err)
        return EvalResult(
            mean_return=float(ret.mean()),
            success_rate=float(success.float().mean()),
            crash_rate=float((~alive).float().mean()),
            final_position_error=float(err_t[-1].mean()),
            seconds=seconds,
            positions=torch.stack(positions).cpu(),
            position_error=err_t.cpu(),
            crashed=(~alive).cpu(),
            wall_time_s=time.perf_counter() - start,
        )
