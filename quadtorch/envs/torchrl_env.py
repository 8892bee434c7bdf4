"""torchrl adapter: the hover task as a batched, differentiable ``EnvBase``."""
from __future__ import annotations

from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from quadtorch.config import compose_task, load_config, make_task, resolve_device, resolve_dtype
from quadtorch.errors import ConfigError
from quadtorch.tasks import HoverTask, TaskState
from quadtorch.tasks.runner import TaskEnv


class QuadrotorHoverEnv(EnvBase):
    """The hover task of quadtorch as a torchrl environment with batch size ``[num_envs]``.

    Keys: ``"observation"`` (``[N, 27]`` state or ``[N, 82]`` features), ``"action"``
    (``[c, wx, wy, wz]`` in physical units, bounded at the task limits), ``"reward"`` (``[N, 1]``,
    ``dt r_t``, its sum over an episode is the return), ``"terminated"`` (crash), ``"truncated"``
    (episode length), ``"done"`` and the physical state ``"p"``, ``"R"``, ``"v"``, ``"omega"``. ``name``
    picks the task by its registered name (``task.name``; the hover task by default).

    With ``grad="simple"``, ``"lagged"`` or ``"full"`` the reward and the next observation keep their autograd
    history: gradients flow from rewards through :meth:`step` back to the actions, so a BPTT loop
    can be written against this env. ``env.reset(td, set_state=True)`` with ``"p"``/``"R"`` (and
    optionally ``"v"``/``"omega"``) starts the environments from those states, torchrl's convention
    for an env that can set its state; without ``set_state`` a reset draws fresh initial states
    whatever ``td`` holds (a collector's auto-reset passes the state reached). A ``"_reset"`` mask
    resets only part of the batch.

    The env owns the episodes in flight, their generator (``seed``) and the compilation of the
    step (``compile``): a :class:`~quadtorch.tasks.runner.TaskEnv` (:attr:`batch`) over the pure task.
    """

    batch_locked = True
    _supports_set_state = True      # reset(td, set_state=True) starts from td's "p", "R" ("v", "omega")

    def __init__(self, num_envs: int = 1, obs: str = "state", grad: str = "simple", device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, seed: int = 0, randomize: bool = True,
                 task: HoverTask | None = None, quadrotor: str = "example", camera: str = "example",
                 task_overrides: dict[str, Any] | None = None, compile: bool = False, name: str = "hover"):
        if task is None:
            if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
                raise ConfigError("num_envs", f"must be a positive integer, got {num_envs!r}")
            if obs not in ("state", "features"):
                raise ConfigError("obs", f"must be 'state' or 'features', got {obs!r}")
            task = compose_task(name, obs, quadrotor, camera, num_envs=num_envs, task_overrides=task_overrides,
                                grad=grad, device=resolve_device(device), dtype=resolve_dtype(dtype),
                                randomize=randomize)
        self.task = task
        self.batch = TaskEnv(task, seed=seed, compile=compile)
        super().__init__(device=task.device, batch_size=torch.Size([task.num_envs]))
        self._make_specs()

    @classmethod
    def from_config(cls, cfg: DictConfig | None = None, overrides: list[str] | None = None, num_envs: int | None = None,
                    grad: str | None = None, **kwargs) -> "QuadrotorHoverEnv":
        """Build from a composed Hydra config (``conf/config.yaml``) or from overrides of it."""
        if cfg is None:
            cfg = load_config(overrides or [])
        return cls(task=make_task(cfg, num_envs=num_envs, grad=grad, **kwargs), seed=int(cfg.seed),
                   compile=bool(cfg.compile))

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        t = self.task
        N = t.num_envs
        dt = dict(dtype=t.dtype, device=t.device)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(N, t.obs_dim), **dt),
            p=Unbounded(shape=(N, 3), **dt),
            R=Unbounded(shape=(N, 3, 3), **dt),
            v=Unbounded(shape=(N, 3), **dt),
            omega=Unbounded(shape=(N, 3), **dt),
            shape=(N,),
            device=t.device,
        )
        self.action_spec = Bounded(low=t.action_low.expand(N, 4), high=t.action_high.expand(N, 4), shape=(N, 4), **dt)
        self.reward_spec = Unbounded(shape=(N, 1), **dt)
        self.done_spec = Composite(
            done=Categorical(2, shape=(N, 1), dtype=torch.bool, device=t.device),
            terminated=Categorical(2, shape=(N, 1), dtype=torch.bool, device=t.device),
            truncated=Categorical(2, shape=(N, 1), dtype=torch.bool, device=t.device),
            shape=(N,),
            device=t.device,
        )

    # ------------------------------------------------------------------ torchrl API
    def _observation_td(self, obs: torch.Tensor, state: TaskState) -> dict[str, torch.Tensor]:
        q = state.quad
        return {"observation": obs, "p": q.p, "R": q.R, "v": q.v, "omega": q.omega}

    def _reset(self, tensordict: TensorDictBase | None, set_state: bool = False, **kwargs) -> TensorDictBase:
        t = self.task
        mask = None
        given = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset")
                if mask.dtype != torch.bool or mask.numel() != t.num_envs:
                    raise ValueError(f"_reset: expected a bool mask of {t.num_envs} entries ([num_envs] or "
                                     f"[num_envs, 1]), got {mask.dtype} of shape {list(mask.shape)}")
                mask = mask.reshape(t.num_envs)
        if set_state:
            if tensordict is None or "p" not in tensordict.keys() or "R" not in tensordict.keys():
                raise ValueError("reset(set_state=True): the tensordict needs the state to start from, 'p' and 'R'")
            given = t.state_from(tensordict.get("p"), tensordict.get("R"),
                                 tensordict.get("v", None), tensordict.get("omega", None))
        state = self.batch.reset(mask=mask, state=given)
        zeros = torch.zeros(t.num_envs, 1, dtype=torch.bool, device=t.device)
        out = self._observation_td(t.observe(state), state)
        out.update(done=zeros, terminated=zeros.clone(), truncated=zeros.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.batch.step(tensordict.get("action"), auto_reset=False)
        terminated = out.terminated.unsqueeze(-1)
        truncated = out.truncated.unsqueeze(-1)
        td = self._observation_td(out.obs, self.batch.state)
        td.update(reward=out.reward.unsqueeze(-1), terminated=terminated, truncated=truncated,
                  done=terminated | truncated)
        return TensorDict(td, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.batch.seed(seed)
