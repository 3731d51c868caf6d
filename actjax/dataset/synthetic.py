"""Synthetic leader–follower episodes for tests, benchmarks and smoke runs.

The leader follows smooth random sinusoids; the follower tracks it through a first-order lag (as
a position-controlled servo does), and the effort is proportional to the tracking error (a PD
controller's torque). So leader and future-follower targets differ, and effort carries information
about the next motion, like on the robot.
"""

from __future__ import annotations

import numpy as np

from actjax.dataset.episode import Episode


def synthetic_episode(rng: np.random.Generator, length: int, *, joint_dim: int = 7,
                      cameras: tuple[str, ...] = (), image_size: tuple[int, int] = (48, 64),
                      env_state_dim: int = 0, fps: float = 50.0) -> Episode:
    t = np.arange(length) / fps
    freq = rng.uniform(0.2, 1.0, joint_dim)
    phase = rng.uniform(0, 2 * np.pi, joint_dim)
    amp = rng.uniform(0.2, 0.8, joint_dim)
    leader = (amp * np.sin(2 * np.pi * freq * t[:, None] + phase)).astype(np.float32)
    follower = np.empty_like(leader)
    follower[0] = leader[0]
    alpha = 0.3  # per-step tracking gain
    for i in range(1, length):
        follower[i] = follower[i - 1] + alpha * (leader[i - 1] - follower[i - 1])
    qvel = np.gradient(follower, axis=0) * fps if length > 1 else np.zeros_like(follower)
    effort = (4.0 * (leader - follower) + 0.01 * rng.standard_normal(leader.shape)).astype(np.float32)
    env_state = None
    if env_state_dim:
        env_state = np.repeat(rng.uniform(-1, 1, (1, env_state_dim)), length, 0).astype(np.float32)
    images = None
    if cameras:
        images = {cam: synthetic_frames(rng, follower, image_size) for cam in cameras}
    return Episode(follower_qpos=follower, follower_qvel=qvel.astype(np.float32),
                   follower_effort=effort, leader_qpos=leader, env_state=env_state, images=images,
                   labels={"synthetic": 1}, success=True)


def synthetic_frames(rng: np.random.Generator, qpos: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(T, H, W, 3) uint8 frames: a smooth background and a blob whose position follows the arm."""
    T = len(qpos)
    h, w = image_size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([xx / w, yy / h, 0.5 + 0.0 * xx], -1) * 180 + 30
    cx = (0.5 + 0.35 * np.tanh(qpos[:, 0])) * w
    cy = (0.5 + 0.35 * np.tanh(qpos[:, 1])) * h
    r2 = (xx[None] - cx[:, None, None]) ** 2 + (yy[None] - cy[:, None, None]) ** 2
    blob = np.exp(-r2 / (2 * (0.08 * w) ** 2))[..., None] * np.array([200.0, -100.0, -50.0])
    noise = rng.normal(0, 3, (T, h, w, 3))
    return np.clip(base[None] + blob + noise, 0, 255).astype(np.uint8)


def write_synthetic_dataset(path, n_episodes: int, *, lengths=(40, 80), seed: int = 0,
                            cameras: tuple[str, ...] = (), image_size: tuple[int, int] = (48, 64),
                            env_state_dim: int = 0, joint_dim: int = 7, image_codec: str = "jpeg"):
    """Create an EpisodeStore of synthetic episodes with lengths drawn from [lo, hi]."""
    from actjax.dataset.episode import JOINT_NAMES, DatasetMeta
    from actjax.dataset.store import EpisodeStore

    names = JOINT_NAMES if joint_dim == 7 else tuple(f"joint{i}" for i in range(joint_dim))
    meta = DatasetMeta(joint_names=names, robot="synthetic", task="synthetic",
                       camera_names=cameras, image_size=image_size if cameras else None,
                       env_state_dim=env_state_dim, source="actjax.dataset.synthetic",
                       image_codec=image_codec)
    store = EpisodeStore.create(path, meta)
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        T = int(rng.integers(lengths[0], lengths[1] + 1))
        store.append(synthetic_episode(rng, T, joint_dim=joint_dim, cameras=cameras,
                                       image_size=image_size, env_state_dim=env_state_dim))
    return store
