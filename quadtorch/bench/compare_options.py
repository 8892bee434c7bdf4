"""Two sets of inductor options for a loop (one call, or a BPTT window's per-step graph), compiled in one
process and timed in turns.

On a machine whose speed wanders from one minute to the next (a shared VM), only variants timed
side by side compare. ``A`` and ``B`` each get their own task and policy (the same
seed) and their own compile of the loop; rounds alternate between them::

    python -m quadtorch.bench.compare_options --loop rollout --envs 1,4 \\
        --a '{"cpp_wrapper": true}' --b default

``default`` leaves the loop to the :class:`~quadtorch.tasks.runner.Stepper`, compiled with its own options
(for a one-call window on the CPU: both its graphs in inductor's C++ wrapper, the forward loop's written by
:mod:`quadtorch.utils.inductor_loops`, the backward with options of its own; a window given options has
them in both graphs through ``torch.compile``, in the Python wrapper unless they say ``cpp_wrapper``,
which torch 2.13 cannot generate for a window's forward loop).
``--loop``: ``rollout`` (the policy in the loop, no gradients: ``Stepper.rollout``), ``sim`` (the
same with the hover command), ``window`` (a BPTT window of gradient mode ``--grad``, forward and
backward, as one call: ``Stepper.window``, ``algo.loop=block``) or ``step-window`` (the same window
as one compiled call per step, what ``algo.loop=step`` trains), each call timed as ``sim_speed``
times it (the reset included). Prints steps/s of each, ``B / A``, and the largest difference of
their returns::

    python -m quadtorch.bench.compare_options --loop step-window --grad full --envs 1,10 \
        --a '{"cpp.simdlen": 1}' --b default
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from quadtorch.bench.sim_speed import make_rollout, make_task
from quadtorch.dynamics.model import DIFFERENTIABLE_MODES
from quadtorch.policies import MLPPolicy


def _options(text: str) -> dict | None | str:
    """JSON options, or ``"default"``: the stepper compiles the loop itself."""
    return "default" if text == "default" else json.loads(text)


def _variant(loop: str, envs: int, options: dict | None | str, hidden: list[int], steps: int, grad: str):
    """A task, its policy and one timed call of the loop compiled with ``options``: the call that
    ``sim_speed`` times (``make_rollout``), so the reset is inside."""
    mode = {"rollout": "rollout", "sim": "sim"}.get(loop, grad)
    task = make_task(envs, mode, torch.device("cpu"), torch.float32, True)
    torch.manual_seed(0)
    policy = MLPPolicy(task.obs_dim, hidden, task.u_hover) if loop != "sim" else None
    stepper = task.stepper
    if options != "default":       # in place of the loop the stepper would compile at its first call
        if loop == "window":             # under the keys the stepper looks its loops up by
            stepper._windows[stepper._window_key(mode, False, envs)] = torch.compile(
                stepper._window_loop, dynamic=False, options=options)
        elif loop == "step-window":
            stepper._by_grad[("_window_step", mode)] = torch.compile(stepper._window_step, dynamic=False,
                                                                    options=options)
        else:
            stepper._blocks[stepper._loop_rows(envs)] = torch.compile(stepper._rollout_block, dynamic=False,
                                                                      options=options)
    rollout = make_rollout(task, policy, mode, steps, "step" if loop == "step-window" else "block")

    def once() -> tuple[float, torch.Tensor]:
        start = time.perf_counter()
        ret = rollout()
        return time.perf_counter() - start, ret
    once.stepper = stepper          # what compiled it (tests)
    return once


def _decomposed() -> int:
    """Matrix products that inductor's ``decompose_mm_pass`` has replaced in this process so far."""
    from torch._dynamo.utils import counters
    return sum(counters["inductor"][k] for k in ("decompose_mm", "decompose_addmm", "decompose_bmm"))


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loop", choices=("rollout", "sim", "window", "step-window"), default="rollout")
    ap.add_argument("--grad", choices=DIFFERENTIABLE_MODES, default="simple", help="the windows' gradient mode")
    ap.add_argument("--envs", default="1", help="comma-separated batch sizes")
    ap.add_argument("--a", default="default", help="inductor options of A: JSON, or 'default'")
    ap.add_argument("--b", default="default", help="inductor options of B: JSON, or 'default'")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of A then B")
    ap.add_argument("--per-round", type=int, default=3, help="timed calls of each variant per round")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--hidden", default="512,512")
    args = ap.parse_args(argv)
    hidden = [int(h) for h in args.hidden.split(",")]
    rows = []
    for envs in [int(e) for e in args.envs.split(",")]:
        a = _variant(args.loop, envs, _options(args.a), hidden, args.steps, args.grad)
        b = _variant(args.loop, envs, _options(args.b), hidden, args.steps, args.grad)
        warm, decomposed = [], []
        for variant in (a, b):                   # the compiles, and the products inductor decomposed in each
            before = _decomposed()
            warm.append(variant()[0])
            decomposed.append(_decomposed() - before)
        diff = float((a()[1] - b()[1]).abs().max())
        times: tuple[list[float], list[float]] = ([], [])
        for _ in range(args.rounds):
            for variant, out in ((a, times[0]), (b, times[1])):
                out.extend(variant()[0] for _ in range(args.per_round))
        ta, tb = statistics.median(times[0]), statistics.median(times[1])
        row = {"loop": args.loop, "grad": args.grad if "window" in args.loop else None, "envs": envs,
               "a_steps_per_s": envs * args.steps / ta,
               "b_steps_per_s": envs * args.steps / tb, "b_over_a": ta / tb, "warmup_s": warm,
               "decomposed_products": decomposed, "max_return_diff": diff}
        rows.append(row)
        what = args.loop if "window" not in args.loop else f"{args.loop} ({args.grad})"
        print(f"{what} {envs} envs: A {row['a_steps_per_s']:,.0f} steps/s, B {row['b_steps_per_s']:,.0f}, "
              f"B / A {row['b_over_a']:.2f} (warm-ups {warm[0]:.1f} / {warm[1]:.1f} s, the second compile shares "
              f"the first's caches; products decomposed {decomposed[0]} / {decomposed[1]}; largest return difference "
              f"{diff:.2e})", flush=True)
    return rows


if __name__ == "__main__":
    main()
