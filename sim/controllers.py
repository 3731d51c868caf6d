"""What drives a rollout (sim.rollout): the policy, the scripted operator, or a fixed action table.

A controller is batch-native: `init(batch_size) -> carry` (or `init_from_states(states)` when it
needs each episode's reset state), `step(params, carry, obs) -> (carry, action)` with obs and
action batched (N, ...). actjax.policy.Controller already is one; `policy_controller` wraps a
Policy so that its norm stats travel as traced parameters.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from actjax.config import RuntimeConfig
from actjax.policy import Policy, make_chunk_fn


class Controller(Protocol):
    """What the rollout steps: actjax.policy's controller, or a scripted/replay stand-in."""

    def init(self, batch_size: int) -> Any: ...

    def step(self, params: Any, carry: Any, obs: dict[str, jax.Array]) -> tuple[Any, jax.Array]: ...


class ScriptedController:
    """The task's scripted teleoperator in the loop: its leader commands are the actions. It needs
    each episode's reset state, so it provides `init_from_states`."""

    def __init__(self, task, seed: int = 0):
        self.teleop = task.make_teleop()
        self.seed = seed

    def init(self, batch_size: int):
        raise TypeError("ScriptedController starts from the reset states: use init_from_states")

    def init_from_states(self, states, keys: jax.Array | None = None):
        """Operator states for the reset `states`; `keys` (N,) draw the per-episode operator
        parameters, by default from the controller's own stream (disjoint from the reset keys)."""
        if keys is None:
            n = states.obs["qpos"].shape[0]
            keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(self.seed), 0x7E1E0), n)
        return jax.vmap(self.teleop.init)(keys, states.obs, states.info["start_cmd"])

    def step(self, params, carry, obs):
        action, carry = jax.vmap(self.teleop.step)(obs, carry)
        return carry, action


class ReplayController:
    """Plays a fixed per-episode action table open loop: `params` is an (N, T, 7) array.

    A constant table is the deliberately broken policy; a table of recorded leader commands
    replays a teleoperator."""

    def init(self, batch_size: int):
        return jnp.int32(0)

    def step(self, table, t, obs):
        return t + 1, table[:, jnp.minimum(t, table.shape[1] - 1)]


class TeleopOrReplay:
    """The scripted operator, or where `params["replay"]` (a bool, scalar or (N,)) the leader table
    `params["leader"]` (N, T, 7) played open loop: one compiled program records demonstrations
    and replays them. The operator steps either way (its state, e.g. the phase, stays traceable).
    The carry is (operator state, step)."""

    def __init__(self, task, seed: int = 0):
        self.scripted = ScriptedController(task, seed)
        self.replay = ReplayController()

    @property
    def teleop(self):
        return self.scripted.teleop

    def init(self, batch_size: int):
        raise TypeError("TeleopOrReplay starts from the reset states: use init_from_states")

    def init_from_states(self, states, keys: jax.Array | None = None):
        return self.scripted.init_from_states(states, keys), self.replay.init(states.obs["qpos"].shape[0])

    def step(self, params, carry, obs):
        ts, t = carry
        ts, command = self.scripted.step(None, ts, obs)
        t, given = self.replay.step(params["leader"], t, obs)
        replay = jnp.asarray(params["replay"])
        return (ts, t), jnp.where(replay.reshape(replay.shape + (1,)), given, command)


def policy_controller(policy: Policy, runtime: RuntimeConfig | None = None):
    """(controller, params) of a Policy with its norm stats as a traced argument next to the model
    params, so one compiled program serves every checkpoint of the same config. `runtime`: how
    the chunks become actions (ensembling, chunk execution), default the checkpoint's own
    (sim.sweep.runtime_config makes one from --runtime-set)."""
    config, graphdef = policy.config, policy.graphdef
    rt = config.runtime if runtime is None else runtime

    def chunk_fn(p, obs):
        return make_chunk_fn(config, graphdef, p["norm"])(p["model"], obs)

    ctrl = dataclasses.replace(policy.controller(rt.temporal_ensemble,
                                                 rt.action_steps(config.model.chunk),
                                                 rt.ensemble_k), chunk_fn=chunk_fn)
    return ctrl, {"model": policy.params, "norm": policy.norm_stats}


class RunGroups:
    """Many policies in one batch: group g holds `n_runs[g]` runs of one controller (same config,
    so same parameter shapes); their params come stacked on a leading run axis, `params[g]`.

    Worlds are laid out group by group, run by run: group 0 run 0's `episodes` worlds, then group 0
    run 1's, ..., then group 1's. Each group's controller steps vmapped over its runs, each run on
    its own (episodes, ...) slice, so run r acts exactly as it would alone on those worlds; one
    evaluation program then serves every run of a study task (sim.eval.evaluate_runs)."""

    def __init__(self, controllers, n_runs, episodes: int):
        if len(controllers) != len(n_runs):
            raise ValueError(f"{len(controllers)} controllers for {len(n_runs)} run counts")
        self.controllers, self.n_runs, self.episodes = list(controllers), list(n_runs), episodes

    @property
    def batch_size(self) -> int:
        return sum(self.n_runs) * self.episodes

    def init(self, batch_size: int):
        if batch_size != self.batch_size:
            raise ValueError(f"RunGroups drives {self.batch_size} worlds ({sum(self.n_runs)} runs x "
                             f"{self.episodes} episodes), not {batch_size}")
        return [jax.tree.map(lambda x, r=r: jnp.broadcast_to(x, (r, *x.shape)), c.init(self.episodes))
                for c, r in zip(self.controllers, self.n_runs, strict=True)]

    def step(self, params, carry, obs):
        n, offset, carries, actions = self.episodes, 0, [], []
        for ctrl, r, p, c in zip(self.controllers, self.n_runs, params, carry, strict=True):
            group_obs = jax.tree.map(lambda x, o=offset, r=r: x[o:o + r * n].reshape((r, n, *x.shape[1:])),
                                     obs)
            c, action = jax.vmap(ctrl.step)(p, c, group_obs)
            carries.append(c)
            actions.append(action.reshape((r * n, *action.shape[2:])))
            offset += r * n
        return carries, jnp.concatenate(actions)
