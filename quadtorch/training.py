"""The training job behind ``train.py``: any algorithm, shared evaluation, logs, checkpoints.

A run directory holds TensorBoard events (``tb/``), ``curve.csv``, ``summary.json``,
``trajectories.png`` (the final 3 s evaluation), ``trajectories_10s.png``, ``checkpoint.pt``
(written atomically; ``resume=PATH`` continues from it) and ``policy.pt`` (the exported
TorchScript controller, see :class:`quadtorch.policies.ExportedPolicy`).
"""
from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import socket
import threading
import time
from functools import partial
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from quadtorch.config import make_task, resolve_device, resolve_dtype
from quadtorch.dynamics.model import check_grad_mode
from quadtorch.errors import ConfigError
from quadtorch.evaluation import EvalResult, Evaluator
from quadtorch.evaluation.plots import save_figure, trajectory_figure
from quadtorch.evaluation.video import tensorboard_video, trajectory_video
from quadtorch.policies import MLPPolicy, export_policy
from quadtorch.policies.deploy import FORMATS, export_all, load_exported
from quadtorch.tasks import task_names
from quadtorch.tasks.noise import STATE_KEYS
from quadtorch.tasks.runner import episode_generator
from quadtorch.utils.checkpoint import load_checkpoint, remove_stray_tmp, save_checkpoint

CURVE_COLUMNS = ("phase", "iteration", "env_steps", "wall_time_s", "eval_return", "success_rate")
ALGORITHMS = ("bptt", "ppo")


# every boolean of the configuration: text such as `compile=no` must not count as true
BOOLEAN_KEYS = ("compile", "progress", "export", "task.randomize", "task.check_finite", "task.reward.crash_penalty",
                "pretrain.enabled", "teacher.enabled", "eval.throw", "eval.long_every_eval", "eval.video",
                "policy.geometry.enabled", "policy.geometry.detach", "teacher.warm_start.enabled")
NULLABLE_BOOLEAN_KEYS = ("eval.compile", "distill.compile")


def validate_config(cfg: DictConfig) -> None:
    """Fail at start, naming the key, on values that cannot work."""
    for key in BOOLEAN_KEYS + NULLABLE_BOOLEAN_KEYS:
        v = OmegaConf.select(cfg, key, default="__absent__")
        if v == "__absent__" or (v is None and key in NULLABLE_BOOLEAN_KEYS):
            continue
        if not isinstance(v, bool):
            raise ConfigError(key, f"must be true or false, got {v!r}")
    resolve_device(cfg.device)
    resolve_dtype(cfg.dtype)
    if cfg.algo.name not in ALGORITHMS:
        raise ConfigError("algo.name", f"must be one of {ALGORITHMS}, got {cfg.algo.name!r}")
    for key in ("num_envs", "iterations"):
        v = cfg[key]
        # iterations = 0: the distilled (or pretrained) policy is the result, as is
        starts_trained = key == "iterations" and (bool(OmegaConf.select(cfg, "teacher.enabled", default=False))
                                                  or bool(OmegaConf.select(cfg, "pretrain.enabled", default=False)))
        if not isinstance(v, int) or isinstance(v, bool) or v < (0 if starts_trained else 1):
            what = "a non-negative integer (0: the distilled or pretrained policy as it is)" if starts_trained \
                else "a positive integer"
            raise ConfigError(key, f"must be {what}, got {v!r}")
    geo = OmegaConf.select(cfg, "policy.geometry")
    if geo is not None and geo.get("enabled", False):
        if cfg.obs.type != "features":
            raise ConfigError("policy.geometry.enabled", "the geometric pose layer reads feature observations (obs=features)")
        if cfg.algo.name != "bptt":
            raise ConfigError("policy.geometry.enabled", "only the BPTT trainer's policy takes the geometric pose layer")
    if not isinstance(cfg.seed, int):
        raise ConfigError("seed", f"must be an integer, got {cfg.seed!r}")
    if cfg.obs.type not in ("state", "features"):
        raise ConfigError("obs.type", f"must be 'state' or 'features', got {cfg.obs.type!r}")
    hidden = list(cfg.policy.hidden)
    if not hidden or any(not isinstance(h, int) or h < 1 for h in hidden):
        raise ConfigError("policy.hidden", f"must be a list of positive layer widths, got {hidden}")
    if int(cfg.eval.every) < 1:
        raise ConfigError("eval.every", f"must be a positive number of iterations, got {cfg.eval.every}")
    if int(cfg.checkpoint_every) < 1:
        raise ConfigError("checkpoint_every", f"must be positive, got {cfg.checkpoint_every}")
    for key in ("eval.video_envs", "eval.video_fps"):
        v = OmegaConf.select(cfg, key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ConfigError(key, f"must be a positive integer, got {v!r}")
    formats = cfg.get("export_formats") or []
    if isinstance(formats, str) or any(f not in FORMATS for f in formats):
        raise ConfigError("export_formats", f"must be a list of {sorted(FORMATS)}, got {formats!r}")
    if cfg.get("threads") is not None and int(cfg.threads) < 1:
        raise ConfigError("threads", f"must be a positive integer or null, got {cfg.threads}")
    if cfg.get("time_limit_s") is not None and not float(cfg.time_limit_s) > 0:
        raise ConfigError("time_limit_s", f"must be a positive number of seconds or null, got {cfg.time_limit_s}")
    check_grad_mode(str(cfg.algo.grad), "algo.grad")
    check_number_types(cfg)
    if OmegaConf.select(cfg, "teacher.enabled", default=False):
        for key in ("rounds", "epochs", "batch_size", "num_envs"):
            v = cfg.distill[key]
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"distill.{key}", f"must be a positive integer, got {v!r}")
    steps = OmegaConf.select(cfg, "distill.episode_steps", default=None)
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool) or steps < 1):
        raise ConfigError("distill.episode_steps", f"must be a positive integer or null, got {steps!r}")
    if cfg.resume is not None and not Path(str(cfg.resume)).is_file():
        raise ConfigError("resume", f"no checkpoint at {cfg.resume!r}")
    init = cfg.get("init_policy")
    if init is not None:
        if cfg.algo.name != "bptt":
            raise ConfigError("init_policy", f"starts a BPTT policy from a BPTT run's checkpoint, not algo={cfg.algo.name}")
        if not Path(str(init)).is_file():
            raise ConfigError("init_policy", f"no checkpoint at {str(init)!r}")
    ws = OmegaConf.select(cfg, "teacher.warm_start")
    if OmegaConf.select(cfg, "teacher.enabled", default=False) and ws is not None:
        # (that they are a boolean and numbers: BOOLEAN_KEYS and check_number_types, above)
        if not isinstance(ws.iterations, int) or ws.iterations < 1:
            raise ConfigError("teacher.warm_start.iterations", f"must be a positive integer, got {ws.iterations!r}")
        if not ws.lr > 0:
            raise ConfigError("teacher.warm_start.lr", f"must be positive, got {ws.lr!r}")


def estimate_memory_bytes(cfg: DictConfig) -> int:
    """What a training iteration holds at its peak, roughly: BPTT keeps every step's activations for
    the backward pass (``num_envs x window`` steps of about ``2 x sum(hidden)`` values, more with
    the full model's unrolled substeps); PPO stores its batch. Calibrated on this project's runs."""
    width = 8 if str(cfg.dtype) == "float64" else 4
    envs, hidden = int(cfg.num_envs), sum(int(h) for h in cfg.policy.hidden)
    if cfg.algo.name == "bptt":
        window = int(cfg.algo.window) if cfg.algo.get("window") is not None else int(cfg.task.episode_steps)
        per_step = 2 * hidden + 256 + (1024 if str(cfg.algo.grad) == "full" else 0)
        return envs * window * per_step * width
    return envs * int(cfg.algo.frames_per_env) * (2 * _observation_size(cfg) + 64) * width


def _observation_size(cfg: DictConfig) -> int:
    """Values in the policy's observation, from the task settings (see ``HoverTask.obs_dim``)."""
    t = cfg.task
    if cfg.obs.type == "state":
        return 15 + 4 * int(t.action_history)
    return int(t.feature_frames) * len(t.features) * 2 + 4 * int(t.action_history)


def available_memory_bytes(device: torch.device) -> int | None:
    """Free memory of ``device`` (``None`` where it cannot be told)."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def check_memory(cfg: DictConfig) -> None:
    """Refuse, with the estimate, a run that would not fit in memory (instead of an allocator crash later)."""
    need = estimate_memory_bytes(cfg)
    free = available_memory_bytes(resolve_device(cfg.device))
    if free is not None and need > 0.9 * free:
        raise ConfigError("num_envs", f"{int(cfg.num_envs)} environments need about {need / 2**30:.1f} GiB for one "
                                      f"training iteration, {free / 2**30:.1f} GiB are free on {cfg.device}; lower "
                                      f"num_envs (or algo.window, or policy.hidden)")


def check_number_types(cfg: DictConfig) -> None:
    """Every key that is a number in the project's own configuration (for this algorithm and
    observation) must be a number here too, and an integer where it is one there: text such as
    `algo.lr=fast` or `num_envs=1.5` fails naming the key instead of deep inside a constructor."""
    from quadtorch.config import load_config
    if cfg.algo.name not in ALGORITHMS or cfg.obs.type not in ("state", "features"):
        return
    task = [f"task={cfg.task.name}"] if str(cfg.task.get("name")) in task_names() else []
    ref = _flatten(OmegaConf.to_container(load_config([f"algo={cfg.algo.name}", f"obs={cfg.obs.type}", *task]),
                                          resolve=False))
    given = _flatten(OmegaConf.to_container(cfg, resolve=True))
    for key, default in ref.items():
        v = given.get(key)
        if v is None or isinstance(default, bool) or not isinstance(default, (int, float)):
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(key, f"must be a number, got {v!r}")
        if isinstance(default, int) and isinstance(v, float) and not v.is_integer():
            raise ConfigError(key, f"must be an integer, got {v!r}")


def build_policy(cfg: DictConfig, task) -> MLPPolicy:
    inputs, extra = None, 0
    geo = OmegaConf.select(cfg, "policy.geometry")
    if geo is not None and bool(geo.enabled):
        from quadtorch.policies.geometry import EXTRA_INPUTS, FeaturePoseInputs
        inputs = FeaturePoseInputs.from_task(task, geo)
        extra = EXTRA_INPUTS
    return MLPPolicy(task.obs_dim, list(cfg.policy.hidden), task.u_hover, cfg.policy.activation,
                     float(cfg.policy.out_init_scale), inputs, extra).to(device=task.device, dtype=task.dtype)


def build_algorithm(cfg: DictConfig, task, policy):
    if cfg.algo.name == "bptt":
        from quadtorch.algorithms.bptt import BPTT
        return BPTT(cfg, task, policy)
    from quadtorch.algorithms.ppo import PPO
    return PPO(cfg, task, policy)


def teacher_config(cfg: DictConfig) -> DictConfig:
    """The configuration of a feature run's privileged teacher: the run's own (vehicle, task, camera,
    evaluation, seed, device, and the feature task's command delay) with ``teacher.config`` merged
    on top (a state observation, its network, learning rate, gradient mode and budget). The
    teacher trains on the true state: the run's observation noise is the student's (the teacher
    labels DAgger's states from the truth), while the vehicle's perturbations (randomisation,
    wind) stay, as the student flies them."""
    t = OmegaConf.merge(cfg, cfg.teacher.config)
    if "noise" in t.task:
        for key in STATE_KEYS:
            if key in t.task.noise and key not in OmegaConf.select(cfg, "teacher.config.task.noise", default={}):
                t.task.noise[key] = 0.0
    t.teacher.enabled = False
    t.pretrain.enabled = False
    t.resume = None
    t.export = True
    if t.obs.type != "state":
        raise ConfigError("teacher.config.obs.type", f"the teacher flies on the state, got {t.obs.type!r}")
    return t


def warm_start_configs(cfg: DictConfig, nominal_dir: Path) -> tuple[DictConfig, DictConfig]:
    """``teacher.warm_start``: the teacher's two runs, first :func:`teacher_config` on the paper's task
    (no noise, wind or wider randomisation: :func:`quadtorch.evaluation.robustness.nominal`), then
    the same on the run's own task from the first one's policy (``init_policy``), for
    ``teacher.warm_start.iterations`` at ``teacher.warm_start.lr``."""
    from quadtorch.evaluation.robustness import nominal
    ws = cfg.teacher.warm_start
    first = nominal(teacher_config(cfg))
    second = teacher_config(cfg)
    second.init_policy = str(nominal_dir / "checkpoint.pt")
    second.iterations = int(ws.iterations)
    second.algo.lr = float(ws.lr)
    return first, second


def register_resolvers() -> None:
    """``${run_id:}``: this process's id and a random token (one value per process);
    ``${task_suffix:${task.name}}``: ``_<name>`` in run folder names, nothing for the hover task."""
    if not OmegaConf.has_resolver("run_id"):
        token = f"{os.getpid()}-{os.urandom(2).hex()}"
        OmegaConf.register_new_resolver("run_id", lambda: token)
    if not OmegaConf.has_resolver("task_suffix"):      # run folders: bptt_state (hover), bptt_state_track, ...
        OmegaConf.register_new_resolver("task_suffix", lambda name: "" if name == "hover" else f"_{name}")


class RunLock:
    """``<run dir>/.lock``, created exclusively: a second run that would write into the same folder
    is refused instead of mixing its files with the first one's. A lock left by a process of this
    machine that no longer exists (a killed run) is taken over."""

    def __init__(self, folder: Path):
        self.path = folder / ".lock"
        self.me = f"{socket.gethostname()} {os.getpid()}"
        while True:
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                if self._stale():
                    self.path.unlink(missing_ok=True)
                    continue
                owner = self.path.read_text().strip() if self.path.exists() else "?"
                raise ConfigError("hydra.run.dir", f"{str(folder)!r} is in use by another run ({owner}); give this "
                                                   f"run its own folder (or delete {self.path} if that run is gone)")
            with os.fdopen(fd, "w") as f:
                f.write(self.me)
            return

    def _stale(self) -> bool:
        try:
            host, pid = self.path.read_text().split()
        except (OSError, ValueError):
            return False
        if host != socket.gethostname():
            return False                           # another machine's run: cannot tell, refuse
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return True
        except (PermissionError, ValueError):
            return False
        return False

    def release(self) -> None:
        try:
            if self.path.read_text().strip() == self.me:
                self.path.unlink()
        except OSError:
            pass


# keys a resumed run may change: they alter neither the training nor its numbers
RESUME_MUTABLE = ("iterations", "resume", "progress", "threads", "time_limit_s", "checkpoint_every", "export",
                  "export_formats",
                  "eval.every", "eval.long_every_eval", "eval.plot_envs", "eval.video", "eval.video_envs",
                  "eval.video_fps")


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: d}


def resume_changes(stored: dict, cfg: DictConfig) -> list[str]:
    """The keys whose value differs between a checkpoint's configuration and ``cfg`` and that would
    alter the result (everything but :data:`RESUME_MUTABLE`), as ``key: stored -> given``."""
    from quadtorch.dynamics import native

    old, new = _flatten(stored), _flatten(OmegaConf.to_container(cfg, resolve=True))
    old.setdefault("native", False)     # stored before the C++ full model: those runs ran the torch code
    old.setdefault("init_policy", None)  # stored before fine-tuning: started from a fresh network
    # the products as this machine resolves them (auto: by the CPU, native.use_products); stored before
    # the choice, a run multiplied with BLAS
    old["products"], new["products"] = (native.resolved_products(old.get("products", "blas")),
                                        native.resolved_products(new.get("products", "auto")))
    if old.get("algo.name") == "bptt":
        old.setdefault("algo.loop", "step")  # stored before the one-call window: one call per step
        old.setdefault("algo.chunk", 1)      # stored before chunks: one compiled call per step
    for flat in (old, new):                  # the loop as it runs (auto: by device and batch, resolved_loop)
        if flat.get("algo.name") == "bptt" and flat.get("algo.loop") == "auto":
            from quadtorch.algorithms.bptt import resolved_loop
            flat["algo.loop"] = resolved_loop("auto", bool(flat.get("compile")), torch.device(str(flat.get("device"))),
                                              int(flat.get("num_envs")), int(flat.get("algo.chunk", 1)))
    if "teacher.enabled" in old and "teacher.enabled" in new and "teacher.warm_start.enabled" not in old:
        old["teacher.warm_start.enabled"] = False        # stored before the teacher's warm start
        for key in ("teacher.warm_start.iterations", "teacher.warm_start.lr"):   # (unused when off)
            if key in new:
                old[key] = new[key]
    if "policy.geometry.enabled" in old:    # stored before the layer's refine and velocity settings
        from quadtorch.policies.geometry import LEGACY_SETTINGS
        for key, value in LEGACY_SETTINGS.items():
            old.setdefault(f"policy.geometry.{key}", value)
    follows = _flatten(OmegaConf.to_container(cfg, resolve=False))
    # a decay length that follows `iterations` follows it when a run is extended
    extra = tuple(k for k, v in follows.items() if v == "${iterations}")
    mutable = lambda k: any(k == m or k.startswith(m + ".") for m in RESUME_MUTABLE + extra)
    return [f"{k}: {old.get(k, '<absent>')!r} -> {new.get(k, '<absent>')!r}"
            for k in sorted(set(old) | set(new)) if not mutable(k) and old.get(k, "<absent>") != new.get(k, "<absent>")]


class Interrupted(Exception):
    """The run was stopped by SIGINT or SIGTERM; ``checkpoint`` is where it can resume from (or None)."""

    def __init__(self, signame: str, checkpoint: Path | None, iteration: int):
        self.signame, self.checkpoint, self.iteration = signame, checkpoint, iteration
        where = f"resume with resume={checkpoint}" if checkpoint else "no checkpoint was written yet"
        super().__init__(f"stopped by {signame} at iteration {iteration}; {where}")


class StopSignals:
    """While active, the first SIGINT or SIGTERM asks the run to stop at the end of the current
    iteration (and write a checkpoint there); a second one stops at once."""

    requested: str | None = None
    _depth = 0                   # a feature run's teacher is a run inside the run

    def __enter__(self):
        StopSignals._depth += 1
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if StopSignals.requested is not None:
            raise KeyboardInterrupt
        StopSignals.requested = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        StopSignals._depth -= 1
        if StopSignals._depth == 0:          # the next run in this process starts unstopped
            StopSignals.requested = None
        return False


class Run:
    """One training run; :meth:`train` returns the summary that ends up in ``summary.json``."""

    def __init__(self, cfg: DictConfig, out_dir: str | Path):
        started = time.perf_counter()
        validate_config(cfg)
        check_memory(cfg)
        self.resume = None
        if cfg.resume is not None:                 # before anything is built: refuse a changed configuration
            self.resume = load_checkpoint(str(cfg.resume), "resume")
            changed = resume_changes(self.resume["config"], cfg)
            if changed:
                raise ConfigError("resume", f"{cfg.resume!r} was trained with another configuration; a resumed run "
                                            f"may change only {', '.join(RESUME_MUTABLE[:1] + RESUME_MUTABLE[2:])}. "
                                            f"Changed: {'; '.join(changed)}")
        self.cfg = cfg
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        if cfg.get("threads") is not None:
            torch.set_num_threads(int(cfg.threads))
        torch.manual_seed(int(cfg.seed))
        self.make_task = partial(make_task, cfg)
        self.task = self.make_task(grad=cfg.algo.grad)
        self.policy = build_policy(cfg, self.task)
        self.pretrain_info: dict[str, Any] = {}
        if cfg.get("init_policy") is not None and self.resume is None:
            self._init_policy(str(cfg.init_policy))
        self.evaluator = Evaluator(cfg.eval, self.make_task, compile=bool(cfg.compile))
        self.writer = None
        self.curve: list[dict[str, float]] = []
        self.iteration = 0
        self.env_steps = 0
        self.wall_time = 0.0
        self.eval_time = 0.0
        self.algo_time = 0.0           # this run's own training loop (the curve's wall time adds the earlier phases)
        self.bar = None
        # this process's time in the phases the summary reports besides compile, training and evaluation
        # (figures: the trajectory plots, TensorBoard's and the PNGs); video and export join where they run
        self.phase_time = {"setup": time.perf_counter() - started, "figure": 0.0, "checkpoint": 0.0}
        self._started = started

    # ------------------------------------------------------------------ helpers
    def _tb(self):
        if self.writer is None:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(str(self.out / "tb"))
        return self.writer

    def log(self, tag: str, value: float, step: int) -> None:
        self._tb().add_scalar(tag, value, step)

    def _curve_row(self, phase: str, iteration: int, res: EvalResult) -> None:
        self.curve.append({"phase": phase, "iteration": iteration, "env_steps": self.env_steps,
                           "wall_time_s": round(self.wall_time, 4), "eval_return": res.mean_return,
                           "success_rate": res.success_rate})
        self.eval_time += res.wall_time_s

    def _evaluate(self, algo, final: bool = False) -> EvalResult:
        res = self.evaluator.run(algo.act)
        self._curve_row(algo.name, self.iteration, res)
        for k, v in res.metrics().items():
            self.log(f"eval/{k}", v, self.env_steps)
        self.log("eval/return_vs_time_ms", res.mean_return, int(1000 * self.wall_time))
        if final or self.cfg.eval.get("long_every_eval", False):
            long = self.evaluator.run(algo.act, seconds=float(self.cfg.eval.long_seconds))
            self.eval_time += long.wall_time_s
            for k, v in long.metrics("_10s").items():
                self.log(f"eval/{k}", v, self.env_steps)
            res.long = long  # type: ignore[attr-defined]
        if final or len(self.curve) % 5 == 1:
            with self._timed("figure"):
                fig = trajectory_figure(res, self.task.goal.tolist(), self.task.dt,
                                        f"iteration {self.iteration}: return {res.mean_return:.2f}")
                self._tb().add_figure("eval/trajectories", fig, self.env_steps)
        return res

    @contextlib.contextmanager
    def _timed(self, phase: str):
        """Add the block's wall time to ``phase_time[phase]``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.phase_time[phase] = self.phase_time.get(phase, 0.0) + time.perf_counter() - t0

    def _write_curve(self) -> None:
        path = self.out / "curve.csv"
        tmp = path.with_name("curve.csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CURVE_COLUMNS)
            w.writeheader()
            for row in self.curve:
                w.writerow({k: row.get(k, "") for k in CURVE_COLUMNS})
        os.replace(tmp, path)

    def _checkpoint(self, algo) -> None:
        with self._timed("checkpoint"):
            save_checkpoint(self.out / "checkpoint.pt", {
                "iteration": self.iteration, "env_steps": self.env_steps, "wall_time": self.wall_time,
                "curve": self.curve, "algorithm": algo.state_dict(), "torch_rng": torch.get_rng_state(),
                "eval_time": self.eval_time, "algo_time": self.algo_time,
                "pretrain": self.pretrain_info, "config": OmegaConf.to_container(self.cfg, resolve=True),
            })

    def _init_policy(self, path: str) -> None:
        """``init_policy``: the network of another BPTT run (same observation and network), then
        trained on this run's task; the optimizer, schedule and counters start anew."""
        ckpt = load_checkpoint(path, "init_policy")
        state = ckpt.get("algorithm", {}).get("policy")
        if state is None:
            raise ConfigError("init_policy", f"{path!r} holds no BPTT policy (a PPO run's checkpoint?)")
        src = ckpt.get("config", {})
        src_obs = src.get("obs", {}).get("type")
        if src_obs != self.cfg.obs.type:
            raise ConfigError("init_policy", f"{path!r} is a policy on {src_obs!r} observations, this run's are "
                                             f"{self.cfg.obs.type!r}")
        # the weights only: buffers (the hover command, the pose layer's camera) are this run's task's
        buffers = {name for name, _ in self.policy.named_buffers()}
        weights = {k: v for k, v in state.items() if k not in buffers}
        ours = dict(self.policy.named_parameters())
        wrong = sorted(set(ours) ^ set(weights)) + sorted(k for k in ours if k in weights and
                                                          tuple(weights[k].shape) != tuple(ours[k].shape))
        if wrong:
            raise ConfigError("init_policy", f"{path!r} has another network than this run's policy.* "
                                             f"(differs in {', '.join(wrong[:3])})")
        self.policy.load_state_dict({**self.policy.state_dict(), **weights})
        self.pretrain_info["init_policy"] = path

    def _pretrain(self) -> None:
        from quadtorch.algorithms.pretrain import pretrain_policy
        pc = self.cfg.pretrain
        data_task = self.make_task(num_envs=int(pc.envs), grad="none")
        g = torch.Generator(device=self.task.device).manual_seed(int(self.cfg.seed) + 2)
        res = pretrain_policy(self.policy, data_task, pc, generator=g,
                              episodes=episode_generator(data_task, int(self.cfg.seed) + 1),
                              compile=bool(self.cfg.compile), log=self.log, progress=bool(self.cfg.progress))
        self.pretrain_info.update({"pretrain_initial_loss": res.initial_loss, "pretrain_final_loss": res.final_loss,
                                   "pretrain_dataset": res.dataset_size,
                                   "pretrain_time_s": res.collect_time_s + res.train_time_s})

    def _distill(self) -> None:
        """Train (or load) the privileged state teacher, then DAgger it into the feature policy.

        The teacher's samples and training time count towards this run's (the curve's first
        rows after the untrained policy are the DAgger rounds, evaluated on the feature task)."""
        from quadtorch.algorithms.distill import dagger, load_teacher

        tc, dc = self.cfg.teacher, self.cfg.distill
        info: dict[str, Any] = {}
        self._curve_row("init", 0, self.evaluator.run(self.policy))      # the untrained feature policy
        if tc.get("policy") is None:
            t0 = time.perf_counter()
            stages = [(teacher_config(self.cfg), self.out / "teacher")]
            ws = tc.get("warm_start")
            if ws is not None and ws.enabled:     # first the paper's task, then this run's from there
                first, second = warm_start_configs(self.cfg, self.out / "teacher_nominal")
                stages = [(first, self.out / "teacher_nominal"), (second, self.out / "teacher")]
            for stage_cfg, stage_dir in stages:
                try:
                    teacher_summary = Run(stage_cfg, stage_dir).train()
                except Interrupted as e:        # the feature run itself has nothing to resume from yet
                    raise Interrupted(e.signame, None, 0) from None
                self.env_steps += int(teacher_summary["env_steps"])
                self.wall_time += float(teacher_summary["wall_time_s"])
                if stage_dir.name == "teacher_nominal":
                    info.update({"teacher_nominal_eval_return": teacher_summary["final_eval_return"],
                                 "teacher_nominal_env_steps": teacher_summary["env_steps"],
                                 "teacher_nominal_train_time_s": teacher_summary["wall_time_s"]})
            path = self.out / "teacher" / "policy.pt"
            info.update({"teacher_eval_return": teacher_summary["final_eval_return"],
                         "teacher_success_rate_10s": teacher_summary["success_rate_10s"],
                         "teacher_env_steps": teacher_summary["env_steps"],
                         "teacher_train_time_s": teacher_summary["wall_time_s"],
                         "teacher_compile_time_s": teacher_summary["compile_time_s"],
                         "teacher_time_s": round(time.perf_counter() - t0, 3)})
        else:
            path = Path(str(tc.policy))
        opts = {} if dc.get("episode_steps") is None else {"episode_steps": int(dc.episode_steps)}
        task = self.make_task(num_envs=int(dc.num_envs), grad="none", init=str(dc.init), **opts)
        teacher_fn = load_teacher(path, task)

        def on_round(rec) -> None:
            self.env_steps += rec.env_steps
            self.wall_time += rec.seconds
            res = self.evaluator.run(self.policy)
            self._curve_row("distill", rec.round + 1, res)
            self._write_curve()
            for k, v in res.metrics().items():
                self.log(f"eval/{k}", v, self.env_steps)
            self.log("distill/fit_loss", rec.fit_loss, self.env_steps)
            self.log("distill/dataset", rec.dataset_size, self.env_steps)
            if self.bar is not None:
                self.bar.set_postfix({"eval": f"{res.mean_return:.2f}", "fit": f"{rec.fit_loss:.4f}"})
                self.bar.update(1)
            if StopSignals.requested is not None:     # the feature policy has no checkpoint before BPTT
                raise Interrupted(StopSignals.requested, None, 0)

        if bool(self.cfg.progress):
            from tqdm.auto import tqdm
            self.bar = tqdm(total=int(dc.rounds), desc="distill", dynamic_ncols=True)
        g = torch.Generator(device=task.device).manual_seed(int(self.cfg.seed) + 5)
        t1 = time.perf_counter()
        compile_ = bool(self.cfg.compile if dc.get("compile") is None else dc.compile)
        history = dagger(task, self.policy, teacher_fn, int(dc.rounds), int(dc.epochs), int(dc.batch_size),
                         float(dc.lr), generator=g, episodes=episode_generator(task, int(self.cfg.seed) + 4),
                         compile=compile_, beta=float(dc.beta),
                         max_fit_pairs=None if dc.get("max_fit_pairs") is None else int(dc.max_fit_pairs),
                         lr_final=None if dc.get("lr_final") is None else float(dc.lr_final),
                         on_round=on_round)
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        info.update({"teacher_policy": str(path), "distill_rounds": len(history),
                     "distill_pairs": history[-1].dataset_size, "distill_fit_loss": history[-1].fit_loss,
                     "distill_env_steps": sum(h.env_steps for h in history),
                     "distill_time_s": round(time.perf_counter() - t1, 3)})
        self.pretrain_info.update(info)

    # ------------------------------------------------------------------ main loop
    def train(self) -> dict[str, Any]:
        lock = RunLock(self.out)
        remove_stray_tmp(self.out)                 # left by a write that was killed; this folder is ours now
        try:
            with StopSignals():
                return self._train()
        finally:
            lock.release()

    def _stop_requested(self, algo) -> None:
        """At an iteration boundary: if a stop was asked for, checkpoint here and raise :class:`Interrupted`."""
        sig = StopSignals.requested
        if sig is None:
            return
        StopSignals.requested = None
        self._write_curve()
        self._checkpoint(algo)
        raise Interrupted(sig, self.out / "checkpoint.pt", self.iteration)

    def _train(self) -> dict[str, Any]:
        cfg = self.cfg
        resume = self.resume
        if resume is None:
            if cfg.get("pretrain", {}).get("enabled", False):
                self._pretrain()
            if cfg.get("teacher", {}).get("enabled", False):
                self._distill()
        algo = build_algorithm(cfg, self.task, self.policy)
        t0 = time.perf_counter()
        if int(cfg.iterations) > 0:
            algo.warmup()
        compile_time = time.perf_counter() - t0
        if resume is not None:
            algo.load_state_dict(resume["algorithm"])
            torch.set_rng_state(resume["torch_rng"])
            self.iteration, self.env_steps, self.wall_time = resume["iteration"], resume["env_steps"], resume["wall_time"]
            self.curve = list(resume["curve"])
            self.pretrain_info = dict(resume.get("pretrain", {}))
            self.eval_time = float(resume.get("eval_time", 0.0))
            self.algo_time = float(resume.get("algo_time", 0.0))
        elif not self.curve:           # a distilled policy was evaluated after its last round
            self._evaluate(algo)
        n_iter = int(cfg.iterations)
        bar = None
        if cfg.progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=n_iter, initial=self.iteration, desc=f"{cfg.algo.name}/{cfg.obs.type}", dynamic_ncols=True)
        last_eval = None
        limit = cfg.get("time_limit_s")
        while self.iteration < n_iter:
            if limit is not None and self.wall_time >= float(limit):
                n_iter = self.iteration          # stop early: the time budget is spent
                last_eval = self._evaluate(algo, final=True)
                self._write_curve()
                self._checkpoint(algo)
                break
            start = time.perf_counter()
            m = algo.train_iteration(self.iteration)
            dt = time.perf_counter() - start
            self.wall_time += dt
            self.algo_time += dt
            self.env_steps += int(m["env_steps"])
            self.iteration += 1
            sps = m["env_steps"] / dt
            for k, v in m.items():
                if k != "env_steps":
                    self.log(f"train/{k}", v, self.env_steps)
            self.log("train/steps_per_s", sps, self.env_steps)
            self.log("train/env_steps", self.env_steps, self.iteration)
            if self.iteration % int(cfg.eval.every) == 0 or self.iteration == n_iter:
                last_eval = self._evaluate(algo, final=self.iteration == n_iter)
                self._write_curve()
            if self.iteration % int(cfg.checkpoint_every) == 0 or self.iteration == n_iter:
                self._checkpoint(algo)
            self._stop_requested(algo)
            if bar is not None:
                post = {"return": f"{m['train_return']:.2f}", "steps/s": f"{sps:,.0f}"}
                if last_eval is not None:
                    post["eval"] = f"{last_eval.mean_return:.2f}"
                bar.set_postfix(post)
                bar.update(1)
        if bar is not None:
            bar.close()
        if last_eval is None:     # resumed a finished run, or no iterations (a distilled policy as it is)
            last_eval = self._evaluate(algo, final=True)
            self._write_curve()
            if resume is None:
                self._checkpoint(algo)
        return self._finish(algo, last_eval, compile_time)

    def _plot(self, res: EvalResult, name: str, title: str = "") -> None:
        with self._timed("figure"):
            save_figure(trajectory_figure(res, self.task.goal.tolist(), self.task.dt, title), str(self.out / name))

    def _finish(self, algo, res: EvalResult, compile_time: float) -> dict[str, Any]:
        cfg = self.cfg
        long = getattr(res, "long", None)
        if long is None:
            long = self.evaluator.run(algo.act, seconds=float(cfg.eval.long_seconds))
            self.eval_time += long.wall_time_s
        self._plot(res, "trajectories.png")
        self._plot(long, "trajectories_10s.png", f"{long.seconds:.0f} s evaluation: return {long.mean_return:.2f}, "
                                                 f"success {100 * long.success_rate:.0f}%")
        video = None
        if cfg.eval.get("video", False):
            with self._timed("video"):
                video = str(trajectory_video(long, self.out / "trajectories_10s.mp4", self.task.dt,
                                             self.task.goal.tolist(), fps=int(cfg.eval.video_fps),
                                             envs=int(cfg.eval.video_envs), camera=self.task.camera,
                                             points=self.task.feature_points))
                tensorboard_video(self._tb(), "eval/video_10s", video, self.env_steps)
        throw = None
        if cfg.eval.get("throw", False):
            throw = self.evaluator.run(algo.act, seconds=float(cfg.eval.long_seconds), init="throw")
            self.eval_time += throw.wall_time_s
            self._plot(throw, "trajectories_throw.png",
                       f"{throw.seconds:.0f} s from throws: success {100 * throw.success_rate:.0f}%, "
                       f"crashes {100 * throw.crash_rate:.0f}%, stable after "
                       f"{throw.settle_time_quantile(0.5):.2f} s (median)")
        summary = {
            "algo": cfg.algo.name, "obs": cfg.obs.type, "seed": int(cfg.seed), "num_envs": int(cfg.num_envs),
            "iterations": self.iteration, "env_steps": self.env_steps, "wall_time_s": round(self.wall_time, 3),
            "compile_time_s": round(compile_time, 3),
            **({"loop": algo.loop} if cfg.algo.name == "bptt" else {}),       # algo.loop as it ran (auto resolved)
            f"{cfg.algo.name}_time_s": round(self.algo_time, 3),
            "final_eval_return": res.mean_return, "success_rate": res.success_rate, "crash_rate": res.crash_rate,
            "final_position_error": res.final_position_error,
            "eval_return_10s": long.mean_return, "success_rate_10s": long.success_rate,
            "crash_rate_10s": long.crash_rate, "final_position_error_10s": long.final_position_error,
            "best_eval_return": max(r["eval_return"] for r in self.curve),
            **({"task": self.task.name, **{k: v for k, v in {**res.metrics(), **long.metrics("_10s")}.items()
                                           if k.startswith("tracking_")}} if self.task.moving_target else {}),
            **({} if throw is None else throw.metrics("_throw")),
            **({} if video is None else {"video": video}),
            **self.pretrain_info,
        }
        if cfg.export:
            with self._timed("export"):
                summary["policy"] = export_policy(algo.policy, self.task, str(self.out / "policy.pt"))
                if cfg.get("export_formats"):
                    summary["deploy"] = export_all(load_exported(summary["policy"]), self.out,
                                                   list(cfg.export_formats))
        summary["eval_time_s"] = round(self.eval_time, 3)
        summary.update({f"{k}_time_s": round(v, 3) for k, v in self.phase_time.items()})
        summary["total_time_s"] = round(time.perf_counter() - self._started, 3)   # this process, from Run()
        tmp = self.out / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, self.out / "summary.json")
        w = self._tb()
        hparams = {"algo": cfg.algo.name, "obs": cfg.obs.type, "num_envs": int(cfg.num_envs),
                   "lr": float(cfg.algo.lr), "seed": int(cfg.seed), "grad": str(cfg.algo.grad),
                   "hidden": str(list(cfg.policy.hidden))}
        w.add_hparams(hparams, {"hparam/final_eval_return": res.mean_return,
                                "hparam/success_rate_10s": long.success_rate}, run_name="hparams")
        w.close()
        return summary
