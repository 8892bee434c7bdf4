"""Running a task: the loop owner's compiled step, and a stateful batch over the pure task.

A task (:class:`~quadtorch.tasks.HoverTask` and the tasks registered beside it) is a definition:
``state = task.reset(generator, n)`` and ``state, out = task.step(state, action, generator)`` are
pure functions of tensors and the task holds no episode state, generator or compiled code. What
runs the loop decides the rest:

* :class:`Stepper` -- the task's ``reset`` and ``step`` with their tensor cores wrapped by
  ``torch.compile`` (or not): a trainer, the evaluator, the torchrl env or a benchmark builds one
  and so owns the compilation and its recompile limit; its :meth:`~Stepper.rollout` runs many
  steps without gradients as one call (one compiled loop), its :meth:`~Stepper.window` a BPTT
  window with gradients (one compiled graph per step, the policy inside, or per chunk of steps, or
  one compiled loop and its backward loop);
* :class:`TaskEnv` -- the episodes in flight and their seeded generator around a :class:`Stepper`
  (``env.reset()``, ``env.step(action)``), for code that wants a stateful batch: the torchrl
  adapter, interactive use, tests.
"""
from __future__ import annotations

import contextlib
import functools
from typing import Any, Callable, NamedTuple

import torch
from torch import Tensor
from torch._higher_order_ops.while_loop import while_loop
from torch.utils._pytree import tree_flatten, tree_unflatten

from quadtorch.dynamics import native
from quadtorch.dynamics.full import GRAD_COMPILE_OPTIONS
from quadtorch.dynamics.model import DIFFERENTIABLE_MODES
from quadtorch.errors import NonFiniteError
from quadtorch.utils import inductor_loops, loop_autograd
from quadtorch.tasks import frozen_policy
from quadtorch.tasks.hover import HoverTask, StepOutput, TaskState, copy_state, detach_state, map_state, merge_states


class RolloutRecord(NamedTuple):
    """What :meth:`Stepper.rollout` keeps of its steps, ``[N]`` each: sums over the steps (a
    per-step record would be a ``[T, N]`` buffer rewritten by every step of the compiled loop)."""

    reward: Tensor        # the sum of the steps' rewards (StepOutput.reward: dt * r_t + crash cost)
    terminated: Tensor    # int64, how many episodes crashed (each restarted)
    truncated: Tensor     # int64, how many reached their length without a crash (each restarted)


def raise_recompile_limit(limit: int = 256) -> None:
    """Every task instance (and grad mode) compiles its own variant of the step; torch's default
    limit of 8 variants per function would silently fall back to eager in benchmarks and trainers
    that build several tasks."""
    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(cfg, name) and getattr(cfg, name) < limit:
            setattr(cfg, name, limit)
    if hasattr(cfg, "accumulated_recompile_limit") and cfg.accumulated_recompile_limit < 4 * limit:
        cfg.accumulated_recompile_limit = 4 * limit


def _tuple_leaves(x: Any, out: list) -> list:
    """The leaves of nested tuples and lists (``None`` and tensors), in ``tree_flatten``'s order."""
    if isinstance(x, (tuple, list)):
        for y in x:
            _tuple_leaves(y, out)
    else:
        out.append(x)
    return out


def episode_generator(task: HoverTask, seed: int) -> torch.Generator:
    """A loop's generator of episodes, seeded with ``seed``; its stream starts after one reset draw
    of ``task.num_envs`` states, where a task's own generator stood once it had drawn its first
    episodes (as :class:`TaskEnv` still does), so that a seed gives the runs it always gave."""
    g = torch.Generator(device=task.device).manual_seed(int(seed))
    task.draw_noise(task.num_envs, task.init, g)
    return g


def requires_grad_flags(state: TaskState) -> tuple[bool, ...]:
    """Which tensors of ``state`` carry autograd history, in field order."""
    flags: list[bool] = []
    map_state(lambda x: flags.append(x.requires_grad) or x, state)
    return tuple(flags)


def with_requires_grad(state: TaskState, flags: tuple[bool, ...]) -> TaskState:
    """``state`` whose tensors require grad where ``flags`` says (as leaves; the others as they are).

    Dynamo guards on ``requires_grad``: the first step of a BPTT window starts from a state
    without history and every later step from one with it, so without this a compiled step is
    compiled twice (forward and backward each time). Values and parameter gradients are unchanged."""
    it = iter(flags)

    def mark(x: Tensor) -> Tensor:
        return x.detach().requires_grad_() if next(it) and not x.requires_grad else x
    return map_state(mark, state)


def later_step_flags(task: HoverTask, state: TaskState, policy: Callable[[Tensor], Tensor], grad: str
                     ) -> tuple[bool, ...]:
    """The ``requires_grad`` flags a step's output has under ``policy`` and gradient mode ``grad``
    (one eager step of one environment of ``state``): what :func:`with_requires_grad` gives a
    window's start so that all its steps run one compiled variant. While the C++ full model is being
    built in the background the step runs the torch code (the same flags), so that the window's
    compile overlaps the build rather than waiting for it."""
    probe = map_state(lambda x: x[:1].detach(), state)
    rng = torch.Generator(device=task.device).manual_seed(0)
    with native.probing():
        nxt, _ = task.step(probe, policy(task.observe(probe)), rng, grad, auto_reset=False)
    return requires_grad_flags(nxt)


# inductor options of the per-step graph on the CPU: no SIMD code. Inductor vectorises the innermost
# axis, here the state's 3- and 4-element ones, as masked 8-lane loops; scalar code runs as fast
# and compiles faster (docs/benchmarks.md, "Levers measured in session 20")
_CPU_STEP_OPTIONS = {"cpp.simdlen": 1}
# inductor options of every graph on the CPU: the vector instruction sets are those the CPU reports
# (cpuid), without inductor's check build of ATen's vector headers for each of them, a large part
# of a first compile in a fresh cache (docs/benchmarks.md, "Levers measured in session 26"). A
# compiler that could not build them would fail the kernels' build, loudly, not give other values.
# Inductor keeps the answer per process: the first graph compiled decides it for every later one
_CPU_OPTIONS = {"cpp.vec_isa_ok": True}
# inductor options of every graph the stepper compiles: no size and stride assertion per tensor in
# each call of the graph's Python wrapper (dozens in a step), a fixed cost that is much of a call at
# small batches (docs/benchmarks.md, "Levers measured in session 26"). Dynamo's guards check the
# inputs' sizes and strides already; what the assertions check besides is that the kernel's op
# returns the layout its fake promises, which tests/test_native.py and the compiled-against-eager
# tests hold
_WRAPPER_OPTIONS = {"size_asserts": False}


def _graph_options(device: torch.device, grad: str | None) -> dict:
    """Inductor options of every graph the stepper compiles on ``device`` with gradient mode ``grad``:
    a graph of grad=full may differentiate through the full model's torch code, so it compiles with
    ``full.GRAD_COMPILE_OPTIONS`` (no buffer reuse, no in-place writes; their cost where the kernel's
    backward runs: docs/benchmarks.md, "Levers measured in session 25")."""
    return {**_WRAPPER_OPTIONS, **(_CPU_OPTIONS if device.type == "cpu" else {}),
            **(GRAD_COMPILE_OPTIONS if grad == "full" else {})}


def _step_options(device: torch.device, grad: str | None) -> dict:
    """Inductor options of a compiled step or window step (one call per step)."""
    return {**_graph_options(device, grad), **(_CPU_STEP_OPTIONS if device.type == "cpu" else {})}


# the one-call loops on the CPU: a matrix product of at most this many rows (the policy's layers at
# small batches) becomes inductor's own fused multiply-and-sum loop (torch's ``decompose_mm_pass``)
# instead of a BLAS call, whose small-product path runs far below memory speed there; at more rows
# the BPTT window's backward gained nothing (docs/benchmarks.md, "Levers measured in session 22")
_CPU_SMALL_PRODUCT_ROWS = 4
# the one-call loops on the CPU of at most this many rows run every kernel on one thread: a product of
# one or two rows split over the threads costs more in their start and join than it saves
# (docs/benchmarks.md, "Levers measured in session 29": the rollout gains, the BPTT window ties).
# Inductor runs a kernel on one thread where a thread's share would be under ``cpp.min_chunk_size``
# iterations: set above the largest kernel of such a loop (a product of 2 x 512 x 512)
_CPU_SERIAL_ROWS = 2
_CPU_SERIAL_CHUNK = 1 << 24


def _loop_options(device: torch.device, grad: str | None = None, rows: int | None = None, **cpu_options) -> dict:
    """Inductor options of a one-call loop on ``device`` with gradient mode ``grad``, compiled for
    batches of ``rows`` environments (``None``: any)."""
    options = _graph_options(device, grad)
    if device.type != "cpu":
        return options
    if rows is not None and rows <= _CPU_SERIAL_ROWS:
        cpu_options = {**cpu_options, "cpp.min_chunk_size": _CPU_SERIAL_CHUNK}
    # torch 2.13 reads the pass's threshold from its module, not from the options: set it there; only
    # graphs whose options ask for the pass run it, so other compiles are unchanged
    if (pass_module := _decompose_pass()) is not None:
        pass_module.cpu_max_first_dimension_decomposition = _CPU_SMALL_PRODUCT_ROWS
    return {**options, **cpu_options, **_decompose_options(_CPU_SMALL_PRODUCT_ROWS)}


def _decompose_pass():
    """torch 2.13's module of inductor's product decomposition (``decompose_mm_pass``), which reads its
    threshold of rows from itself; ``None`` in a torch without it (which ignores the option)."""
    try:
        from torch._inductor.fx_passes import decompose_mem_bound_mm as module
    except ImportError:
        return None
    return module if hasattr(module, "cpu_max_first_dimension_decomposition") else None


def _decompose_options(rows: int) -> dict:
    """The inductor options that run the product decomposition up to ``rows`` rows: what the compile
    cache's key sees of the threshold (the pass itself reads its module's, :func:`_decompose_pass`)."""
    return {"post_grad_fusion_options": {"decompose_mm_pass": {"cpu_max_first_dimension_decomposition": rows}}}


# the one-call window's backward loop on the CPU: with inductor's C++ wrapper. Its Python wrapper
# spends most of a small batch's step allocating the loop's buffers and calling its kernels one by
# one. The wrapper's code built apart from its kernels: the same speed, a shorter first compile
# (docs/benchmarks.md, "Levers measured in session 37")
_CPU_WINDOW_BACKWARD_OPTIONS = {"cpp_wrapper": True, "cpp_wrapper_build_separate": True}
# the one-call window's backward loop of at most _CPU_SERIAL_ROWS environments: every matrix product
# of at most this many rows becomes inductor's fused multiply-and-sum loop, the weight gradients'
# outer products included (their rows are the layers' widths), which inductor then adds to the
# loop's running sums in the same kernel instead of a BLAS call and a copy of each sum per step;
# and unlike the forward loop's (_CPU_SERIAL_CHUNK), the kernels' loops of at least this many
# iterations (those over a layer's weights) run on all threads, which measured faster there
_CPU_WINDOW_BACKWARD_PRODUCT_ROWS = 2048
_CPU_WINDOW_BACKWARD_CHUNK = 4096


def _forward_options(device: torch.device) -> dict:
    """Inductor options of a one-call window's forward graph on ``device``, on top of the loop's own
    (:func:`_loop_options`): on the CPU its backward's C++ wrapper (:data:`_CPU_WINDOW_BACKWARD_OPTIONS`),
    for the same reason. Torch 2.13 has none for that loop (``while_loop_stack_output``, which keeps
    every step's carry): quadtorch's (:mod:`quadtorch.utils.inductor_loops`; docs/benchmarks.md,
    "Levers measured in session 39")."""
    return dict(_CPU_WINDOW_BACKWARD_OPTIONS) if device.type == "cpu" else {}


# the backward of a one-call window whose policy's weights are frozen in the loop: without in-place
# buffers. With them, torch 2.13's inductor computed wrong gradients for the lagged surrogate's
# window once the frozen weights' gradient carries were gone (its buffer planning; not isolated
# further), and tests/test_task.py checks every surrogate's window against single steps
_FROZEN_BACKWARD_OPTIONS = {"inplace_buffers": False}


def _backward_options(device: torch.device, rows: int | None, frozen: bool = False) -> tuple[dict, int | None]:
    """Inductor options of a one-call window's backward graph on ``device`` for batches of ``rows``
    environments (``None``: any), its policy's weights ``frozen`` in the loop or not
    (:func:`frozen_policy_weights`), on top of the loop's own (:func:`_loop_options`), and the rows up
    to which its matrix products are decomposed (``None``: as the loop's)."""
    if device.type != "cpu":
        return {}, None
    options = {**_CPU_WINDOW_BACKWARD_OPTIONS, **(_FROZEN_BACKWARD_OPTIONS if frozen else {})}
    if rows is None or rows > _CPU_SERIAL_ROWS:
        return options, None
    product_rows = _CPU_WINDOW_BACKWARD_PRODUCT_ROWS
    return {**options, "cpp.min_chunk_size": _CPU_WINDOW_BACKWARD_CHUNK, **_decompose_options(product_rows)}, product_rows


@contextlib.contextmanager
def _product_rows(rows: int | None):
    """While a graph compiles: torch 2.13's product decomposition with its threshold of rows at
    ``rows`` (it reads it from its module, not from the options); ``None``: as it is."""
    module = _decompose_pass()
    if rows is None or module is None:
        yield
        return
    old = module.cpu_max_first_dimension_decomposition
    module.cpu_max_first_dimension_decomposition = rows
    try:
        yield
    finally:
        module.cpu_max_first_dimension_decomposition = old


# the higher-order ops of the stepper's one-call loops: torch 2.13's FX graph cache refuses a graph
# holding a higher-order op not marked cacheable (all of torch's control flow), though the key it
# computes pickles the loop's condition and body graphs with the rest
_CACHEABLE_OPS = ("torch.ops.higher_order.while_loop", "torch.ops.higher_order.while_loop_stack_output")


@contextlib.contextmanager
def _cacheable(stack_output_cpp: bool = False, frozen: bool = False):
    """While a graph compiles: torch 2.13's compile caches admit what the stepper's graphs hold.
    AOTAutograd's cache refuses a graph with a ``torch.autograd.Function`` (the surrogate's, the C++
    kernel's; opt-in, its forward and backward graphs traced into the key), inductor's FX graph cache
    one with a while loop (:data:`_CACHEABLE_OPS`); refused, every process traced, lowered and
    generated every graph anew, the C++ build alone cached (docs/benchmarks.md, "Levers measured in
    session 38"). Patched for the compile only, so other compiles in the process are unchanged."""
    from torch._functorch import config as functorch_config
    from torch._inductor import config as inductor_config
    marked = {**inductor_config.unsafe_marked_cacheable_functions,
              **{name: torch.__version__ for name in _CACHEABLE_OPS}}
    if frozen:
        # a loop whose backward this project traces (loop_autograd) is keyed apart, by its version; so
        # are the backward's own options, which the inner compile patches in after the key is made
        options = ",".join(f"{k}={v}" for k, v in sorted(_FROZEN_BACKWARD_OPTIONS.items()))
        marked[_CACHEABLE_OPS[0]] = f"{torch.__version__}+quadtorch-grad-{loop_autograd.VERSION}-{options}"
    if stack_output_cpp:
        # the cache keys the marks: a loop whose C++ wrapper this project generates is keyed apart,
        # by the generator's version
        marked[_CACHEABLE_OPS[1]] = f"{torch.__version__}+quadtorch-cpp-{inductor_loops.VERSION}"
    with functorch_config.patch(autograd_cache_allow_custom_autograd_functions=True), \
            inductor_config.patch(unsafe_marked_cacheable_functions=marked):
        yield


def _backend(options: dict, backward: dict | None = None, product_rows: int | None = None,
             forward: dict | None = None, frozen: bool = False) -> Callable:
    """The ``torch.compile`` backend of every graph the stepper compiles: inductor with ``options``,
    its compile caches admitting the graph (:func:`_cacheable`); for a backward graph ``backward``
    on top of the options and its products decomposed up to ``product_rows`` rows
    (:func:`_backward_options`), for the forward graph of a graph with a backward ``forward``
    (:func:`_forward_options`). ``torch.compile`` takes one set of options for both graphs; this is
    inductor's own compile, whose inner compile of each graph patches the rest in. Where
    ``forward`` asks for the C++ wrapper, it also generates a loop that keeps every step's carry
    (:mod:`quadtorch.utils.inductor_loops`), which its key in the caches names. With ``frozen`` (a
    window whose policy's weights are frozen in the loop: :func:`frozen_policy_weights`), a loop's
    backward is traced without gradients for the loop's inputs that need none
    (:mod:`quadtorch.utils.loop_autograd`), also named in the key."""
    forward, backward = forward or {}, backward or {}
    stacks = bool(forward.get("cpp_wrapper"))

    def inner(gm, example_inputs, **kwargs):
        from torch._inductor import config as inductor_config
        from torch._inductor.compile_fx import compile_fx_inner
        extra = backward if kwargs.get("is_backward") else forward
        # a backward graph may compile at the first backward call, outside the backend's own call
        with _cacheable(stacks, frozen):
            if not extra:
                return compile_fx_inner(gm, example_inputs, **kwargs)
            # the C++ wrapper is the inner compile's argument, not an option read there
            kwargs["cpp_wrapper"] = bool(extra.get("cpp_wrapper", kwargs.get("cpp_wrapper", False)))
            with inductor_config.patch({k: v for k, v in extra.items() if k != "cpp_wrapper"}), \
                    _product_rows(product_rows if extra is backward else None), \
                    (inductor_loops.stack_output_cpp_wrapper() if kwargs["cpp_wrapper"] else contextlib.nullcontext()):
                return compile_fx_inner(gm, example_inputs, **kwargs)

    def backend(gm, example_inputs):
        from torch._inductor.compile_fx import compile_fx
        # the backward is traced here, with the forward
        with _cacheable(stacks, frozen), \
                (loop_autograd.frozen_inputs_without_gradient() if frozen else contextlib.nullcontext()):
            return compile_fx(gm, example_inputs, inner_compile=inner, config_patches=options)
    return backend


def one_call_faster(device: torch.device, rows: int) -> bool:
    """Whether a compiled BPTT window of ``rows`` environments on ``device`` runs faster as one call
    (:meth:`Stepper.window` with ``one_call``) than as one call per step, what BPTT's
    ``algo.loop=auto`` asks: on the CPU at most :data:`_CPU_SERIAL_ROWS` environments, the loops
    compiled for their size; from three on the two measured alike, off the CPU not measured
    (docs/benchmarks.md, "Levers measured in session 37" and "... in session 38")."""
    return device.type == "cpu" and rows <= _CPU_SERIAL_ROWS


# the one-call window on the CPU of at most this many environments: the policy's weights frozen inside
# the loop and their gradients from one backward pass over the window after it
# (:mod:`quadtorch.tasks.frozen_policy`). At one and two environments the loop's running
# weight-gradient sums cost more than that pass (docs/benchmarks.md, "Levers measured in session
# 40"); larger batches were not measured: the pass's products grow with the batch, and recompute the
# policy's forward, where the sums' cost per step does not grow
_CPU_FROZEN_POLICY_ROWS = 2


def frozen_policy_weights(device: torch.device, rows: int, policy) -> bool:
    """Whether a compiled one-call BPTT window of ``rows`` environments on ``device`` runs ``policy``
    with its weights frozen in the loop (:data:`_CPU_FROZEN_POLICY_ROWS`): a module with parameters
    that require grad, where this torch's loop backward can leave the frozen weights out
    (:func:`quadtorch.utils.loop_autograd.available`)."""
    return (device.type == "cpu" and rows <= _CPU_FROZEN_POLICY_ROWS and loop_autograd.available()
            and bool(frozen_policy.trained(policy)[1]))


def one_call_refusal(task: HoverTask, grad: str, policy=None) -> str | None:
    """Why a compiled one-call BPTT window (:meth:`Stepper.window`) of gradient mode ``grad`` with
    ``policy`` cannot run on ``task``, ``None`` where it can: with grad=full through the full model's
    torch code (off the CPU, or ``native=false``) torch 2.13's inductor fails to compile the loop
    ("both a fallback and a decomp for same op: aten.clamp.default"); a policy with a fixed input
    layer (``policy.inputs``: the feature policy's pose inputs, concatenated to the observation) gives
    the observation's carry a gradient with other strides than its start's, which the backward loop
    refuses to compile. A vehicle parameter that requires grad sends the kernel's interval to the
    torch code too; no trainer of quadtorch does that."""
    if grad == "full" and not native.runs_on(task.device, task.dtype):
        return ("a compiled one-call window with grad=full needs the C++ kernel's backward (the CPU, float32/64, "
                "native auto or true, the kernel built)")
    if getattr(policy, "inputs", None) is not None:
        return ("a compiled one-call window does not compile with a policy input layer (policy.geometry: the "
                "observation's gradient changes its strides from step to step in torch 2.13)")
    return None


def chunk_refusal(task: HoverTask) -> str | None:
    """Why compiled chunks of a BPTT window (:meth:`Stepper.window` with ``chunk`` above 1) cannot
    run on ``task``, in any gradient mode, ``None`` where they can: where the full model runs as
    torch code (off the CPU, ``native=false``, no kernel built) the chunk's region would hold the full
    model's own regions (``full._steps_region``), regions within a region that were not measured and
    whose backward torch 2.13 has misplanned before (``full.GRAD_COMPILE_OPTIONS``); so chunks need
    the C++ kernel. A build under way counts as built (the check does not
    wait for it, so the chunk's compile overlaps the build, as a step's does)."""
    if not native.may_run_on(task.device, task.dtype):
        return ("compiled chunks need the C++ full model (the CPU, float32/64, native auto or true, the kernel "
                "built), in every gradient mode")
    return None


def _one_layout(state: TaskState) -> TaskState:
    """``state`` in one memory layout for every start (a fresh state or the last window's, whose empty
    fields, such as the hover task's reference ``[N, 0]``, come back with other strides): a compiled
    loop or chunk guards on strides."""
    return map_state(lambda x: x.contiguous() if x.numel() else x.new_empty(x.shape), state)


def _rerun_on_failed_build(fn: Callable) -> Callable:
    """``fn`` (compiled), called once more where its graph, traced during the C++ kernel's background
    build, called the kernel and the build failed (:class:`native.BuildFailed`): the second call
    traces the torch code, as ``native=auto`` promises. The graphs are pure, so calling again is safe."""
    def call(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except native.BuildFailed:
            return fn(*args, **kwargs)
    return call


def _compile(fn: Callable, dynamic: bool | None, options: dict, backward: dict | None = None,
             product_rows: int | None = None, forward: dict | None = None, frozen: bool = False) -> Callable:
    """``torch.compile(fn)`` with inductor's ``options`` as the stepper runs its graphs
    (:func:`_rerun_on_failed_build`, :func:`_backend`); with ``backward``, a backward graph compiled
    with those on top and its products decomposed up to ``product_rows`` rows, with ``forward`` the
    forward graph of a graph with a backward; ``frozen``: :func:`_backend`'s."""
    backend = _backend(options, backward, product_rows, forward, frozen)
    return _rerun_on_failed_build(torch.compile(fn, dynamic=dynamic, backend=backend))


class Stepper:
    """``reset`` and ``step`` of ``task``, the step's tensor work compiled when ``compile``.

    The task's argument checks and random draws stay outside the compiled graph; its pure step core
    (:meth:`~quadtorch.tasks.HoverTask.step_core`) is what ``torch.compile`` wraps. The reset
    (:meth:`~quadtorch.tasks.HoverTask.reset_from_noise`) runs eagerly: it runs once per window or
    evaluation, and compiling it cost more than it saved (the automatic resets inside a step are
    part of the compiled core). ``dynamic`` is ``torch.compile``'s: ``False`` specialises on the
    batch size (fastest), ``True`` compiles one kernel for every batch size. Eager and compiled
    steppers draw the same numbers from a generator and give the same states up to float rounding
    (the compiled kernels fuse and reorder operations).
    """

    def __init__(self, task: HoverTask, compile: bool = False, dynamic: bool | None = False):
        if isinstance(task, TaskEnv):
            raise TypeError("task: a Stepper runs the pure task (env.task), not a TaskEnv")
        self.task = task
        self.compiled = bool(compile)
        if self.compiled:
            raise_recompile_limit()
        self._dynamic = dynamic
        # the compiled functions, each built at its first call: the step core and a window's step
        # (the policy inside), one torch.compile per (function, inductor options) in _compiles, found
        # through _by_grad per (function, grad mode) (_compiled); the rollout loops per batch class
        # (_loop_rows); the BPTT window loops per (grad, cost or not, batch class); the chunk graphs per
        # (policy, grad, cost, layout)
        self._compiles: dict = {}
        self._by_grad: dict = {}
        self._blocks: dict = {}
        self._windows: dict = {}
        self._chunks: dict = {}

    def _compiled(self, fn: Callable, grad: str | None) -> Callable:
        """``fn`` (a method of the task or of this stepper) compiled with the step options of gradient
        mode ``grad``: one ``torch.compile`` per kind of options, in which dynamo traces each grad
        mode's variant."""
        if (compiled := self._by_grad.get((fn.__name__, grad))) is None:
            options = _step_options(self.task.device, grad)
            key = (fn.__name__, tuple(sorted(options.items())))
            if key not in self._compiles:
                self._compiles[key] = _compile(fn, self._dynamic, options)
            compiled = self._by_grad[(fn.__name__, grad)] = self._compiles[key]
        return compiled

    def _loop_rows(self, n: int) -> int | None:
        """The batch size a one-call loop of ``n`` environments is compiled for: ``n`` where the loop's
        options depend on it (:func:`_loop_options`), else ``None`` (one compile for every size, each
        size its own graph unless ``dynamic``)."""
        return n if n <= _CPU_SERIAL_ROWS and self.task.device.type == "cpu" else None

    def _window_key(self, grad: str, cost: bool, n: int, frozen: bool) -> tuple:
        """Where :meth:`window` keeps its compiled loop of gradient mode ``grad`` (with a cost or not)
        for ``n`` environments, its policy's weights ``frozen`` or not: one loop per key in ``_windows``."""
        return grad, cost, self._loop_rows(n), frozen

    def reset(self, generator: torch.Generator, n: int | None = None, init: str | None = None) -> TaskState:
        return self.task.reset(generator, n, init)

    def step(self, state: TaskState, action: Tensor, generator: torch.Generator | None = None,
             grad: str | None = None, auto_reset: bool | None = None, init: str | None = None
             ) -> tuple[TaskState, StepOutput]:
        core = self.task.step_core
        if self.compiled:
            core = self._compiled(core, self.task.grad if grad is None else grad)
        return self.task.step(state, action, generator, grad, auto_reset, init, core=core)

    def rollout(self, state: TaskState, steps: int, generator: torch.Generator,
                policy: Callable[[Tensor], Tensor] | None = None, action: Tensor | None = None
                ) -> tuple[TaskState, Tensor, RolloutRecord]:
        """``steps`` policy steps of every environment without gradients, with automatic resets, as
        one call: ``(state, steps, generator, policy) -> (state', obs', record)``.

        The actions are ``policy(obs)`` (a module or function of the observation ``[N, obs_dim]``) or,
        without a policy, the constant ``action`` ``[N, 4]``. The random numbers are those of as many
        calls of :meth:`step` (drawn from ``generator`` in its order before the loop starts), so the
        values are those of stepping one by one, bit for bit eagerly, to float rounding compiled.
        Compiled, the steps run as one ``while_loop`` graph, the policy inside, on the CPU with
        inductor's C++ wrapper: no Python and no guard check per step, which at small batches are
        most of what a step costs. A non-finite action is found after the
        loop (no host sync inside it) and refused naming its environments, as :meth:`step` does; its
        vehicle has crashed and restarted meanwhile, the others are unaffected."""
        task = self.task
        n, steps = state.t.shape[0], int(steps)
        if steps < 1:
            raise ValueError(f"steps: must be at least 1, got {steps}")
        if (policy is None) == (action is None):
            raise ValueError("policy, action: give exactly one")
        if action is not None:
            task.check_action(action, n)
        draws = self._draws(n, steps, generator)
        with torch.no_grad():
            loop = functools.partial(self._rollout_block, fused=False)    # eager: torch's layers, as single steps
            if self.compiled:
                rows = self._loop_rows(n)
                if rows not in self._blocks:
                    options = _loop_options(task.device, rows=rows, cpp_wrapper=True)
                    self._blocks[rows] = _compile(self._rollout_block, self._dynamic, options)
                loop = self._blocks[rows]
            state, obs, record, bad = loop(state, steps, draws, policy, action)
        self._refuse_non_finite(bad)
        return state, obs, record

    def _step_draws(self, n: int, steps: int, generator: torch.Generator) -> tuple[list[tuple], Any]:
        """``steps`` steps' random numbers, drawn in the order single steps draw them: each step's leaves
        (tensors, or ``None``) and the spec of the nested tuples :meth:`HoverTask.draw_step` returns."""
        task = self.task
        leaves, spec = tree_flatten(task.draw_step(n, task.init, generator))
        rows = [tuple(leaves)]
        for _ in range(steps - 1):
            # the draws are nested tuples: a plain walk, since a pytree flatten per step cost more
            # than the step's own draws at small batches
            rows.append(tuple(_tuple_leaves(task.draw_step(n, task.init, generator), [])))
            if len(rows[-1]) != len(leaves):
                raise RuntimeError(f"{type(task).__name__}.draw_step: every step must draw the same nested tuples "
                                   f"(or lists) of tensors (or None), got {len(rows[-1])} leaves after {len(leaves)}")
        return rows, spec

    def _draws(self, n: int, steps: int, generator: torch.Generator):
        """``steps`` steps' random numbers, drawn in the order single steps draw them, stacked ``[T, ...]``:
        on the CPU in one call of the native library where the task gives its draws as a plan
        (:meth:`HoverTask.step_draw_plan`), else by as many calls of :meth:`HoverTask.draw_step`."""
        task = self.task
        if hasattr(task, "step_draw_plan") and \
                (raw := native.step_draws(task.step_draw_plan(n, task.init), steps, generator, task.dtype)) is not None:
            return task.step_draws_from(raw)
        rows, spec = self._step_draws(n, steps, generator)
        return tree_unflatten([None if c[0] is None else torch.stack(c) for c in zip(*rows)], spec)

    def window(self, state: TaskState, steps: int, generator: torch.Generator, policy: Callable[[Tensor], Tensor],
               grad: str, cost: Callable[[Tensor], Tensor] | None = None, one_call: bool = True, chunk: int = 1
               ) -> tuple[TaskState, Tensor]:
        """A BPTT window: ``steps`` policy steps with gradients of mode ``grad`` and automatic resets;
        returns the final state and each environment's differentiable return ``[N]``, its rewards
        (less ``cost(p')`` of each step's new position, when given) until its episode first ends.

        Eager, or with ``one_call=False``, it is one call per step of :meth:`_window_step` (the
        policy, the task's step core, the cost and the return so far; compiled as one graph, forward
        and backward, where the stepper compiles), each step's random numbers drawn as :meth:`step`
        draws them. Compiled with ``one_call``, the steps run as one call: a ``while_loop`` of the
        same step whose backward is another loop (torch's ``while_loop`` autograd keeps each step's
        carry and recomputes the step's graph in the backward), the random numbers drawn before the
        loop as :meth:`rollout` draws them; where :func:`frozen_policy_weights` holds, the policy
        runs on frozen weights in the loop and their gradients come from one backward pass over the
        window's observations after it (:mod:`~quadtorch.tasks.frozen_policy`). Pass ``state`` with the ``requires_grad`` flags a step's
        output has (:func:`with_requires_grad`): every step then runs one compiled variant. A
        non-finite action is refused after the window, naming its environments; a compiled one-call
        window that cannot compile (:func:`one_call_refusal`) is refused before it starts.

        With ``one_call=False`` and ``chunk`` above 1, compiled, each call runs ``chunk`` steps (the
        last call the rest): one graph whose steps are one region that inductor compiles once
        (:meth:`_chunk_graph`), with the values of one call per step to float rounding. Fewer calls
        cost less of torch.compile's fixed overhead per step; the region's compile costs more
        (docs/benchmarks.md, "Levers measured in session 32"). Eager, ``chunk`` changes nothing."""
        task = self.task
        n, steps = state.t.shape[0], int(steps)
        if steps < 1:
            raise ValueError(f"steps: must be at least 1, got {steps}")
        if grad not in DIFFERENTIABLE_MODES:
            raise ValueError(f"grad: a window needs simulator gradients, one of {DIFFERENTIABLE_MODES}, got {grad!r}")
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"chunk: must be a whole number of steps of at least 1, got {chunk!r}")
        if chunk > 1 and one_call:
            raise ValueError(f"chunk: {chunk} steps per call needs one_call=False (one_call runs the whole window)")
        if self.compiled and chunk > 1:
            if (why := chunk_refusal(task)) is not None:
                raise ValueError(f"chunk: {why}: use one call per step (chunk=1)")
            return self._window_chunks(state, steps, generator, policy, grad, cost, chunk)
        if not (self.compiled and one_call):
            step = self._compiled(self._window_step, grad) if self.compiled else self._window_step
            obs = task.observe(state)
            # compiled, the return starts as a zero that requires grad, as every later step's does:
            # dynamo guards on the flag, and a second variant would compile the step again
            ret = obs.new_zeros(n).requires_grad_(self.compiled)
            alive = torch.ones(n, dtype=torch.bool, device=obs.device)
            bad = torch.zeros(n, dtype=torch.bool, device=obs.device)
            for _ in range(steps):
                noise, obs_rand, wind_rand = task.draw_step(n, task.init, generator)
                state, obs, ret, alive, bad = step(state, obs, ret, alive, bad, noise, obs_rand, wind_rand,
                                                   policy, grad, cost, fused=self.compiled)
            self._refuse_non_finite(bad)
            return state, ret
        if (why := one_call_refusal(task, grad, policy)) is not None:
            raise ValueError(f"one_call: {why}: use one call per step (one_call=False)")
        draws = self._draws(n, steps, generator)
        state = _one_layout(state)
        frozen = frozen_policy_weights(task.device, n, policy)
        taps = frozen_policy.taps(policy, steps, n, task.u_hover.shape[-1], task.obs_dim) if frozen else None
        key = self._window_key(grad, cost is not None, n, frozen)
        if key not in self._windows:
            rows = self._loop_rows(n)
            self._windows[key] = _compile(self._window_loop, self._dynamic, _loop_options(task.device, grad, rows=rows),
                                          *_backward_options(task.device, rows, frozen),
                                          forward=_forward_options(task.device), frozen=frozen)
        # the loop's count is a data-dependent size of the stored carries, which inductor compiles
        # only with scalar outputs captured
        with torch._dynamo.config.patch(capture_scalar_outputs=True):
            state, ret, bad = self._windows[key](state, steps, draws, policy, grad, cost, taps)
        self._refuse_non_finite(bad)
        return state, ret

    def _refuse_non_finite(self, bad: Tensor) -> None:
        """Raise :class:`NonFiniteError` naming the environments whose flag in ``bad`` ``[N]`` is set
        (a non-finite action somewhere in a loop), where the task checks actions."""
        if self.task.check_finite and bool(bad.any()):
            raise NonFiniteError(f"action: NaN or Inf in environments {bad.nonzero().flatten().tolist()[:10]}")

    def _window_chunks(self, state: TaskState, steps: int, generator: torch.Generator, policy, grad: str, cost,
                       chunk: int) -> tuple[TaskState, Tensor]:
        """:meth:`window`'s compiled steps, ``chunk`` per call (:meth:`_chunk_graph`); each step's
        random numbers drawn as :meth:`step` draws them, a chunk's before its call."""
        task = self.task
        n = state.t.shape[0]
        state = _one_layout(state)
        obs = task.observe(state)
        ret = obs.new_zeros(n).requires_grad_()     # as a later step's return: one variant of the region
        alive = torch.ones(n, dtype=torch.bool, device=obs.device)
        bad = torch.zeros(n, dtype=torch.bool, device=obs.device)
        carry, spec = tree_flatten((state, obs, ret, alive, bad))
        done = 0
        while done < steps:
            rows, draw_spec = self._step_draws(n, min(chunk, steps - done), generator)
            carry = self._chunk_graph(policy, grad, cost, spec, draw_spec)(tuple(carry), tuple(rows))
            done += len(rows)
        state, _, ret, _, bad = tree_unflatten(list(carry), spec)
        self._refuse_non_finite(bad)
        return state, ret

    def _chunk_graph(self, policy, grad: str, cost, spec, draw_spec) -> Callable:
        """The compiled function of :meth:`_window_chunks`: ``(carry, draws) -> carry`` over the
        window's flattened carry (the state, the observation, the return, the alive and non-finite
        flags: tensors) and one tuple of random numbers per step (tensors, ``None`` where a kind of
        noise is off), built once per policy, gradient mode, cost and layout. Its steps are one
        ``torch.compiler.nested_compile_region`` of :meth:`_window_step`, which dynamo traces once and
        reuses for the chunk's other steps where the region's inputs are tensors or constants and its
        outputs tensors only (hence flat leaves in and out), and inductor compiles once."""
        key = (id(policy), grad, cost, spec, draw_spec)
        if (graph := self._chunks.get(key)) is not None:
            return graph[0]
        m = spec.num_leaves

        def step(*leaves):
            state, obs, ret, alive, bad = tree_unflatten(list(leaves[:m]), spec)
            noise, obs_rand, wind_rand = tree_unflatten(list(leaves[m:]), draw_spec)
            out, out_spec = tree_flatten(self._window_step(state, obs, ret, alive, bad, noise, obs_rand, wind_rand,
                                                           policy, grad, cost, fused=True))
            if out_spec != spec:       # checked while tracing: the compiled graph runs none of this
                raise RuntimeError(f"{type(self.task).__name__}.step_core: a step must return the state's fields "
                                   f"as it takes them, got {out_spec} for {spec}")
            return tuple(out)
        region = torch.compiler.nested_compile_region(step)

        def chunk(carry, draws):
            for d in draws:
                carry = region(*carry, *d)
            return carry
        graph = _compile(chunk, self._dynamic, _step_options(self.task.device, grad))
        # the policy is kept with its graph, so that its id is not reused by another while the key lives
        self._chunks[key] = (graph, policy)
        return graph

    def _window_step(self, state: TaskState, obs: Tensor, ret: Tensor, alive: Tensor, bad: Tensor, noise, obs_rand,
                     wind_rand, policy, grad: str, cost, fused: bool = False):
        """One step of a BPTT window: ``policy``'s action, the task's step core, the return so far
        (the step's reward, less ``cost`` of the new position, added while the episode is ``alive``)
        and the flags of non-finite actions. A function of tensors only, so that it compiles whole
        (:meth:`window`'s steps, one call each or in its loop). With ``fused`` (the compiled per-step
        graph, scalar code on the CPU) a policy with a ``forward_fused`` runs that one
        (:meth:`~quadtorch.policies.MLPPolicy.forward_fused`: its ReLU layers as one native op; the
        loop's graph is SIMD code, where the op was slower: docs/benchmarks.md, session 28)."""
        u = policy.forward_fused(obs) if fused and hasattr(policy, "forward_fused") else policy(obs)
        self.task.check_action(u, obs.shape[0])
        state, obs, r, term, trunc, quad = self.task.step_core(state, u, noise, grad, obs_rand, wind_rand)
        if cost is not None:
            r = r - cost(quad.p)
        return (state, obs, ret + torch.where(alive, r, torch.zeros_like(r)), alive & ~(term | trunc),
                bad | ~torch.isfinite(u).all(-1))

    def _window_loop(self, state: TaskState, steps: int, draws, policy, grad: str, cost, taps: Tensor | None = None):
        """The loop of :meth:`window` (``torch.compile`` traces it whole); with ``taps``, the policy's
        weights frozen in the loop (:mod:`~quadtorch.tasks.frozen_policy`)."""
        task = self.task
        n = state.t.shape[0]
        leaves, tree = tree_flatten(draws)
        obs = task.observe(state)
        weights = frozen_policy.frozen(policy) if taps is not None else None
        flat, spec = tree_flatten((state, obs))
        # the return carries gradient from its first step: a carry whose start needs no gradient gets none
        carry = (torch.zeros((), dtype=torch.int64, device=obs.device), obs.new_zeros(n).requires_grad_(),
                 torch.ones(n, dtype=torch.bool, device=obs.device), torch.zeros(n, dtype=torch.bool, device=obs.device),
                 *flat)

        def cond(i, *_):
            return i < steps

        def body(i, ret, alive, bad, *flat):
            state, obs = tree_unflatten(list(flat), spec)
            at = i.reshape(1)
            noise, obs_rand, wind_rand = tree_unflatten([None if x is None else x.index_select(0, at)[0] for x in leaves], tree)
            step_policy = policy if taps is None else \
                functools.partial(frozen_policy.tapped, policy, weights, row=taps.index_select(0, at)[0])
            state, obs, ret, alive, bad = self._window_step(state, obs, ret, alive, bad, noise, obs_rand, wind_rand,
                                                            step_policy, grad, cost)
            out = [x.clone() for x in tree_flatten((state, obs))[0]]
            return (i + 1, ret, alive, bad, *out)

        out = while_loop(cond, body, carry)
        state, _ = tree_unflatten(list(out[4:]), spec)
        return state, out[1], out[3]

    def _rollout_block(self, state: TaskState, steps: int, draws, policy, action, fused: bool = True):
        """The loop of :meth:`rollout` (``torch.compile`` traces it whole; eagerly torch's own while_loop
        traces it too, which ``fused=False`` keeps to the policy's ``forward``)."""
        task = self.task
        n = state.t.shape[0]
        leaves, tree = tree_flatten(draws)
        obs = task.observe(state)
        count = torch.zeros(n, dtype=torch.int64, device=obs.device)
        flat, spec = tree_flatten((state, obs))
        carry = (torch.zeros((), dtype=torch.int64, device=obs.device), obs.new_zeros(n), count, count.clone(),
                 torch.zeros(n, dtype=torch.bool, device=obs.device), *flat)

        def cond(i, *_):
            return i < steps

        def body(i, reward, terminated, truncated, bad, *flat):
            state, obs = tree_unflatten(list(flat), spec)
            # compiled, a policy with a forward_fused runs it: with oneDNN's products, its ReLU layers as one op
            u = (policy.forward_fused(obs) if fused and hasattr(policy, "forward_fused") else policy(obs)) \
                if policy is not None else action
            at = i.reshape(1)
            noise, obs_rand, wind_rand = tree_unflatten([None if x is None else x.index_select(0, at)[0] for x in leaves], tree)
            state, obs, r, term, trunc, _ = task.step_core(state, u, noise, "none", obs_rand, wind_rand)
            # a while_loop's body may not return its inputs: the state's unchanged fields are copied
            out = [x.clone() for x in tree_flatten((state, obs))[0]]
            return (i + 1, reward + r, terminated + term.long(), truncated + trunc.long(),
                    bad | ~torch.isfinite(u).all(-1), *out)

        out = while_loop(cond, body, carry)
        state, obs = tree_unflatten(list(out[5:]), spec)
        return state, obs, RolloutRecord(out[1], out[2], out[3]), out[4]


class TaskEnv:
    """A stateful batch of ``task.num_envs`` episodes over the pure task, gym-style.

    Holds the episodes in flight (:attr:`state`) and their generator (seeded with ``seed``) and
    steps them with a :class:`Stepper` (``compile``, ``dynamic``). Attributes it does not have are
    the task's (``env.obs_dim``, ``env.u_hover``, ``env.observe(...)``), as a gym wrapper forwards
    them. Built with one reset, so the generator's stream starts after the first episodes' draw.
    """

    def __init__(self, task: HoverTask, seed: int = 0, compile: bool = False, dynamic: bool | None = False):
        self.task = task
        self.stepper = Stepper(task, compile, dynamic)
        self.generator = torch.Generator(device=task.device)
        self.seed(seed)
        self.state: TaskState = self.reset()

    _OWN = ("task", "stepper", "generator", "state")

    def __getattr__(self, name: str) -> Any:
        if name in TaskEnv._OWN:             # not yet set (during construction)
            raise AttributeError(name)
        return getattr(self.task, name)

    def __setattr__(self, name: str, value: Any) -> None:
        # a task setting written here would shadow the task's silently: refuse it by name
        if name not in TaskEnv._OWN and not isinstance(getattr(type(self), name, None), property):
            raise AttributeError(f"TaskEnv.{name}: not the env's own; set the task's (env.task.{name})")
        object.__setattr__(self, name, value)

    @property
    def compiled(self) -> bool:
        return self.stepper.compiled

    @property
    def episode_steps(self) -> int:
        return self.task.episode_steps

    @episode_steps.setter
    def episode_steps(self, steps: int) -> None:      # the task's one setting that may change (a tensor)
        self.task.episode_steps = steps

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def sample_initial(self, n: int | None = None, init: str | None = None) -> TaskState:
        """``n`` initial states of the ``init`` distribution from this env's generator."""
        return self.stepper.reset(self.generator, n, init)

    def reset(self, mask: Tensor | None = None, state: TaskState | None = None, init: str | None = None
              ) -> TaskState:
        """Reset the environments where ``mask`` is true (all when ``None``).

        ``state`` gives the states to start from (``[N, ...]``, only the masked rows are used);
        otherwise they are drawn from the ``init`` distribution. Rows outside the mask keep their
        values and their autograd history.
        """
        fresh = self.sample_initial(init=init) if state is None else state
        self.state = fresh if mask is None else merge_states(mask, fresh, self.state)
        return self.state

    def step(self, action: Tensor, auto_reset: bool = True, grad: str | None = None) -> StepOutput:
        """Advance every environment by one policy step under ``action`` ``[N, 4]`` (physical units).

        With ``auto_reset`` the environments that crashed or reached the episode length start a new
        episode (fresh draws from the task's initial distribution) while the others keep their
        autograd history; the returned observation is then that of the new episode. ``grad`` is the
        gradient mode of this step (``None``: the task's).
        """
        self.state, out = self.stepper.step(self.state, action, self.generator, grad, auto_reset=auto_reset)
        return out

    def rollout(self, steps: int, policy: Callable[[Tensor], Tensor] | None = None, action: Tensor | None = None
                ) -> tuple[Tensor, RolloutRecord]:
        """``steps`` steps without gradients in one call (:meth:`Stepper.rollout`), from the current
        state; returns the last observation and the record (sums over the steps)."""
        self.state, obs, record = self.stepper.rollout(self.state, steps, self.generator, policy, action)
        return obs, record

    def state_snapshot(self) -> TaskState:
        """A detached copy of the current state (what a checkpoint keeps of the episodes in flight)."""
        return copy_state(self.state)

    def restore_state(self, state: TaskState) -> None:
        """Continue from a :meth:`state_snapshot`."""
        self.state = self.task.conform_state(state)

    def detach_(self) -> None:
        """Cut the autograd history of the current state (start of a new training window)."""
        self.state = detach_state(self.state)
