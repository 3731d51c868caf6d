"""A real (debug-config, random-weight) actjax Policy in the loop, and hw.deploy end to end on
the emulated follower: warm-up before torque-on, slow approach, safe writes, torque off; start-up
errors as one line."""

import dataclasses
import os
import signal
import threading
import time

import numpy as np
import pytest

from actjax import checkpoint
from actjax.config import get_config
from actjax.normalize import NormStats
from actjax.policy import Policy
from hw import outcome
from hw.arms import VX300S_FOLLOWER
from hw.deploy import ArmMismatch, DeployArgs, check_fits_arm, deploy
from hw.emulator.process import EmulatorClient
from hw.loop import ControllerPolicy, ControlLoop, ThreadedChunkPolicy
from hw.sources import SourceMismatch, check_sources

MID_POSE = np.array([0.0, -0.5, 0.6, 0.0, 0.4, 0.0, 1.0])


def _stats(model):
    n = model.joint_dim
    dims = {"qpos": n, "action": n, "effort": model.effort_dim}
    stats = {k: (np.zeros(d), np.full(d, 0.3)) for k, d in dims.items() if d}
    stats["qpos"] = (MID_POSE[:n], np.full(n, 0.3))
    stats["action"] = (MID_POSE[:n], np.full(n, 0.3))
    return NormStats(stats)


def _save_run(run, policy):
    mgr = checkpoint.make_manager(run)
    params = policy.params  # a pure dict of arrays
    checkpoint.save(mgr, 1, params=params, train_state={"step": np.array(1)},
                    assets=checkpoint.make_assets(policy.config, policy.norm_stats))
    mgr.close()
    return run


@pytest.fixture(scope="session")
def debug_policy():
    cfg = get_config("debug")
    return Policy.random_init(cfg, _stats(cfg.model))


@pytest.fixture(scope="session")
def debug_run(tmp_path_factory, debug_policy):
    return _save_run(tmp_path_factory.mktemp("runs") / "debug-test", debug_policy)


@pytest.fixture(scope="session")
def six_joint_run(tmp_path_factory):
    """A checkpoint of a 6-joint arm (no gripper): it must be refused before the arm moves."""
    cfg = get_config("debug")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, joint_dim=6, action_dim=6, effort_dim=6))
    return _save_run(tmp_path_factory.mktemp("runs") / "six-joints", Policy.random_init(cfg, _stats(cfg.model)))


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


def test_frozen_policy_steps_the_controller_like_the_unfrozen_one(debug_policy):
    """ControllerPolicy of a frozen Policy (weights compiled in: deploy's default) gives the
    actions the unfrozen one gives, tick after tick (temporal ensembling's carry included)."""
    frozen = Policy(debug_policy.config, debug_policy.params, debug_policy.norm_stats, freeze=True)
    runners = [ControllerPolicy(p) for p in (frozen, debug_policy)]
    for seed in range(3):
        obs = {k: v[0] for k, v in debug_policy.config.model.fake_obs(1, seed).items()}
        a, b = (r(obs) for r in runners)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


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
    assert result["reason"] == "completed" and result["exit_code"] == outcome.OK, result
    assert result["outcome"] == "completed: duration reached; parked, torque off on all servos; exit 0"
    assert result["start_reached"] and result["parked"] and result["torque_off_failed"] == []
    writes = emu.client.writes("follower")
    torque_on = [w for w in writes if w["addr"] == 64 and w["value"] == 1]
    assert torque_on and min(w["t"] for w in torque_on) > result["warmup_done_t"]  # warm-up first
    b = DynamixelBus(emu.ports["follower"], VX300S_FOLLOWER)
    assert len(_safe_writes(emu.client, b.tick_lo, b.tick_hi, b.step_ticks)) > 7 * 50
    assert set(emu.client.regs("follower", "TORQUE_ENABLE").values()) == {0}


def test_deploy_start_up_errors_are_one_line_and_move_nothing(emu, debug_run, six_joint_run, tmp_path,
                                                               start_up_error):
    port = emu.ports["follower"]

    def error(*argv):
        return start_up_error("hw.deploy", *argv)

    assert "no checkpoints/ folder" in error("--checkpoint", str(tmp_path / "nope"), "--port", port)
    line = error("--checkpoint", str(six_joint_run), "--port", port)
    assert "joint positions 6, action width 6, efforts 6 do not match arm vx300s_follower's 7 joints" in line
    assert "serial port /dev/ttyDXL_nope does not exist" in error("--checkpoint", str(debug_run), "--port",
                                                                  "/dev/ttyDXL_nope")
    attr = tmp_path / "sys" / "bus" / "usb-serial" / "devices" / os.path.basename(port) / "latency_timer"
    attr.parent.mkdir(parents=True)
    attr.write_text("16\n")
    assert "USB latency timer" in error("--checkpoint", str(debug_run), "--port", port,
                                        "--sysfs-root", str(tmp_path / "sys"))
    emu.client.fault("follower", 5, "silent")
    assert "no answer from servos 5 (elbow_shadow)" in error("--checkpoint", str(debug_run), "--port", port)
    assert not [w for w in emu.client.writes("follower") if w["addr"] == 64 and w["value"]]  # torque never on
    with pytest.raises(ArmMismatch, match="action width 14"):  # a bimanual policy is not cut to 7 joints
        check_fits_arm(dataclasses.replace(get_config("aloha_solo_act").model, action_dim=14), VX300S_FOLLOWER)


@pytest.mark.slow
def test_deploy_ctrl_c_while_moving_to_the_start_pose_parks(emu, debug_run):
    """Ctrl-C during the approach: the arm parks instead of dropping, torque off is confirmed,
    the policy never runs, and the run says so with exit 130."""
    def press_ctrl_c_once_moving():
        client = EmulatorClient(emu.control_path)  # the fixture's client belongs to the test thread
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and set(client.regs("follower", "TORQUE_ENABLE").values()) != {1}:
            time.sleep(0.02)
        time.sleep(0.5)  # under way: 0.2 rad/s from the sleep pose to MID_POSE takes ~7 s
        client.close()
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=press_ctrl_c_once_moving, daemon=True).start()
    result = deploy(DeployArgs(checkpoint=debug_run, port=emu.ports["follower"], seconds=2.0,
                               approach_speed=0.2, watchdog_20ms=25, max_read_failures=50))
    assert result["reason"] == "interrupted" and result["exit_code"] == outcome.INTERRUPTED, result
    assert result["start_reached"] is False and result["policy_t"] is None
    assert result["parked"] and result["torque_off_failed"] == []
    assert result["outcome"] == "interrupted: Ctrl-C; parked, torque off on all servos; exit 130"
    assert set(emu.client.regs("follower", "TORQUE_ENABLE").values()) == {0}
