"""Judged before it is served: a bundle's figures on the val split beside a simple baseline's.

The baseline (`baseline-lof`, also a servable architecture) is the Local Outlier Factor of each
window's per-channel mean and population standard deviation, over the standardised window, with
scikit-learn's defaults (k = 20, novelty mode) and the same reference subsample, threshold rule and
median filter as `ae-lof`. A deep estimator that ranks ID against OOD worse than these 2 x C numbers
has not learned what the data's simplest statistics already say, and `fit` says so loudly.

The figures (all on the val split, windows every `eval_hop` samples, as the calibration):

- `raw_auroc`: AUROC of the raw window score, ID vs OOD, over the windows the gate scores (not
  refused by its input checks), pooled over every val trial: what the estimator itself ranks.
- `auroc`: AUROC on the served path, pooled: the causally median-filtered score after warm-up, a
  refused window ranked above every score (the evaluation convention, `evaluation.ranking`).
- `false_disengage`: the fraction of ID windows (after warm-up) that the gate disengages on
  (filtered score above the threshold, or refused): what the user pays in lost assistance.
- `missed_ood`: the fraction of OOD windows (after warm-up) that the gate lets through.
"""

from __future__ import annotations

import numpy as np

from . import scoring
from .data import standardise
from .evaluation import TrialScores, decide, filter_trials, ranking

# A model whose served AUROC is below the baseline's by more than this is "below the baseline".
MARGIN = 0.005


def window_stats(x_std: np.ndarray) -> np.ndarray:
    """float64 [n, 2C]: per channel the mean over time, then per channel the population std
    (ddof 0), of standardised windows [n, C, W] (the `baseline-lof` network's `features`)."""
    x = np.asarray(x_std, dtype=np.float64)
    return np.concatenate([x.mean(axis=2), x.std(axis=2)], axis=1)


class Baseline:
    """LOF on window statistics, fitted on (standardised) training windows; `.scores(raw)` scores
    raw windows as a bundle's Scorer does, so `evaluation.score_dataset` takes it."""

    def __init__(self, x_std: np.ndarray, mean: np.ndarray, std: np.ndarray, k: int = 20,
                 reference_size: int = 2000, seed: int = 0):
        self.mean, self.std = mean, std
        feats = window_stats(x_std)
        m_ref = min(reference_size, len(feats)) if reference_size > 0 else len(feats)
        sel = np.sort(np.random.default_rng(seed + 11).choice(len(feats), m_ref, replace=False))
        self.lof, self.reference = scoring.fit_lof(feats[sel], k=k)
        self.threshold = scoring.threshold_of(scoring.lof_training_scores(self.lof))

    def scores(self, raw: np.ndarray) -> np.ndarray:
        return -self.lof.score_samples(window_stats(standardise(raw, self.mean, self.std)))


def _auroc(y: np.ndarray, rank: np.ndarray) -> float | None:
    from sklearn.metrics import roc_auc_score

    y = np.asarray(y).astype(int)
    if len(y) == 0 or y.min() == y.max():
        return None
    return float(roc_auc_score(y, rank))


def val_figures(trials: list[TrialScores], median_n: int, threshold: float) -> dict:
    """The judgement's figures (module docs) from a val split scored by `score_dataset`."""
    raw = np.concatenate([t.scores[~t.fault] for t in trials]) if trials else np.zeros(0)
    raw_y = np.concatenate([t.ood[~t.fault] for t in trials]) if trials else np.zeros(0)
    fl = filter_trials(trials, median_n)
    pred, _ = decide(fl, threshold, lambda f: f)
    y = fl.y.astype(bool)
    n_id, n_ood = int((~y).sum()), int(y.sum())
    return {
        "raw_auroc": _auroc(raw_y, raw),
        "auroc": _auroc(fl.y, ranking(fl)),
        "false_disengage": float(pred[~y].mean()) if n_id else None,
        "missed_ood": float((~pred[y]).mean()) if n_ood else None,
        "id_windows": n_id,
        "ood_windows": n_ood,
        "refused_windows": int(fl.fault.sum()),
    }


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def verdict(arch: str, model: dict, baseline: dict) -> dict:
    """Compares the model's val figures with the baseline's: `below_baseline` when its served
    AUROC (else its raw AUROC) is lower by more than MARGIN; `line` is the one-line verdict."""
    key = "auroc" if model.get("auroc") is not None and baseline.get("auroc") is not None else "raw_auroc"
    m, b = model.get(key), baseline.get(key)
    below = m is not None and b is not None and m < b - MARGIN
    line = (f"{arch}: val AUROC {_fmt(model.get('auroc'))} (raw window score {_fmt(model.get('raw_auroc'))}), "
            f"false disengage on ID {_fmt(model.get('false_disengage'))}; baseline-lof: AUROC "
            f"{_fmt(baseline.get('auroc'))} (raw {_fmt(baseline.get('raw_auroc'))}), false disengage "
            f"{_fmt(baseline.get('false_disengage'))}")
    if m is None or b is None:
        status = "not judged (the val split lacks ID or OOD windows)"
    elif below:
        status = f"BELOW THE BASELINE by {b - m:.3f} AUROC"
    else:
        status = "at or above the baseline" if m <= b + MARGIN else f"above the baseline by {m - b:.3f} AUROC"
    return {"compared_on": key, "below_baseline": bool(below), "status": status, "line": f"{line}: {status}",
            "margin": MARGIN}


def judge(arch: str, model_trials: list[TrialScores], threshold: float, median_n: int, eval_hop: int,
          baseline: Baseline | None, baseline_trials: list[TrialScores] | None) -> dict:
    """`evaluation.judgement` of the manifest: the model's figures, the baseline's, the verdict."""
    fig = val_figures(model_trials, median_n, threshold)
    out = {"split": "val", "eval_hop": eval_hop, "median_filter": median_n, "model": fig,
           "method": "pooled over the val windows: raw_auroc = raw window score; auroc = median-filtered score "
                     "after warm-up, refused windows ranked first; false_disengage = ID windows disengaged; "
                     "baseline = LOF (k 20) on each standardised window's per-channel mean and std "
                     "(exogate_train/judge.py)"}
    if baseline is None or baseline_trials is None:
        out["baseline"] = None
        out["verdict"] = {"compared_on": None, "below_baseline": False, "status": "this is the baseline",
                          "line": f"{arch}: val AUROC {_fmt(fig['auroc'])} (raw window score "
                                  f"{_fmt(fig['raw_auroc'])}), false disengage on ID "
                                  f"{_fmt(fig['false_disengage'])}: this is the baseline", "margin": MARGIN}
        return out
    bfig = val_figures(baseline_trials, median_n, baseline.threshold)
    bfig["threshold"] = baseline.threshold
    out["baseline"] = bfig
    out["verdict"] = verdict(arch, fig, bfig)
    return out


def judge_bundle(bundle_dir: str, train_dir: str, val_dir: str, eval_hop: int = 0, progress: bool = False) -> dict:
    """`exogate-train judge`: the judgement of an existing bundle (one trained before `fit` judged,
    or on other val data), written into its manifest's `evaluation.judgement`. The baseline is fitted
    on the bundle's own training windows: the training dataset windowed with the stride the
    provenance records, ID and valid windows only, standardised with the bundle's scaler."""
    from pathlib import Path

    from .bundle import Scorer, read_manifest, validate_bundle, write_manifest
    from .data import channel_bounds, load_dataset, make_windows, window_invalid
    from .evaluation import score_dataset

    d = Path(bundle_dir)
    m = read_manifest(d)
    ds, val = load_dataset(train_dir), load_dataset(val_dir)
    for other in (ds, val):
        if other.channel_names != [c["name"] for c in m["channels"]]:
            raise ValueError(f"{other.path} has channels {other.channel_names}, the bundle {d} has "
                             f"{[c['name'] for c in m['channels']]}")
    w, rate = m["window"], m["sample_rate_hz"]
    hp = m.get("provenance", {}).get("hyperparameters", {})
    eval_hop = eval_hop or hp.get("eval_hop") or scoring.samples_of(hp.get("eval_hop_s", 10 / 175), rate)
    median_n = scoring.median_len(m, eval_hop)
    scorer = Scorer(d, m)
    vt = score_dataset(scorer, val, w, eval_hop, progress, desc="scoring val")
    base = bt = None
    if m["architecture"] != "baseline-lof":
        stride = m.get("provenance", {}).get("window_stride") or scoring.samples_of(10 / 175, rate)
        win = make_windows(ds, w, stride)
        lo, hi = channel_bounds(ds)
        win = win.select(~window_invalid(win.x, lo, hi) & (win.ood == 0))
        base = Baseline(standardise(win.x, scorer.mean, scorer.std), scorer.mean, scorer.std,
                        k=hp.get("lof_k", 20) if m["architecture"] == "ae-lof" else 20,
                        reference_size=2000, seed=hp.get("seed", 0))
        bt = score_dataset(base, val, w, eval_hop, False)
    j = judge(m["architecture"], vt, m["threshold"], median_n, eval_hop, base, bt)
    j["judged_afterwards"] = {"train_dataset_id": ds.dataset_id, "train_dataset_sha256": ds.sha256,
                              "val_dataset_id": val.dataset_id, "val_dataset_sha256": val.sha256}
    m.setdefault("evaluation", {})["judgement"] = j
    write_manifest(d, m)
    validate_bundle(d)
    return j
