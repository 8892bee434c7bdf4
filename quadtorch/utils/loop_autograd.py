"""The backward of torch's ``while_loop`` without gradients nobody asked for (torch 2.13).

Torch differentiates a ``while_loop`` (``WhileLoopAutogradOp``) with a backward loop that carries
a running gradient sum for every floating-point tensor the body reads from outside the loop (its
*additional inputs*), whether that tensor requires grad or not: the body's joint graph is traced
with every input requiring grad. For a loop whose body reads a policy's weights through detached
tensors, that is a running weight-gradient sum per step which nothing reads: at one environment,
the read and write of a megabyte per step for a 512x512 layer (docs/benchmarks.md, "Levers
measured in session 40").

:func:`frozen_inputs_without_gradient` replaces that backward, while a graph is traced, by one that
carries gradients only for the additional inputs that require grad; the others get ``None``, as
autograd gives any input that does not require grad. The rest is torch's construction: the
backward loop runs the steps in reverse, each recomputing its step's joint graph from the
carries the forward stacked.
"""
from __future__ import annotations

import contextlib
import functools
import sys

# a marker of this backward for the compile caches' keys: change it when the traced backward changes
VERSION = "1"


def _module():
    """torch's module of ``while_loop`` (its name is shadowed by the function in the package)."""
    import torch._higher_order_ops.while_loop  # noqa: F401  (loads the module)
    return sys.modules["torch._higher_order_ops.while_loop"]


def _backward(ctx, *grads):
    """``WhileLoopAutogradOp.backward`` with gradients for the additional inputs that require grad only."""
    import torch
    import torch.utils._pytree as pytree
    from torch._higher_order_ops.utils import create_bw_fn, fill_none_with_masks, filter_with_masks, materialize_as_graph
    carries, extra = list(ctx.carries), list(ctx.additional_inputs)

    def floating(t):
        return isinstance(t, torch.Tensor) and t.dtype.is_floating_point

    # the carries' gradients flow from step to step: kept for every floating carry, as torch does
    carry_kept = [floating(t) for t in carries]
    extra_kept = [floating(t) and t.requires_grad for t in extra]
    step_vjp = create_bw_fn(ctx.fw_body_fn, tuple(carries + extra))
    start = torch.zeros((), dtype=torch.int64)
    # autograd may pass views: the loop's carries need one layout at every step
    carry_grads = tuple(g.clone(memory_format=torch.contiguous_format) if isinstance(g, torch.Tensor) else g
                        for g in filter_with_masks(list(grads), carry_kept))
    extra_grads = tuple(torch.zeros_like(t) for kept, t in zip(extra_kept, extra) if kept)
    # step k's inputs: the first step's carries, then every step's outputs but the last
    step_inputs = [torch.cat([c.unsqueeze(0), outs[:-1]]) for c, outs in zip(carries, ctx.fw_outputs)]
    for inputs, c in zip(step_inputs, carries):
        inputs.requires_grad_(c.requires_grad)
    _, spec = pytree.tree_flatten((start, carry_grads, extra_grads, ctx.fw_outputs, extra))

    def cond(*flat):
        k, _, _, stacked, _ = pytree.tree_unflatten(list(flat), spec)
        return k < stacked[0].size(0)

    def body(*flat):
        k, carry_g, extra_g, stacked, extra_in = pytree.tree_unflatten(list(flat), spec)
        at = stacked[0].size(0) - k - 1       # the steps in reverse
        step = step_vjp(*(x.select(0, at.item()) for x in stacked), *extra_in, *carry_g)
        d_carry, d_extra = list(step[:len(carries)]), list(step[len(carries):])
        return (k + 1, *filter_with_masks(d_carry, carry_kept),
                *(d + g for d, g in zip(filter_with_masks(d_extra, extra_kept), extra_g)))

    args = (start, *carry_grads, *extra_grads, *step_inputs, *extra)
    keys = (ctx._fw_include_key_set, ctx._fw_exclude_key_set)
    cond_gm = materialize_as_graph(cond, args, *keys, force_enable_grad=True)
    body_gm = materialize_as_graph(body, args, *keys, force_enable_grad=True)
    out = _module().while_loop_op(cond_gm, body_gm, (start, *carry_grads, *extra_grads), (*step_inputs, *extra))
    final_carry, final_extra = list(out[1:1 + len(carry_grads)]), list(out[1 + len(carry_grads):])
    # the op's own arguments (condition, body and the two counts) have no gradient
    return (None, None, None, None, *fill_none_with_masks(final_carry, carry_kept),
            *fill_none_with_masks(final_extra, extra_kept))


@functools.cache
def available() -> bool:
    """Whether this torch has the ``while_loop`` autograd this module replaces (torch 2.13's)."""
    try:
        op = getattr(_module(), "WhileLoopAutogradOp", None)
        from torch._higher_order_ops import utils
    except ImportError:
        return False
    return op is not None and all(hasattr(utils, name) for name in (
        "create_bw_fn", "materialize_as_graph", "filter_with_masks", "fill_none_with_masks"))


@contextlib.contextmanager
def frozen_inputs_without_gradient():
    """While a graph is traced: ``while_loop``'s backward carries no gradient for an additional input
    that does not require grad (:func:`_backward`); torch's own where :func:`available` is false."""
    if not available():
        yield
        return
    op = _module().WhileLoopAutogradOp
    original = op.__dict__["backward"]
    op.backward = staticmethod(_backward)
    try:
        yield
    finally:
        op.backward = original
