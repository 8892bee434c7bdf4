"""Robustness sweep: a policy flown with one perturbation at a time, level by level, from the
paper's task (no observation noise, the nominal randomisation), whatever it was trained with.

``python -m quadtorch.evaluate checkpoint=PATH sweep=true`` runs it (the levels are
``eval.sweep.levels`` of ``conf/eval/default.yaml``). Every level flies the same fixed evaluation
set (the perturbation changes the vehicle, its delay or what it observes, not where it starts),
once for ``eval.seconds`` (the return) and once for ``eval.sweep.seconds`` (success and crashes).

Perturbations: the observation noise of ``task.noise`` (the keys of the policy's observation:
position, attitude, velocity for state policies; pixel, dropout, outlier for feature policies),
``delay`` (seconds added to the command delay the policy was trained with), ``thrust`` and
``mass`` (the half-width of the per-episode thrust-scale or mass-scale range, centred on 1),
``wind`` (the standard deviation of the episode's constant force, N) and ``gusts`` (that of the
gusts, N; ``task.wind``).
"""
from __future__ import annotations

from dataclasses import asdict
from functools import partial
from typing import Any, Callable, Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from quadtorch.config import config_dir, make_task  # noqa: E402
from quadtorch.errors import ConfigError  # noqa: E402
from quadtorch.evaluation.evaluate import Evaluator  # noqa: E402
from quadtorch.tasks.noise import FEATURE_KEYS, STATE_KEYS, ObservationNoise  # noqa: E402
from quadtorch.tasks.wind import Wind  # noqa: E402

PERTURBATIONS = STATE_KEYS + FEATURE_KEYS + ("delay", "thrust", "mass", "wind", "gusts")
UNITS = {"position": "m", "attitude": "rad", "velocity": "m/s", "pixel": "px", "dropout": "probability",
         "outlier": "probability", "delay": "s added", "thrust": "± thrust scale", "mass": "± mass scale", "wind": "N", "gusts": "N"}


def perturbation_overrides(cfg: DictConfig, kind: str, level: float) -> dict[str, Any]:
    """The config changes (dotted keys) that apply ``kind`` at ``level``."""
    if kind in STATE_KEYS + FEATURE_KEYS:
        return {f"task.noise.{kind}": float(level)}
    if kind == "delay":
        return {"task.delay": float(cfg.task.delay) + float(level)}
    if kind == "wind":
        return {"task.wind.force_std": float(level)}
    if kind == "gusts":
        return {"task.wind.gust_std": float(level)}
    if kind == "thrust":
        return {"task.randomize": True, "task.randomization.thrust_scale": [1.0 - float(level), 1.0 + float(level)]}
    if kind == "mass":
        return {"task.randomize": True, "task.randomization.mass_scale": [1.0 - float(level), 1.0 + float(level)]}
    raise ConfigError("eval.sweep.levels", f"unknown perturbation {kind!r}; known: {list(PERTURBATIONS)}")


def sweep_kinds(cfg: DictConfig) -> list[str]:
    """The perturbations of ``eval.sweep.levels`` that apply to the run's observation."""
    levels = cfg.eval.sweep.levels
    other = FEATURE_KEYS if cfg.obs.type == "state" else STATE_KEYS
    for kind in levels:
        if kind not in PERTURBATIONS:
            raise ConfigError(f"eval.sweep.levels.{kind}", f"unknown perturbation; known: {list(PERTURBATIONS)}")
        if len(levels[kind]) < 1 or any(float(x) < 0 for x in levels[kind]):
            raise ConfigError(f"eval.sweep.levels.{kind}", f"must be a non-empty list of levels >= 0, got {list(levels[kind])}")
    only = cfg.eval.sweep.get("only")
    if only is not None:
        for kind in only:
            if kind not in levels:
                raise ConfigError("eval.sweep.only", f"{kind!r} has no levels; the perturbations are {list(levels)}")
    return [k for k in levels if k not in other and (only is None or k in only)]


def upgrade_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` with the keys that configs stored by earlier versions lack: ``task.noise`` and
    ``task.wind`` blocks with every level 0 (they flew without either), the ``eval.sweep`` of today's
    ``conf/eval/default.yaml`` (the sweep is not a property of the run) and the geometric layer's
    settings as it computed before it had them (``LEGACY_SETTINGS``)."""
    from quadtorch.policies.geometry import LEGACY_SETTINGS
    geo = OmegaConf.select(cfg, "policy.geometry")
    old_geo = geo is not None and any(key not in geo for key in LEGACY_SETTINGS)
    if "noise" in cfg.task and "wind" in cfg.task and "sweep" in cfg.eval and cfg.task.get("delay") is not None \
            and not old_geo:
        return cfg
    cfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    if "noise" not in cfg.task:
        cfg.task.noise = asdict(ObservationNoise())
    if "wind" not in cfg.task:
        cfg.task.wind = asdict(Wind())
    if cfg.task.get("delay") is None:         # stored before the delay was the observation's by interpolation
        cfg.task.delay = cfg.obs.delay
    if "sweep" not in cfg.eval:
        cfg.eval.sweep = OmegaConf.load(config_dir() / "eval" / "default.yaml").sweep
    if old_geo:
        for key, value in LEGACY_SETTINGS.items():
            cfg.policy.geometry.setdefault(key, value)
    return cfg


def nominal(cfg: DictConfig) -> DictConfig:
    """``cfg`` on the paper's task, where the sweep starts for every policy (trained with the realism
    models or not): no observation noise, no wind, the randomisation of ``conf/task/hover.yaml``."""
    cfg = cfg.copy()
    OmegaConf.set_struct(cfg, False)
    for key in cfg.task.noise:
        if key != "dropout_value":
            cfg.task.noise[key] = 0.0
    cfg.task.wind.force_std = cfg.task.wind.gust_std = 0.0
    cfg.task.randomization = OmegaConf.load(config_dir() / "task" / "hover.yaml").randomization
    return cfg


def robustness_sweep(cfg: DictConfig, policy: Callable, progress: Callable[[str], None] | None = None
                     ) -> list[dict[str, Any]]:
    """One row per (perturbation, level): ``return`` (``eval.seconds``), ``success_rate``,
    ``crash_rate`` and ``final_position_error`` (``eval.sweep.seconds``)."""
    cfg = nominal(upgrade_config(cfg))
    seconds = float(cfg.eval.sweep.seconds)
    rows = []
    for kind in sweep_kinds(cfg):
        for level in cfg.eval.sweep.levels[kind]:
            c = cfg.copy()
            OmegaConf.set_struct(c, False)
            for key, value in perturbation_overrides(cfg, kind, level).items():
                OmegaConf.update(c, key, value, merge=False)
            ev = Evaluator(c.eval, partial(make_task, c), compile=bool(c.compile))
            short = ev.run(policy)
            long = ev.run(policy, seconds=seconds)
            row = {"perturbation": kind, "level": float(level), "return": short.mean_return,
                   "success_rate": long.success_rate, "crash_rate": long.crash_rate,
                   "final_position_error": long.final_position_error}
            rows.append(row)
            if progress is not None:
                progress(f"{kind} {float(level):g}: return {row['return']:.2f}, success {100 * row['success_rate']:.1f}%, "
                         f"crashes {100 * row['crash_rate']:.1f}%")
    return rows


def sweep_table(rows: list[Mapping[str, Any]], seconds: float) -> str:
    """The rows as a markdown table."""
    lines = [f"| perturbation | level | 3 s return | {seconds:g} s success | {seconds:g} s crashes |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['perturbation']} ({UNITS[r['perturbation']]}) | {r['level']:g} | {r['return']:.2f} | "
                     f"{100 * r['success_rate']:.1f}% | {100 * r['crash_rate']:.1f}% |")
    return "\n".join(lines)


def sweep_figure(rows: list[Mapping[str, Any]], title: str = "", seconds: float = 10.0):
    """Success rate (left axis) and return (right axis) against the level, one panel per perturbation."""
    kinds = list(dict.fromkeys(r["perturbation"] for r in rows))
    fig, axes = plt.subplots(1, len(kinds), figsize=(3.2 * len(kinds), 3.0), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        rs = [r for r in rows if r["perturbation"] == kind]
        x = [r["level"] for r in rs]
        ax.plot(x, [100 * r["success_rate"] for r in rs], "o-", color="tab:blue")
        ax.set_ylim(-5, 105)
        ax.set_xlabel(f"{kind} ({UNITS[kind]})")
        ax.tick_params(axis="y", colors="tab:blue")
        twin = ax.twinx()
        twin.plot(x, [r["return"] for r in rs], "s--", color="tab:red")
        twin.tick_params(axis="y", colors="tab:red")
    axes[0][0].set_ylabel(f"{seconds:g} s success (%)", color="tab:blue")
    twin.set_ylabel("3 s return", color="tab:red")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def compare_figure(runs: Mapping[str, list[Mapping[str, Any]]], title: str = "", seconds: float = 10.0):
    """Several policies' sweeps side by side: success rate against the level, one panel per
    perturbation, one line per policy (``runs[label] = rows``)."""
    kinds = list(dict.fromkeys(r["perturbation"] for rows in runs.values() for r in rows))
    fig, axes = plt.subplots(1, len(kinds), figsize=(2.6 * len(kinds), 2.8), squeeze=False, sharey=True)
    for ax, kind in zip(axes[0], kinds):
        for label, rows in runs.items():
            rs = [r for r in rows if r["perturbation"] == kind]
            if rs:
                ax.plot([r["level"] for r in rs], [100 * r["success_rate"] for r in rs], "o-", label=label)
        ax.set_xlabel(f"{kind} ({UNITS[kind]})")
        ax.set_ylim(-5, 105)
    axes[0][0].set_ylabel(f"{seconds:g} s success (%)")
    axes[0][0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
