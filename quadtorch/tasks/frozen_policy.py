"""The one-call BPTT window's policy with its weights frozen inside the loop and their gradients
from one batched backward pass after it.

A policy step inside a differentiated ``while_loop`` adds its weight gradients to running sums,
one per weight, at every step of the backward loop: at one environment a 512x512 layer's
rank-one update reads and writes a megabyte per step, far below the speed of a matrix product.
The weight gradient of a window is the sum over its steps of ``J_w(obs_t)^T g_t``, where
``g_t`` is the gradient of the loss with respect to step ``t``'s action: given every step's
observation and action gradient, it is one backward pass of the policy over the whole window's
``T x N`` observations, whose products run at matrix-product speed (docs/benchmarks.md, "Levers
measured in session 40").

So, inside the loop, the policy runs on detached copies of its weights (whose gradients the loop's
backward then leaves out: :mod:`quadtorch.utils.loop_autograd`), and its action passes through
:class:`_Tap`. The tap is the identity forward; backward, it passes the action's gradient on to the
observation's path unchanged, and gives the step's row of an extra loop input, the *taps*
``[T, N, 4 + obs_dim]``, the pair (action gradient, observation). The taps come from
:class:`_WeightGradients`, whose backward, after the loop's, receives every step's pair and returns
the weights' gradients. The taps' "gradient" is a channel between these two functions and nothing
else reads it.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn


class _Tap(torch.autograd.Function):
    """``u`` unchanged; backward, ``u``'s gradient on, and for ``row`` (the step's taps) the pair
    ``[du, obs]`` (``obs`` the policy's input, which gets no gradient through the tap)."""

    @staticmethod
    def forward(u: Tensor, obs: Tensor, row: Tensor) -> Tensor:
        return u.clone()

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[1])

    @staticmethod
    def backward(ctx, du: Tensor):
        obs, = ctx.saved_tensors
        return du, None, torch.cat([du, obs.detach()], -1)


class _WeightGradients(torch.autograd.Function):
    """The taps ``[T, N, A + D]`` (zeros) of ``policy``'s trained ``params``; backward, their
    gradients from one backward pass of the policy over the ``T x N`` observations the taps return
    (``policy.forward_batched`` where it has one)."""

    @staticmethod
    def forward(ctx, policy: nn.Module, steps: int, n: int, actions: int, obs_dim: int, *params: Tensor) -> Tensor:
        ctx.policy, ctx.params, ctx.actions = policy, params, actions
        return params[0].new_zeros(steps, n, actions + obs_dim)

    @staticmethod
    def backward(ctx, taps: Tensor):
        du, obs = taps[..., :ctx.actions].flatten(0, 1), taps[..., ctx.actions:].flatten(0, 1)
        with torch.enable_grad():
            u = getattr(ctx.policy, "forward_batched", ctx.policy)(obs)
            grads = torch.autograd.grad(u, ctx.params, du, allow_unused=True)
        return (None,) * 5 + tuple(torch.zeros_like(p) if g is None else g for g, p in zip(grads, ctx.params))


def trained(policy) -> tuple[tuple[str, ...], tuple[Tensor, ...]]:
    """The names and tensors of ``policy``'s parameters that require grad (none where ``policy`` is
    not an ``nn.Module``): what :func:`taps` differentiates."""
    if not isinstance(policy, nn.Module):
        return (), ()
    named = [(k, p) for k, p in policy.named_parameters() if p.requires_grad]
    return tuple(k for k, _ in named), tuple(p for _, p in named)


def taps(policy: nn.Module, steps: int, n: int, actions: int, obs_dim: int) -> Tensor:
    """The taps of a window of ``steps`` steps of ``n`` environments (:func:`tapped`), tied to
    ``policy``'s trained parameters: the loss's gradient reaches them through the taps."""
    return _WeightGradients.apply(policy, steps, n, actions, obs_dim, *trained(policy)[1])


def frozen(policy: nn.Module) -> dict[str, Tensor]:
    """Detached copies of ``policy``'s trained parameters, by name (called where the loop is traced)."""
    names, params = trained(policy)
    return {k: p.detach() for k, p in zip(names, params)}


def tapped(policy: nn.Module, weights: dict[str, Tensor], obs: Tensor, row: Tensor) -> Tensor:
    """``policy(obs)`` with its trained parameters replaced by ``weights`` (:func:`frozen`), through
    the tap of the step's ``row`` of the taps."""
    return _Tap.apply(torch.func.functional_call(policy, weights, (obs,)), obs, row)
