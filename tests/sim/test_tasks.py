"""Every registered task, from its one registration: name, default config, scripted operator, the
`<task>_<variant>` configs actjax builds without importing sim, and the observation they read
(as mujoco_playground's manipulation_test.py runs every registered environment)."""

import jax
import pytest

import sim  # noqa: F401  (XLA flag before jax initialises)
from actjax import configs_sim
from actjax.config import Variant, get_config
from sim.runs import check_compatible, infer_task
from sim.tasks import TASKS, make, register
from sim.tasks.foam_stop import FoamStop
from sim.tasks.teleop import ScriptedTeleop


@pytest.mark.parametrize("name", sorted(TASKS))
def test_registered_task(name):
    cls = TASKS[name]
    assert cls.name == name
    task = make(name)
    assert type(task.config) is cls.config_class
    teleop = task.make_teleop()
    assert type(teleop) is cls.teleop_class and isinstance(teleop, ScriptedTeleop)
    assert teleop.task is task
    for i, mode in enumerate(task.mode_names):  # dataset labels round trip (index or name stored)
        assert task.mode_name_of(task.episode_labels(i)) == mode
        assert task.mode_name_of({task.mode_key: mode}) == mode
    # the observation a reset produces (traced, not compiled: cheap)
    obs = jax.eval_shape(task.reset, jax.random.key(0)).obs
    assert obs["env_state"].shape == (cls.env_state_dim,)
    for variant in Variant:
        config = get_config(f"{name}_{variant.value}")
        # actjax.configs_sim's copy of the width (actjax never imports sim)
        assert config.model.env_state_dim == cls.env_state_dim
        assert configs_sim.SIM_TASK_ENV_STATE_DIM[name] == cls.env_state_dim
        check_compatible(config, cls)  # no error
        assert infer_task(config, None) == name
        assert config.model.camera_names == () and config.variant is variant
        cam = get_config(f"{name}_{variant.value}_cam")  # its one-camera twin
        check_compatible(cam, cls)  # the scene has the camera
        assert infer_task(cam, None) == name and cam.model.camera_names == ("cam_high",)
        # it trains its trunk from scratch: GroupNorm, not frozen BatchNorm at identity statistics
        assert cam.model.backbone_norm == "group_norm"
        # the task produces every input the config reads, at its width
        for key, dim in config.model.obs_dims().items():
            assert obs[key].shape == (dim,), (key, obs[key].shape)


def test_actjax_has_configs_for_exactly_the_registered_tasks():
    assert set(configs_sim.SIM_TASK_ENV_STATE_DIM) == set(TASKS)


def test_register_refuses_a_second_name_or_a_task_without_operator():
    with pytest.raises(ValueError, match="already registered"):
        register(FoamStop)

    class Unscripted(FoamStop):
        name = "unscripted_foam"
        teleop_class = None

    with pytest.raises(TypeError, match="teleop_class"):
        register(Unscripted)
    assert "unscripted_foam" not in TASKS
