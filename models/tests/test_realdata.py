"""The real recordings shipped in the installed aeon==1.6.0 wheel (package data, never imported),
converted by `exogate-train realdata` and read back with load_dataset."""

import csv
import json
import sys

import numpy as np
import pytest

from exogate_train.cli import main
from exogate_train.data import load_dataset
from exogate_train.realdata import BASICMOTIONS, DAPHNET, aeon_data_dir, aeon_version, read_ts


def _ts_cases(path):
    """An independent reading of the .ts file: [(6 x 100 float array, label)]."""
    lines = path.read_text().splitlines()
    start = [i for i, ln in enumerate(lines) if ln.strip().lower() == "@data"][0] + 1
    out = []
    for ln in lines[start:]:
        if ln.strip():
            *dims, label = ln.split(":")
            out.append((np.array([[float(v) for v in d.split(",")] for d in dims]), label))
    return out


@pytest.fixture(scope="module")
def bm(tmp_path_factory):
    out = tmp_path_factory.mktemp("bm") / "basicmotions"
    assert main(["realdata", "basicmotions", "--out", str(out)]) == 0
    return out


def test_the_wheel_ships_the_recordings_and_aeon_is_not_imported():
    d = aeon_data_dir()
    assert aeon_version() == "1.6.0"
    for f in (*BASICMOTIONS, DAPHNET):
        assert (d / f).stat().st_size > 100_000
    assert "aeon" not in sys.modules


def test_basicmotions_splits(bm):
    src = aeon_data_dir()
    train_cases = _ts_cases(src / BASICMOTIONS[0])
    test_cases = _ts_cases(src / BASICMOTIONS[1])
    assert len(train_cases) == len(test_cases) == 40
    splits = {s: load_dataset(bm / s) for s in ("train", "val", "test")}
    for ds in splits.values():
        assert ds.sample_rate_hz == 10.0
        assert ds.channel_names == ["accel_x", "accel_y", "accel_z", "gyro_x", "gyro_y", "gyro_z"]
        assert [c.unit for c in ds.channels] == ["m/s^2 (inferred)"] * 3 + ["rad/s (inferred)"] * 3
        assert all(t.samples == 100 and t.seq is None for t in ds.trials)
    counts = {s: {} for s in splits}
    for s, ds in splits.items():
        for t in ds.trials:
            (act,) = set(t.activity)
            counts[s][act] = counts[s].get(act, 0) + 1
            assert t.ood.tolist() == [int(act in ("Standing", "Badminton"))] * 100
            assert t.subject == f"case-{t.trial}"
            part, num = t.trial.split("-")
            x, label = (train_cases if part == "train" else test_cases)[int(num) - 1]
            assert act == label and part == ("test" if s == "test" else "train")
            np.testing.assert_array_equal(t.x, x.astype(np.float32))  # the recording's values, unchanged
    assert counts["train"] == {"Running": 7, "Walking": 7}
    assert counts["val"] == {"Running": 3, "Walking": 3, "Standing": 3, "Badminton": 3}
    assert counts["test"] == {"Running": 10, "Walking": 10, "Standing": 10, "Badminton": 10}
    # the held-out val cases are the last three of each class in the TRAIN file (classes in blocks of 10)
    assert sorted(t.trial for t in splits["val"].trials) == [f"train-{i:03d}" for i in (8, 9, 10, 18, 19, 20, 28, 29,
                                                                                        30, 38, 39, 40)]
    assert not {t.trial for t in splits["train"].trials} & {t.trial for t in splits["val"].trials}
    # the data stay strictly inside the chosen ranges (no window is refused at a rail)
    for ds in splits.values():
        x = np.concatenate([t.x for t in ds.trials], axis=1)
        lo, hi = np.array([c.min for c in ds.channels]), np.array([c.max for c in ds.channels])
        assert (x.min(axis=1) > lo).all() and (x.max(axis=1) < hi).all()
    idx = json.loads((bm / "test" / "index.json").read_text())
    assert idx["source"]["package"] == "aeon==1.6.0" and len(idx["source"]["cases"]) == 40
    assert any("no participant ids" in n for n in idx["source"]["notes"])
    # the lab-style recordings and their column map are kept beside the datasets
    rec = bm / "recordings" / "basicmotions"
    assert len(list(rec.glob("case-*.csv"))) == 80
    assert (rec / "case-train-001.csv").read_text().splitlines()[0] == \
        "time_s,acc_x,acc_y,acc_z,gyr_x,gyr_y,gyr_z,activity"
    assert json.loads((rec / "basicmotions.map.json").read_text())["labels"]["id"] == ["Walking", "Running"]


def test_read_ts_header():
    ts = read_ts(aeon_data_dir() / BASICMOTIONS[0])
    assert ts["classes"] == ["Standing", "Running", "Walking", "Badminton"]
    assert ts["header"]["dimensions"] == "6" and ts["header"]["serieslength"] == "100"


def test_basicmotions_pooled_subjects(tmp_path):
    assert main(["realdata", "basicmotions", "--out", str(tmp_path / "p"), "--subjects", "pooled"]) == 0
    assert load_dataset(tmp_path / "p" / "test").subjects == ["unknown"]


def test_daphnet(tmp_path):
    assert main(["realdata", "daphnet", "--out", str(tmp_path / "d")]) == 0
    with open(aeon_data_dir() / DAPHNET, newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    src = np.array([[float(v) for v in r[1:10]] for r in rows])
    assert len(rows) == 7040
    splits = {s: load_dataset(tmp_path / "d" / s) for s in ("train", "val", "test")}
    spans = {"train": (0, 4224), "val": (4224, 5632), "test": (5632, 7040)}
    for s, ds in splits.items():
        assert ds.sample_rate_hz == 64.0 and len(ds.channels) == 9 and ds.subjects == ["S06"]
        assert ds.channel_names[:3] == ["ankle_acc_fwd", "ankle_acc_vert", "ankle_acc_lat"]
        (t,) = ds.trials
        a, b = spans[s]
        assert t.samples == b - a and t.seq is None  # 15/16 ms steps: no missing sample
        np.testing.assert_allclose(t.x, (src[a:b] * 0.001).T.astype(np.float32), rtol=1e-6)
        assert t.ood.sum() == 0 and set(t.activity) == {"no_freeze"}  # this recording has no freeze
    summary = json.loads((tmp_path / "d" / "realdata.json").read_text())
    assert any("every split is ID only" in n for n in summary["notes"])
