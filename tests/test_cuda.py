"""The same code on an accelerator: steps, gradients, the torchrl env, training and export.

Skipped where the device is missing (CI has no GPU). ``QUADTORCH_TEST_DEVICE`` picks the device
(default ``cuda``); ``QUADTORCH_TEST_DEVICE=cpu`` runs the same checks on the CPU, which is how
the test code itself is exercised on machines without a GPU. On a GPU machine:

    python -m pytest -q tests/test_cuda.py          # or scripts/device_check.sh
"""
from __future__ import annotations

import os

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from conftest import make_task
from quadtorch.config import load_config
from quadtorch.envs import QuadrotorHoverEnv
from quadtorch.tasks import HoverTask
from quadtorch.training import Run
from quadtorch.utils.rotations import exp_so3

DEVICE = os.environ.get("QUADTORCH_TEST_DEVICE", "cuda")


def _available(name: str) -> bool:
    dev = torch.device(name)
    if dev.type == "cuda":
        return torch.cuda.is_available()
    return dev.type == "cpu"


pytestmark = pytest.mark.skipif(not _available(DEVICE), reason=f"device {DEVICE!r} not available")


def _start(task: HoverTask, device) -> None:
    """The same tilted, moving initial states on every device (the generators' streams differ)."""
    n = task.num_envs
    g = torch.Generator().manual_seed(5)
    p = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) + 0.5 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    angle = 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    R = exp_so3(angle)
    v = 0.5 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    w = 0.5 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    t = dict(device=device, dtype=task.dtype)
    task.reset(state=task.state_from(p.to(**t), R.to(**t), v.to(**t), w.to(**t)))


def _rollout(task: HoverTask, actions: torch.Tensor):
    total = torch.zeros((), dtype=task.dtype, device=task.device)
    for a in actions:
        out = task.step(a, auto_reset=False)
        total = total + out.reward.sum()
    return total, out.obs


@pytest.mark.parametrize("grad", ["simple", "lagged", "full"])
@pytest.mark.parametrize("obs", ["state", "features"])
def test_step_and_gradients_match_the_cpu(grad, obs):
    """float64: the device's rewards, observations and action gradients equal the CPU's."""
    g = torch.Generator().manual_seed(1)
    base = torch.tensor([9.81, 0.0, 0.0, 0.0], dtype=torch.float64)
    actions = base + torch.cat((torch.randn(8, 5, 1, generator=g, dtype=torch.float64),
                                0.5 * torch.randn(8, 5, 3, generator=g, dtype=torch.float64)), -1)
    results = {}
    for device in ("cpu", DEVICE):
        task = make_task(5, obs=obs, grad=grad, dtype=torch.float64, device=device)
        _start(task, device)
        a = actions.to(device).requires_grad_()
        total, obs_last = _rollout(task, a)
        (grad_a,) = torch.autograd.grad(total, a)
        results[device] = (total.detach().cpu(), obs_last.detach().cpu(), grad_a.cpu(), task.state.quad.p.detach().cpu())
    for ref, got in zip(results["cpu"], results[DEVICE]):
        torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-9)


def test_compiled_float32_step_matches_eager():
    """The compiled step (the training default) agrees with the eager one on the device."""
    outs = {}
    actions = torch.tensor([9.81, 0.2, -0.1, 0.05]).expand(6, 5, 4).contiguous()
    for compile in (False, True):
        task = make_task(5, grad="lagged", device=DEVICE, compile=compile)
        _start(task, DEVICE)
        a = actions.to(DEVICE).requires_grad_()
        total, obs = _rollout(task, a)
        (grad_a,) = torch.autograd.grad(total, a)
        outs[compile] = (total.detach().cpu(), obs.detach().cpu(), grad_a.cpu())
    for ref, got in zip(outs[False], outs[True]):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_one_call_rollout_on_the_device():
    """``TaskEnv.rollout`` on the device: eagerly the single steps' values, compiled (one while_loop
    graph, the policy inside) the eager ones to float rounding."""
    from quadtorch.policies import MLPPolicy

    torch.manual_seed(0)
    envs = [make_task(4, grad="none", device=DEVICE, seed=2, compile=c) for c in (False, False, True)]
    for env in envs:
        env.episode_steps = 5
    policy = MLPPolicy(envs[0].obs_dim, [32], envs[0].u_hover).to(DEVICE)
    with torch.no_grad():
        reward = torch.zeros(4, device=DEVICE)
        for _ in range(12):
            out = envs[0].step(policy(envs[0].task.observe(envs[0].state)))
            reward = reward + out.reward
        (eager_obs, eager), (got_obs, got) = envs[1].rollout(12, policy), envs[2].rollout(12, policy)
    assert torch.equal(eager.reward, reward) and torch.equal(eager_obs, out.obs)
    torch.testing.assert_close(got.reward, eager.reward, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(got_obs, eager_obs, rtol=1e-4, atol=1e-5)
    assert torch.equal(got.truncated, eager.truncated) and int(eager.truncated.sum()) >= 4


def test_generator_and_state_live_on_the_device():
    task = make_task(4, grad="simple", randomize=True, device=DEVICE)
    task.reset()
    dev = torch.device(DEVICE)
    assert task.generator.device.type == dev.type
    for t in (*task.state.quad, task.state.u_hist, task.state.thrust_scale, task.state.drag_scale):
        assert t.device.type == dev.type
    out = task.step(task.u_hover.expand(4, 4).contiguous())
    assert out.reward.device.type == dev.type and torch.isfinite(out.reward).all()


def test_torchrl_env_specs_on_the_device():
    env = QuadrotorHoverEnv(num_envs=3, device=DEVICE, compile=False)
    check_env_specs(env, seed=0)
    td = env.rollout(3)
    assert td["next", "reward"].device.type == torch.device(DEVICE).type


@pytest.mark.parametrize("algo", ["bptt", "ppo"])
def test_training_on_the_device_exports_a_cpu_policy(tmp_path, algo):
    """A short run on the device; its checkpoint and exported controller load on the CPU."""
    extra = ["algo.frames_per_env=10", "algo.minibatches=2", "algo.epochs=1", "algo.critic_hidden=[16,16]"] \
        if algo == "ppo" else []
    cfg = load_config([f"algo={algo}", f"device={DEVICE}", "compile=false", "progress=false", "num_envs=8",
                       "iterations=2", "eval.every=2", "eval.num_envs=8", "eval.seconds=0.2",
                       "eval.long_seconds=0.2", "policy.hidden=[32,32]", "task.sim_dt=0.005", *extra])
    summary = Run(cfg, tmp_path).train()
    assert torch.isfinite(torch.tensor(summary["final_eval_return"]))
    ckpt = torch.load(tmp_path / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert ckpt["iteration"] == 2
    exported = torch.jit.load(str(tmp_path / "policy.pt"), map_location="cpu")
    cpu_task = make_task(3, grad="none")
    with torch.no_grad():
        u = exported(cpu_task.raw_observation(cpu_task.state))
    assert u.shape == (3, 4) and torch.isfinite(u).all()
