"""`exogate-train import`: a user's plain CSV/TSV recordings -> an exogate dataset.

The output is the format of clients/exo-data/README.md (index.json + one CSV per trial), read by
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

import csv
import datetime as _dt
import difflib
import gzip
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .data import LABEL_COLUMNS, SEQ_COLUMN, DatasetError, load_dataset

RECORDING_SUFFIXES = (".csv", ".tsv", ".txt")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "datetime": None}
DELIMITERS = {",": "comma", "\t": "tab", ";": "semicolon"}
RESERVED = set(LABEL_COLUMNS) | {SEQ_COLUMN}


class RecordingError(ValueError):
    """A recording or a column map that cannot be imported; the message names file, line, column."""


# ---------------------------------------------------------------------------------------------
# the column map


@dataclass
class ChannelMap:
    column: str
    name: str
    unit: str
    min: float
    max: float
    scale: float = 1.0
    offset: float = 0.0


@dataclass
class TimeMap:
    column: str
    unit: str = "s"
    format: str | None = None
    tolerance: float = 0.25
    rate_tolerance: float = 0.01


@dataclass
class IdMap:
    kind: str  # "const" | "column" | "filename"
    value: str
    key: str  # "subject" | "trial"


@dataclass
class IntervalsMap:
    file: str
    start: str = "start"
    end: str = "end"
    activity: str = "activity"
    unit: str | None = None
    format: str | None = None
    recording_column: str | None = None
    unlabelled: str = "error"
    delimiter: str = "auto"


@dataclass
class LabelMap:
    column: str | None = None
    activity: str | None = None
    intervals: IntervalsMap | None = None
    ood_column: str | None = None
    names: dict = field(default_factory=lambda: {"0": "id", "1": "ood"})
    id: list | None = None
    ood: list | None = None


@dataclass
class ColumnMap:
    path: Path
    raw: dict
    channels: list[ChannelMap]
    labels: LabelMap
    subject: IdMap
    trial: IdMap
    time: TimeMap | None = None
    rate_hz: float | None = None
    delimiter: str = "auto"
    decimal: str = "."
    comment: str | None = None
    nan_values: tuple = ("NaN", "nan")
    condition: dict = field(default_factory=dict)
    dataset_id: str | None = None


TOP_KEYS = {"channels", "time", "rate_hz", "labels", "subject", "trial", "delimiter", "decimal", "comment",
            "nan_values", "condition", "dataset_id"}
CHANNEL_KEYS = {"column", "name", "unit", "min", "max", "scale", "offset"}
TIME_KEYS = {"column", "unit", "format", "tolerance", "rate_tolerance"}
LABEL_KEYS = {"column", "activity", "intervals", "ood_column", "names", "id", "ood"}
INTERVAL_KEYS = {"file", "start", "end", "activity", "unit", "format", "recording_column", "unlabelled", "delimiter"}
ID_KEYS = {"column", "filename"}


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class _MapReader:
    def __init__(self, path: Path):
        self.path = path

    def err(self, where: str, msg: str) -> RecordingError:
        return RecordingError(f"{self.path}: {where}: {msg}")

    def keys(self, obj, allowed: set, where: str) -> None:
        if not isinstance(obj, dict):
            raise self.err(where, f"must be a JSON object, not {type(obj).__name__}")
        for k in obj:
            if k not in allowed:
                close = difflib.get_close_matches(k, sorted(allowed), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise self.err(where, f"unknown key {k!r}{hint}; known keys: {', '.join(sorted(allowed))}")

    def str_(self, obj: dict, key: str, where: str, required: bool = False, default=None):
        if key not in obj:
            if required:
                raise self.err(where, f"missing key {key!r}")
            return default
        v = obj[key]
        if not isinstance(v, str) or not v:
            raise self.err(where, f"{key!r} must be a non-empty string, not {v!r}")
        return v

    def num(self, obj: dict, key: str, where: str, required: bool = False, default=None):
        if key not in obj:
            if required:
                raise self.err(where, f"missing key {key!r}")
            return default
        v = obj[key]
        if not _is_num(v):
            raise self.err(where, f"{key!r} must be a finite number, not {v!r}")
        return float(v)

    def name_list(self, obj: dict, key: str, where: str):
        if key not in obj:
            return None
        v = obj[key]
        if not isinstance(v, list) or not v or not all(isinstance(a, str) and a.strip() for a in v):
            raise self.err(where, f"{key!r} must be a non-empty list of activity names, not {v!r}")
        return [a.strip() for a in v]

    def ident(self, obj, key: str, default: IdMap | None) -> IdMap:
        if key not in obj:
            if default is None:
                raise self.err("top level", f"missing key {key!r}: give a name (\"{key}\": \"s01\"), "
                                            f"{{\"column\": NAME}} or {{\"filename\": REGEX}}")
            return default
        v = obj[key]
        if isinstance(v, str):
            _check_label_text(v, lambda m: self.err(key, m), what=key)
            return IdMap("const", v.strip(), key)
        self.keys(v, ID_KEYS, key)
        if len(v) != 1:
            raise self.err(key, "give exactly one of 'column' or 'filename'")
        (kind, val), = v.items()
        if not isinstance(val, str) or not val:
            raise self.err(key, f"{kind!r} must be a non-empty string, not {val!r}")
        if kind == "filename":
            try:
                re.compile(val)
            except re.error as e:
                raise self.err(f"{key}.filename", f"not a valid regular expression: {e}") from None
        return IdMap(kind, val, key)


def _check_label_text(s: str, err, what: str = "activity") -> None:
    """A label value the format can hold: non-empty, no comma, quote or line break."""
    if not s.strip():
        raise err(f"empty {what}")
    if any(c in s for c in ',"\n\r'):
        raise err(f"{what} {s!r} holds a comma, a quote or a line break, which the dataset's CSV cannot hold")


def load_map(path: str | Path) -> ColumnMap:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise RecordingError(f"{path}: cannot read the column map: {e.strerror or e}") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise RecordingError(f"{path}: line {e.lineno}, column {e.colno}: not valid JSON: {e.msg}") from None
    return parse_map(raw, path)


def parse_map(raw: dict, path: Path) -> ColumnMap:
    m = _MapReader(path)
    m.keys(raw, TOP_KEYS, "top level")
    # channels
    chans_raw = raw.get("channels")
    if chans_raw is None:
        raise m.err("top level", "missing key 'channels'")
    if not isinstance(chans_raw, list) or not chans_raw:
        raise m.err("channels", "must be a non-empty list of channel objects")
    chans: list[ChannelMap] = []
    for i, c in enumerate(chans_raw):
        w = f"channels[{i}]"
        m.keys(c, CHANNEL_KEYS, w)
        col = m.str_(c, "column", w, required=True)
        name = m.str_(c, "name", w, default=col).strip()
        if name in RESERVED:
            raise m.err(w, f"channel name {name!r} is reserved for the format's label/seq columns "
                           f"({', '.join(sorted(RESERVED))}); give it another 'name'")
        if any(ch in name for ch in ',"\n\r') or name != name.strip():
            raise m.err(w, f"channel name {name!r} holds a comma, a quote, a line break or outer spaces")
        unit = m.str_(c, "unit", w, required=True)
        lo = m.num(c, "min", w, required=True)
        hi = m.num(c, "max", w, required=True)
        if not lo < hi:
            raise m.err(w, f"'min' {lo:g} is not below 'max' {hi:g}")
        scale = m.num(c, "scale", w, default=1.0)
        if scale == 0:
            raise m.err(w, "'scale' must not be 0")
        chans.append(ChannelMap(col, name, unit, lo, hi, scale, m.num(c, "offset", w, default=0.0)))
    names = [c.name for c in chans]
    dup = [n for n in names if names.count(n) > 1]
    if dup:
        raise m.err("channels", f"channel name {dup[0]!r} appears twice")
    # time / rate
    time = None
    if "time" in raw:
        t = raw["time"]
        if isinstance(t, str):
            t = {"column": t}
        m.keys(t, TIME_KEYS, "time")
        unit = m.str_(t, "unit", "time", default="s")
        if unit not in TIME_UNITS:
            raise m.err("time", f"'unit' {unit!r} is not one of {', '.join(TIME_UNITS)}")
        time = TimeMap(m.str_(t, "column", "time", required=True), unit, m.str_(t, "format", "time"),
                       m.num(t, "tolerance", "time", default=0.25), m.num(t, "rate_tolerance", "time", default=0.01))
        if time.format and unit != "datetime":
            raise m.err("time", "'format' applies to unit 'datetime' only")
        if not 0 < time.tolerance < 0.5:
            raise m.err("time", f"'tolerance' must be in (0, 0.5) sample periods, not {time.tolerance:g}")
        if not 0 < time.rate_tolerance < 1:
            raise m.err("time", f"'rate_tolerance' must be in (0, 1), not {time.rate_tolerance:g}")
    rate = m.num(raw, "rate_hz", "top level")
    if rate is not None and not rate > 0:
        raise m.err("top level", f"'rate_hz' must be positive, not {rate:g}")
    if time is None and rate is None:
        raise m.err("top level", "give 'time' (a time column) or 'rate_hz' (a fixed sample rate)")
    # delimiter etc.
    delim = raw.get("delimiter", "auto")
    if delim not in ("auto", *DELIMITERS):
        raise m.err("top level", f"'delimiter' must be \"auto\", \",\", \"\\t\" or \";\", not {delim!r}")
    decimal = raw.get("decimal", ".")
    if decimal not in (".", ","):
        raise m.err("top level", f"'decimal' must be \".\" or \",\", not {decimal!r}")
    if decimal == "," and delim == ",":
        raise m.err("top level", "'decimal' \",\" needs another delimiter than the comma")
    comment = m.str_(raw, "comment", "top level")
    nan_values = raw.get("nan_values", ["NaN", "nan"])
    if not isinstance(nan_values, list) or not all(isinstance(s, str) for s in nan_values):
        raise m.err("top level", f"'nan_values' must be a list of strings, not {nan_values!r}")
    cond = raw.get("condition", {})
    if not isinstance(cond, dict):
        raise m.err("condition", f"must be a JSON object, not {type(cond).__name__}")
    for k, v in cond.items():
        if not isinstance(v, (str, int, float, bool)):
            raise m.err("condition", f"{k!r} must be a string, number or bool, not {v!r}")
    # labels
    if "labels" not in raw:
        raise m.err("top level", "missing key 'labels' (labels.column, labels.activity, labels.intervals "
                                 "or labels.ood_column)")
    lr = raw["labels"]
    m.keys(lr, LABEL_KEYS, "labels")
    lab = LabelMap(column=m.str_(lr, "column", "labels"), activity=m.str_(lr, "activity", "labels"),
                   ood_column=m.str_(lr, "ood_column", "labels"),
                   id=m.name_list(lr, "id", "labels"), ood=m.name_list(lr, "ood", "labels"))
    if lab.activity is not None:
        _check_label_text(lab.activity, lambda s: m.err("labels.activity", s))
    if "intervals" in lr:
        ir = lr["intervals"]
        if isinstance(ir, str):
            ir = {"file": ir}
        m.keys(ir, INTERVAL_KEYS, "labels.intervals")
        w = "labels.intervals"
        iv = IntervalsMap(file=m.str_(ir, "file", w, required=True), start=m.str_(ir, "start", w, default="start"),
                          end=m.str_(ir, "end", w, default="end"), activity=m.str_(ir, "activity", w, default="activity"),
                          unit=m.str_(ir, "unit", w), format=m.str_(ir, "format", w),
                          recording_column=m.str_(ir, "recording_column", w),
                          unlabelled=m.str_(ir, "unlabelled", w, default="error"),
                          delimiter=ir.get("delimiter", "auto"))
        if iv.delimiter not in ("auto", *DELIMITERS):
            raise m.err(w, f"'delimiter' must be \"auto\", \",\", \"\\t\" or \";\", not {iv.delimiter!r}")
        if iv.unit is None:
            iv.unit = time.unit if time else "s"
        if time is None:
            allowed_units = ["s", "ms", "us", "ns", "rows"]
        elif time.unit == "datetime":
            allowed_units = ["datetime", "rows"]
        else:
            allowed_units = ["s", "ms", "us", "ns", "rows"]
        if iv.unit not in allowed_units:
            raise m.err(w, f"'unit' {iv.unit!r} is not one of {', '.join(allowed_units)}"
                        + (" (without a time column)" if time is None else f" (the time column's unit is {time.unit!r})"))
        if iv.unit == "datetime" and iv.format is None and time is not None:
            iv.format = time.format
        if iv.unlabelled != "error":
            _check_label_text(iv.unlabelled, lambda s: m.err("labels.intervals.unlabelled", s))
        lab.intervals = iv
    sources = [k for k in ("column", "activity", "intervals") if lr.get(k) is not None]
    if len(sources) > 1:
        raise m.err("labels", f"give one source of the activity, not {' and '.join(sources)}")
    if "names" in lr:
        nm = lr["names"]
        if (not isinstance(nm, dict) or set(nm) != {"0", "1"}
                or not all(isinstance(v, str) for v in nm.values())):
            raise m.err("labels", f"'names' must be {{\"0\": ID_ACTIVITY, \"1\": OOD_ACTIVITY}}, not {nm!r}")
        if sources:
            raise m.err("labels", "'names' names the activities of an ood_column without an activity source; "
                                  f"this map has labels.{sources[0]}")
        for v in nm.values():
            _check_label_text(v, lambda s: m.err("labels.names", s))
        lab.names = {k: v.strip() for k, v in nm.items()}
    if lab.ood_column is not None:
        if lab.id is not None or lab.ood is not None:
            raise m.err("labels", "give the ID/OOD label once: 'ood_column' or the 'id'/'ood' lists, not both")
    else:
        if lab.id is None and lab.ood is None:
            raise m.err("labels", "say which activities are ID or OOD: 'id' (list), 'ood' (list) or 'ood_column'")
        if not sources:
            raise m.err("labels", "give the activity: 'column', 'activity' or 'intervals' (or an 'ood_column')")
        both = set(lab.id or []) & set(lab.ood or [])
        if both:
            raise m.err("labels", f"activity {sorted(both)[0]!r} is in both 'id' and 'ood'")
    subject = m.ident(raw, "subject", None)
    trial = m.ident(raw, "trial", IdMap("filename", r"^.*$", "trial"))
    ds_id = m.str_(raw, "dataset_id", "top level")
    return ColumnMap(path=path, raw=raw, channels=chans, labels=lab, subject=subject, trial=trial, time=time,
                     rate_hz=rate, delimiter=delim, decimal=decimal, comment=comment,
                     nan_values=tuple(nan_values), condition=dict(cond), dataset_id=ds_id)


# ---------------------------------------------------------------------------------------------
# reading delimited text


@dataclass
class Table:
    path: Path
    header: list[str]
    header_line: int
    rows: list[list[str]]
    lines: list[int]  # the physical (1-based) line of each row
    delimiter: str

    def col(self, name: str, what: str) -> int:
        idx = [i for i, h in enumerate(self.header) if h == name]
        if not idx:
            raise RecordingError(f"{self.path}: line {self.header_line}: missing column {name!r} ({what}); "
                                 f"the header has: {', '.join(self.header)}")
        if len(idx) > 1:
            raise RecordingError(f"{self.path}: line {self.header_line}: column {name!r} ({what}) appears twice "
                                 f"(columns {idx[0] + 1} and {idx[1] + 1})")
        return idx[0]

    def where(self, row: int, col: int) -> str:
        return f"{self.path}: line {self.lines[row]}, column {col + 1} ({self.header[col]})"


def stem_of(path: Path) -> str:
    name = path.name
    if name.endswith(".gz"):
        name = name[:-3]
    for s in RECORDING_SUFFIXES:
        if name.endswith(s):
            return name[: -len(s)]
    return Path(name).stem


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e.strerror or e}") from None
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as e:
            raise RecordingError(f"{path}: broken gzip data: {e}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise RecordingError(f"{path}: line {line}: not UTF-8 text (byte 0x{data[e.start]:02x})") from None


def detect_delimiter(header: str, path: Path, line: int, decimal: str = ".") -> str:
    counts = {d: header.count(d) for d in DELIMITERS if not (d == "," and decimal == ",")}
    best = max(counts.values())
    if best == 0:
        return "\t" if decimal == "," else ","  # one column
    winners = [d for d, n in counts.items() if n == best]
    if len(winners) > 1:
        desc = " and ".join(f"{best} {DELIMITERS[d]}s" for d in winners)
        raise RecordingError(f"{path}: line {line}: cannot tell the delimiter: the header has {desc}; "
                             "set \"delimiter\" in the map")
    return winners[0]


def read_table(path: Path, delimiter: str = "auto", comment: str | None = None, decimal: str = ".") -> Table:
    text = _read_text(path)
    lines = text.split("\n")
    header_i = None
    for i, ln in enumerate(lines):
        s = ln.rstrip("\r")
        if not s.strip() or (comment and s.lstrip().startswith(comment)):
            continue
        header_i = i
        break
    if header_i is None:
        raise RecordingError(f"{path}: empty file (no header line)")
    head = lines[header_i].rstrip("\r")
    d = delimiter if delimiter != "auto" else detect_delimiter(head, path, header_i + 1, decimal)
    header = [h.strip() for h in _split(head, d)]
    rows, where = [], []
    blank_at = None
    for i in range(header_i + 1, len(lines)):
        s = lines[i].rstrip("\r")
        if comment and s.lstrip().startswith(comment):
            continue
        if not s.strip():
            if blank_at is None:
                blank_at = i + 1
            continue
        if blank_at is not None:
            raise RecordingError(f"{path}: line {blank_at}: empty line inside the data")
        f = _split(s, d)
        if len(f) != len(header):
            raise RecordingError(f"{path}: line {i + 1}: ragged row: {len(f)} fields, the header "
                                 f"(line {header_i + 1}) has {len(header)} ({DELIMITERS[d]}-delimited)")
        rows.append([x.strip() for x in f])
        where.append(i + 1)
    return Table(path, header, header_i + 1, rows, where, d)


def _split(line: str, d: str) -> list[str]:
    if '"' in line:
        return next(csv.reader([line], delimiter=d))
    return line.split(d)


def _float(s: str, decimal: str) -> float:
    if decimal == ",":
        s = s.replace(",", ".")
    v = float(s)  # ValueError
    if not math.isfinite(v):
        raise ValueError(s)
    return v


def _parse_time(s: str, unit: str, fmt: str | None, decimal: str) -> float:
    """Seconds (absolute on the column's clock); ValueError when it is not a time."""
    if unit == "datetime":
        t = _dt.datetime.strptime(s, fmt) if fmt else _dt.datetime.fromisoformat(s)
        if t.tzinfo is None:
            t = t.replace(tzinfo=_dt.timezone.utc)
        return t.timestamp()
    return _float(s, decimal) * TIME_UNITS[unit]


def _time_desc(unit: str, fmt: str | None) -> str:
    if unit == "datetime":
        return f"a date/time ({'format ' + repr(fmt) if fmt else 'ISO 8601'})"
    return f"a number (unit {unit})"


# ---------------------------------------------------------------------------------------------
# timing


def _snap_rate(rate: float) -> float:
    r = round(rate)
    if r > 0 and abs(rate - r) <= 1e-4 * rate:
        return float(r)
    return float(f"{rate:.6g}")


def infer_timing(t: np.ndarray, table: Table, rows: list[int], col: int, tm: TimeMap, rate_hz: float | None):
    """(period_s over the trial, per-row sample index or None if no sample is missing, gaps [(row, missing)])."""
    n = len(t)
    dt = np.diff(t)
    bad = np.flatnonzero(~(dt > 0))
    if len(bad):
        i = bad[0] + 1
        raise RecordingError(
            f"{table.where(rows[i], col)}: time {table.rows[rows[i]][col]!r} is not after the previous row's "
            f"{table.rows[rows[i - 1]][col]!r} (line {table.lines[rows[i - 1]]}): rows must be in time order, "
            "without repeated times")
    tol = tm.tolerance
    if rate_hz is not None:
        period, how = 1.0 / rate_hz, f"rate_hz {rate_hz:g} of the map"
    else:
        if n < 2:
            raise RecordingError(f"{table.path}: line {table.lines[rows[0]]}: one row only: the sample rate cannot "
                                 "be estimated from the time column (give rate_hz)")
        med = float(np.median(dt))
        near = dt[np.abs(dt - med) <= tol * med]
        if len(near) == 0:
            raise RecordingError(
                f"{table.path}: lines {table.lines[rows[0]]}-{table.lines[rows[-1]]}: irregular timing: no clear "
                f"sample period (median step {med:.6g} s, but no step within +-{tol:g} of it): resample the "
                "recording or give rate_hz")
        period = float(near.mean())
        how = f"{1 / period:.6g} Hz, estimated from the median step"
    k = np.rint(dt / period)
    off = np.abs(dt - k * period)
    bad = np.flatnonzero((k < 1) | (off > tol * period))
    if len(bad):
        i = bad[0] + 1
        raise RecordingError(
            f"{table.where(rows[i], col)}: irregular timing: the step from line {table.lines[rows[i - 1]]} is "
            f"{dt[i - 1]:.6g} s = {dt[i - 1] / period:.3f} sample periods (period {period:.6g} s, {how}); "
            f"only whole periods within +-{tol:g} are accepted (k > 1 periods = k - 1 missing samples). "
            f"{len(bad)} of {n - 1} steps are off: resample the recording, fix its time column, or raise "
            "time.tolerance in the map")
    steps = k.astype(np.int64)
    # the rate over the whole trial: the time spanned by the samples it holds (missing ones included)
    fitted = float((t[-1] - t[0]) / steps.sum()) if n > 1 else period
    if rate_hz is not None and abs(fitted - period) > tm.rate_tolerance * period:
        raise RecordingError(
            f"{table.path}: lines {table.lines[rows[0]]}-{table.lines[rows[-1]]}: the time column "
            f"({table.header[col]}) spans {t[-1] - t[0]:.6g} s for {steps.sum()} sample periods, i.e. "
            f"{1 / fitted:.6g} Hz, but the map's rate_hz is {rate_hz:g} (time.rate_tolerance {tm.rate_tolerance:g})")
    gaps = [(int(i) + 1, int(steps[i]) - 1) for i in np.flatnonzero(steps > 1)]
    seq = np.concatenate([[0], np.cumsum(steps)]) if gaps else None
    return fitted, seq, gaps


# ---------------------------------------------------------------------------------------------
# labels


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
