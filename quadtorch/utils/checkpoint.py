"""Checkpoint files: written atomically, read back only when their integrity check holds.

A checkpoint is a ``torch.save`` of ``{"format", "version", "sha256", "payload"}`` where
``payload`` is the ``torch.save`` bytes of the run's state and ``sha256`` their digest. A file cut
short, emptied, altered inside a tensor or that is no checkpoint at all is refused with a
:class:`ConfigError` naming the file, instead of a raw unpickling error or, worse, garbage weights.
"""
from __future__ import annotations

import hashlib
import io
import os
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable

import torch

from quadtorch.errors import ConfigError

FORMAT = "quadtorch-checkpoint"
VERSION = 1


def tmp_name(path: Path) -> Path:
    """The temporary file a write of ``path`` goes through (this process's own)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_atomic(path: str | Path, write: Callable[[Path], None]) -> Path:
    """``write(tmp)`` to this process's temporary file beside ``path`` (``.<stem>.<pid>.tmp<suffix>``: the
    suffix kept for writers that choose their format by it), then renamed over ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` to ``path`` atomically: a temporary file in the same folder, flushed to
    disk, then renamed over ``path`` (a kill leaves the old file or the new one, never half)."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    tmp = tmp_name(path)
    try:
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, "version": VERSION, "sha256": hashlib.sha256(data).hexdigest(),
                        "payload": data}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def remove_stray_tmp(folder: str | Path) -> list[Path]:
    """Delete temporary files that killed writes left in ``folder`` (call it holding the folder's lock)."""
    removed = []
    for p in [*Path(folder).glob(".*.tmp"), *Path(folder).glob(".*.tmp.*")]:
        p.unlink(missing_ok=True)
        removed.append(p)
    for p in Path(folder).glob("*.tmp"):       # curve.csv.tmp, summary.json.tmp and older checkpoints' <name>.tmp
        p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _is_torchscript(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.split("/", 1)[-1].startswith("code/") for n in z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def load_checkpoint(path: str | Path, key: str = "resume", map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The payload of the checkpoint at ``path``; anything else is refused naming ``key`` and the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(key, f"no checkpoint at {str(path)!r}")
    if path.stat().st_size == 0:
        raise ConfigError(key, f"{str(path)!r} is empty (a write that never finished?); use an earlier checkpoint")
    if _is_torchscript(path):
        raise ConfigError(key, f"{str(path)!r} is an exported policy, not a training checkpoint; give the run's "
                               f"checkpoint.pt (an exported policy is flown by `python -m quadtorch.evaluate policy=PATH`)")
    try:
        outer = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for damaged archives
        try:                # a checkpoint of an earlier quadtorch holds more than tensors
            outer = torch.load(str(path), map_location=map_location, weights_only=False)
        except Exception:
            raise ConfigError(key, f"{str(path)!r} is not a readable checkpoint (damaged or cut short: "
                                   f"{type(e).__name__}); use an earlier checkpoint") from None
    if isinstance(outer, dict) and outer.get("format") == FORMAT:
        data = outer.get("payload")
        if not isinstance(data, bytes) or hashlib.sha256(data).hexdigest() != outer.get("sha256"):
            raise ConfigError(key, f"{str(path)!r} fails its integrity check (its bytes changed after it was "
                                   f"written); use an earlier checkpoint")
        if int(outer.get("version", 0)) > VERSION:
            raise ConfigError(key, f"{str(path)!r} has checkpoint version {outer['version']}, newer than this "
                                   f"quadtorch's {VERSION}")
        return torch.load(io.BytesIO(data), map_location=map_location, weights_only=False)
    if isinstance(outer, dict) and "algorithm" in outer and "config" in outer:
        warnings.warn(f"{path}: a checkpoint of an earlier quadtorch, without an integrity check", stacklevel=2)
        return torch.load(str(path), map_location=map_location, weights_only=False)
    raise ConfigError(key, f"{str(path)!r} is not a quadtorch checkpoint")
