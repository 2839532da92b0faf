"""A recording read as a table (delimiter, decimal mark, comments) and its timing (sample rate,
gaps, the time column's unit or date format)."""

from __future__ import annotations

import csv
import datetime as _dt
import gzip
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


from .mapfile import (
    RECORDING_SUFFIXES,
    TIME_UNITS,
    DELIMITERS,
    RecordingError,
    TimeMap,
)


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
