"""Shared, session-scoped compiled sim programs: one scripted-demo rollout per task per session.

An MJX compile costs 15-40 s on the 2-core CI machine (minutes when it is loaded), so every test
that needs episodes of a task takes them from `demos(name)`; replays reuse the same compiled
program (`DemoRunner.run(keys, leader=...)`)."""

import jax
import pytest

import sim  # noqa: F401  (XLA_FLAGS before jax initialises)
from sim import servo
from sim.cue import task_options
from sim.record import get_demo_runner
from sim.seeds import record_keys
from sim.tasks import make
from sim.tasks.teleop import HUMAN_VARIATION

BATCH = 12  # episodes per task in tests (the >= 95 % figures come from `python -m sim.record`)
SEED = 2024
# Tasks tested under the settings the project's defaults move to (issue 14): the X-series
# motor-model servos, camera-like env_state (pose error, plug_insert's initial lean only) and an
# operator with human variation. The others still run their defaults.
REALISTIC = ("board_wipe",)


def demo_setup(name):
    """The task object and its operator (None: the task's own) that `demos` runs for `name`."""
    if name not in REALISTIC:
        return name, None
    task = make(name, servo=servo.preset("xm_motor"), **task_options(name, camera=True))
    return task, task.make_teleop(**HUMAN_VARIATION)


@pytest.fixture(scope="session")
def demos():
    cache = {}

    def get(name):
        if name not in cache:
            task, teleop = demo_setup(name)
            ro = get_demo_runner(task, BATCH, teleop=teleop)
            keys = record_keys(SEED, BATCH)
            traj, metrics, modes = ro.run(keys)
            cache[name] = dict(rollout=ro, task=ro.task, keys=keys, traj=traj, metrics=metrics,
                               modes=modes)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def resets():
    """Per task: jitted vmapped reset over many keys (cheap: no physics step inside)."""
    cache = {}

    def get(name, n=300):
        if (name, n) not in cache:
            task = get_demo_runner(name, BATCH).task
            states = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(7), n))
            cache[(name, n)] = (task, states)
        return cache[(name, n)]

    return get
