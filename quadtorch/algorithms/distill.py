"""Distillation of a state-based teacher into a feature-based student (DAgger, Ross et al. 2011).

A probe of the feature observation rather than a trainer of the paper: if a student that sees
only the features and the last actions can imitate a good state-based policy, the features carry
the information the controller needs, and what limits feature-based BPTT is the optimisation.

Round 0 flies the teacher and records (feature observation, teacher action) pairs; every later
round flies the current student, labels the states it visits with the teacher's actions and adds
them to the dataset. After each round the student is fitted to the whole dataset (mean squared
error of the actions scaled to [-1, 1] by the action bounds).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor, nn

from quadtorch.algorithms.supervised import fit_epochs
from quadtorch.errors import ConfigError
from quadtorch.tasks import HoverTask


@dataclass
class DaggerRound:
    round: int
    dataset_size: int
    fit_loss: float             # mean loss of the last epoch
    seconds: float
    metrics: dict = field(default_factory=dict)


@torch.no_grad()
def collect_labelled(task: HoverTask, actor: Callable[[Tensor], Tensor], teacher: Callable[[Tensor], Tensor],
                     actor_is_teacher: bool) -> tuple[Tensor, Tensor]:
    """One episode of every environment flown by the teacher or by ``actor`` (the student, on the
    task's observation); returns the observations and the teacher's actions at the visited states."""
    task.reset()
    obs = task.observe(task.state)
    xs, ys = [], []
    for _ in range(task.episode_steps):
        u_teacher = teacher(task.raw_state_observation(task.state))
        xs.append(obs)
        ys.append(u_teacher)
        out = task.step(u_teacher if actor_is_teacher else actor(obs), auto_reset=True)
        obs = out.obs
    return torch.cat(xs), torch.cat(ys)


def dagger(task: HoverTask, student: nn.Module, teacher: Callable[[Tensor], Tensor], rounds: int, epochs: int,
           batch_size: int, lr: float, generator: torch.Generator | None = None,
           evaluate: Callable[[nn.Module], dict] | None = None,
           log: Callable[[str, float, int], None] | None = None) -> list[DaggerRound]:
    """Fit ``student`` (in place) to ``teacher`` by DAgger on ``task``; ``evaluate`` is called after
    every round and its metrics are kept in the round's record."""
    if rounds < 1 or epochs < 1 or batch_size < 1:
        raise ConfigError("distill", f"rounds, epochs and batch_size must be positive, got {rounds}, {epochs}, {batch_size}")
    if not lr > 0:
        raise ConfigError("distill.lr", f"must be positive, got {lr}")
    g = generator if generator is not None else torch.Generator(device=task.device).manual_seed(0)
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    X = Y = None
    history: list[DaggerRound] = []
    for r in range(rounds):
        t0 = time.perf_counter()
        student.eval()
        Xn, Yn = collect_labelled(task, student, teacher, actor_is_teacher=(r == 0))
        X = Xn if X is None else torch.cat((X, Xn))
        Y = task.scale_actions(Yn) if Y is None else torch.cat((Y, task.scale_actions(Yn)))
        student.train()
        *_, last = fit_epochs(lambda x, y: ((task.scale_actions(student(x)) - y) ** 2).mean(), opt, X, Y,
                              epochs, batch_size, g)
        student.eval()
        rec = DaggerRound(r, X.shape[0], last, time.perf_counter() - t0)
        if evaluate is not None:
            rec.metrics = dict(evaluate(student))
        if log is not None:
            log("distill/fit_loss", rec.fit_loss, r)
            for k, v in rec.metrics.items():
                log(f"distill/{k}", float(v), r)
        history.append(rec)
    return history
