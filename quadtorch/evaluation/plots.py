"""Figures: evaluation trajectories and learning curves (matplotlib, Agg backend)."""
from __future__ import annotations

from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from quadtorch.evaluation.evaluate import EvalResult  # noqa: E402


def trajectory_figure(result: EvalResult, goal: Sequence[float], dt: float, title: str = ""):
    """3D and top-down trajectories of the plotted environments and the position error over time."""
    pos = result.positions.numpy()                     # [T+1, k, 3]
    err = result.position_error.numpy()                # [T+1, N]
    crashed = result.crashed.numpy()
    k = pos.shape[1]
    t = np.arange(err.shape[0]) * dt
    settle = None if result.settle_time is None else result.settle_time.numpy()
    cols = 3 if settle is None else 4
    fig = plt.figure(figsize=(5 * cols, 4.6))
    ax3 = fig.add_subplot(1, cols, 1, projection="3d")
    ax2 = fig.add_subplot(1, cols, 2)
    ax1 = fig.add_subplot(1, cols, 3)
    for i in range(k):
        color = "tab:red" if crashed[i] else "tab:blue"
        ax3.plot(pos[:, i, 0], pos[:, i, 1], pos[:, i, 2], color=color, lw=0.8, alpha=0.8)
        ax2.plot(pos[:, i, 0], pos[:, i, 1], color=color, lw=0.8, alpha=0.8)
    # the starts as one scatter per axes, the episodes' errors below as one collection: one artist
    # instead of one per episode, which is most of what drawing the figure cost
    ax3.scatter(pos[0, :, 0], pos[0, :, 1], pos[0, :, 2], color="k", s=6, depthshade=False)
    ax2.scatter(pos[0, :, 0], pos[0, :, 1], color="k", s=6)
    moving = result.tracking and result.targets is not None
    if moving:                                         # the reference of every plotted episode, dashed
        ref = result.targets.numpy()
        for i in range(k):
            ax3.plot(ref[:, i, 0], ref[:, i, 1], ref[:, i, 2], color="tab:green", lw=0.8, ls="--", alpha=0.7)
            ax2.plot(ref[:, i, 0], ref[:, i, 1], color="tab:green", lw=0.8, ls="--", alpha=0.7)
    else:
        ax3.scatter(*goal, color="tab:green", marker="*", s=120)
    ax3.set_xlabel("x [m]"); ax3.set_ylabel("y [m]"); ax3.set_zlabel("z [m]")
    ax3.set_title("trajectories (red: crashed" + (", green: reference)" if moving else ")"))
    if not moving:
        ax2.scatter(goal[0], goal[1], color="tab:green", marker="*", s=120, zorder=5)
    ax2.set_xlabel("x [m]"); ax2.set_ylabel("y [m]"); ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_title("top-down")
    ax1.add_collection(LineCollection(np.stack(np.broadcast_arrays(t[None, :], err.T), axis=-1),
                                      colors="tab:blue", linewidths=0.3, alpha=0.15))
    ax1.plot(t, np.median(err, axis=1), color="k", lw=2, label="median")
    ax1.plot(t, np.percentile(err, 90, axis=1), color="k", lw=1, ls="--", label="90th percentile")
    ax1.set_yscale("log"); ax1.set_xlabel("time [s]")
    ax1.set_ylabel("|p - p_ref| [m]" if moving else "|p - p_des| [m]")
    ax1.set_title(f"position error, {err.shape[1]} episodes")
    ax1.legend(loc="upper right")
    if settle is not None:
        ax4 = fig.add_subplot(1, cols, 4)
        ts = np.sort(settle)
        ax4.step(np.concatenate(([0.0], ts[np.isfinite(ts)])),
                 np.arange(np.isfinite(ts).sum() + 1) / len(ts), where="post", color="k")
        ax4.set_xlim(0, t[-1]); ax4.set_ylim(0, 1)
        ax4.set_xlabel("time [s]"); ax4.set_ylabel("share of episodes stable from then on")
        ax4.set_title(f"time to stable ({100 * np.isfinite(ts).mean():.0f}% settle)")
        ax4.grid(alpha=0.3)
    fig.suptitle(title or f"evaluation: return {result.mean_return:.2f}, success {100 * result.success_rate:.0f}%, "
                          f"crashes {100 * result.crash_rate:.0f}%")
    fig.tight_layout()
    return fig


def save_figure(fig, path: str) -> None:
    fig.savefig(path, dpi=110)
    plt.close(fig)


def learning_curve_figure(curves: dict[str, list[tuple[np.ndarray, np.ndarray]]], x_label: str,
                          targets: Sequence[float] = (-15.0, -11.0, -7.0, -5.3), title: str = "", ax=None):
    """Mean and min-max spread of evaluation-return curves per method; ``curves[name] = [(x, y), ...]``."""
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, runs in curves.items():
        if not runs:
            continue
        grid = np.unique(np.concatenate([x for x, _ in runs]))
        ys = np.stack([np.interp(grid, x, y, left=np.nan, right=np.nan) for x, y in runs])
        mean = np.nanmean(ys, axis=0)
        line, = ax.plot(grid, mean, label=f"{name} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
        if len(runs) > 1:
            ax.fill_between(grid, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), color=line.get_color(), alpha=0.2)
    for t in targets:
        ax.axhline(t, color="gray", lw=0.6, ls=":")
    ax.set_xlabel(x_label); ax.set_ylabel("evaluation return")
    ax.set_ylim(bottom=max(ax.get_ylim()[0], -40))
    ax.grid(alpha=0.3); ax.legend()
    if title:
        ax.set_title(title)
    return ax.figure if own else ax
