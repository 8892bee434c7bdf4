"""What a command of quadtorch sets before its interpreter starts: glibc's per-thread cache of freed
memory blocks (its *tcache*).

A compiled loop at a few environments allocates and frees a few hundred small blocks per step:
tensor handles and buffers of inductor's generated code. glibc keeps only 7 freed blocks of each
size for quick reuse, and the rest goes through its general free lists, slower by far. With more
blocks kept (``glibc.malloc.tcache_count``) they are reused at once. glibc reads this setting only when a process starts (the ``GLIBC_TUNABLES`` environment
variable), so the commands (``train.py``, ``python -m quadtorch.evaluate``, the speed benchmarks)
call :func:`relaunch_with_tuned_malloc` first: where the setting is not in the environment yet,
it runs the same command again, at once, with the setting added (``os.execve``: same process id,
same arguments; nothing has run yet). docs/benchmarks.md has what it changes ("Levers measured in
session 35").

``QUADTORCH_TCACHE_COUNT`` chooses the count (1 to 65535; default :data:`DEFAULT_TCACHE_COUNT`),
or ``off`` for glibc's own. A ``glibc.malloc.tcache_count`` already in ``GLIBC_TUNABLES`` is kept
as it is. Code that imports quadtorch as a library is not relaunched: set the variable before
starting Python (``GLIBC_TUNABLES=glibc.malloc.tcache_count=1024 python my_script.py``).

This module imports nothing but the standard library, so that a command can call it before torch loads.
"""
from __future__ import annotations

import os
import sys

ENV = "QUADTORCH_TCACHE_COUNT"
TUNABLE = "glibc.malloc.tcache_count"
# glibc's largest cached block is 1,032 bytes, in 64 size classes: at most about 34 MB per thread held
DEFAULT_TCACHE_COUNT = 1024
MAX_TCACHE_COUNT = 65535        # glibc's limit (a 16-bit count)
_RELAUNCHED = "QUADTORCH_RELAUNCHED"     # set in the relaunched process: never a second time
_FIRST_GLIBC_WITH_TCACHE = (2, 26)


def glibc_version() -> tuple[int, int] | None:
    """The C library's version where it is glibc, else ``None`` (musl, macOS, Windows)."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()
        major, minor = version.split(".")[:2]
        return (int(major), int(minor)) if name == "glibc" else None
    except (AttributeError, ValueError, OSError):
        return None


def tcache_count(environ: dict[str, str]) -> int | None:
    """The count :data:`ENV` asks for (``None``: ``off``); a bad value raises naming the variable."""
    value = environ.get(ENV, "").strip()
    if not value:
        return DEFAULT_TCACHE_COUNT
    if value.lower() == "off":
        return None
    try:
        count = int(value)
    except ValueError:
        count = 0
    if not 1 <= count <= MAX_TCACHE_COUNT:
        raise ValueError(f"{ENV}: a whole number from 1 to {MAX_TCACHE_COUNT}, or off, got {value!r}")
    return count


def _tunable(tunables: str) -> str | None:
    """The value ``GLIBC_TUNABLES`` (``name=value`` items joined by ``:``) gives the tcache count, or ``None``."""
    for item in tunables.split(":"):
        name, _, value = item.partition("=")
        if name == TUNABLE:
            return value
    return None


def tcache_in_effect(environ: dict[str, str] | None = None) -> int | None:
    """The count ``GLIBC_TUNABLES`` sets in ``environ`` (default: this process's, which glibc read at
    its start), ``None`` where it sets none (glibc's default, 7)."""
    value = _tunable((os.environ if environ is None else environ).get("GLIBC_TUNABLES", ""))
    return int(value) if value is not None and value.isdigit() else None


def tuned_environ(environ: dict[str, str]) -> dict[str, str] | None:
    """``environ`` with the tcache count added to ``GLIBC_TUNABLES``, or ``None`` where nothing is to
    change (``off``, or a count already set there)."""
    count = tcache_count(environ)
    tunables = environ.get("GLIBC_TUNABLES", "")
    if count is None or _tunable(tunables) is not None:
        return None
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{TUNABLE}={count}" if tunables else f"{TUNABLE}={count}"
    return env


def relaunch_with_tuned_malloc() -> None:
    """Run this command again with the tcache count set, where glibc runs it and the count is not set
    yet; else return at once. Call it before anything else runs: the process is replaced."""
    if os.environ.get(_RELAUNCHED) or (glibc_version() or (0, 0)) < _FIRST_GLIBC_WITH_TCACHE:
        return
    argv = list(getattr(sys, "orig_argv", None) or [])
    # a script on standard input cannot be read twice; a frozen or embedded interpreter has no command
    if len(argv) < 2 or argv[1] == "-" or not sys.executable:
        return
    env = tuned_environ(dict(os.environ))
    if env is None:
        return
    env[_RELAUNCHED] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *argv[1:]], env)
    except OSError:      # the same command, untuned
        return
