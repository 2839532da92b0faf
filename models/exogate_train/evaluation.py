"""Offline evaluation convention, shared by calibration (val split) and `exogate-train evaluate`
(test split); the Rust `exogate eval` follows the same convention (models/README.md):

- per trial, windows end at samples t = W-1, W-1+hop, ... (hop = 10);
- a window the gate refuses (non-finite or out-of-range value, a channel at its rail, a frozen
  channel) counts as predicted OOD with p = 1 and empties the median filter;
- causal median filter over the last round_half_away(samples / hop) scores, samples = the filter's span
  at hop 1 (`scoring.median_samples`: 0.5 s = 88 at 175 Hz; 9 scores at hop 10),
  even count = mean of the two middle values; until it is full (the first len-1 scored windows of
  a trial, or after a refused window) the window is warm-up and left out;
- a window's label is the `ood` label at its last sample, its activity the activity there;
- predicted OOD when filtered score > threshold (strict); p(OOD) from the calibration;
- AUROC ranks by the filtered score (a refused window above every score) rather than p, which a
  steep logistic saturates to exactly 1.0 (ties); otherwise the ranking is the same;
- metrics per subject (OOD positive), then mean and std (ddof 0, NaN entries skipped) across
  subjects; per-activity accuracy pooled over all windows of the split.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from . import scoring
from .data import (Dataset, channel_bounds, trial_windows, window_ends, window_faults, window_gaps,
                   window_invalid)

METRICS = ("accuracy", "precision", "recall", "f1", "j", "auroc", "ece", "brier")


@dataclass
class TrialScores:
    subject: str
    trial: str
    scores: np.ndarray  # raw scores at every eval window (NaN where refused)
    fault: np.ndarray  # bool: refused by the gate's window checks
    ood: np.ndarray
    activity: np.ndarray


def score_dataset(scorer, ds: Dataset, window: int, hop: int, progress: bool = False, desc: str = "scoring",
                  gate_checks: bool = True) -> list[TrialScores]:
    """gate_checks=False: only invalid windows (non-finite / outside [min, max]) are refused, windows
    at a rail or with a frozen channel are scored (the estimator alone, not the served path)."""
    lo, hi = channel_bounds(ds)
    out = []
    it = ds.trials
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, unit="trial", mininterval=5)
    for t in it:
        ends = window_ends(t.samples, window, hop)
        raw = trial_windows(t, window, ends)
        fault = window_faults(raw, lo, hi) if gate_checks else window_invalid(raw, lo, hi)
        fault |= window_gaps(t, window, ends)
        s = np.full(len(raw), np.nan)
        if (~fault).any():
            s[~fault] = scorer.scores(raw[~fault])
        out.append(TrialScores(t.subject, t.trial, s, fault, t.ood[ends].astype(np.int8), t.activity[ends]))
    return out


@dataclass
class Filtered:
    subject: np.ndarray
    f: np.ndarray  # filtered score (NaN for refused windows)
    fault: np.ndarray
    y: np.ndarray
    activity: np.ndarray


def filter_trial(scores: np.ndarray, fault: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Filtered score per window and whether the window is kept (not warm-up)."""
    f = np.full(len(scores), np.nan)
    keep = np.zeros(len(scores), bool)
    if not fault.any():
        if len(scores) >= n:
            f = scoring.causal_median(scores, n)
            keep[n - 1:] = True
        return f, keep
    buf: deque = deque(maxlen=n)
    for i, (s, bad) in enumerate(zip(scores, fault)):
        if bad:
            buf.clear()
            keep[i] = True
            continue
        buf.append(s)
        if len(buf) == n:
            f[i] = float(np.median(np.fromiter(buf, float, n)))
            keep[i] = True
    return f, keep


def filter_trials(trials: list[TrialScores], median_n: int) -> Filtered:
    subj, fs, faults, ys, acts = [], [], [], [], []
    for t in trials:
        f, keep = filter_trial(t.scores, t.fault, median_n)
        fs.append(f[keep])
        faults.append(t.fault[keep])
        ys.append(t.ood[keep])
        acts.append(t.activity[keep])
        subj.append(np.full(int(keep.sum()), t.subject, dtype=object))
    if not fs:
        return Filtered(np.zeros(0, object), np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int8), np.zeros(0, object))
    return Filtered(np.concatenate(subj), np.concatenate(fs), np.concatenate(faults), np.concatenate(ys),
                    np.concatenate(acts))


def decide(fl: Filtered, threshold: float, p_fn) -> tuple[np.ndarray, np.ndarray]:
    bad = fl.fault | np.isnan(fl.f)
    f = np.where(bad, 0.0, fl.f)
    pred = bad | (f > threshold)
    p = np.where(bad, 1.0, p_fn(f))
    return pred, p


def ranking(fl: Filtered) -> np.ndarray:
    """What AUROC ranks by: the filtered score, a refused window above every score."""
    return np.where(fl.fault | np.isnan(fl.f), np.inf, fl.f)


def evaluate_filtered(fl: Filtered, threshold: float, p_fn) -> dict:
    pred, p = decide(fl, threshold, p_fn)
    rank = ranking(fl)
    subjects = sorted(dict.fromkeys(fl.subject.tolist()))
    per_subject = {}
    for s in subjects:
        m = fl.subject == s
        per_subject[s] = scoring.binary_metrics(pred[m], p[m], fl.y[m], rank[m])
    summary = {}
    for k in METRICS:
        vals = np.array([per_subject[s][k] for s in subjects], dtype=np.float64)
        vals = vals[~np.isnan(vals)]
        summary[k] = {"mean": float(vals.mean()) if len(vals) else None,
                      "std": float(vals.std(ddof=0)) if len(vals) else None, "n_subjects": int(len(vals))}
    per_activity = {}
    for a in sorted(set(fl.activity.tolist())):
        m = fl.activity == a
        per_activity[a] = {"accuracy": float((pred[m] == fl.y[m].astype(bool)).mean()), "windows": int(m.sum()),
                           "ood_fraction": float(fl.y[m].mean())}
    pooled = scoring.binary_metrics(pred, p, fl.y, rank) if len(fl.y) else {}
    return {"summary": summary, "per_subject": per_subject, "per_activity": per_activity, "pooled": pooled,
            "windows": int(len(fl.y)), "refused_windows": int(fl.fault.sum()),
            "ood_fraction": float(fl.y.mean()) if len(fl.y) else None}
