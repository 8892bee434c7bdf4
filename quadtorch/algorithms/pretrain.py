"""State-representation pretraining (paper, "Pretraining on State Representation Learning").

1. The untrained policy flies ``envs`` environments for ``steps`` steps from the ``throw``
   distribution with automatic resets, collecting (observation, state) pairs.
2. A network with the policy's hidden layers and a 15-value head regresses
   ``[p scaled to the box, vec(R), v / v_bound]`` from the observation (mean squared error).
3. Its hidden layers are copied into the policy, which gets a fresh output layer.
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from typing import Callable

import torch
from omegaconf import DictConfig
from torch import Tensor, nn

from quadtorch.algorithms.supervised import fit_epochs
from quadtorch.errors import ConfigError
from quadtorch.policies import MLPPolicy
from quadtorch.tasks import HoverTask
from quadtorch.tasks.runner import Stepper, episode_generator


@dataclass
class PretrainResult:
    losses: list[float] = field(default_factory=list)     # mean training loss per epoch
    initial_loss: float = float("nan")                     # loss of the untrained regressor on the data
    final_loss: float = float("nan")
    dataset_size: int = 0
    collect_time_s: float = 0.0
    train_time_s: float = 0.0


@torch.no_grad()
def collect_dataset(task: HoverTask, policy: nn.Module, steps: int, init: str, episodes: torch.Generator,
                    compile: bool = False) -> tuple[Tensor, Tensor]:
    """``(observations [envs * steps, obs_dim], targets [envs * steps, 15])`` from the given policy,
    on the task's pure interface (episodes from the ``init`` distribution, drawn from ``episodes``;
    the step through ``torch.compile`` when ``compile``)."""
    rng = episodes
    step = Stepper(task, compile=compile)
    state = step.reset(rng, init=init)
    obs = task.observe(state)
    xs, ys = [], []
    for _ in range(steps):
        xs.append(obs)
        ys.append(task.state_targets(state))
        state, out = step.step(state, policy(obs), rng, auto_reset=True, init=init)
        obs = out.obs
    return torch.cat(xs), torch.cat(ys)


def pretrain_policy(policy: MLPPolicy, task: HoverTask, cfg: DictConfig, generator: torch.Generator | None = None,
                    episodes: torch.Generator | None = None, compile: bool = False,
                    log: Callable[[str, float, int], None] | None = None, progress: bool = False) -> PretrainResult:
    """Pretrain ``policy``'s hidden layers in place; ``task`` must have ``cfg.envs`` environments.
    ``generator``: the fit's random numbers; ``episodes``: the data episodes' (default: seed 0)."""
    for key in ("steps", "init", "epochs", "batch_size", "lr"):
        if key not in cfg:
            raise ConfigError(f"pretrain.{key}", "missing")
    epochs, batch = int(cfg.epochs), int(cfg.batch_size)
    if epochs < 1 or batch < 1 or int(cfg.steps) < 1:
        raise ConfigError("pretrain", "steps, epochs and batch_size must be positive")
    res = PretrainResult()
    t0 = time.perf_counter()
    episodes = episode_generator(task, 0) if episodes is None else episodes
    X, Y = collect_dataset(task, policy, int(cfg.steps), cfg.init, episodes, compile)
    res.collect_time_s = time.perf_counter() - t0
    res.dataset_size = X.shape[0]

    regressor = nn.Sequential(copy.deepcopy(policy.trunk), nn.Linear(policy.hidden[-1], Y.shape[1]))
    regressor.to(device=X.device, dtype=X.dtype)
    opt = torch.optim.Adam(regressor.parameters(), lr=float(cfg.lr))
    g = generator if generator is not None else torch.Generator(device=X.device).manual_seed(0)
    with torch.no_grad():
        res.initial_loss = float(((regressor(X) - Y) ** 2).mean())
    t1 = time.perf_counter()
    losses = fit_epochs(lambda x, y: ((regressor(x) - y) ** 2).mean(), opt, X, Y, epochs, batch, g)
    if progress:
        from tqdm.auto import tqdm
        losses = tqdm(losses, total=epochs, desc="pretrain", leave=False)
    for epoch, epoch_loss in enumerate(losses):
        res.losses.append(epoch_loss)
        if log is not None:
            log("pretrain/loss", epoch_loss, epoch)
        if progress:
            losses.set_postfix(loss=f"{epoch_loss:.4f}")
    res.train_time_s = time.perf_counter() - t1
    with torch.no_grad():
        res.final_loss = float(((regressor(X) - Y) ** 2).mean())
        policy.trunk.load_state_dict(regressor[0].state_dict())
    policy.reset_output_layer()
    return res
