"""Shared, session-scoped compiled sim programs: one scripted-demo rollout per task per session.

An MJX compile costs 15-40 s on the 2-core CI machine (minutes when it is loaded), so every test
that needs episodes of a task takes them from `demos(name)`; replays reuse the same compiled
program (`DemoRunner.run(keys, leader=...)`)."""

import jax
import pytest

import sim  # noqa: F401  (XLA_FLAGS before jax initialises)
from sim.record import get_demo_runner
from sim.seeds import record_keys
from sim.tasks import make
from sim.tasks.base import EXACT_POSE

BATCH = 12  # episodes per task in tests (the >= 95 % figures come from `python -m sim.record`)
SEED = 2024
RESETS = 300  # worlds of the `resets` fixture


def reset_keys(n: int = RESETS):
    """The reset keys of the `resets` fixture (a test resetting other task configs in the same
    worlds uses them)."""
    return jax.random.split(jax.random.key(7), n)


@pytest.fixture(scope="session")
def demos():
    cache = {}

    def get(name):
        if name not in cache:
            ro = get_demo_runner(name, BATCH)
            keys = record_keys(SEED, BATCH)
            traj, metrics, modes = ro.run(keys)
            cache[name] = dict(rollout=ro, task=ro.task, keys=keys, traj=traj, metrics=metrics,
                               modes=modes)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def resets():
    """Per task: jitted vmapped reset over many keys (cheap: no physics step inside). The task has
    the exact env_state pose (EXACT_POSE): these tests check where the world puts things against
    what env_state says; the camera-like error has its own test (test_options)."""
    cache = {}
    tasks = {}

    def get(name, n=RESETS):
        if (name, n) not in cache:
            if name not in tasks:
                tasks[name] = make(name, **EXACT_POSE)
            task = tasks[name]
            states = jax.jit(jax.vmap(task.reset))(reset_keys(n))
            cache[(name, n)] = (task, states)
        return cache[(name, n)]

    return get
