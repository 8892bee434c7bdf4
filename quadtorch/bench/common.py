"""Helpers shared by the experiment scripts: run trainings in-process, collect curves, plot."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from quadtorch.config import load_config


def run_training(overrides: Sequence[str], out_dir: str | Path) -> dict[str, Any]:
    """Train with ``conf/config.yaml`` + ``overrides``; returns ``{"summary", "curve", "out"}``.

    A finished run (``summary.json`` present) is read back instead of retrained, so an
    interrupted experiment continues where it stopped.
    """
    from quadtorch.training import Run

    out = Path(out_dir)
    done = out / "summary.json"
    if done.is_file() and (out / "curve.json").is_file():
        return {"summary": json.loads(done.read_text()), "curve": json.loads((out / "curve.json").read_text()),
                "out": str(out)}
    cfg = load_config(list(overrides))
    run = Run(cfg, out)
    summary = run.train()
    (out / "curve.json").write_text(json.dumps(run.curve))
    (out / "overrides.json").write_text(json.dumps(list(overrides)))
    return {"summary": summary, "curve": run.curve, "out": str(out)}


def make_bptt(overrides: Sequence[str], mode: str, seed: int):
    """A :class:`~quadtorch.algorithms.bptt.BPTT` on its own task for gradient mode ``mode``, built from
    ``conf/config.yaml`` + ``overrides``; the policy's initial parameters depend on ``seed`` only, so
    every mode of one seed starts from the same policy."""
    from quadtorch.algorithms.bptt import BPTT
    from quadtorch.config import make_task
    from quadtorch.training import build_policy

    cfg = load_config([*overrides, f"algo.grad={mode}", f"seed={seed}"])
    task = make_task(cfg, grad=mode)
    torch.manual_seed(seed)
    return BPTT(cfg, task, build_policy(cfg, task))


def as_list(x) -> list[str]:
    if x is None:
        return []
    if isinstance(x, (list, tuple)) or OmegaConf.is_list(x):
        return [str(v) for v in x]
    return [str(x)]


def scale_overrides(cfg: DictConfig, *path: str) -> list[str]:
    """Overrides listed under ``cfg.scales.<scale>.<path...>`` (missing levels give ``[]``)."""
    node = cfg.scales[cfg.scale]
    for p in path:
        if node is None or p not in node:
            return []
        node = node[p]
    return as_list(node)


def curve_xy(curve: list[dict], x: str) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([float(r[x]) for r in curve]), np.array([float(r["eval_return"]) for r in curve]))


def write_json(path: str | Path, data: Any) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float))
    os.replace(tmp, path)


def paired_curves_figure(runs: dict[str, list[dict]], colors: dict[str, str], axes_spec: Sequence[tuple[str, str]],
                         title: str, path: str | Path, targets: Sequence[float] = (-15, -11, -7, -5.3),
                         floor: float = -25.0) -> None:
    """One panel per ``(curve key, axis label)`` in ``axes_spec``, every run of every method drawn."""
    import matplotlib.pyplot as plt
    from quadtorch.evaluation.plots import save_figure

    fig, axes = plt.subplots(1, len(axes_spec), figsize=(6 * len(axes_spec), 4.2), squeeze=False)
    for name, method_runs in runs.items():
        for i, r in enumerate(method_runs):
            for ax, (x, _) in zip(axes[0], axes_spec):
                xs, ys = curve_xy(r["curve"], x)
                ax.plot(xs, ys, color=colors[name], alpha=0.85, label=name if i == 0 else None)
    for ax, (_, label) in zip(axes[0], axes_spec):
        for t in targets:
            ax.axhline(t, color="gray", lw=0.6, ls=":")
        ax.set_xlabel(label); ax.set_ylabel("evaluation return"); ax.grid(alpha=0.3); ax.legend()
        ax.set_ylim(bottom=max(ax.get_ylim()[0], floor))
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, str(path))


def write_table(out: str | Path, text: str) -> None:
    """``out/table.md`` and the same text on stdout."""
    Path(out, "table.md").write_text(text.rstrip("\n") + "\n")
    print(text)


def publish_figures(out: str | Path, figures: dict[str, tuple[str, Any]], texts: dict[str, str] | None = None,
                    writer=None) -> None:
    """Log ``figures`` (``tag -> (png name, figure)``) and ``texts`` (``tag -> text``) to TensorBoard
    (``writer``, or one on ``out/tb``), then save every figure as ``out/<png name>``."""
    from torch.utils.tensorboard import SummaryWriter

    from quadtorch.evaluation.plots import save_figure

    w = writer if writer is not None else SummaryWriter(str(Path(out, "tb")))
    for tag, (_, fig) in figures.items():
        w.add_figure(tag, fig, close=False)
    for tag, text in (texts or {}).items():
        w.add_text(tag, text)
    w.close()
    for png, fig in figures.values():
        save_figure(fig, str(Path(out, png)))
