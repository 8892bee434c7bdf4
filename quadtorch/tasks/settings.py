"""Reading a block of numeric settings (``task.noise``, ``task.wind``) into a frozen dataclass."""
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
