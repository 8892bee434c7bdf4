"""Command delay: which past command acts during which part of a control interval."""
from __future__ import annotations

from dataclasses import dataclass

from quadtorch.errors import ConfigError


@dataclass(frozen=True)
class DelaySchedule:
    """A control interval split into sub-intervals, each under one delayed command.

    ``lags[k]`` is how many policy steps back the command of sub-interval ``k`` was issued
    (0 = the action of this step); ``substeps[k]`` how many integration steps it lasts.
    """

    lags: tuple[int, ...]
    substeps: tuple[int, ...]
    sim_dt: float

    @property
    def durations(self) -> tuple[float, ...]:
        return tuple(n * self.sim_dt for n in self.substeps)

    @property
    def history(self) -> int:
        """Number of past commands (this step's included) that must be kept."""
        return max(self.lags) + 1


def _as_int_ratio(value: float, unit: float, key: str) -> int:
    ratio = value / unit
    n = round(ratio)
    if abs(ratio - n) > 1e-6:
        raise ConfigError(key, f"{value} s is not a multiple of the integration step {unit} s")
    return n


def delay_schedule(delay: float, dt: float, sim_dt: float, key: str = "task.delay") -> DelaySchedule:
    """Split a policy step ``dt`` for a command delay ``delay`` (both in seconds).

    A command issued at ``t`` acts from ``t + delay``. With ``delay = n dt + r`` (``0 <= r < dt``)
    the first ``r`` seconds of ``[t, t + dt)`` run on the command issued ``n + 1`` steps back and
    the remaining ``dt - r`` seconds on the one issued ``n`` steps back.
    """
    if delay is None or delay < 0:
        raise ConfigError(key, f"must be a non-negative number of seconds, got {delay!r}")
    steps = _as_int_ratio(dt, sim_dt, "task.dt")
    if steps < 1:
        raise ConfigError("task.sim_dt", f"must not exceed task.dt ({sim_dt} > {dt})")
    delay_sub = _as_int_ratio(delay, sim_dt, key)
    n, r = divmod(delay_sub, steps)
    if r == 0:
        return DelaySchedule((n,), (steps,), sim_dt)
    return DelaySchedule((n + 1, n), (r, steps - r), sim_dt)
