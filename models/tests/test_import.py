"""`exogate-train import`: real files in tmp dirs, read back with load_dataset; every error message."""

import gzip
import json
import re

import numpy as np
import pytest

from exogate_train.cli import main
from exogate_train.data import load_dataset, window_gaps
from exogate_train.importer import RecordingError, import_recordings, load_map


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def write_map(d, m, name="map.json"):
    return write(d / name, json.dumps(m))


CHANNELS = [
    {"column": "acc_mg", "name": "accel", "unit": "g", "min": -16, "max": 16, "scale": 0.001},
    {"column": "gyro", "unit": "deg/s", "min": -2000, "max": 2000},
]


def base_map(**kw):
    m = {"time": {"column": "t", "unit": "s"}, "channels": CHANNELS,
         "labels": {"column": "activity", "id": ["walk", "jog"]}, "subject": "p01"}
    m.update(kw)
    return m


def recording(n=40, rate=100.0, acts=None, t0=0.0, delim=",", drop=(), tfmt="{:.4f}"):
    acts = acts or ["walk"] * n
    lines = [delim.join(["t", "acc_mg", "gyro", "activity", "temperature"])]
    for i in range(n):
        if i in drop:
            continue
        lines.append(delim.join([tfmt.format(t0 + i / rate), str(100 * i - 1000), f"{0.5 * i:.1f}", acts[i], "21.5"]))
    return "\n".join(lines) + "\n"


def run(tmp_path, m, files, out="out", **kw):
    mp = m if not isinstance(m, dict) else write_map(tmp_path, m)
    return import_recordings(mp, files, tmp_path / out, **kw)


def err(tmp_path, m, files, **kw):
    with pytest.raises(RecordingError) as e:
        run(tmp_path, m, files, **kw)
    return str(e.value)


# ------------------------------------------------------------------------------------------ round trips


def test_roundtrip_seconds_scale_labels_and_index(tmp_path):
    acts = ["walk"] * 15 + ["stand"] * 10 + ["jog"] * 15
    rec = write(tmp_path / "rec" / "walk1.csv", recording(acts=acts))
    res = run(tmp_path, base_map(), [rec])
    ds = load_dataset(tmp_path / "out")
    assert res["sample_rate_hz"] == ds.sample_rate_hz == 100.0
    assert [(c.name, c.unit, c.min, c.max) for c in ds.channels] == [("accel", "g", -16, 16),
                                                                      ("gyro", "deg/s", -2000, 2000)]
    (t,) = ds.trials
    assert (t.subject, t.trial, t.samples, t.seq) == ("p01", "walk1", 40, None)
    np.testing.assert_array_equal(t.x[0], np.float32((100 * np.arange(40) - 1000) * 0.001))
    np.testing.assert_array_equal(t.x[1], np.float32(0.5 * np.arange(40)))
    assert list(t.activity) == acts
    assert t.ood.tolist() == [0] * 15 + [1] * 10 + [0] * 15  # stand is not in labels.id
    assert [(s.start, s.end, s.activity, s.ood) for s in t.segments] == [
        (0, 15, "walk", False), (15, 25, "stand", True), (25, 40, "jog", False)]
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    assert index["dataset_id"] == "import/out" and index["generator"]["name"] == "exogate-train import"
    assert index["generator"]["map"]["subject"] == "p01"
    assert index["trials"][0]["source"] == {"file": str(rec), "lines": [2, 41], "rate_hz": 100.0}
    head = (tmp_path / "out" / index["trials"][0]["file"]).read_text().splitlines()
    assert head[0] == "accel,gyro,activity,ood,l_phase,r_phase" and head[1] == "-1,0,walk,0,,"
    assert res["activities"] == {"jog": {"ood": False, "samples": 15}, "stand": {"ood": True, "samples": 10},
                                 "walk": {"ood": False, "samples": 15}}
    assert res["warnings"] == []


def test_tab_and_semicolon_with_decimal_comma_are_detected(tmp_path):
    tsv = write(tmp_path / "a.tsv", recording(delim="\t"))
    run(tmp_path, base_map(dataset_id="mine"), [tsv], out="tab")
    assert load_dataset(tmp_path / "tab").dataset_id == "mine"
    semi = recording(delim=";").replace(".", ",")
    run(tmp_path, base_map(decimal=","), [write(tmp_path / "b.csv", semi)], out="semi", dataset_id="cli-wins")
    a, b = load_dataset(tmp_path / "tab"), load_dataset(tmp_path / "semi")
    assert b.dataset_id == "cli-wins" and b.sample_rate_hz == 100.0
    np.testing.assert_array_equal(a.trials[0].x, b.trials[0].x)


def test_milliseconds_with_missing_samples_become_seq_gaps(tmp_path):
    # 50 Hz in milliseconds, samples 10-12 and 40 missing
    rec = write(tmp_path / "g.csv", recording(n=60, rate=0.05, drop=(10, 11, 12, 40), tfmt="{:.0f}")
                .replace("t,acc", "t_ms,acc"))
    assert rec.read_text().splitlines()[11].startswith("260,")
    res = run(tmp_path, base_map(time={"column": "t_ms", "unit": "ms"}), [rec])
    ds = load_dataset(tmp_path / "out")
    t = ds.trials[0]
    assert ds.sample_rate_hz == 50.0 and t.samples == 56 and res["missing_samples"] == 4
    expect = [i for i in range(60) if i not in (10, 11, 12, 40)]
    assert t.seq.tolist() == expect
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    assert index["trials"][0]["faults"] == [{"kind": "gap", "start": 10, "end": 10, "missing": 3},
                                            {"kind": "gap", "start": 37, "end": 37, "missing": 1}]
    assert window_gaps(t, 5, np.array([9, 13, 14, 40])).tolist() == [False, True, False, True]


def test_iso_datetimes_at_64_hz_rounded_to_the_millisecond(tmp_path):
    # Daphnet-like timestamps: 15.625 ms steps written to the millisecond (steps of 15 and 16 ms)
    lines = ["timestamp,acc_mg,gyro,activity,temperature"]
    for i in range(640):
        us = int(i * 15625 // 1000) * 1000
        ts = f"2024-05-01T10:00:{us // 1_000_000:02d}.{(us % 1_000_000) // 1000:03d}Z"
        lines.append(f"{ts},{i % 50},1.0,walk,20")
    rec = write(tmp_path / "iso.csv", "\n".join(lines) + "\n")
    res = run(tmp_path, base_map(time={"column": "timestamp", "unit": "datetime"}), [rec])
    assert res["sample_rate_hz"] == 64.0 and 63.99 < res["estimated_rate_hz"] < 64.01
    assert load_dataset(tmp_path / "out").trials[0].seq is None
    # naive "YYYY-MM-DD HH:MM:SS.fff" and a strptime format give the same
    naive = "\n".join([lines[0]] + [ln.replace("T", " ").replace("Z", "") for ln in lines[1:]]) + "\n"
    run(tmp_path, base_map(time={"column": "timestamp", "unit": "datetime"}), [write(tmp_path / "n.csv", naive)],
        out="naive")
    fmt = "\n".join([lines[0]] + [ln.replace("2024-05-01T", "01/05/2024 ").replace("Z", "") for ln in lines[1:]]) + "\n"
    run(tmp_path, base_map(time={"column": "timestamp", "unit": "datetime", "format": "%d/%m/%Y %H:%M:%S.%f"}),
        [write(tmp_path / "f.csv", fmt)], out="fmt")
    for d in ("naive", "fmt"):
        assert load_dataset(tmp_path / d).sample_rate_hz == 64.0


def test_fixed_rate_without_time_column_and_gzip_input(tmp_path):
    text = recording(n=30).replace("t,", "index,")
    p = tmp_path / "z.csv.gz"
    p.write_bytes(gzip.compress(text.encode()))
    m = base_map(rate_hz=25)
    del m["time"]
    run(tmp_path, m, [p])
    ds = load_dataset(tmp_path / "out")
    assert ds.sample_rate_hz == 25.0 and ds.trials[0].trial == "z" and ds.trials[0].samples == 30


def test_nan_values_bom_crlf_comments_and_rails(tmp_path):
    text = recording(n=20).splitlines()
    f = text[3].split(",")
    f[1] = "NaN"
    text[3] = ",".join(f)
    f = text[5].split(",")
    f[2] = ""
    text[5] = ",".join(f)
    f = text[6].split(",")
    f[1] = "16000"  # exactly at the rail after scaling: kept (saturation)
    text[6] = ",".join(f)
    body = "\ufeff# exported by the lab tool\r\n" + "\r\n".join(text) + "\r\n\r\n"
    rec = write(tmp_path / "n.csv", body)
    run(tmp_path, base_map(comment="#", nan_values=["NaN", ""]), [rec])
    x = load_dataset(tmp_path / "out").trials[0].x
    assert np.isnan(x[0, 2]) and np.isnan(x[1, 4]) and x[0, 5] == 16.0
    assert np.isfinite(x).sum() == 38


def test_ood_list_only(tmp_path):
    rec = write(tmp_path / "r.csv", recording(acts=["walk"] * 20 + ["stairs"] * 20))
    run(tmp_path, base_map(labels={"column": "activity", "ood": ["stand"]}), [rec])
    assert load_dataset(tmp_path / "out").trials[0].ood.tolist() == [0] * 40
    res = run(tmp_path, base_map(labels={"column": "activity", "ood": ["stairs"]}), [rec], out="o2")
    assert load_dataset(tmp_path / "o2").trials[0].ood.tolist() == [0] * 20 + [1] * 20
    assert res["warnings"] == []


def test_constant_activity_and_warning_for_unseen_listed_activity(tmp_path):
    rec = write(tmp_path / "r.csv", recording())
    res = run(tmp_path, base_map(labels={"activity": "treadmill_walk", "id": ["treadmill_walk", "jog"]}), [rec])
    t = load_dataset(tmp_path / "out").trials[0]
    assert set(t.activity) == {"treadmill_walk"} and t.ood.sum() == 0
    assert res["warnings"] == ["labels.id lists 'jog' but no imported sample has that activity"]


def test_ood_column_with_names_or_with_an_activity_column(tmp_path):
    text = recording(acts=["walk"] * 40).replace("temperature", "freeze").splitlines()
    text = [text[0]] + [ln.rsplit(",", 1)[0] + ("," + ("1" if 10 <= i < 20 else "0")) for i, ln in enumerate(text[1:])]
    rec = write(tmp_path / "f.csv", "\n".join(text) + "\n")
    run(tmp_path, base_map(labels={"ood_column": "freeze", "names": {"0": "gait", "1": "freeze"}}), [rec])
    t = load_dataset(tmp_path / "out").trials[0]
    assert t.ood.tolist() == [0] * 10 + [1] * 10 + [0] * 20
    assert list(t.activity[8:12]) == ["gait", "gait", "freeze", "freeze"]
    run(tmp_path, base_map(labels={"ood_column": "freeze", "column": "activity"}), [rec], out="o2")
    t2 = load_dataset(tmp_path / "o2").trials[0]
    assert set(t2.activity) == {"walk"} and t2.ood.tolist() == t.ood.tolist()
    run(tmp_path, base_map(labels={"ood_column": "freeze"}), [rec], out="o3")
    assert set(load_dataset(tmp_path / "o3").trials[0].activity) == {"id", "ood"}


def test_label_intervals_per_recording_template_and_directory(tmp_path):
    d = tmp_path / "recs"
    write(d / "a.csv", recording(acts=["?"] * 40))
    write(d / "b.csv", recording(acts=["?"] * 40, t0=100.0))
    write(d / "a.labels.csv", "start,end,activity\n0,0.15,walk\n0.15,0.25,stand\n0.25,1,jog\n")
    write(d / "b.labels.csv", "start,end,activity\n100,100.2,stand\n100.2,101,walk\n")
    m = base_map(labels={"intervals": {"file": "{stem}.labels.csv"}, "id": ["walk", "jog"], "ood": ["stand"]})
    res = run(tmp_path, m, [d])  # the directory: the label files are not recordings
    assert res["recordings"] == 2 and res["trials"] == 2
    ds = load_dataset(tmp_path / "out")
    a, b = ds.trials
    assert (a.trial, b.trial) == ("a", "b")
    assert [(s.start, s.end, s.activity, s.ood) for s in a.segments] == [
        (0, 15, "walk", False), (15, 25, "stand", True), (25, 40, "jog", False)]
    assert [(s.start, s.end, s.activity) for s in b.segments] == [(0, 20, "stand"), (20, 40, "walk")]


def test_label_intervals_one_file_with_a_recording_column_in_rows(tmp_path):
    m = base_map(rate_hz=100, labels={"intervals": {"file": "labels.tsv", "unit": "rows", "recording_column": "rec",
                                                    "unlabelled": "rest"}, "ood": ["rest", "stand"]})
    del m["time"]
    write(tmp_path / "labels.tsv", "rec\tstart\tend\tactivity\nr1\t0\t20\twalk\nr2.csv\t10\t40\tstand\n")
    r1 = write(tmp_path / "r1.csv", recording(acts=["x"] * 40))
    r2 = write(tmp_path / "r2.csv", recording(acts=["x"] * 40))
    run(tmp_path, m, [r1, r2])
    a, b = load_dataset(tmp_path / "out").trials
    assert [(s.start, s.end, s.activity, s.ood) for s in a.segments] == [(0, 20, "walk", False), (20, 40, "rest", True)]
    assert [(s.start, s.end, s.activity, s.ood) for s in b.segments] == [(0, 10, "rest", True), (10, 40, "stand", True)]


def test_subject_and_trial_from_columns_split_a_file(tmp_path):
    lines = ["pid;session;t;acc_mg;gyro;activity"]
    for k, (pid, ses) in enumerate([("p1", "s1"), ("p1", "s2"), ("p2", "s1")]):
        for i in range(10 + k):
            lines.append(f"{pid};{ses};{i * 0.02:.2f};{i};{k};walk")
    rec = write(tmp_path / "all.txt", "\n".join(lines) + "\n")
    res = run(tmp_path, base_map(subject={"column": "pid"}, trial={"column": "session"}), [rec])
    ds = load_dataset(tmp_path / "out")
    assert [(t.subject, t.trial, t.samples) for t in ds.trials] == [("p1", "s1", 10), ("p1", "s2", 11), ("p2", "s1", 12)]
    assert ds.sample_rate_hz == 50.0 and res["subjects"] == 2
    idx = json.loads((tmp_path / "out" / "index.json").read_text())
    assert [t["source"]["lines"] for t in idx["trials"]] == [[2, 11], [12, 22], [23, 34]]


def test_subject_and_trial_from_the_file_name(tmp_path):
    recs = [write(tmp_path / f"{s}_run{r}.csv", recording()) for s in ("P07", "P12") for r in (1, 2)]
    m = base_map(subject={"filename": r"^(?P<subject>P\d+)_"}, trial={"filename": r"run(\d+)$"})
    run(tmp_path, m, recs)
    assert [(t.subject, t.trial, t.file) for t in load_dataset(tmp_path / "out").trials] == [
        ("P07", "1", "P07_1.csv"), ("P07", "2", "P07_2.csv"), ("P12", "1", "P12_1.csv"), ("P12", "2", "P12_2.csv")]


def test_force_replaces_the_dataset(tmp_path):
    rec = write(tmp_path / "r.csv", recording())
    run(tmp_path, base_map(), [rec])
    msg = err(tmp_path, base_map(), [rec])
    assert msg == f"{tmp_path / 'out'}: the output directory is not empty (--force replaces the dataset in it)"
    run(tmp_path, base_map(subject="p02"), [rec], force=True)
    ds = load_dataset(tmp_path / "out")
    assert [t.subject for t in ds.trials] == ["p02"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["index.json", "p02_r.csv"]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    msg = err(tmp_path, base_map(), [rec], out="other", force=True)
    assert msg.endswith("other: not empty and holds no dataset (index.json): refusing to write into it")


def test_cli_import(tmp_path, capsys):
    rec = write(tmp_path / "r.csv", recording())
    mp = write_map(tmp_path, base_map())
    assert main(["import", "--map", str(mp), "--input", str(rec), "--out", str(tmp_path / "o"),
                 "--dataset-id", "lab/x"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["dataset_id"] == "lab/x" and out["trials"] == 1
    assert main(["import", "--map", str(mp), "--input", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "o2")]) == 2
    assert capsys.readouterr().err.strip() == f"exogate-train import: {tmp_path / 'nope.csv'}: no such file or directory"
    assert main(["import", "--map-help"]) == 0
    assert "Column map reference" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------ errors in recordings


def test_error_non_numeric_value(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("\n0.0300,-700,", "\n0.0300,1.2.3,"))
    assert err(tmp_path, base_map(), [rec]) == f"{rec}: line 5, column 2 (acc_mg): non-numeric value '1.2.3'"


def test_error_empty_cell_says_how_to_accept_it(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("\n0.0300,-700,1.5,", "\n0.0300,-700,,"))
    assert err(tmp_path, base_map(), [rec]) == (
        f"{rec}: line 5, column 3 (gyro): non-numeric value '' (empty cell; add \"\" to nan_values to read it "
        "as a dropped value)")


def test_error_value_outside_range_after_scale(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("\n0.0300,-700,", "\n0.0300,-16500,"))
    assert err(tmp_path, base_map(), [rec]) == (
        f"{rec}: line 5, column 2 (acc_mg): value '-16500' = -16.5 g after scale 0.001 and offset 0 is outside "
        "the valid range [-16, 16] g of channel 'accel'")
    rec.write_text(recording().replace("\n0.0300,-700,1.5,", "\n0.0300,-700,2500,"))
    assert err(tmp_path, base_map(), [rec]) == (
        f"{rec}: line 5, column 3 (gyro): value '2500' is outside the valid range [-2000, 2000] deg/s of channel 'gyro'")


def test_error_missing_column(tmp_path):
    rec = write(tmp_path / "r.csv", recording())
    m = base_map(channels=CHANNELS + [{"column": "mag_x", "unit": "uT", "min": -4900, "max": 4900}])
    assert err(tmp_path, m, [rec]) == (f"{rec}: line 1: missing column 'mag_x' (channels[2].column); the header "
                                       "has: t, acc_mg, gyro, activity, temperature")
    m = base_map(labels={"column": "task", "id": ["walk"]})
    assert "missing column 'task' (labels.column)" in err(tmp_path, m, [rec])
    assert "missing column 'pid' (subject.column)" in err(tmp_path, base_map(subject={"column": "pid"}), [rec])


def test_error_duplicate_mapped_column(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("temperature", "gyro"))
    assert err(tmp_path, base_map(), [rec]) == (f"{rec}: line 1: column 'gyro' (channels[1].column) appears twice "
                                                "(columns 3 and 5)")


def test_error_empty_file_and_header_only(tmp_path):
    e = write(tmp_path / "e.csv", "\n\n")
    assert err(tmp_path, base_map(), [e]) == f"{e}: empty file (no header line)"
    h = write(tmp_path / "h.csv", "t,acc_mg,gyro,activity\n")
    assert err(tmp_path, base_map(), [h]) == f"{h}: no data rows (header only, line 1)"


def test_error_ragged_row_and_empty_line(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("\n0.0300,-700,1.5,walk,21.5\n", "\n0.0300,-700,1.5,walk\n"))
    assert err(tmp_path, base_map(), [rec]) == (f"{rec}: line 5: ragged row: 4 fields, the header (line 1) has 5 "
                                                "(comma-delimited)")
    rec.write_text(recording().replace("\n0.0300,", "\n\n0.0300,"))
    assert err(tmp_path, base_map(), [rec]) == f"{rec}: line 5: empty line inside the data"


def test_error_delimiter_cannot_be_told(tmp_path):
    rec = write(tmp_path / "r.csv", "a,b;c;d,e\n1,2;3;4,5\n")
    assert err(tmp_path, base_map(), [rec]) == (f"{rec}: line 1: cannot tell the delimiter: the header has 2 commas "
                                                "and 2 semicolons; set \"delimiter\" in the map")


def test_error_not_utf8(tmp_path):
    rec = tmp_path / "r.csv"
    rec.write_bytes(b"t,acc_mg\n0,\xff\n")
    assert err(tmp_path, base_map(), [rec]) == f"{rec}: line 2: not UTF-8 text (byte 0xff)"


def test_error_unknown_activity_with_both_lists(tmp_path):
    rec = write(tmp_path / "r.csv", recording(acts=["walk"] * 30 + ["jump"] * 10))
    m = base_map(labels={"column": "activity", "id": ["walk"], "ood": ["stand"]})
    assert err(tmp_path, m, [rec]) == (
        f"{rec}: line 32, column 4 (activity): activity 'jump' is in neither labels.id (walk) nor labels.ood "
        f"(stand) of the map {tmp_path / 'map.json'}")


def test_error_bad_activity_text(tmp_path):
    rec = write(tmp_path / "r.csv", recording(acts=["walk"] * 5 + ['"walk, fast"'] + ["walk"] * 34))
    assert err(tmp_path, base_map(), [rec]) == (
        f"{rec}: line 7, column 4 (activity): activity 'walk, fast' holds a comma, a quote or a line break, which "
        "the dataset's CSV cannot hold")
    rec.write_text(recording(acts=["walk"] * 5 + [" "] + ["walk"] * 34))
    assert err(tmp_path, base_map(), [rec]) == f"{rec}: line 7, column 4 (activity): empty activity"


def test_error_bad_ood_value(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace(",21.5\n", ",0\n").replace("\n0.0100,-900,0.5,walk,0\n",
                                                                                   "\n0.0100,-900,0.5,walk,2\n"))
    m = base_map(labels={"ood_column": "temperature", "column": "activity"})
    assert err(tmp_path, m, [rec]) == f"{rec}: line 3, column 5 (temperature): '2' is not 0 or 1 (labels.ood_column)"


def test_error_time_not_a_time(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("\n0.0300,", "\n0:03,"))
    assert err(tmp_path, base_map(), [rec]) == f"{rec}: line 5, column 1 (t): '0:03' is not a number (unit s)"
    m = base_map(time={"column": "t", "unit": "datetime"})
    assert err(tmp_path, m, [rec]) == f"{rec}: line 2, column 1 (t): '0.0000' is not a date/time (ISO 8601)"


def test_error_time_does_not_increase(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("\n0.0300,", "\n0.0200,"))
    assert err(tmp_path, base_map(), [rec]) == (
        f"{rec}: line 5, column 1 (t): time '0.0200' is not after the previous row's '0.0200' (line 4): rows must be "
        "in time order, without repeated times")


def test_error_irregular_timing(tmp_path):
    rec = write(tmp_path / "r.csv", recording().replace("\n0.0300,", "\n0.0350,"))
    msg = err(tmp_path, base_map(), [rec])
    assert msg.startswith(
        f"{rec}: line 5, column 1 (t): irregular timing: the step from line 4 is 0.015 s = 1.500 sample periods "
        "(period 0.01 s, 100 Hz, estimated from the median step); only whole periods within +-0.25 are accepted")
    assert msg.endswith("2 of 39 steps are off: resample the recording, fix its time column, or raise time.tolerance "
                        "in the map")
    # the tolerance is below half a period (else a step could be read as two whole numbers of periods)
    m = base_map(time={"column": "t", "tolerance": 0.5})
    assert err(tmp_path, m, [rec]) == f"{tmp_path / 'map.json'}: time: 'tolerance' must be in (0, 0.5) sample periods, not 0.5"
    # jitter within the tolerance is accepted
    rec.write_text(recording().replace("\n0.0300,", "\n0.0320,"))
    run(tmp_path, base_map(), [rec])
    assert load_dataset(tmp_path / "out").sample_rate_hz == 100.0


def test_error_time_checked_against_rate_hz(tmp_path):
    rec = write(tmp_path / "r.csv", recording(rate=50.0))
    msg = err(tmp_path, base_map(rate_hz=70), [rec])
    assert msg.startswith(f"{rec}: line 3, column 1 (t): irregular timing: the step from line 2 is 0.02 s = 1.400 "
                          "sample periods (period 0.0142857 s, rate_hz 70 of the map)")
    # every step within the tolerance, but the rate is off: 39 steps of 0.02 s are 0.78 s, not 39 / 40 s
    assert err(tmp_path, base_map(rate_hz=40), [rec]) == (
        f"{rec}: lines 2-41: the time column (t) spans 0.78 s for 39 sample periods, i.e. 50 Hz, but the map's "
        "rate_hz is 40 (time.rate_tolerance 0.01)")
    run(tmp_path, base_map(rate_hz=50.2), [rec])  # within 1 %
    assert load_dataset(tmp_path / "out").sample_rate_hz == 50.2


def test_error_single_row_cannot_give_a_rate(tmp_path):
    rec = write(tmp_path / "r.csv", "t,acc_mg,gyro,activity\n0,1,2,walk\n")
    assert err(tmp_path, base_map(), [rec]) == (f"{rec}: line 2: one row only: the sample rate cannot be estimated "
                                                "from the time column (give rate_hz)")


def test_error_rates_differ_between_files(tmp_path):
    a = write(tmp_path / "a.csv", recording(rate=100.0))
    b = write(tmp_path / "b.csv", recording(n=60, rate=50.0))
    msg = err(tmp_path, base_map(), [a, b])
    assert re.fullmatch(re.escape(f"{a}: lines 2-41 (subject 'p01' trial 'a'): sample rate 100 Hz differs from the "
                                  "dataset's ") + r"6\d\.\d+" + re.escape(f" Hz (e.g. {b}: 50 Hz) by more than "
                                  "time.rate_tolerance 0.01; a dataset has one rate: import the recordings of each "
                                  "rate apart, or resample"), msg), msg


def test_error_duplicate_subject_trial(tmp_path):
    a = write(tmp_path / "x" / "r.csv", recording())
    b = write(tmp_path / "y" / "r.csv", recording())
    assert err(tmp_path, base_map(), [a, b]) == (
        f"{b}: lines 2-41: subject 'p01' trial 'r' is already imported from {a} lines 2-41; each subject/trial pair "
        "must be unique (see the map's 'trial')")


def test_error_file_name_does_not_match(tmp_path):
    rec = write(tmp_path / "session.csv", recording())
    m = base_map(subject={"filename": r"^P\d+"})
    assert err(tmp_path, m, [rec]) == f"{rec}: the file name 'session' does not match subject.filename '^P\\\\d+' of the map"


def test_error_inputs(tmp_path):
    (tmp_path / "empty").mkdir()
    assert err(tmp_path, base_map(), [tmp_path / "empty"]) == (
        f"{tmp_path / 'empty'}: no recordings in this directory (.csv, .tsv, .txt, optionally .gz)")
    assert err(tmp_path, base_map(), [tmp_path / "missing.csv"]) == f"{tmp_path / 'missing.csv'}: no such file or directory"


def test_error_intervals(tmp_path):
    rec = write(tmp_path / "a.csv", recording(acts=["?"] * 40))
    lab = tmp_path / "a.labels.csv"
    m = base_map(labels={"intervals": {"file": "{stem}.labels.csv"}, "id": ["walk"], "ood": ["stand"]})
    assert err(tmp_path, m, [rec]) == (f"{lab}: label interval file is missing (labels.intervals.file of the map "
                                       f"{tmp_path / 'map.json'}, for the recording {rec})")
    lab.write_text("start,end,activity\n0,0.2,walk\n0.2,0.3,stand\n")
    assert err(tmp_path, m, [rec]) == (
        f"{rec}: line 32: no label interval covers this sample (column 1 (t) = '0.3000'; 10 samples uncovered); "
        "intervals are [start, end): extend them, or set labels.intervals.unlabelled to an activity")
    lab.write_text("start,end,activity\n0,0.2,walk\n0.15,0.4,stand\n")
    assert err(tmp_path, m, [rec]) == (f"{lab}: line 3: label interval [0.15, 0.4) overlaps the interval of line 2 "
                                       "[0, 0.2)")
    lab.write_text("start,end,activity\n0,0.2,walk\n0.2,0.4,jump\n")
    assert err(tmp_path, m, [rec]) == (
        f"{lab}: line 3, column 3 (activity): activity 'jump' is in neither labels.id (walk) nor labels.ood (stand) "
        f"of the map {tmp_path / 'map.json'}")
    lab.write_text("start,end,activity\n0,0.2,walk\n0.4,0.2,stand\n")
    assert err(tmp_path, m, [rec]) == f"{lab}: line 3, column 2 (end): the interval's end '0.2' is not after its start '0.4'"
    lab.write_text("start,end,activity\n0,soon,walk\n")
    assert err(tmp_path, m, [rec]) == f"{lab}: line 2, column 2 (end): 'soon' is not a number (unit s)"
    lab.write_text("begin,end,activity\n0,1,walk\n")
    assert err(tmp_path, m, [rec]) == (f"{lab}: line 1: missing column 'start' (labels.intervals.start); the header "
                                       "has: begin, end, activity")
    lab.write_text("start,end,activity\n")
    assert err(tmp_path, m, [rec]) == f"{lab}: no label intervals (header only)"
    shared = write(tmp_path / "all.csv", "rec,start,end,activity\nother,0,1,walk\n")
    m2 = base_map(labels={"intervals": {"file": shared.name, "recording_column": "rec"}, "id": ["walk"]})
    assert err(tmp_path, m2, [rec]) == (f"{shared}: no label interval for the recording a.csv (column 'rec' holds "
                                        "neither 'a' nor 'a.csv')")


# ------------------------------------------------------------------------------------------ errors in the map


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(chanels=[]), "top level: unknown key 'chanels' (did you mean 'channels'?); known keys: channels, "
                                     "comment, condition, dataset_id, decimal, delimiter, labels, nan_values, rate_hz, "
                                     "subject, time, trial"),
    (lambda m: m["channels"][0].update(sacle=2), "channels[0]: unknown key 'sacle' (did you mean 'scale'?); known keys: "
                                                 "column, max, min, name, offset, scale, unit"),
    (lambda m: m["labels"].update(ids=["walk"]), "labels: unknown key 'ids' (did you mean 'id'?); known keys: activity, "
                                                 "column, id, intervals, names, ood, ood_column"),
    (lambda m: m["time"].update(units="ms"), "time: unknown key 'units' (did you mean 'unit'?); known keys: column, "
                                             "format, rate_tolerance, tolerance, unit"),
    (lambda m: m.update(subject={"col": "pid"}), "subject: unknown key 'col' (did you mean 'column'?); known keys: "
                                                 "column, filename"),
    (lambda m: m.pop("channels"), "top level: missing key 'channels'"),
    (lambda m: m.update(channels=[]), "channels: must be a non-empty list of channel objects"),
    (lambda m: m["channels"][0].pop("unit"), "channels[0]: missing key 'unit'"),
    (lambda m: m["channels"][1].update(min="low"), "channels[1]: 'min' must be a finite number, not 'low'"),
    (lambda m: m["channels"][1].update(min=3000), "channels[1]: 'min' 3000 is not below 'max' 2000"),
    (lambda m: m["channels"][1].update(scale=0), "channels[1]: 'scale' must not be 0"),
    (lambda m: m["channels"][1].update(name="ood"), "channels[1]: channel name 'ood' is reserved for the format's "
                                                    "label/seq columns (activity, l_phase, ood, r_phase, seq); give it "
                                                    "another 'name'"),
    (lambda m: m["channels"][1].update(name="accel"), "channels: channel name 'accel' appears twice"),
    (lambda m: m["channels"][1].update(name="a,b"), "channels[1]: channel name 'a,b' holds a comma, a quote, a line "
                                                    "break or outer spaces"),
    (lambda m: m.pop("time"), "top level: give 'time' (a time column) or 'rate_hz' (a fixed sample rate)"),
    (lambda m: m["time"].update(unit="minutes"), "time: 'unit' 'minutes' is not one of s, ms, us, ns, datetime"),
    (lambda m: m["time"].update(format="%H"), "time: 'format' applies to unit 'datetime' only"),
    (lambda m: m.update(rate_hz=-5), "top level: 'rate_hz' must be positive, not -5"),
    (lambda m: m.update(delimiter="|"), "top level: 'delimiter' must be \"auto\", \",\", \"\\t\" or \";\", not '|'"),
    (lambda m: m.update(decimal=",", delimiter=","), "top level: 'decimal' \",\" needs another delimiter than the comma"),
    (lambda m: m.update(condition={"speed": [1, 2]}), "condition: 'speed' must be a string, number or bool, not [1, 2]"),
    (lambda m: m.pop("labels"), "top level: missing key 'labels' (labels.column, labels.activity, labels.intervals or "
                                "labels.ood_column)"),
    (lambda m: m["labels"].pop("id"), "labels: say which activities are ID or OOD: 'id' (list), 'ood' (list) or "
                                      "'ood_column'"),
    (lambda m: m["labels"].update(ood=["walk"]), "labels: activity 'walk' is in both 'id' and 'ood'"),
    (lambda m: m["labels"].update(id="walk"), "labels: 'id' must be a non-empty list of activity names, not 'walk'"),
    (lambda m: m["labels"].update(activity="walk"), "labels: give one source of the activity, not column and activity"),
    (lambda m: m["labels"].update(ood_column="fog"), "labels: give the ID/OOD label once: 'ood_column' or the "
                                                     "'id'/'ood' lists, not both"),
    (lambda m: m.update(labels={"id": ["walk"]}), "labels: give the activity: 'column', 'activity' or 'intervals' "
                                                  "(or an 'ood_column')"),
    (lambda m: m.update(labels={"ood_column": "fog", "names": {"0": "gait"}}),
     "labels: 'names' must be {\"0\": ID_ACTIVITY, \"1\": OOD_ACTIVITY}, not {'0': 'gait'}"),
    (lambda m: m.update(labels={"intervals": {"file": "l.csv", "unit": "minutes"}, "id": ["walk"]}),
     "labels.intervals: 'unit' 'minutes' is not one of s, ms, us, ns, rows (the time column's unit is 's')"),
    (lambda m: m.update(labels={"intervals": {"fil": "l.csv"}, "id": ["walk"]}),
     "labels.intervals: unknown key 'fil' (did you mean 'file'?); known keys: activity, delimiter, end, file, format, "
     "recording_column, start, unit, unlabelled"),
    (lambda m: m.pop("subject"), "top level: missing key 'subject': give a name (\"subject\": \"s01\"), "
                                 "{\"column\": NAME} or {\"filename\": REGEX}"),
    (lambda m: m.update(subject="s,1"), "subject: subject 's,1' holds a comma, a quote or a line break, which the "
                                        "dataset's CSV cannot hold"),
    (lambda m: m.update(trial={"filename": "(unclosed"}), "trial.filename: not a valid regular expression: missing ), "
                                                          "unterminated subpattern at position 0"),
    (lambda m: m.update(subject={"column": "a", "filename": "b"}), "subject: give exactly one of 'column' or 'filename'"),
])
def test_map_errors(tmp_path, edit, message):
    m = json.loads(json.dumps(base_map()))
    edit(m)
    p = write_map(tmp_path, m)
    with pytest.raises(RecordingError) as e:
        load_map(p)
    assert str(e.value) == f"{p}: {message}"


def test_map_not_json_or_missing(tmp_path):
    p = write(tmp_path / "map.json", '{"channels": [\n  {"column": "a",}\n]}')
    with pytest.raises(RecordingError) as e:
        load_map(p)
    assert str(e.value) == f"{p}: line 2, column 18: not valid JSON: Expecting property name enclosed in double quotes"
    with pytest.raises(RecordingError, match=r"nope.json: cannot read the column map: No such file or directory"):
        load_map(tmp_path / "nope.json")
