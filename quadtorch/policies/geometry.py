"""A fixed geometric input layer for feature policies: the pose the image of the features implies.

The feature policy's hardest part to learn is the map from 82 feature values to the vehicle's
state (docs/results.md: a student on the *state* observation reaches its teacher, the same
student on features does not). That map is known geometry: the 7 ground points, the camera's
intrinsics and mount. :class:`FeaturePoseInputs` computes it, with no parameters, and hands the
network the observation *and* the state it implies:

* every one of the newest ``frames_used`` frames is unprojected to bearings and solved for the
  pose (:func:`quadtorch.sensors.pose.pose_from_ground_points`, float64 inside), then refined by
  ``refine`` Gauss-Newton steps on the bearing error (:func:`quadtorch.sensors.pose.refine_pose`;
  0: the linear solve alone, exact without noise but badly conditioned in some views under
  pixel noise);
* velocity (``velocity``) by the second-order backward difference of the positions of the three
  newest frames (``difference``; first order where the history has fewer distinct frames, at the
  start of an episode), or by the least-squares slope of the positions of all distinct frames
  among the ``frames_used`` newest (``fit``): over 5 frames its noise is about 8 times smaller,
  and it is the velocity of the window's middle, 2 frames back;
* each frame's fit is checked by its bearing residual (largest angle, rad, between an observed
  bearing and the one the fitted pose predicts). A frame over ``max_residual`` (a feature behind
  the camera or in the fold of the projection, a lost or wild reading) makes the estimate
  ``0`` and its flag ``0``: the network then flies on the features alone.

The output is ``[obs (82), p scaled to the box (3), vec(R) (9), v / v_bound (3), flag (1)]``,
the state block scaled as the state observation is. The deployed policy still reads only the
feature observation; the layer travels inside it (TorchScript, ``torch.export``).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import Tensor, nn

from quadtorch.sensors.camera import world_to_camera
from quadtorch.sensors.pose import SQUARINGS, bearing_errors, pose_from_ground_points, refine_pose, unproject

EXTRA_INPUTS = 16
VELOCITY_MODES = ("difference", "fit")
# What a layer computed before it had these settings (older configs, checkpoints and exports).
LEGACY_SETTINGS = {"refine": 0, "velocity": "difference"}
# Two frames of the history closer than this (normalised units, after the encoder's float32 round
# trip) are copies: the history's start, filled with the episode's first frame.
COPY_TOL = 1e-6


class FeaturePoseInputs(nn.Module):
    """``obs [N, D] -> [N, D + 16]`` (module docstring); ``obs`` is the task's encoded observation."""

    def __init__(self, intrinsics: Sequence[float], R_cam_body: Tensor, points: Tensor, n_frames: int, dt: float,
                 encoder_scale: Tensor, encoder_offset: Tensor, encoder_mix: Tensor | None, box_low: Tensor,
                 box_high: Tensor, v_bound: float, max_residual: float, detach: bool, frames_used: int,
                 refine: int = LEGACY_SETTINGS["refine"], velocity: str = LEGACY_SETTINGS["velocity"]):
        super().__init__()
        from quadtorch.errors import ConfigError
        if not 2 <= frames_used <= n_frames:
            raise ConfigError("policy.geometry.frames", f"must lie in [2, {n_frames}], got {frames_used}")
        if not max_residual > 0:
            raise ConfigError("policy.geometry.max_residual", f"must be positive (rad), got {max_residual}")
        if isinstance(refine, bool) or not isinstance(refine, int) or not 0 <= refine <= 20:
            raise ConfigError("policy.geometry.refine", f"must be an integer number of Gauss-Newton steps in [0, 20], got {refine!r}")
        if velocity not in VELOCITY_MODES:
            raise ConfigError("policy.geometry.velocity", f"must be one of {VELOCITY_MODES}, got {velocity!r}")
        self.xi, self.alpha, self.fx, self.fy, self.cx, self.cy, self.width, self.height = map(float, intrinsics)
        self.n_points = int(points.shape[0])
        self.n_frames = int(n_frames)
        self.frames_used = int(frames_used)
        self.refine = int(refine)
        self.velocity_fit = velocity == "fit"
        self.copy_tol = COPY_TOL          # (an attribute: TorchScript reads no module-level floats)
        self.dt = float(dt)
        self.max_residual = float(max_residual)
        self.detach = bool(detach)
        self.v_bound = float(v_bound)
        self.squarings = SQUARINGS   # of the eigenvector solve (quadtorch.sensors.pose.smallest_eigenvector)
        f64 = dict(dtype=torch.float64, device=points.device)
        self.register_buffer("points", points.detach().to(**f64).clone())
        self.register_buffer("R_cam_body", R_cam_body.detach().to(**f64).clone())
        d = int(encoder_scale.numel())
        # raw = (obs @ mix^-T - offset) / scale, precomputed (the encoder is linear and fixed).
        inv = torch.eye(d, **f64) if encoder_mix is None else torch.linalg.inv(encoder_mix.to(**f64)).T
        self.register_buffer("raw_mix_t", inv.to(encoder_scale.dtype))
        self.register_buffer("enc_scale", encoder_scale.detach().clone())
        self.register_buffer("enc_offset", encoder_offset.detach().clone())
        low, high = box_low.detach().to(**f64), box_high.detach().to(**f64)
        self.register_buffer("p_scale", 2.0 / (high - low))
        self.register_buffer("p_offset", -(high + low) / (high - low))

    @classmethod
    def from_task(cls, task, settings: Mapping[str, Any]) -> "FeaturePoseInputs":
        """The layer for a feature task (its camera, ground points, frame period and observation
        encoder) with the ``policy.geometry`` settings (``max_residual``, ``detach``, ``frames``,
        ``refine``, ``velocity``)."""
        from quadtorch.errors import ConfigError
        for key in ("max_residual", "detach", "frames", "refine", "velocity"):
            if key not in settings:
                raise ConfigError(f"policy.geometry.{key}", "missing")
        cam, enc = task.camera, task.encoder
        return cls((cam.xi, cam.alpha, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height), cam.R_cam_body,
                   task.feature_points, int(task.n_frames), float(task.dt), enc.scale, enc.offset, enc.mix,
                   task.box_low, task.box_high, float(task.v_bound), float(settings["max_residual"]),
                   bool(settings["detach"]), int(settings["frames"]), settings["refine"], str(settings["velocity"]))

    @classmethod
    def from_module(cls, m: nn.Module) -> "FeaturePoseInputs":
        """An eager copy of a layer (a TorchScript one inside an exported ``policy.pt`` included)."""
        layer = cls.__new__(cls)
        nn.Module.__init__(layer)
        for name in ("xi", "alpha", "fx", "fy", "cx", "cy", "width", "height", "n_points", "n_frames", "frames_used",
                     "dt", "max_residual", "detach", "v_bound", "squarings"):
            setattr(layer, name, getattr(m, name))
        # (a layer exported before these settings: LEGACY_SETTINGS)
        layer.refine = int(getattr(m, "refine", LEGACY_SETTINGS["refine"]))
        layer.velocity_fit = bool(getattr(m, "velocity_fit", LEGACY_SETTINGS["velocity"] == "fit"))
        layer.copy_tol = COPY_TOL
        for name in ("points", "R_cam_body", "raw_mix_t", "enc_scale", "enc_offset", "p_scale", "p_offset"):
            layer.register_buffer(name, getattr(m, name).detach().clone())
        return layer

    def estimate(self, raw: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(p [N, 3], R [N, 3, 3], v [N, 3], ok [N])`` from raw feature observations (float64)."""
        n, k, m = raw.shape[0], self.frames_used, self.n_points
        frames = raw[:, : k * m * 2].reshape(n, k, m, 2).to(torch.float64)
        b = unproject(frames, self.xi, self.alpha, self.fx, self.fy, self.cx, self.cy, self.width, self.height)
        # float64 inside whatever the policy's dtype (the buffers follow .to(); their values are exact).
        points, R_cb = self.points.to(torch.float64), self.R_cam_body.to(torch.float64)
        p, R = pose_from_ground_points(b, points, R_cb, self.squarings)                          # [N, k, 3], [N, k, 3, 3]
        if self.refine > 0:
            p, R = refine_pose(b, points, p, R, R_cb, self.refine)
        # Residual: observed bearings against the ones the fitted pose predicts.
        residual = bearing_errors(world_to_camera(points, p, R, R_cb), b).amax(-1)   # [N, k]
        ok = (residual < self.max_residual).all(-1)
        if self.velocity_fit:
            return p[:, 0], R[:, 0], self.fitted_velocity(frames, p), ok
        v = (p[:, 0] - p[:, 1]) / self.dt
        if k >= 3:
            # Frames repeated at an episode's start (the history holds copies): the first-order difference.
            same1 = (frames[:, 1] - frames[:, 2]).abs().amax(-1).amax(-1) < self.copy_tol
            v2 = (3.0 * p[:, 0] - 4.0 * p[:, 1] + p[:, 2]) / (2.0 * self.dt)
            v = torch.where(same1.unsqueeze(-1), v, v2)
        return p[:, 0], R[:, 0], v, ok

    def fitted_velocity(self, frames: Tensor, p: Tensor) -> Tensor:
        """Least-squares slope ``[N, 3]`` of the positions ``p [N, k, 3]`` against time over the
        distinct frames (``frames [N, k, M, 2]``): at an episode's start the history's oldest
        entries are copies of its first frame and count once; one distinct frame gives 0."""
        k = p.shape[1]
        moved = (frames[:, :-1] - frames[:, 1:]).abs().amax(-1).amax(-1) >= self.copy_tol
        weights = [torch.ones_like(p[:, 0, 0])]
        for j in range(1, k):                      # (a loop, not cumprod: ONNX has no product scan)
            weights.append(weights[j - 1] * moved[:, j - 1].to(p.dtype))
        w = torch.stack(weights, dim=1)                                             # [N, k]
        t = -self.dt * torch.arange(k, dtype=p.dtype, device=p.device)
        t_mean = (w * t).sum(-1, keepdim=True) / w.sum(-1, keepdim=True)
        tc = w * (t - t_mean)
        den = (tc * tc).sum(-1, keepdim=True)
        slope = (tc.unsqueeze(-1) * p).sum(1) / den.clamp(min=1e-30)
        return torch.where(den > 0, slope, torch.zeros_like(slope))

    def forward(self, obs: Tensor) -> Tensor:
        raw = obs @ self.raw_mix_t
        raw = (raw - self.enc_offset) / self.enc_scale
        if self.detach:
            raw = raw.detach()
        p, R, v, ok = self.estimate(raw)
        n = obs.shape[0]
        state = torch.cat((p * self.p_scale.to(p.dtype) + self.p_offset.to(p.dtype), R.reshape(n, 9), v / self.v_bound), dim=-1)
        state = torch.clamp(state, -3.0, 3.0)
        okf = ok.unsqueeze(-1).to(state.dtype)
        state = torch.where(ok.unsqueeze(-1), state, torch.zeros_like(state))
        return torch.cat((obs, torch.cat((state, okf), dim=-1).to(obs.dtype)), dim=-1)
