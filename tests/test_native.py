"""The C++ full model (quadtorch/dynamics/native) against the torch code it replaces: same values
to float rounding, the split state, randomised vehicles, wind, a broken vehicle that stays its
own, the custom op inside torch.compile, and the fallback when no compiler builds it; its
hand-written backward against autograd through the torch code and against finite differences.
The library's policy op (``mlp_relu``) against torch's layers, and where compiled steps use it."""
import platform
import warnings
from pathlib import Path

import pytest
import torch

from quadtorch.dynamics import QuadrotorParams, QuadState, native
from quadtorch.dynamics.full import full_interval, full_interval_split
from quadtorch.errors import ConfigError

pytestmark = pytest.mark.skipif(not native.prepare(), reason="no C++ compiler builds the native full model here")


def _case(dtype, n=37, seed=0):
    """States, commands and randomised vehicles of ``n`` environments (not a multiple of the lanes);
    body rates of up to tens of rad/s, so both branches of the exponential map run."""
    from quadtorch.config import group_config, as_container

    P = QuadrotorParams.from_config(as_container(group_config("quadrotor", "example")), dtype=dtype)
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=dtype)
    rn = lambda *s: torch.randn(*s, generator=g, dtype=dtype)
    Ps = P.scaled(0.8 + 0.4 * r(n, 1), 0.8 + 0.4 * r(n, 3), 0.8 + 0.4 * r(n, 1), 0.8 + 0.4 * r(n, 3))
    R = torch.linalg.qr(rn(n, 3, 3))[0]
    omega = 3.0 * rn(n, 3)
    omega[:3] = torch.tensor([[40.0, -25.0, 10.0], [0.0, 0.0, 1e-4], [0.0, 0.0, 0.0]], dtype=dtype)
    s = QuadState(rn(n, 3), R, rn(n, 3), omega, P.hover_motor_speed * (0.7 + 0.6 * r(n, 4)), rn(n, 3))
    before = torch.tensor([9.81, 0.1, -0.2, 0.3], dtype=dtype) + rn(n, 4)
    after = torch.tensor([12.0, -1.0, 2.0, 0.5], dtype=dtype) + rn(n, 4)
    split = torch.randint(0, 20, (n,), generator=g)
    return P, Ps, s, before, after, split, 1 + 0.05 * rn(n, 1), 0.9 + 0.2 * r(n, 3), 0.3 * rn(n, 3)


def _close(got, want, dtype):
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=2e-5, atol=2e-5)
    for name, x, y in zip(QuadState._fields, got, want):
        torch.testing.assert_close(x, y, **tol, msg=lambda m: f"{name}: {m}")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("randomised", [False, True])
def test_native_interval_equals_the_torch_code(dtype, randomised):
    P, Ps, s, before, after, split, ts, ds, ext = _case(dtype)
    vehicle, wind = (Ps, ext) if randomised else (P, None)
    runs = {}
    for mode in ("off", "on"):
        with native.using(mode):
            runs[mode] = (full_interval_split(s, before, after, split, 20, ts, ds, vehicle, 0.001, wind),
                          full_interval(s, before, 20, ts, ds, vehicle, 0.001, wind),
                          full_interval_split(s, before, after, split, 20, ts, ds, vehicle, 0.001, wind,
                                              keep_split=False))
    (end, mid), whole, (alone, none) = runs["on"]
    (end_t, mid_t), whole_t, _ = runs["off"]
    _close(end, end_t, dtype)
    _close(mid, mid_t, dtype)                # the state at each environment's own split
    _close(whole, whole_t, dtype)
    _close(alone, end_t, dtype)
    assert none is None
    assert not torch.equal(end.R, whole.R)   # the split did change the command


def test_rows_of_any_stride_are_read_in_place():
    """The kernel reads each input row with its own stride: its own output rows (views into one
    [N, 25] tensor), a broadcast attitude (row stride 0) and a column-major one give the torch
    code's values."""
    P, _, s, before, after, split, ts, ds, _ = _case(torch.float64, n=9)
    with native.using("on"):
        first, _ = full_interval_split(s, before, after, split, 20, ts, ds, P, 0.001)
    assert first.p.stride(0) == native.STATE_WIDTH            # views into the kernel's rows
    flat = s._replace(R=torch.eye(3, dtype=torch.float64).expand(9, 3, 3))
    column = s._replace(R=s.R.transpose(-1, -2).contiguous().transpose(-1, -2))
    for state in (first, flat, column):
        runs = []
        for mode in ("on", "off"):
            with native.using(mode):
                runs.append(full_interval_split(state, before[:, :], after.t().contiguous().t(), split, 20, ts, ds,
                                                P, 0.001))
        _close(runs[0][0], runs[1][0], torch.float64)
        _close(runs[0][1], runs[1][1], torch.float64)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("lengths", [(10, 10), (3, 17), (19, 1)])
def test_two_segments_in_one_call_are_two_calls_bit_for_bit(dtype, lengths):
    """A fixed delay's two command segments run as one kernel call (the attitude re-orthonormalised
    at the change as at the end of a call): the values of one call per segment, bit for bit,
    the state at the change included (what the surrogate backward keeps)."""
    from quadtorch.dynamics.full import full_interval_segments

    _, Ps, s, before, after, _, ts, ds, ext = _case(dtype)
    commands = torch.stack((before, after), 1)
    with native.using("on"):
        end, (start, mid) = full_interval_segments(s, commands, lengths, ts, ds, Ps, 0.001, ext)
        first = full_interval(s, before, lengths[0], ts, ds, Ps, 0.001, ext)
        want = full_interval(first, after, lengths[1], ts, ds, Ps, 0.001, ext)
    assert start is s
    for x, y, z, w in zip(end, want, mid, first):
        assert torch.equal(x, y) and torch.equal(z, w)
    with native.using("off"):                 # the torch code: one call per segment, the same to rounding
        end_t, _ = full_interval_segments(s, commands, lengths, ts, ds, Ps, 0.001, ext)
    _close(end, end_t, dtype)


def test_the_op_refuses_a_common_split_outside_the_interval():
    P, _, s, before, after, split, ts, ds, _ = _case(torch.float32, n=5)
    vehicle, constants = torch.zeros(5, native.VEHICLE_WIDTH), torch.zeros(native.CONSTANT_WIDTH)
    args = [*s, before, after, None, vehicle, constants, 20, True]
    native.full_interval_op(*args, 10, True)
    for at, renorm in ((21, False), (0, True), (20, True), (-1, True)):
        with pytest.raises(ValueError, match="split_at|renorm_at_split"):
            native.full_interval_op(*args, at, renorm)
    with pytest.raises(ValueError, match="split_at"):    # a common split and rows of splits: one or the other
        native.full_interval_op(*s, before, after, split, vehicle, constants, 20, True, 10, False)


def test_the_op_refuses_inputs_of_another_shape_or_dtype_by_name():
    P, _, s, before, after, split, ts, ds, _ = _case(torch.float32, n=5)
    vehicle, constants = torch.zeros(5, native.VEHICLE_WIDTH), torch.zeros(native.CONSTANT_WIDTH)
    args = [*s, before, after, split, vehicle, constants, 20, True]
    native.full_interval_op(*args)
    for i, bad in ((6, before[:, :3]), (7, after.double()), (1, s.R[:4]), (8, split.float())):
        wrong = list(args)
        wrong[i] = bad
        name = ("p", "R", "v", "omega", "motor", "acc", "before", "after", "split")[i]
        with pytest.raises(ValueError, match=f"full_interval: {name} must be"):
            native.full_interval_op(*wrong)


def test_with_a_graph_the_kernel_runs_with_its_backward_and_without_one_alone():
    """With inputs that require grad, the kernel runs with its backward (its graph reaches the
    inputs); without grad, the kernel alone (no graph); a gradient that would reach the vehicle's
    parameters takes the torch code, whose graph reaches them."""
    P, _, s, before, *_ = _case(torch.float64, n=4)
    leaf = s.v.clone().requires_grad_(True)
    state = s._replace(v=leaf)
    ones = torch.ones(4, 1, dtype=torch.float64)
    with native.using("on"):
        out = full_interval(state, before, 20, ones, ones, P, 0.001)
        assert "_NativeInterval" in type(out.p.grad_fn.next_functions[0][0]).__name__
        (g,) = torch.autograd.grad(out.p.sum(), leaf)
        assert torch.all(g > 0)              # dp/dv = sum of the steps' dt (about 0.02) per axis
        with torch.no_grad():
            out2 = full_interval(state, before, 20, ones, ones, P, 0.001)
        scale = ones.clone().requires_grad_(True)
        out3 = full_interval(state, before, 20, scale, ones, P, 0.001)
        assert "_NativeInterval" not in type(out3.p.grad_fn).__name__
        (g_scale,) = torch.autograd.grad(out3.v[:, 2].sum(), scale)
        assert torch.all(g_scale != 0)       # more thrust, more upward speed: the torch code's graph
    assert out2.p.grad_fn is None
    _close(out2, out.detach(), torch.float64)
    _close(out3, out.detach(), torch.float64)


def _grads(mode, which, dtype, seed=1):
    """Every input's gradient of a random linear function of an interval's end state."""
    from quadtorch.dynamics.full import full_interval_segments

    _, Ps, s, before, after, split, ts, ds, ext = _case(dtype)
    with native.using(mode):
        state = QuadState(*(t.clone().requires_grad_(True) for t in s))
        b, a = before.clone().requires_grad_(True), after.clone().requires_grad_(True)
        if which == "split":      # a delay of each environment's own
            end, _ = full_interval_split(state, b, a, split, 20, ts, ds, Ps, 0.001, ext, keep_split=False)
        elif which == "segments":  # a fixed delay: one call, re-orthonormalised at the change
            end, _ = full_interval_segments(state, torch.stack((b, a), 1), (7, 13), ts, ds, Ps, 0.001, ext,
                                            keep_starts=False)
        else:                     # one command
            end = full_interval(state, b, 20, ts, ds, Ps, 0.001, ext)
        g = torch.Generator().manual_seed(seed)
        loss = sum((t * torch.randn(t.shape, generator=g, dtype=dtype)).sum() for t in end)
        grads = torch.autograd.grad(loss, [*state, b, a], allow_unused=True)
    return end, [torch.zeros_like(x) if gr is None else gr for gr, x in zip(grads, [*s, before, after])]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("which", ["split", "segments", "one"])
def test_native_backward_equals_autograd_through_the_torch_code(dtype, which):
    """The kernel's backward gives what autograd through the torch code gives, every input's
    gradient (the state, both commands), with randomised vehicles, wind, body rates on both sides
    of the exponential map's Taylor branch and saturated rotors."""
    end, got = _grads("on", which, dtype)
    end_t, want = _grads("off", which, dtype)
    _close(end, end_t, dtype)
    for name, x, y in zip((*QuadState._fields, "before", "after"), got, want):
        scale = y.abs().max().clamp(min=1.0)
        tol = 1e-11 if dtype == torch.float64 else 2e-4
        assert (x - y).abs().max() <= tol * scale, name
    assert got[5].abs().max() == 0           # the last acceleration is recomputed, never read


def test_native_backward_passes_gradcheck():
    """The kernel's vector-Jacobian product against finite differences of the kernel itself
    (float64), both kinds of split and the re-orthonormalisation at the change."""
    from quadtorch.dynamics.full import _NativeInterval, _native_parameters

    _, Ps, s, before, after, split, ts, ds, ext = _case(torch.float64, n=3)
    vehicle, constants = _native_parameters(Ps, ts, ds, 0.001, ext, s.p)
    inputs = [t.clone().requires_grad_(True) for t in (*s, before, after)]
    with native.using("on"):
        for rows, at, renorm in ((split[:3] % 6, -1, False), (None, 2, True), (None, -1, False)):
            f = lambda *x: _NativeInterval.apply(*x, rows, vehicle, constants, 6, at, renorm)
            assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.filterwarnings("ignore:Your compiler for AOTAutograd")   # the recording backend's own
def test_compiled_backward_calls_the_kernel_and_gives_the_eager_gradients():
    """Under torch.compile with a graph (``grad=full``) the forward and the backward are one call of
    the kernel's ops each (nothing of the model traced), with the eager gradients."""
    from torch._dynamo.testing import AotEagerAndRecordGraphs

    _, Ps, s, before, after, split, ts, ds, ext = _case(torch.float32)

    def f(state, b, a):
        end, _ = full_interval_split(state, b, a, split, 20, ts, ds, Ps, 0.001, ext, keep_split=False)
        return sum((x * x).sum() for x in end)

    def grads(fn):
        state = QuadState(*(t.clone().requires_grad_(True) for t in s))
        b, a = before.clone().requires_grad_(True), after.clone().requires_grad_(True)
        return torch.autograd.grad(fn(state, b, a), [*state, b, a], allow_unused=True)

    torch._dynamo.reset()
    rec = AotEagerAndRecordGraphs()
    with native.using("on"):
        got, want = grads(torch.compile(f, backend=rec, fullgraph=True)), grads(f)
    (fw,), (bw,) = rec.fw_graphs, rec.bw_graphs
    for graph, op in ((fw, "full_interval.default"), (bw, "full_interval_vjp")):
        calls = [n for n in graph.graph.nodes if n.op == "call_function" and "quadtorch" in str(n.target)]
        assert len(calls) == 1 and op in str(calls[0].target), [str(n.target) for n in calls]
        assert not [n for n in graph.graph.nodes if n.op == "call_function" and "sqrt" in str(n.target)]
    for x, y in zip(got, want):
        if y is not None:
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    torch._dynamo.reset()


def test_the_backward_refuses_a_gradient_of_another_shape_by_name():
    _, _, s, before, after, split, *_ = _case(torch.float32, n=5)
    vehicle, constants = torch.zeros(5, native.VEHICLE_WIDTH), torch.zeros(native.CONSTANT_WIDTH)
    args = [*s, before, after, split, vehicle, constants, 20, -1, False]
    assert native.full_interval_vjp_op(*args, torch.zeros(5, native.STATE_WIDTH)).shape == (5, native.GRAD_WIDTH)
    for bad in (torch.zeros(5, native.STATE_WIDTH - 1), torch.zeros(4, native.STATE_WIDTH),
                torch.zeros(5, native.STATE_WIDTH, dtype=torch.float64)):
        with pytest.raises(ValueError, match="full_interval: grad must be"):
            native.full_interval_vjp_op(*args, bad)


def test_a_broken_vehicle_stays_its_own():
    """A NaN state in one environment gives NaN there and the same values as alone elsewhere (the
    lanes of one SIMD group are independent)."""
    P, _, s, before, after, split, ts, ds, _ = _case(torch.float32, n=16)
    bad = s._replace(v=s.v.clone())
    bad.v[5, 1] = float("nan")
    with native.using("on"):
        end, _ = full_interval_split(bad, before, after, split, 20, ts, ds, P, 0.001)
        ref, _ = full_interval_split(s, before, after, split, 20, ts, ds, P, 0.001)
    assert torch.isnan(end.v[5]).any()
    keep = torch.arange(16) != 5
    for x, y in zip(end, ref):
        torch.testing.assert_close(x[keep], y[keep], rtol=0, atol=0)


def test_compiled_graph_calls_the_kernel_as_one_op():
    """torch.compile keeps the kernel as one call of the custom op (nothing of the model traced),
    and the compiled function gives the eager values."""
    from torch._dynamo.testing import EagerAndRecordGraphs

    P, Ps, s, before, after, split, ts, ds, ext = _case(torch.float32)
    f = lambda *a: full_interval_split(*a, 20, ts, ds, Ps, 0.001, ext)
    torch._dynamo.reset()
    rec = EagerAndRecordGraphs()
    with native.using("on"), torch.no_grad():
        got = torch.compile(f, backend=rec, fullgraph=True)(s, before, after, split)
        want = f(s, before, after, split)
    (graph,) = rec.graphs
    ops = [n for n in graph.graph.nodes if n.op == "call_function" and "quadtorch.full_interval" in str(n.target)]
    assert len(ops) == 1
    assert not [n for n in graph.graph.nodes if n.op == "call_function" and "sqrt" in str(n.target)]
    for x, y in zip((*got[0], *got[1]), (*want[0], *want[1])):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    torch._dynamo.reset()


def test_the_kernel_builds_into_an_empty_cache(monkeypatch, tmp_path):
    """A fresh machine: the source builds with the system compiler, atomically, into the cache
    directory, once (a second build finds it), and the library's layout matches the binding's."""
    import ctypes

    monkeypatch.setenv("QUADTORCH_CACHE_DIR", str(tmp_path))
    path = native._build()
    assert path.parent == tmp_path and [p.name for p in tmp_path.iterdir()] == [path.name]
    assert native._build() == path and path.stat().st_mtime_ns == native._build().stat().st_mtime_ns
    lib = ctypes.CDLL(str(path))
    assert [lib.quadtorch_layout(i) for i in range(4)] == [native.VEHICLE_WIDTH, native.CONSTANT_WIDTH,
                                                           native.STATE_WIDTH, native.GRAD_WIDTH]


def test_modes_are_checked_and_a_missing_compiler_falls_back(monkeypatch, tmp_path):
    with pytest.raises(ConfigError, match="native"):
        native.use("sometimes")
    with pytest.raises(ConfigError, match="native"):
        native.from_config("yes")
    assert native.from_config(True) == "on" and native.from_config(False) == "off"
    monkeypatch.setattr(native, "_lib", None)                 # as in a fresh process
    monkeypatch.setattr(native, "_ready", False)
    monkeypatch.setattr(native, "_traceable", False)
    monkeypatch.setenv("QUADTORCH_CACHE_DIR", str(tmp_path))  # nothing built there
    monkeypatch.setenv("CXX", "false")                       # a "compiler" that fails
    monkeypatch.setattr(native, "_compiler", lambda: "/bin/false")
    P, _, s, before, *_ = _case(torch.float64, n=3)
    ones = torch.ones(3, 1, dtype=torch.float64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with native.using("auto"):
            out = full_interval(s, before, 20, ones, ones, P, 0.001)
    assert any("native full model is not available" in str(w.message) for w in caught)
    with native.using("off"):
        _close(out, full_interval(s, before, 20, ones, ones, P, 0.001), torch.float64)
    with pytest.raises(RuntimeError, match="native=on"):
        native.use("on")
    assert native.mode() == "auto"


_BACKGROUND_BUILD = r'''
import os, sys, tempfile, threading, warnings
import torch
from torch._dynamo.testing import AotEagerAndRecordGraphs
from quadtorch.config import as_container, group_config
from quadtorch.dynamics import QuadrotorParams, QuadState, native
from quadtorch.dynamics.full import full_interval

fail = sys.argv[1] == "fail"
built = native._build()                 # the cached library (built by the test process)
os.environ["QUADTORCH_CACHE_DIR"] = tempfile.mkdtemp()      # a fresh machine's cache: a build is needed
arrived, waits = threading.Event(), []


def slow_build():                      # the build ends only once the op's first call waits for it
    arrived.wait(60)
    if fail:
        raise RuntimeError("g++ failed (simulated)")
    return built


def counted_wait(*args):
    waits.append(args[0])
    arrived.set()
    return wait(*args)


native._build = slow_build
wait, native._wait_for_build = native._wait_for_build, counted_wait
P = QuadrotorParams.from_config(as_container(group_config("quadrotor", "example")))
g = torch.Generator().manual_seed(0)
s = QuadState(torch.randn(5, 3, generator=g), torch.eye(3).expand(5, 3, 3).clone(), torch.randn(5, 3, generator=g),
              torch.randn(5, 3, generator=g), P.hover_motor_speed * torch.ones(5, 4), torch.zeros(5, 3))
before, ones = torch.tensor([9.81, 0.1, -0.2, 0.3]).expand(5, 4).clone(), torch.ones(5, 1)
rec = AotEagerAndRecordGraphs()
f = torch.compile(lambda s, c: full_interval(s, c, 20, ones, ones, P, 0.001), backend=rec, fullgraph=True)
calls_op = lambda graph: any("quadtorch.full_interval" in str(n.target) for n in graph.graph.nodes)
assert native.prepare(background=True) and native._building()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    try:
        got = f(s, before)
    except native.BuildFailed as err:              # the failed build: this call cannot run the op ...
        print("ERROR", err)
        again = f(s, before)                       # ... the next one traces the torch code
        want = full_interval(s, before, 20, ones, ones, P, 0.001)
        assert len(rec.graphs) == 2 and calls_op(rec.fw_graphs[0]) and not calls_op(rec.fw_graphs[1])
        for x, y in zip(again, want):
            torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-6)
        print("RETRACED")
        sys.exit(0)
assert calls_op(rec.fw_graphs[0]), rec.fw_graphs[0]
assert waits == ["full_interval"], waits          # the first call waited for the build ...
f(s, before)
assert waits == ["full_interval"] and len(rec.graphs) == 1    # ... a later one ran the C++ kernel, no recompile
want = full_interval(s, before, 20, ones, ones, P, 0.001)
assert all(torch.equal(x, y) for x, y in zip(got, want))
print("OK")
'''


@pytest.mark.parametrize("outcome", ["built", "fail"])
def test_a_graph_traced_during_the_background_build_calls_the_op_which_waits_for_it(outcome, tmp_path):
    """``prepare(background=True)``: a graph traced while the kernel builds calls the op; its first
    call waits for the build, later calls run the C++ kernel with no recompile, and the values are the
    eager kernel's. A build that fails after the trace is named by the op's error, and the next call
    traces the torch code. In a fresh process
    (the op's CPU kernel not loaded there yet), the build itself simulated around the cached library."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    res = subprocess.run([sys.executable, "-c", _BACKGROUND_BUILD, outcome], cwd=root, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    if outcome == "built":
        assert res.stdout.strip().endswith("OK"), res.stdout
    else:
        assert "whose build failed after the graph was traced" in res.stdout and "native=false" in res.stdout, \
            res.stdout
        assert res.stdout.strip().endswith("RETRACED"), res.stdout


def test_may_run_on_does_not_wait_for_a_build_under_way(monkeypatch):
    """``may_run_on`` (the check before BPTT compiles chunks) is ``runs_on`` but counts a background
    build under way as built without waiting for it, so that the compile overlaps the build."""
    cpu = torch.device("cpu")
    assert native.may_run_on(cpu, torch.float32) == native.runs_on(cpu, torch.float32)
    monkeypatch.setattr(native, "_building", lambda: True)
    monkeypatch.setattr(native, "_library", lambda required=False: pytest.fail("waited for the build"))
    assert native.may_run_on(cpu, torch.float32) and not native.may_run_on(cpu, torch.float16)
    with native.using("off"):
        assert not native.may_run_on(cpu, torch.float32)


@pytest.mark.parametrize("grad", ["simple", "lagged", "full"])
def test_the_flags_probe_gives_the_kernels_flags_with_the_torch_code(grad):
    """``later_step_flags`` runs the torch code while a background build is under way
    (``native.probing``): its flags must be those of the kernel's step, or every window would compile
    a second variant."""
    from quadtorch.config import compose_task
    from quadtorch.policies import MLPPolicy
    from quadtorch.tasks.runner import later_step_flags

    task = compose_task("hover", "state", num_envs=3, grad=grad)
    policy = MLPPolicy(task.obs_dim, [8], task.u_hover)
    state = task.reset(torch.Generator().manual_seed(0))
    with native.using("on"):
        kernel = later_step_flags(task, state, policy, grad)
    with native.using("off"):
        assert later_step_flags(task, state, policy, grad) == kernel


def _policy(dtype, inputs: bool = False, activation: str = "relu"):
    """The paper's MLP shape, narrower; with ``inputs`` a fixed layer in front (as the features' pose layer)."""
    from quadtorch.policies.mlp import MLPPolicy

    class Extra(torch.nn.Module):             # obs [N, 6] -> [N, 8]
        def forward(self, x):
            return torch.cat([x, x[:, :2].square()], -1)
    torch.manual_seed(0)
    p = MLPPolicy(6, [16, 12], torch.tensor([9.81, 0.0, 0.0, 0.0]), activation=activation,
                  inputs=Extra() if inputs else None, extra_inputs=2 if inputs else 0).to(dtype)
    with torch.no_grad():                     # an output layer of full scale: every gradient matters
        p.head.weight.normal_()
    return p


def _layers(p):
    linears = [m for m in p.body if isinstance(m, torch.nn.Linear)]
    return [m.weight for m in linears], [m.bias for m in linears]


@pytest.fixture
def products():
    """Set ``native.use_products`` in a test; the configured choice comes back after it."""
    before = native.products()
    yield native.use_products
    native.use_products(before)


@pytest.mark.parametrize("choice", ["blas", "onednn"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_mlp_op_gives_the_values_and_gradients_of_torchs_layers(dtype, choice, products):
    """``quadtorch::mlp_relu``: with BLAS products the output of nn.Linear and nn.ReLU bit for bit,
    with oneDNN's (float32; float64 keeps BLAS) to rounding; its backward the gradients autograd gives
    through them, to rounding, for the input, every weight and every bias."""
    products(choice)
    assert native.onednn_products() == (choice == "onednn")
    p = _policy(dtype)
    weights, biases = _layers(p)
    x = torch.randn(9, 6, dtype=dtype, requires_grad=True)
    got, want = native.mlp_relu(x, weights, biases), p.net(x)
    if choice == "blas" or dtype == torch.float64:
        assert torch.equal(got, want)
    else:
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    w = torch.randn_like(want)
    g_got = torch.autograd.grad((got * w).sum(), [x, *weights, *biases])
    g_want = torch.autograd.grad((want * w).sum(), [x, *weights, *biases])
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-6)
    for name, a, b in zip(["x"] + [f"weight {k}" for k in range(3)] + [f"bias {k}" for k in range(3)], g_got, g_want):
        torch.testing.assert_close(a, b, **tol, msg=lambda m: f"{name}: {m}")


def test_the_products_choice_is_checked_by_name_and_auto_follows_the_cpu(products):
    """``products`` (the configuration's key): one of auto, onednn, blas, refused otherwise naming
    it; ``auto`` is oneDNN exactly on x86 CPUs of another vendor than Intel."""
    with pytest.raises(ConfigError, match="products"):
        products("mkl")
    products("auto")
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    vendor = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("vendor_id")), "")
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    assert native.onednn_products() == (x86 and vendor not in ("", "GenuineIntel") and native.onednn_available())
    assert native.resolved_products("blas") == "blas"
    assert native.resolved_products("onednn") == ("onednn" if native.onednn_available() else "blas")


def test_onednn_products_without_torchs_entry_warn_and_stay_blas(products, monkeypatch):
    monkeypatch.setattr(native, "onednn_available", lambda: False)
    with pytest.warns(UserWarning, match="products=onednn"):
        products("onednn")
    assert not native.onednn_products()


def _both_products(p, x, w, products):
    """The op's output and gradients (of ``(out * w).sum()``) with BLAS's and with oneDNN's products, by
    choice, and those of torch's layers."""
    weights, biases = _layers(p)
    params = [x, *weights, *biases]
    results = {}
    for choice in ("blas", "onednn"):
        products(choice)
        out = native.mlp_relu(x, weights, biases)
        results[choice] = (out, *torch.autograd.grad((out * w).sum(), params))
    want = p.net(x)
    return results, (want, *torch.autograd.grad((want * w).sum(), params))


def test_onednn_products_of_a_wide_layer_are_onednns_and_agree_with_torchs_layers(products):
    """The paper's 512x512 layer at 64 rows (products above the op's 2^20 multiply-adds, where it
    takes oneDNN's): the values and every gradient of nn.Linear and nn.ReLU to float rounding, and not
    BLAS's bit for bit (so the oneDNN product ran)."""
    if not native.onednn_available():
        pytest.skip("this torch does not export the oneDNN product")
    from quadtorch.policies.mlp import MLPPolicy

    torch.manual_seed(0)
    p = MLPPolicy(27, [512, 512], torch.tensor([9.81, 0.0, 0.0, 0.0]))
    results, want = _both_products(p, torch.randn(64, 27, requires_grad=True), torch.randn(64, 4), products)
    torch.testing.assert_close(results["blas"][0], want[0], rtol=0, atol=0)
    for a, b in zip(results["onednn"], want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert not all(torch.equal(a, b) for a, b in zip(results["onednn"], results["blas"]))


def test_the_ops_own_products_of_a_few_rows_agree_with_torchs_layers(products):
    """With ``products=onednn`` (float32, AVX-512) the op multiplies batches of at most ``OWN_MAX_ROWS``
    rows with the library's own products: at every such batch, and just above it (oneDNN's or BLAS's again),
    the values and every gradient of nn.Linear and nn.ReLU to float rounding, with widths that are and
    are not multiples of the products' 16 lanes; not BLAS's bit for bit (so its own products ran)."""
    if not native.onednn_available():
        pytest.skip("this torch does not export the oneDNN product (products=onednn stays BLAS)")
    from quadtorch.policies.mlp import MLPPolicy

    torch.manual_seed(0)
    p = MLPPolicy(27, [64, 37], torch.tensor([9.81, 0.0, 0.0, 0.0]))
    with torch.no_grad():
        p.head.weight.normal_()
    for rows in range(1, native.OWN_MAX_ROWS + 2):
        results, want = _both_products(p, torch.randn(rows, 27, requires_grad=True), torch.randn(rows, 4), products)
        for name, a, b in zip(["output", "x"] + [f"weight {k}" for k in range(3)] + [f"bias {k}" for k in range(3)],
                              results["onednn"], want):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5, msg=lambda m: f"{rows} rows, {name}: {m}")
        if rows <= native.OWN_MAX_ROWS and native.few_rows_products():     # a CPU with AVX-512
            assert not torch.equal(results["onednn"][3], results["blas"][3]), rows     # the 64x37 layer's


def test_compiled_graphs_run_the_mlp_op_for_the_batches_its_products_gain_at(products, monkeypatch):
    """Where :func:`native.fused_mlp` takes the op: with oneDNN's (and on a CPU with AVX-512 the
    library's own) products in float32 from 2 rows with a gradient, and without one from 4 to
    ``OWN_MAX_ROWS`` rows and from ``MLP_MIN_ROWS`` on; without AVX-512 from 8 and from
    ``MLP_MIN_ROWS``; in float64, or with BLAS's products, from ``MLP_MIN_ROWS`` with a gradient only."""
    if not native.prepare():
        pytest.skip("no C++ compiler builds the native kernels here")
    from unittest import mock

    def fused(n, grad, dtype=torch.float32):
        x = torch.randn(n, 6, dtype=dtype)
        params = (torch.randn(4, 6, dtype=dtype, requires_grad=grad),)
        with torch.set_grad_enabled(grad), mock.patch.object(torch.compiler, "is_compiling", lambda: True):
            return native.fused_mlp(x, params)

    rows = [1, 2, 3, 4, 8, 16, 17, 31, 32, 100]
    if native.onednn_available():
        products("onednn")
        for few, with_grad, without in ((True, rows[1:], [4, 8, 16, 32, 100]), (False, rows[4:], [32, 100])):
            monkeypatch.setattr(native, "_few_rows", few)
            assert native.few_rows_products() == few
            assert [n for n in rows if fused(n, True)] == with_grad, few
            assert [n for n in rows if fused(n, False)] == without, few
            assert [n for n in rows if fused(n, True, torch.float64)] == [32, 100]
    products("blas")
    assert not native.few_rows_products()
    assert [n for n in rows if fused(n, True)] == [32, 100]
    assert not any(fused(n, False) for n in rows)


def test_the_mlp_op_passes_gradcheck_and_refuses_unpaired_layers_by_name():
    p = _policy(torch.float64)
    weights, biases = _layers(p)
    x = torch.randn(5, 6, dtype=torch.float64, requires_grad=True)
    n = len(weights)
    assert torch.autograd.gradcheck(lambda x, *q: native.mlp_relu(x, list(q[:n]), list(q[n:])), (x, *weights, *biases))
    with pytest.raises(RuntimeError, match="weights and biases: one of each per layer"):
        torch.ops.quadtorch.mlp_relu(x, weights, biases[:-1], False)
    with pytest.raises(RuntimeError, match="hidden: one activation per hidden layer"):
        torch.ops.quadtorch.mlp_relu_backward(x[:, :4], x, weights, [], False)


@pytest.mark.filterwarnings("ignore:Your compiler for AOTAutograd")     # torch's recording backend
def test_a_compiled_policy_with_gradients_runs_its_layers_as_one_op_each_way():
    """``MLPPolicy.forward_fused`` traced with a gradient on the CPU, from ``mlp_min_rows()`` rows on:
    the ReLU layers are one call of the op in the forward graph and one of its backward in the
    backward graph (no elementwise ReLU code), with the eager values and gradients; with fewer rows,
    without a gradient, or with another activation they are traced as torch's modules, as
    ``forward`` always traces them."""
    from torch._dynamo.testing import AotEagerAndRecordGraphs

    def graphs(p, n, grad=True, fused=True):
        x = torch.randn(n, 6, requires_grad=grad)
        torch._dynamo.reset()
        rec = AotEagerAndRecordGraphs()
        with torch.set_grad_enabled(grad):
            call = p.forward_fused if fused else p
            got = torch.compile(lambda x: call(x).sin().sum(), backend=rec, fullgraph=True)(x)
            want = p(x).sin().sum()
        if grad:
            params = [x, *p.parameters()]
            for a, b in zip(torch.autograd.grad(got, params), torch.autograd.grad(want, params)):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
        nodes = [str(node.target) for g in (*rec.fw_graphs, *rec.bw_graphs, *rec.graphs)
                 for node in g.graph.nodes if node.op == "call_function"]
        torch._dynamo.reset()
        return ([t for t in nodes if "quadtorch.mlp_relu" in t and "backward" not in t],
                [t for t in nodes if "mlp_relu_backward" in t], [t for t in nodes if "relu" in t or "threshold" in t])

    n = native.mlp_min_rows()
    for inputs in (False, True):
        fwd, bwd, relu = graphs(_policy(torch.float32, inputs), n)
        assert len(fwd) == 1 and len(bwd) == 1 and len(relu) == 2, (fwd, bwd, relu)  # the op's two calls only
    for p, rows, grad in ((_policy(torch.float32), n - 1, True), (_policy(torch.float32), n, False),
                          (_policy(torch.float32, activation="tanh"), n, True)):
        fwd, bwd, _ = graphs(p, rows, grad)
        assert not fwd and not bwd
    fwd, bwd, _ = graphs(_policy(torch.float32), n, fused=False)
    assert not fwd and not bwd


# ---------------------------------------------------------------- many steps' random numbers in one call
@pytest.mark.parametrize("task, obs, overrides", [
    ("hover", "state", {}),
    ("hover", "state", {"noise": {"position": 0.01}, "wind": {"force_std": 0.05, "gust_std": 0.05},
                        "randomization": {"thrust_scale": [0.95, 1.05], "drag_scale": [0.5, 1.5], "mass_scale": [0.9, 1.1]},
                        "init": "mix"}),
    ("hover", "features", {"noise": {"pixel": 1.0, "dropout": 0.1}}),
    ("track", "state", {}),
])
def test_a_rollouts_draws_in_one_call_are_those_of_single_steps_bit_for_bit(task, obs, overrides):
    """The op's draws for a rollout (``Stepper._draws``) are the numbers of as many ``draw_step`` calls,
    bit for bit, and leave the generator where they leave it: resets, noise, gusts, vehicles."""
    from conftest import make_task
    from torch.utils._pytree import tree_flatten, tree_unflatten

    stepper = make_task(num_envs=5, obs=obs, randomize=True, task_overrides=overrides, task=task).stepper
    t = stepper.task
    with native.using("on"):
        for n in (1, 5, 17):
            a, b = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
            assert native.step_draws(t.step_draw_plan(n, t.init), 3, torch.Generator(), t.dtype) is not None
            got = stepper._draws(n, 12, a)
            rows, spec = stepper._step_draws(n, 12, b)
            want = tree_unflatten([None if c[0] is None else torch.stack(c) for c in zip(*rows)], spec)
            (got_leaves, got_spec), (want_leaves, want_spec) = tree_flatten(got), tree_flatten(want)
            assert got_spec == want_spec
            for x, y in zip(got_leaves, want_leaves):
                assert (x is None and y is None) or torch.equal(x, y)
            assert torch.equal(a.get_state(), b.get_state())
    with native.using("off"):      # the caller draws them itself
        assert native.step_draws([(True, (2, 3))], 4, torch.Generator(), torch.float32) is None


def test_the_draws_op_refuses_a_tensor_of_another_step_count_by_name():
    with native.using("on"):
        with pytest.raises(ValueError, match=r"out\[1\]"):
            torch.ops.quadtorch.step_draws([torch.empty(4, 3), torch.empty(5, 3)], [1, 0], torch.Generator())
        with pytest.raises(ValueError, match="normal"):
            torch.ops.quadtorch.step_draws([torch.empty(4, 3)], [1, 0], torch.Generator())
