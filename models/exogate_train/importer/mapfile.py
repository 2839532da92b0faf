"""The column map of `exogate-train import`: its file format (described in the package's docstring),
read and checked into a :class:`ColumnMap`."""

from __future__ import annotations

import difflib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path


from ..data import LABEL_COLUMNS, SEQ_COLUMN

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
