"""Settings of the state-only configs of the simulated contact tasks: `<task>_<variant>`.

E.g. `foam_stop_act_o_tau`, `bottle_press_act`, `plug_insert_act_tau`, `board_wipe_act_o`. They read
follower qpos (+ effort for the *_tau variants) and the task's environment-state vector (what a
camera would give: the object's planar pose, the plug's tilt), no images. The model is sized to
train in minutes on a 2-core CPU; the paper's ACT (hidden 512, 4+7 layers) is `aloha_solo_*`.
`actjax.config` builds and registers them from the settings here (plain data: this module imports
nothing of actjax, so the registry has no import cycle).

`actjax` never imports `sim`, so each task's env-state width is copied here; one test over every
registered sim task (tests/sim/test_tasks.py) checks the copy against the task. Datasets:
`data/examples/<task>` ships with the repo for the tasks in `EXAMPLE_TASKS` (made by `sim.record`,
see data/examples/README.md); the others default to `data/sim/<task>`
(`python -m sim.record --task <task> --out data/sim/<task>`).

The camera configs `<task>_<variant>_cam` (e.g. `bottle_press_act_tau_cam`) are the same with one
camera, `SIM_CAM`: the ResNet18 trunk at a small image size (a 64x96 frame gives 2x3 image
tokens), random init with GroupNorm, since they train from scratch (docs/results/cam-2026-12-24:
frozen BatchNorm at identity statistics leaves the random trunk unnormalised, its gradient spiked
in 2 of 3 batch-32 runs and it learned no better than a blind policy). ImageNet weights need their
BatchNorm statistics: `--model.backbone-weights PATH --model.backbone-norm frozen_bn` (converted
by actjax.convert, which says so if the norm is missing). They keep env_state (the pose a
camera would give; in Foam Stop the block is invisible by design, sim/assets/scene_foam_stop.xml).
Their datasets: `python -m sim.record --task <task> --cameras cam_high --image-size 64x96
--out data/sim/<task>_cam`. `bottle_press_hidden_pose` (sim.tasks.bottle_press) is bottle_press
with env_state reading zeros: its `_cam` configs must find the bottle in the image, its state-only
ones cannot find it at all (the control); docs/results/cam-2026-12-23 and cam-2026-12-24 compare them.
"""

from __future__ import annotations

# Task -> width of its env_state observation (sim.tasks.<task>.env_state_dim).
SIM_TASK_ENV_STATE_DIM = {
    "foam_stop": 3,  # foam block x, y, yaw
    "bottle_press": 3,  # bottle x, y, yaw
    "board_wipe": 3,  # board x, y, yaw
    "plug_insert": 4,  # socket x, y, yaw, plug tilt
    "bottle_press_hidden_pose": 3,  # bottle_press's, read as zeros: only a camera sees the bottle
}

# Tasks whose small recorded dataset ships in data/examples/<task>.
EXAMPLE_TASKS = ("foam_stop",)

# 50 Hz control: a 50-step chunk covers one second.
SIM_MODEL = dict(
    hidden_dim=64,
    ff_dim=256,
    n_heads=4,
    n_encoder_layers=2,
    n_decoder_layers=2,
    n_vae_encoder_layers=2,
    latent_dim=16,
    chunk=50,
    dropout=0.1,
)

# Small model, small data: a higher learning rate than the paper's 2e-5 (which is for the
# full-size model over 100k steps) so a CPU run of a few thousand steps converges.
SIM_TRAIN = dict(
    batch_size=32,
    steps=3000,
    lr=5e-4,
    lr_backbone=5e-4,
    weight_decay=1e-4,
    grad_clip=10.0,
    kl_weight=10.0,
    log_every=100,
    val_every=500,
    ckpt_every=500,
    keep_checkpoints=2,
)

SIM_RUNTIME = dict(temporal_ensemble=True, ensemble_k=0.01)

# The `<task>_<variant>_cam` configs: SIM_MODEL plus these (camera names as in sim/assets/stage.xml).
SIM_CAM = dict(camera_names=("cam_high",), image_size=(64, 96), backbone_norm="group_norm")


def data_path(task: str) -> str:
    return f"data/examples/{task}" if task in EXAMPLE_TASKS else f"data/sim/{task}"


def cam_data_path(task: str) -> str:
    return f"data/sim/{task}_cam"
