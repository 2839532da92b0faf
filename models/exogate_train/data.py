"""Reader for the exogate dataset format (server/data/README.md) and windowing.

Every error names the file and, where it applies, the line (1-based, the header is line 1) and the
column, as the format asks.
"""

from __future__ import annotations

import csv
import gzip
import hashlib
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

LABEL_COLUMNS = ("activity", "ood", "l_phase", "r_phase")
SEQ_COLUMN = "seq"  # optional, last: the sample counter; a jump means missing samples (a gap)


class DatasetError(ValueError):
    """A dataset that does not follow the format; the message names what is wrong and where."""


@dataclass
class Channel:
    name: str
    unit: str
    min: float
    max: float

    def to_json(self) -> dict:
        return {"name": self.name, "unit": self.unit, "min": self.min, "max": self.max}


@dataclass
class Segment:
    start: int
    end: int
    activity: str
    ood: bool


@dataclass
class Trial:
    file: str
    subject: str
    trial: str
    x: np.ndarray  # float32 [channels, samples]; NaN where a channel dropped
    segments: list[Segment]
    condition: dict
    has_labels: bool
    activity: np.ndarray  # object [samples] (from the file, else from the segments)
    ood: np.ndarray  # int8 [samples] (from the file, else from the segments)
    l_phase: np.ndarray | None = None  # float64 [samples], NaN where empty
    r_phase: np.ndarray | None = None
    seq: np.ndarray | None = None  # int64 [samples], the optional sample counter (gaps = jumps)

    @property
    def samples(self) -> int:
        return self.x.shape[1]


@dataclass
class Dataset:
    path: Path
    dataset_id: str
    sample_rate_hz: float
    channels: list[Channel]
    trials: list[Trial]
    sha256: str
    generator: dict | None = None
    extra: dict = field(default_factory=dict)

    @property
    def channel_names(self) -> list[str]:
        return [c.name for c in self.channels]

    @property
    def subjects(self) -> list[str]:
        seen: list[str] = []
        for t in self.trials:
            if t.subject not in seen:
                seen.append(t.subject)
        return seen

    @property
    def has_phase_labels(self) -> bool:
        return any(
            t.has_labels and t.l_phase is not None and np.isfinite(t.l_phase).any() for t in self.trials
        )


def _open_text(path: Path):
    if path.name.endswith(".gz"):
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    return open(path, encoding="utf-8", newline="")


def _req(obj: dict, key: str, where: str, types):
    if key not in obj:
        raise DatasetError(f"{where}: missing key {key!r}")
    v = obj[key]
    if not isinstance(v, types) or isinstance(v, bool) and bool not in (
        types if isinstance(types, tuple) else (types,)
    ):
        raise DatasetError(f"{where}: key {key!r} has the wrong type ({type(v).__name__})")
    return v


def _parse_index(path: Path) -> dict:
    index_path = path / "index.json"
    if not index_path.is_file():
        raise DatasetError(f"{index_path}: no index.json in the dataset directory")
    try:
        index = json.loads(index_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{index_path}: not valid JSON: {e}") from e
    where = str(index_path)
    if index.get("format") != "exogate-dataset":
        raise DatasetError(f"{where}: format is {index.get('format')!r}, expected 'exogate-dataset'")
    if index.get("format_version") != 1:
        raise DatasetError(f"{where}: format_version {index.get('format_version')!r} is not supported (1)")
    return index


def _check_segments(segs: list[Segment], samples: int, where: str) -> None:
    pos = 0
    for i, s in enumerate(segs):
        if s.start < pos:
            raise DatasetError(f"{where}: segment {i} [{s.start}, {s.end}) overlaps the previous one")
        if s.start > pos:
            raise DatasetError(f"{where}: gap before segment {i}: samples {pos}..{s.start} are not covered")
        if s.end <= s.start:
            raise DatasetError(f"{where}: segment {i} [{s.start}, {s.end}) is empty or reversed")
        if s.end > samples:
            raise DatasetError(f"{where}: segment {i} [{s.start}, {s.end}) runs past the end ({samples} samples)")
        pos = s.end
    if pos != samples:
        raise DatasetError(f"{where}: segments end at {pos} but the trial has {samples} samples (gap at the end)")


def _parse_float(value: str, allow_nan: bool) -> float:
    v = float(value)  # raises ValueError
    if math.isinf(v) or (math.isnan(v) and not allow_nan):
        raise ValueError(value)
    return v


def read_trial_file(path: Path, channel_names: list[str], samples: int) -> dict:
    """Parse one trial CSV; returns x [C, T] and the label columns (if any)."""
    where = str(path)
    if not path.is_file():
        raise DatasetError(f"{where}: trial file is missing")
    with _open_text(path) as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise DatasetError(f"{where}: empty file (no header)") from None
        except (csv.Error, UnicodeDecodeError, OSError) as e:
            raise DatasetError(f"{where}: unreadable: {e}") from e
        header = [h.strip() for h in header]
        known = set(channel_names) | set(LABEL_COLUMNS) | {SEQ_COLUMN}
        for col, h in enumerate(header):
            if h not in known:
                raise DatasetError(
                    f"{where}: line 1, column {col + 1}: column {h!r} is not a channel of the index "
                    f"(channels: {', '.join(channel_names)}) nor a label column"
                )
        if len(set(header)) != len(header):
            dup = [h for h in header if header.count(h) > 1][0]
            raise DatasetError(f"{where}: line 1: column {dup!r} appears twice")
        for c in channel_names:
            if c not in header:
                raise DatasetError(f"{where}: line 1: missing channel column {c!r}")
        if header[: len(channel_names)] != channel_names:
            raise DatasetError(
                f"{where}: line 1: channel columns are not in the index's order "
                f"(expected {', '.join(channel_names)} first)"
            )
        labels_present = [c for c in LABEL_COLUMNS if c in header]
        if labels_present and len(labels_present) != len(LABEL_COLUMNS):
            missing = [c for c in LABEL_COLUMNS if c not in header][0]
            raise DatasetError(
                f"{where}: line 1: missing label column {missing!r} (label columns are optional only as a "
                f"group: {', '.join(LABEL_COLUMNS)})"
            )
        ncol = len(header)
        try:
            rows = []
            for row in reader:
                if len(row) != ncol:
                    if len(row) == 0:
                        raise DatasetError(f"{where}: line {reader.line_num}: empty line")
                    raise DatasetError(
                        f"{where}: line {reader.line_num}: ragged row: {len(row)} fields, the header has {ncol}"
                    )
                rows.append(row)
        except csv.Error as e:
            raise DatasetError(f"{where}: line {reader.line_num}: {e}") from e
    if len(rows) != samples:
        raise DatasetError(f"{where}: {len(rows)} data rows but the index says samples = {samples}")
    nch = len(channel_names)
    col_of = {h: i for i, h in enumerate(header)}
    try:
        x = np.array([r[:nch] for r in rows], dtype=np.float64).reshape(len(rows), nch)
        bad = np.isinf(x)
        if bad.any():
            raise ValueError
    except ValueError:
        for li, r in enumerate(rows):
            for ci in range(nch):
                try:
                    _parse_float(r[ci], allow_nan=True)
                except ValueError:
                    raise DatasetError(
                        f"{where}: line {li + 2}, column {ci + 1} ({header[ci]}): non-numeric value {r[ci]!r}"
                    ) from None
        raise
    out: dict = {"x": x.T.astype(np.float32), "labels": bool(labels_present)}
    if labels_present:
        ia, io_, il, ir = (col_of[c] for c in LABEL_COLUMNS)
        activity = np.array([r[ia] for r in rows], dtype=object)
        ood = np.empty(len(rows), dtype=np.int8)
        lp = np.full(len(rows), np.nan)
        rp = np.full(len(rows), np.nan)
        for li, r in enumerate(rows):
            v = r[io_].strip()
            if v not in ("0", "1"):
                raise DatasetError(f"{where}: line {li + 2}, column {io_ + 1} (ood): {r[io_]!r} is not 0 or 1")
            ood[li] = 1 if v == "1" else 0
            for ci, arr in ((il, lp), (ir, rp)):
                s = r[ci].strip()
                if s == "":
                    continue
                try:
                    arr[li] = _parse_float(s, allow_nan=False)
                except ValueError:
                    raise DatasetError(
                        f"{where}: line {li + 2}, column {ci + 1} ({header[ci]}): non-numeric value {r[ci]!r}"
                    ) from None
        out.update(activity=activity, ood=ood, l_phase=lp, r_phase=rp)
    if SEQ_COLUMN in col_of:
        ci = col_of[SEQ_COLUMN]
        seq = np.empty(len(rows), dtype=np.int64)
        for li, r in enumerate(rows):
            v = r[ci].strip()
            if not v.isdigit():
                raise DatasetError(f"{where}: line {li + 2}, column {ci + 1} (seq): {r[ci]!r} is not a sample counter")
            seq[li] = int(v)
            if li and seq[li] <= seq[li - 1]:
                raise DatasetError(f"{where}: line {li + 2}, column {ci + 1} (seq): {seq[li]} does not increase "
                                   f"(previous {seq[li - 1]})")
        out["seq"] = seq
    return out


def dataset_sha256(path: Path, files: list[str]) -> str:
    """sha256 over index.json then every trial file (bytes as stored), in index order."""
    h = hashlib.sha256()
    for name in ["index.json", *files]:
        with open(path / name, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def load_dataset(path: str | Path, progress: bool = False) -> Dataset:
    path = Path(path)
    index = _parse_index(path)
    where = str(path / "index.json")
    rate = _req(index, "sample_rate_hz", where, (int, float))
    if not (rate > 0):
        raise DatasetError(f"{where}: sample_rate_hz must be positive")
    chans = []
    for i, c in enumerate(_req(index, "channels", where, list)):
        w = f"{where}: channels[{i}]"
        if not isinstance(c, dict):
            raise DatasetError(f"{w}: not an object")
        ch = Channel(
            _req(c, "name", w, str), _req(c, "unit", w, str),
            float(_req(c, "min", w, (int, float))), float(_req(c, "max", w, (int, float))),
        )
        if not ch.min < ch.max:
            raise DatasetError(f"{w}: min {ch.min} is not below max {ch.max}")
        chans.append(ch)
    if not chans:
        raise DatasetError(f"{where}: channels is empty")
    names = [c.name for c in chans]
    if len(set(names)) != len(names):
        raise DatasetError(f"{where}: duplicate channel names")
    clash = set(names) & set(LABEL_COLUMNS)
    if clash:
        raise DatasetError(f"{where}: channel name {sorted(clash)[0]!r} clashes with a label column")
    trials_json = _req(index, "trials", where, list)
    if not trials_json:
        raise DatasetError(f"{where}: trials is empty")
    trials = []
    it = trials_json
    if progress:
        from tqdm import tqdm

        it = tqdm(trials_json, desc=f"reading {path.name}", unit="trial")
    for i, tj in enumerate(it):
        w = f"{where}: trials[{i}]"
        if not isinstance(tj, dict):
            raise DatasetError(f"{w}: not an object")
        file = _req(tj, "file", w, str)
        samples = _req(tj, "samples", w, int)
        segs = []
        for j, s in enumerate(_req(tj, "segments", w, list)):
            ws = f"{w}.segments[{j}]"
            segs.append(Segment(_req(s, "start", ws, int), _req(s, "end", ws, int),
                                _req(s, "activity", ws, str), _req(s, "ood", ws, bool)))
        _check_segments(segs, samples, f"{w} ({file})")
        parsed = read_trial_file(path / file, names, samples)
        if parsed["labels"]:
            activity, ood = parsed["activity"], parsed["ood"]
        else:
            activity = np.empty(samples, dtype=object)
            ood = np.empty(samples, dtype=np.int8)
            for s in segs:
                activity[s.start:s.end] = s.activity
                ood[s.start:s.end] = 1 if s.ood else 0
        trials.append(Trial(
            file=file, subject=str(_req(tj, "subject", w, str)), trial=str(tj.get("trial", f"t{i:03d}")),
            x=parsed["x"], segments=segs, condition=dict(tj.get("condition") or {}),
            has_labels=parsed["labels"], activity=activity, ood=ood,
            l_phase=parsed.get("l_phase"), r_phase=parsed.get("r_phase"), seq=parsed.get("seq"),
        ))
    sha = dataset_sha256(path, [t.file for t in trials])
    extra = {k: v for k, v in index.items() if k not in {"format", "format_version", "dataset_id",
                                                            "sample_rate_hz", "channels", "trials", "generator"}}
    return Dataset(path=path, dataset_id=str(index.get("dataset_id", path.name)), sample_rate_hz=float(rate),
                   channels=chans, trials=trials, sha256=sha, generator=index.get("generator"), extra=extra)


# ---------------------------------------------------------------------------------------------
# windowing


def window_ends(samples: int, window: int, stride: int) -> np.ndarray:
    """Last-sample indices t of the windows x[t-window+1 .. t]: window-1, window-1+stride, ..."""
    if samples < window:
        return np.zeros(0, dtype=np.int64)
    return np.arange(window - 1, samples, stride, dtype=np.int64)


def window_gaps(trial: Trial, window: int, ends: np.ndarray) -> np.ndarray:
    """bool [n]: windows ending at `ends` that span a gap in the trial's `seq` column (samples
    missing inside the window): the gate refuses them (a sequence gap is a sensor fault)."""
    if trial.seq is None or len(ends) == 0:
        return np.zeros(len(ends), bool)
    return (trial.seq[ends] - trial.seq[ends - (window - 1)]) != window - 1


def trial_windows(trial: Trial, window: int, ends: np.ndarray) -> np.ndarray:
    """float32 [n, C, window] windows ending at `ends` (a strided view copied)."""
    if len(ends) == 0:
        return np.zeros((0, trial.x.shape[0], window), dtype=np.float32)
    v = np.lib.stride_tricks.sliding_window_view(trial.x, window, axis=1)  # [C, T-W+1, W]
    return np.ascontiguousarray(v[:, ends - (window - 1), :].transpose(1, 0, 2))


@dataclass
class Windows:
    x: np.ndarray  # float32 [n, C, W] raw
    subject: np.ndarray  # object [n]
    trial_index: np.ndarray  # int [n]
    end: np.ndarray  # int [n], last sample
    ood: np.ndarray  # int8 [n], label at the last sample
    activity: np.ndarray  # object [n]
    l_phase: np.ndarray  # float64 [n] at last sample (NaN where none)
    r_phase: np.ndarray

    def __len__(self) -> int:
        return len(self.x)

    def select(self, mask) -> "Windows":
        return Windows(*(getattr(self, f)[mask] for f in
                         ("x", "subject", "trial_index", "end", "ood", "activity", "l_phase", "r_phase")))


def make_windows(ds: Dataset, window: int, stride: int, trials: list[int] | None = None) -> Windows:
    xs, subj, tri, ends_all, ood, act, lp, rp = [], [], [], [], [], [], [], []
    for ti, t in enumerate(ds.trials):
        if trials is not None and ti not in trials:
            continue
        ends = window_ends(t.samples, window, stride)
        ends = ends[~window_gaps(t, window, ends)]  # a window across missing samples is no window
        xs.append(trial_windows(t, window, ends))
        subj.append(np.full(len(ends), t.subject, dtype=object))
        tri.append(np.full(len(ends), ti))
        ends_all.append(ends)
        ood.append(t.ood[ends])
        act.append(t.activity[ends])
        lp.append(t.l_phase[ends] if t.l_phase is not None else np.full(len(ends), np.nan))
        rp.append(t.r_phase[ends] if t.r_phase is not None else np.full(len(ends), np.nan))
    c = len(ds.channels)
    cat = lambda a, dt: np.concatenate(a) if a else np.zeros(0, dtype=dt)  # noqa: E731
    return Windows(
        x=np.concatenate(xs) if xs else np.zeros((0, c, window), np.float32),
        subject=cat(subj, object), trial_index=cat(tri, np.int64), end=cat(ends_all, np.int64),
        ood=cat(ood, np.int8), activity=cat(act, object), l_phase=cat(lp, np.float64), r_phase=cat(rp, np.float64),
    )


def window_faults(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """bool [n]: windows the gate refuses to score (the server's per-window checks): a non-finite
    value, a value outside or at a channel's rail (v <= min or v >= max: invalid or saturated), or a
    frozen channel (all values of the window identical)."""
    if len(x) == 0:
        return np.zeros(0, bool)
    lo32 = np.asarray(lo, dtype=np.float32)[None, :, None]
    hi32 = np.asarray(hi, dtype=np.float32)[None, :, None]
    out = np.zeros(len(x), bool)
    for i in range(0, len(x), 4096):
        b = x[i:i + 4096]
        bad = ~np.isfinite(b) | (b <= lo32) | (b >= hi32)
        frozen = (b == b[:, :, :1]).all(axis=2).any(axis=1)
        out[i:i + 4096] = bad.any(axis=(1, 2)) | frozen
    return out


def window_invalid(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """bool [n]: windows holding a non-finite value or one outside [min, max] (invalid input).
    Saturated windows (a value exactly at a rail) are valid data and are kept for training."""
    if len(x) == 0:
        return np.zeros(0, bool)
    lo32 = np.asarray(lo, dtype=np.float32)[None, :, None]
    hi32 = np.asarray(hi, dtype=np.float32)[None, :, None]
    out = np.zeros(len(x), bool)
    for i in range(0, len(x), 4096):
        b = x[i:i + 4096]
        out[i:i + 4096] = (~np.isfinite(b) | (b < lo32) | (b > hi32)).any(axis=(1, 2))
    return out


def channel_bounds(ds: "Dataset") -> tuple[np.ndarray, np.ndarray]:
    return np.array([c.min for c in ds.channels]), np.array([c.max for c in ds.channels])


def fit_scaler(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and population std over all samples of the windows x [n, C, W] (float64).
    A std of 0 is written as 1 (BUNDLE.md)."""
    n, c, w = x.shape
    s1 = np.zeros(c)
    s2 = np.zeros(c)
    for i in range(0, n, 4096):
        blk = x[i:i + 4096].astype(np.float64)
        s1 += blk.sum(axis=(0, 2))
    mean = s1 / (n * w)
    for i in range(0, n, 4096):
        blk = x[i:i + 4096].astype(np.float64)
        s2 += ((blk - mean[None, :, None]) ** 2).sum(axis=(0, 2))
    std = np.sqrt(s2 / (n * w))
    std[~(std > 0)] = 1.0
    return mean, std


def standardise(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(x - mean) / std per channel, computed as the server does (float64 then float32)."""
    return ((x.astype(np.float64) - mean[None, :, None]) / std[None, :, None]).astype(np.float32)
