"""Policies: the paper's MLP and the exported, self-contained controller."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from quadtorch.dynamics import native

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, activation: str = "relu") -> nn.Sequential:
    if activation not in _ACTIVATIONS:
        from quadtorch.errors import ConfigError
        raise ConfigError("policy.activation", f"must be one of {sorted(_ACTIVATIONS)}, got {activation!r}")
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, int(h)), _ACTIVATIONS[activation]()]
        d = int(h)
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class MLPPolicy(nn.Module):
    """Deterministic policy ``u = W_L relu(... relu(W_1 o)) + b_L`` in physical action units.

    The output layer starts small (weights scaled by ``out_init_scale``) with its bias at
    ``u_hover`` so that the untrained policy hovers open loop.
    """

    def __init__(self, obs_dim: int, hidden: Sequence[int], u_hover: Tensor, activation: str = "relu",
                 out_init_scale: float = 0.01, inputs: nn.Module | None = None, extra_inputs: int = 0):
        super().__init__()
        self.obs_dim = obs_dim
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        self.out_init_scale = float(out_init_scale)
        # ``inputs``: a fixed layer in front of the MLP (obs [N, D] -> [N, D + extra_inputs]), such as
        # the features' geometric pose layer (quadtorch.policies.geometry); it travels into the export.
        layers = mlp(obs_dim + int(extra_inputs), self.hidden, 4, activation)
        self.net = layers if inputs is None else nn.Sequential(inputs, *layers)
        self._has_inputs = inputs is not None
        self.register_buffer("u_hover", u_hover.detach().clone())
        self.reset_output_layer()

    @property
    def inputs(self) -> nn.Module | None:
        """The fixed input layer (no parameters), or ``None``."""
        return self.net[0] if self._has_inputs else None

    @property
    def body(self) -> nn.Sequential:
        """The learned layers (what follows :attr:`inputs`)."""
        return self.net[1:] if self._has_inputs else self.net

    @property
    def trunk(self) -> nn.Sequential:
        """The hidden layers (what pretraining transfers)."""
        return self.net[:-1]

    @property
    def head(self) -> nn.Linear:
        return self.net[-1]

    def reset_output_layer(self) -> None:
        head = self.head
        head.reset_parameters()
        with torch.no_grad():
            head.weight.mul_(self.out_init_scale)
            head.bias.copy_(self.u_hover.to(head.bias.dtype))

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs)

    def forward_fused(self, obs: Tensor) -> Tensor:
        """:meth:`forward` for the stepper's compiled graphs on the CPU (the per-step BPTT graph, whose
        inductor code is scalar, and, with oneDNN's products, the gradient-free loops:
        :class:`~quadtorch.tasks.runner.Stepper`): the ReLU layers as the native library's op where
        :func:`~quadtorch.dynamics.native.fused_mlp` allows it, else :meth:`forward`. The same values
        (to float rounding with oneDNN's products), the gradients to float rounding."""
        if torch.compiler.is_compiling() and self.activation == "relu":
            weights, biases = self._layers()
            if native.fused_mlp(obs, (*weights, *biases)):
                return native.mlp_relu(self.net[0](obs) if self._has_inputs else obs, weights, biases)
        return self.net(obs)

    def forward_batched(self, obs: Tensor) -> Tensor:
        """:meth:`forward` for one large eager batch with gradients: the one-call BPTT window's
        backward pass over all its steps' observations at once (:mod:`quadtorch.tasks.frozen_policy`).
        The ReLU layers run as the native library's op where it multiplies with oneDNN's products
        (:func:`~quadtorch.dynamics.native.batched_mlp`), else :meth:`forward`. The same values and
        gradients to float rounding."""
        if self.activation == "relu":
            weights, biases = self._layers()
            if native.batched_mlp(obs, (*weights, *biases)):
                return native.mlp_relu(self.net[0](obs) if self._has_inputs else obs, weights, biases)
        return self.net(obs)

    def _layers(self) -> tuple[list[Tensor], list[Tensor]]:
        """The learned layers' weights and biases, in order."""
        linears = list(self.net)[1 if self._has_inputs else 0::2]         # Linear, ReLU, ..., Linear
        return [m.weight for m in linears], [m.bias for m in linears]


class ExportedPolicy(nn.Module):
    """A flyable controller: raw observation in, clipped physical action out.

    ``raw`` is, for the state task, ``[p (m), vec(R) row-major, v (m/s), last 3 actions]`` and, for
    the feature task, ``[5 x 7 normalised feature coordinates (newest frame first), last 3
    actions]``; actions are ``[c (m/s^2), wx, wy, wz (rad/s)]``, newest first. At the first step
    of an episode every frame is the current frame and every past action is hover ``[g, 0, 0, 0]``.
    The observation scaling of training (with the feature-history mix of `task.feature_history`)
    and the action limits are stored inside. ``python -m quadtorch.evaluate policy=PATH`` flies a
    file from this description alone (:mod:`quadtorch.evaluation.contract`).
    """

    def __init__(self, net: nn.Module, obs_scale: Tensor, obs_offset: Tensor, action_low: Tensor, action_high: Tensor,
                 obs_mix: Tensor | None = None):
        super().__init__()
        self.net = net
        self.register_buffer("obs_scale", obs_scale.detach().clone())
        self.register_buffer("obs_offset", obs_offset.detach().clone())
        mix = torch.eye(obs_scale.numel(), dtype=obs_scale.dtype) if obs_mix is None else obs_mix.detach().clone()
        self.register_buffer("obs_mix_t", mix.T.contiguous())
        self.register_buffer("action_low", action_low.detach().clone())
        self.register_buffer("action_high", action_high.detach().clone())

    def forward(self, raw: Tensor) -> Tensor:
        u = self.net((raw * self.obs_scale + self.obs_offset) @ self.obs_mix_t)
        return torch.maximum(torch.minimum(u, self.action_high), self.action_low)


def export_policy(policy: nn.Module, task, path: str) -> str:
    """Save ``policy`` as a TorchScript :class:`ExportedPolicy` (CPU, float32) at ``path``, with the
    task's observation encoder (:class:`~quadtorch.tasks.observation.ObservationEncoder`) and action
    limits folded in."""
    import copy

    enc = task.encoder                                                # the observation encoder of training
    inner = policy.net if isinstance(policy, MLPPolicy) else policy   # plain modules script cleanly
    net = copy.deepcopy(inner).to("cpu", torch.float32).eval()
    module = ExportedPolicy(net, enc.scale.cpu().float(), enc.offset.cpu().float(), task.action_low.cpu().float(),
                            task.action_high.cpu().float(), None if enc.mix is None else enc.mix.cpu().float())
    scripted = torch.jit.script(module)
    tmp = f"{path}.tmp"
    scripted.save(tmp)
    import os
    os.replace(tmp, path)
    return path
