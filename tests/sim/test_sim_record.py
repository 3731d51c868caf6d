"""python -m sim.record: episodes in the EpisodeStore match the simulated demos; plot; errors."""

import json

import numpy as np
import pytest
from conftest import BATCH, SEED

from actjax.cli import entry_point
from actjax.dataset import DatasetError, EpisodeStore
from sim import record
from sim.seeds import RECORD_SEED_LIMIT

pytestmark = pytest.mark.slow


def test_record_writes_the_demos(demos, tmp_path):
    out, n = tmp_path / "foam", BATCH - 1
    d = demos("foam_stop")
    # n episodes in the session's BATCH worlds (its compiled rollout: sim.experiment records every
    # demos value of a task so): the same episodes as the first n of BATCH
    summary = record.record("foam_stop", n, SEED, out, batch=64, plot=True, worlds=BATCH)
    assert record.get_demo_runner("foam_stop", BATCH) is d["rollout"]  # nothing compiled anew
    store = EpisodeStore.open(out)
    assert len(store) == n
    assert store.meta.task == "foam_stop" and store.meta.fps == 50.0 and store.meta.env_state_dim == 3
    for i in (0, n - 1):
        ep = store[i]
        assert ep.follower_qpos.shape == (d["task"].episode_steps, 7)
        np.testing.assert_array_equal(ep.leader_qpos, d["traj"]["leader_qpos"][i])
        np.testing.assert_array_equal(ep.follower_effort, d["traj"]["follower_effort"][i])
        assert ep.labels["height_mode"] == d["modes"][i]
        assert ep.labels["mode"] == d["task"].mode_names[d["modes"][i]]
        assert ep.success == bool(d["metrics"]["success"][i])
    saved = json.loads((out / "summary.json").read_text())
    assert saved["success"] == pytest.approx(float(d["metrics"]["success"][:n].mean()))
    assert sum(v["episodes"] for v in saved["per_mode"].values()) == n
    png = out / "cue_foam_stop.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and summary["plot"] == str(png)
    with pytest.raises(DatasetError, match="already exists"):  # never overwrites a dataset
        record.main(["--task", "foam_stop", "--episodes", str(BATCH), "--batch", str(BATCH),
                     "--seed", str(SEED), "--out", str(out)])


def test_bad_arguments_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:  # as `python -m sim.record --seed 1048576 ...` runs it
        entry_point(record.main, ["--task", "foam_stop", "--seed", str(RECORD_SEED_LIMIT),
                                  "--out", str(tmp_path / "x")], compile_cache=False)
    assert e.value.code == 2 and "reserved for evaluation" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        record.main(["--task", "no_such_task"])
    with pytest.raises(record.RecordError, match="episodes"):
        record.record("foam_stop", 0, 0, tmp_path / "x", 4, False)
    assert not (tmp_path / "x").exists()  # nothing written
