"""Proximal policy optimisation with torchrl components on the (non-differentiable) hover task.

Built from torchrl parts: the task wrapped as :class:`~quadtorch.envs.QuadrotorHoverEnv` (plus a
``RewardSum`` transform for episode returns), a :class:`~torchrl.modules.ProbabilisticActor` with a
Gaussian (``IndependentNormal``) policy, a :class:`~torchrl.modules.ValueOperator` critic,
:class:`~torchrl.objectives.value.GAE`, :class:`~torchrl.objectives.ClipPPOLoss`, the single-process
collector (``SyncDataCollector``, called ``Collector`` since torchrl 0.15) with the env's
``step_and_maybe_reset`` auto-reset path, and a ``ReplayBuffer`` (``LazyTensorStorage`` +
``SamplerWithoutReplacement``) for the minibatches.

Action distribution (SPEC "Training settings", PPO): a Gaussian in the normalised action space
``[-1, 1]^4`` mapped affinely to the action bounds, with a state-independent learned standard
deviation ``std = min_std + exp(log_std_excess)`` (starts at ``init_std``, never below
``min_std``, gradients flow everywhere). The affine map of a Gaussian is a Gaussian, so the
distribution is written directly in physical units (``loc = center + half * mu``,
``scale = half * std`` with ``center``/``half`` the midpoint/half-width of the bounds); samples are
stored unclipped (their log-probabilities stay exact) and the task clips them to the bounds, as
"a Gaussian in [-1, 1] clipped and mapped to the bounds" would. The log-probability and entropy
differ from the normalised-space ones by the constant log-Jacobian only, which changes neither
the PPO ratio nor any gradient. The deterministic action is the mean, clipped to the bounds.
"""
from __future__ import annotations

import inspect
import math
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

try:                                      # torchrl < 0.15
    from torchrl.collectors import SyncDataCollector
except ImportError:                       # torchrl 0.15 renamed the single-process collector
    from torchrl.collectors import Collector as SyncDataCollector

from quadtorch.algorithms.bptt import make_optimizer
from quadtorch.envs import QuadrotorHoverEnv
from quadtorch.errors import ConfigError
from quadtorch.policies import mlp
from quadtorch.tasks import HoverTask


class ActionMean(nn.Module):
    """Mean of the action distribution in physical units: ``center + half * net(obs)``.

    ``net`` works in the normalised action space ``[-1, 1]``; its output layer starts small
    (``out_init_scale``) with its bias at the normalised hover action.
    """

    def __init__(self, net: nn.Sequential, action_low: Tensor, action_high: Tensor):
        super().__init__()
        self.net = net
        self.register_buffer("center", (0.5 * (action_high + action_low)).detach().clone())
        self.register_buffer("half_range", (0.5 * (action_high - action_low)).detach().clone())

    def forward(self, obs: Tensor) -> Tensor:
        return self.center + self.half_range * self.net(obs)


class DeterministicPolicy(nn.Module):
    """Scaled observation ``[N, obs_dim]`` to the deterministic physical action ``[N, 4]``
    (the distribution's mean, clipped to the action bounds). Plain module, TorchScript-scriptable."""

    def __init__(self, mean: ActionMean, action_low: Tensor, action_high: Tensor):
        super().__init__()
        self.mean = mean
        self.register_buffer("action_low", action_low.detach().clone())
        self.register_buffer("action_high", action_high.detach().clone())

    def forward(self, obs: Tensor) -> Tensor:
        return torch.maximum(torch.minimum(self.mean(obs), self.action_high), self.action_low)


class GaussianHead(nn.Module):
    """``obs -> (loc, scale)`` of the Gaussian policy in physical units, with a state-independent
    learned standard deviation (in normalised units) ``std = min_std + exp(log_std_excess)``."""

    def __init__(self, mean: ActionMean, init_std: float, min_std: float):
        super().__init__()
        self.mean = mean
        self.min_std = float(min_std)
        d = mean.half_range.shape[-1]
        self.log_std_excess = nn.Parameter(torch.full((d,), math.log(init_std - min_std),
                                                      dtype=mean.half_range.dtype, device=mean.half_range.device))

    def std(self) -> Tensor:
        """Standard deviation in the normalised action space ``[-1, 1]``, ``[4]``."""
        return self.min_std + self.log_std_excess.exp()

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        loc = self.mean(obs)
        scale = (self.mean.half_range * self.std()).expand_as(loc)
        return loc, scale


def _positive_int(a: DictConfig, key: str) -> int:
    v = a.get(key)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ConfigError(f"algo.{key}", f"must be a positive integer, got {v!r}")
    return int(v)


def _fraction(a: DictConfig, key: str, lo: float = 0.0, hi: float = 1.0, lo_open: bool = False) -> float:
    v = float(a.get(key))
    if not (lo < v <= hi if lo_open else lo <= v <= hi):
        raise ConfigError(f"algo.{key}", f"must lie in {'(' if lo_open else '['}{lo}, {hi}], got {v}")
    return v


class PPO:
    """Clipped PPO (torchrl) on the hover task.

    One iteration: the collector runs every environment for ``algo.frames_per_env`` steps
    (``frames_per_batch = num_envs * frames_per_env``; episodes continue across iterations, done
    environments are reset by ``step_and_maybe_reset``), GAE (``gamma``, ``gae_lambda``) computes
    advantages and value targets once on the whole batch (bootstrapping from the value of the true
    last observation on truncation, not on a crash), then ``algo.epochs`` passes of
    ``algo.minibatches`` minibatches (``SamplerWithoutReplacement``, batch size
    ``frames // minibatches``) take one Adam step each on ``ClipPPOLoss`` (objective + value
    coefficient x squared-error value loss - entropy coefficient x entropy), with gradient-norm
    clipping; the learning-rate schedule steps once per iteration.

    Metrics of :meth:`train_iteration`: ``train_return`` is the mean return (sum of per-step
    rewards ``dt r_t``, crash cost included) of the episodes that ended during this iteration's
    collection (including episodes that began in an earlier iteration); when none ended it is
    the mean per-step reward of the batch times the episode length (``task.episode_steps``), an
    estimate of the return of a full episode. ``loss``, ``grad_norm`` (before clipping) and the
    loss terms are means over the iteration's minibatch steps.

    Networks: the ``policy`` given by ``Run`` (an ``MLPPolicy``) is not used; the actor mean
    (``policy.hidden``, ``policy.activation``, output layer scaled by ``policy.out_init_scale``
    with its bias at the normalised hover action) and the separate critic (``algo.critic_hidden``)
    are built here. :attr:`policy` is the deterministic controller (what :meth:`act` and the
    export use).

    Resume: :meth:`state_dict` holds the actor, critic, optimizer, learning-rate schedule and the
    task's random generator; :meth:`load_state_dict` restores them and restarts every episode
    (fresh initial states drawn from the restored generator), so a resumed run is reproducible
    but does not continue the episodes that were in progress at the checkpoint.
    """

    name = "ppo"

    def __init__(self, cfg: DictConfig, task: HoverTask, policy: nn.Module | None = None):
        self.cfg = cfg
        self.task = task
        a = cfg.algo
        if a.grad != "none":
            raise ConfigError("algo.grad", f"PPO uses no simulator gradients: must be 'none', got {a.grad!r}")
        if task.grad != "none":
            raise ConfigError("grad", f"PPO needs a task built with grad='none' (no simulator graph), "
                                      f"got {task.grad!r}")
        self.frames_per_env = _positive_int(a, "frames_per_env")
        self.epochs = _positive_int(a, "epochs")
        self.minibatches = _positive_int(a, "minibatches")
        self.frames_per_batch = task.num_envs * self.frames_per_env
        self.minibatch_size = self.frames_per_batch // self.minibatches
        if self.minibatch_size < 1:
            raise ConfigError("algo.minibatches", f"{self.minibatches} minibatches exceed the {self.frames_per_batch} "
                                                  "frames of an iteration")
        gamma = _fraction(a, "gamma")
        lmbda = _fraction(a, "gae_lambda")
        clip_eps = _fraction(a, "clip_epsilon", 0.0, 1.0, lo_open=True)
        value_coef = float(a.value_coef)
        entropy_coef = float(a.entropy_coef)
        if not value_coef > 0:
            raise ConfigError("algo.value_coef", f"must be positive, got {value_coef}")
        if not entropy_coef >= 0:
            raise ConfigError("algo.entropy_coef", f"must be non-negative, got {entropy_coef}")
        init_std, min_std = float(a.init_std), float(a.min_std)
        if not min_std > 0:
            raise ConfigError("algo.min_std", f"must be positive, got {min_std}")
        if not init_std > min_std:
            raise ConfigError("algo.init_std", f"must exceed algo.min_std ({min_std}), got {init_std}")
        self.grad_clip = None if a.get("grad_clip") is None else float(a.grad_clip)
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError("algo.grad_clip", f"must be positive or null, got {self.grad_clip}")
        actor_hidden = [int(h) for h in cfg.policy.hidden]
        critic_hidden = [int(h) for h in a.get("critic_hidden", actor_hidden)]
        if not critic_hidden or any(h < 1 for h in critic_hidden):
            raise ConfigError("algo.critic_hidden", f"must be a list of positive layer widths, got {critic_hidden}")
        activation = str(cfg.policy.activation)
        out_init_scale = float(cfg.policy.get("out_init_scale", 0.01))

        # ---------------------------------------------------------------- env
        base = QuadrotorHoverEnv(task=task, seed=int(cfg.seed), compile=bool(cfg.compile))
        self.batch = base.batch                 # the episodes in flight and their generator
        self.env = TransformedEnv(base, RewardSum())
        dev = dict(device=task.device, dtype=task.dtype)
        low, high = task.action_low, task.action_high

        # ---------------------------------------------------------------- networks
        net = mlp(task.obs_dim, actor_hidden, 4, activation).to(**dev)
        head = net[-1]
        with torch.no_grad():
            head.weight.mul_(out_init_scale)
            head.bias.copy_(task.scale_actions(task.u_hover))
        mean = ActionMean(net, low, high)
        self.gaussian = GaussianHead(mean, init_std, min_std)
        self.policy = DeterministicPolicy(mean, low, high)
        self.actor = ProbabilisticActor(
            TensorDictModule(self.gaussian, in_keys=["observation"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"], out_keys=["action"], spec=self.env.full_action_spec_unbatched,
            distribution_class=IndependentNormal, distribution_kwargs={"tanh_loc": False},
            return_log_prob=True, default_interaction_type=ExplorationType.RANDOM,
        )
        self.critic = ValueOperator(mlp(task.obs_dim, critic_hidden, 1, activation).to(**dev),
                                    in_keys=["observation"])

        # ---------------------------------------------------------------- loss, advantage, optimiser
        self.advantage = GAE(gamma=gamma, lmbda=lmbda, value_network=self.critic, average_gae=False)
        self.loss_module = ClipPPOLoss(
            self.actor, self.critic, clip_epsilon=clip_eps, entropy_bonus=entropy_coef > 0,
            entropy_coeff=entropy_coef, critic_coeff=value_coef, loss_critic_type="l2",
            normalize_advantage=bool(a.get("normalize_advantage", True)),
        )
        params = list(self.gaussian.parameters()) + list(self.critic.parameters())
        self.optimizer, self.scheduler = make_optimizer(params, a)

        # ---------------------------------------------------------------- data
        extra = {}
        if "auto_register_policy_transforms" in inspect.signature(SyncDataCollector.__init__).parameters:
            extra["auto_register_policy_transforms"] = False    # a feed-forward policy needs no InitTracker
        self.collector = SyncDataCollector(
            self.env, self.actor, frames_per_batch=self.frames_per_batch, total_frames=-1,
            exploration_type=ExplorationType.RANDOM, device=task.device, **extra,
        )
        self._batches = None
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(self.frames_per_batch, device=task.device),
            sampler=SamplerWithoutReplacement(drop_last=True), batch_size=self.minibatch_size,
        )

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        """Deterministic physical action ``[N, 4]`` (mean of the Gaussian, clipped to the bounds)."""
        return self.policy(obs)

    def warmup(self) -> None:
        """With ``compile=True``: trigger the compilation of the env's step on a hover command, then
        restore the episodes and the generator (the result is unchanged)."""
        batch = self.batch
        if not batch.compiled:
            return
        state, gen = batch.state, batch.generator.get_state()
        with torch.no_grad():
            batch.step(self.task.u_hover.expand(self.task.num_envs, 4).clone(), auto_reset=False)
        batch.state = state
        batch.generator.set_state(gen)

    # ------------------------------------------------------------------ training
    def _collect(self) -> TensorDictBase:
        if self._batches is None:
            self._batches = iter(self.collector)
        return next(self._batches)

    def _episode_return(self, batch: TensorDictBase) -> tuple[float, int]:
        done = batch.get(("next", "done")).squeeze(-1)
        n = int(done.sum())
        if n:
            return float(batch.get(("next", "episode_reward")).squeeze(-1)[done].mean()), n
        reward = batch.get(("next", "reward"))
        return float(reward.mean()) * self.task.episode_steps, 0

    def train_iteration(self, iteration: int) -> dict[str, float]:
        batch = self._collect()
        frames = batch.numel()
        train_return, episodes = self._episode_return(batch)
        with torch.no_grad():
            self.advantage(batch)
        self.buffer.empty()
        self.buffer.extend(batch.reshape(-1))

        lr = self.optimizer.param_groups[0]["lr"]
        max_norm = self.grad_clip if self.grad_clip is not None else float("inf")
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        sums: dict[str, float] = {}
        steps = 0
        for _ in range(self.epochs):
            for _ in range(self.minibatches):
                mb = self.buffer.sample()
                out = self.loss_module(mb)
                loss = out["loss_objective"] + out["loss_critic"]
                if "loss_entropy" in out.keys():
                    loss = loss + out["loss_entropy"]
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
                if not (torch.isfinite(loss) and torch.isfinite(grad_norm)):
                    raise FloatingPointError(f"PPO iteration {iteration}: non-finite loss {float(loss)} or "
                                             f"gradient norm {float(grad_norm)}")
                self.optimizer.step()
                vals = {"loss": loss, "grad_norm": grad_norm}
                for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction",
                          "explained_variance"):
                    if k in out.keys():
                        vals[k] = out[k]
                for k, v in vals.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                steps += 1
        self.scheduler.step()
        metrics = {k: v / steps for k, v in sums.items()}
        metrics.update(train_return=train_return, episodes=float(episodes), lr=lr, env_steps=frames,
                       std=float(self.gaussian.std().detach().mean()))
        return metrics

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        # the episodes in flight: the task's state and the collector's carrier (the last observation,
        # the running episode reward), so that a resumed run continues them exactly
        state = {"actor": self.gaussian.state_dict(), "critic": self.critic.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "task_rng": self.batch.generator.get_state()}
        carrier = self._carrier()
        if carrier is not None:
            state.update(task_state=self.batch.state_snapshot(), carrier=carrier.clone())
        return state

    def _carrier(self) -> TensorDictBase | None:
        """The collector's rollout state (torchrl names it ``_carrier``; ``_shuttle`` before 0.15)."""
        for name in ("_carrier", "_shuttle"):
            td = getattr(self.collector, name, None)
            if td is not None:
                return td
        return None

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore networks, optimiser, schedule, the task generator and the episodes in flight."""
        self.gaussian.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.batch.generator.set_state(state["task_rng"])
        carrier = self._carrier()
        if "carrier" in state and carrier is not None:
            self.batch.restore_state(state["task_state"])
            carrier.update(state["carrier"].to(carrier.device))
        else:                                   # a checkpoint of an earlier quadtorch: new episodes
            self.collector.reset()
