"""Cost of one BPTT training iteration per gradient mode, and the policy's share of it.

    python -m quadtorch.bench.iteration_cost                       # the gradient ablation's setting
    python -m quadtorch.bench.iteration_cost --hidden 512,512 --hidden linear --iterations 12
    python -m quadtorch.bench.iteration_cost -- device=cuda num_envs=1000

One iteration is what ``train.py`` runs: a 150-step rollout of every environment, the backward
pass of the mean return, gradient clipping and the Adam step (:meth:`BPTT.train_iteration`).
For each policy width, one BPTT instance per mode starts from the same parameters; the modes
take turns in blocks of consecutive iterations (``--block`` timed ones after one untimed, see
:func:`measure`), so that a machine that speeds up or slows down during the measurement shifts
every mode alike; the median and the minimum over ``--iterations`` are reported with the full
mode's time over each mode's.

Running the same modes with a linear policy (``--hidden linear``, no hidden layer) leaves the
simulator, its gradients and the per-step overhead: the difference to the paper's 512x512 MLP
is what the policy's forward and backward products cost, which every mode pays alike. Anything
after ``--`` is a Hydra override of the training config (``conf/config.yaml``).
"""
from __future__ import annotations

if __name__ == "__main__":     # first: glibc reads the setting only at process start (quadtorch.launch)
    from quadtorch.launch import relaunch_with_tuned_malloc
    relaunch_with_tuned_malloc()

import argparse
import statistics
import time
from typing import Sequence

import torch

from quadtorch.dynamics.model import DIFFERENTIABLE_MODES


def ablation_setting() -> list[str]:
    """The gradient ablation's training setting (``conf/experiment/ablation_gradient.yaml``, its scale's
    ``common`` overrides: state task, 100 envs, no switch to full gradients), the default here."""
    from quadtorch.bench.common import scale_overrides
    from quadtorch.config import load_config

    return ["progress=false", *scale_overrides(load_config(config_name="experiment/ablation_gradient"), "common")]


def parse_hidden(text: str) -> list[int]:
    """``"512,512"`` -> ``[512, 512]``; ``"linear"`` (or empty) -> ``[]``."""
    text = text.strip()
    if text in ("", "linear", "none"):
        return []
    return [int(x) for x in text.split(",") if x]


def hidden_label(hidden: Sequence[int]) -> str:
    return "x".join(str(h) for h in hidden) if hidden else "linear"


def measure(overrides: Sequence[str], modes: Sequence[str], hidden: Sequence[int], iterations: int,
            warmup_iterations: int = 2, seed: int = 0, block: int = 4) -> dict[str, dict[str, float]]:
    """Seconds per BPTT iteration of every mode for one policy width, ``iterations`` timed per mode,
    with ``conf/config.yaml`` + ``overrides``.

    The modes take turns in blocks of ``block`` consecutive iterations (``A A A A B B B B C C C C A
    ...``), so that drift of the machine's speed reaches every mode alike, while each mode runs
    back to back as in a training run. The first iteration of a block is not timed: right after
    another mode's iteration a mode runs measurably slower (simple, 100 envs, 2 CPU cores: 0.52 s
    in one-iteration turns with the other modes against 0.45 s alone), an effect of the heap and
    caches the other mode leaves behind that no single-mode training run has.
    """
    from quadtorch.bench.common import make_bptt

    bad = [m for m in modes if m not in DIFFERENTIABLE_MODES]
    if bad or not modes:
        raise ValueError(f"modes must be a non-empty subset of {DIFFERENTIABLE_MODES}, got {list(modes)}")
    if iterations < 1 or block < 1:
        raise ValueError(f"iterations and block must be positive, got {iterations} and {block}")
    algos = {}
    for mode in modes:
        algo = make_bptt([*overrides, f"policy.hidden=[{','.join(str(h) for h in hidden)}]"], mode, seed)
        if algo.cfg.get("threads") is not None:
            torch.set_num_threads(int(algo.cfg.threads))
        algo.warmup()                            # compiles the step for this mode
        for i in range(warmup_iterations):
            algo.train_iteration(i)
        algos[mode] = algo
    times: dict[str, list[float]] = {m: [] for m in modes}
    count = {m: warmup_iterations for m in modes}
    while any(len(t) < iterations for t in times.values()):
        for mode, algo in algos.items():
            algo.train_iteration(count[mode])    # first of the block: untimed
            count[mode] += 1
            for _ in range(min(block, iterations - len(times[mode]))):
                t0 = time.perf_counter()
                algo.train_iteration(count[mode])
                times[mode].append(time.perf_counter() - t0)
                count[mode] += 1
    res = {m: {"median_s": statistics.median(t), "min_s": min(t)} for m, t in times.items()}
    if "full" in res:
        for m in res:
            res[m]["full_over_this"] = res["full"]["median_s"] / res[m]["median_s"]
    return res


def markdown(results: dict[str, dict[str, dict[str, float]]], modes: Sequence[str], envs: int, machine: str) -> str:
    lines = [f"BPTT iteration cost, {envs} envs, modes in turns of consecutive iterations (median, min) — {machine}", "",
             "| policy | " + " | ".join(f"{m} s / it" for m in modes)
             + ("".join(f" | full / {m}" for m in modes if m != "full") if "full" in modes else "") + " |",
             "|---|" + "---|" * (len(modes) + (len(modes) - 1 if "full" in modes else 0))]
    for label, res in results.items():
        cells = [f"{res[m]['median_s']:.3f} ({res[m]['min_s']:.3f})" for m in modes]
        if "full" in modes:
            cells += [f"{res[m]['full_over_this']:.2f}x" for m in modes if m != "full"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run(overrides: Sequence[str], modes: Sequence[str], hiddens: Sequence[Sequence[int]], iterations: int,
        warmup_iterations: int = 2, block: int = 4) -> dict:
    from quadtorch.bench.sim_speed import machine_description
    from quadtorch.config import load_config, resolve_device

    overrides = [*ablation_setting(), *overrides]
    cfg = load_config(overrides)
    machine = machine_description(resolve_device(cfg.device))
    results = {hidden_label(h): measure(overrides, modes, h, iterations, warmup_iterations, block=block)
               for h in hiddens}
    return {"machine": machine, "envs": int(cfg.num_envs), "modes": list(modes), "iterations": iterations, "block": block,
            "results": results, "table": markdown(results, modes, int(cfg.num_envs), machine)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", default=",".join(DIFFERENTIABLE_MODES), help=f"subset of {DIFFERENTIABLE_MODES}")
    ap.add_argument("--hidden", action="append", default=None,
                    help="policy hidden widths, e.g. 512,512 or linear; repeat for several (default: 512,512 and linear)")
    ap.add_argument("--iterations", type=int, default=10, help="timed iterations per mode")
    ap.add_argument("--warmup-iterations", type=int, default=2, help="untimed iterations after compilation")
    ap.add_argument("--block", type=int, default=4, help="timed consecutive iterations per turn of a mode")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the training config (after --)")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    for m in modes:
        if m not in DIFFERENTIABLE_MODES:
            ap.error(f"--modes: unknown mode {m!r}; choose from {DIFFERENTIABLE_MODES}")
    if args.iterations < 1 or args.block < 1:
        ap.error("--iterations and --block must be positive")
    hiddens = [parse_hidden(h) for h in (args.hidden or ["512,512", "linear"])]
    out = run(args.overrides, modes, hiddens, args.iterations, args.warmup_iterations, args.block)
    print(out["table"])
    if args.json:
        from quadtorch.bench.common import write_json
        write_json(args.json, {k: v for k, v in out.items() if k != "table"})
    return out


if __name__ == "__main__":
    main()
