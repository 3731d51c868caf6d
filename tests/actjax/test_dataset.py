"""Episode store, sampler, stats, prefetcher and ALOHA import (issue 3)."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from actjax.cli import entry_point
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
    report = import_aloha(src, tmp_path / "ds", opts, progress=False)
    store = report.store
    assert report.imported == ["episode_0.hdf5", "episode_1.hdf5"] and not report.skipped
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
        assert len(import_aloha(src, tmp_path / "ds", opts, progress=False).store) == 2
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
    with pytest.raises(DatasetError, match="no .hdf5"):
        import_aloha(tmp_path / "a" / "missing", tmp_path / "d3", progress=False)


def test_cli_import_and_info(tmp_path, capsys):
    from actjax.dataset.__main__ import main

    src = tmp_path / "a"
    src.mkdir()
    _write_aloha(src / "episode_0.hdf5", 5, n_cols=7)
    main(["import-aloha", str(src), str(tmp_path / "ds"), "--image-codec", "zstd"])
    out = capsys.readouterr().out
    assert "1 episodes" in out and "cam_high" in out
    assert (tmp_path / "ds" / "norm_stats.json").exists()
    with pytest.raises(SystemExit) as exit_:
        entry_point(main, ["info", str(tmp_path / "missing")], compile_cache=False)
    assert exit_.value.code == 2
    assert capsys.readouterr().err.startswith("error: no actjax dataset")


# ------------------------------------------------------------------ bad input (issue 22)

def _rewrite(folder: Path, arr: np.ndarray) -> None:
    from actjax.dataset.store import _write_array

    shutil.rmtree(folder)
    _write_array(folder, arr)


def test_deleted_chunk_file_is_an_error_not_zeros(foam_copy):
    ds = foam_copy()
    (ds / "episodes" / "000001" / "follower_effort" / "c" / "0" / "0").unlink()
    store = EpisodeStore.open(ds)
    want = r"episode 1 \(.*000001\): array follower_effort is unreadable: a chunk file is missing.*restore it"
    with pytest.raises(DatasetError, match=want):
        store.read_lowdim(1)
    with pytest.raises(DatasetError, match=want):
        Sampler(store, get_config("foam_stop_act_o_tau"))
    assert store.read_lowdim(0)["follower_effort"].any()  # the other episodes stay readable


def test_all_zero_arrays_are_stored(tmp_path):
    """An all-zero array (effort of --allow-missing-effort) must still have its chunk file, so a
    missing one always means damage."""
    store = EpisodeStore.create(tmp_path / "ds", DatasetMeta())
    ep = _episode(np.random.default_rng(0), 5)
    store.append(dataclasses.replace(ep, follower_effort=np.zeros((5, 7), np.float32)))
    np.testing.assert_array_equal(EpisodeStore.open(tmp_path / "ds").read_lowdim(0)["follower_effort"], 0)


def test_arrays_must_match_episode_json_and_meta(foam_copy):
    ds = foam_copy()
    ep0, ep1, ep2 = (ds / "episodes" / f"{i:06d}" for i in range(3))
    marker = json.loads((ep0 / "episode.json").read_text())
    t = marker["length"]  # the shipped episodes all have one length
    (ep0 / "episode.json").write_text(json.dumps({**marker, "length": 2 * t}))
    store = EpisodeStore.open(ds)
    with pytest.raises(DatasetError, match=rf"episode 0 .*follower_qpos has {t} rows but episode.json says {2 * t}"):
        store.read_lowdim(0)
    leader = store.read_lowdim(1)["leader_qpos"]
    _rewrite(ep1 / "leader_qpos", leader[: t // 2])  # leader shorter than the follower
    with pytest.raises(DatasetError, match=rf"episode 1 .*leader_qpos has {t // 2} rows but episode.json says {t}"):
        EpisodeStore.open(ds).read_lowdim(1)
    effort = store.read_lowdim(2)["follower_effort"]
    _rewrite(ep2 / "follower_effort", effort[:, :6])  # a wrong array width
    with pytest.raises(DatasetError, match=rf"follower_effort is float32 \({t}, 6\), but meta.json says float32 \(T, 7\)"):
        EpisodeStore.open(ds).read_lowdim(2)
    _rewrite(ep2 / "follower_effort", effort.astype(np.float64))
    with pytest.raises(DatasetError, match=rf"follower_effort is float64 \({t}, 7\)"):
        EpisodeStore.open(ds).read_lowdim(2)
    _rewrite(ep2 / "follower_effort", effort)
    shutil.rmtree(ep2 / "env_state")
    with pytest.raises(DatasetError, match=r"episode 2 .*array env_state is missing"):
        EpisodeStore.open(ds).read_lowdim(2)
    (ep1 / "episode.json").write_text('{"length": 3')
    with pytest.raises(DatasetError, match=r"episode 1 .*episode.json is unreadable"):
        EpisodeStore.open(ds).info(1)


def test_damaged_frames_are_errors(tmp_path):
    for codec, shard in (("zstd", "frames"), ("jpeg", "offsets")):
        store = write_synthetic_dataset(tmp_path / codec, 2, lengths=(4, 4), cameras=("wrist",),
                                        image_size=(16, 16), image_codec=codec)
        (store._dirs[1] / "images" / "wrist" / shard / "c" / "0").rename(tmp_path / f"{codec}-gone")
        store = EpisodeStore.open(tmp_path / codec)
        with pytest.raises(DatasetError, match="episode 1 .*images/wrist.* chunk file is missing"):
            store.read_frames(1, "wrist", [0])
        assert store.read_frames(0, "wrist", [0]).any()


@pytest.mark.parametrize("text, match", [
    ('{"fps": 50.0, "joint_names": ["waist"', "meta.json is not valid JSON"),
    ('{"format_version": "1"}', "format_version must be an integer, got '1'"),
    ('{"fps": "fifty"}', "meta.json has a field of the wrong type"),
])
def test_damaged_meta_json_is_one_line(foam_copy, text, match):
    ds = foam_copy(1)
    (ds / "meta.json").write_text(text)
    with pytest.raises(DatasetError, match=match):
        EpisodeStore.open(ds)


def test_damaged_norm_stats_json(foam_copy):
    ds = foam_copy(1)
    good = (ds / "norm_stats.json").read_text()
    (ds / "norm_stats.json").write_text(good[: len(good) // 2])
    store = EpisodeStore.open(ds)
    with pytest.raises(DatasetError, match=r"norm_stats.json is unusable .*not valid JSON.*--recompute"):
        dataset_stats(store)
    zero = json.loads(good)
    zero["std_floor"] = 0.0
    zero["stats"]["qpos"]["std"][3] = 0.0
    (ds / "norm_stats.json").write_text(json.dumps(zero))
    with pytest.raises(DatasetError, match=r"'qpos' have std .* 0 in dimension\(s\) \[3\] .*std_floor > 0"):
        dataset_stats(store)
    narrow = json.loads(good)
    narrow["stats"]["effort"] = {"mean": [0.0] * 6, "std": [1.0] * 6}
    (ds / "norm_stats.json").write_text(json.dumps(narrow))
    with pytest.raises(DatasetError, match="'effort' have 6 values but the dataset's effort has 7"):
        dataset_stats(store)
    assert dataset_stats(store, recompute=True)["effort"].mean.shape == (7,)


def test_read_only_dataset_without_stats_computes_them_in_memory(foam_copy, read_only):
    ds = foam_copy(2)
    (ds / "norm_stats.json").unlink()
    read_only(ds)
    with pytest.warns(UserWarning, match="cannot write .*norm_stats.json.*computed in memory"):
        stats = dataset_stats(EpisodeStore.open(ds))
    assert stats["qpos"].mean.shape == (7,) and not (ds / "norm_stats.json").exists()


# ALOHA import: atomic per episode, no partial destination.


def _aloha_src(tmp_path, n=3) -> Path:
    src = tmp_path / "aloha"
    src.mkdir()
    for i in range(n):
        _write_aloha(src / f"episode_{i}.hdf5", 5 + i, n_cols=7, seed=i)
    return src


def test_import_with_an_invalid_file_creates_no_destination(tmp_path):
    src = _aloha_src(tmp_path)
    with h5py.File(src / "episode_1.hdf5", "r+") as f:  # a NaN in the middle file
        qpos = f["observations/qpos"][()]
        qpos[2, 3] = np.nan
        f["observations/qpos"][...] = qpos
    with pytest.raises(DatasetError, match=r"1 of 3 source file\(s\) .*episode_1.hdf5.*nan.*no dataset "
                                           r"was created at .*ds; .*--skip-invalid to import the 2 valid"):
        import_aloha(src, tmp_path / "ds", progress=False)
    assert not (tmp_path / "ds").exists()
    assert not [p for p in tmp_path.iterdir() if "importing" in p.name]  # no staging folder left
    report = import_aloha(src, tmp_path / "ds", AlohaImportOptions(skip_invalid=True), progress=False)
    assert report.imported == ["episode_0.hdf5", "episode_2.hdf5"]
    assert list(report.skipped) == ["episode_1.hdf5"] and "nan" in report.skipped["episode_1.hdf5"]
    assert len(EpisodeStore.open(tmp_path / "ds")) == 2


def test_import_failing_late_leaves_no_partial_destination(tmp_path, monkeypatch):
    """A file that passes the checks but fails while its frames are decoded."""
    from actjax.dataset import aloha

    src = _aloha_src(tmp_path)
    real = aloha.read_aloha_episode

    def frames_fail_on_file_1(path, opts, cameras, *, images=True):
        if images and path.name == "episode_1.hdf5":
            raise DatasetError(f"{path}: camera cam_high step 3: cannot decode JPEG data")
        return real(path, opts, cameras, images=images)

    monkeypatch.setattr(aloha, "read_aloha_episode", frames_fail_on_file_1)
    with pytest.raises(DatasetError, match="cannot decode JPEG.*no dataset was created at"):
        import_aloha(src, tmp_path / "ds", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aloha"]


@pytest.mark.parametrize("damage, match", [
    ("text", r"episode_1.hdf5 is not a readable HDF5 file"),
    ("1-D qpos", r"episode_1.hdf5: /observations/qpos is float64\(5,\), expected numbers of shape \(T, 7\)"),
])
def test_import_of_a_foreign_file_is_one_line(tmp_path, capsys, damage, match):
    from actjax.dataset.__main__ import main

    src = _aloha_src(tmp_path, n=2)
    if damage == "text":
        (src / "episode_1.hdf5").write_text("not hdf5\n")
    else:
        with h5py.File(src / "episode_1.hdf5", "r+") as f:
            del f["observations/qpos"]
            f["observations/qpos"] = np.zeros(5)
    with pytest.raises(SystemExit) as exit_:
        entry_point(main, ["import-aloha", str(src), str(tmp_path / "ds")], compile_cache=False)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.startswith("error: ") and len(err.splitlines()) == 1, err
    assert re.search(match, err), err
    assert not (tmp_path / "ds").exists()
    entry_point(main, ["import-aloha", str(src), str(tmp_path / "ds"), "--skip-invalid"],
                compile_cache=False)
    err = capsys.readouterr().err
    assert "imported 1 file(s)" in err and re.search(f"skipped episode_1.hdf5: .*{match}", err), err
