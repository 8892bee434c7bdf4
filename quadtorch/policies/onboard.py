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

No simulator and no task: the histories are those of the contract, kept by the same observer that
flies exported files in `python -m quadtorch.evaluate policy=...` (:mod:`quadtorch.evaluation.contract`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor

from quadtorch.errors import ConfigError
from quadtorch.evaluation.contract import ContractObserver
from quadtorch.sensors import DoubleSphereCamera


class OnboardController:
    """One vehicle's controller loop around an exported policy; the histories are kept by the
    contract's own observer (:class:`~quadtorch.evaluation.contract.ContractObserver`, batch of one).

    Args:
        policy: the exported module (raw observation in, clipped command out).
        camera_cfg: the camera config (``conf/camera/*.yaml``), for feature policies.
        features: the ground points ``[[x, y], ...]`` (``task.features``), for feature policies.
        frames: frames in the feature history (``task.feature_frames``).
        actions: past commands in the observation (``task.action_history``).
        gravity: the hover command's thrust ``[g, 0, 0, 0]`` that fills the command history at reset
            (``quadrotor.gravity``).
    """

    STATE_SIZE = 15          # p, vec(R), v

    def __init__(self, policy, camera_cfg: Mapping[str, Any] | None, features, frames: int, actions: int,
                 gravity: float):
        self.policy = policy
        n_obs = int(policy.obs_scale.numel())
        rest = n_obs - 4 * int(actions)
        camera = points = None
        if rest == self.STATE_SIZE:
            kind = "state"
        else:
            if camera_cfg is None or features is None:
                raise ConfigError("camera", f"a policy of {n_obs} inputs is a feature policy: it needs the camera "
                                            "config and the feature points")
            camera = DoubleSphereCamera.from_config(camera_cfg, dtype=torch.float32)
            points = torch.tensor([[float(x), float(y), 0.0] for x, y in features])
            if rest != int(frames) * points.shape[0] * 2:
                raise ConfigError("policy", f"{n_obs} inputs match neither a state policy "
                                            f"({self.STATE_SIZE + 4 * int(actions)}) nor a feature policy of "
                                            f"{frames} frames of {points.shape[0]} features")
            kind = "features"
        self.kind = kind
        self.observer = ContractObserver(camera, points, gravity, kind, int(frames), int(actions))
        self._last: Tensor | None = None          # the command issued at the previous call
        self.last_observation: Tensor | None = None

    @classmethod
    def from_policy(cls, path: str | Path, camera: str = "example", overrides: list[str] | None = None
                    ) -> "OnboardController":
        """From an exported ``policy.pt`` and the project's camera, task and vehicle settings."""
        from quadtorch.config import as_container, load_config
        from quadtorch.policies.deploy import load_exported
        cfg = load_config([f"camera={camera}", *(overrides or [])])
        t = cfg.task
        return cls(load_exported(path), as_container(cfg.camera), [list(f) for f in t.features],
                   int(t.feature_frames), int(t.action_history), float(cfg.quadrotor.gravity))

    def reset(self) -> None:
        """Start a flight: the next call fills the frame history with its own frame and the command
        history with hover, as at the first step of a training episode."""
        self._last = None

    @torch.no_grad()
    def __call__(self, p, R, v=None) -> Tensor:
        """The command ``[c, wx, wy, wz]`` for the current pose (``p`` m and ``R`` body to world, ``v``
        m/s for state policies); it joins the command history, and the observation the policy saw
        is kept in :attr:`last_observation`."""
        p = torch.as_tensor(p, dtype=torch.float32).reshape(1, 3)
        R = torch.as_tensor(R, dtype=torch.float32).reshape(1, 3, 3)
        if self.kind == "state" and v is None:
            raise ValueError("v: a state policy needs the velocity (m/s, world frame)")
        v = torch.zeros(1, 3) if v is None else torch.as_tensor(v, dtype=torch.float32).reshape(1, 3)
        if self._last is None:
            self.observer.start(p, R)
        else:                                      # the pose the previous command led to
            self.observer.advance(self._last, p, R)
        obs = self.observer.observe(p, R, v)
        self.last_observation = obs[0]
        u = self.policy(obs)
        self._last = u
        return u[0]
