"""PPO (torchrl): collection + loss iterations, determinism, deterministic actions, export, checkpoints."""
from __future__ import annotations

import io
import math

import pytest
import torch

from quadtorch.config import load_config, make_task
from quadtorch.errors import ConfigError
from quadtorch.policies import export_policy
from quadtorch.tasks.runner import TaskEnv
from quadtorch.training import build_algorithm, build_policy

N, T = 8, 20
SMALL = ["algo=ppo", f"num_envs={N}", "compile=false", f"algo.frames_per_env={T}", "algo.epochs=2",
         "algo.minibatches=2", "policy.hidden=[32,32]", "algo.critic_hidden=[32,32]"]


def _cfg(obs="state", extra=()):
    return load_config(SMALL + [f"obs={obs}", *extra])


def _algo(obs="state", extra=(), seed=0):
    cfg = _cfg(obs, extra)
    torch.manual_seed(seed)
    task = make_task(cfg, grad=cfg.algo.grad)
    return build_algorithm(cfg, task, build_policy(cfg, task))


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


@pytest.mark.parametrize("obs,iters", [("state", 3), ("features", 2)])
def test_train_iterations(obs, iters):
    algo = _algo(obs)
    assert algo.name == "ppo"
    algo.warmup()
    before = _params(algo.gaussian) + _params(algo.critic)
    for i in range(iters):
        m = algo.train_iteration(i)
        for key in ("train_return", "loss", "grad_norm", "lr", "env_steps"):
            assert key in m
        assert m["env_steps"] == N * T
        assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in m.values()), m
        assert m["lr"] == pytest.approx(3e-4)
        assert m["train_return"] < 0          # rewards are costs
        assert m["std"] > 0.05
    after = _params(algo.gaussian) + _params(algo.critic)
    assert any(not torch.equal(a, b) for a, b in zip(before, after))


def test_initial_distribution_and_act_bounds():
    algo = _algo()
    task = algo.task
    assert float(algo.gaussian.std().detach().mean()) == pytest.approx(0.5, abs=1e-6)
    obs = task.observe(algo.batch.state)
    # untrained: the mean starts near hover
    assert torch.allclose(algo.act(obs), task.u_hover.expand(N, 4), atol=2.0)
    # extreme observations still give actions inside the bounds
    wild = 50.0 * torch.randn(64, task.obs_dim)
    u = algo.act(wild)
    assert u.shape == (64, 4)
    assert bool(((u >= task.action_low) & (u <= task.action_high)).all())
    assert torch.equal(u, algo.policy(wild))


def test_std_floor():
    algo = _algo()
    with torch.no_grad():
        algo.gaussian.log_std_excess.fill_(-30.0)
    assert bool((algo.gaussian.std() >= algo.cfg.algo.min_std).all())


def test_deterministic_given_seed_and_warmup_changes_nothing(monkeypatch):
    a = _algo()
    ma = a.train_iteration(0)
    b = _algo()
    # take the warmup path of compile=true, with the stepper eager (tests never compile)
    monkeypatch.setattr(TaskEnv, "compiled", property(lambda self: True))
    b.warmup()
    mb = b.train_iteration(0)
    assert ma == mb
    for p, q in zip(a.gaussian.parameters(), b.gaussian.parameters()):
        assert torch.equal(p, q)


def test_export_policy(tmp_path):
    algo = _algo()
    algo.train_iteration(0)
    task = algo.task
    path = export_policy(algo.policy, task, str(tmp_path / "policy.pt"))
    loaded = torch.jit.load(path)
    state = algo.batch.state
    raw = task.raw_observation(state)
    assert torch.allclose(loaded(raw), algo.act(task.observe(state)), atol=1e-5)


def test_state_dict_round_trip():
    a = _algo()
    a.train_iteration(0)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)

    def load():       # a fresh copy each time (optimizers keep the loaded state tensors themselves)
        buf.seek(0)
        return torch.load(buf, weights_only=False)

    b = _algo(seed=1)
    b.load_state_dict(load())
    for p, q in zip(list(a.gaussian.parameters()) + list(a.critic.parameters()),
                    list(b.gaussian.parameters()) + list(b.critic.parameters())):
        assert torch.equal(p, q)
    assert b.scheduler.last_epoch == a.scheduler.last_epoch == 1
    assert b.optimizer.state_dict()["state"].keys() == a.optimizer.state_dict()["state"].keys()
    obs = torch.randn(5, a.task.obs_dim)
    assert torch.equal(a.act(obs), b.act(obs))
    # resume semantics: both restart their episodes from the restored generator -> identical training
    a.load_state_dict(load())
    torch.manual_seed(7)
    ma = a.train_iteration(1)
    torch.manual_seed(7)
    mb = b.train_iteration(1)
    assert ma == mb


def test_bad_config():
    with pytest.raises(ConfigError, match="algo.grad"):
        _algo(extra=["algo.grad=simple"])
    with pytest.raises(ConfigError, match="algo.minibatches"):
        _algo(extra=[f"algo.minibatches={N * T + 1}"])
    with pytest.raises(ConfigError, match="algo.init_std"):
        _algo(extra=["algo.init_std=0.01"])


def test_run_train_resume_and_export(tmp_path):
    """The whole job (``Run``): training, shared evaluation, checkpoint, resume, TorchScript export."""
    import json

    from quadtorch.training import Run

    tiny_eval = ["eval.every=1", "eval.num_envs=4", "eval.seconds=0.1", "eval.long_seconds=0.1", "progress=false"]
    summary = Run(_cfg(extra=["iterations=2", *tiny_eval]), tmp_path / "a").train()
    assert summary["algo"] == "ppo" and summary["iterations"] == 2 and summary["env_steps"] == 2 * N * T
    assert math.isfinite(summary["final_eval_return"])
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["env_steps"] == 2 * N * T
    exported = torch.jit.load(summary["policy"])
    assert exported(torch.zeros(3, 27)).shape == (3, 4)
    resumed = Run(_cfg(extra=["iterations=3", f"resume={tmp_path / 'a' / 'checkpoint.pt'}", *tiny_eval]),
                  tmp_path / "b").train()
    assert resumed["iterations"] == 3 and resumed["env_steps"] == 3 * N * T
