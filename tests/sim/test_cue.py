"""The implicit cue comes from the physics: replaying a demo's *leader* trajectory open loop
succeeds as the demo did (the follower's lag under contact is reproduced by the servos, not
written into the data), while commanding the follower's own trajectory does not reproduce the
contact (the follower then lags its recorded self again). And the cue report (`python -m sim.cue`)
that measures it: its analysis on known inputs (fast), bad arguments refused before any compile,
and one small run of the whole command with the motor-model servos (slow)."""

import json

import mujoco
import numpy as np
import pytest
import tyro

from actjax.cli import entry_point
from sim import cue, servo
from sim.servo import TWO_PI
from sim.tasks import TASKS, make

TICK = TWO_PI / 4096


@pytest.mark.slow
@pytest.mark.parametrize("name", ["foam_stop", "bottle_press"])
def test_leader_replay_succeeds_like_the_demo(demos, name):
    d = demos(name)
    traj, metrics, modes = d["rollout"].run(d["keys"], leader=d["traj"]["leader_qpos"], noise_seed=1)
    np.testing.assert_array_equal(modes, d["modes"])  # same worlds, same hidden modes
    k_demo, k_rep = int(d["metrics"]["success"].sum()), int(metrics["success"].sum())
    assert abs(k_rep - k_demo) <= 1, (k_demo, k_rep)
    # the follower moves as in the demo (a few encoder ticks at most) ...
    assert np.abs(traj["follower_qpos"] - d["traj"]["follower_qpos"]).max() < 5 * TICK
    # ... while the effort reading carries fresh sensor noise (it is a measurement, not a copy)
    assert np.abs(traj["follower_effort"] - d["traj"]["follower_effort"]).max() > 0


@pytest.mark.slow
def test_follower_replay_loses_the_foam_equilibrium(demos):
    """Commanding the recorded follower joints: the follower lags its recorded self again (gravity
    sag, foam reaction), so the demo's resting contact force is not reproduced."""
    d = demos("foam_stop")
    traj, metrics, _ = d["rollout"].run(d["keys"], leader=d["traj"]["follower_qpos"])
    f_demo = d["metrics"]["force"]
    f_rep = metrics["force"]
    assert np.abs(f_rep - f_demo).mean() > 0.5 * f_demo.mean(), (f_demo, f_rep)


# --------------------------------------------------------------------------- the cue report
def _synthetic(n=3, steps=120, delay=5, seed=0):
    """Leader: smooth random joint paths; follower: the leader `delay` ticks late."""
    rng = np.random.default_rng(seed)
    leader = np.cumsum(rng.normal(0, 0.01, (n, steps + delay, 7)), 1)
    leader = np.apply_along_axis(lambda x: np.convolve(x, np.ones(9) / 9, "same"), 1, leader)
    return leader[:, delay:], leader[:, :steps]


def test_lag_is_found_and_shifting_undoes_it():
    leader, follower = _synthetic(delay=5)
    np.testing.assert_array_equal(cue.lag_per_episode(leader, follower), 5)
    shifted = cue.shift_earlier(follower, 5)
    np.testing.assert_allclose(shifted[:, :-5], leader[:, :-5])
    np.testing.assert_array_equal(shifted[:, -1], follower[:, -1])  # held at the end


def test_effort_r2_separates_the_lag_from_the_velocity_term():
    leader, follower = _synthetic()
    kp = np.full(7, 50.0)
    lag = np.zeros_like(follower)
    lag[:, 1:] = kp * (leader[:, :-1] - follower[:, 1:])
    qvel = np.gradient(follower, axis=1) / 0.02
    modes = np.zeros(len(leader), int)

    def episodes(effort):
        return cue.Episodes(leader=leader, qpos=follower, qvel=qvel, effort=effort,
                            force=np.zeros(follower.shape[:2]), phase=np.zeros(follower.shape[:2]),
                            metrics={}, modes=modes)

    pure = cue.effort_r2(episodes(lag + 2.0), kp)  # a P law plus gravity: effort is the lag
    np.testing.assert_allclose(pure["lag"], 1.0, atol=1e-9)
    back_emf = cue.effort_r2(episodes(lag - 40.0 * qvel), kp)  # a motor: speed costs current
    assert max(back_emf["lag"]) < 0.9
    np.testing.assert_allclose(back_emf["lag_and_velocity"], 1.0, atol=1e-9)


def test_tool_stiffness_is_what_a_pushed_arm_shows():
    """C MuJoCo, no gravity, no friction: the P servo holds the start pose, a 20 N push down on
    the TCP moves it by F / K_z."""
    task = make("foam_stop")
    m, rb = task.mj_model, task.robot
    m.opt.gravity[:] = 0.0
    m.dof_frictionloss[:] = 0.0
    kp = np.asarray(servo.preset("sysid_p").kp)
    goal = np.asarray(task.start_command(None), np.float64)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(rb.full_qpos(m.qpos0, goal))
    body = m.site_bodyid[rb.tcp_site]
    mujoco.mj_forward(m, d)
    z0 = d.site_xpos[rb.tcp_site][2]
    for _ in range(1500):
        d.ctrl[rb.actuator_ids] = kp * (goal - d.qpos[rb.qpos_adr])
        d.qfrc_applied[:] = 0.0
        mujoco.mj_applyFT(m, d, np.array([0.0, 0.0, -20.0]), np.zeros(3), d.site_xpos[rb.tcp_site],
                          body, d.qfrc_applied)
        mujoco.mj_step(m, d)
    measured = 20.0 / (z0 - d.site_xpos[rb.tcp_site][2])
    k = cue.tool_stiffness(task, kp, goal)
    assert k["vertical"] == pytest.approx(measured, rel=0.05)
    assert k["softest"] <= min(k["vertical"], k["tool_axis"]) + 1e-6


@pytest.mark.parametrize("argv, message", [
    (["--task", "foam_stp"], "unknown task"),
    (["--servo", "xm_moter"], "Did you mean 'xm_motor'"),
    (["--episodes", "0"], "--episodes must be in"),
    (["--sweep", "position_p_gain"], "PARAM=v1,v2"),
    (["--sweep", "position_p_gain=800"], "at least two values"),
    (["--sweep", "nonsense=1,2"], "neither a field"),
    (["--sweep", "stiffness=a,b"], "must be numbers"),
])
def test_bad_arguments_are_one_line_before_any_compile(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        entry_point(cue.main, argv, compile_cache=False)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err


def test_a_sweep_value_reaches_every_joint_or_the_task():
    base = servo.preset("xm_motor")
    where, param, values = cue.parse_sweep("position_p_gain=400,1600", "board_wipe", base)
    assert (where, param, values) == ("servo", "position_p_gain", [400.0, 1600.0])
    assert cue._with_value(base, param, 400.0).position_p_gain == (400.0,) * 7
    assert cue.parse_sweep("stiffness=5000,20000", "board_wipe", base)[0] == "task"


def test_wiped_is_a_rate_beside_success_and_gets_its_own_verdict():
    """board_wipe's paper criterion: summarised per mode like success, judged separately."""
    task = make("board_wipe")
    n, steps = 4, 5
    z = np.zeros((n, steps, 7))

    def run(success, wiped, force):
        return cue.Episodes(leader=z, qpos=z, qvel=z, effort=z, force=np.full((n, steps), force),
                            phase=np.zeros((n, steps)), modes=np.zeros(n, int),
                            metrics={"success": np.array(success), "wiped": np.array(wiped)})

    demo = run([1, 1, 1, 1], [1, 1, 1, 1], 40.0)
    follower = run([0, 0, 0, 0], [1, 1, 1, 1], 19.0)
    contact = cue.contact_steps(demo)
    runs = {"demo": cue.summarize(task, demo, contact), "leader": cue.summarize(task, demo, contact),
            "follower": cue.summarize(task, follower, contact),
            "follower_shifted": cue.summarize(task, follower, contact)}
    assert runs["follower"]["all"]["wiped"]["rate"] == 1.0
    assert runs["follower"]["all"]["success"]["rate"] == 0.0
    result = {"runs": runs, "lag_ticks": 7, "stiffness_at_contact": {"vertical": 1758.0},
              "effort_r2": {"lag": [0.9] * 7}}
    assert cue.verdict(result).startswith("no")
    assert cue.verdict(result, "wiped").startswith("yes")


def test_exact_perception_gives_the_exact_pose_and_the_live_lean_where_there_is_one():
    assert cue.task_options("board_wipe", exact_perception=False) == {}  # the defaults: camera-like
    board, plug = cue.task_options("board_wipe", True), cue.task_options("plug_insert", True)
    assert "lean_observation" not in board and plug["lean_observation"] == "live"
    exact, default = TASKS["plug_insert"].config_class(**plug), TASKS["plug_insert"].default_config()
    assert exact.pose_noise_episode == exact.pose_noise_step == (0, 0) != default.pose_noise_episode


def test_the_exact_options_are_flags_and_both_presets_stay_by_name():
    args = tyro.cli(cue.Args, args=["--exact-operator", "--exact-perception", "--servo", "sysid_p"])
    assert args.exact_operator and args.exact_perception and args.servo == ("sysid_p",)
    default = tyro.cli(cue.Args, args=[])
    assert not default.exact_operator and not default.exact_perception
    assert default.servo[0] == servo.preset_name(TASKS["foam_stop"].default_config().servo) == "xm_motor"


@pytest.mark.slow
def test_cue_report_runs_with_the_motor_servos(tmp_path):
    """`python -m sim.cue` on two Foam Stop episodes with the motor-model preset: one compile,
    the report on disk, the leader replay reproducing its demonstrations' contact."""
    out = tmp_path / "cue"
    report = cue.main(["--task", "foam_stop", "--episodes", "2", "--servo", "xm_motor",
                       "--out", str(out)])
    assert (out / "cue_foam_stop.png").stat().st_size > 10_000
    assert json.loads((out / "cue.json").read_text()) == report
    res = report["tasks"]["foam_stop"]["xm_motor"]
    assert report["meta"]["mujoco"] and report["meta"]["jax"]
    assert res["servo"]["preset"] == "xm_motor"
    runs = res["runs"]
    demo, leader = runs["demo"]["all"], runs["leader"]["all"]
    assert demo["force_in_contact"] > 1.0  # the operator reached the foam
    assert leader["success"]["rate"] == demo["success"]["rate"]
    assert leader["force_in_contact"] == pytest.approx(demo["force_in_contact"], rel=0.1)
    assert res["lag_ticks"] >= 1
    # the stiffness is the motor law's at the demos' contact poses, well below the sysID law's
    task = make("foam_stop")
    poses = np.asarray(res["contact_poses"])
    k_motor = [cue.tool_stiffness(task, servo.preset("xm_motor").kp, q)["vertical"] for q in poses]
    k_sysid = [cue.tool_stiffness(task, servo.preset("sysid_p").kp, q)["vertical"] for q in poses]
    assert res["stiffness_at_contact"]["vertical"] == pytest.approx(np.mean(k_motor), rel=1e-6)
    assert np.mean(k_motor) < 0.5 * np.mean(k_sysid)
    assert 0.0 < res["effort_r2"]["lag"][1] <= 1.0 and res["verdict"]
