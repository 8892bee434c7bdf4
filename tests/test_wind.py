"""Wind: the force acts as configured, its draws are seeded, the surrogate forward still equals the full model."""
from __future__ import annotations

import math

import pytest
import torch

from conftest import make_task
from quadtorch.errors import ConfigError
from quadtorch.tasks.wind import Wind


def _hover_step(wind: dict, grad: str = "none", n: int = 8, seed: int = 1):
    task = make_task(num_envs=n, grad=grad, task_overrides={"wind": wind})
    s0 = task.task.reset(torch.Generator().manual_seed(seed))
    u = task.u_hover.expand(n, 4).clone()
    s1, out = task.task.step(s0, u, torch.Generator().manual_seed(2), auto_reset=False)
    return task, s0, s1


def test_constant_force_accelerates_the_vehicle_by_f_over_m():
    task, s0, calm = _hover_step({"force_std": 0.0})
    _, s0w, windy = _hover_step({"force_std": 0.3})
    assert torch.equal(s0.quad.p, s0w.quad.p) and torch.equal(s0.quad.v, s0w.quad.v)   # same initial states
    expected = s0w.wind[:, :3] / task.params.mass * task.dt
    assert torch.allclose(windy.quad.v - calm.quad.v, expected, rtol=0.02, atol=1e-5)
    assert s0w.wind[:, :3].abs().max() > 0.05 and torch.equal(s0w.wind[:, 3:], torch.zeros(8, 3))


def test_no_wind_is_bit_identical_to_a_config_without_it():
    _, _, a = _hover_step({"force_std": 0.0, "gust_std": 0.0})
    task = make_task(num_envs=8, grad="none")
    s0 = task.task.reset(torch.Generator().manual_seed(1))
    b, _ = task.task.step(s0, task.u_hover.expand(8, 4).clone(), torch.Generator().manual_seed(2), auto_reset=False)
    assert torch.equal(a.quad.p, b.quad.p) and torch.equal(a.quad.v, b.quad.v) and a.wind.shape == (8, 0)


def test_wind_statistics_and_gust_correlation():
    wind = Wind(force_std=0.2, gust_std=0.1, gust_time=0.5)
    g = torch.Generator().manual_seed(0)
    w0 = wind.initial(torch.randn(20000, 6, generator=g))
    assert w0[:, :3].std(0).tolist() == pytest.approx([0.2] * 3, rel=0.03)
    w = w0
    for _ in range(25):
        w = wind.advance(w, torch.randn(20000, 3, generator=g), 0.02)
    assert w[:, 3:].std(0).tolist() == pytest.approx([0.1] * 3, rel=0.03)        # stationary
    corr = (w[:, 3:] * w0[:, 3:]).mean(0) / 0.1 ** 2
    assert corr.tolist() == pytest.approx([math.exp(-25 * 0.02 / 0.5)] * 3, abs=0.03)
    assert torch.equal(w[:, :3], w0[:, :3])                                      # the constant part stays


def test_gusts_are_seeded_and_need_a_generator():
    _, _, a = _hover_step({"gust_std": 0.2})
    _, _, b = _hover_step({"gust_std": 0.2})
    assert torch.equal(a.wind, b.wind) and torch.equal(a.quad.v, b.quad.v)
    task = make_task(num_envs=2, task_overrides={"wind": {"gust_std": 0.2}})
    with pytest.raises(ValueError, match="generator"):
        task.task.step(task.state, task.u_hover.expand(2, 4).clone())


@pytest.mark.parametrize("grad", ["simple", "lagged"])
def test_surrogate_forward_equals_the_full_model_with_wind_and_gradients_flow(grad):
    _, _, full = _hover_step({"force_std": 0.3, "gust_std": 0.1}, grad="none")
    task = make_task(num_envs=8, grad=grad, task_overrides={"wind": {"force_std": 0.3, "gust_std": 0.1}})
    s0 = task.task.reset(torch.Generator().manual_seed(1))
    v0 = s0.quad.v.clone().requires_grad_(True)
    s0 = s0._replace(quad=s0.quad._replace(v=v0))
    s1, out = task.task.step(s0, task.u_hover.expand(8, 4).clone(), torch.Generator().manual_seed(2),
                              auto_reset=False)
    assert torch.equal(s1.quad.p.detach(), full.quad.p) and torch.equal(s1.quad.v.detach(), full.quad.v)
    (g,) = torch.autograd.grad(out.reward.sum() + s1.quad.p.sum(), v0)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


@pytest.mark.parametrize("change,key", [
    ({"force_std": -0.1}, "task.wind.force_std"),
    ({"gust_time": 0.0}, "task.wind.gust_time"),
    ({"speed": 3.0}, "task.wind.speed"),
])
def test_bad_wind_settings_name_the_key(change, key):
    with pytest.raises(ConfigError) as e:
        make_task(num_envs=2, task_overrides={"wind": change})
    assert e.value.key == key


def test_the_tracking_task_flies_in_wind_too():
    task = make_task(num_envs=4, task="track", task_overrides={"wind": {"force_std": 0.2, "gust_std": 0.1}})
    s0 = task.task.reset(torch.Generator().manual_seed(1))
    s1, out = task.task.step(s0, task.u_hover.expand(4, 4).clone(), torch.Generator().manual_seed(2))
    assert s1.wind.shape == (4, 6) and torch.isfinite(out.obs).all()
