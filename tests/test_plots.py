"""The evaluation figure: every episode drawn, the axes fitted to the data."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.collections import LineCollection, PathCollection

from quadtorch.evaluation.evaluate import EvalResult
from quadtorch.evaluation.plots import save_figure, trajectory_figure


def _result(steps: int = 20, n: int = 12, k: int = 5, settle: bool = False) -> EvalResult:
    g = torch.Generator().manual_seed(0)
    pos = torch.randn(steps + 1, n, 3, generator=g) + torch.tensor([0.0, 0.0, 1.5])
    err = (pos - torch.tensor([0.0, 0.0, 1.5])).norm(dim=-1)
    err[:, 3] = torch.logspace(-3, 1, steps + 1)           # one episode spans four decades
    settle_time = torch.where(torch.arange(n) % 3 == 0, torch.tensor(float("inf")), torch.rand(n, generator=g))
    return EvalResult(-5.0, 0.5, 1 / n, 0.1, steps * 0.02, pos[:, :k].contiguous(), err,
                      torch.arange(n) == 1, settle_time if settle else None)


def test_the_error_panel_draws_every_episode_and_fits_its_range(tmp_path):
    res = _result(settle=True)
    fig = trajectory_figure(res, [0.0, 0.0, 1.5], 0.02, "title")
    ax3, ax2, ax1, ax4 = fig.axes
    errors = [c for c in ax1.collections if isinstance(c, LineCollection)]
    assert len(errors) == 1
    segments = errors[0].get_segments()
    err = res.position_error.numpy()
    assert len(segments) == err.shape[1]                      # one line per episode, not only the plotted ones
    np.testing.assert_allclose(segments[3][:, 1], err[:, 3], rtol=1e-6)
    np.testing.assert_allclose(segments[3][:, 0], np.arange(err.shape[0]) * 0.02, rtol=1e-6)
    lo, hi = ax1.get_ylim()
    assert ax1.get_yscale() == "log" and lo <= err.min() and hi >= err.max()
    assert ax1.get_xlim()[1] >= 0.02 * (err.shape[0] - 1)
    # the plotted episodes' starts: one marker each, in 3D and top-down
    for ax in (ax3, ax2):
        starts = [c for c in ax.collections if isinstance(c, PathCollection) and len(c.get_offsets()) == 5]
        assert len(starts) == 1
    np.testing.assert_allclose(starts[0].get_offsets(), res.positions[0, :, :2].numpy(), rtol=1e-6)
    assert len(ax2.lines) == 5                                # a trajectory per plotted episode
    save_figure(fig, str(tmp_path / "f.png"))
    assert (tmp_path / "f.png").stat().st_size > 0
    assert not plt.get_fignums()                              # closed after saving
