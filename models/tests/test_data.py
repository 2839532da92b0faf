import gzip
import json

import numpy as np
import pytest

from exogate_train.data import (DatasetError, fit_scaler, load_dataset, make_windows, trial_windows, window_ends,
                                window_faults)
from exogate_train.testdata import write_dataset


@pytest.fixture
def ds_dir(tmp_path):
    return write_dataset(tmp_path / "d", subjects=2, trials_per_subject=1, samples=40, channels=3, rate=10.0, seed=3)


def _csv(ds_dir, i=0):
    index = json.loads((ds_dir / "index.json").read_text())
    return ds_dir / index["trials"][i]["file"]


def _edit(path, fn):
    lines = path.read_text().splitlines()
    path.write_text("\n".join(fn(lines)) + "\n")


def test_reads_plain_and_gzip(tmp_path):
    a = load_dataset(write_dataset(tmp_path / "a", subjects=2, samples=50, channels=4, seed=5))
    b = load_dataset(write_dataset(tmp_path / "b", subjects=2, samples=50, channels=4, seed=5, gzip_files=True))
    assert len(a.trials) == 4 and a.channel_names == b.channel_names
    for ta, tb in zip(a.trials, b.trials):
        np.testing.assert_array_equal(ta.x, tb.x)
        assert ta.x.shape == (4, 50) and ta.x.dtype == np.float32
    assert a.has_phase_labels and a.subjects == ["s01", "s02"]
    assert a.sha256 != b.sha256 and len(a.sha256) == 64


def test_unlabelled_dataset_takes_labels_from_segments(tmp_path):
    ds = load_dataset(write_dataset(tmp_path / "u", subjects=1, samples=30, channels=3, labels=False, ood_kinds=("stand",)))
    assert not ds.has_phase_labels
    assert ds.trials[2].ood.tolist() == [1] * 30 and ds.trials[0].ood.tolist() == [0] * 30


def test_missing_channel_column(ds_dir):
    p = _csv(ds_dir)
    _edit(p, lambda ls: [",".join(l.split(",")[1:]) for l in ls])
    with pytest.raises(DatasetError, match=r"missing channel column 'l_accel_x'") as e:
        load_dataset(ds_dir)
    assert p.name in str(e.value)


def test_missing_label_column(ds_dir):
    _edit(_csv(ds_dir), lambda ls: [",".join(l.split(",")[:-1]) for l in ls])
    with pytest.raises(DatasetError, match=r"missing label column 'r_phase'"):
        load_dataset(ds_dir)


def test_channel_outside_index(ds_dir):
    _edit(_csv(ds_dir), lambda ls: [ls[0] + ",extra"] + [l + ",1" for l in ls[1:]])
    with pytest.raises(DatasetError, match=r"line 1, column 8: column 'extra' is not a channel of the index"):
        load_dataset(ds_dir)


def test_ragged_row(ds_dir):
    def fn(ls):
        ls[5] = ls[5] + ",9"
        return ls
    _edit(_csv(ds_dir), fn)
    with pytest.raises(DatasetError, match=r"line 6: ragged row: 8 fields, the header has 7"):
        load_dataset(ds_dir)


def test_non_numeric(ds_dir):
    def fn(ls):
        f = ls[3].split(",")
        f[1] = "abc"
        ls[3] = ",".join(f)
        return ls
    _edit(_csv(ds_dir), fn)
    with pytest.raises(DatasetError, match=r"line 4, column 2 \(l_accel_y\): non-numeric value 'abc'"):
        load_dataset(ds_dir)


def test_nan_allowed_in_channels_only(ds_dir):
    def fn(ls):
        f = ls[3].split(",")
        f[0] = "NaN"
        ls[3] = ",".join(f)
        return ls
    _edit(_csv(ds_dir), fn)
    ds = load_dataset(ds_dir)
    assert np.isnan(ds.trials[0].x[0, 2])

    def fn2(ls):
        f = ls[4].split(",")
        f[-2] = "NaN"
        ls[4] = ",".join(f)
        return ls
    _edit(_csv(ds_dir), fn2)
    with pytest.raises(DatasetError, match=r"line 5, column 6 \(l_phase\): non-numeric value 'NaN'"):
        load_dataset(ds_dir)


def test_row_count(ds_dir):
    _edit(_csv(ds_dir, 1), lambda ls: ls[:-2])
    with pytest.raises(DatasetError, match=r"38 data rows but the index says samples = 40"):
        load_dataset(ds_dir)


def test_segments_checked(ds_dir):
    index = json.loads((ds_dir / "index.json").read_text())
    index["trials"][0]["segments"] = [{"start": 0, "end": 20, "activity": "walk", "ood": False},
                                      {"start": 25, "end": 40, "activity": "walk", "ood": False}]
    (ds_dir / "index.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError, match=r"gap before segment 1"):
        load_dataset(ds_dir)
    index["trials"][0]["segments"] = [{"start": 0, "end": 41, "activity": "walk", "ood": False}]
    (ds_dir / "index.json").write_text(json.dumps(index))
    with pytest.raises(DatasetError, match=r"runs past the end"):
        load_dataset(ds_dir)


def test_bad_index(tmp_path):
    with pytest.raises(DatasetError, match="no index.json"):
        load_dataset(tmp_path)
    (tmp_path / "index.json").write_text(json.dumps({"format": "other", "format_version": 1}))
    with pytest.raises(DatasetError, match="expected 'exogate-dataset'"):
        load_dataset(tmp_path)


def test_windowing(ds_dir):
    ds = load_dataset(ds_dir)
    assert window_ends(40, 10, 10).tolist() == [9, 19, 29, 39]
    assert window_ends(9, 10, 1).tolist() == []
    t = ds.trials[0]
    w = trial_windows(t, 10, np.array([9, 25]))
    np.testing.assert_array_equal(w[1], t.x[:, 16:26])
    win = make_windows(ds, 10, 3)
    assert len(win) == 2 * len(range(9, 40, 3))
    assert win.end[:3].tolist() == [9, 12, 15]
    np.testing.assert_allclose(win.l_phase[0], t.l_phase[9])


def test_scaler_population_std(rng):
    x = rng.normal(2.0, 3.0, (50, 3, 20)).astype(np.float32)
    x[:, 2] = 5.0
    m, s = fit_scaler(x)
    flat = x.transpose(1, 0, 2).reshape(3, -1).astype(np.float64)
    np.testing.assert_allclose(m, flat.mean(1), rtol=1e-12)
    np.testing.assert_allclose(s[:2], flat[:2].std(1, ddof=0), rtol=1e-10)
    assert s[2] == 1.0


def test_window_faults():
    lo, hi = np.array([-4.0, -4.0]), np.array([4.0, 4.0])
    x = np.random.default_rng(1).uniform(-1, 1, (5, 2, 10)).astype(np.float32)
    x[1, 0, 3] = 4.0  # at the rail: saturated
    x[2, 1, :] = 0.5  # frozen channel
    x[3, 0, 0] = np.nan
    x[4, 1, 9] = -5.0  # out of range
    assert window_faults(x, lo, hi).tolist() == [False, True, True, True, True]
