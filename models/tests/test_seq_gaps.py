"""The optional `seq` column (server/data/README.md): read, validated, and windows across a gap
refused (evaluation) or left out (training), as the gate treats a sequence gap as a sensor fault."""

from __future__ import annotations

import numpy as np
import pytest

from exogate_train import testdata
from exogate_train.data import DatasetError, load_dataset, make_windows, window_ends, window_gaps


def add_seq(path, jump_at: int | None, jump: int = 50, bad: str | None = None):
    lines = path.read_text().splitlines()
    out = [lines[0] + ",seq"]
    for i, line in enumerate(lines[1:]):
        seq = i + (jump if jump_at is not None and i >= jump_at else 0)
        out.append(f"{line},{bad if bad is not None and i == 10 else seq}")
    path.write_text("\n".join(out) + "\n")


def test_seq_column_loads_and_gap_windows_are_refused(tmp_path):
    d = testdata.write_dataset(tmp_path / "ds", subjects=1, trials_per_subject=1, samples=700)
    f = next(d.glob("*.csv"))
    add_seq(f, jump_at=300)
    ds = load_dataset(d)
    t = ds.trials[0]
    assert t.seq is not None and t.seq[299] == 299 and t.seq[300] == 350
    ends = window_ends(t.samples, 175, 1)
    gaps = window_gaps(t, 175, ends)
    # Windows ending at rows 300..473 hold rows on both sides of the jump (299 and 300).
    spans = ends[gaps]
    assert spans.min() == 300 and spans.max() == 473 and len(spans) == 174
    w = make_windows(ds, 175, 1)
    assert len(w) == len(ends) - 174
    assert not np.isin(w.end, spans).any()


def test_seq_without_gaps_changes_nothing(tmp_path):
    d = testdata.write_dataset(tmp_path / "ds", subjects=1, trials_per_subject=1, samples=400)
    add_seq(next(d.glob("*.csv")), jump_at=None)
    ds = load_dataset(d)
    assert not window_gaps(ds.trials[0], 175, window_ends(400, 175, 5)).any()


@pytest.mark.parametrize("bad,msg", [("x", "not a sample counter"), ("0", "does not increase")])
def test_bad_seq_values_name_line_and_column(tmp_path, bad, msg):
    d = testdata.write_dataset(tmp_path / "ds", subjects=1, trials_per_subject=1, samples=100)
    add_seq(next(d.glob("*.csv")), jump_at=None, bad=bad)
    with pytest.raises(DatasetError, match=rf"line 12, column \d+ \(seq\): .*{msg}"):
        load_dataset(d)
