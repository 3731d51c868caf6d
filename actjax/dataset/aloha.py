"""Import ALOHA HDF5 episodes (tonyzhaozh/aloha, act-plus-plus) into an EpisodeStore.

ALOHA file layout, one episode per `episode_<i>.hdf5`:
    /observations/qpos    (T, 14 | 7)  follower ("puppet") joints; gripper normalised to [0, 1]
    /observations/qvel    (T, 14 | 7)
    /observations/effort  (T, 14 | 7)  follower servo current (mA on ALOHA's xs_sdk)
    /observations/images/<cam>  (T, H, W, 3) uint8 raw, or (T, N) uint8 padded JPEG bytes when
                          attrs["compress"] is set (act-plus-plus), with /compress_len (cams, T)
    /action               (T, 14 | 7)  leader ("master") joints = the teleop command; gripper
                          normalised to [0, 1]
Bimanual files (14 columns: left arm then right arm) are imported one arm at a time (`arm`).
ALOHA grippers are normalised to [0, 1]; actjax stores the follower gripper joint angle, so both
are mapped into `gripper_range` (ALOHA v1's follower gripper joint range, re-measure on yours).
"""

from __future__ import annotations

import dataclasses
import re
import warnings
from pathlib import Path

import h5py
import numpy as np
from rich.progress import Progress

from actjax.dataset.episode import JOINT_NAMES, DatasetError, DatasetMeta, Episode
from actjax.dataset.images import decode_jpeg
from actjax.dataset.store import EpisodeStore

# ALOHA v1 follower gripper joint range, radians (aloha_scripts/constants.py PUPPET_GRIPPER_JOINT_*).
ALOHA_GRIPPER_RANGE = (-0.6213, 1.4910)


@dataclasses.dataclass(frozen=True)
class AlohaImportOptions:
    arm: str = "auto"  # "auto" (7-column files), "left" or "right" (14-column bimanual files)
    fps: float = 50.0
    cameras: tuple[str, ...] | None = None  # None = every camera in the first file
    # Effort conversion: stored effort = raw * effort_scale, with unit effort_unit.
    effort_scale: float = 1.0
    effort_unit: str = "mA"
    # Map ALOHA's [0, 1] gripper into this joint range (radians); None keeps it normalised.
    gripper_range: tuple[float, float] | None = ALOHA_GRIPPER_RANGE
    # act-plus-plus wrote JPEGs with cv2 (BGR order): flip back to RGB on decode.
    jpeg_bgr: bool = True
    allow_missing_effort: bool = False
    image_codec: str = "jpeg"
    jpeg_quality: int = 60
    robot: str = "aloha"
    task: str = ""


def episode_files(src: Path) -> list[Path]:
    if src.is_file():
        return [src]
    files = [p for p in src.glob("*.hdf5")] + [p for p in src.glob("*.h5")]
    if not files:
        raise DatasetError(f"no .hdf5 files in {src}; point SRC at a folder of ALOHA episode_*.hdf5")

    def key(p: Path):
        m = re.search(r"(\d+)", p.stem)
        return (int(m.group(1)) if m else -1, p.name)

    return sorted(files, key=key)


def _columns(n_cols: int, arm: str, where: str) -> slice:
    if arm == "auto":
        if n_cols == 7:
            return slice(0, 7)
        raise DatasetError(f"{where}: {n_cols}-column qpos (bimanual ALOHA?); choose --arm left or "
                           "--arm right to import one arm")
    if n_cols != 14:
        raise DatasetError(f"{where}: --arm {arm} needs 14-column (bimanual) data, found {n_cols}")
    return slice(0, 7) if arm == "left" else slice(7, 14)


def _read_images(f: h5py.File, cam: str, index: int, opts: AlohaImportOptions, where: str) -> np.ndarray:
    ds = f[f"/observations/images/{cam}"]
    compressed = bool(f.attrs.get("compress", False)) or ds.ndim == 2
    if not compressed:
        if ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8:
            raise DatasetError(f"{where}: camera {cam!r} is {ds.dtype}{ds.shape}, expected uint8 (T, H, W, 3)")
        return ds[()]
    data = ds[()]
    lengths = f["/compress_len"][index] if "/compress_len" in f else [data.shape[1]] * len(data)
    frames = []
    for t, (row, n) in enumerate(zip(data, lengths, strict=True)):
        img = decode_jpeg(row[: int(n)].tobytes(), where=f"{where} camera {cam} step {t}")
        frames.append(img[..., ::-1] if opts.jpeg_bgr else img)
    return np.stack(frames)


def read_aloha_episode(path: Path, opts: AlohaImportOptions, cameras: tuple[str, ...]) -> Episode:
    where = str(path)
    with h5py.File(path, "r") as f:
        for key in ("/observations/qpos", "/action"):
            if key not in f:
                raise DatasetError(f"{where}: missing {key}; is this an ALOHA episode file?")
        qpos = f["/observations/qpos"][()]
        cols = _columns(qpos.shape[1], opts.arm, where)
        action = f["/action"][()]
        if action.shape != qpos.shape:
            raise DatasetError(f"{where}: /action is {action.shape} but /observations/qpos is {qpos.shape}")
        qvel = f["/observations/qvel"][()] if "/observations/qvel" in f else None
        if qvel is None:
            qvel = np.gradient(qpos, axis=0) * opts.fps
        if "/observations/effort" in f:
            effort = f["/observations/effort"][()][:, cols] * opts.effort_scale
        elif opts.allow_missing_effort:
            effort = np.zeros((len(qpos), 7))
        else:
            raise DatasetError(f"{where}: no /observations/effort (a sim episode?); pass "
                               "--allow-missing-effort to store zeros (then don't train *_tau variants)")
        cam_index = {c: i for i, c in enumerate(f["/observations/images"].keys())} if "/observations/images" in f else {}
        images = {}
        for cam in cameras:
            if cam not in cam_index:
                raise DatasetError(f"{where}: no camera {cam!r}; it has {sorted(cam_index)}")
            images[cam] = _read_images(f, cam, cam_index[cam], opts, where)
    follower = qpos[:, cols].astype(np.float64)
    leader = action[:, cols].astype(np.float64)
    if opts.gripper_range is not None:
        lo, hi = opts.gripper_range
        follower[:, 6] = lo + follower[:, 6] * (hi - lo)
        leader[:, 6] = lo + leader[:, 6] * (hi - lo)
    return Episode(
        follower_qpos=follower.astype(np.float32),
        follower_qvel=qvel[:, cols].astype(np.float32),
        follower_effort=effort.astype(np.float32),
        leader_qpos=leader.astype(np.float32),
        images=images or None,
        labels={"source_file": path.name},
    )


def import_aloha(src: str | Path, dst: str | Path, opts: AlohaImportOptions = AlohaImportOptions(),
                 progress: bool = True) -> EpisodeStore:
    """Import every episode file in `src` into a new dataset at `dst`; returns the store.

    Files that fail validation (NaN, too short, ...) raise with the file named; the episodes
    already imported stay in `dst`, and re-running with the bad file removed resumes cleanly.
    """
    src, dst = Path(src), Path(dst)
    files = episode_files(src)
    with h5py.File(files[0], "r") as f:
        available = tuple(f["/observations/images"].keys()) if "/observations/images" in f else ()
        cameras = tuple(opts.cameras) if opts.cameras is not None else available
        size = None
        if cameras:
            first = _read_images(f, cameras[0], list(available).index(cameras[0]), opts, str(files[0]))
            size = tuple(first.shape[1:3])
        sim = bool(f.attrs.get("sim", False))
    meta = DatasetMeta(
        fps=opts.fps, joint_names=JOINT_NAMES, robot=opts.robot, task=opts.task,
        effort_unit=opts.effort_unit, camera_names=cameras, image_size=size,
        source=f"ALOHA HDF5 import of {src} (arm={opts.arm}, sim={sim})",
        image_codec=opts.image_codec, jpeg_quality=opts.jpeg_quality,
    )
    store = EpisodeStore.create(dst, meta, exist_ok=True)
    done = {store.info(i)["labels"].get("source_file") for i in range(len(store))}
    todo = [p for p in files if p.name not in done]
    if done:
        warnings.warn(f"{dst} already holds {len(done)} imported file(s); importing the other "
                      f"{len(todo)}", stacklevel=2)
    with Progress(disable=not progress) as bar:
        task = bar.add_task("import ALOHA", total=len(todo))
        for p in todo:
            store.append(read_aloha_episode(p, opts, cameras))
            bar.advance(task)
    return store
