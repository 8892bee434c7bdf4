"""Minibatch regression epochs, shared by pretraining and DAgger distillation."""
from __future__ import annotations

from typing import Callable, Iterator

import torch
from torch import Tensor


def fit_epochs(loss_fn: Callable[[Tensor, Tensor], Tensor], optimizer: torch.optim.Optimizer, X: Tensor, Y: Tensor,
               epochs: int, batch_size: int, generator: torch.Generator) -> Iterator[float]:
    """Run ``epochs`` shuffled minibatch passes over ``(X, Y)`` (one optimizer step per batch of
    ``batch_size``); yields the mean loss of each epoch."""
    n = X.shape[0]
    for _ in range(epochs):
        perm = torch.randperm(n, generator=generator, device=X.device)
        total = torch.zeros((), dtype=X.dtype, device=X.device)
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            loss = loss_fn(X[idx], Y[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total = total + loss.detach() * idx.numel()
        yield float(total) / n
