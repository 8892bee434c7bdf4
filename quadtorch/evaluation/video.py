"""Rollout videos of an evaluation: a 3D view of the vehicles flying (trails, body axes, goal or
reference) beside the camera's image of the 7 ground features of each vehicle. Frames are drawn
with matplotlib and encoded by imageio: mp4 through its ffmpeg plugin, a gif where ffmpeg is
missing. :func:`tensorboard_video` puts the same video into a run's TensorBoard log."""
from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from quadtorch.evaluation.evaluate import EvalResult  # noqa: E402
from quadtorch.utils.checkpoint import write_atomic  # noqa: E402

ARM = 0.15    # m, half-length of the drawn body axes


def _output_path(path: Path) -> Path:
    """``path`` as given when ffmpeg is available, else with the ``.gif`` suffix (pillow writes it)."""
    try:
        import imageio_ffmpeg  # noqa: F401
        return path
    except ImportError:
        return path.with_suffix(".gif")


def trajectory_video(result: EvalResult, path: str | Path, dt: float, goal=None, fps: int = 25, envs: int = 4,
                     title: str = "", camera=None, points=None) -> Path:
    """Write the first ``envs`` plotted episodes of ``result`` as a video at ``fps`` frames per second
    of real time (every ``round(1 / (fps dt))``-th policy step); returns the path written.

    With ``camera`` (a :class:`~quadtorch.sensors.DoubleSphereCamera`) and the ground ``points``
    ``[M, 3]`` a second panel shows each vehicle's normalised image of the features."""
    import imageio

    if result.attitudes is None:
        raise ValueError("the evaluation kept no attitudes (EvalResult.attitudes): run it with Evaluator.run")
    pos = result.positions.numpy()[:, :envs]             # [T+1, k, 3]
    att = result.attitudes.numpy()[:, :envs]             # [T+1, k, 3, 3]
    ref = None if result.targets is None else result.targets.numpy()[:, :envs]
    k = pos.shape[1]
    stride = max(1, int(round(1.0 / (fps * dt))))
    steps = list(range(0, pos.shape[0], stride))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    image = None
    if camera is not None and points is not None:        # [T+1, k, M, 2] normalised pixel coordinates
        p_t = torch.as_tensor(pos.reshape(-1, 3), dtype=points.dtype, device=points.device)
        R_t = torch.as_tensor(att.reshape(-1, 3, 3), dtype=points.dtype, device=points.device)
        with torch.no_grad():
            coords, _ = camera.observe(points, p_t, R_t)
        image = coords.numpy().reshape(pos.shape[0], k, -1, 2)

    fig = plt.figure(figsize=(10.0, 5.0) if image is not None else (6.0, 5.0), dpi=80)
    ax3 = fig.add_subplot(1, 2 if image is not None else 1, 1, projection="3d")
    every = np.concatenate([pos.reshape(-1, 3)] + ([] if ref is None else [ref.reshape(-1, 3)]))
    lo, hi = every.min(0) - 0.3, every.max(0) + 0.3
    ax3.set_xlim(lo[0], hi[0]); ax3.set_ylim(lo[1], hi[1]); ax3.set_zlim(max(lo[2], 0.0), hi[2])
    ax3.set_xlabel("x [m]"); ax3.set_ylabel("y [m]"); ax3.set_zlabel("z [m]")
    if result.tracking and ref is not None:
        for e in range(k):
            ax3.plot(ref[:, e, 0], ref[:, e, 1], ref[:, e, 2], color="0.45", lw=0.8, ls="--")
    elif goal is not None:
        ax3.scatter(*goal, color="tab:green", marker="*", s=120)
    trails, arms_x, arms_y, dots = [], [], [], []
    for e in range(k):
        c = colors[e % len(colors)]
        trails.append(ax3.plot([], [], [], color=c, lw=1.0, alpha=0.7)[0])
        arms_x.append(ax3.plot([], [], [], color=c, lw=2.5)[0])        # body x axis (forward)
        arms_y.append(ax3.plot([], [], [], color="k", lw=1.5)[0])      # body y axis (left)
    if image is not None:
        axi = fig.add_subplot(1, 2, 2)
        axi.set_xlim(-1, 1); axi.set_ylim(1, -1); axi.set_aspect("equal")
        axi.set_xlabel("u (normalised)"); axi.set_ylabel("v (normalised)")
        axi.set_title("camera image of the 7 features")
        axi.add_patch(plt.Rectangle((-1, -1), 2, 2, fill=False, color="0.3"))
        for e in range(k):
            dots.append(axi.plot([], [], "o", color=colors[e % len(colors)], ms=4)[0])
    fig.subplots_adjust(left=0.0, right=0.96, wspace=0.35)
    clock = fig.suptitle("")
    crash_at = _crash_steps(result, k)
    out = _output_path(Path(path))
    mp4 = out.suffix == ".mp4"
    # x264's veryfast preset: the encoder, in its own process, kept the drawing waiting at its default
    # preset (and the file is no larger); ffmpeg takes the canvas's RGBA frames as they are, without
    # a copy to RGB here (docs/benchmarks.md, "Levers measured in session 27")
    options = dict(fps=fps, codec="libx264", macro_block_size=1, ffmpeg_params=["-preset", "veryfast"]) if mp4 \
        else dict(duration=1000.0 / fps, loop=0)

    # The axes, panes, ticks and the fixed goal or reference are drawn once; each frame restores
    # that background and draws only the moving artists on it (a full 3D redraw per frame costs
    # most of the video's time).
    moving = [*trails, *arms_x, *arms_y, *dots, clock]
    for artist in moving:
        artist.set_animated(True)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)

    def write(tmp: Path) -> None:                 # frames go to the encoder one by one, not held in memory
        with imageio.get_writer(tmp, **options) as writer:
            for s in steps:
                for e in range(k):
                    p, R = pos[s, e], att[s, e]
                    trails[e].set_data_3d(pos[:s + 1, e, 0], pos[:s + 1, e, 1], pos[:s + 1, e, 2])
                    for line, axis in ((arms_x[e], R[:, 0]), (arms_y[e], R[:, 1])):
                        a, b = p - ARM * axis, p + ARM * axis
                        line.set_data_3d([a[0], b[0]], [a[1], b[1]], [a[2], b[2]])
                    if image is not None:
                        dots[e].set_data(image[s, e, :, 0], image[s, e, :, 1])
                down = int((s >= crash_at).sum())
                clock.set_text(f"{title + '   ' if title else ''}t = {s * dt:4.1f} s"
                               + (f"   ({down} crashed)" if down else ""))
                fig.canvas.restore_region(background)
                for artist in moving:
                    fig.draw_artist(artist)
                frame = np.asarray(fig.canvas.buffer_rgba())
                writer.append_data(frame if mp4 else frame[..., :3])
    try:
        return write_atomic(out, write)
    finally:
        plt.close(fig)


def _crash_steps(result: EvalResult, k: int) -> np.ndarray:
    """The step at which each of the first ``k`` episodes' position froze (its crash; T + 1 if none),
    from the plotted positions (frozen at a crash by the evaluator)."""
    pos = result.positions.numpy()[:, :k]
    moved = np.abs(np.diff(pos, axis=0)).sum(-1) > 0                  # [T, k]
    last = np.where(moved.any(0), moved.shape[0] - np.argmax(moved[::-1], axis=0), 0)
    return np.where(result.crashed.numpy()[:k], last, pos.shape[0])


def tensorboard_video(writer, tag: str, video: str | Path, step: int, fps: int = 10, shrink: int = 2) -> int:
    """Add the video file ``video`` to the TensorBoard ``writer`` (a ``SummaryWriter``) as ``tag`` at
    ``step``: an animated gif in the Images tab, as ``SummaryWriter.add_video`` makes, at ``fps``
    frames per second of real time and 1/``shrink`` of the size. (``add_video`` itself needs moviepy
    1.x; imageio reads the file back, pillow encodes the gif here.) Returns the number of frames."""
    import imageio.v3 as iio
    from tensorboard.compat.proto.summary_pb2 import Summary

    meta = iio.immeta(video)
    src_fps = float(meta.get("fps") or 1000.0 / float(meta.get("duration") or 40.0))
    every = max(1, int(round(src_fps / fps)))
    frames = [np.asarray(f)[::shrink, ::shrink, :3] for i, f in enumerate(iio.imiter(video)) if i % every == 0]
    gif = _gif(frames, duration_ms=1000.0 * every / src_fps)
    h, w, c = frames[0].shape
    image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif)
    # the route SummaryWriter.add_video itself takes (its file writer), with the gif made here
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
    writer.flush()
    return len(frames)


def _gif(frames: list[np.ndarray], duration_ms: float, colors: int = 128) -> bytes:
    """An animated gif of RGB ``frames``, each with its own palette from pillow's fast octree
    quantiser: far quicker than pillow's default (median cut), and on line plots only shades
    differ (docs/benchmarks.md, "Levers measured in session 27")."""
    from PIL import Image

    images = [Image.fromarray(f).quantize(colors=colors, method=Image.Quantize.FASTOCTREE) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0)
    return buf.getvalue()
