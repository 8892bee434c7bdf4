"""torchrl adapter: specs, resets, gradients through step, rollouts, collectors, bad input."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy, check_env_specs, step_mdp

from quadtorch.envs import QuadrotorHoverEnv
from quadtorch.errors import ConfigError, NonFiniteError

F64 = torch.float64


def _env(n=3, **kw) -> QuadrotorHoverEnv:
    kw.setdefault("randomize", False)
    return QuadrotorHoverEnv(num_envs=n, compile=False, **kw)


@pytest.mark.parametrize("obs,dim,name", [("state", 27, "hover"), ("features", 82, "hover"), ("state", 39, "track"),
                                          ("features", 91, "track")])
def test_check_env_specs(obs, dim, name):
    env = _env(3, obs=obs, randomize=True, name=name)
    assert env.task.name == name
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation"].shape == (3, dim)
    assert env.observation_spec["observation"].shape == (3, dim)
    assert env.action_spec.shape == (3, 4)
    lo, hi = env.action_spec.space.low[0], env.action_spec.space.high[0]
    assert torch.allclose(lo, torch.tensor([0.09, -6.0, -6.0, -4.0]))
    assert torch.allclose(hi, torch.tensor([70.0, 6.0, 6.0, 4.0]))


def test_float64_env():
    env = _env(2, dtype=torch.float64)
    check_env_specs(env, seed=0)
    td = env.rollout(3)
    assert td["next", "reward"].dtype == F64 and td["observation"].dtype == F64


def _hover_td(env, td=None):
    td = env.reset() if td is None else td
    td["action"] = env.task.u_hover.expand(env.task.num_envs, 4).clone()
    return td


def test_partial_reset_mask_only_resets_those_envs():
    env = _env(4, randomize=True)
    td = env.reset()
    for _ in range(3):
        td = step_mdp(env.step(_hover_td(env, td)))
    p_before = env.batch.state.quad.p.clone()
    scale_before = env.batch.state.drag_scale.clone()
    assert env.batch.state.t.tolist() == [3, 3, 3, 3]
    mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
    # the reset signal beside the state reached (as a collector's auto-reset passes it): without
    # set_state the "p"/"R" entries are not a state to start from, the masked envs draw fresh ones
    flags = {k: torch.zeros(4, 1, dtype=torch.bool) for k in ("done", "terminated", "truncated")}
    out = env.reset(TensorDict({"_reset": mask, "p": td["p"], "R": td["R"], **flags}, batch_size=[4]))
    t = env.batch.state.t.tolist()
    assert t == [0, 3, 0, 3]
    p_after = env.batch.state.quad.p
    assert torch.equal(p_after[[1, 3]], p_before[[1, 3]])
    assert not torch.equal(p_after[0], p_before[0]) and not torch.equal(p_after[2], p_before[2])
    assert torch.equal(env.batch.state.drag_scale[[1, 3]], scale_before[[1, 3]])
    assert torch.equal(out["p"][[0, 2]], p_after[[0, 2]])
    assert torch.equal(out["observation"][[0, 2]], env.task.observe(env.batch.state)[[0, 2]])
    assert not out["done"].any()


def test_reset_with_given_state():
    env = _env(2)
    p = torch.tensor([[0.3, -0.4, 1.2], [-1.0, 2.0, 0.7]])
    c, s = 0.6, 0.8
    R = torch.stack((torch.eye(3), torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])))
    v = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, -1.0]])
    td = env.reset(TensorDict({"p": p, "R": R, "v": v}, batch_size=[2]), set_state=True)
    assert torch.equal(td["p"], p) and torch.equal(td["R"], R) and torch.equal(td["v"], v)
    assert torch.equal(env.batch.state.quad.p, p)
    assert torch.equal(td["omega"], torch.zeros(2, 3))
    assert torch.allclose(td["observation"][:, :3], 2 * (p - env.task.box_low) / (env.task.box_high - env.task.box_low) - 1)
    # partial reset with a given state only takes the masked rows
    td2 = env.reset(TensorDict({"p": p.flip(0), "R": R.flip(0), "_reset": torch.tensor([[False], [True]])},
                               batch_size=[2]), set_state=True)
    assert torch.equal(env.batch.state.quad.p, torch.stack((p[0], p[0])))
    assert torch.equal(td2["p"][1], p[0]) and torch.equal(td2["R"][1], R[0])
    assert env.batch.state.t.tolist() == [0, 0]
    # torchrl's convention: without set_state a given state is ignored, fresh states are drawn
    td3 = env.reset(TensorDict({"p": p, "R": R}, batch_size=[2]))
    assert not torch.equal(td3["p"], p)
    with pytest.raises(ValueError, match="set_state"):
        env.reset(TensorDict({"p": p}, batch_size=[2]), set_state=True)


def _grad_of_rewards(grad: str, n_steps: int = 4, obs: str = "state", with_obs: bool = False):
    env = _env(2, grad=grad, dtype=F64, obs=obs)
    td = env.reset(TensorDict({"p": torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 1.5]], dtype=F64),
                               "R": torch.eye(3, dtype=F64).expand(2, 3, 3)}, batch_size=[2]), set_state=True)
    a0 = (env.task.u_hover + torch.tensor([2.0, 0.5, -0.3, 0.2], dtype=F64)).expand(2, 4).clone().requires_grad_()
    late = []
    for k in range(n_steps):
        td["action"] = a0 if k == 0 else env.task.u_hover.expand(2, 4).clone()
        td = env.step(td)
        if k >= 2:   # with a delay >= 0.03 s, steps 2.. depend on a0 only through the simulated state
            late.append(td["next", "reward"])
            if with_obs:
                late.append(td["next", "observation"][:, :3])
        td = step_mdp(td)
    return a0, torch.cat(late, dim=-1).sum()


@pytest.mark.parametrize("grad,obs", [("simple", "state"), ("lagged", "state"), ("full", "state"),
                                      ("simple", "features"), ("full", "features")])
def test_gradient_through_env_step(grad, obs):
    a0, loss = _grad_of_rewards(grad, obs=obs, n_steps=4 if obs == "state" else 5, with_obs=True)
    assert loss.requires_grad
    (g,) = torch.autograd.grad(loss, a0)
    assert torch.isfinite(g).all()
    assert (g.abs().sum(-1) > 0).all()


def test_simple_and_full_gradients_agree_in_sign_on_thrust():
    a_s, l_s = _grad_of_rewards("simple")
    a_f, l_f = _grad_of_rewards("full")
    assert torch.equal(l_s.detach(), l_f.detach())            # same forward model
    (g_s,) = torch.autograd.grad(l_s, a_s)
    (g_f,) = torch.autograd.grad(l_f, a_f)
    # extra thrust lifts the vehicle: towards the goal (z = 1) from z = 0.5, away from it from z = 1.5
    assert g_s[0, 0] > 0 and g_f[0, 0] > 0
    assert g_s[1, 0] < 0 and g_f[1, 0] < 0


def test_no_graph_for_grad_none():
    a0, loss = _grad_of_rewards("none")
    assert not loss.requires_grad


def test_rollout():
    env = _env(3)
    td = env.rollout(6)
    assert td.batch_size == torch.Size([3, 6])
    assert td["next", "reward"].shape == (3, 6, 1)
    assert td["observation"].shape == (3, 6, 27)
    assert torch.isfinite(td["next", "reward"]).all()
    assert (td["next", "reward"] <= 0).all()


def test_rollout_with_policy_module_and_auto_reset():
    from tensordict.nn import TensorDictModule

    env = _env(2, task_overrides={"episode_steps": 4})
    u_hover = env.task.u_hover

    class Hover(torch.nn.Module):
        def forward(self, obs):
            return u_hover.expand(obs.shape[0], 4).clone()

    policy = TensorDictModule(Hover(), in_keys=["observation"], out_keys=["action"])
    td = env.rollout(10, policy, break_when_any_done=False)
    assert td.batch_size == torch.Size([2, 10])
    trunc = td["next", "truncated"].squeeze(-1)
    assert trunc[:, 3].all() and trunc[:, 7].all() and trunc.sum() == 4
    # after a truncation the next step starts from a fresh draw, not from the old state
    assert not torch.allclose(td["p"][:, 4], td["next", "p"][:, 3])


def test_step_and_maybe_reset():
    env = _env(3, randomize=True)
    td = _hover_td(env)
    env.batch.state = env.batch.state._replace(t=torch.tensor([149, 10, 149]))
    td, td_next = env.step_and_maybe_reset(td)
    assert td["next", "truncated"].squeeze(-1).tolist() == [True, False, True]
    assert env.batch.state.t.tolist() == [0, 11, 0]
    # rows 0 and 2 were reset to fresh draws; row 1 continues from the step's result
    assert torch.equal(td_next["p"][1], td["next", "p"][1])
    assert not torch.allclose(td_next["p"][0], td["next", "p"][0])
    assert torch.equal(td_next["p"], env.batch.state.quad.p)
    assert not td_next["done"].any()


def test_sync_data_collector():
    try:
        from torchrl.collectors import SyncDataCollector
    except ImportError:          # torchrl 0.15 renamed the single-process collector
        from torchrl.collectors import Collector as SyncDataCollector

    n = 3
    env = _env(n)
    collector = SyncDataCollector(env, RandomPolicy(env.action_spec), frames_per_batch=n * 10,
                                  total_frames=n * 20)
    batches = []
    for batch in collector:
        batches.append(batch)
    collector.shutdown()
    assert len(batches) == 2
    for b in batches:
        assert b.numel() == n * 10
        assert b["next", "reward"].shape[-1] == 1
        assert torch.isfinite(b["next", "reward"]).all()
        assert torch.isfinite(b["observation"]).all()
        a = b["action"]
        assert (a >= env.action_spec.space.low[0]).all() and (a <= env.action_spec.space.high[0]).all()


def test_set_seed_reproduces():
    env = _env(2, randomize=True)
    env.set_seed(5)
    a = env.reset()["p"].clone()
    env.set_seed(5)
    b = env.reset()["p"].clone()
    env.set_seed(6)
    c = env.reset()["p"].clone()
    assert torch.equal(a, b) and not torch.equal(a, c)


# ------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_action_raises(bad):
    env = _env(2)
    td = _hover_td(env)
    td["action"][0, 0] = bad
    with pytest.raises(NonFiniteError, match="action"):
        env.step(td)


def test_wrong_action_shape_raises():
    env = _env(2)
    with pytest.raises(ValueError, match="action"):
        env.batch.step(torch.zeros(2, 5))


@pytest.mark.parametrize("kwargs,key", [(dict(obs="rgb"), "obs"), (dict(grad="exact"), "grad"),
                                        (dict(num_envs=0), "num_envs"), (dict(dtype="float16"), "dtype")])
def test_invalid_env_arguments(kwargs, key):
    args = dict(num_envs=2)
    args.update(kwargs)
    with pytest.raises(ConfigError) as e:
        QuadrotorHoverEnv(**args)
    assert e.value.key == key and key in str(e.value)


def test_invalid_task_override_names_key():
    with pytest.raises(ConfigError) as e:
        QuadrotorHoverEnv(num_envs=2, task_overrides={"delay": 0.0305})
    assert e.value.key == "task.delay"
