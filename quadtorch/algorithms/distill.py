"""Distillation of a state-based teacher into a feature-based student (DAgger, Ross et al. 2011).

The teacher sees the privileged state (position, attitude, velocity, last actions), the student
only what the deployed policy sees (the feature history and the last actions). Round 0 flies the
teacher and records (student observation, teacher action) pairs; in every later round each
environment is flown by the teacher with probability ``beta ** round`` and by the current student
otherwise, the teacher labels every visited state, and the pairs join the dataset. After each
round the student is fitted to the aggregated pairs (mean squared error of the actions scaled to
[-1, 1] by the action bounds).

Used twice: as the first stage of the feature trainer (``teacher`` and ``distill`` in
``conf/algo_obs/bptt_features.yaml``, see :mod:`quadtorch.training`), and as a probe of the
feature observation (:mod:`quadtorch.bench.feature_probe`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable

import torch
from torch import Tensor, nn

from quadtorch.algorithms.supervised import fit_epochs
from quadtorch.errors import ConfigError
from quadtorch.tasks import HoverTask, TaskState
from quadtorch.tasks.runner import Stepper, episode_generator


@dataclass
class DaggerRound:
    round: int
    dataset_size: int
    fit_loss: float             # mean loss of the last epoch
    seconds: float
    env_steps: int = 0          # simulator steps of this round
    metrics: dict = field(default_factory=dict)


def load_teacher(path: str | Path, task: HoverTask, key: str = "teacher.policy") -> Callable[[Tensor], Tensor]:
    """An exported state policy (``policy.pt``) as a function of ``task``'s raw state observation
    (float32 inside, the task's dtype out); a missing file or another observation size is refused
    naming ``key``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(key, f"no exported policy at {str(path)!r} (train one with `python train.py`)")
    teacher = torch.jit.load(str(path), map_location=str(task.device))
    probe = task.reset(torch.Generator(device=task.device).manual_seed(0), n=1)
    n, state_dim = int(teacher.obs_scale.numel()), task.raw_state_observation(probe).shape[1]
    if n != state_dim:
        raise ConfigError(key, f"{str(path)!r} takes {n} observation values; a state policy takes {state_dim}")
    return lambda raw: teacher(raw.to(torch.float32)).to(task.dtype)


def state_labels(state: TaskState, goal: Tensor) -> Tensor:
    """The privileged state ``[p - goal (m), vec(R), v (m/s)]`` (15 values) of the auxiliary head."""
    q = state.quad
    return torch.cat((q.p - goal, q.R.reshape(q.p.shape[0], 9), q.v), dim=-1)


@torch.no_grad()
def collect_labelled(task: HoverTask, actor: Callable[[Tensor], Tensor], teacher: Callable[[Tensor], Tensor],
                     actor_is_teacher: bool | float, episodes: torch.Generator,
                     generator: torch.Generator | None = None, with_state: bool = False,
                     stepper: Stepper | None = None, inputs: Callable[[Tensor], Tensor] | None = None
                     ) -> tuple[Tensor, ...]:
    """One episode of every environment flown by the teacher or by ``actor`` (the student, on the
    task's observation); returns the observations and the teacher's actions at the visited states
    (and, ``with_state``, the :func:`state_labels` there). Runs on the task's pure interface
    (``reset`` / ``step``, through ``stepper`` when given: a compiled one).

    ``inputs``: a fixed layer in front of the actor (the student's geometric layer): the returned
    observations are ``inputs(obs)`` and ``actor`` acts on them, so the layer runs once per step.

    ``actor_is_teacher`` is a bool, or the probability that an environment is flown by the teacher
    for the whole episode (drawn per environment from ``generator``). ``episodes``: the generator of
    the initial states, auto-resets and noise."""
    rng = episodes
    step = Stepper(task) if stepper is None else stepper
    state = step.reset(rng)
    n = task.num_envs
    if isinstance(actor_is_teacher, bool):
        by_teacher = torch.full((n, 1), actor_is_teacher, device=task.device)
    else:
        u = torch.rand(n, 1, generator=generator, device=task.device, dtype=task.dtype)
        by_teacher = u < float(actor_is_teacher)
    obs = task.observe(state)
    xs, ys, ss = [], [], []
    for _ in range(task.episode_steps):
        u_teacher = teacher(task.raw_state_observation(state))
        x = obs if inputs is None else inputs(obs)
        xs.append(x)
        ys.append(u_teacher)
        if with_state:
            ss.append(state_labels(state, task.goal))
        u = torch.where(by_teacher, u_teacher, actor(x))
        state, out = step.step(state, u, rng, auto_reset=True)
        obs = out.obs
    if with_state:
        return torch.cat(xs), torch.cat(ys), torch.cat(ss)
    return torch.cat(xs), torch.cat(ys)


def dagger(task: HoverTask, student: nn.Module, teacher: Callable[[Tensor], Tensor], rounds: int, epochs: int,
           batch_size: int, lr: float, generator: torch.Generator | None = None,
           episodes: torch.Generator | None = None, compile: bool = False,
           evaluate: Callable[[nn.Module], dict] | None = None,
           log: Callable[[str, float, int], None] | None = None, beta: float = 0.0,
           max_fit_pairs: int | None = None, lr_final: float | None = None, state_weight: float = 0.0,
           on_round: Callable[[DaggerRound], None] | None = None) -> list[DaggerRound]:
    """Fit ``student`` (in place) to ``teacher`` by DAgger on ``task``.

    Args:
        beta: round ``r >= 1`` lets the teacher fly each environment with probability
            ``beta ** r`` (0: the student flies every environment after round 0, plain DAgger).
        max_fit_pairs: each fitting epoch passes over a random sample of at most this many pairs
            of the aggregated dataset (``None``: all of it), which bounds a round's cost when the
            dataset grows.
        lr_final: the learning rate decays with a cosine from ``lr`` to this over the rounds
            (``None``: constant).
        state_weight: weight of an auxiliary loss, the mean squared error of a linear head on the
            student's last hidden layer regressing the privileged state (:func:`state_labels`);
            the head is discarded afterwards (0: none). Needs an :class:`MLPPolicy` student.
        generator: the fit's random numbers (batches, the teacher's share of the episodes);
            ``episodes``: those of the episodes (default: seed 0, :func:`episode_generator`);
            ``compile``: the collection's step through ``torch.compile``.
        evaluate: called with the student after every round; its metrics are kept in the round's
            record. ``on_round`` is called with each finished record (curves, checkpoints).
    """
    if rounds < 1 or epochs < 1 or batch_size < 1:
        raise ConfigError("distill", f"rounds, epochs and batch_size must be positive, got {rounds}, {epochs}, {batch_size}")
    if not lr > 0:
        raise ConfigError("distill.lr", f"must be positive, got {lr}")
    if not 0.0 <= beta <= 1.0:
        raise ConfigError("distill.beta", f"must lie in [0, 1], got {beta}")
    if max_fit_pairs is not None and max_fit_pairs < 1:
        raise ConfigError("distill.max_fit_pairs", f"must be positive or null, got {max_fit_pairs}")
    g = generator if generator is not None else torch.Generator(device=task.device).manual_seed(0)
    episodes = episode_generator(task, 0) if episodes is None else episodes
    stepper = Stepper(task, compile=compile)
    # A fixed input layer (no parameters: the features' geometric pose layer) is applied once as
    # the pairs are collected; the fit then passes them through the learned layers only.
    inputs = getattr(student, "inputs", None)
    model = getattr(student, "body", student)
    params = list(student.parameters())
    aux = None
    if state_weight > 0:
        aux = nn.Linear(student.hidden[-1], 15).to(device=task.device, dtype=task.dtype)
        params += list(aux.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    X = Y = S = None
    history: list[DaggerRound] = []
    for r in range(rounds):
        t0 = time.perf_counter()
        if lr_final is not None and rounds > 1:
            for group in opt.param_groups:
                group["lr"] = lr_final + (lr - lr_final) * 0.5 * (1.0 + math.cos(math.pi * r / (rounds - 1)))
        student.eval()
        by_teacher = True if r == 0 else (beta ** r if beta > 0 else False)
        # with a fixed input layer the pairs hold its output (the fit passes them through the learned layers only)
        Xn, Yn, *Sn = collect_labelled(task, student if inputs is None else model, teacher, by_teacher, episodes,
                                       generator=g, with_state=aux is not None, stepper=stepper, inputs=inputs)
        Yn = task.scale_actions(Yn)
        if aux is not None:                    # targets: scaled actions, then the state labels
            Yn = torch.cat((Yn, Sn[0]), dim=-1)
        X = Xn if X is None else torch.cat((X, Xn))
        Y = Yn if Y is None else torch.cat((Y, Yn))
        student.train()
        last = float("nan")
        for _ in range(epochs):
            if max_fit_pairs is not None and X.shape[0] > max_fit_pairs:
                idx = torch.randperm(X.shape[0], generator=g, device=X.device)[:max_fit_pairs]
                *_, last = fit_epochs(partial(_loss, task, model, aux, state_weight), opt, X[idx], Y[idx], 1,
                                      batch_size, g)
            else:
                *_, last = fit_epochs(partial(_loss, task, model, aux, state_weight), opt, X, Y, 1, batch_size, g)
        student.eval()
        rec = DaggerRound(r, X.shape[0], last, time.perf_counter() - t0, env_steps=Xn.shape[0])
        if evaluate is not None:
            rec.metrics = dict(evaluate(student))
        if log is not None:
            log("distill/fit_loss", rec.fit_loss, r)
            for k, v in rec.metrics.items():
                log(f"distill/{k}", float(v), r)
        history.append(rec)
        if on_round is not None:
            on_round(rec)
    return history


def _loss(task: HoverTask, model: nn.Module, aux: nn.Module | None, state_weight: float, x: Tensor, y: Tensor
          ) -> Tensor:
    """Mean squared error of the scaled actions (+ ``state_weight`` x that of the auxiliary state head);
    ``model``: the student, or the learned layers of an MLP behind its fixed input layer."""
    if aux is None:
        return ((task.scale_actions(model(x)) - y) ** 2).mean()
    h = model[:-1](x)
    action = ((task.scale_actions(model[-1](h)) - y[:, :4]) ** 2).mean()
    return action + state_weight * ((aux(h) - y[:, 4:]) ** 2).mean()
