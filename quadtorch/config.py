"""Locate and compose the Hydra configuration (``conf/``) outside of ``train.py``."""
from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

import torch
from omegaconf import DictConfig, OmegaConf

from quadtorch.errors import ConfigError

_COMPOSED: dict[tuple[str, ...], dict] = {}
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def config_dir() -> Path:
    """The ``conf/`` folder: ``$QUADTORCH_CONF`` or the one beside the package (editable install)."""
    env = os.environ.get("QUADTORCH_CONF")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parent.parent / "conf")
    for c in candidates:
        if (c / "config.yaml").is_file():
            return c
    raise FileNotFoundError(
        "quadtorch could not find its conf/ folder; install the package in editable mode "
        "(pip install -e .) or set QUADTORCH_CONF to the folder holding config.yaml")


def load_config(overrides: Iterable[str] = (), config_name: str = "config") -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra overrides (``["obs=features", "seed=3"]``)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from quadtorch.training import register_resolvers
    register_resolvers()

    gh = GlobalHydra.instance()
    if gh.is_initialized():
        return compose(config_name=config_name, overrides=list(overrides))
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose(config_name=config_name, overrides=list(overrides))


def group_config(group: str, name: str) -> DictConfig:
    """One YAML of a config group, e.g. ``group_config("quadrotor", "example")``."""
    path = config_dir() / group / f"{name}.yaml"
    if not path.is_file():
        options = sorted(p.stem for p in (config_dir() / group).glob("*.yaml"))
        raise ConfigError(group, f"no config {name!r}; available: {options}")
    return OmegaConf.load(path)


def resolve_dtype(name: str | torch.dtype) -> torch.dtype:
    if isinstance(name, torch.dtype):
        if name in _DTYPES.values():
            return name
        raise ConfigError("dtype", f"must be float32 or float64, got {name}")
    if name not in _DTYPES:
        raise ConfigError("dtype", f"must be one of {sorted(_DTYPES)}, got {name!r}")
    return _DTYPES[name]


def resolve_device(name: str | torch.device) -> torch.device:
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise ConfigError("device", f"not a torch device: {name!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError("device", f"must be cpu, cuda or cuda:N, got {name!r}")
    if dev.type == "cpu" and dev.index not in (None, 0):
        raise ConfigError("device", f"{name!r}: there is one cpu device; use device=cpu")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device", f"{name!r} requested but CUDA is not available on this machine")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError("device", f"{name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev


def as_container(cfg: Mapping[str, Any] | DictConfig) -> dict:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)


def make_task(cfg: DictConfig, num_envs: int | None = None, grad: str | None = None, **kwargs):
    """The task named by ``cfg.task.name`` (:mod:`quadtorch.tasks.registry`) from a composed config:
    the one place a task is built (trainers, evaluation, the torchrl env, benchmarks and tests; the
    last three through :func:`compose_task`).

    ``episode_steps``, ``init`` and ``randomize`` override those task settings; other keyword
    arguments go to the task's constructor (``delay``, ``dtype``, ``device``). The task is pure: the
    seed and ``torch.compile`` belong to whoever runs it (:func:`make_env`,
    :class:`~quadtorch.tasks.runner.Stepper`)."""
    from quadtorch.dynamics import native

    native.use(native.from_config(cfg.get("native", "auto")))     # process-wide, like torch.backends
    native.use_products(cfg.get("products", "auto"))
    top = {k: cfg.get(k) for k in ("num_envs", "device", "dtype", "grad")}
    return _build_task(as_container(cfg.task), as_container(cfg.quadrotor), as_container(cfg.camera),
                       as_container(cfg.obs), top, num_envs, grad, kwargs)


def make_env(cfg: DictConfig, num_envs: int | None = None, grad: str | None = None, seed: int | None = None,
             compile: bool | None = None, dynamic: bool | None = False, **kwargs):
    """A stateful batch (:class:`~quadtorch.tasks.runner.TaskEnv`) over :func:`make_task`'s task,
    seeded with ``seed`` (default ``cfg.seed``), its step compiled when ``compile`` (default
    ``cfg.compile``)."""
    from quadtorch.tasks.runner import TaskEnv

    task = make_task(cfg, num_envs=num_envs, grad=grad, **kwargs)
    return TaskEnv(task, seed=int(cfg.seed if seed is None else seed),
                   compile=bool(cfg.get("compile") if compile is None else compile), dynamic=dynamic)


def _build_task(task_cfg: dict, quad_cfg: dict, cam_cfg: dict, obs_cfg: dict, top: dict, num_envs: int | None,
                grad: str | None, kwargs: dict):
    from quadtorch.tasks import task_class

    for key in ("episode_steps", "init", "randomize"):   # task-config entries that callers may override
        if key in kwargs:
            task_cfg[key] = kwargs.pop(key)
    if task_cfg.get("delay") is None:                   # configurations stored before task.delay: ${obs.delay}
        task_cfg["delay"] = obs_cfg["delay"]
    options = dict(
        num_envs=int(top["num_envs"] if num_envs is None else num_envs),
        obs=obs_cfg["type"],
        grad=grad if grad is not None else (top.get("grad") or "simple"),
        device=resolve_device(top["device"]),
        dtype=resolve_dtype(top["dtype"]),
    )
    options.update(kwargs)
    cls = task_class(str(task_cfg.get("name", "hover")))
    return cls(task_cfg, quad_cfg, cam_cfg, **options)


def compose_task(task: str = "hover", obs: str = "state", quadrotor: str = "example", camera: str = "example",
                 num_envs: int = 1, task_overrides: Mapping[str, Any] | None = None,
                 quad_overrides: Mapping[str, Any] | None = None, cam_overrides: Mapping[str, Any] | None = None,
                 overrides: Iterable[str] = (), **kwargs):
    """A task from the config groups by name (``conf/task/<task>.yaml`` and so on), for code that has
    no composed config (the torchrl env, benchmarks, tests): composes them and builds the task as
    :func:`make_task` does.

    The task is the one its YAML describes (the algorithm recipes of ``conf/algo_obs/`` are left
    out). ``*_overrides`` replace top-level keys of the group (a misspelled key is refused naming
    it); ``overrides`` are Hydra overrides of the whole config."""
    # without algo_obs: the task as its own YAML has it, not as a trainer's recipe changes it
    key = ("~algo_obs", f"task={task}", f"obs={obs}", f"quadrotor={quadrotor}", f"camera={camera}", *overrides)
    if key not in _COMPOSED:                  # composing costs more than building the task; tests build hundreds
        _COMPOSED[key] = OmegaConf.to_container(load_config(list(key)), resolve=True)
    full = _COMPOSED[key]
    groups = {g: copy.deepcopy(full[g]) for g in ("task", "quadrotor", "camera", "obs")}
    for group, extra in (("task", task_overrides), ("quadrotor", quad_overrides), ("camera", cam_overrides)):
        if not extra:
            continue
        unknown = sorted(set(extra) - set(groups[group]))
        if unknown:
            raise ConfigError(f"{group}_overrides.{unknown[0]}",
                              f"not a {group} setting; the keys are {sorted(groups[group])}")
        groups[group].update(copy.deepcopy(dict(extra)))
    top = {k: full.get(k) for k in ("num_envs", "device", "dtype")}
    return _build_task(groups["task"], groups["quadrotor"], groups["camera"], groups["obs"], top, num_envs, None,
                       kwargs)
