"""Time and samples to reward targets, from evaluation curves."""
from __future__ import annotations

import math
from typing import Iterable, Mapping, Sequence

TARGETS = (-15.0, -11.0, -7.0, -5.3)


def first_crossing(curve: Sequence[Mapping[str, float]], target: float) -> dict[str, float] | None:
    """The first evaluation whose return reaches ``target`` (``>=``), as ``{env_steps, wall_time_s,
    iteration}``; ``None`` when no evaluation does. Later drops below the target do not matter."""
    for row in curve:
        r = float(row["eval_return"])
        if not math.isnan(r) and r >= target:
            return {"env_steps": float(row["env_steps"]), "wall_time_s": float(row["wall_time_s"]),
                    "iteration": float(row["iteration"])}
    return None


def crossings(curves: Iterable[Sequence[Mapping[str, float]]], targets: Sequence[float] = TARGETS) -> dict:
    """Per target: the crossing of every curve (seed) and their mean over seeds that reached it.

    ``reached`` counts the seeds that reached the target; the means are ``None`` unless all did
    (a target reached by only some seeds is reported as such, not averaged)."""
    curves = list(curves)
    out = {}
    for t in targets:
        per = [first_crossing(c, t) for c in curves]
        ok = [p for p in per if p is not None]
        all_ok = len(ok) == len(per) and per
        out[t] = {
            "reached": len(ok), "seeds": len(per), "per_seed": per,
            "env_steps": sum(p["env_steps"] for p in ok) / len(ok) if all_ok else None,
            "wall_time_s": sum(p["wall_time_s"] for p in ok) / len(ok) if all_ok else None,
        }
    return out


def fmt_samples(x: float | None, reached: int = 0, seeds: int = 0) -> str:
    if x is None:
        return "never" if reached == 0 else f"{reached}/{seeds} seeds"
    return f"{x / 1e6:.2f}"


def fmt_time(x: float | None, reached: int = 0, seeds: int = 0) -> str:
    if x is None:
        return "never" if reached == 0 else f"{reached}/{seeds} seeds"
    m, s = divmod(x, 60.0)
    return f"{int(m)}:{s:04.1f}"


def paper_table(results: Mapping[str, Mapping[float, dict]], targets: Sequence[float] = TARGETS,
                algos: Sequence[str] = ("ppo", "bptt")) -> str:
    """Markdown table in the paper's layout: samples [millions] and time [min:s] per algorithm."""
    head = "| reward target | " + " | ".join(f"{a.upper()} samples [M]" for a in algos) + " | " + \
        " | ".join(f"{a.upper()} time [min:s]" for a in algos) + " |"
    lines = [head, "|---|" + "---|" * (2 * len(algos))]
    for t in targets:
        cells = [fmt_samples(results[a][t]["env_steps"], results[a][t]["reached"], results[a][t]["seeds"]) for a in algos]
        cells += [fmt_time(results[a][t]["wall_time_s"], results[a][t]["reached"], results[a][t]["seeds"]) for a in algos]
        lines.append(f"| {t:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
