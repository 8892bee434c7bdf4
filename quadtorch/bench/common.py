"""Helpers shared by the experiment scripts: run trainings in-process, collect curves, plot."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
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
