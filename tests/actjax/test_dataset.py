"""Episode store, sampler, stats, prefetcher and ALOHA import (issue 3)."""

from __future__ import annotations

import dataclasses
import io
import os
import shutil

import h5py
import numpy as np
import pytest
from PIL import Image

from actjax.config import get_config
from actjax.dataset import (
    DatasetError,
    DatasetMeta,
    Episode,
    EpisodeStore,
    Prefetcher,
    Sampler,
    dataset_stats,
    split_episodes,
    stats_for_config,
)
from actjax.dataset.aloha import ALOHA_GRIPPER_RANGE, AlohaImportOptions, import_aloha
from actjax.dataset.synthetic import synthetic_episode, write_synthetic_dataset


def _episode(rng, T, cams=(), size=(24, 32), env=0):
    return synthetic_episode(rng, T, cameras=cams, image_size=size, env_state_dim=env)


def _assert_same(a: Episode, b: Episode, image_atol=0):
    for name in ("follower_qpos", "follower_qvel", "follower_effort", "leader_qpos", "env_state"):
        x, y = getattr(a, name), getattr(b, name)
        if x is None:
            assert y is None
        else:
            np.testing.assert_array_equal(x, y)
    assert a.labels == b.labels and a.success == b.success
    assert (a.images is None) == (b.images is None)
    for cam in a.images or {}:
        assert a.images[cam].shape == b.images[cam].shape
        err = np.abs(a.images[cam].astype(int) - b.images[cam].astype(int))
        assert err.mean() <= image_atol, (cam, err.mean())


@pytest.mark.parametrize("codec", ["zstd", "jpeg"])
def test_round_trip_with_images_variable_lengths(tmp_path, codec):
    rng = np.random.default_rng(0)
    meta = DatasetMeta(camera_names=("top", "wrist"), image_size=(24, 32), env_state_dim=3,
                       image_codec=codec, task="t")
    store = EpisodeStore.create(tmp_path / "ds", meta)
    eps = [_episode(rng, T, ("top", "wrist"), env=3) for T in (5, 17, 2)]
    eps[1].labels = {"stiffness": "soft", "height_mode": 2}
    eps[2].success = False
    assert [store.append(e) for e in eps] == [0, 1, 2]
    again = EpisodeStore.open(tmp_path / "ds")
    assert len(again) == 3 and again.meta == meta
    # Random access, in any order; lossless codec is exact, JPEG within a few grey levels.
    for i in (2, 0, 1):
        _assert_same(eps[i], again[i], image_atol=0 if codec == "zstd" else 6)
    frames = again.read_frames(1, "wrist", [16, 3])
    assert frames.shape == (2, 24, 32, 3)


def test_round_trip_without_images(tmp_path):
    rng = np.random.default_rng(1)
    store = EpisodeStore.create(tmp_path / "ds", DatasetMeta(fps=30.0, robot="r"))
    eps = [_episode(rng, T) for T in (3, 40)]
    for e in eps:
        store.append(e)
    again = EpisodeStore.open(tmp_path / "ds")
    assert again.meta.fps == 30.0 and [again.length(i) for i in range(2)] == [3, 40]
    for a, b in zip(eps, again, strict=True):
        _assert_same(a, b)


def test_partial_episode_is_skipped_with_warning(tmp_path):
    rng = np.random.default_rng(2)
    store = EpisodeStore.create(tmp_path / "ds", DatasetMeta())
    store.append(_episode(rng, 10))
    store.append(_episode(rng, 12))
    # A crash mid-write leaves a .partial folder (simulated by copying an episode without renaming),
    # and a committed folder whose marker never got written.
    ep_dir = tmp_path / "ds" / "episodes"
    shutil.copytree(ep_dir / "000001", ep_dir / ".partial-000002-deadbeef")
    shutil.copytree(ep_dir / "000001", ep_dir / "000002")
    os.remove(ep_dir / "000002" / "episode.json")
    with pytest.warns(UserWarning, match="incomplete"):
        again = EpisodeStore.open(tmp_path / "ds")
    assert len(again) == 2 and again.length(1) == 12
    # Appending still works and never reuses an existing folder name.
    assert again.append(_episode(rng, 4)) == 2
    with pytest.warns(UserWarning, match="incomplete"):
        assert len(EpisodeStore.open(tmp_path / "ds")) == 3


def test_interrupted_write_leaves_no_episode(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    store = EpisodeStore.create(tmp_path / "ds", DatasetMeta())
    store.append(_episode(rng, 10))

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("actjax.dataset.store._fsync_dir", boom)
    with pytest.raises(KeyboardInterrupt):
        store.append(_episode(rng, 10))
    monkeypatch.undo()
    again = EpisodeStore.open(tmp_path / "ds")
    assert len(again) == 1
    assert not list((tmp_path / "ds" / "episodes").glob(".partial-*"))


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda e: e.follower_effort.__setitem__((7, 3), np.nan), r"follower_effort holds nan at step 7 \(column 3\)"),
        (lambda e: e.follower_qpos.__setitem__((4, 0), np.inf), r"follower_qpos holds inf at step 4"),
        (lambda e: setattr(e, "leader_qpos", e.leader_qpos[:, :6]), r"expected \(T, 7\)"),
        (lambda e: setattr(e, "follower_qvel", e.follower_qvel[:-1]), "same length"),
    ],
)
def test_bad_episode_is_refused_and_nothing_is_lost(tmp_path, mutate, match):
    rng = np.random.default_rng(4)
    store = EpisodeStore.create(tmp_path / "ds", DatasetMeta())
    store.append(_episode(rng, 10))
    bad = _episode(rng, 10)
    mutate(bad)
    with pytest.raises(DatasetError, match=match):
        store.append(bad)
    assert len(EpisodeStore.open(tmp_path / "ds")) == 1


def test_too_short_episode_and_wrong_cameras(tmp_path):
    rng = np.random.default_rng(5)
    store = EpisodeStore.create(tmp_path / "ds", DatasetMeta(camera_names=("top",), image_size=(24, 32)))
    with pytest.raises(DatasetError, match="at least 2"):
        store.append(_episode(rng, 1, ("top",)))
    with pytest.raises(DatasetError, match="cameras"):
        store.append(_episode(rng, 5, ("side",)))
    with pytest.raises(DatasetError, match="already exists"):
        EpisodeStore.create(tmp_path / "ds", DatasetMeta())
    with pytest.raises(DatasetError, match="no actjax dataset"):
        EpisodeStore.open(tmp_path / "nothing")


def _hand_episode(T: int) -> Episode:
    """Episode whose values encode (stream, step): leader = 100 + t, follower = 200 + t."""
    t = np.arange(T, dtype=np.float32)[:, None] + np.zeros(7, np.float32)
    return Episode(follower_qpos=200 + t, follower_qvel=t * 0, follower_effort=300 + t,
                   leader_qpos=100 + t)


@pytest.fixture
def hand_store(tmp_path):
    store = EpisodeStore.create(tmp_path / "hand", DatasetMeta())
    for T in (5, 30):
        store.append(_hand_episode(T))
    return store


def _config(variant, chunk=8):
    base = get_config("debug")
    effort = 7 if variant.endswith("_tau") else 0
    return dataclasses.replace(base, variant=variant,
                               model=dataclasses.replace(base.model, chunk=chunk, effort_dim=effort))


def test_sampler_targets_leader_for_act(hand_store):
    s = Sampler(hand_store, _config("act"))
    b = s.gather(np.array([0, 0, 1]), np.array([0, 3, 4]))
    np.testing.assert_array_equal(b["obs"]["qpos"][:, 0], [200, 203, 204])
    np.testing.assert_array_equal(b["obs"]["effort"][:, 0], [300, 303, 304])
    # Leader t..t+k-1; episode 0 has 5 steps: from t=3 only steps 3, 4 are real.
    np.testing.assert_array_equal(b["action"][0, :, 0], [100, 101, 102, 103, 104, 104, 104, 104])
    np.testing.assert_array_equal(b["action_is_pad"][0], [0, 0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(b["action"][1, :, 0], [103, 104, 104, 104, 104, 104, 104, 104])
    np.testing.assert_array_equal(b["action_is_pad"][1], [0, 0, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(b["action"][2, :, 0], 104 + np.arange(8))
    assert not b["action_is_pad"][2].any()
    assert b["action"].dtype == np.float32 and b["action_is_pad"].dtype == bool


def test_sampler_targets_future_follower_for_act_o(hand_store):
    s = Sampler(hand_store, _config("act_o"))
    b = s.gather(np.array([0, 0]), np.array([0, 3]))
    # Follower t+1..t+k.
    np.testing.assert_array_equal(b["action"][0, :, 0], [201, 202, 203, 204, 204, 204, 204, 204])
    np.testing.assert_array_equal(b["action_is_pad"][0], [0, 0, 0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(b["action"][1, :, 0], [204] * 8)
    np.testing.assert_array_equal(b["action_is_pad"][1], [0, 1, 1, 1, 1, 1, 1, 1])
    # Random starts always leave at least one real target.
    for step in range(20):
        batch = s.batch(step, 16)
        assert (~batch["action_is_pad"][:, 0]).all()


def test_sampler_is_a_function_of_seed_and_step(hand_store):
    s1, s2 = Sampler(hand_store, _config("act")), Sampler(hand_store, _config("act"))
    a, b, c = s1.batch(7, 8), s2.batch(7, 8), s1.batch(8, 8)
    np.testing.assert_array_equal(a["action"], b["action"])
    assert not np.array_equal(a["action"], c["action"])


def test_split_is_stable_and_disjoint():
    train, val = split_episodes(10, 0.2, seed=3)
    assert len(val) == 2 and len(train) == 8 and not set(train) & set(val)
    np.testing.assert_array_equal(split_episodes(10, 0.2, seed=3)[1], val)
    assert len(split_episodes(3, 0.1, 0)[1]) == 1
    with pytest.raises(DatasetError, match="empty"):
        split_episodes(0, 0.2, 0)


def test_stats_stored_and_normalisation_inverts(tmp_path):
    store = write_synthetic_dataset(tmp_path / "syn", 4, lengths=(10, 30))
    stats = dataset_stats(store)
    assert (tmp_path / "syn" / "norm_stats.json").exists()
    assert dataset_stats(EpisodeStore.open(tmp_path / "syn")) == stats
    allq = np.concatenate([store[i].follower_qpos for i in range(4)])
    np.testing.assert_allclose(stats["qpos"].mean, allq.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["qpos"].std, np.maximum(allq.std(0), 1e-2), rtol=1e-4)
    for variant, src in (("act", "leader_qpos"), ("act_o_tau", "qpos")):
        picked = stats_for_config(stats, _config(variant))
        np.testing.assert_array_equal(picked["action"].mean, stats[src].mean)
        batch = Sampler(store, _config(variant)).batch(0, 8)
        x = batch["action"]
        np.testing.assert_allclose(picked.unnormalize_action(picked.normalize_action(x)), x,
                                   rtol=1e-6, atol=1e-6)
        obs = picked.normalize_obs(batch["obs"])
        np.testing.assert_allclose(picked.unnormalize_obs(obs)["qpos"], batch["obs"]["qpos"], atol=1e-6)


def test_dataset_config_mismatch_errors(tmp_path):
    store = write_synthetic_dataset(tmp_path / "cam", 2, lengths=(5, 6), cameras=("top",), image_size=(24, 32))
    cfg = _config("act")
    wrong_cam = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, camera_names=("wrist",), image_size=(24, 32)))
    with pytest.raises(DatasetError, match=r"cameras \['wrist'\].*missing"):
        Sampler(store, wrong_cam)
    wrong_size = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, camera_names=("top",)))
    with pytest.raises(DatasetError, match="image-size 24 32"):
        Sampler(store, wrong_size)
    six = write_synthetic_dataset(tmp_path / "six", 1, lengths=(5, 6), joint_dim=6)
    with pytest.raises(DatasetError, match="6 joints"):
        Sampler(six, cfg)
    slow = EpisodeStore.create(tmp_path / "slow", DatasetMeta(fps=30.0))
    slow.append(_episode(np.random.default_rng(0), 5))
    with pytest.raises(DatasetError, match="recorded at 30.0 fps but the config expects 50.0"):
        Sampler(slow, cfg)
    empty = EpisodeStore.create(tmp_path / "empty", DatasetMeta())
    with pytest.raises(DatasetError, match="empty"):
        Sampler(empty, cfg)


def test_sampler_reports_nan_written_behind_its_back(tmp_path):
    """A dataset edited outside actjax (NaN effort) is refused with episode and step."""
    import tensorstore as ts

    store = write_synthetic_dataset(tmp_path / "ds", 2, lengths=(10, 10))
    arr = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(store._dirs[1] / "follower_effort")}}).result()
    arr[6, 2].write(np.float32(np.nan)).result()
    with pytest.raises(DatasetError, match=r"episode 1 .*follower_effort holds nan at step 6"):
        Sampler(EpisodeStore.open(tmp_path / "ds"), _config("act_tau"))


def test_prefetcher_order_and_errors():
    with Prefetcher(lambda s: s * 10, 3, 9, depth=2) as p:
        assert list(p) == [(s, s * 10) for s in range(3, 9)]

    def bad(step):
        if step == 2:
            raise DatasetError("broken frame")
        return step

    with Prefetcher(bad, 0, 5) as p, pytest.raises(DatasetError, match="broken frame"):
        list(p)


def test_sampler_images_through_worker_pool(tmp_path):
    store = write_synthetic_dataset(tmp_path / "ds", 2, lengths=(9, 9), cameras=("top", "wrist"),
                                    image_size=(24, 32), image_codec="zstd")
    cfg = _config("act")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, camera_names=("wrist",), image_size=(24, 32)))
    s = Sampler(store, cfg, num_workers=2)
    b = s.gather(np.array([1, 0]), np.array([8, 2]))
    assert set(b["obs"]["images"]) == {"wrist"}
    np.testing.assert_array_equal(b["obs"]["images"]["wrist"][0], store[1].images["wrist"][8])
    np.testing.assert_array_equal(b["obs"]["images"]["wrist"][1], store[0].images["wrist"][2])
    s.close()


# ---------------------------------------------------------------------------------- ALOHA HDF5


def _write_aloha(path, T, *, n_cols=14, compress=False, with_effort=True, seed=0):
    """An ALOHA-format episode as tonyzhaozh/aloha (raw) or act-plus-plus (JPEG) writes it."""
    rng = np.random.default_rng(seed)
    qpos = rng.uniform(-1, 1, (T, n_cols))
    qpos[:, 6::7] = rng.uniform(0, 1, (T, n_cols // 7))  # grippers normalised to [0, 1]
    action = rng.uniform(-1, 1, (T, n_cols))
    action[:, 6::7] = rng.uniform(0, 1, (T, n_cols // 7))
    yy, xx = np.mgrid[0:24, 0:32]
    frames = np.stack([np.stack([xx * 8 + t, yy * 10, 128 + 0 * xx], -1) for t in range(T)]).astype(np.uint8)
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = False
        obs = f.create_group("observations")
        obs["qpos"] = qpos
        obs["qvel"] = qpos * 2
        if with_effort:
            obs["effort"] = qpos * 1000
        f["action"] = action
        imgs = obs.create_group("images")
        if compress:
            f.attrs["compress"] = True
            # cv2.imencode treats the array as BGR: emulate by encoding the channel-flipped frame.
            enc = []
            for fr in frames:
                b = io.BytesIO()
                Image.fromarray(np.ascontiguousarray(fr[..., ::-1])).save(b, format="JPEG", quality=95)
                enc.append(np.frombuffer(b.getvalue(), np.uint8))
            pad = max(map(len, enc))
            imgs["cam_high"] = np.stack([np.pad(e, (0, pad - len(e))) for e in enc])
            f["compress_len"] = np.array([[len(e) for e in enc]])
        else:
            imgs["cam_high"] = frames
    return qpos, action, frames


@pytest.mark.parametrize("compress", [False, True])
def test_aloha_hdf5_import(tmp_path, compress):
    src = tmp_path / "aloha"
    src.mkdir()
    truth = [_write_aloha(src / f"episode_{i}.hdf5", T, compress=compress, seed=i)
             for i, T in enumerate((6, 9))]
    opts = AlohaImportOptions(arm="right", effort_scale=0.001, effort_unit="A")
    store = import_aloha(src, tmp_path / "ds", opts, progress=False)
    assert len(store) == 2 and store.meta.camera_names == ("cam_high",)
    assert store.meta.image_size == (24, 32) and store.meta.effort_unit == "A"
    lo, hi = ALOHA_GRIPPER_RANGE
    for i, (qpos, action, frames) in enumerate(truth):
        ep = store[i]
        np.testing.assert_allclose(ep.follower_qpos[:, :6], qpos[:, 7:13], rtol=1e-6)
        np.testing.assert_allclose(ep.leader_qpos[:, :6], action[:, 7:13], rtol=1e-6)  # /action = leader
        np.testing.assert_allclose(ep.follower_qpos[:, 6], lo + qpos[:, 13] * (hi - lo), rtol=1e-5)
        np.testing.assert_allclose(ep.leader_qpos[:, 6], lo + action[:, 13] * (hi - lo), rtol=1e-5)
        np.testing.assert_allclose(ep.follower_effort, qpos[:, 7:14], rtol=1e-5)
        err = np.abs(ep.images["cam_high"].astype(int) - frames.astype(int)).mean()
        assert err < 4, err  # JPEG store (and JPEG source): colours in RGB order, close to truth
        assert ep.labels["source_file"] == f"episode_{i}.hdf5"
    # Re-running imports nothing twice.
    with pytest.warns(UserWarning, match="already holds 2"):
        assert len(import_aloha(src, tmp_path / "ds", opts, progress=False)) == 2
    with pytest.raises(DatasetError, match=r"effort_unit.*\('A', 'mA'\)"):
        import_aloha(src, tmp_path / "ds", AlohaImportOptions(arm="right"), progress=False)


def test_aloha_import_errors(tmp_path):
    src = tmp_path / "a"
    src.mkdir()
    _write_aloha(src / "episode_0.hdf5", 5)
    with pytest.raises(DatasetError, match="--arm left or --arm right"):
        import_aloha(src, tmp_path / "d1", progress=False)
    _write_aloha(src / "episode_1.hdf5", 5, with_effort=False)
    with pytest.raises(DatasetError, match="allow-missing-effort"):
        import_aloha(src, tmp_path / "d2", AlohaImportOptions(arm="left"), progress=False)
    # The episode before the bad file was kept.
    assert len(EpisodeStore.open(tmp_path / "d2")) == 1
    with pytest.raises(DatasetError, match="no .hdf5"):
        import_aloha(tmp_path / "d2", tmp_path / "d3", progress=False)


def test_cli_import_and_info(tmp_path, capsys):
    from actjax.dataset.__main__ import main

    src = tmp_path / "a"
    src.mkdir()
    _write_aloha(src / "episode_0.hdf5", 5, n_cols=7)
    main(["import-aloha", str(src), str(tmp_path / "ds"), "--image-codec", "zstd"])
    out = capsys.readouterr().out
    assert "1 episodes" in out and "cam_high" in out
    assert (tmp_path / "ds" / "norm_stats.json").exists()
    with pytest.raises(SystemExit, match="no actjax dataset"):
        main(["info", str(tmp_path / "missing")])
