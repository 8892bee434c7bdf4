"""Rollout videos: frames of the evaluation's trajectories, written as mp4 (imageio's ffmpeg plugin)."""
from __future__ import annotations

import math

import pytest
import torch

from quadtorch.config import load_config, make_task
from quadtorch.evaluation import Evaluator
from quadtorch.evaluation.video import tensorboard_video, trajectory_video


@pytest.mark.parametrize("task", ["hover", "track"])
def test_video_has_one_frame_per_period_and_the_plotted_vehicles(tmp_path, task):
    iio = pytest.importorskip("imageio.v3")
    cfg = load_config([f"task={task}", "compile=false", "eval.num_envs=6", "task.sim_dt=0.005"])
    ev = Evaluator(cfg.eval, lambda **kw: make_task(cfg, **kw))
    res = ev.run(lambda obs: ev._task.u_hover.expand(obs.shape[0], 4), seconds=1.0)
    assert res.attitudes.shape == (51, 6, 3, 3)
    R0 = res.attitudes[0]
    torch.testing.assert_close(R0 @ R0.transpose(-1, -2), torch.eye(3).expand(6, 3, 3), atol=1e-5, rtol=0)
    path = trajectory_video(res, tmp_path / "flight.mp4", ev._task.dt, ev._task.goal.tolist(), fps=25, envs=3,
                            camera=ev._task.camera, points=ev._task.feature_points)
    frames = iio.imread(path)
    assert frames.shape[0] == math.ceil(51 / 2) and frames.shape[-1] == 3      # 50 Hz steps at 25 fps
    assert frames.shape[1] > 100 and frames.shape[2] > 100
    assert frames[0].std() > 0 and not (frames[0] == frames[-1]).all()       # the vehicles moved
    # each frame redraws its moving artists on the static background: both panels change, not the clock alone
    top = frames.shape[1] // 8
    left, right = frames[:, top:, : frames.shape[2] // 2], frames[:, top:, frames.shape[2] // 2:]
    def moved(panel):                        # share of pixels that changed clearly between first and last frame
        return (abs(panel[0].astype(float) - panel[-1].astype(float)).max(-1) > 60).mean()
    assert moved(left) > 1e-3 and moved(right) > 1e-3
    # and into TensorBoard: every 5th frame at half the size, an animated gif (10 fps of 25)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter
    with SummaryWriter(str(tmp_path / "tb")) as writer:
        n = tensorboard_video(writer, "eval/video", path, step=7, fps=10)
    assert n == math.ceil(frames.shape[0] / 2)
    (img,) = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0}).Reload().Images("eval/video")
    gif = iio.imread(img.encoded_image_string, extension=".gif", index=None)
    assert img.step == 7 and gif.shape[0] == n and gif.shape[1] == math.ceil(frames.shape[1] / 2)
    # the quantised palette keeps the picture: the gif's frames are the video's, shrunk, to a few shades
    for k in (0, n - 1):
        assert abs(gif[k][..., :3].astype(float) - frames[2 * k, ::2, ::2].astype(float)).mean() < 4.5


def test_video_needs_the_attitudes(tmp_path):
    cfg = load_config(["compile=false", "eval.num_envs=2", "task.sim_dt=0.005"])
    ev = Evaluator(cfg.eval, lambda **kw: make_task(cfg, **kw))
    res = ev.run(lambda obs: ev._task.u_hover.expand(obs.shape[0], 4), seconds=0.1)
    res.attitudes = None
    with pytest.raises(ValueError, match="attitudes"):
        trajectory_video(res, tmp_path / "x.mp4", 0.02)
