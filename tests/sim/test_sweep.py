"""sim.sweep: the study's --task-set / --config-set / --sweep settings by dotted name, and the
study points sim.experiment makes of them (no MJX compiled: fast)."""

import mujoco
import numpy as np
import pytest

from actjax.config import get_config
from sim import servo as servo_lib
from sim.experiment import Args, dataset_path, study_points
from sim.sweep import SettingError, Sweep, run_config, runtime_config, task_config
from sim.tasks import TASKS
from sim.tasks.board_wipe import BOARD_FACE, ERASER_SITE


def test_task_settings_by_dotted_name_preset_and_multiplier():
    base = TASKS["foam_stop"].default_config()
    cfg = task_config("foam_stop", [("servo.position_p_gain", "400")])  # the default motor model
    assert isinstance(cfg.servo, servo_lib.MotorServoConfig)
    assert cfg.servo.position_p_gain == (400.0,) * 7  # one value for every joint
    cfg = task_config("foam_stop", [("servo", "sysid_p"), ("servo.kp", "100")])  # the P law by name
    assert isinstance(cfg.servo, servo_lib.ServoConfig) and cfg.servo.kp == (100.0,) * 7
    # a bare servo field means servo.<field> (as sim.cue writes it); xK multiplies the value it replaces
    cfg = task_config("foam_stop", [("current_noise", "x3")])
    assert cfg.servo.current_noise == 3 * base.servo.current_noise
    assert task_config("foam_stop", [("servo.current_noise", "x0")]).servo.current_noise == 0.0
    assert task_config("foam_stop", [("servo.latency_ticks", "0")]).servo.latency_ticks == 0
    assert task_config("foam_stop", [("stiffness", "1500")]).stiffness == 1500.0
    assert task_config("foam_stop", []) == base


def test_settings_that_cannot_apply_are_refused_with_the_fix():
    with pytest.raises(SettingError, match=r"no field 'position_p_gain'.*--task-set servo=xm_motor"):
        task_config("foam_stop", [("servo", "sysid_p"), ("servo.position_p_gain", "400")])
    with pytest.raises(SettingError, match=r"no field 'kp'.*--task-set servo=sysid_p"):
        task_config("foam_stop", [("servo.kp", "100")])  # the motor model has position_p_gain
    with pytest.raises(SettingError, match="latency_ticks must be 0 or 1"):  # the config's own check
        task_config("foam_stop", [("servo.latency_ticks", "2")])
    with pytest.raises(SettingError, match="not a number"):
        task_config("foam_stop", [("stiffness", "soft")])
    with pytest.raises(SettingError, match="whole numbers"):
        task_config("foam_stop", [("servo.latency_ticks", "0.5")])
    with pytest.raises(SettingError, match="unknown servo preset"):
        task_config("foam_stop", [("servo", "xm_motr")])
    with pytest.raises(SettingError, match="has no field 'stiffness'"):  # bottle_press has k_soft/k_stiff
        task_config("bottle_press", [("stiffness", "1500")])
    with pytest.raises(SettingError, match="at least two values"):
        Sweep.parse("demos=50")
    with pytest.raises(SettingError, match="FIELD=VALUE"):
        Sweep.parse("demos")


def test_training_settings_by_dotted_name():
    cfg = run_config(get_config("foam_stop_act"), [("model.hidden_dim", "16"), ("model.n_heads", "2"),
                                                   ("train.lr", "1e-3")])
    assert (cfg.model.hidden_dim, cfg.model.n_heads, cfg.train.lr) == (16, 2, 1e-3)
    with pytest.raises(SettingError, match="n_heads"):  # ModelConfig's own check: 16 % 3
        run_config(get_config("foam_stop_act"), [("model.hidden_dim", "16"), ("model.n_heads", "3")])


def test_runtime_settings_by_field_name():
    """--runtime-set (sim.eval, sim.trace): chunk execution in place of the temporal ensemble; a
    number for n_action_steps, which holds None (the whole chunk) until set."""
    base = get_config("board_wipe_act_o")
    rt = runtime_config(base, ["temporal_ensemble=false", "n_action_steps=10"]).runtime
    assert (rt.temporal_ensemble, rt.n_action_steps, rt.action_steps(base.model.chunk)) == (False, 10, 10)
    rt = runtime_config(base, ["temporal_ensemble=false"]).runtime
    assert rt.action_steps(base.model.chunk) == base.model.chunk  # the whole chunk open loop
    assert runtime_config(base, ["ensemble_k=0.1"]).runtime.ensemble_k == 0.1
    assert runtime_config(base, []) == base
    with pytest.raises(SettingError, match=r"no field 'steps'; its fields: temporal_ensemble, "
                                           r"ensemble_k, n_action_steps"):
        runtime_config(base, ["steps=10"])
    with pytest.raises(SettingError, match="add temporal_ensemble=false"):  # else silently ignored
        runtime_config(base, ["n_action_steps=10"])
    with pytest.raises(SettingError, match="drop one of the two"):
        runtime_config(base, ["temporal_ensemble=false", "ensemble_k=0.1"])
    with pytest.raises(SettingError, match="nothing to multiply"):
        runtime_config(base, ["temporal_ensemble=false", "n_action_steps=x2"])
    with pytest.raises(SettingError, match="whole numbers"):
        runtime_config(base, ["temporal_ensemble=false", "n_action_steps=2.5"])


def test_each_swept_value_is_its_own_point_and_the_base_value_is_the_base_study(tmp_path):
    args = Args(tasks=("foam_stop", "bottle_press"), seeds=(0, 1), demos=50,
                sweep=("servo.current_noise=x0,x1,x3", "demos=20,50"), sweep_tasks=("foam_stop",))
    base, sweeps = study_points(args, tmp_path)
    assert base.folder == tmp_path and base.tasks == ["foam_stop", "bottle_press"]
    (noise, noise_points), (demos, demo_points) = sweeps
    assert noise.field == "servo.current_noise" and [v for v, _ in noise_points] == ["x0", "x1", "x3"]
    x0, x1, x3 = (p for _, p in noise_points)
    assert x1.folder == tmp_path  # x1 is the base study's physics: its runs are the base's
    assert x0.folder == tmp_path / "sweeps" / "servo.current_noise-x0"
    assert x0.configs["foam_stop"].servo.current_noise == 0.0 and x0.variants == ["act", "act_o", "act_o_tau"]
    assert x3.configs["foam_stop"].servo.current_noise == 3 * base.configs["foam_stop"].servo.current_noise
    assert not x0.force_x and base.force_x  # the Fₓ figure is the base study's
    d20, d50 = (p for _, p in demo_points)
    assert (d20.demos, d20.folder, d50.folder) == (20, tmp_path / "sweeps" / "demos-20", tmp_path)
    # datasets: default physics keep the plain name, every other task config its own folder
    plain = dataset_path(args, "foam_stop", 50, base.configs["foam_stop"])
    assert plain.name == "foam_stop-50eps-seed0"
    assert dataset_path(args, "foam_stop", 50, x0.configs["foam_stop"]) not in (
        plain, dataset_path(args, "foam_stop", 50, x3.configs["foam_stop"]))
    assert dataset_path(args, "foam_stop", 20, base.configs["foam_stop"]).name == "foam_stop-20eps-seed0"


def test_a_field_added_to_the_task_config_after_a_recording_keeps_its_dataset():
    """Datasets recorded before a config field existed (at a default that keeps the physics) are
    still this physics, under the same name: no re-recording after an upgrade."""
    import dataclasses
    import json

    from sim import record as sim_record

    base = TASKS["board_wipe"].default_config()
    soft = dataclasses.replace(base, stiffness=2500.0)
    old = json.loads(sim_record.task_config_json(soft))
    del old["observe_pose"]  # as a recording made before the field was added reads
    assert sim_record.config_matches(json.dumps(old), soft)
    assert not sim_record.config_matches(json.dumps(old), dataclasses.replace(soft, observe_pose=False))
    assert not sim_record.config_matches(json.dumps(old), base)  # another stiffness is other physics
    # the digest is of the change from the default only, and tells changes apart
    digest = sim_record.physics_digest(soft, base)
    assert digest == sim_record.physics_digest(task_config("board_wipe", [("stiffness", "2500")]), base)
    assert digest != sim_record.physics_digest(dataclasses.replace(base, stiffness=40000.0), base)


def test_a_sweep_value_a_sweep_task_cannot_take_is_refused_before_any_work(tmp_path):
    args = Args(tasks=("foam_stop",), task_set=("servo=sysid_p",),
                sweep=("servo.position_p_gain=400,800",))
    with pytest.raises(SettingError, match="servo=xm_motor"):
        study_points(args, tmp_path)
    args = Args(tasks=("foam_stop",), sweep=("servo.position_p_gain=400,800,1600",))
    base, [(_, series)] = study_points(args, tmp_path)
    assert [p.folder.name for _, p in series] == ["servo.position_p_gain-400", tmp_path.name,
                                                  "servo.position_p_gain-1600"]
    with pytest.raises(SettingError, match="whole numbers of demonstrations"):
        study_points(Args(tasks=("foam_stop",), sweep=("demos=20,many",)), tmp_path)
    with pytest.raises(SettingError, match="--config-set"):
        study_points(Args(tasks=("foam_stop",), config_set=("model.hidden=3",)), tmp_path)


def test_a_board_wipe_face_friction_sweep_reaches_the_eraser_contact(tmp_path):
    """`--sweep face_friction=...` makes one study point per value whose board_wipe model, and the
    eraser-face contact MuJoCo makes of it, carry that coefficient: the face's geom priority makes
    it the pair's, also below the eraser geom's own friction (equal priorities would take the max)."""
    args = Args(tasks=("board_wipe",), sweep=("face_friction=0.1,0.2,x3",))
    base, [(sweep, series)] = study_points(args, tmp_path)
    assert [p.folder.name for _, p in series] == ["face_friction-0.1", tmp_path.name, "face_friction-x3"]
    default = base.configs["board_wipe"].face_friction
    for (_, point), mu in zip(series, (0.1, default, 3 * default), strict=True):
        config = point.configs["board_wipe"]
        assert config.face_friction == pytest.approx(mu)
        m = TASKS["board_wipe"](config).mj_model
        face, eraser = m.geom(BOARD_FACE).id, m.geom("eraser").id
        assert m.geom_friction[face, 0] == pytest.approx(mu)
        assert m.geom_friction[eraser, 0] > 0.3  # so a max rule would not give 0.1
        # the board moved under the eraser face, 1 mm into it: the contact's coefficient is mu
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        m.body_pos[m.body("board_base").id] = d.site_xpos[m.site(ERASER_SITE).id] + [0, 0, 0.001]
        mujoco.mj_forward(m, d)
        pairs = [c for c in d.contact[:d.ncon] if {int(c.geom1), int(c.geom2)} == {face, eraser}]
        assert pairs and all(c.friction[0] == pytest.approx(mu) for c in pairs)
    with pytest.raises(SettingError, match="face_friction >= 0"):
        task_config("board_wipe", [("face_friction", "-0.1")])


def test_impratio_is_a_setting_of_every_task(tmp_path):
    """`--task-set impratio=10` (TaskConfig.impratio, MuJoCo's <option impratio>) reaches the
    model of a task that keeps MuJoCo's default, both the host model and the MJX one the episodes
    run on; a ratio that is not positive is refused by name."""
    assert task_config("board_wipe", []).impratio == 1.0
    task = TASKS["board_wipe"](task_config("board_wipe", [("impratio", "10")]))
    assert task.mj_model.opt.impratio == task.mjx_model.opt.impratio == 10.0
    with pytest.raises(SettingError, match="impratio must be > 0"):
        task_config("board_wipe", [("impratio", "0")])


def test_the_arms_joint_frictionloss_can_be_scaled_and_only_the_arms():
    """`--task-set arm_frictionloss_scale=0` takes the MJCF frictionloss off the follower's joints
    (the counterfactual of the board-wipe crawl diagnosis) in the model the episodes run on, and
    leaves the scene's own jointed objects (plug_insert's plug) as they are."""
    base_task = TASKS["plug_insert"](task_config("plug_insert", []))
    task = TASKS["plug_insert"](task_config("plug_insert", [("arm_frictionloss_scale", "0")]))
    arm = task.robot.dof_adr
    assert base_task.mj_model.dof_frictionloss[arm].max() > 1.0  # the shoulder's 2 N*m
    assert (task.mj_model.dof_frictionloss[arm] == 0).all()
    assert (np.asarray(task.mjx_model.dof_frictionloss)[arm] == 0).all()
    others = np.setdiff1d(np.arange(task.mj_model.nv), arm)
    np.testing.assert_array_equal(task.mj_model.dof_frictionloss[others],
                                  base_task.mj_model.dof_frictionloss[others])
    assert task.mj_model.dof_frictionloss[others].max() > 0  # the plug's hinges keep theirs
