"""A real (debug-config, random-weight) actjax Policy in the loop, and hw.deploy end to end on
the emulated follower: warm-up before torque-on, slow approach, safe writes, torque off."""

import numpy as np
import pytest

from actjax.config import get_config
from actjax.normalize import NormStats
from actjax.policy import Policy
from hw.arms import VX300S_FOLLOWER
from hw.deploy import DeployArgs, deploy
from hw.loop import ControllerPolicy, ControlLoop, ThreadedChunkPolicy
from hw.sources import SourceMismatch, check_sources

MID_POSE = np.array([0.0, -0.5, 0.6, 0.0, 0.4, 0.0, 1.0])


def _stats(model):
    dims = {"qpos": 7, "action": 7, "effort": model.effort_dim}
    stats = {k: (np.zeros(d), np.full(d, 0.3)) for k, d in dims.items() if d}
    stats["qpos"] = (MID_POSE, np.full(7, 0.3))
    stats["action"] = (MID_POSE, np.full(7, 0.3))
    return NormStats(stats)


@pytest.fixture(scope="session")
def debug_policy():
    cfg = get_config("debug")
    return Policy.random_init(cfg, _stats(cfg.model))


@pytest.fixture(scope="session")
def debug_run(tmp_path_factory, debug_policy):
    from actjax import checkpoint

    run = tmp_path_factory.mktemp("runs") / "debug-test"
    mgr = checkpoint.make_manager(run)
    params = debug_policy.params  # a pure dict of arrays
    checkpoint.save(mgr, 1, params=params, train_state={"step": np.array(1)},
                    assets=checkpoint.make_assets(debug_policy.config, debug_policy.norm_stats))
    mgr.close()
    return run


def _safe_writes(client, bus_tick_lo, bus_tick_hi, step_ticks):
    joint_of = {j.master_id: k for k, j in enumerate(VX300S_FOLLOWER.joints)}
    writes = client.goal_writes("follower")
    for w in writes:
        k = joint_of[w["id"]]
        assert bus_tick_lo[k] <= w["value"] <= bus_tick_hi[k]
        if w["recent"]:  # within the step clamp of a position the servo reported
            assert min(abs(w["value"] - p) for p in w["recent"]) <= step_ticks[k], w
    return writes


@pytest.mark.slow
def test_debug_policy_in_the_loop_both_runtimes(emu, bus, debug_policy):
    runner = ControllerPolicy(debug_policy)  # temporal ensembling per the debug config
    loop = ControlLoop(bus, runner, watchdog_20ms=25, park=False, max_read_failures=50)
    runner.warmup(loop.observation(bus.read_state()))
    report = loop.run(duration_s=1.5)
    assert report.reason == "completed", report.describe()
    assert report.stats["ticks"] > 30 and report.stats["policy_ms_p50"] < 20
    threaded = ThreadedChunkPolicy(debug_policy.infer_chunk, refresh_every=5)
    report = ControlLoop(bus, threaded, watchdog_20ms=25, park=False, max_read_failures=50).run(duration_s=1.5)
    threaded.close()
    assert report.reason == "completed", report.describe()
    assert len(threaded.latencies_ms) >= 2  # chunks kept coming from the worker thread
    _safe_writes(emu.client, bus.tick_lo, bus.tick_hi, bus.step_ticks)


def test_sources_checked_against_the_config():
    model = get_config("debug").model

    class EnvState:
        def __init__(self, dim):
            self.dim = dim

        def spec(self):
            return {"env_state": (self.dim,)}

        def read(self):
            return {"env_state": np.zeros(self.dim, np.float32)}

    check_sources(model, [])
    with pytest.raises(SourceMismatch, match="reads none"):
        check_sources(model, [EnvState(3)])
    import dataclasses

    with_env = dataclasses.replace(model, env_state_dim=4)
    with pytest.raises(SourceMismatch, match="--env-state"):
        check_sources(with_env, [])
    with pytest.raises(SourceMismatch, match=r"\(3,\).*\(4,\)"):
        check_sources(with_env, [EnvState(3)])
    check_sources(with_env, [EnvState(4)])


@pytest.mark.slow
def test_deploy_cli_path_on_emulated_follower(emu, debug_run):
    from hw.bus import DynamixelBus

    result = deploy(DeployArgs(checkpoint=debug_run, port=emu.ports["follower"], seconds=1.5,
                               approach_speed=1.5, watchdog_20ms=25, max_read_failures=50))
    assert result["reason"] == "completed", result
    assert result["start_reached"] and result["parked"] and result["torque_off_failed"] == []
    writes = emu.client.writes("follower")
    torque_on = [w for w in writes if w["addr"] == 64 and w["value"] == 1]
    assert torque_on and min(w["t"] for w in torque_on) > result["warmup_done_t"]  # warm-up first
    b = DynamixelBus(emu.ports["follower"], VX300S_FOLLOWER)
    assert len(_safe_writes(emu.client, b.tick_lo, b.tick_hi, b.step_ticks)) > 7 * 50
    assert set(emu.client.regs("follower", "TORQUE_ENABLE").values()) == {0}
