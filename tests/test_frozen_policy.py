"""The one-call BPTT window's policy with frozen weights in the loop (quadtorch.tasks.frozen_policy)
and the while_loop backward that leaves out what needs no gradient (quadtorch.utils.loop_autograd).
The compiled window against single steps: tests/test_task.py."""
import sys

import pytest
import torch

from quadtorch.policies import MLPPolicy
from quadtorch.tasks import frozen_policy
from quadtorch.utils import loop_autograd
from torch._higher_order_ops.while_loop import while_loop


def _policy(dtype=torch.float64):
    torch.manual_seed(0)
    policy = MLPPolicy(5, [8, 8], torch.zeros(4, dtype=dtype)).to(dtype)
    with torch.no_grad():
        policy.head.weight.normal_()       # an output that depends on the input, unlike the small start's
    return policy


def _rollout(policy, obs, steps, tapped: bool):
    """A toy recurrence of ``steps`` policy steps whose next input depends on the action: the loss's
    weight gradient sums every step's, through the later inputs too."""
    mix = torch.linspace(-1, 1, 20, dtype=obs.dtype).reshape(4, 5)
    taps = frozen_policy.taps(policy, steps, obs.shape[0], 4, obs.shape[1]) if tapped else None
    weights = frozen_policy.frozen(policy) if tapped else None
    loss = 0
    for t in range(steps):
        u = frozen_policy.tapped(policy, weights, obs, taps[t]) if tapped else policy(obs)
        loss = loss + (u.square().sum(-1) * (t + 1)).sum()
        obs = torch.tanh(obs + 0.3 * u @ mix)
    return loss, obs


def test_tapped_policy_has_the_weight_and_input_gradients_of_the_plain_one():
    """Frozen weights in the steps, their gradients from one backward pass over every step's
    observation after them (the pair each step's tap hands on): the same gradients, to float64
    rounding, for the weights and for the first input (whose gradient runs through every step's
    policy with the frozen weights)."""
    policy = _policy()
    obs = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    grads = {}
    for tapped in (False, True):
        policy.zero_grad()
        obs.grad = None
        loss, last = _rollout(policy, obs, 6, tapped)
        (loss + last.sum()).backward()
        grads[tapped] = [p.grad.clone() for p in policy.parameters()] + [obs.grad.clone()]
    for a, b in zip(grads[True], grads[False]):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert all(g.abs().sum() > 0 for g in grads[False])


def test_taps_follow_only_the_parameters_that_require_grad():
    """A parameter that does not require grad (a frozen trunk) is not among the tapped ones, keeps no
    gradient and stays the module's own in the steps; a function without parameters has none."""
    policy = _policy()
    for p in policy.trunk.parameters():
        p.requires_grad_(False)
    names, params = frozen_policy.trained(policy)
    assert names == ("net.4.weight", "net.4.bias") and all(p.requires_grad for p in params)
    loss, _ = _rollout(policy, torch.randn(2, 5, dtype=torch.float64), 3, tapped=True)
    loss.backward()
    assert policy.head.weight.grad is not None and all(p.grad is None for p in policy.trunk.parameters())
    assert frozen_policy.trained(lambda obs: obs) == ((), ())


def test_forward_batched_is_forward():
    """MLPPolicy.forward_batched (the native op with oneDNN's products where they run, else forward):
    forward's values and gradients to float32 rounding."""
    policy = _policy(torch.float32)
    obs = torch.randn(150, 5)
    u, want = policy.forward_batched(obs), policy(obs)
    torch.testing.assert_close(u, want, rtol=1e-5, atol=1e-5)
    du = torch.randn_like(u)
    got = torch.autograd.grad(u, list(policy.parameters()), du)
    ref = torch.autograd.grad(want, list(policy.parameters()), du)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def _loop(x, w, f, steps=5):
    def cond(i, x):
        return i < steps

    def body(i, x):
        return i + 1, torch.tanh(w @ x + f @ x)
    return while_loop(cond, body, (torch.zeros((), dtype=torch.int64), x))[1]


@pytest.mark.skipif(not loop_autograd.available(), reason="this torch's while_loop autograd is not 2.13's")
def test_loop_backward_carries_no_gradient_for_an_input_that_needs_none(monkeypatch):
    """With the replaced backward, a while_loop's backward loop carries gradients for the carry and
    for the weight that requires grad, none for the one that does not (torch's carries one for both);
    the gradients are torch's, the frozen input's ``None`` as before."""
    module = sys.modules["torch._higher_order_ops.while_loop"]
    original = module.while_loop_op
    carried = []

    def spy(cond, body, carried_inputs, additional_inputs):
        carried.append(len(carried_inputs))
        return original(cond, body, carried_inputs, additional_inputs)
    monkeypatch.setattr(module, "while_loop_op", spy)
    torch.manual_seed(0)
    w = (0.5 * torch.randn(3, 3, dtype=torch.float64)).requires_grad_()
    f = 0.5 * torch.randn(3, 3, dtype=torch.float64)
    grads, counts = {}, {}
    for replaced in (False, True):
        x = torch.randn(3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).requires_grad_()
        carried.clear()
        with loop_autograd.frozen_inputs_without_gradient() if replaced else torch.enable_grad():
            out = _loop(x, w, f)
            grads[replaced] = torch.autograd.grad(out.sum(), (x, w))
        counts[replaced] = carried[-1]        # the backward loop's: the count, the carry's and the inputs' gradients
    assert counts == {False: 1 + 1 + 2, True: 1 + 1 + 1}
    for a, b in zip(grads[True], grads[False]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert module.WhileLoopAutogradOp.backward is not loop_autograd._backward     # restored after the trace
