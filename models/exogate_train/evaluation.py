"""Offline evaluation convention, shared by calibration (val split) and `exogate-train evaluate`
(test split); the Rust `exogate eval` follows the same convention (models/README.md):

- per trial, windows end at samples t = W-1, W-1+hop, ... (hop = 10);
- causal median filter of length round_half_away(length * at_hop / hop) (9 at hop 10), even count =
  mean of the two middle values; the first len-1 windows of every trial are warm-up, excluded;
- a window's label is the `ood` label at its last sample, its activity the activity there;
- predicted OOD when filtered score > threshold (strict); p(OOD) from the calibration;
- a window holding a non-finite sample scores NaN; a filter holding a NaN gives NaN, which counts as
  predicted OOD with p = 1 (the gate disengages on a dropped channel);
- metrics per subject (OOD positive), then mean and std (ddof 0) across subjects; per-activity
  accuracy pooled over all windows of the split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import scoring
from .data import Dataset, trial_windows, window_ends

METRICS = ("accuracy", "precision", "recall", "f1", "j", "auroc", "ece", "brier")


@dataclass
class TrialScores:
    subject: str
    trial: str
    scores: np.ndarray  # raw scores at every eval window
    ood: np.ndarray
    activity: np.ndarray


def score_dataset(scorer, ds: Dataset, window: int, hop: int, progress: bool = False, desc: str = "scoring") -> list[TrialScores]:
    out = []
    it = ds.trials
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, unit="trial", mininterval=5)
    for t in it:
        ends = window_ends(t.samples, window, hop)
        raw = trial_windows(t, window, ends)
        s = scorer.scores(raw) if len(raw) else np.zeros(0)
        bad = ~np.isfinite(raw).all(axis=(1, 2)) if len(raw) else np.zeros(0, bool)
        s = np.where(bad, np.nan, s)
        out.append(TrialScores(t.subject, t.trial, s, t.ood[ends].astype(np.int8), t.activity[ends]))
    return out


@dataclass
class Filtered:
    subject: np.ndarray
    f: np.ndarray
    y: np.ndarray
    activity: np.ndarray


def filter_trials(trials: list[TrialScores], median_n: int) -> Filtered:
    subj, fs, ys, acts = [], [], [], []
    for t in trials:
        if len(t.scores) < median_n:
            continue
        f = scoring.causal_median(t.scores, median_n)[median_n - 1:]
        fs.append(f)
        ys.append(t.ood[median_n - 1:])
        acts.append(t.activity[median_n - 1:])
        subj.append(np.full(len(f), t.subject, dtype=object))
    if not fs:
        return Filtered(np.zeros(0, object), np.zeros(0), np.zeros(0, np.int8), np.zeros(0, object))
    return Filtered(np.concatenate(subj), np.concatenate(fs), np.concatenate(ys), np.concatenate(acts))


def decide(f: np.ndarray, threshold: float, p_fn) -> tuple[np.ndarray, np.ndarray]:
    nan = np.isnan(f)
    pred = nan | (np.where(nan, 0.0, f) > threshold)
    p = np.where(nan, 1.0, p_fn(np.where(nan, 0.0, f)))
    return pred, p


def evaluate_filtered(fl: Filtered, threshold: float, p_fn) -> dict:
    pred, p = decide(fl.f, threshold, p_fn)
    subjects = list(dict.fromkeys(fl.subject.tolist()))
    per_subject = {}
    for s in subjects:
        m = fl.subject == s
        per_subject[s] = scoring.binary_metrics(pred[m], p[m], fl.y[m])
    summary = {}
    for k in METRICS:
        vals = np.array([per_subject[s][k] for s in subjects], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        summary[k] = {"mean": float(vals.mean()) if len(vals) else None,
                      "std": float(vals.std(ddof=0)) if len(vals) else None, "n_subjects": int(len(vals))}
    per_activity = {}
    for a in sorted(set(fl.activity.tolist())):
        m = fl.activity == a
        per_activity[a] = {"accuracy": float((pred[m] == fl.y[m].astype(bool)).mean()), "windows": int(m.sum()),
                           "ood_fraction": float(fl.y[m].mean())}
    pooled = scoring.binary_metrics(pred, p, fl.y) if len(fl.y) else {}
    return {"summary": summary, "per_subject": per_subject, "per_activity": per_activity, "pooled": pooled,
            "windows": int(len(fl.y)), "ood_fraction": float(fl.y.mean()) if len(fl.y) else None}
