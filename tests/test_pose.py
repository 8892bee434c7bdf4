"""Pose from the image of the ground features (quadtorch.sensors.pose) and the feature policies'
geometric input layer (quadtorch.policies.geometry)."""
from __future__ import annotations

import pytest
import torch

from conftest import make_task
from quadtorch.config import load_config
from quadtorch.errors import ConfigError
from quadtorch.policies.geometry import EXTRA_INPUTS, FeaturePoseInputs
from quadtorch.sensors.pose import (bearing_errors, camera_unproject, pose_from_ground_points, refine_pose,
                                    smallest_eigenvector, solve_spd)


GEO = dict(load_config(["algo=bptt", "obs=features"]).policy.geometry)    # the default's settings


def _task64(n: int = 256, seed: int = 0):
    return make_task(n, obs="features", dtype=torch.float64, randomize=True, seed=seed)


def test_unproject_inverts_the_double_sphere_projection():
    task = _task64()
    cam = task.camera
    g = torch.Generator().manual_seed(1)
    X = torch.randn(4000, 3, generator=g, dtype=torch.float64)
    X[:, 2] = X[:, 2].abs() + 0.05                     # in front of the camera: inside the injective cone
    uv, _ = cam.project_camera(X)
    size = torch.tensor([cam.width, cam.height], dtype=torch.float64)
    b = camera_unproject(cam, uv / size * 2.0 - 1.0)
    assert torch.allclose(b, X / X.norm(dim=-1, keepdim=True), atol=1e-10)


def test_smallest_eigenvector_matches_eigh():
    g = torch.Generator().manual_seed(2)
    A = torch.randn(500, 14, 9, generator=g, dtype=torch.float64)
    S = A.transpose(-1, -2) @ A
    v = smallest_eigenvector(S)
    ref = torch.linalg.eigh(S).eigenvectors[..., 0]
    assert torch.allclose((v * ref).sum(-1).abs(), torch.ones(500, dtype=torch.float64), atol=1e-9)


@pytest.mark.parametrize("init", ["default", "throw"])
def test_pose_is_recovered_from_the_features(init):
    task = _task64(1000)
    q = task.task.reset(task.generator, init=init).quad
    obs, _ = task.camera.observe(task.feature_points, q.p, q.R)
    X = task.camera.world_to_camera(task.feature_points, q.p, q.R)
    # every feature in front of the double-sphere cone (where the projection is one-to-one)
    seen = (X[..., 2] > -task.camera._w2 * X.norm(dim=-1)).all(-1)
    assert seen.float().mean() > 0.95
    p, R = pose_from_ground_points(camera_unproject(task.camera, obs), task.feature_points, task.camera.R_cam_body)
    assert torch.allclose(p[seen], q.p[seen], atol=1e-7)
    assert torch.allclose(R[seen], q.R[seen], atol=1e-7)


def test_pose_gradient_matches_finite_differences():
    task = _task64(3)
    q = task.task.reset(task.generator).quad
    obs, _ = task.camera.observe(task.feature_points, q.p, q.R)
    b = camera_unproject(task.camera, obs).detach().requires_grad_(True)

    def f(b):
        p, R = pose_from_ground_points(b / b.norm(dim=-1, keepdim=True), task.feature_points, task.camera.R_cam_body)
        return p, R

    assert torch.autograd.gradcheck(f, (b,), eps=1e-6, atol=1e-5)


def _layer_task(n=256, **kw):
    task = make_task(n, obs="features", randomize=True, seed=0, **kw)
    return task, FeaturePoseInputs.from_task(task, GEO)


def test_layer_gives_the_state_observation_the_features_imply():
    task, layer = _layer_task()
    state = task.task.reset(task.generator, init="default")
    hover = task.u_hover.expand(task.num_envs, 4)
    for _ in range(3):                                 # three frames in the history
        state, _ = task.task.step(state, hover, task.generator, auto_reset=False)
    obs = task.observe(state)
    x = layer(obs)
    assert x.shape == (task.num_envs, task.obs_dim + EXTRA_INPUTS)
    assert torch.equal(x[:, : task.obs_dim], obs)      # the observation itself is passed on
    ok = x[:, -1] == 1.0
    assert ok.float().mean() > 0.95
    true = task.state_targets(state)                   # [p scaled, vec(R), v / v_bound]
    est = x[:, task.obs_dim:-1]
    assert (est[ok, :12] - true[ok, :12]).abs().max() < 2e-3
    # velocity by a backward difference over 40 ms: close, not exact, under acceleration
    assert (est[ok, 12:] - true[ok, 12:]).abs().max() * task.v_bound < 0.05
    assert torch.all(est[~ok] == 0.0)


def test_layer_flags_a_frame_it_cannot_explain():
    task, layer = _layer_task(4)
    state = task.task.reset(task.generator, init="default")
    obs = task.observe(state)
    assert torch.all(layer(obs)[:, -1] == 1.0)
    raw = task.raw_observation(state).clone()
    raw[1, 0:2] += 0.2                                 # one wild reading in the newest frame
    x = layer(task.encoder(raw))
    assert x[1, -1] == 0.0 and torch.all(x[1, task.obs_dim:-1] == 0.0)
    assert torch.all(x[[0, 2, 3], -1] == 1.0)


def test_first_step_velocity_is_zero_and_layer_scripts():
    task, layer = _layer_task(8)
    obs = task.observe(task.task.reset(task.generator))   # every frame a copy of the first
    x = layer(obs)
    assert (x[:, task.obs_dim + 12:task.obs_dim + 15]).abs().max() < 1e-4
    scripted = torch.jit.script(layer)
    assert torch.equal(scripted(obs), x)
    assert torch.equal(FeaturePoseInputs.from_module(scripted)(obs), x)


def test_two_frames_give_the_first_order_velocity():
    task = make_task(64, obs="features", randomize=True, seed=0)
    state = task.task.reset(task.generator, init="default")
    for _ in range(2):
        state, _ = task.task.step(state, task.u_hover.expand(64, 4), task.generator, auto_reset=False)
    obs = task.observe(state)
    two, three = FeaturePoseInputs.from_task(task, {**GEO, "frames": 2})(obs), FeaturePoseInputs.from_task(task, GEO)(obs)
    ok = (two[:, -1] == 1.0) & (three[:, -1] == 1.0)
    assert ok.float().mean() > 0.9
    torch.testing.assert_close(two[ok, :-4], three[ok, :-4])                  # the same pose
    assert (two[ok, -4:-1] - three[ok, -4:-1]).abs().max() * task.v_bound < 0.1   # velocities 10 ms apart


def test_geometry_settings_are_refused_by_name():
    from quadtorch.training import validate_config
    with pytest.raises(ConfigError, match="policy.geometry.enabled"):
        validate_config(load_config(["algo=bptt", "obs=state", "+policy.geometry={enabled:true,max_residual:0.02,"
                                     "frames:3,detach:true}"]))
    with pytest.raises(ConfigError, match="policy.geometry.enabled"):
        validate_config(load_config(["algo=ppo", "obs=features", "+policy.geometry={enabled:true,max_residual:0.02,"
                                     "frames:3,detach:true}"]))
    with pytest.raises(ConfigError, match="policy.geometry.frames"):
        FeaturePoseInputs.from_task(make_task(2, obs="features"), {**GEO, "frames": 9})
    with pytest.raises(ConfigError, match="policy.geometry.max_residual"):
        FeaturePoseInputs.from_task(make_task(2, obs="features"), {**GEO, "max_residual": 0.0})


def test_solve_spd_matches_linalg_solve():
    g = torch.Generator().manual_seed(3)
    A = torch.randn(300, 12, 6, generator=g, dtype=torch.float64)
    H = A.transpose(-1, -2) @ A + 1e-3 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(300, 6, generator=g, dtype=torch.float64)
    torch.testing.assert_close(solve_spd(H, b), torch.linalg.solve(H, b.unsqueeze(-1)).squeeze(-1), atol=1e-9, rtol=1e-9)


def _noisy_views(px: float, n: int = 2000):
    """True poses and the bearings of their features with ``px`` pixels of Gaussian noise."""
    task = _task64(n)
    q = task.task.reset(task.generator, init="default").quad
    cam = task.camera
    uv, _ = cam.project_camera(cam.world_to_camera(task.feature_points, q.p, q.R))
    g = torch.Generator().manual_seed(4)
    uv = uv + px * torch.randn(uv.shape, generator=g, dtype=uv.dtype)
    size = torch.tensor([cam.width, cam.height], dtype=torch.float64)
    inside = ((uv >= 0) & (uv <= size)).all(-1).all(-1)      # every feature in the image
    return task, q, camera_unproject(cam, uv / size * 2.0 - 1.0), inside


def test_refined_pose_is_exact_without_noise_and_better_with_it():
    task, q, b, inside = _noisy_views(0.0)
    pts, R_cb = task.feature_points, task.camera.R_cam_body
    p0, R0 = pose_from_ground_points(b, pts, R_cb)
    p, R = refine_pose(b, pts, p0, R0, R_cb, 3)
    seen = (p0 - q.p).norm(dim=-1) < 1e-6
    assert seen.float().mean() > 0.95
    assert (p[seen] - q.p[seen]).abs().max() < 1e-8 and (R[seen] - q.R[seen]).abs().max() < 1e-8

    task, q, b, _ = _noisy_views(1.0)                      # the same views, measured with 1 px of noise
    p0, R0 = pose_from_ground_points(b, pts, R_cb)
    p, R = refine_pose(b, pts, p0, R0, R_cb, 3)
    cost = lambda p, R: bearing_errors(task.camera.world_to_camera(pts, p, R), b).square().sum(-1)
    assert torch.all(cost(p, R) <= cost(p0, R0))          # never worse than the linear solve
    seen = seen & inside
    assert seen.float().mean() > 0.3
    err0, err = (p0 - q.p).norm(dim=-1)[seen], (p - q.p).norm(dim=-1)[seen]
    # the linear solve's heavy tail (badly conditioned views) is what the refinement removes
    assert err.quantile(0.9) < 0.5 * err0.quantile(0.9)
    assert err.median() <= err0.median()


def test_refined_pose_gradient_matches_finite_differences():
    task, q, b, _ = _noisy_views(1.0, 3)
    pts, R_cb = task.feature_points, task.camera.R_cam_body
    b = b.detach().requires_grad_(True)

    def f(b):
        b = b / b.norm(dim=-1, keepdim=True)
        return refine_pose(b, pts, *pose_from_ground_points(b, pts, R_cb), R_cb, 2)

    assert torch.autograd.gradcheck(f, (b,), eps=1e-6, atol=1e-5)


def test_fitted_velocity_uses_the_distinct_frames_only():
    geo = {**GEO, "frames": 5, "refine": 2, "velocity": "fit"}
    task = make_task(64, obs="features", randomize=True, seed=0)
    fit, diff = FeaturePoseInputs.from_task(task, geo), FeaturePoseInputs.from_task(task, {**GEO, "frames": 2, "refine": 2})
    state = task.task.reset(task.generator, init="default")
    vel = lambda layer, s: layer(task.observe(s))[:, task.obs_dim + 12:task.obs_dim + 15] * task.v_bound
    assert vel(fit, state).abs().max() < 1e-4                      # one distinct frame: no motion known
    hover = task.u_hover.expand(64, 4)
    state, _ = task.task.step(state, hover, task.generator, auto_reset=False)
    # two distinct frames (and three copies): the slope through two points, the first-order difference
    torch.testing.assert_close(vel(fit, state), vel(diff, state), atol=1e-4, rtol=0)
    for _ in range(5):
        state, _ = task.task.step(state, hover, task.generator, auto_reset=False)
    # five distinct frames: the velocity of the window's middle (2 frames back), from noise-free poses
    x = fit(task.observe(state))
    ok = x[:, -1] == 1.0
    assert ok.float().mean() > 0.9
    t = task.state_targets(state)
    assert (x[ok, task.obs_dim:task.obs_dim + 12] - t[ok, :12]).abs().max() < 2e-3
    v = vel(fit, state)[ok]
    assert (v - state.quad.v[ok]).norm(dim=-1).median() < 0.5     # 40 ms behind a free-falling start


def test_refine_and_velocity_settings_are_refused_by_name():
    task = make_task(2, obs="features")
    for bad in (-1, 1.5, True, 99):
        with pytest.raises(ConfigError, match="policy.geometry.refine"):
            FeaturePoseInputs.from_task(task, {**GEO, "refine": bad})
    with pytest.raises(ConfigError, match="policy.geometry.velocity"):
        FeaturePoseInputs.from_task(task, {**GEO, "velocity": "kalman"})
    with pytest.raises(ConfigError, match="policy.geometry.refine"):
        FeaturePoseInputs.from_task(task, {k: v for k, v in GEO.items() if k != "refine"})
