"""Checks every registered task must pass, shared by the per-task test modules."""

import jax.numpy as jnp
import numpy as np
from conftest import BATCH


def check_reset_step_shapes(task, states):
    """Jitted (vmapped) reset: observation keys, shapes and dtypes (ARCHITECTURE observation
    dict); the jitted step is exercised by every rollout (`check_rollout_finite`)."""
    want = {"qpos": (7,), "qvel": (7,), "effort": (7,), "env_state": (task.env_state_dim,),
            **task.operator_obs}  # what only the scripted operator watches
    assert {k: v.shape[1:] for k, v in states.obs.items()} == want
    assert all(v.dtype == jnp.float32 for v in states.obs.values())
    assert not np.asarray(states.done).any()
    assert "success" in states.metrics and "nan" in states.metrics


def check_rollout_finite(demo):
    traj, metrics = demo["traj"], demo["metrics"]
    T = demo["task"].episode_steps
    assert traj["follower_qpos"].shape == (BATCH, T, 7)
    assert traj["env_state"].shape == (BATCH, T, demo["task"].env_state_dim)
    for k in ("follower_qpos", "follower_qvel", "follower_effort", "leader_qpos", "env_state"):
        assert np.isfinite(traj[k]).all(), k
    assert not metrics["nan"].any()


def check_pose_randomised(task, states):
    """Planar pose within the configured box, really applied to the object body, spread out."""
    cfg = task.config
    pose = np.asarray(states.obs["env_state"])
    lo = np.array([cfg.center[0] - cfg.half_range[0], cfg.center[1] - cfg.half_range[1], -cfg.yaw_range])
    hi = np.array([cfg.center[0] + cfg.half_range[0], cfg.center[1] + cfg.half_range[1], cfg.yaw_range])
    assert (pose >= lo - 1e-6).all() and (pose <= hi + 1e-6).all()
    assert (pose.std(0) > 0.25 * (hi - lo) / np.sqrt(12)).all()  # not collapsed to a point
    return pose


def check_mode_proportions(modes, probs, n_sigma=4.0):
    n = len(modes)
    for i, p in enumerate(probs):
        k = int((modes == i).sum())
        assert abs(k - n * p) <= n_sigma * np.sqrt(n * p * (1 - p)) + 1, (i, k, n, p)


def check_demo_success(demo, min_rate=0.9):
    rate = float(demo["metrics"]["success"].mean())
    assert rate >= min_rate, (rate, demo["modes"], demo["metrics"]["success"])
