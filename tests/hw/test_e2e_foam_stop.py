"""End to end: hw.deploy runs a policy trained in simulation on the emulated, MuJoCo-backed arm
(foam_stop scene) through the real dynamixel-sdk, the emulator's object pose standing in for a
perception module, and the task's own success metric judging the result.

Needs a trained foam_stop run named by $ACTJAX_E2E_RUN (optionally $ACTJAX_E2E_STEP). It does not
pick up runs/ by itself: a policy that succeeds in 78 % of simulated episodes (the quick start's) fails
some single episodes, and the README's test command must not depend on what a user trained. Success is the task's own: at the end of the
policy's 6 s episode the TCP rests on the foam with the force in band and never pushed through.
"""

import os
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("sim.tasks")


def _find_run() -> Path | None:
    run = os.environ.get("ACTJAX_E2E_RUN")
    return Path(run) if run else None


RUN = _find_run()


@pytest.mark.slow
@pytest.mark.skipif(RUN is None, reason="set ACTJAX_E2E_RUN to a trained foam_stop run folder")
def test_deploy_completes_foam_stop_on_emulated_mujoco_arm():
    import numpy as np

    from hw.deploy import DeployArgs, deploy
    from hw.emulator import EmulatorProcess
    from hw.emulator.process import mujoco_follower_bus
    from sim import tasks as sim_tasks

    task = sim_tasks.make("foam_stop")
    start = np.asarray(task.start_command(None), dtype=float)
    # real-time scheduling where allowed: the servos of a real arm do not share the host's CPU
    with EmulatorProcess([mujoco_follower_bus("foam_stop", seed=1)], latency_ms=1.0, rt_priority=50) as emu:
        seen, stop = [], threading.Event()  # (perf_counter, task metrics) sampled every 50 ms

        def watch():  # the experimenter: task metrics while the policy runs
            from hw.emulator.process import EmulatorClient

            c = EmulatorClient(emu.control_path)
            while not stop.is_set():
                seen.append((time.perf_counter(), c.call("backend", bus="follower")["metrics"]))
                time.sleep(0.05)
            c.close()

        th = threading.Thread(target=watch, daemon=True)
        th.start()
        step = int(os.environ["ACTJAX_E2E_STEP"]) if os.environ.get("ACTJAX_E2E_STEP") else None
        result = deploy(DeployArgs(checkpoint=RUN, step=step, port=emu.ports["follower"], arm="vx300s_sim",
                                   seconds=task.config.episode_seconds, start_pose=tuple(start),
                                   env_state=f"emulator:{emu.control_path}", approach_speed=0.5,
                                   watchdog_20ms=25, rt_priority=50,
                                   max_read_failures=50))
        stop.set()
        th.join()
    assert result["reason"] == "completed", result
    assert result["torque_off_failed"] == []
    t0, t1 = result["policy_t"]  # perf_counter is CLOCK_MONOTONIC: comparable across processes
    window = [m for t, m in seen if t0 <= t <= t1 + 0.03]
    assert len(window) > 50, "the watcher did not sample the policy's run"
    assert window[-1]["success"], f"foam_stop not completed at the episode's end: {window[-1]}"
    assert not any(m["pushed_through"] for m in window)
