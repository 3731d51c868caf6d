"""sim.pack: a results folder without checkpoints, in few files of limited size, and back."""

import os

import pytest

from actjax.cli import entry_point
from sim.pack import PackError, main, pack, unpack


def _results(root):
    res = root / "study"
    (res / "rollouts").mkdir(parents=True)
    (res / "rollouts" / "foam_stop-act-seed0.npz").write_bytes(os.urandom(300_000))  # incompressible
    run = res / "runs" / "foam_stop_act-seed0"
    (run / "checkpoints" / "3000" / "params").mkdir(parents=True)
    (run / "checkpoints" / "3000" / "params" / "data").write_bytes(b"w" * 1000)
    (run / "metrics.jsonl").write_text('{"step": 1}\n')
    (run / "best.json").write_text('{"step": 3000}')
    (res / "results.md").write_text("# Evaluation results\n")
    (res / "experiment.json").write_text("{}")
    return res


def test_pack_leaves_checkpoints_behind_and_unpacks_into_a_folder(tmp_path):
    res = _results(tmp_path)
    [zipped] = pack(res, tmp_path / "out")
    assert zipped.name == "study.zip"
    back = unpack([tmp_path / "out"], tmp_path / "here")
    got = sorted(str(p.relative_to(back)) for p in back.rglob("*") if p.is_file())
    assert got == ["experiment.json", "results.md", "rollouts/foam_stop-act-seed0.npz",
                   "runs/foam_stop_act-seed0/best.json", "runs/foam_stop_act-seed0/metrics.jsonl"]
    assert (back / "rollouts" / "foam_stop-act-seed0.npz").read_bytes() == (
        res / "rollouts" / "foam_stop-act-seed0.npz").read_bytes()


def test_a_large_pack_comes_in_parts_that_join_again(tmp_path):
    res = _results(tmp_path)
    parts = pack(res, tmp_path / "out", max_mib=0.1)
    assert [p.name for p in parts] == ["study.zip.part01", "study.zip.part02", "study.zip.part03"]
    assert all(p.stat().st_size <= 0.1 * 2**20 for p in parts)
    with pytest.raises(PackError, match="every part"):
        unpack(parts[:2], tmp_path / "bad")
    back = unpack(parts[::-1], tmp_path / "here")  # any order: joined by name
    assert (back / "results.md").read_text() == "# Evaluation results\n"
    with pytest.raises(PackError, match="largest files: rollouts/foam_stop-act-seed0.npz"):
        pack(res, tmp_path / "out2", max_mib=0.02)  # more than the 7 parts a device call returns


def test_cli_names_the_missing_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        entry_point(main, ["--unpack", str(tmp_path)], compile_cache=False)
    assert e.value.code == 2 and "--to" in capsys.readouterr().err


def test_unpacking_a_folder_of_two_packs_asks_for_one(tmp_path):
    res = _results(tmp_path)
    pack(res, tmp_path / "out")
    pack(res, tmp_path / "out", name="other")
    with pytest.raises(PackError, match="several packs.*other, study"):
        unpack([tmp_path / "out"], tmp_path / "here")
    assert (unpack(sorted((tmp_path / "out").glob("study.zip*")), tmp_path / "here")
            / "results.md").exists()
