"""MP4s of evaluation rollouts: the cameras side by side, the contact-force trace under them.

    paths = write_rollout_videos(task, result, out_dir, per_mode=2)

Frames are rendered afterwards (sim.render) from the world qpos the rollout recorded (trace
"sim_qpos") and the episodes' model fields, so a state-only policy's rollouts can be watched too.
One MP4 per hidden mode, its first `per_mode` episodes back to back, encoded with PyAV (H.264,
yuv420p) at the control rate, i.e. real time.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from sim.render import HostRenderer
from sim.report import pyplot

VIDEO_CAMERAS = ("cam_high", "cam_low", "cam_left_wrist")
VIDEO_SIZE = (240, 320)


def write_mp4(path: Path, frames: Iterable[np.ndarray], fps: float) -> Path:
    """Encode (H, W, 3) uint8 RGB frames (all one size) as H.264 in an MP4."""
    # imported here, not at the top: PyAV is only needed for videos, and a GPU lease without its
    # 36 MB wheel still runs every evaluation (sim.eval imports this module)
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = None
        for frame in frames:
            if stream is None:
                stream = container.add_stream("libx264", rate=round(fps))
                stream.height, stream.width = frame.shape[0] // 2 * 2, frame.shape[1] // 2 * 2
                stream.pix_fmt = "yuv420p"  # what players expect; needs even sizes
            frame = np.ascontiguousarray(frame[:stream.height, :stream.width])
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    return path


def force_strip(force: np.ndarray, dt: float, width: int, height: int, title: str):
    """The force trace as an (height, width, 3) image, and the pixel column of each step."""
    plt = pyplot()
    dpi = 100
    fig, ax = plt.subplots(figsize=(width / dpi, height / dpi), dpi=dpi)
    t = np.arange(len(force)) * dt
    ax.plot(t, force, lw=1.2)
    ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("time [s]", fontsize=7)
    ax.set_ylabel("force [N]", fontsize=7)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.3, top=0.8)  # fixed: any strip size
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    columns = np.round(ax.transData.transform(np.c_[t, np.zeros_like(t)])[:, 0]).astype(int)
    plt.close(fig)
    return image, np.clip(columns, 0, width - 1)


def rollout_frames(renderer: HostRenderer, qpos: np.ndarray, model_fields: dict[str, np.ndarray],
                   force: np.ndarray, dt: float, title: str) -> Iterable[np.ndarray]:
    """The video frames of one episode: qpos (T, nq), its model fields (unbatched), force (T,)."""
    T = qpos.shape[0]
    fields = {k: np.broadcast_to(v, (T,) + np.shape(v)) for k, v in model_fields.items()}
    images = renderer.render_qpos(qpos, fields)
    top = np.concatenate([images[c] for c in renderer.cameras], axis=2)  # (T, H, W·cams, 3)
    width = top.shape[2]
    strip, columns = force_strip(force, dt, width, max(96, renderer.image_size[0] // 2), title)
    for t in range(T):
        bottom = strip.copy()
        bottom[:, columns[t]] = (220, 30, 30)  # the cursor: now
        yield np.concatenate([top[t], bottom], axis=0)


def write_rollout_videos(task, result, out_dir: Path, per_mode: int,
                         cameras: Sequence[str] = VIDEO_CAMERAS,
                         image_size: tuple[int, int] = VIDEO_SIZE) -> list[Path]:
    """One MP4 per hidden mode of an EvalResult whose traces hold "sim_qpos" and "force"."""
    traces, roll = result.traces, result.outcomes
    missing = {"sim_qpos", "force"} - set(traces)
    if missing:
        raise ValueError(f"the evaluation did not record {sorted(missing)}: pass them in `record`")
    renderer = HostRenderer(task, cameras, image_size)
    dt = task.config.ctrl_dt
    paths = []
    success = np.asarray(roll.success["success"])
    try:
        for mode in task.mode_names:
            episodes = np.flatnonzero(np.asarray(roll.modes) == mode)[:per_mode]
            if not len(episodes):
                continue

            def frames(episodes=episodes, mode=mode):
                for i in episodes:
                    title = (f"{task.name} {roll.variant}, mode {mode}, episode {i}: "
                             f"{'success' if success[i] else 'failure'} (contact force, sim truth)")
                    fields = {k: v[i] for k, v in result.model_fields.items()}
                    yield from rollout_frames(renderer, traces["sim_qpos"][i], fields,
                                              traces["force"][i], dt, title)

            paths.append(write_mp4(Path(out_dir) / f"video-{task.name}-{roll.variant}-{mode}.mp4",
                                   frames(), 1.0 / dt))
    finally:
        renderer.close()
    return paths
