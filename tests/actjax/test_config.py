import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import tyro

from actjax.config import (
    CONFIGS,
    Config,
    ModelConfig,
    RuntimeConfig,
    TrainConfig,
    Variant,
    aloha_solo,
    get_config,
    register,
    state_only,
)


def test_variants_resolve_target_and_inputs():
    assert [(v.value, v.target, v.uses_effort) for v in Variant] == [
        ("act", "leader", False),
        ("act_o", "follower", False),
        ("act_tau", "leader", True),
        ("act_o_tau", "follower", True),
    ]
    with pytest.raises(ValueError, match="act_o_tau"):
        Variant.parse("act_o_taw")


@pytest.mark.parametrize("variant", [v.value for v in Variant])
def test_aloha_solo_configs_have_paper_setup(variant):
    cfg = get_config(f"aloha_solo_{variant}")
    m, t = cfg.model, cfg.train
    assert cfg.variant == Variant(variant)
    assert m.camera_names == ("cam_high", "cam_low", "cam_left_wrist")
    assert m.image_size == (480, 640)
    assert (m.joint_dim, m.action_dim) == (7, 7)
    assert m.effort_dim == (7 if cfg.variant.uses_effort else 0)
    assert m.state_dim == (14 if cfg.variant.uses_effort else 7)
    assert (m.hidden_dim, m.ff_dim, m.chunk) == (512, 3200, 100)
    assert (t.batch_size, t.lr, t.kl_weight) == (16, 2e-5, 10.0)
    assert m.encoder_seq_len == 2 + 3 * 15 * 20  # 15x20 layer4 map per 480x640 camera


def test_debug_config_is_tiny_and_state_only():
    cfg = get_config("debug")
    assert cfg.variant == Variant.ACT_O_TAU
    assert cfg.model.camera_names == ()
    assert cfg.model.hidden_dim <= 64 and cfg.model.chunk <= 20
    assert cfg.train.steps <= 1000


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_json_round_trip_is_exact(name):
    cfg = CONFIGS[name]
    text = cfg.to_json()
    json.loads(text)  # plain JSON
    back = Config.from_json(text)
    assert back == cfg
    assert back.to_json() == text
    assert isinstance(back.model.camera_names, tuple) and isinstance(back.variant, Variant)


def test_json_round_trip_of_non_default_values():
    cfg = dataclasses.replace(
        get_config("aloha_solo_act_tau"),
        model=dataclasses.replace(
            get_config("aloha_solo_act_tau").model,
            backbone_weights="weights/resnet18.npz", compute_dtype="bfloat16", decoder_output="first",
            env_state_dim=3, image_size=(240, 320),
        ),
        train=TrainConfig(grad_clip=None, loss="l2", lr=1e-4),
        runtime=RuntimeConfig(temporal_ensemble=False, n_action_steps=25),
    )
    assert Config.from_json(cfg.to_json()) == cfg


def test_from_json_rejects_unknown_fields_and_bad_values():
    data = json.loads(get_config("debug").to_json())
    data["model"]["hiden_dim"] = 3
    with pytest.raises(ValueError, match="hiden_dim"):
        Config.from_json(json.dumps(data))
    data = json.loads(get_config("debug").to_json())
    data["model"]["decoder_output"] = "middle"
    with pytest.raises(ValueError, match="decoder_output"):
        Config.from_json(json.dumps(data))


def test_configs_saved_before_model_attention_still_load():
    """Checkpoints of 2026-12-24 saved `model.fused_attention: bool`; it became model.attention."""
    data = json.loads(get_config("debug").to_json())
    del data["model"]["attention"]
    for fused, kernel in ((True, "cudnn"), (False, "xla")):
        data["model"]["fused_attention"] = fused
        assert Config.from_json(json.dumps(data)).model.attention == kernel
    data["model"]["attention"] = "flash"
    with pytest.raises(ValueError, match="attention"):
        Config.from_json(json.dumps({**data, "model": {**data["model"], "attention": "fused"}}))


def test_unknown_config_suggests_close_match():
    with pytest.raises(KeyError, match="aloha_solo_act_o_tau"):
        get_config("aloha_solo_act_o_tua")
    with pytest.raises(KeyError, match="known configs"):
        get_config("zzzzzz")


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(chunk=0), "chunk"),
        (dict(hidden_dim=30, n_heads=4), "divisible"),
        (dict(hidden_dim=18, n_heads=2), "multiple of 4"),
        (dict(decoder_output="middle"), "decoder_output"),
        (dict(backbone_norm="batch_norm"), "backbone_norm"),
        (dict(compute_dtype="float16"), "compute_dtype"),
        (dict(camera_names=("a", "a")), "duplicates"),
        (dict(dropout=1.0), "dropout"),
        (dict(n_encoder_layers=0), "n_encoder_layers"),
        (dict(image_size=(0, 10)), "image_size"),
    ],
)
def test_model_config_validation(changes, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig(**changes)


def test_effort_and_variant_must_agree():
    tau = get_config("aloha_solo_act_tau")
    with pytest.raises(ValueError, match="effort_dim=7"):
        dataclasses.replace(tau, model=dataclasses.replace(tau.model, effort_dim=0))
    plain = get_config("aloha_solo_act")
    with pytest.raises(ValueError, match="does not read effort"):
        dataclasses.replace(plain, model=dataclasses.replace(plain.model, effort_dim=7))
    with pytest.raises(ValueError, match="action_dim"):
        dataclasses.replace(
            get_config("aloha_solo_act_o"), model=dataclasses.replace(plain.model, action_dim=6)
        )


def test_runtime_and_train_validation():
    cfg = get_config("debug")
    with pytest.raises(ValueError, match="n_action_steps"):
        dataclasses.replace(cfg, runtime=RuntimeConfig(temporal_ensemble=False, n_action_steps=11))
    with pytest.raises(ValueError, match="n_action_steps"):
        RuntimeConfig(n_action_steps=0)
    with pytest.raises(ValueError, match="loss"):
        TrainConfig(loss="huber")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    assert RuntimeConfig().action_steps(100) == 100
    assert RuntimeConfig(n_action_steps=10).action_steps(100) == 10


def test_unknown_camera_lookup_names_the_cameras():
    m = get_config("aloha_solo_act").model
    assert m.camera_index("cam_low") == 1
    with pytest.raises(KeyError, match="cam_high"):
        m.camera_index("cam_hihg")


def test_check_obs_errors_are_clear():
    m = get_config("aloha_solo_act_tau").model
    obs = m.fake_obs(1)
    m.check_obs(obs)
    with pytest.raises(KeyError, match="effort"):
        m.check_obs({k: v for k, v in obs.items() if k != "effort"})
    with pytest.raises(KeyError, match="cam_low"):
        m.check_obs({**obs, "images": {k: v for k, v in obs["images"].items() if k != "cam_low"}})
    with pytest.raises(ValueError, match="480"):
        m.check_obs({**obs, "images": {**obs["images"], "cam_low": obs["images"]["cam_low"][:, :240]}})
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        m.check_obs({**obs, "qpos": obs["qpos"][:, :6]})


def test_fake_obs_matches_spec():
    m = get_config("aloha_solo_act_o_tau").model
    spec, obs = m.obs_spec(2), m.fake_obs(2)
    assert set(obs) == set(spec) == {"qpos", "effort", "images"}
    assert obs["images"]["cam_high"].shape == (2, 480, 640, 3)
    assert obs["images"]["cam_high"].dtype == spec["images"]["cam_high"].dtype
    action, is_pad = m.fake_action(2)
    assert action.shape == (2, 100, 7) and is_pad.shape == (2, 100) and is_pad.any() and not is_pad.all()


def test_tyro_cli_overrides_a_registry_config():
    cfg = tyro.cli(
        Config,
        default=get_config("debug"),
        args=["--variant", "act_o", "--model.effort-dim", "0", "--model.camera-names", "top",
              "--train.steps", "7", "--runtime.n-action-steps", "5"],
    )
    assert cfg.variant == Variant.ACT_O
    assert cfg.model.camera_names == ("top",)
    assert (cfg.train.steps, cfg.runtime.n_action_steps) == (7, 5)
    assert Config.from_json(cfg.to_json()) == cfg


def test_helpers_build_registrable_configs():
    cfg = state_only("board_wipe", "act_o_tau", env_state_dim=3, model=dict(chunk=50))
    assert cfg.name == "board_wipe_act_o_tau"
    assert (cfg.model.camera_names, cfg.model.effort_dim, cfg.model.env_state_dim) == ((), 7, 3)
    assert cfg.model.encoder_seq_len == 3
    assert state_only("board_wipe", "act").model.effort_dim == 0
    assert aloha_solo("act_o", chunk=50).model.chunk == 50
    with pytest.raises(ValueError, match="already registered"):
        register(get_config("debug"))


@pytest.mark.parametrize("command", [["-m", "actjax.train", "--config", "foam_stop_act_o_ta"],
                                     ["bench/chunk_latency.py", "--config", "foam_stop_act_o_ta"]])
def test_config_typo_is_one_line_on_the_command_line(command):
    """Command lines that take --config: `error: ...`, exit 2, no traceback."""
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": str(repo) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    res = subprocess.run([sys.executable, *command], capture_output=True, text=True, env=env,
                         cwd=repo, timeout=300)
    assert res.returncode == 2, res.stderr[-2000:]
    with pytest.raises(KeyError) as typo:  # the message get_config gives, whatever is registered
        get_config("foam_stop_act_o_ta")
    assert "Did you mean 'foam_stop_act_o_tau'" in str(typo.value)
    assert res.stderr.splitlines() == [f"error: {typo.value}"], res.stderr[-2000:]
