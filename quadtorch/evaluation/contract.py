"""Fly an exported controller (``policy.pt``) from its documented input contract alone.

The observation is assembled here the way an onboard loop would assemble it from the
:class:`~quadtorch.policies.ExportedPolicy` docstring, not with the task's observation code: raw
pose and velocity (state) or the camera's normalised feature coordinates kept in a frame buffer
(features), plus a buffer of the last actions the controller issued. The simulator is only the
plant: it receives the controller's actions and reports the next pose. At the first step every
frame of the history is the current frame and every past action is hover ``[g, 0, 0, 0]``.
"""
from __future__ import annotations

import torch
from torch import Tensor

from quadtorch.tasks import HoverTask


class ContractObserver:
    """Builds the raw observation of the exported policy's contract from the vehicles' poses
    (batched ``[N, ...]``): the frame and command histories, newest first. The sensor is ``camera``
    looking at the ground ``points`` ``[M, 3]``; the command history starts at hover ``[gravity, 0, 0, 0]``.
    Used by :func:`fly_exported` and by the onboard loop (:mod:`quadtorch.policies.onboard`)."""

    def __init__(self, camera, points: Tensor | None, gravity: float, kind: str, frames: int = 5, actions: int = 3):
        self.camera, self.points, self.gravity = camera, points, float(gravity)
        self.kind, self.n_frames, self.n_actions = kind, frames, actions
        self.frames: Tensor | None = None
        self.actions: Tensor | None = None

    @classmethod
    def for_task(cls, task: HoverTask, kind: str) -> "ContractObserver":
        return cls(task.camera, task.feature_points, task.params.gravity, kind)

    def start(self, p: Tensor, R: Tensor) -> None:
        n = p.shape[0]
        hover = torch.tensor([self.gravity, 0.0, 0.0, 0.0], dtype=p.dtype, device=p.device)
        self.actions = hover.expand(n, self.n_actions, 4).clone()
        if self.kind == "features":
            f = self._features(p, R)
            self.frames = f.unsqueeze(1).expand(n, self.n_frames, *f.shape[1:]).clone()

    def _features(self, p: Tensor, R: Tensor) -> Tensor:
        # the sensor: the 7 ground points through the double-sphere camera, pixels / size * 2 - 1
        coords, _ = self.camera.observe(self.points, p, R)
        return coords

    def observe(self, p: Tensor, R: Tensor, v: Tensor) -> Tensor:
        n = p.shape[0]
        last = self.actions.reshape(n, -1)
        if self.kind == "state":
            return torch.cat((p, R.reshape(n, 9), v, last), dim=-1)
        return torch.cat((self.frames.reshape(n, -1), last), dim=-1)

    def advance(self, action: Tensor, p: Tensor, R: Tensor) -> None:
        """Record the action just issued and the pose it led to (newest first)."""
        self.actions = torch.cat((action.unsqueeze(1), self.actions[:, :-1]), dim=1)
        if self.kind == "features":
            self.frames = torch.cat((self._features(p, R).unsqueeze(1), self.frames[:, :-1]), dim=1)


def policy_input_size(policy) -> int:
    return int(policy.obs_scale.numel())


@torch.no_grad()
def fly_exported(policy, task: HoverTask, kind: str, initial, steps: int,
                 generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """Fly ``policy`` (an exported module: raw observation in, action out) on the plant ``task`` from
    the states ``initial`` for ``steps`` policy steps; returns per-episode ``return``, ``crashed``,
    final ``position_error`` and ``speed`` and the observations the policy saw (``observations``).
    ``generator``: the draws of the task's gusts, if any (the contract's observation is noise-free)."""
    task.episode_steps = steps              # the crash cost counts the time left of this episode
    state = initial
    q = state.quad
    obs_builder = ContractObserver.for_task(task, kind)
    obs_builder.start(q.p, q.R)
    n = q.p.shape[0]
    alive = torch.ones(n, dtype=torch.bool, device=task.device)
    ret = torch.zeros(n, dtype=task.dtype, device=task.device)
    seen = []
    for _ in range(steps):
        raw = obs_builder.observe(q.p, q.R, q.v)
        seen.append(raw)
        u = policy(raw.to(torch.float32)).to(task.dtype)
        state, out = task.step(state, u, generator, auto_reset=False)
        ret = ret + torch.where(alive, out.reward, torch.zeros_like(out.reward))
        alive = alive & ~out.terminated
        q = out.next_quad
        obs_builder.advance(u, q.p, q.R)
    return {"return": ret, "crashed": ~alive, "position_error": (q.p - task.goal).norm(dim=-1),
            "speed": q.v.norm(dim=-1), "cos_tilt": q.R[:, 2, 2], "observations": torch.stack(seen)}
