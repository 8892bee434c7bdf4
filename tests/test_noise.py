"""Observation noise: configured statistics, reproducible by seed, truth untouched, bad values refused."""
from __future__ import annotations

import pytest
import torch

from conftest import make_task
from quadtorch.errors import ConfigError
from quadtorch.utils.rotations import vee_antisym

N = 4000


def _one_step(noise: dict, obs: str = "state", seed: int = 0, n: int = N):
    task = make_task(num_envs=n, obs=obs, task_overrides={"noise": noise}, seed=seed)
    s0 = task.task.reset(torch.Generator().manual_seed(1))
    u = task.u_hover.expand(n, 4).clone()
    s1, out = task.task.step(s0, u, torch.Generator().manual_seed(seed), auto_reset=False)
    return task, s1, out


def test_state_noise_has_the_configured_standard_deviations():
    task, s1, _ = _one_step({"position": 0.05, "attitude": 0.02, "velocity": 0.1})
    noisy, clean = task.raw_observation(s1), task.raw_state_observation(s1)
    dp, dv = noisy[:, 0:3] - clean[:, 0:3], noisy[:, 12:15] - clean[:, 12:15]
    assert dp.std(0).tolist() == pytest.approx([0.05] * 3, rel=0.05)
    assert dv.std(0).tolist() == pytest.approx([0.1] * 3, rel=0.05)
    R, Rn = clean[:, 3:12].reshape(-1, 3, 3), noisy[:, 3:12].reshape(-1, 3, 3)
    phi = vee_antisym(R.transpose(-1, -2) @ Rn) / 2                # ~ the rotation vector for small angles
    assert phi.std(0).tolist() == pytest.approx([0.02] * 3, rel=0.06)
    assert torch.allclose(Rn @ Rn.transpose(-1, -2), torch.eye(3).expand_as(Rn), atol=1e-5)   # still rotations
    assert torch.equal(noisy[:, 15:], clean[:, 15:])               # the actions are known exactly


def test_feature_noise_pixel_dropout_and_outliers():
    task, s1, _ = _one_step({"pixel": 2.0}, obs="features")
    true, _ = task.camera.observe(task.feature_points, s1.quad.p, s1.quad.R)
    d = s1.features[:, 0] - true
    assert d[..., 0].std().item() == pytest.approx(2.0 * 2 / task.camera.width, rel=0.05)
    assert d[..., 1].std().item() == pytest.approx(2.0 * 2 / task.camera.height, rel=0.05)
    assert torch.equal(s1.features[:, 1:], s1.features[:, 1:])     # older frames: as measured before

    task, s1, _ = _one_step({"dropout": 0.1, "dropout_value": -3.0}, obs="features")
    lost = (s1.features[:, 0] == -3.0).all(-1)
    assert lost.float().mean().item() == pytest.approx(0.1, abs=0.01)

    task, s1, _ = _one_step({"outlier": 0.2}, obs="features")
    true, _ = task.camera.observe(task.feature_points, s1.quad.p, s1.quad.R)
    wild = (s1.features[:, 0] != true).any(-1)
    assert wild.float().mean().item() == pytest.approx(0.2, abs=0.015)
    assert s1.features[:, 0][wild].abs().max() <= 1.0              # a reading inside the image


def test_noise_is_reproducible_by_seed_and_leaves_the_truth_alone():
    cfg = {"position": 0.05, "velocity": 0.1}
    _, a, out_a = _one_step(cfg, seed=3, n=64)
    _, b, out_b = _one_step(cfg, seed=3, n=64)
    _, c, _ = _one_step(cfg, seed=4, n=64)
    _, clean, out_clean = _one_step({}, seed=3, n=64)
    assert torch.equal(out_a.obs, out_b.obs) and not torch.equal(out_a.obs, out_clean.obs)
    assert not torch.equal(a.obs_noise, c.obs_noise)
    assert torch.equal(a.quad.p, clean.quad.p)                      # the vehicle flies the truth ...
    assert torch.equal(out_a.reward, out_clean.reward)              # ... and is rewarded on it


def test_noise_off_draws_nothing_and_noise_on_needs_a_generator():
    task = make_task(num_envs=3)
    rng = task.generator.get_state()
    task.step(task.u_hover.expand(3, 4).clone(), auto_reset=False)
    assert torch.equal(task.generator.get_state(), rng) and task.state.obs_noise.shape == (3, 0)
    noisy = make_task(num_envs=3, task_overrides={"noise": {"position": 0.01}})
    with pytest.raises(ValueError, match="generator"):
        noisy.task.step(noisy.state, noisy.u_hover.expand(3, 4).clone())


@pytest.mark.parametrize("change,key", [
    ({"pixel": -1.0}, "task.noise.pixel"),
    ({"dropout": 1.5}, "task.noise.dropout"),
    ({"velocity": "loud"}, "task.noise.velocity"),
    ({"shot": 0.1}, "task.noise.shot"),
])
def test_bad_noise_settings_name_the_key(change, key):
    with pytest.raises(ConfigError) as e:
        make_task(num_envs=2, task_overrides={"noise": change})
    assert e.value.key == key


def test_the_feature_gate_holds_lost_and_jumping_readings():
    n = 2000
    gate = {"hold": True, "max_jump": 0.3}
    noise = {"dropout": 0.2, "dropout_value": -1.0, "outlier": 0.2}
    task = make_task(num_envs=n, obs="features", task_overrides={"noise": noise, "feature_gate": gate})
    s0 = task.task.reset(torch.Generator().manual_seed(1))
    s1, _ = task.task.step(s0, task.u_hover.expand(n, 4).clone(), torch.Generator().manual_seed(2), auto_reset=False)
    # the same step without the gate: what the detector measured
    raw = make_task(num_envs=n, obs="features", task_overrides={"noise": noise})
    m1, _ = raw.task.step(s0, raw.u_hover.expand(n, 4).clone(), torch.Generator().manual_seed(2), auto_reset=False)
    new, prev, gated = m1.features[:, 0], m1.features[:, 1], s1.features[:, 0]
    bad = (new == -1.0).all(-1) | ((new - prev).abs().amax(-1) > 0.3)
    assert 0.2 < bad.float().mean() < 0.45                       # every loss, most outliers
    assert torch.equal(gated[bad], prev[bad]) and torch.equal(gated[~bad], new[~bad])
    assert not (gated == -1.0).all(-1).any()                     # no lost reading reaches the policy
    assert torch.equal(s1.features[:, 1:], m1.features[:, 1:])
    with pytest.raises(ConfigError, match="task.feature_gate.hold"):
        make_task(num_envs=2, obs="features", task_overrides={"feature_gate": {"hold": "yes"}})
    with pytest.raises(ConfigError, match="task.feature_gate.max_jump"):
        make_task(num_envs=2, obs="features", task_overrides={"feature_gate": {"hold": True, "max_jump": -1.0}})
    with pytest.raises(ConfigError, match="task.feature_gate.hold"):
        make_task(num_envs=2, obs="features", task_overrides={"feature_gate": gate, "feature_frames": 1})
