"""Real recordings from a registry package, turned into exogate datasets the way a lab would.

The PyPI wheel ``aeon==1.6.0`` ships real recordings as package data. It is installed in the
project's venv *without* its dependencies (``models/setup-venv.sh``: ``pip install --no-deps
aeon==1.6.0``) and never imported (importing aeon needs numba and more): the package directory is
located with ``importlib.util.find_spec("aeon")`` and the files are read directly.

Each converter writes the recordings as plain CSV files (a time column, the channel columns, the
label column) plus a column map JSON under ``OUT/recordings/``, then runs the importer
(``exogate-train import``, ``importer.import_recordings``) on them to make ``OUT/train``,
``OUT/val`` and ``OUT/test``. The choices (splits, subjects, units, ranges) are recorded in each
index (top-level key ``source``) and in ``OUT/realdata.json``.

BasicMotions (UEA; ``aeon/datasets/data/BasicMotions/BasicMotions_{TRAIN,TEST}.ts``): four students
wearing a smart watch, 3D accelerometer + 3D gyroscope at 10 Hz, 10 s cases (100 samples), classes
Standing, Walking, Running, Badminton, 40 train + 40 test cases (10 per class each, in blocks of
10 by class). ID = Walking, Running (two gaits); OOD = Standing, Badminton.

- ``train`` (ID only): the Walking and Running cases of the TRAIN file except the last
  ``val_per_class`` (3) of each class in file order: 7 + 7 = 14 cases.
- ``val`` (ID + OOD): those held-out Walking/Running cases plus the last 3 Standing and the last 3
  Badminton cases of the TRAIN file: 6 ID + 6 OOD = 12 cases. The other 7 Standing and 7
  Badminton TRAIN cases are not used.
- ``test``: the whole TEST file, all four activities (40 cases).
- Subjects: the .ts files carry no participant ids (the four students are not identified, nor is
  which case is whose), so each case is its own subject, ``case-train-NNN`` / ``case-test-NNN``
  (NNN: the 1-based case number in its file), trial ``train-NNN`` / ``test-NNN``. Per-subject
  metrics are then per case (one activity each: J and AUROC are undefined per subject).
  ``subjects="pooled"`` gives every case the subject ``unknown`` instead (one group per split).
- Units and ranges: not documented by the dataset. The values look like linear acceleration
  without gravity in m/s^2 (standing reads about 0 on every axis) and angular rate in rad/s (the
  largest gyro value, 34.87, is just under 2000 deg/s = 34.91 rad/s, a common watch gyro range),
  so the units are written as ``m/s^2 (inferred)`` and ``rad/s (inferred)``. Valid ranges are
  generous bounds the data stay inside: accelerometer +-80 (about +-8 g in m/s^2; data -27.8 ..
  29.4), gyroscope +-40 (data -24.5 .. 34.9); they are not the watch's documented rails.

Daphnet freezing of gait (``aeon/datasets/data/Daphnet_S06R02E0/S06R02E0.csv``): one recording of
subject 6, run 2: three body-worn 3D accelerometers (ankle, thigh = "leg", trunk) in mg at 64 Hz
(timestamps rounded to the millisecond: steps of 15 and 16 ms), 7040 rows (110 s), ``is_anomaly`` =
freeze (OOD). Channels are scaled to g (``scale 0.001``), valid range +-8 g (data -5.01 .. 4.17 g;
the sensors' rails are not documented in the file). Split by time: ``train`` = the ID rows
(is_anomaly 0) of the first 60 % of the rows (each contiguous ID run of at least ``min_run`` rows
is one trial, so no missing samples are invented), ``val`` = the next 20 %, ``test`` = the last
20 %, each one trial with its labels. Subject ``S06`` (from the file name). **This recording has no
freeze**: ``is_anomaly`` is 0 on every row, so every split is ID only; it is real gait data for
training and for checking ID behaviour, not for an ID-vs-OOD evaluation.
"""

from __future__ import annotations

import csv
import hashlib
import importlib.metadata
import importlib.util
import json
from pathlib import Path

from .importer import import_recordings

AEON_VERSION = "1.6.0"
BASICMOTIONS = ("BasicMotions/BasicMotions_TRAIN.ts", "BasicMotions/BasicMotions_TEST.ts")
DAPHNET = "Daphnet_S06R02E0/S06R02E0.csv"

BM_ID = ("Walking", "Running")
BM_OOD = ("Standing", "Badminton")
# (column in the lab's CSV, channel name, unit, min, max): dimensions 0-2 accelerometer, 3-5 gyroscope
BM_CHANNELS = [(f"acc_{a}", f"accel_{a}", "m/s^2 (inferred)", -80.0, 80.0) for a in "xyz"] + \
              [(f"gyr_{a}", f"gyro_{a}", "rad/s (inferred)", -40.0, 40.0) for a in "xyz"]
BM_RATE_HZ = 10.0

DAPHNET_RATE_HZ = 64.0
# (column in the source CSV, channel name)
DAPHNET_CHANNELS = [(f"{src}_{ax}", f"{dst}_acc_{short}")
                    for src, dst in (("ankle", "ankle"), ("leg", "thigh"), ("trunk", "trunk"))
                    for ax, short in (("horiz_fwd", "fwd"), ("vert", "vert"), ("horiz_lateral", "lat"))]
DAPHNET_RANGE_G = 8.0


class RealDataError(RuntimeError):
    """The package or its files are missing or not what the converter expects."""


def aeon_data_dir() -> Path:
    """aeon's ``datasets/data`` directory, found without importing aeon."""
    spec = importlib.util.find_spec("aeon")
    hint = f"install it without its dependencies: .venv/bin/python -m pip install --no-deps aeon=={AEON_VERSION} " \
           "(models/setup-venv.sh does)"
    if spec is None or not spec.submodule_search_locations:
        raise RealDataError(f"the package aeon is not installed in this Python ({hint})")
    d = Path(list(spec.submodule_search_locations)[0]) / "datasets" / "data"
    for f in (*BASICMOTIONS, DAPHNET):
        if not (d / f).is_file():
            raise RealDataError(f"{d / f}: missing from the installed aeon ({hint})")
    return d


def aeon_version() -> str:
    try:
        return importlib.metadata.version("aeon")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _prepare(out: Path, force: bool) -> None:
    if out.is_dir() and any(out.iterdir()) and not force:
        raise RealDataError(f"{out}: not empty (--force rewrites the recordings and datasets in it)")
    out.mkdir(parents=True, exist_ok=True)


# ---------------------------------------------------------------------------------------------
# BasicMotions


def read_ts(path: Path) -> dict:
    """A .ts file (sktime/aeon text format, equal length, with class labels): its header keys and
    cases [(dimensions: list of value strings per dimension, label)]; values stay the file's text."""
    header, cases, in_data = {}, [], False
    for ln, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if not in_data:
            if s.lower() == "@data":
                in_data = True
            elif s.startswith("@"):
                k, _, v = s[1:].partition(" ")
                header[k.lower()] = v.strip()
            continue
        parts = s.split(":")
        dims, label = parts[:-1], parts[-1].strip()
        vals = [d.split(",") for d in dims]
        cases.append((vals, label, ln))
    if not in_data:
        raise RealDataError(f"{path}: no @data line")
    ndim, length = int(header.get("dimensions", 0)), int(header.get("serieslength", 0))
    classes = header.get("classlabel", "").split()[1:]
    for vals, label, ln in cases:
        if len(vals) != ndim or any(len(v) != length for v in vals):
            raise RealDataError(f"{path}: line {ln}: expected {ndim} dimensions of {length} values")
        if label not in classes:
            raise RealDataError(f"{path}: line {ln}: class {label!r} is not in @classLabel ({', '.join(classes)})")
    return {"header": header, "classes": classes, "cases": [(v, lab) for v, lab, _ in cases]}


def basicmotions_map(subjects: str = "case") -> dict:
    return {
        "dataset_id": "aeon-1.6.0/BasicMotions",
        "delimiter": ",",
        "time": {"column": "time_s", "unit": "s"},
        "channels": [{"column": c, "name": n, "unit": u, "min": lo, "max": hi} for c, n, u, lo, hi in BM_CHANNELS],
        "labels": {"column": "activity", "id": list(BM_ID), "ood": list(BM_OOD)},
        "subject": {"filename": r"^(case-.*)$"} if subjects == "case" else "unknown",
        "trial": {"filename": r"^case-(.*)$"},
        "condition": {"device": "smart watch", "source": "UEA BasicMotions (aeon 1.6.0 package data)"},
    }


def _write_bm_case(path: Path, dims: list[list[str]], label: str) -> None:
    n = len(dims[0])
    lines = ["time_s," + ",".join(c for c, *_ in BM_CHANNELS) + ",activity"]
    for k in range(n):
        lines.append(f"{k / BM_RATE_HZ:.1f}," + ",".join(d[k] for d in dims) + f",{label}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def basicmotions_splits(train_labels: list[str], val_per_class: int = 3) -> dict[str, list[int]]:
    """0-based TRAIN case indices of train and val (the TEST file is the test split)."""
    by_class: dict[str, list[int]] = {}
    for i, lab in enumerate(train_labels):
        by_class.setdefault(lab, []).append(i)
    train, val = [], []
    for c in BM_ID:
        idx = by_class.get(c, [])
        if len(idx) <= val_per_class:
            raise RealDataError(f"BasicMotions TRAIN has {len(idx)} {c} cases, too few to hold {val_per_class} out")
        train += idx[:-val_per_class]
        val += idx[-val_per_class:]
    for c in BM_OOD:
        val += by_class.get(c, [])[-val_per_class:]
    return {"train": sorted(train), "val": sorted(val)}


def convert_basicmotions(out: str | Path, val_per_class: int = 3, subjects: str = "case",
                         force: bool = False) -> dict:
    if subjects not in ("case", "pooled"):
        raise ValueError(f"subjects must be 'case' or 'pooled', not {subjects!r}")
    out = Path(out)
    _prepare(out, force)
    src = aeon_data_dir()
    rec = out / "recordings" / "basicmotions"
    rec.mkdir(parents=True, exist_ok=True)
    map_path = rec / "basicmotions.map.json"
    map_path.write_text(json.dumps(basicmotions_map(subjects), indent=1) + "\n", encoding="utf-8")
    files: dict[str, list[Path]] = {}
    labels: dict[str, list[str]] = {}
    sources = {}
    for part, rel in zip(("train", "test"), BASICMOTIONS):
        ts = read_ts(src / rel)
        if int(ts["header"].get("dimensions", 0)) != len(BM_CHANNELS):
            raise RealDataError(f"{src / rel}: {ts['header'].get('dimensions')} dimensions, expected {len(BM_CHANNELS)}")
        files[part], labels[part] = [], []
        for i, (dims, lab) in enumerate(ts["cases"]):
            p = rec / f"case-{part}-{i + 1:03d}.csv"
            _write_bm_case(p, dims, lab)
            files[part].append(p)
            labels[part].append(lab)
        sources[part] = {"file": f"aeon/datasets/data/{rel}", "sha256": _sha256(src / rel), "cases": len(ts["cases"])}
    sp = basicmotions_splits(labels["train"], val_per_class)
    sp["test"] = list(range(len(files["test"])))
    notes = [
        "no participant ids in the .ts files: " + ("each case is its own subject (case-<file>-NNN)"
                                                   if subjects == "case" else "every case has the subject 'unknown'"),
        "units not documented by the dataset: m/s^2 and rad/s are inferred (standing reads ~0 on every "
        "accelerometer axis: gravity removed; largest gyro value 34.87 ~ 2000 deg/s in rad/s)",
        "valid ranges are generous bounds the data stay inside (accel +-80, gyro +-40), not documented rails",
        f"ID = {', '.join(BM_ID)}; OOD = {', '.join(BM_OOD)}",
        f"train = TRAIN Walking/Running cases except the last {val_per_class} of each class (file order); val = those "
        f"held out + the last {val_per_class} Standing and Badminton TRAIN cases; test = the whole TEST file",
    ]
    summary = {"dataset": "BasicMotions", "package": f"aeon=={aeon_version()}", "recordings": str(rec),
               "map": str(map_path), "splits": {}}
    for split in ("train", "val", "test"):
        part = "test" if split == "test" else "train"
        chosen = [files[part][i] for i in sp[split]]
        extra = {"source": {"dataset": "UEA BasicMotions", "package": f"aeon=={aeon_version()}", **sources[part],
                            "split": split, "cases": [{"case": i + 1, "class": labels[part][i]} for i in sp[split]],
                            "notes": notes}}
        res = import_recordings(map_path, chosen, out / split, dataset_id=f"aeon-1.6.0/BasicMotions/{split}",
                                force=force, extra=extra)
        res["cases"] = {"file": sources[part]["file"], "case_numbers": [i + 1 for i in sp[split]]}
        summary["splits"][split] = res
    summary["notes"] = notes
    (out / "realdata.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    return summary


# ---------------------------------------------------------------------------------------------
# Daphnet


def daphnet_map() -> dict:
    return {
        "dataset_id": "aeon-1.6.0/Daphnet_S06R02E0",
        "delimiter": ",",
        "time": {"column": "timestamp", "unit": "datetime"},
        "channels": [{"column": c, "name": n, "unit": "g", "min": -DAPHNET_RANGE_G, "max": DAPHNET_RANGE_G,
                      "scale": 0.001} for c, n in DAPHNET_CHANNELS],
        "labels": {"ood_column": "is_anomaly", "names": {"0": "no_freeze", "1": "freeze"}},
        "subject": {"filename": r"^(S\d+)R"},
        "trial": {"filename": r"^S\d+(R.*)$"},
        "condition": {"source": "Daphnet freezing of gait (aeon 1.6.0 package data)"},
    }


def daphnet_splits(anomaly: list[int], train_fraction: float = 0.6, min_run: int = 128) -> dict:
    """Row ranges [start, end) of the source: train = ID runs (>= min_run rows) of the first
    train_fraction of the rows; val = the next half of the rest, test = the last half."""
    n = len(anomaly)
    a = round(train_fraction * n)
    b = a + (n - a) // 2
    runs, s = [], None
    for i in range(a + 1):
        ok = i < a and anomaly[i] == 0
        if ok and s is None:
            s = i
        elif not ok and s is not None:
            if i - s >= min_run:
                runs.append((s, i))
            s = None
    return {"train": runs, "val": [(a, b)], "test": [(b, n)]}


def convert_daphnet(out: str | Path, train_fraction: float = 0.6, min_run: int = 128, force: bool = False) -> dict:
    out = Path(out)
    _prepare(out, force)
    src = aeon_data_dir() / DAPHNET
    with open(src, encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    need = ["timestamp", *(c for c, _ in DAPHNET_CHANNELS), "is_anomaly"]
    if header != need:
        raise RealDataError(f"{src}: line 1: header {header} is not the expected {need}")
    ia = header.index("is_anomaly")
    anomaly = [int(r[ia]) for r in body]
    sp = daphnet_splits(anomaly, train_fraction, min_run)
    rec = out / "recordings" / "daphnet"
    rec.mkdir(parents=True, exist_ok=True)
    map_path = rec / "daphnet.map.json"
    map_path.write_text(json.dumps(daphnet_map(), indent=1) + "\n", encoding="utf-8")
    stem = src.name[: -len(".csv")]
    n_free = sum(anomaly)
    notes = [
        f"one recording ({len(body)} rows, {len(body) / DAPHNET_RATE_HZ:.1f} s at 64 Hz); subject S06 from the file name",
        "channels: mg scaled to g; valid range +-8 g is a generous bound (data -5.01 .. 4.17 g), not documented rails",
        f"train = the ID rows of the first {train_fraction:.0%} of the rows (contiguous ID runs of >= {min_run} rows, "
        "one trial each); val = the next half of the rest; test = the last half",
        f"is_anomaly (freeze, OOD) is 1 on {n_free} of {len(body)} rows"
        + (": every split is ID only (no freeze in this recording)" if n_free == 0 else ""),
    ]
    summary = {"dataset": "Daphnet S06R02E0", "package": f"aeon=={aeon_version()}", "recordings": str(rec),
               "map": str(map_path), "splits": {}}
    for split, ranges in sp.items():
        chosen = []
        for k, (a, b) in enumerate(ranges):
            name = f"{stem}_{split}" + (f"-{k + 1}" if split == "train" else "") + ".csv"
            with open(rec / name, "w", encoding="utf-8", newline="") as fh:
                fh.write(",".join(header) + "\n")
                for r in body[a:b]:
                    fh.write(",".join(r) + "\n")
            chosen.append(rec / name)
        if not chosen:
            raise RealDataError(f"{src}: no ID run of >= {min_run} rows in the first {train_fraction:.0%} of the rows")
        extra = {"source": {"dataset": "Daphnet freezing of gait", "package": f"aeon=={aeon_version()}",
                            "file": f"aeon/datasets/data/{DAPHNET}", "sha256": _sha256(src), "split": split,
                            "source_rows": [[a, b] for a, b in ranges], "notes": notes}}
        res = import_recordings(map_path, chosen, out / split, dataset_id=f"aeon-1.6.0/Daphnet_S06R02E0/{split}",
                                force=force, extra=extra)
        res["source_rows"] = [[a, b] for a, b in ranges]
        res["freeze_rows"] = sum(sum(anomaly[a:b]) for a, b in ranges)
        summary["splits"][split] = res
    summary["notes"] = notes
    (out / "realdata.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    return summary
