"""The rollout engine of sim.record and sim.eval: N worlds of one task, a controller in the loop.

    rollout = Rollout(task, controller, traces=pick_traces(("action", "qpos")))
    states, carry = rollout.start(params, keys)        # vmapped task.reset + controller init
    (states, carry), traces = rollout.advance(params, states, carry, n_steps)

Both are pure (jit them; `program(n_steps)` jits the whole episode as one program). `advance`
runs `lax.scan` over control steps: the controller sees the observation (only `obs_keys`, if
given), computes the batch's actions (it is batch-native: the policy's transformer sees all N
observations as one batch), and the vmapped `task.step` applies them. Each trace records, per
step, something of the state the action was computed from (or the action itself); they come back
batch-major, (N, T, ...). sim.eval runs one program over the whole episode with a progress
callback inside the scan; sim.record calls `advance` chunk after chunk (a progress bar between
chunks) after starting its episodes its own way (operator keys drawn from the episode key).

Host-stepped mode (a `renderer`, sim.render.HostRenderer: an image policy on a machine without
in-graph rendering): `host_program(n_steps)` advances one control tick at a time, a jitted
`tick` per step, rendering the batch's camera frames on the host between ticks and passing them
to the controller as obs["images"]; the physics stays batched. (In-graph frames, mjx.render on a
GPU, would come from `ContactTask.images` inside the scan instead; not implemented.)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sim.controllers import Controller
from sim.tasks import ContactTask, State

# A trace: (task, batched pre-step states, controller carry after its step, actions) -> (N, ...).
Trace = Callable[[ContactTask, State, Any, jax.Array], jax.Array]

TRACES: dict[str, Trace] = {
    "action": lambda task, states, carry, action: action,
    # the observation the controller saw at this step
    "qpos": lambda task, states, carry, action: states.obs["qpos"],
    "qvel": lambda task, states, carry, action: states.obs["qvel"],
    "effort": lambda task, states, carry, action: states.obs["effort"],
    "env_state": lambda task, states, carry, action: states.obs["env_state"],
    "tcp": lambda task, states, carry, action: jax.vmap(task.tcp_pos)(states.data),
    # the world's full qpos (finger slides, object joints): what sim.render redraws afterwards
    "sim_qpos": lambda task, states, carry, action: states.data.qpos,
    # the task's sim-truth contact force (0 for a task without one)
    "force": lambda task, states, carry, action: states.metrics.get(
        "force", jnp.zeros(action.shape[:1], jnp.float32)),
}


INFO_PREFIX = "info:"  # "info:KEY[.ATTR...]": a field of the task's per-world info (e.g. ink_work)


def info_trace(path: str) -> Trace:
    """The trace of states.info[KEY] (then .ATTR... of it), e.g. "ink_work" or "servo.torque"."""
    key, *attrs = path.split(".")

    def trace(task, states, carry, action):
        x = states.info[key]
        for a in attrs:
            x = getattr(x, a)
        return x

    return trace


def pick_traces(names: Sequence[str]) -> dict[str, Trace]:
    """The named built-in traces (from TRACES), and "info:KEY[.ATTR]" ones (`info_trace`)."""
    unknown = {k for k in names if k not in TRACES and not k.startswith(INFO_PREFIX)}
    if unknown:
        raise ValueError(f"unknown trace(s) {sorted(unknown)}; choose from {sorted(TRACES)} or "
                         f"{INFO_PREFIX}KEY")
    return {k: TRACES[k] if k in TRACES else info_trace(k[len(INFO_PREFIX):]) for k in names}


class Rollout:
    """Batched closed-loop rollouts of `task` driven by `controller` (sim.controllers).

    `traces`: name -> Trace recorded per step. `obs_keys` limits what the controller sees to the
    keys the policy reads (None: the whole observation). `progress(t)` is called from the host
    every `progress_every` control steps of `advance` (t counted from the call's first step).
    `renderer` (with `cameras` and `render(states) -> {cam: (N, H, W, 3)}`): the controller sees
    its frames as obs["images"]; only `host_program` runs it.
    """

    def __init__(self, task: ContactTask, controller: Controller, *,
                 traces: Mapping[str, Trace] | None = None, obs_keys: Sequence[str] | None = None,
                 progress: Callable[[int], None] | None = None, progress_every: int = 25,
                 renderer=None):
        self.task, self.controller = task, controller
        self.renderer = renderer
        self.traces = dict(traces or {})
        self.obs_keys = None if obs_keys is None else tuple(obs_keys)
        self.progress, self.progress_every = progress, progress_every
        self._reset = jax.vmap(task.reset)
        self._step = jax.vmap(task.step)

    def start(self, params, keys: jax.Array) -> tuple[State, Any]:
        """Reset one world per key and initialise the controller on them."""
        states = self._reset(keys)
        if hasattr(self.controller, "init_from_states"):
            return states, self.controller.init_from_states(states)
        return states, self.controller.init(keys.shape[0])

    def tick(self, params, states: State, carry, images=None):
        """One control step: ((states, carry), this step's traces (N, ...)). `images`: the
        frames of `states` ({cam: (N, H, W, 3)}), added to the observation."""
        obs = states.obs if self.obs_keys is None else {
            k: states.obs[k] for k in self.obs_keys if k != "images"}
        if images is not None:
            obs = {**obs, "images": images}
        carry, action = self.controller.step(params, carry, obs)
        action = action.astype(jnp.float32)
        trace = {k: fn(self.task, states, carry, action) for k, fn in self.traces.items()}
        return (self._step(states, action), carry), trace

    def advance(self, params, states: State, carry, n_steps: int):
        """`n_steps` control steps from (states, carry): ((states, carry), traces (N, n_steps, ...))."""
        if self.renderer is not None:
            raise TypeError("a Rollout with a renderer steps on the host: use host_program")

        def body(c, t):
            c, trace = self.tick(params, *c)
            if self.progress is not None:
                jax.lax.cond((t + 1) % self.progress_every == 0,
                             lambda: jax.debug.callback(self.progress, t + 1), lambda: None)
            return c, trace

        (states, carry), traces = jax.lax.scan(body, (states, carry), jnp.arange(n_steps))
        return (states, carry), jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traces)

    def host_program(self, n_steps: int):
        """The episode `(params, keys) -> (final states, traces)` stepped from the host: a jitted
        `start`, then per control step the renderer's frames and a jitted `tick`. Traces come back
        as numpy (N, n_steps, ...), the frames the controller saw under "images/<cam>"."""
        start, tick = jax.jit(self.start), jax.jit(self.tick)

        def run(params, keys):
            states, carry = start(params, keys)
            steps = []
            for t in range(n_steps):
                images = self.renderer.render(states)
                (states, carry), trace = tick(params, states, carry, images)
                steps.append({**jax.device_get(trace),
                              **{f"images/{c}": v for c, v in images.items()}})
                if self.progress is not None and (t + 1) % self.progress_every == 0:
                    self.progress(t + 1)
            traces = {k: np.stack([s[k] for s in steps], axis=1) for k in steps[0]}
            return states, traces

        return run

    def episode(self, params, keys: jax.Array, n_steps: int) -> tuple[State, dict[str, jax.Array]]:
        """`start` then `advance` over `n_steps`: (final states, traces)."""
        states, carry = self.start(params, keys)
        (states, _), traces = self.advance(params, states, carry, n_steps)
        return states, traces

    def program(self, n_steps: int):
        """The jitted episode `(params, keys) -> (final states, traces)`."""
        return jax.jit(lambda params, keys: self.episode(params, keys, n_steps))
