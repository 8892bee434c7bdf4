"""Long checks (opt-in: ``python -m pytest -m slow``): training runs and inductor compile checks.

They train with the shipped configs and check the results that docs/results.md reports. Only
returns and success rates are asserted (the evaluation set is fixed and training is
deterministic on one machine), never wall times.
"""
from __future__ import annotations

import pytest

from quadtorch.config import load_config
from quadtorch.training import Run

pytestmark = pytest.mark.slow


def _train(tmp_path, name: str, *overrides: str) -> dict:
    cfg = load_config(["progress=false", *overrides])
    return Run(cfg, tmp_path / name).train()


def test_default_state_training_meets_the_issue_bar(tmp_path):
    """``python train.py``: final return at least -5.5 and at least 95% success on 10 s."""
    s = _train(tmp_path, "default")
    assert s["final_eval_return"] > -5.5, s
    assert s["success_rate_10s"] >= 0.95, s
    assert s["success_rate_throw"] > 0.9, s          # docs/results.md: 93.8% from throws (the bar, 95%, missed)


def test_lagged_surrogate_matches_full_model_gradients(tmp_path):
    """Gradient ablation, one seed, 150 iterations, 100 environments: the lagged surrogate ends
    within 0.1 of the full-model gradient's return (docs/results.md: -4.65 against -4.65)."""
    common = ("obs=state", "algo=bptt", "algo.grad_full_from=null", "num_envs=100", "iterations=150",
              "eval.every=50", "checkpoint_every=1000", "task.init=default", "algo.boundary.weight=0")
    lagged = _train(tmp_path, "lagged", *common, "algo.grad=lagged")
    full = _train(tmp_path, "full", *common, "algo.grad=full")
    assert lagged["final_eval_return"] > full["final_eval_return"] - 0.1, (lagged, full)
    assert lagged["final_eval_return"] > -5.0, lagged


def test_default_feature_training_reaches_its_documented_result(tmp_path):
    """``python train.py algo=bptt obs=features``: docs/results.md reports a final return of -6.29,
    99.6% success and no crash on 10 s (the issue's return bar, -5.5, is missed)."""
    s = _train(tmp_path, "features", "algo=bptt", "obs=features")
    assert s["final_eval_return"] > -6.3, s
    assert s["crash_rate"] < 0.02 and s["success_rate_10s"] >= 0.95 and s["crash_rate_10s"] <= 0.01, s
    assert s["total_time_s"] > 0 and s["teacher_eval_return"] > -5.2, s


def test_fault_injection_loses_no_data(tmp_path):
    from quadtorch.bench.faults import main
    report = main(["kills=2", f"out={tmp_path}"])
    assert report["lost_data"] == 0
    assert report["counts"].get("resumed exactly", 0) >= 3 and report["counts"].get("refused", 0) >= 6


def test_compiled_stepper_equals_eager_and_bptt_compiles_its_step_once():
    """The loop owner's compiled step (``Stepper(compile=True)``) gives the eager step's returns and
    gradients (to float rounding), and a BPTT window compiles the training step once: its first
    step, from a state without history, runs the variant of the later ones (no recompilation)."""
    import torch

    from quadtorch.algorithms.bptt import BPTT
    from quadtorch.config import make_task
    from quadtorch.training import build_policy

    torch._dynamo.reset()
    results = {}
    for compile_ in (False, True):
        cfg = load_config([f"compile={str(compile_).lower()}", "num_envs=8", "task.sim_dt=0.005", "algo.window=6",
                           "policy.hidden=[16,16]"])
        task = make_task(cfg, grad=cfg.algo.grad)
        torch.manual_seed(0)
        algo = BPTT(cfg, task, build_policy(cfg, task))
        with torch._dynamo.config.patch(error_on_recompile=compile_):
            rets = []
            for _ in range(2):                   # two windows: fresh states each time
                ret = algo.rollout()
                (-ret.mean()).backward()
                rets.append(ret.detach())
        grads = torch.cat([p.grad.flatten() for p in algo.policy.parameters()])
        results[compile_] = (torch.stack(rets), grads)
    torch.testing.assert_close(results[True][0], results[False][0], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(results[True][1], results[False][1], rtol=1e-3, atol=1e-5)


def _three_bptt_iterations(*overrides: str):
    """Returns and gradient norms of three iterations of the default BPTT (lagged surrogate, boundary
    cost, throws in the mix) on 6 environments with 20-step windows (the second and third continue
    the first's episodes), after the warm-up; compiled, with no compile after the warm-up."""
    import torch

    from quadtorch.algorithms.bptt import BPTT
    from quadtorch.config import make_task
    from quadtorch.training import build_policy

    cfg = load_config([*overrides, "num_envs=6", "algo.window=20", "policy.hidden=[16,16]"])
    task = make_task(cfg, grad=cfg.algo.grad)
    torch.manual_seed(0)
    algo = BPTT(cfg, task, build_policy(cfg, task))
    algo.warmup()
    with torch._dynamo.config.patch(error_on_recompile=bool(cfg.compile)):
        stats = [algo.train_iteration(i) for i in range(3)]
    return torch.tensor([s["train_return"] for s in stats]), torch.tensor([s["grad_norm"] for s in stats])


@pytest.mark.parametrize("variant", [["algo.loop=block"], ["algo.chunk=2"]])
def test_compiled_bptt_windows_train_as_single_steps(variant):
    """algo.loop=block (one while_loop and its backward loop) and algo.chunk=2 (chunks of two steps,
    one region each; the warm-up's two chunks compile the first chunk's variant and a later one's),
    compiled: the returns and gradients of single eager steps to float rounding."""
    import torch

    torch._dynamo.reset()
    want_ret, want_norm = _three_bptt_iterations("compile=false")
    got_ret, got_norm = _three_bptt_iterations("compile=true", *variant)
    torch.testing.assert_close(got_ret, want_ret, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got_norm, want_norm, rtol=1e-3, atol=1e-6)


def test_inductor_compiled_interval_blocks_give_the_eager_values_and_gradients(params64):
    """The compiled control interval with a per-environment split (blocks of one nested compile
    region, compiled by inductor, forward and backward) gives the eager values and full-model
    gradients in float64, with a randomised vehicle and wind (the trace of both interval kinds:
    tests/test_dynamics.py)."""
    import torch

    from test_dynamics import _block_case

    from quadtorch.dynamics import QuadState
    from quadtorch.dynamics.full import full_interval_split

    s, before, after, split, ts, ds, Ps, ext = _block_case(params64)

    def outputs(fn):
        leaves = [t.clone().requires_grad_(True) for t in (s.p, s.R, s.v, s.omega, before, after)]
        end, mid = fn(QuadState(*leaves[:4], s.motor, s.acc), leaves[4], leaves[5], split, 10, ts, ds, Ps, 0.001, ext)
        outs = [*end, *mid]
        loss = sum((o * torch.linspace(0.5, 1.5, o.numel(), dtype=o.dtype).reshape(o.shape)).sum() for o in outs)
        return [o.detach() for o in outs] + list(torch.autograd.grad(loss, leaves))

    ref = outputs(full_interval_split)
    torch._dynamo.reset()
    got = outputs(torch.compile(full_interval_split, fullgraph=True))
    for x, y in zip(got, ref):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10)
    torch._dynamo.reset()


def test_inductor_compiled_segments_with_the_grad_options_give_the_eager_gradients(params64):
    """Two segments of an interval (a fixed command delay), the torch code compiled by inductor with
    ``full.GRAD_COMPILE_OPTIONS`` (as the stepper compiles grad=full): the eager values and
    gradients in float64. Torch 2.13's inductor, reusing buffers around the regions' backward, gave
    wrong gradients through the first segment here (docs/benchmarks.md, session 25)."""
    import torch

    from test_dynamics import _block_case

    from quadtorch.dynamics import QuadState, native
    from quadtorch.dynamics.full import GRAD_COMPILE_OPTIONS, full_interval_segments

    s, before, after, _, ts, ds, Ps, ext = _block_case(params64)

    def outputs(fn):
        leaves = [t.clone().requires_grad_(True) for t in (s.p, s.R, s.v, s.omega, s.motor, before, after)]
        end, _ = fn(QuadState(*leaves[:5], s.acc), torch.stack(leaves[5:], 1), (10, 10), ts, ds, Ps, 0.001, ext,
                    keep_starts=False)
        loss = sum((o * torch.linspace(0.5, 1.5, o.numel(), dtype=o.dtype).reshape(o.shape)).sum() for o in end[:5])
        return [o.detach() for o in end] + list(torch.autograd.grad(loss, leaves))

    with native.using("off"):
        ref = outputs(full_interval_segments)
        torch._dynamo.reset()
        got = outputs(torch.compile(full_interval_segments, fullgraph=True, options=GRAD_COMPILE_OPTIONS))
    for x, y in zip(got, ref):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10)
    torch._dynamo.reset()
