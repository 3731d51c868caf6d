"""Parity of actjax.convert against LeRobot / torchvision outputs (fixtures made once with torch).

The fixtures (tests/fixtures/, made by make_lerobot_fixture.py in the LeRobot 0.6.1 venv) hold
only seeds, (name, shape) lists, inputs and reference outputs; the weights are regenerated here
with the same numpy generator, written to safetensors in tmp, converted and run. No torch needed.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import save_file

from actjax import convert

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
TOL = 1e-4  # max abs error, fp32


def _seeded_weights_module():
    spec = importlib.util.spec_from_file_location("seeded_weights", FIXTURES / "seeded_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def regenerate_state_dict(fixture: np.lib.npyio.NpzFile) -> dict[str, np.ndarray]:
    """The PyTorch state_dict the fixture script loaded into the reference model."""
    sw = _seeded_weights_module()
    spec = json.loads(str(fixture["spec"]))
    floats = [(n, tuple(s)) for n, s, d in spec if d == "float32"]
    sd = sw.seeded_state_dict(int(fixture["seed"]), floats)
    for n, s, d in spec:  # integer buffers (num_batches_tracked) as torch saves them
        if d != "float32":
            sd[n] = np.zeros(s, np.dtype(d))
    return {n: sd[n] for n, _, _ in spec}


# ----------------------------------------------------------------------------------------------
# torchvision ResNet18 trunk alone


@pytest.fixture(scope="module")
def trunk_fixture():
    return np.load(FIXTURES / "torchvision_resnet18.npz")


@pytest.fixture(scope="module")
def trunk_weights_file(trunk_fixture, tmp_path_factory):
    path = tmp_path_factory.mktemp("tv") / "resnet18.safetensors"
    save_file(regenerate_state_dict(trunk_fixture), str(path))
    return path


def _imagenet(img: np.ndarray) -> jnp.ndarray:
    x = img.astype(np.float32) / 255.0
    return jnp.asarray((x - convert.IMAGENET_MEAN) / convert.IMAGENET_STD)


def test_torchvision_resnet18_trunk_parity(trunk_fixture, trunk_weights_file):
    from actjax.model.resnet import ResNet18

    graphdef, state = nnx.split(ResNet18(rngs=nnx.Rngs(0)))
    params = convert.load_backbone_weights({"backbone": nnx.to_pure_dict(state)}, trunk_weights_file)
    nnx.replace_by_pure_dict(state, params["backbone"])

    @jax.jit
    def run(state, x):
        return nnx.merge(graphdef, state)(x)

    for tag in ("a", "b"):  # 64x96 and 45x61: both sensitive to PyTorch's symmetric padding
        want = trunk_fixture[f"layer4_{tag}"]
        got = np.asarray(run(state, _imagenet(trunk_fixture[f"image_{tag}"])))
        assert got.shape == want.shape
        err = np.abs(got - want).max()
        assert err <= TOL, f"image {tag}: max abs error {err:.2e} vs torchvision layer4"
        assert np.abs(want).max() > 0.1  # the reference is not a degenerate all-zero map


def test_backbone_weights_reject_other_resnets(trunk_fixture, tmp_path):
    sd = regenerate_state_dict(trunk_fixture)
    sd["layer3.2.conv1.weight"] = np.zeros((256, 256, 3, 3), np.float32)  # a resnet34 block
    path = tmp_path / "resnet34ish.safetensors"
    save_file(sd, str(path))
    from actjax.model.resnet import ResNet18

    _, state = nnx.split(ResNet18(rngs=nnx.Rngs(0)))
    with pytest.raises(convert.ConversionError, match="only torchvision resnet18"):
        convert.load_backbone_weights({"backbone": nnx.to_pure_dict(state)}, path)


def test_backbone_weights_reject_wrong_shape_and_group_norm(trunk_fixture, tmp_path):
    from actjax.model.resnet import ResNet18

    sd = regenerate_state_dict(trunk_fixture)
    sd["layer1.0.conv1.weight"] = sd["layer1.0.conv1.weight"][:32]
    path = tmp_path / "bad.safetensors"
    save_file(sd, str(path))
    _, state = nnx.split(ResNet18(rngs=nnx.Rngs(0)))
    with pytest.raises(convert.ConversionError, match=r"layer1\.0\.conv1\.kernel: shape"):
        convert.load_backbone_weights({"backbone": nnx.to_pure_dict(state)}, path)

    _, gn_state = nnx.split(ResNet18(norm="group_norm", rngs=nnx.Rngs(0)))
    with pytest.raises(convert.ConversionError, match="GroupNorm"):
        convert.load_backbone_weights({"backbone": nnx.to_pure_dict(gn_state)}, path)


# ----------------------------------------------------------------------------------------------
# LeRobot ACTPolicy: state-only (state + env_state) and one camera


def write_lerobot_folder(case: str, dest: Path) -> Path:
    """LeRobot's saved folder for `case`: committed config/processor files + regenerated weights."""
    fixture = np.load(FIXTURES / f"lerobot_{case}.npz")
    dest.mkdir(parents=True, exist_ok=True)
    for f in (FIXTURES / f"lerobot_{case}").iterdir():
        (dest / f.name).write_bytes(f.read_bytes())
    save_file(regenerate_state_dict(fixture), str(dest / "model.safetensors"))
    return dest


def fixture_obs(fixture, config) -> dict:
    obs = {"qpos": fixture["obs_state"]}
    if "obs_env_state" in fixture:
        obs["env_state"] = fixture["obs_env_state"]
    if "obs_image" in fixture:
        obs["images"] = {config.model.camera_names[0]: fixture["obs_image"]}
    return obs


@pytest.fixture(scope="module", params=["state", "cam"])
def lerobot_case(request, tmp_path_factory):
    case = request.param
    folder = write_lerobot_folder(case, tmp_path_factory.mktemp(f"lerobot_{case}"))
    return case, folder, np.load(FIXTURES / f"lerobot_{case}.npz"), convert.from_lerobot(folder)


def test_lerobot_config_is_inferred(lerobot_case):
    case, _, fixture, conv = lerobot_case
    m = conv.config.model
    assert (m.hidden_dim, m.n_heads, m.ff_dim, m.chunk, m.latent_dim) == (32, 4, 64, 8, 8)
    assert (m.n_encoder_layers, m.n_vae_encoder_layers, m.n_decoder_layers) == (2, 2, 1)
    assert (m.joint_dim, m.action_dim, m.effort_dim) == (7, 7, 0)
    assert not m.shared_state_proj and not m.pre_norm
    if case == "cam":
        assert m.camera_names == ("top",) and m.image_size == (64, 96) and m.env_state_dim == 0
    else:
        assert m.camera_names == () and m.env_state_dim == 5
    assert conv.config.variant.value == "act"
    assert conv.config.runtime.temporal_ensemble is False and conv.config.runtime.n_action_steps == 8


def test_lerobot_chunk_and_posterior_parity(lerobot_case):
    from actjax.model import abstract_model, merge_params

    case, _, fixture, conv = lerobot_case
    graphdef, abstract = abstract_model(conv.config.model)
    model = merge_params(graphdef, abstract, conv.params)
    ns = conv.norm_stats
    obs = ns.normalize_obs(fixture_obs(fixture, conv.config))

    pred, _ = model(obs)
    chunk = np.asarray(ns.unnormalize_action(np.asarray(pred)))
    err = np.abs(chunk - fixture["chunk"]).max()
    assert err <= TOL, f"{case}: action chunk max abs error {err:.2e} vs LeRobot"

    # CVAE encoder: (mu, logvar) of LeRobot's train-mode forward on a padded chunk (dropout 0).
    action = ns.normalize_action(fixture["action"])
    _, (mu, logvar) = model(obs, action, fixture["action_is_pad"])
    for got, want, what in ((mu, fixture["mu"], "mu"), (logvar, fixture["logvar"], "logvar")):
        err = np.abs(np.asarray(got) - want).max()
        assert err <= TOL, f"{case}: {what} max abs error {err:.2e} vs LeRobot"
