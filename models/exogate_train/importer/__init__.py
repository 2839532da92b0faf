"""`exogate-train import`: a user's plain CSV/TSV recordings -> an exogate dataset.

The output is the format of server/data/README.md (index.json + one CSV per trial), read by
`exogate_train.data.load_dataset` and by the Rust reader (`exo_data::Dataset`). The import is
driven by a *column map*, a JSON file (reference below, and `exogate-train import --map-help`).
Every error names the file and, where it applies, the line (1-based, physical lines of the file)
and the column (1-based, with its header name); errors in the map name the map file and the key.

Column map reference
--------------------

Top level (unknown keys are an error):

- ``channels`` (required): list of channel objects, in the order of the dataset's channels:
  ``column`` (header name in the recording, required), ``name`` (channel name in the dataset,
  default: the column), ``unit`` (required), ``min`` / ``max`` (required: the sensor's rails, in the
  dataset's unit, i.e. after scaling), ``scale`` (default 1) and ``offset`` (default 0): the value
  written is ``raw * scale + offset`` (e.g. ``"scale": 0.001`` for mg -> g). A value outside
  [min, max] after scaling is an error; a value at a rail is kept (saturation).
- ``time``: ``{"column": NAME, "unit": "s" | "ms" | "us" | "ns" | "datetime", "format": STRPTIME,
  "tolerance": 0.25, "rate_tolerance": 0.01}``. ``datetime`` parses ISO 8601 strings
  (``2024-05-01T10:00:00.125``, ``1970-01-01 00:04:40.015``, with or without a time zone; naive
  times are taken as UTC) or, with ``format``, any ``strptime`` format. The sample period is
  estimated from the median step, refined as the mean of the steps within ``tolerance`` periods of
  it. Every step must then be a whole number k >= 1 of periods within ``tolerance`` periods;
  k > 1 means k - 1 samples are missing, written as the format's ``seq`` column (and a ``gap``
  entry in the trial's ``faults``). A step that is not (or a time that does not increase) is an
  error naming the line. Each trial's rate must agree with the others' within ``rate_tolerance``
  (relative); the dataset's rate is the samples-weighted mean, taken as the whole number of Hz
  when within 0.01 % of one (millisecond timestamps cannot tell 64.0002 Hz from 64 Hz), else
  rounded to 6 significant digits.
- ``rate_hz``: the sample rate. Without ``time``: rows are consecutive samples at this rate. With
  ``time``: the nominal rate the time column is checked against (no estimate). One of the two is
  required.
- ``labels`` (required): where each sample's activity and ID/OOD label come from. The activity,
  one of: ``column`` (a column holding the activity name per row), ``activity`` (one activity for
  every row), ``intervals`` (a second CSV of start / end / activity, below); or none of them with
  ``ood_column`` (then the activity is ``names[value]``, default ``{"0": "id", "1": "ood"}``).
  The ID/OOD label, one of: ``id`` (list of ID activities: every other activity is OOD), ``ood``
  (list of OOD activities: every other is ID), both (every activity must be in one of them: an
  activity in neither is an error), or ``ood_column`` (a column of 0/1, also true/false). Listed
  activities that no recording holds are reported as warnings.
- ``labels.intervals``: ``{"file": PATH, "start": "start", "end": "end", "activity": "activity",
  "unit": ..., "format": STRPTIME, "recording_column": NAME, "unlabelled": "error" | ACTIVITY,
  "delimiter": "auto"}``. Each row labels the samples with start <= t < end. ``unit`` defaults to
  the time column's unit, and the times are on the time column's clock (same values); without a
  time column ``"s"`` counts from the file's first data row (row / rate_hz) and ``"rows"`` are
  0-based data rows of the recording. ``file`` is relative to the map's directory; with
  ``{stem}`` (the recording's name without extensions) or ``{name}`` it is a template relative to
  each recording's directory. With ``recording_column`` one file labels several recordings (that
  column holds the recording's stem or file name). Intervals of one recording must not overlap;
  samples outside every interval are an error unless ``unlabelled`` names their activity.
- ``subject`` (required) and ``trial`` (default: the file name's stem): a string (the same for all
  rows), ``{"column": NAME}`` (from a column: each run of rows with the same subject and trial is
  one trial) or ``{"filename": REGEX}`` (``re.search`` on the file's stem; the named group
  ``subject`` / ``trial`` if present, else group 1, else the whole match). A subject/trial pair
  that occurs twice is an error.
- ``delimiter``: ``"auto"`` (default: the most frequent of comma, tab, semicolon in the header
  line), ``","``, ``"\\t"`` or ``";"``. ``decimal``: ``"."`` (default) or ``","``. ``comment``: a
  prefix of lines to skip (e.g. ``"#"``). ``nan_values``: strings read as a dropped value (NaN) in
  channel columns (default ``["NaN", "nan"]``; add ``""`` to accept empty cells).
- ``condition``: a free-form object (string, number or bool values) copied to every trial.
- ``dataset_id``: the dataset's id (``--dataset-id`` wins).

Columns of the recording the map does not name are ignored. Input files: ``.csv``, ``.tsv``,
``.txt`` (optionally ``.gz``; gzip is recognised by its magic bytes); a directory stands for
every such file in it (sorted, not recursive), except the interval files the map names.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..data import LABEL_COLUMNS, SEQ_COLUMN, DatasetError, load_dataset

from .mapfile import (
    RECORDING_SUFFIXES,
    RecordingError,
    IdMap,
    ColumnMap,
    _check_label_text,
    load_map,
    parse_map,
)
from .table import (
    Table,
    stem_of,
    read_table,
    _float,
    _parse_time,
    _time_desc,
    _snap_rate,
    infer_timing,
)


class _Labeller:
    def __init__(self, cmap: ColumnMap):
        self.cmap = cmap
        self.lab = cmap.labels
        self.seen: set[str] = set()
        self._interval_cache: dict[Path, Table] = {}

    def classify(self, activity: str, where: str) -> int:
        """ood (0/1) of an activity by the map's id/ood lists; where: the place the activity comes from.
        With an ood_column (no lists) the label comes from that column: 0 here, replaced by the caller."""
        lab = self.lab
        self.seen.add(activity)
        if lab.id is None and lab.ood is None:
            return 0
        if lab.id is not None and lab.ood is not None:
            if activity in lab.id:
                return 0
            if activity in lab.ood:
                return 1
            raise RecordingError(
                f"{where}: activity {activity!r} is in neither labels.id ({', '.join(lab.id)}) nor labels.ood "
                f"({', '.join(lab.ood)}) of the map {self.cmap.path}")
        if lab.id is not None:
            return 0 if activity in lab.id else 1
        return 1 if activity in lab.ood else 0

    def warnings(self) -> list[str]:
        out = []
        for key in ("id", "ood"):
            for a in getattr(self.lab, key) or []:
                if a not in self.seen:
                    out.append(f"labels.{key} lists {a!r} but no imported sample has that activity")
        return out

    def interval_file(self, rec: Path) -> Path:
        iv = self.lab.intervals
        if "{stem}" in iv.file or "{name}" in iv.file:
            return rec.parent / iv.file.format(stem=stem_of(rec), name=rec.name)
        return self.cmap.path.parent / iv.file

    def intervals_for(self, rec: Path):
        """[(start, end, activity, ood, where)] sorted by start, on the recording's clock (seconds, or rows)."""
        iv = self.lab.intervals
        p = self.interval_file(rec)
        if p not in self._interval_cache:
            if not p.is_file():
                raise RecordingError(f"{p}: label interval file is missing (labels.intervals.file of the map "
                                     f"{self.cmap.path}, for the recording {rec})")
            self._interval_cache[p] = read_table(p, iv.delimiter, self.cmap.comment, self.cmap.decimal)
        tb = self._interval_cache[p]
        if not tb.rows:
            raise RecordingError(f"{p}: no label intervals (header only)")
        cs = tb.col(iv.start, "labels.intervals.start")
        ce = tb.col(iv.end, "labels.intervals.end")
        ca = tb.col(iv.activity, "labels.intervals.activity")
        cr = tb.col(iv.recording_column, "labels.intervals.recording_column") if iv.recording_column else None
        out = []
        for r in range(len(tb.rows)):
            row = tb.rows[r]
            if cr is not None and row[cr] not in (stem_of(rec), rec.name):
                continue
            se = []
            for c in (cs, ce):
                try:
                    if iv.unit == "rows":
                        if not re.fullmatch(r"\d+", row[c]):
                            raise ValueError
                        se.append(float(int(row[c])))
                    else:
                        se.append(_parse_time(row[c], iv.unit, iv.format, self.cmap.decimal))
                except ValueError:
                    want = "a row number (0-based)" if iv.unit == "rows" else _time_desc(iv.unit, iv.format)
                    raise RecordingError(f"{tb.where(r, c)}: {row[c]!r} is not {want}") from None
            if not se[0] < se[1]:
                raise RecordingError(f"{tb.where(r, ce)}: the interval's end {row[ce]!r} is not after its "
                                     f"start {row[cs]!r}")
            act = row[ca]
            _check_label_text(act, lambda s: RecordingError(f"{tb.where(r, ca)}: {s}"))
            ood = self.classify(act, tb.where(r, ca))
            out.append((se[0], se[1], act, ood, f"{p}: line {tb.lines[r]}", tb.lines[r]))
        if not out:
            raise RecordingError(f"{p}: no label interval for the recording {rec.name} (column "
                                 f"{iv.recording_column!r} holds neither {stem_of(rec)!r} nor {rec.name!r})")
        out.sort(key=lambda x: x[0])
        for a, b in zip(out, out[1:]):
            if b[0] < a[1]:
                raise RecordingError(f"{b[4]}: label interval [{b[0]:.6g}, {b[1]:.6g}) overlaps the interval of "
                                     f"line {a[5]} [{a[0]:.6g}, {a[1]:.6g})")
        return out

    def apply_intervals(self, rec: Path, table: Table, t: np.ndarray, rows: list[int], t_col: int | None):
        ivs = self.intervals_for(rec)
        starts = np.array([v[0] for v in ivs])
        ends = np.array([v[1] for v in ivs])
        idx = np.searchsorted(starts, t, side="right") - 1
        covered = (idx >= 0) & (t < ends[np.maximum(idx, 0)])
        n = len(t)
        act = np.empty(n, dtype=object)
        ood = np.empty(n, dtype=np.int8)
        if not covered.all():
            iv = self.lab.intervals
            if iv.unlabelled == "error":
                i = int(np.flatnonzero(~covered)[0])
                at = f"column {t_col + 1} ({table.header[t_col]}) = {table.rows[rows[i]][t_col]!r}" if t_col is not None \
                    else f"t = {t[i]:.6g} {'rows' if iv.unit == 'rows' else 's'} from the first row"
                raise RecordingError(
                    f"{table.path}: line {table.lines[rows[i]]}: no label interval covers this sample ({at}; "
                    f"{int((~covered).sum())} samples uncovered); intervals are [start, end): extend them, or set "
                    "labels.intervals.unlabelled to an activity")
            un_ood = self.classify(iv.unlabelled, f"{self.cmap.path}: labels.intervals.unlabelled")
            act[~covered] = iv.unlabelled
            ood[~covered] = un_ood
        for j in np.unique(idx[covered]):
            m = covered & (idx == j)
            act[m] = ivs[j][2]
            ood[m] = ivs[j][3]
        return act, ood


# ---------------------------------------------------------------------------------------------
# the import


@dataclass
class ImportedTrial:
    subject: str
    trial: str
    source: Path
    lines: tuple[int, int]
    x: np.ndarray  # float64 [T, C]
    activity: np.ndarray
    ood: np.ndarray
    seq: np.ndarray | None
    gaps: list
    period: float | None


def _ident(idm: IdMap, table: Table, rows: list[int], col: int | None, rec: Path) -> list[str]:
    if idm.kind == "const":
        return [idm.value] * len(rows)
    if idm.kind == "column":
        out = []
        for r in rows:
            v = table.rows[r][col]
            _check_label_text(v, lambda s: RecordingError(f"{table.where(r, col)}: {s}"), what=idm.key)
            out.append(v)
        return out
    stem = stem_of(rec)
    mt = re.search(idm.value, stem)
    if not mt:
        raise RecordingError(f"{rec}: the file name {stem!r} does not match {idm.key}.filename {idm.value!r} "
                             "of the map")
    if idm.key in mt.re.groupindex:
        v = mt.group(idm.key)
    elif mt.re.groups:
        v = mt.group(1)
    else:
        v = mt.group(0)
    if not v:
        raise RecordingError(f"{rec}: {idm.key}.filename {idm.value!r} gives an empty {idm.key} for {stem!r}")
    _check_label_text(v, lambda s: RecordingError(f"{rec}: {idm.key}.filename: {s}"), what=idm.key)
    return [v] * len(rows)


def read_recording(rec: Path, cmap: ColumnMap, labeller: _Labeller) -> list[ImportedTrial]:
    table = read_table(rec, cmap.delimiter, cmap.comment, cmap.decimal)
    if not table.rows:
        raise RecordingError(f"{rec}: no data rows (header only, line {table.header_line})")
    ch_cols = [table.col(c.column, f"channels[{i}].column") for i, c in enumerate(cmap.channels)]
    t_col = table.col(cmap.time.column, "time.column") if cmap.time else None
    lab = cmap.labels
    a_col = table.col(lab.column, "labels.column") if lab.column else None
    o_col = table.col(lab.ood_column, "labels.ood_column") if lab.ood_column else None
    s_col = table.col(cmap.subject.value, "subject.column") if cmap.subject.kind == "column" else None
    tr_col = table.col(cmap.trial.value, "trial.column") if cmap.trial.kind == "column" else None
    n = len(table.rows)
    all_rows = list(range(n))
    subj = _ident(cmap.subject, table, all_rows, s_col, rec)
    tri = _ident(cmap.trial, table, all_rows, tr_col, rec)
    # channels (all rows: errors come in file order)
    x = np.empty((n, len(cmap.channels)))
    nan_values = set(cmap.nan_values)
    for j, (c, ci) in enumerate(zip(cmap.channels, ch_cols)):
        lo, hi = c.min, c.max
        for r in all_rows:
            s = table.rows[r][ci]
            if s in nan_values:
                x[r, j] = math.nan
                continue
            try:
                v = _float(s, cmap.decimal)
            except ValueError:
                hint = " (empty cell; add \"\" to nan_values to read it as a dropped value)" if s == "" else ""
                raise RecordingError(f"{table.where(r, ci)}: non-numeric value {s!r}{hint}") from None
            v = v * c.scale + c.offset
            if not lo <= v <= hi:
                after = f" = {v:.6g} {c.unit} after scale {c.scale:g} and offset {c.offset:g}" \
                    if (c.scale != 1 or c.offset != 0) else ""
                raise RecordingError(f"{table.where(r, ci)}: value {s!r}{after} is outside the valid range "
                                     f"[{lo:g}, {hi:g}] {c.unit} of channel {c.name!r}")
            x[r, j] = v
    # time
    t_all = None
    if t_col is not None:
        t_all = np.empty(n)
        for r in all_rows:
            try:
                t_all[r] = _parse_time(table.rows[r][t_col], cmap.time.unit, cmap.time.format, cmap.decimal)
            except (ValueError, OverflowError):
                raise RecordingError(f"{table.where(r, t_col)}: {table.rows[r][t_col]!r} is not "
                                     f"{_time_desc(cmap.time.unit, cmap.time.format)}") from None
    # labels, row by row for the column sources
    act_all = np.empty(n, dtype=object)
    ood_all = np.zeros(n, dtype=np.int8)
    if a_col is not None:
        for r in all_rows:
            a = table.rows[r][a_col]
            _check_label_text(a, lambda s: RecordingError(f"{table.where(r, a_col)}: {s}"))
            act_all[r] = a
    elif lab.activity is not None:
        act_all[:] = lab.activity
    if o_col is not None:
        for r in all_rows:
            v = table.rows[r][o_col].lower()
            if v in ("0", "0.0", "false"):
                ood_all[r] = 0
            elif v in ("1", "1.0", "true"):
                ood_all[r] = 1
            else:
                raise RecordingError(f"{table.where(r, o_col)}: {table.rows[r][o_col]!r} is not 0 or 1 "
                                     "(labels.ood_column)")
        if a_col is None and lab.intervals is None and lab.activity is None:
            act_all[:] = np.where(ood_all == 1, lab.names["1"], lab.names["0"])
            for v in np.unique(ood_all):
                labeller.seen.add(lab.names[str(int(v))])
    elif a_col is not None:
        cache: dict[str, int] = {}
        for r in all_rows:
            a = act_all[r]
            if a not in cache:
                cache[a] = labeller.classify(a, table.where(r, a_col))
            ood_all[r] = cache[a]
    elif lab.activity is not None:
        ood_all[:] = labeller.classify(lab.activity, f"{cmap.path}: labels.activity")
    # groups: runs of the same (subject, trial)
    out = []
    start = 0
    for i in range(1, n + 1):
        if i < n and subj[i] == subj[start] and tri[i] == tri[start]:
            continue
        rows = list(range(start, i))
        t = t_all[start:i] if t_all is not None else None
        period, seq, gaps = None, None, []
        if t is not None:
            period, seq, gaps = infer_timing(t, table, rows, t_col, cmap.time, cmap.rate_hz)
        act, ood = act_all[start:i].copy(), ood_all[start:i].copy()
        if lab.intervals is not None:
            iv = lab.intervals
            if iv.unit == "rows":
                tt = np.arange(start, i, dtype=float)  # data rows of the file, 0-based
            elif t is not None:
                tt = t  # the time column's clock, in seconds
            else:
                tt = np.arange(start, i, dtype=float) / cmap.rate_hz  # seconds from the file's first data row
            a2, o2 = labeller.apply_intervals(rec, table, tt, rows,
                                              t_col if (t is not None and iv.unit != "rows") else None)
            act = a2
            if o_col is None:
                ood = o2
        out.append(ImportedTrial(subj[start], tri[start], rec, (table.lines[start], table.lines[i - 1]),
                                 x[start:i], act, ood, seq, gaps, period))
        start = i
    return out


def collect_inputs(inputs: list[str | Path], cmap: ColumnMap) -> list[Path]:
    files: list[Path] = []
    for p in map(Path, inputs):
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and
                           any(f.name.endswith(s) or f.name.endswith(s + ".gz") for s in RECORDING_SUFFIXES))
            if cmap.labels.intervals is not None:
                lab = _Labeller(cmap)
                label_files = {lab.interval_file(f).resolve() for f in found}
                found = [f for f in found if f.resolve() not in label_files]
            if not found:
                raise RecordingError(f"{p}: no recordings in this directory ({', '.join(RECORDING_SUFFIXES)}, "
                                     "optionally .gz)")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise RecordingError(f"{p}: no such file or directory")
    seen = set()
    out = []
    for f in files:
        if f.resolve() not in seen:
            seen.add(f.resolve())
            out.append(f)
    return out


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", s).strip("._") or "x"


def _fmt(v: float) -> str:
    if v != v:
        return "NaN"
    s = format(v, ".9g")
    return "0" if s == "-0" else s


def _segments(act: np.ndarray, ood: np.ndarray) -> list[dict]:
    segs = []
    s = 0
    for i in range(1, len(act) + 1):
        if i == len(act) or act[i] != act[s] or ood[i] != ood[s]:
            segs.append({"start": s, "end": i, "activity": str(act[s]), "ood": bool(ood[s])})
            s = i
    return segs


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise RecordingError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise RecordingError(f"{out}: the output directory is not empty (--force replaces the dataset in it)")
        idx = out / "index.json"
        if not idx.is_file():
            raise RecordingError(f"{out}: not empty and holds no dataset (index.json): refusing to write into it")
        try:
            old = json.loads(idx.read_text(encoding="utf-8"))
            files = [t["file"] for t in old.get("trials", [])]
        except (ValueError, TypeError, KeyError, AttributeError):
            files = []
        for f in files:
            p = out / f
            if isinstance(f, str) and ".." not in Path(f).parts and p.is_file():
                p.unlink()
        idx.unlink()
    out.mkdir(parents=True, exist_ok=True)


def import_recordings(cmap: ColumnMap | str | Path, inputs: list[str | Path], out: str | Path,
                      dataset_id: str | None = None, force: bool = False, extra: dict | None = None) -> dict:
    """Import recordings into the dataset directory `out`; returns a summary (also the import record).

    `extra`: more top-level keys for index.json (kept and ignored by the readers)."""
    if not isinstance(cmap, ColumnMap):
        cmap = load_map(cmap)
    out = Path(out)
    files = collect_inputs(inputs, cmap)
    if not files:
        raise RecordingError("no input recordings")
    labeller = _Labeller(cmap)
    trials: list[ImportedTrial] = []
    seen: dict[tuple[str, str], ImportedTrial] = {}
    for f in files:
        for tr in read_recording(f, cmap, labeller):
            key = (tr.subject, tr.trial)
            if key in seen:
                o = seen[key]
                raise RecordingError(
                    f"{tr.source}: lines {tr.lines[0]}-{tr.lines[1]}: subject {tr.subject!r} trial {tr.trial!r} is "
                    f"already imported from {o.source} lines {o.lines[0]}-{o.lines[1]}; each subject/trial pair "
                    "must be unique (see the map's 'trial')")
            seen[key] = tr
            trials.append(tr)
    # the dataset's rate
    raw_rate = None
    if cmap.rate_hz is not None:
        rate = cmap.rate_hz
    else:
        periods = np.array([t.period for t in trials])
        weights = np.array([len(t.x) for t in trials], dtype=float)
        raw_rate = float(1.0 / np.average(periods, weights=weights))
        rate = _snap_rate(raw_rate)
        tol = cmap.time.rate_tolerance
        for t in trials:
            if abs(1.0 / t.period - raw_rate) > tol * raw_rate:
                ref = max(trials, key=lambda u: len(u.x))
                raise RecordingError(
                    f"{t.source}: lines {t.lines[0]}-{t.lines[1]} (subject {t.subject!r} trial {t.trial!r}): sample "
                    f"rate {1.0 / t.period:.6g} Hz differs from the dataset's {raw_rate:.6g} Hz (e.g. {ref.source}: "
                    f"{1.0 / ref.period:.6g} Hz) by more than time.rate_tolerance {tol:g}; a dataset has one rate: "
                    "import the recordings of each rate apart, or resample")
    _prepare_out(out, force)
    names_used: set[str] = set()
    index_trials = []
    ch_names = [c.name for c in cmap.channels]
    for tr in trials:
        base = f"{_safe(tr.subject)}_{_safe(tr.trial)}"
        name, k = base + ".csv", 2
        while name in names_used:
            name, k = f"{base}-{k}.csv", k + 1
        names_used.add(name)
        header = ch_names + list(LABEL_COLUMNS) + ([SEQ_COLUMN] if tr.seq is not None else [])
        lines = [",".join(header)]
        for i in range(len(tr.x)):
            fields = [_fmt(v) for v in tr.x[i]] + [str(tr.activity[i]), str(int(tr.ood[i])), "", ""]
            if tr.seq is not None:
                fields.append(str(int(tr.seq[i])))
            lines.append(",".join(fields))
        (out / name).write_text("\n".join(lines) + "\n", encoding="utf-8")
        tj = {"file": name, "subject": tr.subject, "trial": tr.trial, "samples": len(tr.x),
              "condition": dict(cmap.condition), "segments": _segments(tr.activity, tr.ood)}
        if tr.gaps:
            tj["faults"] = [{"kind": "gap", "start": r, "end": r, "missing": m} for r, m in tr.gaps]
        tj["source"] = {"file": str(tr.source), "lines": [tr.lines[0], tr.lines[1]]}
        if tr.period is not None:
            tj["source"]["rate_hz"] = round(1.0 / tr.period, 6)
        index_trials.append(tj)
    ds_id = dataset_id or cmap.dataset_id or f"import/{out.name}"
    index = {
        "format": "exogate-dataset", "format_version": 1, "dataset_id": ds_id, "sample_rate_hz": float(rate),
        "channels": [{"name": c.name, "unit": c.unit, "min": c.min, "max": c.max} for c in cmap.channels],
        "trials": index_trials,
        "generator": {"name": "exogate-train import", "version": __version__, "map_file": str(cmap.path),
                      "map": cmap.raw, **({"estimated_rate_hz": round(raw_rate, 6)} if raw_rate else {})},
    }
    for k, v in (extra or {}).items():
        if k in index:
            raise ValueError(f"extra index key {k!r} clashes with a key of the format")
        index[k] = v
    (out / "index.json").write_text(json.dumps(index, indent=1) + "\n", encoding="utf-8")
    try:
        ds = load_dataset(out)  # the reader's own checks, as a last word
    except DatasetError as e:  # pragma: no cover - a bug of this writer
        raise RecordingError(f"{out}: the written dataset does not read back: {e}") from e
    acts: dict[str, dict] = {}
    for tr in trials:
        for seg in _segments(tr.activity, tr.ood):
            d = acts.setdefault(seg["activity"], {"ood": seg["ood"], "samples": 0})
            d["samples"] += seg["end"] - seg["start"]
    return {"dataset": str(out), "dataset_id": ds_id, "sample_rate_hz": float(rate),
            **({"estimated_rate_hz": round(raw_rate, 6)} if raw_rate else {}),
            "channels": ch_names, "recordings": len(files), "trials": len(trials),
            "subjects": len(ds.subjects), "samples": int(sum(len(t.x) for t in trials)),
            "missing_samples": int(sum(m for t in trials for _, m in t.gaps)),
            "activities": dict(sorted(acts.items())), "warnings": labeller.warnings()}
