"""The observation encoder: from a task's raw observation to what its policy reads.

``obs = (raw * scale + offset) @ mix^T``: the affine maps the raw values (physical units, or
normalised pixels) to about ``[-1, 1]``; the optional linear ``mix`` re-expresses the feature
history (``task.feature_history: differences``). A task builds its encoder once
(:attr:`HoverTask.encoder`) and observes through it; the exporter folds the same object into the
deployed controller (:func:`quadtorch.policies.mlp.export_policy`), so training and deployment
cannot drift apart.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn


class ObservationEncoder(nn.Module):
    """``raw [N, D] -> obs [N, D]``; ``scale``, ``offset`` ``[D]``, ``mix`` ``[D, D]`` or ``None`` (identity)."""

    def __init__(self, scale: Tensor, offset: Tensor, mix: Tensor | None = None):
        super().__init__()
        if scale.shape != offset.shape or scale.dim() != 1:
            raise ValueError(f"scale, offset: expected two [D] tensors, got {list(scale.shape)} and {list(offset.shape)}")
        if mix is not None and tuple(mix.shape) != (scale.numel(), scale.numel()):
            raise ValueError(f"mix: expected [{scale.numel()}, {scale.numel()}], got {list(mix.shape)}")
        self.register_buffer("scale", scale.detach().clone())
        self.register_buffer("offset", offset.detach().clone())
        self.register_buffer("mix_t", None if mix is None else mix.detach().T.contiguous())

    @property
    def dim(self) -> int:
        return self.scale.numel()

    @property
    def mix(self) -> Tensor | None:
        return None if self.mix_t is None else self.mix_t.T

    def forward(self, raw: Tensor) -> Tensor:
        obs = raw * self.scale + self.offset
        if self.mix_t is not None:
            obs = obs @ self.mix_t
        return obs

    def to_raw(self, obs: Tensor) -> Tensor:
        """The inverse map (``obs -> raw``), for tools that hold encoded observations."""
        if self.mix_t is not None:
            obs = torch.linalg.solve(self.mix_t.T, obs.T).T
        return (obs - self.offset) / self.scale
