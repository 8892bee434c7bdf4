"""The onboard control loop of one real vehicle: pose in, command out, at 50 Hz.

:class:`OnboardController` is what runs on the companion computer of a vehicle flown by a policy
exported by quadtorch (``policy.pt``), in the way the paper's hardware-in-the-loop experiments
flew: a motion-capture system gives the pose (and, for state policies, the velocity); for feature
policies the controller renders the virtual observation of the 7 ground features with the
double-sphere camera model, keeps the frame and command histories of the input contract
(``docs/deploy.md``) and returns ``[c (m/s^2), wx, wy, wz (rad/s)]`` for the rate controller.

    ctrl = OnboardController.from_policy("outputs/<run>/policy.pt")
    ctrl.reset()                                  # at take-over
    while flying:                                 # every 20 ms
        command = ctrl(p, R, v)                   # world-frame pose (m, rotation body->world), m/s

No simulator and no task: the histories are kept here, as the contract describes them.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError
from quadtorch.sensors import DoubleSphereCamera


class OnboardController:
    """One vehicle's controller loop around an exported policy.

    Args:
        policy: the exported module (raw observation in, clipped command out).
        camera_cfg: the camera config (``conf/camera/*.yaml``), for feature policies.
        features: the ground points ``[[x, y], ...]`` (``task.features``), for feature policies.
        frames: frames in the feature history (``task.feature_frames``).
        actions: past commands in the observation (``task.action_history``).
        gravity: the hover command's thrust ``[g, 0, 0, 0]`` that fills the command history at reset.
    """

    STATE_SIZE = 15          # p, vec(R), v

    def __init__(self, policy, camera_cfg: Mapping[str, Any] | None = None, features=None, frames: int = 5,
                 actions: int = 3, gravity: float = 9.81):
        self.policy = policy
        self.n_obs = int(policy.obs_scale.numel())
        self.n_actions = int(actions)
        self.hover = torch.tensor([float(gravity), 0.0, 0.0, 0.0])
        rest = self.n_obs - 4 * self.n_actions
        if rest == self.STATE_SIZE:
            self.kind = "state"
        else:
            if camera_cfg is None or features is None:
                raise ConfigError("camera", f"a policy of {self.n_obs} inputs is a feature policy: it needs the camera "
                                            "config and the feature points")
            self.camera = DoubleSphereCamera.from_config(camera_cfg, dtype=torch.float32)
            self.points = torch.tensor([[float(x), float(y), 0.0] for x, y in features])
            self.n_frames = int(frames)
            if rest != self.n_frames * self.points.shape[0] * 2:
                raise ConfigError("policy", f"{self.n_obs} inputs match neither a state policy "
                                            f"({self.STATE_SIZE + 4 * self.n_actions}) nor a feature policy of "
                                            f"{self.n_frames} frames of {self.points.shape[0]} features")
            self.kind = "features"
        self.frames: Tensor | None = None
        self.actions: Tensor | None = None
        self.last_observation: Tensor | None = None

    @classmethod
    def from_policy(cls, path: str | Path, camera: str = "example", overrides: list[str] | None = None
                    ) -> "OnboardController":
        """From an exported ``policy.pt`` and the project's camera and task settings."""
        from quadtorch.config import as_container, load_config
        from quadtorch.policies.deploy import load_exported
        cfg = load_config([f"camera={camera}", *(overrides or [])])
        t = cfg.task
        return cls(load_exported(path), as_container(cfg.camera), [list(f) for f in t.features],
                   int(t.feature_frames), int(t.action_history), float(cfg.quadrotor.get("gravity", 9.81)))

    def reset(self) -> None:
        """Start a flight: the next call fills the frame history with its own frame and the command
        history with hover, as at the first step of a training episode."""
        self.frames = None
        self.actions = self.hover.expand(self.n_actions, 4).clone()

    def _frame(self, p: Tensor, R: Tensor) -> Tensor:
        coords, _ = self.camera.observe(self.points, p.reshape(1, 3), R.reshape(1, 3, 3))
        return coords[0]

    def _observe(self, p, R, v=None) -> Tensor:
        """Advance the frame history with this pose's frame and build the raw observation."""
        p = torch.as_tensor(p, dtype=torch.float32).reshape(3)
        R = torch.as_tensor(R, dtype=torch.float32).reshape(3, 3)
        if self.actions is None:
            self.reset()
        if self.kind == "state":
            if v is None:
                raise ValueError("v: a state policy needs the velocity (m/s, world frame)")
            v = torch.as_tensor(v, dtype=torch.float32).reshape(3)
            return torch.cat((p, R.reshape(9), v, self.actions.reshape(-1)))
        f = self._frame(p, R)
        if self.frames is None:
            self.frames = f.unsqueeze(0).expand(self.n_frames, *f.shape).clone()
        else:
            self.frames = torch.cat((f.unsqueeze(0), self.frames[:-1]))
        return torch.cat((self.frames.reshape(-1), self.actions.reshape(-1)))

    @torch.no_grad()
    def __call__(self, p, R, v=None) -> Tensor:
        """The command ``[c, wx, wy, wz]`` for the current pose (``p`` m and ``R`` body to world, ``v``
        m/s for state policies); it joins the command history, and the observation the policy saw
        is kept in :attr:`last_observation`."""
        obs = self._observe(p, R, v)
        self.last_observation = obs
        u = self.policy(obs.unsqueeze(0))[0]
        self.actions = torch.cat((u.unsqueeze(0), self.actions[:-1]))
        return u
