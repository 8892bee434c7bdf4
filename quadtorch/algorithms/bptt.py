"""Back-propagation through time in the differentiable simulator."""
from __future__ import annotations

import math
from typing import Any

import torch
from omegaconf import DictConfig
from torch import Tensor

from quadtorch.dynamics.model import DIFFERENTIABLE_MODES
from quadtorch.errors import ConfigError
from quadtorch.policies import MLPPolicy
from quadtorch.tasks import HoverTask, TaskState, copy_state, detach_state
from quadtorch.tasks.runner import (Stepper, chunk_refusal, episode_generator, later_step_flags, one_call_faster,
                                    one_call_refusal, with_requires_grad)


LOOPS = ("auto", "step", "block")


def resolved_loop(loop: str, compile: bool, device: torch.device, num_envs: int, chunk: int = 1,
                  refused: bool = False) -> str:
    """The window loop ``algo.loop`` runs (``step`` or ``block``): ``auto`` is ``block`` for a compiled
    run of one call per step's chunk (``chunk`` 1) where the window as one call runs faster
    (:func:`~quadtorch.tasks.runner.one_call_faster`: the CPU, one or two environments) and is not
    ``refused`` (:func:`~quadtorch.tasks.runner.one_call_refusal`), else ``step``."""
    if loop != "auto":
        return loop
    return "block" if compile and chunk == 1 and one_call_faster(device, num_envs) and not refused else "step"


def make_lr_lambda(schedule: str, decay_iterations: int, final_ratio: float, key: str = "algo.lr_schedule"):
    """Multiplier of the base learning rate at iteration ``i`` (cosine or constant)."""
    if schedule == "constant":
        return lambda i: 1.0
    if schedule != "cosine":
        raise ConfigError(key, f"must be 'cosine' or 'constant', got {schedule!r}")
    if decay_iterations < 0:
        raise ConfigError("algo.lr_decay_iterations", f"must be non-negative, got {decay_iterations}")
    if decay_iterations == 0:            # iterations = 0 (a distilled policy as it is): nothing to decay over
        return lambda i: 1.0

    def cosine(i: int) -> float:
        x = min(i, decay_iterations) / decay_iterations
        return final_ratio + (1.0 - final_ratio) * 0.5 * (1.0 + math.cos(math.pi * x))
    return cosine


def make_optimizer(params, algo_cfg: DictConfig) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    lr = float(algo_cfg.lr)
    if not lr > 0:
        raise ConfigError("algo.lr", f"must be positive, got {lr}")
    opt = torch.optim.Adam(params, lr=lr, betas=tuple(algo_cfg.betas) if "betas" in algo_cfg else (0.9, 0.999),
                           weight_decay=float(algo_cfg.get("weight_decay", 0.0)))
    final_ratio = float(algo_cfg.get("lr_final", 0.0)) / lr
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, make_lr_lambda(algo_cfg.lr_schedule, int(algo_cfg.lr_decay_iterations), final_ratio))
    return opt, sched


class BPTT:
    """One iteration: roll out every environment over the training window with the chosen gradient
    mode, take ``loss = -mean return`` and one Adam step (cosine-decayed learning rate, optional
    gradient-norm clipping).

    Each environment's return counts its rewards until its episode ends inside the window (the
    crash cost covers the rest of a crashed episode); when the window is the whole training
    episode every iteration starts from fresh initial states.

    The trainer holds the episodes' state and its own random generator and drives the task's pure
    interface (``task.initial_state``, ``task.transition``); the task object is not changed. The
    generator starts as a copy of the task's, so the draws are those of the task's own stream.
    """

    name = "bptt"

    def __init__(self, cfg: DictConfig, task: HoverTask, policy: MLPPolicy):
        self.cfg = cfg
        self.task = task
        self.policy = policy
        a = cfg.algo
        if a.grad not in DIFFERENTIABLE_MODES:
            raise ConfigError("algo.grad", f"BPTT needs simulator gradients: one of {DIFFERENTIABLE_MODES}, got {a.grad!r}")
        self.grad_mode = a.grad          # passed to every step: the task itself is left as built
        # optional switch to full-model gradients from this iteration on (null: never)
        self.full_from = a.get("grad_full_from")
        if self.full_from is not None and (not isinstance(self.full_from, int) or self.full_from < 0):
            raise ConfigError("algo.grad_full_from", f"must be a non-negative iteration or null, got {self.full_from!r}")
        self.window = int(a.window) if a.get("window") is not None else task.episode_steps
        if not 1 <= self.window:
            raise ConfigError("algo.window", f"must be a positive number of steps, got {self.window}")
        # step: one compiled call per policy step | block: the window as one compiled loop (Stepper.window)
        # | auto: block where that runs faster, else step (resolved_loop)
        loop = a.get("loop", "auto")
        if loop not in LOOPS:
            raise ConfigError("algo.loop", f"must be one of {LOOPS}, got {loop!r}")
        # with loop=step, compiled: policy steps per compiled call (1: one call per step)
        self.chunk = a.get("chunk", 1)
        if isinstance(self.chunk, bool) or not isinstance(self.chunk, int) or self.chunk < 1:
            raise ConfigError("algo.chunk", f"must be a whole number of steps of at least 1, got {self.chunk!r}")
        if self.chunk > 1 and loop == "block":
            raise ConfigError("algo.chunk", f"{self.chunk} steps per call needs algo.loop=step (block runs the whole window)")
        if self.window % self.chunk:
            # a shorter last chunk would be compiled once more
            raise ConfigError("algo.chunk", f"must divide the window of {self.window} steps, got {self.chunk}")
        # the gradient modes this run trains with (full too from grad_full_from on)
        self.modes = [self.grad_mode] + (["full"] if self.full_from is not None and self.grad_mode != "full" else [])
        refusal = next((why for g in self.modes if (why := one_call_refusal(task, g, policy)) is not None), None)
        self.loop = resolved_loop(loop, bool(cfg.compile), task.device, task.num_envs, self.chunk,
                                  refused=refusal is not None)
        if self.loop == "block" and cfg.compile and refusal is not None:
            raise ConfigError("algo.loop", f"block: {refusal}: use one call per step (algo.loop=step)")
        if self.chunk > 1 and cfg.compile and (why := chunk_refusal(task)) is not None:
            raise ConfigError("algo.chunk", f"{self.chunk}: {why}: use one call per step (algo.chunk=1)")
        self.grad_clip = None if a.get("grad_clip") is None else float(a.grad_clip)
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError("algo.grad_clip", f"must be positive or null, got {self.grad_clip}")
        self.optimizer, self.scheduler = make_optimizer(policy.parameters(), a)
        # auxiliary training cost near the world box's faces: the crash cost itself carries no
        # gradient, so without it BPTT never learns to brake before the ground (throws)
        b = a.get("boundary") or {}
        self.boundary_weight = float(b.get("weight", 0.0))
        self.boundary_margin = float(b.get("margin", 0.0))
        if self.boundary_weight < 0 or (self.boundary_weight > 0 and not self.boundary_margin > 0):
            raise ConfigError("algo.boundary", f"weight must be >= 0 and margin > 0, got {dict(b)}")
        # this loop's own: the compiled step (``compile``) and the episodes' generator (``seed``)
        self.stepper = Stepper(task, compile=bool(cfg.compile))
        self.generator = episode_generator(task, int(cfg.seed))
        self.state: TaskState | None = None       # the episodes in flight (None: start fresh ones)
        self._grad_flags: dict[str, tuple[bool, ...]] = {}   # per gradient mode, see _like_later_steps

    # ------------------------------------------------------------------
    def act(self, obs: Tensor) -> Tensor:
        return self.policy(obs)

    def boundary_cost(self, p: Tensor) -> Tensor:
        """``dt * weight * sum_faces relu(1 - d / margin)^2`` of the distances ``d`` to the box faces."""
        task = self.task
        d = torch.cat((p - task.box_low, task.box_high - p), dim=-1)
        return task.dt * self.boundary_weight * (torch.relu(1.0 - d / self.boundary_margin) ** 2).sum(-1)

    @property
    def _continues_episodes(self) -> bool:
        """The next window continues the episodes in flight (a window shorter than an episode, after
        the first one) instead of starting fresh ones."""
        return self.window < self.task.episode_steps and self.state is not None

    def rollout(self, steps: int | None = None, grad: str | None = None) -> Tensor:
        """Differentiable returns ``[N]`` of one window (the auxiliary boundary cost included) with
        gradient mode ``grad`` (``algo.grad`` when ``None``)."""
        policy = self.policy
        grad = self.grad_mode if grad is None else grad
        if self._continues_episodes:
            state = detach_state(self.state)
        else:
            state = self.stepper.reset(self.generator)
        if self.stepper.compiled:
            state = self._like_later_steps(state, grad)
        # the window's steps with automatic resets from our generator, each return summed until its
        # episode ends: one compiled call per step (or per algo.chunk steps), or all of them as one (algo.loop=block)
        cost = self.boundary_cost if self.boundary_weight > 0 else None
        self.state, ret = self.stepper.window(state, self.window if steps is None else steps, self.generator, policy,
                                              grad, cost, one_call=self.loop == "block", chunk=self.chunk)
        return ret

    def _like_later_steps(self, state: TaskState, grad: str) -> TaskState:
        """The window's start with ``requires_grad`` where a step's output has it, so that all its
        steps run one compiled variant (:func:`~quadtorch.tasks.runner.with_requires_grad`); the flags
        come from one eager step of one environment."""
        if grad not in self._grad_flags:
            self._grad_flags[grad] = later_step_flags(self.task, state, self.policy, grad)
        return with_requires_grad(state, self._grad_flags[grad])

    def warmup(self) -> None:
        """Run the compiled step forward and backward once per gradient mode (no parameter update)."""
        rng = self.generator.get_state()
        # a block window is compiled for its length: warm up with the whole window (else two calls)
        steps = self.window if self.loop == "block" else 2 * self.chunk
        for mode in self.modes:
            ret = self.rollout(steps=steps, grad=mode)
            (-ret.mean()).backward()
            self.optimizer.zero_grad(set_to_none=True)
            self.state = None
        self.generator.set_state(rng)

    def grad_for(self, iteration: int) -> str:
        """Gradient mode of an iteration (``algo.grad``, or ``full`` from ``algo.grad_full_from`` on)."""
        if self.full_from is not None and iteration >= self.full_from:
            return "full"
        return self.grad_mode

    def train_iteration(self, iteration: int) -> dict[str, float]:
        ret = self.rollout(grad=self.grad_for(iteration))
        loss = -ret.mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for p in self.policy.parameters() if p.grad is not None]
        max_norm = self.grad_clip if self.grad_clip is not None else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
        if not torch.isfinite(grad_norm):
            raise FloatingPointError(f"BPTT iteration {iteration}: non-finite gradient norm {float(grad_norm)}")
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        return {
            "train_return": float(ret.detach().mean()),
            "loss": float(loss.detach()),
            "grad_norm": float(grad_norm),
            "lr": lr,
            "env_steps": self.task.num_envs * self.window,
        }

    # ------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        state = {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "task_rng": self.generator.get_state()}
        if self._continues_episodes:            # the next window goes on with these episodes
            state["task_state"] = copy_state(self.state)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["task_rng"])
        self.state = self.task.conform_state(state["task_state"]) if "task_state" in state else None

