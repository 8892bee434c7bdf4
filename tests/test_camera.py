"""Double-sphere camera: projection against SPEC formulas, validity, degenerate poses."""
from __future__ import annotations

import math

import pytest
import torch

from conftest import ds_project_ref, load_group, random_rotations, rot_x, rot_y, rot_z, world_to_camera_ref
from quadtorch.errors import ConfigError
from quadtorch.sensors import DoubleSphereCamera

F64 = torch.float64


@pytest.fixture
def cam64():
    """The example camera with its default ``out_of_view: project``."""
    return DoubleSphereCamera.from_config(load_group("camera", "example"), dtype=F64)


@pytest.fixture
def cam64_mask():
    return DoubleSphereCamera.from_config(dict(load_group("camera", "example"), out_of_view="mask"), dtype=F64)


def _features(dtype=F64):
    feats = load_group("task", "hover")["features"]
    return torch.tensor([[x, y, 0.0] for x, y in feats], dtype=dtype)


def test_point_below_projects_to_principal_point(cam64, cam_cfg):
    p = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    R = torch.eye(3, dtype=F64).unsqueeze(0)
    pts = torch.tensor([[0.0, 0.0, 0.0]], dtype=F64)
    Xc = cam64.world_to_camera(pts, p, R)
    assert torch.allclose(Xc[0, 0], torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    uv, valid = cam64.project_camera(Xc)
    assert torch.allclose(uv[0, 0], torch.tensor([630.0, 390.0], dtype=F64)) and bool(valid[0, 0])
    n, valid = cam64.observe(pts, p, R)
    assert torch.allclose(n[0, 0], torch.tensor([630.0 / 1280 * 2 - 1, 390.0 / 1280 * 2 - 1], dtype=F64))


def test_mounting_axes(cam64):
    """camera x = -body y, camera y = -body x, camera z = -body z (SPEC)."""
    p = torch.zeros(1, 3, dtype=F64)
    R = torch.eye(3, dtype=F64).unsqueeze(0)
    pts = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], dtype=F64)
    Xc = cam64.world_to_camera(pts, p, R)[0]
    assert torch.allclose(Xc, torch.tensor([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64))


def test_known_point_by_hand(cam64):
    # feature (0.5, 0.5, 0) seen from hover at 1 m, level: camera frame (-0.5, -0.5, 1)
    p = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    R = torch.eye(3, dtype=F64).unsqueeze(0)
    xi, alpha = -0.0075, 0.6
    x, y, z = -0.5, -0.5, 1.0
    d1 = math.sqrt(1.5)
    d2 = math.sqrt(0.5 + (xi * d1 + z) ** 2)
    den = alpha * d2 + (1 - alpha) * (xi * d1 + z)
    u, v = 600.0 * x / den + 630.0, 450.0 * y / den + 390.0
    n, valid = cam64.observe(torch.tensor([[0.5, 0.5, 0.0]], dtype=F64), p, R)
    assert bool(valid[0, 0])
    assert n[0, 0, 0].item() == pytest.approx(u / 1280 * 2 - 1, abs=1e-12)
    assert n[0, 0, 1].item() == pytest.approx(v / 1280 * 2 - 1, abs=1e-12)
    assert u == pytest.approx(630.0 - 300.0 / den) and 0 < u < 1280 and 0 < v < 1280


@pytest.mark.parametrize("mode", ["project", "mask"])
def test_projection_matches_reference_on_random_poses(cam_cfg, mode):
    cam = DoubleSphereCamera.from_config(dict(cam_cfg, out_of_view=mode), dtype=F64)
    gen = torch.Generator().manual_seed(0)
    n = 40
    p = torch.cat((4.0 * torch.rand(n, 2, generator=gen, dtype=F64) - 2.0,
                   0.05 + 2.5 * torch.rand(n, 1, generator=gen, dtype=F64)), dim=-1)
    R = random_rotations(n, gen, scale=1.2)
    pts = _features()
    obs, valid = cam.observe(pts, p, R)
    n_valid = 0
    for i in range(n):
        for j in range(pts.shape[0]):
            u, v, ok = ds_project_ref(world_to_camera_ref(pts[j], p[i], R[i], cam_cfg), cam_cfg)
            assert bool(valid[i, j]) == ok, (i, j)
            n_valid += ok
            if ok or mode == "project":      # project: the formula's value also off the image
                assert obs[i, j, 0].item() == pytest.approx(u / 1280 * 2 - 1, abs=1e-10)
                assert obs[i, j, 1].item() == pytest.approx(v / 1280 * 2 - 1, abs=1e-10)
            else:
                assert torch.equal(obs[i, j], torch.full((2,), -1.0, dtype=F64))
    assert 0 < n_valid < n * pts.shape[0]      # both branches exercised


def test_project_mode_is_bounded_over_the_whole_sphere(cam64):
    """alpha > 0.5: every direction, also behind the camera, lands in a bounded region (SPEC camera)."""
    gen = torch.Generator().manual_seed(1)
    X = torch.randn(20000, 3, generator=gen, dtype=F64)
    uv, valid, defined = cam64._project(X)
    assert defined.all() and torch.isfinite(uv).all()
    n = cam64.normalized(uv, defined)
    assert n.abs().max() < 2.2 < cam64.project_bound          # clip never active for alpha = 0.6
    assert 0.1 < valid.double().mean() < 0.9


def test_project_mode_gradient_flows_off_the_image(cam64, cam64_mask):
    """Far from the features (5 m off, 1 m up) they are off the image: project mode keeps them
    and their gradient, mask mode hides both."""
    p = torch.tensor([[-4.0, -3.0, 1.0]], dtype=F64, requires_grad=True)
    R = torch.eye(3, dtype=F64).unsqueeze(0)
    pts = _features()
    obs, valid = cam64.observe(pts, p, R)
    assert not valid.any()
    assert torch.autograd.gradcheck(lambda p: cam64.observe(pts, p, R)[0], (p,), eps=1e-6, atol=1e-7)
    obs_m, valid_m = cam64_mask.observe(pts, p, R)
    assert torch.equal(valid, valid_m) and torch.equal(obs_m, torch.full_like(obs_m, -1.0))
    (g,) = torch.autograd.grad(obs_m.sum(), p)
    assert torch.count_nonzero(g) == 0
    (g,) = torch.autograd.grad(obs.sum(), p)
    assert torch.count_nonzero(g) > 0
    # the projected value moves continuously with the pose (the policy can steer back)
    obs2, _ = cam64.observe(pts, p.detach() - torch.tensor([[0.01, 0.0, 0.0]], dtype=F64), R)
    assert 0 < (obs2 - obs).abs().max() < 0.05


def test_project_mode_undefined_points_get_invalid_value():
    """alpha <= 0.5: the denominator can vanish; those points fall back to invalid_value, finite."""
    cfg = dict(load_group("camera", "example"), alpha=0.3, xi=-0.5)
    cam = DoubleSphereCamera.from_config(cfg, dtype=F64)
    X = torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.2, 1.0]], dtype=F64)
    uv, valid, defined = cam._project(X)
    assert defined.tolist() == [False, True] and valid.tolist() == [False, True]
    n = cam.normalized(uv, defined)
    assert torch.equal(n[0], torch.full((2,), -1.0, dtype=F64)) and torch.isfinite(n).all()


def test_validity_flags(cam64_mask):
    cam64 = cam64_mask
    X = torch.tensor([
        [0.1, 0.2, 1.0],      # in front, inside the image: valid
        [0.1, 0.2, -1.0],     # behind the camera
        [0.0, 0.0, 0.0],      # at the camera centre
        [10.0, 0.0, 1.0],     # in front but right of the image (u > width)
        [-10.0, 0.0, 1.0],    # left of the image (u < 0)
        [0.0, -10.0, 1.0],    # above the image (v < 0)
        [1.0, 0.0, 1e-9],     # grazing, z ~ 0+: far outside the image
        [0.3, 0.3, 0.0],      # z = 0 exactly
    ], dtype=F64)
    uv, valid = cam64.project_camera(X)
    assert valid.tolist() == [True, False, False, False, False, False, False, False]
    assert torch.isfinite(uv).all()
    n = cam64.normalized(uv, valid)
    assert torch.equal(n[1:], torch.full((7, 2), -1.0, dtype=F64))
    u_ref, v_ref, _ = ds_project_ref(X[3], load_group("camera", "example"))
    assert u_ref > 1280 and uv[3, 0].item() == pytest.approx(u_ref)


def test_observe_gradcheck_generic_pose(cam64):
    gen = torch.Generator().manual_seed(3)
    p = torch.tensor([[0.1, -0.2, 1.2], [0.3, 0.1, 0.8]], dtype=F64, requires_grad=True)
    R = random_rotations(2, gen, scale=0.2).requires_grad_()
    pts = _features()
    _, valid = cam64.observe(pts, p, R)
    assert valid.all()
    fn = lambda p, R: cam64.observe(pts, p, R)[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (p, R), eps=1e-6, atol=1e-7)


def _degenerate_poses(dtype):
    up = torch.eye(3, dtype=F64)
    upside_down = rot_x(math.pi)
    side = rot_y(0.5 * math.pi)
    poses = [
        ([0.0, 0.0, 1.0], upside_down),          # everything behind the camera
        ([0.5, 0.5, 0.0], up),                   # on the ground, exactly on a feature (distance 0)
        ([0.0, 0.0, 0.0], up),                   # on the ground between features
        ([0.5, 0.5, 1e-7], up),                  # just above a feature
        ([0.0, 0.0, 1.0], side),                 # looking sideways: features at z_c ~ 0
        ([1e6, -1e6, 1e6], up),                  # huge distances
        ([1e20, 1e20, 1e20], rot_z(0.3)),        # absurd distances (overflow in float32 squares)
        ([0.0, 0.0, 1e6], up),                   # straight above, very high
        ([0.0, 0.0, -2.0], up),                  # below the ground
        ([0.0, 0.0, 1.0], rot_x(0.5 * math.pi + 1e-9)),
    ]
    p = torch.tensor([x for x, _ in poses], dtype=dtype)
    R = torch.stack([r for _, r in poses]).to(dtype)
    return p, R


@pytest.mark.parametrize("mode", ["project", "mask"])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_degenerate_poses_finite_values_and_gradients(dtype, mode):
    cam = DoubleSphereCamera.from_config(dict(load_group("camera", "example"), out_of_view=mode), dtype=dtype)
    p, R = _degenerate_poses(dtype)
    p.requires_grad_()
    R.requires_grad_()
    pts = _features(dtype)
    obs, valid = cam.observe(pts, p, R)
    assert torch.isfinite(obs).all()
    bound = 1.0 if mode == "mask" else 2.2
    assert ((obs >= -bound) & (obs <= bound)).all()
    assert not valid[0].any()                 # upside down
    assert not valid[1].any()                 # on the ground: all points at z_c = 0
    assert not valid[2].any()
    assert not valid[8].any()                 # below the ground: features above the camera
    if mode == "mask":
        assert torch.equal(obs[0], torch.full_like(obs[0], -1.0))
    # straight above at 1e6 m every feature is (almost) at the principal point
    assert valid[7].all()
    assert torch.allclose(obs[7], torch.tensor([630 / 640 - 1, 390 / 640 - 1], dtype=dtype).expand(7, 2), atol=1e-5)
    w = torch.linspace(0.5, 1.5, obs.numel(), dtype=dtype).reshape(obs.shape)
    gp, gR = torch.autograd.grad((obs * w).sum(), (p, R))
    assert torch.isfinite(gp).all() and torch.isfinite(gR).all()
    if mode == "mask":
        assert torch.count_nonzero(gp[0]) == 0 and torch.count_nonzero(gR[0]) == 0   # invalid points: no gradient


def test_feature_point_just_above_is_valid_and_centred(cam64):
    p = torch.tensor([[0.5, 0.5, 1e-6]], dtype=F64, requires_grad=True)
    R = torch.eye(3, dtype=F64).unsqueeze(0)
    obs, valid = cam64.observe(torch.tensor([[0.5, 0.5, 0.0]], dtype=F64), p, R)
    assert bool(valid[0, 0])
    assert torch.allclose(obs[0, 0], torch.tensor([630 / 640 - 1, 390 / 640 - 1], dtype=F64))
    (g,) = torch.autograd.grad(obs.sum(), p)
    assert torch.isfinite(g).all()


def test_camera_config_validation(cam_cfg):
    bad = dict(cam_cfg, alpha=1.5)
    with pytest.raises(ConfigError) as e:
        DoubleSphereCamera.from_config(bad)
    assert e.value.key == "camera.alpha"
    bad = dict(cam_cfg, R_cam_body=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])   # a reflection
    with pytest.raises(ConfigError) as e:
        DoubleSphereCamera.from_config(bad)
    assert e.value.key == "camera.R_cam_body"
    for key, value in (("out_of_view", "clip"), ("project_bound", 0.0)):
        with pytest.raises(ConfigError) as e:
            DoubleSphereCamera.from_config(dict(cam_cfg, **{key: value}))
        assert e.value.key == f"camera.{key}"
