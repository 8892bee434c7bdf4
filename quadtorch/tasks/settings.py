"""Reading numeric settings: a block (``task.noise``, ``task.wind``) into a frozen dataclass, a list
of numbers, a ``[low, high]`` range."""
from __future__ import annotations

import math
from typing import Any, Mapping

from quadtorch.errors import ConfigError


def read_settings(cls, cfg: Mapping[str, Any] | None, prefix: str, signed: tuple[str, ...] = ()):
    """``cls(**values)`` from ``cfg``: every field a finite number, at least 0 unless in ``signed``;
    a missing key takes the field's default (``cfg`` ``None``: all of them, as configs stored
    before the block existed); unknown keys and bad values are refused naming ``prefix.key``."""
    if cfg is None:
        return cls()
    known = set(cls.__dataclass_fields__)
    for key in cfg:
        if key not in known:
            raise ConfigError(f"{prefix}.{key}", f"unknown setting; known: {sorted(known)}")
    values = {}
    for key in known:
        v = cfg.get(key, getattr(cls, key))
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ConfigError(f"{prefix}.{key}", f"must be a finite number, got {v!r}")
        if key not in signed and float(v) < 0:
            raise ConfigError(f"{prefix}.{key}", f"must be >= 0, got {v!r}")
        values[key] = float(v)
    return cls(**values)


def read_floats(cfg: Mapping[str, Any], key: str, length: int, prefix: str = "task") -> list[float]:
    """``cfg[key]`` as a list of ``length`` finite numbers, else a :class:`ConfigError` naming ``prefix.key``."""
    try:
        vals = [float(x) for x in cfg[key]]
        if any(isinstance(x, bool) for x in cfg[key]) or not all(math.isfinite(v) for v in vals):
            raise ValueError
    except (TypeError, KeyError, ValueError):
        raise ConfigError(f"{prefix}.{key}", f"must be a list of {length} numbers, got {cfg.get(key)!r}") from None
    if len(vals) != length:
        raise ConfigError(f"{prefix}.{key}", f"must have {length} entries, got {len(vals)}")
    return vals


def read_range(cfg: Mapping[str, Any], key: str, prefix: str) -> tuple[float, float]:
    """``cfg[key]`` as ``(low, high)`` with ``0 <= low <= high``, else a :class:`ConfigError` naming ``prefix.key``."""
    lo, hi = read_floats(cfg, key, 2, prefix)
    if not 0 <= lo <= hi:
        raise ConfigError(f"{prefix}.{key}", f"must be [low, high] with 0 <= low <= high, got {[lo, hi]}")
    return lo, hi
