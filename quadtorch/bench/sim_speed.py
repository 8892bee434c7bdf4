"""Simulation speed: steps per second of 150-step rollouts (paper, Table I).

    python -m quadtorch.bench.sim_speed --envs 1,10,100,1000,10000 \
        --modes sim,rollout,simple,full --device cpu --json speed.json

Modes:
  * ``sim``: the simulator alone under a constant hover command (no policy, no graph);
  * ``rollout``: the paper's 512x512 MLP policy in the loop, no gradients;
  * ``simple``: BPTT with surrogate gradients: rollout + backward pass of the mean return;
  * ``lagged``: the same with the lagged simple model (rate loop and rotor lag) backward;
  * ``full``: BPTT with autodiff through every 1 ms step of the full model;
  * ``policy``: the policy alone, 150 forward passes on one batch of observations (no simulator);
  * ``policy_grad``: the same plus the backward pass of their sum (what BPTT pays for the network).

The two policy modes measure the machine: where both are run, the table gains each cell as a
ratio to them (``sim`` and ``rollout`` to ``policy``; the BPTT modes to ``policy_grad``), which
compares across machines and days better than steps per second do.

``--loop block`` (default) runs ``sim`` and ``rollout`` as one call of ``TaskEnv.rollout`` (all
steps in one compiled loop, the policy inside: what a gradient-free rollout can cost);
``--loop step`` calls the step once per policy step, as PPO and the evaluator do. ``--bptt-loop``
is the BPTT modes' choice, BPTT's ``algo.loop``: ``step`` (``Stepper.window`` with one compiled
call per step, the policy inside), ``block`` (the window as one call, one compiled loop forward and
backward) or ``auto`` (default: each cell as BPTT's default trains it, ``block`` compiled on the CPU
at one or two environments, else ``step``; the JSON names the loop each cell ran);
``--bptt-chunk K`` with ``step`` runs K steps per compiled call, BPTT's ``algo.chunk``.

``--reference jax.json`` adds a table of each cell as a ratio to the same cell of the authors' JAX
code, timed on the same machine by ``scripts/jax_reference_speed.py`` (which writes that JSON).

Every cell runs the state task (27 observations, delay 0.03 s, domain randomisation on) with
the default config, after warm-up runs that trigger ``torch.compile``; the median of
``--repeats`` timed rollouts is reported. Peak memory is, on CUDA, ``max_memory_allocated``
above the memory held before the rollout and, on the CPU, the heap memory in use (glibc
``mallinfo2``: arena plus mmapped blocks) at the end of the forward pass — where the autograd
graph of a BPTT rollout is largest — above the memory in use before the rollout.
"""
from __future__ import annotations

if __name__ == "__main__":     # first: glibc reads the setting only at process start (quadtorch.launch)
    from quadtorch.launch import relaunch_with_tuned_malloc
    relaunch_with_tuned_malloc()

import argparse
import ctypes
import gc
import json
import math
import os
import platform
import statistics
import sys
import time

import torch

from quadtorch.algorithms.bptt import LOOPS, resolved_loop
from quadtorch.config import compose_task, resolve_device
from quadtorch.dynamics import native
from quadtorch.tasks.runner import TaskEnv, later_step_flags, one_call_refusal, with_requires_grad
from quadtorch.dynamics.model import DIFFERENTIABLE_MODES
from quadtorch.launch import tcache_in_effect
from quadtorch.policies import MLPPolicy

POLICY_MODES = ("policy", "policy_grad")
MODES = ("sim", "rollout", *DIFFERENTIABLE_MODES, *POLICY_MODES)
GRAD = {"sim": "none", "rollout": "none", "policy": "none", "policy_grad": "none",
        **{m: m for m in DIFFERENTIABLE_MODES}}
BLOCK_MODES = ("sim", "rollout")    # the gradient-free modes, which --loop block runs as one call
RATIO_TO = {"sim": "policy", "rollout": "policy", **{m: "policy_grad" for m in DIFFERENTIABLE_MODES}}


def machine_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}"
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    tcache = tcache_in_effect()      # quadtorch.launch: what the commands set at their start
    return f"{cpu}, {torch.get_num_threads()} threads, torch {torch.__version__}" + \
        (f", glibc tcache_count {tcache}" if tcache else "")


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def heap_in_use() -> int | None:
    """Bytes allocated through malloc and still in use (``uordblks + hblkhd``), or ``None``."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = _MallInfo2
    except (OSError, AttributeError):
        return None
    info = libc.mallinfo2()
    return int(info.uordblks + info.hblkhd)


class PeakMemory:
    """Memory growth (MB) between :meth:`start` and :meth:`mark` (CPU) or the CUDA peak."""

    def __init__(self, device: torch.device):
        self.device = device
        self.mb = float("nan")
        self.base = None

    def start(self) -> None:
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base = torch.cuda.memory_allocated(self.device)
        else:
            self.base = heap_in_use()

    def mark(self) -> None:
        """Called at the end of the forward pass of the rollout."""
        if self.base is None:
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.mb = (torch.cuda.max_memory_allocated(self.device) - self.base) / 2 ** 20
        else:
            now = heap_in_use()
            self.mb = max(now - self.base, 0) / 2 ** 20 if now is not None else float("nan")


def make_task(envs: int, mode: str, device: torch.device, dtype: torch.dtype, compile: bool, seed: int = 0,
              dynamic: bool = False) -> TaskEnv:
    """The hover task as a stateful batch, its step compiled here (the benchmark runs the loop)."""
    task = compose_task("hover", "state", num_envs=envs, grad=GRAD[mode], device=device, dtype=dtype)
    return TaskEnv(task, seed=seed, compile=compile, dynamic=dynamic)


def make_rollout(task: TaskEnv, policy: MLPPolicy | None, mode: str, steps: int, loop: str = "block",
                 chunk: int = 1):
    hover = task.u_hover.expand(task.num_envs, 4).clone()
    params = list(policy.parameters()) if policy is not None else []
    flags = None
    if mode in DIFFERENTIABLE_MODES:   # a window starts with a step output's grad flags
        flags = later_step_flags(task.task, task.state, policy, mode)

    def rollout(memory: PeakMemory | None = None) -> torch.Tensor:
        task.reset()
        obs = task.observe(task.state)
        ret = torch.zeros(task.num_envs, dtype=task.dtype, device=task.device)
        one_by_one = steps
        if loop == "block" and mode in BLOCK_MODES:     # all steps in one call (TaskEnv.rollout)
            _, record = task.rollout(steps, policy, None if policy is not None else hover)
            ret, one_by_one = record.reward, 0
        elif mode in DIFFERENTIABLE_MODES:   # BPTT's window (Stepper.window): one call, or one call per step
            start = with_requires_grad(task.state, flags)
            task.state, ret = task.stepper.window(start, steps, task.generator, policy, mode, one_call=loop == "block",
                                                  chunk=chunk)
            one_by_one = 0
        for _ in range(one_by_one):
            if mode in POLICY_MODES:           # the network alone, on the same observations
                ret = ret + policy(obs).sum(-1)
                continue
            out = task.step(hover if policy is None else policy(obs))
            ret = ret + out.reward
            obs = out.obs
        if memory is not None:
            memory.mark()
        if mode in DIFFERENTIABLE_MODES or mode == "policy_grad":
            (-ret.mean()).backward()
            for p in params:
                p.grad = None
        if task.device.type == "cuda":
            torch.cuda.synchronize(task.device)
        return ret.detach()             # each environment's return (or the policy's summed outputs)

    return rollout


def run_cell(envs: int, mode: str, device: torch.device, dtype: torch.dtype, steps: int, repeats: int,
             compile: bool, hidden: list[int], dynamic: bool = False, loop: str = "block", chunk: int = 1) -> dict:
    task = make_task(envs, mode, device, dtype, compile, dynamic=dynamic)
    policy = None
    if mode != "sim":
        policy = MLPPolicy(task.obs_dim, hidden, task.u_hover).to(device=device, dtype=dtype)
    if mode in DIFFERENTIABLE_MODES:     # the window's loop as BPTT resolves algo.loop
        loop = resolved_loop(loop, compile, device, envs, chunk, refused=one_call_refusal(task.task, mode) is not None)
    rollout = make_rollout(task, policy, mode, steps, loop, chunk)
    ctx = torch.no_grad() if mode in ("sim", "rollout", "policy") else torch.enable_grad()
    with ctx:
        t0 = time.perf_counter()
        rollout()                     # compile + warm-up
        warm = time.perf_counter() - t0
        times = []
        mem = float("nan")
        for i in range(repeats):
            if i == 0:
                pm = PeakMemory(device)
                pm.start()
                s = time.perf_counter()
                rollout(pm)
                times.append(time.perf_counter() - s)
                mem = pm.mb
            else:
                s = time.perf_counter()
                rollout()
                times.append(time.perf_counter() - s)
    t = statistics.median(times)
    return {"envs": envs, "mode": mode, "steps_per_s": envs * steps / t, "peak_mem_mb": mem,
            "rollout_s": t, "warmup_s": warm, "loop": loop}


def markdown_table(rows: list[dict], envs: list[int], modes: list[str], machine: str) -> str:
    by = {(r["envs"], r["mode"]): r for r in rows}
    lines = [f"Machine: {machine}", "",
             "| envs | " + " | ".join(f"{m} steps/s | {m} peak MB" for m in modes) + " |",
             "|---|" + "---|---|" * len(modes)]
    for n in envs:
        cells = []
        for m in modes:
            r = by.get((n, m))
            if r is None:
                cells += ["—", "—"]
            elif "error" in r:
                cells += [r["error"], "—"]
            else:
                cells += [f"{r['steps_per_s']:,.0f}", f"{r['peak_mem_mb']:,.1f}"]
        lines.append(f"| {n:,} | " + " | ".join(cells) + " |")
    ratios = ratio_table(rows, envs, modes)
    return "\n".join(lines) + ("" if ratios is None else "\n\n" + ratios)


def _ratios(title: str, envs: list[int], cols: list[str], top: dict, bottom) -> str:
    """A table of ``top[(envs, mode)] / bottom(envs, mode)`` per size and mode, a dash where either is missing."""
    lines = [title, "", "| envs | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for n in envs:
        cells = []
        for m in cols:
            a, b = top.get((n, m)), bottom(n, m)
            cells.append("—" if not a or not b else f"{a / b:.2f}")
        lines.append(f"| {n:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ratio_table(rows: list[dict], envs: list[int], modes: list[str]) -> str | None:
    """Each cell's steps per second over the policy mode's at the same size (``RATIO_TO``), or
    ``None`` when no policy mode ran."""
    by = {(r["envs"], r["mode"]): r.get("steps_per_s") for r in rows}
    cols = [m for m in modes if m in RATIO_TO and RATIO_TO[m] in modes]
    if not cols:
        return None
    return _ratios("Ratio to the policy alone (sim, rollout: to `policy`; BPTT modes: to `policy_grad`):", envs, cols,
                   by, lambda n, m: by.get((n, RATIO_TO[m])))


def load_reference(path: str) -> dict[tuple[int, str], float]:
    """Steps per second per ``(envs, mode)`` of another code's run on this machine: the JSON that
    ``scripts/jax_reference_speed.py`` writes (``{"<envs>/<mode>": {"steps_per_s": ...}, ...}``)."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except ValueError as e:                      # not JSON, not UTF-8
        raise ValueError(f"--reference {path!r}: not a JSON file ({e})") from None
    cells = {}
    for key, value in data.items() if isinstance(data, dict) else ():
        envs, _, mode = key.partition("/")
        sps = value.get("steps_per_s") if isinstance(value, dict) else None
        if envs.isdigit() and isinstance(sps, (int, float)) and not isinstance(sps, bool) and math.isfinite(sps) \
                and sps > 0:
            cells[(int(envs), mode)] = float(sps)
    if not cells:
        raise ValueError(f"--reference {path!r}: no cells; expected the JSON of one run of "
                         'scripts/jax_reference_speed.py, {"<envs>/<mode>": {"steps_per_s": <positive>}, ...}')
    return cells


def reference_table(rows: list[dict], envs: list[int], modes: list[str], reference: dict[tuple[int, str], float],
                    name: str) -> str | None:
    """Each cell's steps per second over the reference's at the same size and mode, ``None`` when
    the reference has none of the modes run."""
    by = {(r["envs"], r["mode"]): r.get("steps_per_s") for r in rows}
    cols = [m for m in modes if any(k[1] == m for k in reference)]
    if not cols:
        return None
    return _ratios(f"Ratio to the reference ({name}; above 1: faster than it):", envs, cols, by,
                   lambda n, m: reference.get((n, m)))


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", default="1,10,100,1000,10000", help="comma-separated environment counts")
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {MODES}")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--steps", type=int, default=150, help="policy steps per rollout")
    ap.add_argument("--repeats", type=int, default=3, help="timed rollouts per cell (median reported)")
    ap.add_argument("--hidden", default="512,512", help="hidden layer widths of the policy")
    ap.add_argument("--no-compile", dest="compile", action="store_false", help="run eagerly (no torch.compile)")
    ap.add_argument("--dynamic", action="store_true",
                    help="compile one kernel for all batch sizes (fewer compilations, same code path)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--loop", default="block", choices=("block", "step"),
                    help="sim and rollout: all steps as one call (Stepper.rollout, one compiled loop) or one call "
                         "per step (Stepper.step, what PPO and the evaluator run)")
    ap.add_argument("--bptt-loop", default="auto", choices=LOOPS,
                    help="the BPTT modes: one call per step, the window as one call (Stepper.window, BPTT's "
                         "algo.loop=block) or, as BPTT's default algo.loop=auto, the window as one call compiled on "
                         "the CPU at one or two environments, else one call per step")
    ap.add_argument("--bptt-chunk", type=int, default=1,
                    help="with --bptt-loop step: policy steps per compiled call (BPTT's algo.chunk; 1: one per step)")
    ap.add_argument("--native", default="auto", choices=("auto", "true", "false"),
                    help="the full model's gradient-free intervals in the C++ kernel (the config key native)")
    ap.add_argument("--products", default="auto", choices=native.PRODUCTS,
                    help="the policy op's matrix products in BPTT's compiled step and, with oneDNN's, the one-call "
                         "rollout (the config key products)")
    ap.add_argument("--reference", default=None,
                    help="the JSON of one run of scripts/jax_reference_speed.py (the authors' JAX code on this "
                         "machine): also print each cell as a ratio to it")
    args = ap.parse_args(argv)
    reference = None
    if args.reference:
        try:
            reference = load_reference(args.reference)
        except (OSError, ValueError) as e:
            ap.error(str(e) if isinstance(e, ValueError) else f"--reference: {e}")    # ValueErrors name it
    if args.threads:
        torch.set_num_threads(args.threads)
    native.use(native.from_config(args.native))
    native.use_products(args.products)
    device = resolve_device(args.device)
    dtype = torch.float32 if args.dtype == "float32" else torch.float64
    envs = [int(x) for x in args.envs.split(",") if x]
    modes = [m for m in args.modes.split(",") if m]
    for m in modes:
        if m not in MODES:
            ap.error(f"--modes: unknown mode {m!r}; choose from {MODES}")
    hidden = [int(x) for x in args.hidden.split(",") if x]
    if args.bptt_chunk < 1 or (args.bptt_chunk > 1 and args.bptt_loop == "block"):
        ap.error(f"--bptt-chunk: at least 1, and above 1 only with --bptt-loop step or auto, got {args.bptt_chunk}")
    machine = machine_description(device)
    rows = []

    def cell_loop(mode: str) -> str:
        return args.loop if mode in BLOCK_MODES else args.bptt_loop if mode in DIFFERENTIABLE_MODES else "step"

    def cell_chunk(mode: str) -> int:
        return args.bptt_chunk if mode in DIFFERENTIABLE_MODES else 1

    for n in envs:
        for m in modes:
            try:
                r = run_cell(n, m, device, dtype, args.steps, args.repeats, args.compile, hidden, args.dynamic,
                             cell_loop(m), cell_chunk(m))
            except (torch.OutOfMemoryError, MemoryError, RuntimeError) as e:  # noqa: PERF203
                if "memory" not in str(e).lower() and not isinstance(e, (torch.OutOfMemoryError, MemoryError)):
                    raise
                r = {"envs": n, "mode": m, "steps_per_s": None, "peak_mem_mb": None, "error": "out of memory"}
            rows.append(r)
            if "error" in r:
                print(f"envs={n:>6} {m:>8}: out of memory", file=sys.stderr, flush=True)
            else:
                print(f"envs={n:>6} {m:>8}: {r['steps_per_s']:>12,.0f} steps/s  peak {r['peak_mem_mb']:>9,.1f} MB"
                      f"  (warm-up {r['warmup_s']:.1f} s)", file=sys.stderr, flush=True)
            gc.collect()
    print(markdown_table(rows, envs, modes, machine))
    table = None if reference is None else reference_table(rows, envs, modes, reference, args.reference)
    if table is not None:
        print("\n" + table)
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump([dict(r, machine=machine, compile=args.compile, native=native.mode(),
                            products=native.resolved_products(native.products()), steps=args.steps,
                            tcache_count=tcache_in_effect(),
                            loop=r.get("loop", cell_loop(r["mode"])),
                            chunk=cell_chunk(r["mode"]))
                       for r in rows], f, indent=2)
        os.replace(tmp, args.json)
    return rows


if __name__ == "__main__":
    main()
