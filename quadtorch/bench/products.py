"""The policy's matrix products on this CPU, BLAS against oneDNN: what ``products=auto`` decides.

    python -m quadtorch.bench.products                      # the paper's 27-512-512-4 policy
    python -m quadtorch.bench.products --rows 8,100,1000 --hidden 256,256

Times ``quadtorch::mlp_relu`` (the op BPTT's compiled step, and with oneDNN's products the one-call
rollout, runs the policy's ReLU layers as: :func:`quadtorch.dynamics.native.fused_mlp`) forward, and forward and backward, with each choice of the
configuration's ``products`` key, in turns in one process (``torch.utils.benchmark``, medians), and
prints the steps per second of one policy step per row and the ``onednn`` choice's speed over BLAS's
(``onednn`` multiplies batches of at most ``native.OWN_MAX_ROWS`` rows with the library's own
products on CPUs with AVX-512: ``native.few_rows_products``). ``auto``
takes oneDNN on x86 CPUs that are not Intel's (:func:`quadtorch.dynamics.native.use_products`); where
this table says otherwise on a machine, set ``products`` by hand.
"""
from __future__ import annotations

import argparse

import torch
from torch.utils.benchmark import Timer

from quadtorch.dynamics import native


def time_op(rows: int, dims: list[int], choice: str, backward: bool, seconds: float) -> float:
    """Median seconds of one call of the op (and its backward) on ``rows`` rows with products ``choice``."""
    gen = torch.Generator().manual_seed(0)
    weights = [torch.randn(o, i, generator=gen).mul_(i ** -0.5).requires_grad_() for i, o in zip(dims, dims[1:])]
    biases = [torch.zeros(o, requires_grad=True) for o in dims[1:]]
    x = torch.randn(rows, dims[0], generator=gen, requires_grad=True)
    native.use_products(choice)

    def call():
        out = native.mlp_relu(x, weights, biases)
        if backward:
            out.sum().backward()
    call()
    return Timer("call()", globals={"call": call}, num_threads=torch.get_num_threads()).blocked_autorange(
        min_run_time=seconds).median


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", default="1,4,10,16,32,100,1000", help="comma-separated batch sizes (environments)")
    ap.add_argument("--hidden", default="512,512", help="hidden layer widths of the policy")
    ap.add_argument("--obs", type=int, default=27, help="observation width (27: the state task)")
    ap.add_argument("--seconds", type=float, default=1.0, help="minimum timing per cell")
    args = ap.parse_args(argv)
    try:
        rows = [int(r) for r in args.rows.split(",") if r]
        hidden = [int(h) for h in args.hidden.split(",") if h]
    except ValueError as e:
        ap.error(f"--rows / --hidden: comma-separated whole numbers ({e})")
    if not rows or min(rows) < 1 or not hidden or min(hidden) < 1:
        ap.error(f"--rows and --hidden: positive whole numbers, got {args.rows!r} and {args.hidden!r}")
    if not native.prepare():
        ap.error("the native library does not build here (no C++ compiler?): the op cannot run")
    before = native.products()
    dims = [args.obs, *hidden, 4]
    results = []
    try:
        for n in rows:
            for backward in (False, True):
                t = {c: time_op(n, dims, c, backward, args.seconds) for c in ("blas", "onednn")}
                results.append({"rows": n, "backward": backward, **{f"{c}_s": v for c, v in t.items()}})
    finally:
        native.use_products(before)
    print(f"products=auto here: {native.resolved_products('auto')}; "
          f"{torch.get_num_threads()} threads, torch {torch.__version__}\n")
    print(f"(onednn: oneDNN's products, and on CPUs with AVX-512 for at most {native.OWN_MAX_ROWS} rows "
          f"the library's own)\n")
    print("| rows | pass | BLAS steps/s | onednn steps/s | onednn / BLAS |")
    print("|---|---|---|---|---|")
    for r in results:
        name = "forward and backward" if r["backward"] else "forward"
        print(f"| {r['rows']:,} | {name} | {r['rows'] / r['blas_s']:,.0f} | {r['rows'] / r['onednn_s']:,.0f} | "
              f"{r['blas_s'] / r['onednn_s']:.2f}x |")
    return results


if __name__ == "__main__":
    main()
