"""The full model's control interval as a compiled C++ kernel (CPU), with its backward.

Where no gradient has to flow through the full model (the forward pass of the surrogate-gradient
step, every rollout without gradients) :func:`quadtorch.dynamics.full.full_interval` and
:func:`~quadtorch.dynamics.full.full_interval_split` run ``full_model.cpp`` instead of their
torch code: the same equations in the same order, each group of vehicles kept in SIMD registers
over all integration steps of the interval. Where a gradient flows to the state or the commands
(``grad=full``) they run it with the kernel's backward, ``quadtorch::full_interval_vjp``: the
gradient autograd through the torch code gives. CUDA tensors, dtypes other than float32/float64
and gradients that reach the vehicle's parameters keep the torch code.

The kernel is built once per machine and torch version with the system C++ compiler (``$CXX``,
else ``g++``, ``c++`` or ``clang++``; the one torch.compile uses on a CPU) against torch's headers
into ``$QUADTORCH_CACHE_DIR`` (default ``~/.cache/quadtorch``) and loaded as the CPU kernel of the
torch custom op ``quadtorch::full_interval`` (C++ from the dispatcher down, no Python in a call),
which ``torch.compile`` keeps as one opaque call.

``use(mode)`` (the configuration's ``native`` key): ``"auto"`` (default) uses the kernel where it
builds and falls back to the torch code with a warning where it does not, ``"on"`` raises
instead, ``"off"`` always runs the torch code.

A first build takes seconds (parsing torch's headers). ``prepare(background=True)`` (what the
dynamics do in ``auto``) runs it in a thread: eager calls wait for it, while graphs that
``torch.compile`` traces meanwhile already call the op, whose first call waits for the build
(:func:`_wait_for_build`). So the build overlaps a run's first compile instead of preceding it.

The library holds one more op, unrelated to the vehicle: ``quadtorch::mlp_relu``, the policy's ReLU
MLP forward and backward with torch's vectorised kernels and BLAS's or oneDNN's products
(:func:`use_products`), which :meth:`~quadtorch.policies.MLPPolicy.forward_fused` calls in BPTT's
compiled per-step graph, where inductor writes scalar code, and, with oneDNN's products, in the
one-call gradient-free rollout (:func:`fused_mlp`). And one op of no model at all,
``quadtorch::step_draws``: many steps' random numbers in one call (:func:`step_draws`), which the
one-call loops draw before they start.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch
from torch import Tensor

from quadtorch.errors import ConfigError

MODES = ("auto", "on", "off")
SOURCE = Path(__file__).with_name("full_model.cpp")
# -ffp-contract=off: no fused multiply-adds, so that the kernel rounds as torch's element-wise ops do;
# -fno-math-errno / -fno-trapping-math let the vectoriser use sqrt and blends (no value changes)
FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-fopenmp",
         "-shared", "-fPIC", "-std=c++20")
# per-vehicle parameter rows and constants, in the order of the enums of full_model.cpp
VEHICLE_WIDTH, CONSTANT_WIDTH = 22, 45
# one row of the kernel's state: p, R (row-major), v, omega, motor, acc (the QuadState fields)
STATE_SHAPES = ((3,), (3, 3), (3,), (3,), (4,), (3,))
STATE_WIDTH = sum(math.prod(s) for s in STATE_SHAPES)
# one row of the backward's gradients: the state's, then those of the commands before and after the split
GRAD_WIDTH = STATE_WIDTH + 8

_mode = "auto"
_lib = None            # the loaded library, False once building failed
_ready = False         # _lib loaded (a plain flag: what a traced graph may read)
# a graph traced now may call the op: the library loaded, or its background build under way (the op's
# first call then waits, _wait_for_build). A plain flag that a trace reads and dynamo guards: it stays
# set when the build succeeds, and a failed build clears it, so that later calls trace the torch code
_traceable = False
_error = ""            # why building failed
_lock = threading.Lock()
_builder: threading.Thread | None = None     # the background build of prepare(background=True)
_probing = threading.local()                 # inside probing(): eager calls do not wait for that build


def use(mode: str) -> None:
    """Choose where the full model's forward-only intervals run: ``auto``, ``on`` or ``off``."""
    global _mode
    if mode not in MODES:
        raise ConfigError("native", f"must be one of {MODES}, got {mode!r}")
    if mode == "on":
        _library(required=True)
    _mode = mode


def from_config(value) -> str:
    """The mode of the configuration's ``native`` value: ``auto``, or a boolean (``true``: ``on``;
    also as the text ``true`` / ``false`` of a command line)."""
    value = {"true": True, "false": False}.get(value, value) if isinstance(value, str) else value
    if isinstance(value, bool):
        return "on" if value else "off"
    if value in MODES:
        return value
    raise ConfigError("native", f"must be auto, true or false, got {value!r}")


def mode() -> str:
    return _mode


@contextlib.contextmanager
def using(mode_: str):
    """``use(mode_)`` inside the block, the previous mode after it."""
    before = _mode
    use(mode_)
    try:
        yield
    finally:
        use(before)


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "g++", "c++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpuinfo_line(field: str) -> str:
    """The first line of ``/proc/cpuinfo`` for ``field`` (``""`` where there is none)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(field):
                return line
    return ""


def _cpu_key() -> str:
    """What the built library depends on besides its source and flags (-march=native: the CPU)."""
    return f"{platform.machine()} {_cpuinfo_line('flags')}"


def cache_dir() -> Path:
    root = os.environ.get("QUADTORCH_CACHE_DIR")
    return Path(root) if root else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "quadtorch"


def _torch_flags() -> list[str]:
    """Compile and link flags for torch's headers and libraries (those of the running torch)."""
    from torch.utils import cpp_extension

    abi = int(getattr(torch._C, "_GLIBCXX_USE_CXX11_ABI", True))
    libs = cpp_extension.library_paths()
    return [*(f"-I{p}" for p in cpp_extension.include_paths()), f"-D_GLIBCXX_USE_CXX11_ABI={abi}",
            *(f"-L{p}" for p in libs), *(f"-Wl,-rpath,{p}" for p in libs), "-lc10", "-ltorch_cpu"]


def _target() -> tuple[str, Path]:
    """The compiler and the cache path of the library it builds (which may not exist yet)."""
    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set CXX, or install g++)")
    source = SOURCE.read_bytes()
    flags = [*FLAGS, *_torch_flags()]
    key = hashlib.sha256(b"\0".join([source, " ".join(flags).encode(), cxx.encode(), _cpu_key().encode(),
                                      torch.__version__.encode()])).hexdigest()
    return cxx, cache_dir() / f"full_model_{key[:16]}.so"


def _build() -> Path:
    cxx, out = _target()
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)    # built aside, then moved in: atomic
    os.close(fd)
    try:
        res = subprocess.run([cxx, *FLAGS, "-o", tmp, str(SOURCE), *_torch_flags()], capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"{cxx} failed to build {SOURCE.name}:\n{res.stderr[-2000:]}")
        os.replace(tmp, out)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    return out


def _library(required: bool = False):
    global _lib, _ready, _error, _traceable, _few_rows
    with _lock:
        if _lib is None:
            try:
                path = _build()
                lib = ctypes.CDLL(str(path))
                if tuple(lib.quadtorch_layout(i) for i in range(5)) != (VEHICLE_WIDTH, CONSTANT_WIDTH, STATE_WIDTH,
                                                                     GRAD_WIDTH, OWN_MAX_ROWS):
                    raise RuntimeError("full_model.cpp and its Python binding disagree on the parameter layout "
                                       "or on OWN_MAX_ROWS")
                torch.ops.load_library(str(path))      # registers the op's CPU kernel
                _few_rows = bool(lib.quadtorch_layout(5))     # what the build targets decides, if the flags erred
                _lib, _ready, _traceable = lib, True, True
            except Exception as err:       # whatever stops the build or the load: the torch code runs
                _lib, _error, _traceable = False, str(err), False
                if not required:
                    warnings.warn(f"quadtorch: the native full model is not available, the torch code runs "
                                  f"instead (slower): {err}", RuntimeWarning, stacklevel=3)
        if _lib is False and required:
            raise RuntimeError(f"native=on, but the native full model is not available: {_error}")
        return _lib or None


def _enabled(device: torch.device, dtype: torch.dtype) -> bool:
    return _mode != "off" and device.type == "cpu" and dtype in (torch.float32, torch.float64)


def runs_on(device: torch.device, dtype: torch.dtype) -> bool:
    """Whether the kernel (and its backward) runs on tensors of ``device`` and ``dtype``: enabled,
    the CPU, float32/64, and built (building it now where it has not been)."""
    return _enabled(device, dtype) and _library(required=_mode == "on") is not None


def may_run_on(device: torch.device, dtype: torch.dtype) -> bool:
    """:func:`runs_on` without waiting for a background build under way: ``True`` while it builds (a
    build that then fails leaves the torch code running, with ``native=auto``'s warning)."""
    return _enabled(device, dtype) and (_building() or runs_on(device, dtype))


def _building() -> bool:
    """A background build (``prepare(background=True)``) is under way."""
    return _builder is not None and _builder.is_alive()


def _usable(tensors: tuple, graph: bool) -> bool:
    """Enabled, CPU tensors of float32/64, a graph through them or not as asked, and built."""
    t = tensors[0]
    if not _enabled(t.device, t.dtype):
        return False
    if graph != (torch.is_grad_enabled() and any(x.requires_grad for x in tensors if isinstance(x, Tensor))):
        return False
    if torch.compiler.is_compiling():
        return _traceable          # prepare() ran before tracing: no compiler call inside a graph
    if getattr(_probing, "on", False) and _building():
        return False
    return _library(required=_mode == "on") is not None


def applicable(*tensors: Tensor) -> bool:
    """Whether the kernel may run on these inputs without a graph: enabled, on the CPU, float32/64,
    and no autograd graph to build through them."""
    return _usable(tensors, graph=False)


def differentiable(*tensors: Tensor) -> bool:
    """Whether the kernel with its backward may run on these inputs: enabled, on the CPU,
    float32/64, and a gradient to flow through them (else :func:`applicable` is the test)."""
    return _usable(tensors, graph=True)


def prepare(background: bool = False) -> bool:
    """Build and load the kernel (where the mode allows it), so that a compiled graph traced later
    can call it; whether it is available. With ``background`` (in ``auto`` only, where a build is
    needed) the build runs in a thread and ``True`` means under way: eager calls wait for it, and
    graphs traced meanwhile call the op (module docstring)."""
    global _builder, _traceable
    if _mode == "off":
        return False
    if background and _mode == "auto" and _lib is None and not _building():
        with contextlib.suppress(RuntimeError):       # no compiler: _library() below says so
            if not _target()[1].exists():
                _builder = threading.Thread(target=_library, name="quadtorch-native-build")
                _traceable = True
                _builder.start()
                return True
    return _library(required=_mode == "on") is not None


@contextlib.contextmanager
def probing():
    """Eager calls inside the block run the torch code while a background build is under way,
    instead of waiting for it: for probes whose values are thrown away (a step's ``requires_grad``
    flags), never for results."""
    before = getattr(_probing, "on", False)
    _probing.on = True
    try:
        yield
    finally:
        _probing.on = before


# The op's schema and its fake (for tracing) are defined here; its CPU kernel is full_model.cpp's,
# registered when the library loads. Without autograd formula: called only where no graph is built.
_LIBRARY = torch.library.Library("quadtorch", "DEF")
_LIBRARY.define("full_interval(Tensor p, Tensor R, Tensor v, Tensor omega, Tensor motor, Tensor acc, Tensor before, "
                "Tensor after, Tensor? split, Tensor vehicle, Tensor constants, int n_substeps, bool keep_split, "
                "int split_at=-1, bool renorm_at_split=False) -> (Tensor, Tensor)")
# ``n_substeps`` full-model steps of every vehicle; ``before`` until step ``split`` ``[N]`` (each
# vehicle's own) or ``split_at`` (every vehicle's; neither: all steps), ``after`` from then on.
# Returns the end state (attitude re-orthonormalised) and the state at the split (empty without
# ``keep_split``), each ``[N, STATE_WIDTH]`` rows of ``p, R, v, omega, motor, acc``. With
# ``renorm_at_split`` the attitude is re-orthonormalised at ``split_at`` too: the values of two
# calls, one per command. A tensor of another shape, dtype or device is refused by name.


@torch.library.register_fake("quadtorch::full_interval")
def _(p, R, v, omega, motor, acc, before, after, split, vehicle, constants, n_substeps, keep_split, split_at=-1,
      renorm_at_split=False):
    n = p.shape[0]
    return p.new_empty((n, STATE_WIDTH)), p.new_empty((n, STATE_WIDTH) if keep_split else (0,))


_LIBRARY.define("full_interval_vjp(Tensor p, Tensor R, Tensor v, Tensor omega, Tensor motor, Tensor acc, "
                "Tensor before, Tensor after, Tensor? split, Tensor vehicle, Tensor constants, int n_substeps, "
                "int split_at, bool renorm_at_split, Tensor grad) -> Tensor")
# The backward of ``full_interval`` (its end state; the inputs as there): ``grad`` ``[N, STATE_WIDTH]``
# the gradient of the end state's rows, the result ``[N, GRAD_WIDTH]`` the gradients of ``p, R, v,
# omega, motor, acc`` (rows as the state's), ``before`` and ``after``. What autograd through the torch
# code gives, to rounding (tests/test_native.py).


@torch.library.register_fake("quadtorch::full_interval_vjp")
def _(p, R, v, omega, motor, acc, before, after, split, vehicle, constants, n_substeps, split_at, renorm_at_split,
      grad):
    return p.new_empty((p.shape[0], GRAD_WIDTH))


_LIBRARY.define("mlp_relu(Tensor x, Tensor[] weights, Tensor[] biases, bool onednn) -> Tensor[]")
# The policy's MLP with ReLU hidden layers (full_model.cpp's last part): the output ``[N, D_out]``, then
# the hidden layers' activations; the products oneDNN's with ``onednn`` (float32), else BLAS. Its
# backward is ``mlp_relu_backward`` (:class:`_MLPReLU`).


@torch.library.register_fake("quadtorch::mlp_relu")
def _(x, weights, biases, onednn):
    return [x.new_empty((x.shape[0], weights[-1].shape[0])), *(x.new_empty((x.shape[0], w.shape[0]))
                                                               for w in weights[:-1])]


_LIBRARY.define("mlp_relu_backward(Tensor grad, Tensor x, Tensor[] weights, Tensor[] hidden, bool onednn) -> Tensor[]")
# The gradients of ``mlp_relu``'s x, weights and biases, in that order, from its output's gradient.


@torch.library.register_fake("quadtorch::mlp_relu_backward")
def _(grad, x, weights, hidden, onednn):
    return [torch.empty_like(x), *(torch.empty_like(w) for w in weights), *(w.new_empty(w.shape[0]) for w in weights)]


class _MLPReLU(torch.autograd.Function):
    """``mlp_relu`` with ``mlp_relu_backward`` as its backward. The ops themselves have no autograd
    kernel: a compiled graph calls them straight into C++ (an autograd formula registered on the op
    would be a Python kernel on every call, grad mode on or off)."""

    @staticmethod
    def forward(ctx, x: Tensor, onednn: bool, *params: Tensor) -> Tensor:
        n = len(params) // 2
        out = torch.ops.quadtorch.mlp_relu(x, list(params[:n]), list(params[n:]), onednn)
        ctx.save_for_backward(x, *params[:n], *out[1:])     # x, n weights, n - 1 activations
        ctx.onednn = onednn
        return out[0]

    @staticmethod
    def backward(ctx, grad: Tensor):
        x, *rest = ctx.saved_tensors
        n = (len(rest) + 1) // 2
        grads = torch.ops.quadtorch.mlp_relu_backward(grad, x, rest[:n], rest[n:], ctx.onednn)
        return grads[0], None, *grads[1:]


_LIBRARY.define("step_draws(Tensor(a!)[] out, int[] normal, Generator? generator) -> ()")
# Fills each ``out[k]`` ``[T, ...]`` step by step, draw by draw, with torch.randn's (``normal[k]``) or
# torch.rand's numbers.


def step_draws(plan: list[tuple[bool, tuple[int, ...]]], steps: int, generator: torch.Generator,
               dtype: torch.dtype) -> list[Tensor] | None:
    """``steps`` steps' random numbers of ``plan`` (one step's draws in their order, ``(normal, shape)``
    each: ``torch.randn`` where ``normal``, else ``torch.rand``), ``[steps, *shape]`` each: the numbers
    of as many steps drawing one by one from ``generator``, bit for bit, in one call of the library's
    op instead of a Python call per draw. ``None`` where the op does not run (a generator off the CPU,
    a dtype other than float32/64, ``native=false``, the library not loaded yet: a build under way is
    not waited for), for the caller to draw them itself."""
    if not (plan and _ready and _enabled(generator.device, dtype)) or torch.compiler.is_compiling():
        return None
    out = [torch.empty((steps, *shape), dtype=dtype) for _, shape in plan]
    torch.ops.quadtorch.step_draws(out, [int(normal) for normal, _ in plan], generator)
    return out


# the batch from which a compiled step runs the policy as mlp_relu: below it the op's fixed cost per
# call exceeds what it saves (docs/benchmarks.md, "Levers measured in session 28"); with oneDNN's
# products, which gain most over MKL's at a few rows, from fewer (session 34). On CPUs with AVX-512
# the op multiplies at most OWN_MAX_ROWS rows with the library's own products (full_model.cpp,
# ``rows``), faster than BLAS's and oneDNN's calls there, and runs from MLP_MIN_ROWS_FEW rows with a
# gradient, and without one (the one-call rollout, whose loop's own code is faster at fewer rows and
# between the two ranges) from MLP_MIN_ROWS_FEW_NO_GRAD up to OWN_MAX_ROWS and again from
# MLP_MIN_ROWS (session 36).
MLP_MIN_ROWS = 32
MLP_MIN_ROWS_ONEDNN = 8
MLP_MIN_ROWS_FEW = 2
MLP_MIN_ROWS_FEW_NO_GRAD = 4
OWN_MAX_ROWS = 16
# the library's own products need AVX-512's 32 wide registers: with narrower ones their 16-lane sums
# spill and run slower than BLAS's (docs/benchmarks.md, session 36); -march=native targets what the
# CPU reports, and the loaded library's own answer replaces this guess (``_library``)
_few_rows = "avx512f" in _cpuinfo_line("flags").split()


def few_rows_products() -> bool:
    """Whether the op multiplies float32 batches of at most :data:`OWN_MAX_ROWS` rows with the library's
    own products: with oneDNN's products chosen (:func:`use_products`), on a CPU with AVX-512 (float64
    keeps BLAS's)."""
    return _onednn and _few_rows


def mlp_min_rows(grad: bool = True, dtype: torch.dtype = torch.float32) -> int:
    """The batch from which :func:`fused_mlp` runs the op, for the products in use and ``dtype``, in a
    graph with a gradient or (``grad=False``) without one (where, with the library's own products, it
    also skips the batches above :data:`OWN_MAX_ROWS` and below :data:`MLP_MIN_ROWS`)."""
    if not (_onednn and dtype == torch.float32):
        return MLP_MIN_ROWS
    if not _few_rows:
        return MLP_MIN_ROWS_ONEDNN if grad else MLP_MIN_ROWS
    return MLP_MIN_ROWS_FEW if grad else MLP_MIN_ROWS_FEW_NO_GRAD


def _op_rows(n: int, grad: bool, dtype: torch.dtype) -> bool:
    """Whether :func:`fused_mlp` takes the op for a batch of ``n`` rows (:func:`mlp_min_rows`)."""
    return n >= mlp_min_rows(grad, dtype) and (grad or not OWN_MAX_ROWS < n < MLP_MIN_ROWS)


def fused_mlp(x: Tensor, params: tuple[Tensor, ...]) -> bool:
    """Whether a ReLU MLP of ``params`` on ``x`` ``[N, D]`` runs as ``quadtorch::mlp_relu``: inside a
    graph that ``torch.compile`` traces (not an export) with a gradient to its parameters or, with
    oneDNN's products (float32), without one (the gradient-free loops, whose SIMD code beat the op's
    BLAS products but not oneDNN's: docs/benchmarks.md, sessions 28 and 34), on the CPU, in float32/64,
    for the batches :func:`mlp_min_rows` gives, the library built or being built. Eager calls keep
    torch's modules: the op gains only against inductor's code."""
    grad = torch.is_grad_enabled() and any(p.requires_grad for p in (x, *params))
    return (torch.compiler.is_compiling() and not torch.compiler.is_exporting() and x.dim() == 2
            and (grad or (_onednn and x.dtype == torch.float32))
            and _op_rows(x.shape[0], grad, x.dtype)
            and all(p.dtype == x.dtype for p in params)
            and _usable((x, *params), graph=grad))


def batched_mlp(x: Tensor, params: tuple[Tensor, ...]) -> bool:
    """Whether an eager ReLU MLP of ``params`` on ``x`` ``[N, D]``, with a gradient to its
    parameters, runs as ``quadtorch::mlp_relu``: where the op multiplies with oneDNN's products
    (float32), which beat torch's BLAS on the large batches of one backward pass over a whole
    window's observations (:mod:`quadtorch.tasks.frozen_policy`), on the CPU, the library built."""
    return (_onednn and x.dtype == torch.float32 and x.dim() == 2 and not torch.compiler.is_compiling()
            and all(p.dtype == x.dtype for p in params) and _usable((x, *params), graph=True))


def mlp_relu(x: Tensor, weights: list[Tensor], biases: list[Tensor]) -> Tensor:
    """``x`` through the layers ``(weights[k], biases[k])``, ReLU between them (nn.Linear's values),
    as the op ``quadtorch::mlp_relu`` with its backward, the products those of :func:`onednn_products`."""
    return _MLPReLU.apply(x, onednn_products(), *weights, *biases)


PRODUCTS = ("auto", "onednn", "blas")
_products = "auto"


def use_products(mode: str) -> None:
    """Choose the matrix products of ``quadtorch::mlp_relu`` (the configuration's ``products`` key;
    where the op runs: :func:`fused_mlp`):
    ``blas`` (torch's BLAS, as nn.Linear), ``onednn`` (oneDNN's) or ``auto``: oneDNN on x86 CPUs that
    are not Intel's, where the MKL of torch's wheels runs a slower code path than the CPU supports
    (docs/benchmarks.md, session 34), BLAS elsewhere. A process-wide choice, as :func:`use`; graphs
    traced before a change are traced again."""
    global _products, _onednn
    if mode not in PRODUCTS:
        raise ConfigError("products", f"must be one of {PRODUCTS}, got {mode!r}")
    if mode == "onednn" and not onednn_available():
        warnings.warn("products=onednn: this torch does not export oneDNN's product (at::native::mkldnn_matmul, "
                      "or torch was built without oneDNN); the policy's products stay BLAS's", stacklevel=2)
    _products = mode
    _onednn = resolved_products(mode) == "onednn"


def resolved_products(mode: str) -> str:
    """What ``mode`` (one of :data:`PRODUCTS`) multiplies with on this machine: ``onednn`` or ``blas``
    (``onednn`` without torch's entry to it runs BLAS's products: :func:`onednn_available`)."""
    if mode == "auto":
        return "onednn" if _onednn_by_default() else "blas"
    return "onednn" if mode == "onednn" and onednn_available() else "blas"


# torch's exported entry to oneDNN's matrix product, which the library's op calls (full_model.cpp)
_ONEDNN_SYMBOL = "_ZN2at6native13mkldnn_matmulERKNS_6TensorES3_S3_ff"


@functools.cache
def onednn_available() -> bool:
    """Whether this torch exports the oneDNN product the op calls (a symbol of ATen's, not of its
    public headers; the library declares it weak and multiplies with BLAS without it)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        return hasattr(ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so")), _ONEDNN_SYMBOL)
    except OSError:
        return False


def products() -> str:
    return _products


def onednn_products() -> bool:
    """Whether ``quadtorch::mlp_relu`` multiplies with oneDNN (:func:`use_products`); a plain flag that
    a trace reads and dynamo guards."""
    return _onednn


def _onednn_by_default() -> bool:
    if platform.machine().lower() not in ("x86_64", "amd64") or not onednn_available():
        return False
    vendor = _cpuinfo_line("vendor_id").partition(":")[2].strip()
    return vendor not in ("", "GenuineIntel")


_onednn = _onednn_by_default()


class BuildFailed(RuntimeError):
    """A compiled graph traced during the background build called the op, and the build failed: the
    call cannot run, and the next call of the graph traces the torch code (its guard on the flag
    fails). The :class:`~quadtorch.tasks.runner.Stepper` calls its graphs once more on this error."""


def _wait_for_build(name: str, tensors: tuple) -> None:
    """Before the C++ library has registered the op's CPU kernel, a call (of a graph traced during
    the background build) lands here: wait for the build, or say why the op cannot run."""
    if any(isinstance(x, Tensor) and x.device.type != "cpu" for x in tensors):
        raise RuntimeError(f"quadtorch::{name}: the C++ kernels run on CPU tensors only")
    if _library() is None:
        raise BuildFailed(f"quadtorch::{name}: a compiled graph calls the C++ kernels, whose build failed "
                          f"after the graph was traced ({_error}); call the graph again to run the torch code, "
                          f"or set native=false")


def _kernel_before_the_build(name: str):
    def kernel(*args):
        _wait_for_build(name, args)
        return getattr(torch.ops.quadtorch, name).default(*args)
    return kernel


# Until the library loads, calls of the ops reach these kernels; once it has loaded, its CPU kernels
# take precedence over them (a backend's own kernel comes before the composite one), so a call runs
# no Python from then on.
for _name in ("full_interval", "full_interval_vjp", "mlp_relu", "mlp_relu_backward"):
    torch.library.impl(_LIBRARY, _name, "CompositeExplicitAutograd")(_kernel_before_the_build(_name))


def full_interval_op(*args):
    """``torch.ops.quadtorch.full_interval`` (the C++ library loaded first; while tracing, the fake)."""
    if not torch.compiler.is_compiling() and not _ready:     # traced: no guard on _ready
        _library(required=True)
    return torch.ops.quadtorch.full_interval(*args)


def full_interval_vjp_op(*args):
    """``torch.ops.quadtorch.full_interval_vjp`` (the C++ library loaded first; while tracing, the fake)."""
    if not torch.compiler.is_compiling() and not _ready:     # traced: no guard on _ready
        _library(required=True)
    return torch.ops.quadtorch.full_interval_vjp(*args)


def state_rows(x: Tensor) -> tuple[Tensor, ...]:
    """The ``QuadState`` fields of the kernel's rows ``[N, STATE_WIDTH]``, as views."""
    parts = x.split([math.prod(s) for s in STATE_SHAPES], -1)
    return tuple(t.unflatten(-1, s) if len(s) > 1 else t for t, s in zip(parts, STATE_SHAPES))
