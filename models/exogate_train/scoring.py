"""Score heads (numpy, float64), LOF reference, threshold, causal median filter, calibration and
the offline metrics. These are the definitions the Rust server reproduces (models/BUNDLE.md)."""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize_scalar
from sklearn.neighbors import LocalOutlierFactor

THRESHOLD_PERCENTILE = 99.5


# ---------------------------------------------------------------------------------------------
# score heads


def ensemble_variance(branches: np.ndarray) -> np.ndarray:
    """branches [n, B, H] -> mean over heads of the population variance across branches."""
    b = np.asarray(branches, dtype=np.float64)
    return b.var(axis=1, ddof=0).mean(axis=1)


def one_minus_d(d: np.ndarray) -> np.ndarray:
    return 1.0 - np.asarray(d, dtype=np.float64).reshape(len(d))


def fit_lof(latents: np.ndarray, k: int = 20) -> tuple[LocalOutlierFactor, np.ndarray]:
    """scikit-learn LOF (novelty mode) on the reference latents; returns the fit and the reference
    array [m, D + 2]: latent, k-distance, local reachability density."""
    lat = np.asarray(latents, dtype=np.float64)
    lof = LocalOutlierFactor(n_neighbors=k, novelty=True)
    lof.fit(lat)
    kdist = lof._distances_fit_X_[:, lof.n_neighbors_ - 1]
    ref = np.concatenate([lat, kdist[:, None], lof._lrd[:, None]], axis=1)
    return lof, ref


def lof_scores(latents: np.ndarray, reference: np.ndarray, k: int = 20, chunk: int = 2048) -> np.ndarray:
    """LOF of new latents against the reference (= -LocalOutlierFactor(novelty=True).score_samples).

    For x: its k nearest reference points N (Euclidean); reach(x, o) = max(|x - o|, kdist(o));
    lrd(x) = 1 / (mean_o reach(x, o) + 1e-10); LOF(x) = mean_o lrd(o) / lrd(x).
    Ties at the k-th distance are broken by the lower reference index (a stable sort)."""
    ref = np.asarray(reference, dtype=np.float64)
    d = ref.shape[1] - 2
    pts, kd, lrd = ref[:, :d], ref[:, d], ref[:, d + 1]
    x = np.asarray(latents, dtype=np.float64)
    if x.shape[1] != d:
        raise ValueError(f"latent width {x.shape[1]} != reference width {d}")
    out = np.empty(len(x))
    p2 = (pts ** 2).sum(1)
    for i in range(0, len(x), chunk):
        xb = x[i:i + chunk]
        d2 = (xb ** 2).sum(1)[:, None] + p2[None, :] - 2.0 * xb @ pts.T
        cand = np.argpartition(d2, min(k + 8, len(pts) - 1), axis=1)[:, : min(k + 9, len(pts))]
        cand = np.sort(cand, axis=1)
        # exact distances for the candidates, then a stable sort
        dist = np.sqrt(((xb[:, None, :] - pts[cand]) ** 2).sum(-1))
        idx = np.argsort(dist, axis=1, kind="stable")
        nn = np.take_along_axis(cand, idx, 1)[:, :k]
        nd = np.take_along_axis(dist, idx, 1)[:, :k]
        reach = np.maximum(nd, kd[nn])
        lrd_x = 1.0 / (reach.mean(1) + 1e-10)
        out[i:i + chunk] = (lrd[nn] / lrd_x[:, None]).mean(1)
    return out


def lof_training_scores(lof: LocalOutlierFactor) -> np.ndarray:
    """Leave-self-out LOF of the fitted points: -negative_outlier_factor_."""
    return -lof.negative_outlier_factor_.astype(np.float64)


# ---------------------------------------------------------------------------------------------
# threshold, median filter, calibration


def threshold_of(train_scores: np.ndarray) -> float:
    """99.5th percentile, numpy linear interpolation."""
    return float(np.percentile(np.asarray(train_scores, dtype=np.float64), THRESHOLD_PERCENTILE))


def round_half_away(x: float) -> int:
    """Rust's f64::round (half away from zero), not Python's banker's rounding."""
    return int(math.floor(abs(x) + 0.5)) * (1 if x >= 0 else -1)


def median_length(length: int, at_hop: int, hop: int) -> int:
    """round(length * at_hop / hop), at least 1."""
    return max(1, round_half_away(length * at_hop / max(hop, 1)))


def median_samples(spec: dict, rate_hz: float) -> int:
    """The median filter's span in samples at hop 1, from a manifest's `median_filter`:
    `{"seconds": s}` -> max(1, round(s * rate)) (88 at 175 Hz for 0.5 s, 50 at 100 Hz, 5 at 10 Hz);
    the older `{"length": n, "at_hop": h}` -> n * h. Rounding half away from zero, as the server."""
    if "seconds" in spec:
        return max(1, round_half_away(float(spec["seconds"]) * float(rate_hz)))
    return max(1, int(spec["length"]) * int(spec["at_hop"]))


def median_len(manifest: dict, hop: int) -> int:
    """Scores the median filter holds at a hop of `hop` samples: round(samples / hop), at least 1
    (the server's `Manifest::median_len`)."""
    return median_length(median_samples(manifest["median_filter"], manifest["sample_rate_hz"]), 1, hop)


def samples_of(seconds: float, rate_hz: float) -> int:
    """A span in seconds as a whole number of samples (at least 1), rounded half away from zero."""
    return max(1, round_half_away(float(seconds) * float(rate_hz)))


def causal_median(scores: np.ndarray, n: int) -> np.ndarray:
    """f[i] = median(scores[i-n+1 .. i]) (even n: mean of the two middle values); NaN for the
    first n-1 entries (warm-up)."""
    s = np.asarray(scores, dtype=np.float64)
    out = np.full(len(s), np.nan)
    if len(s) >= n:
        v = np.lib.stride_tricks.sliding_window_view(s, n)
        out[n - 1:] = np.median(v, axis=1)
    return out


def logistic(f: np.ndarray, threshold: float, s: float) -> np.ndarray:
    z = -s * (np.asarray(f, dtype=np.float64) - threshold)
    return np.exp(-np.logaddexp(0.0, z))  # 1 / (1 + exp(z)) without overflow


def brier(p: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean((np.asarray(y, dtype=np.float64) - p) ** 2))


def fit_steepness(f: np.ndarray, y: np.ndarray, threshold: float) -> float:
    """s > 0 minimising the Brier score of logistic(f; threshold, s) against y: a log-spaced grid
    over 12 decades around 1/scale, then a bounded refinement of log s around the best grid point."""
    f = np.asarray(f, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    dev = np.abs(f - threshold)
    scale = float(np.median(dev[dev > 0])) if (dev > 0).any() else 1.0
    grid = np.linspace(-6.0, 6.0, 241) - math.log10(scale)
    losses = np.array([brier(logistic(f, threshold, 10.0 ** g), y) for g in grid])
    i = int(np.argmin(losses))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    if hi > lo:
        r = minimize_scalar(lambda g: brier(logistic(f, threshold, 10.0 ** g), y), bounds=(lo, hi),
                            method="bounded", options={"xatol": 1e-6})
        g = r.x if r.fun <= losses[i] else grid[i]
    else:
        g = grid[i]
    return float(10.0 ** g)


# ---------------------------------------------------------------------------------------------
# metrics (OOD positive)


def ece_l1(p: np.ndarray, y: np.ndarray, bins: int = 15) -> float:
    """torchmetrics BinaryCalibrationError(n_bins=15, norm='l1')."""
    import torch
    from torchmetrics.classification import BinaryCalibrationError

    m = BinaryCalibrationError(n_bins=bins, norm="l1")
    return float(m(torch.tensor(np.asarray(p, dtype=np.float64)), torch.tensor(np.asarray(y, dtype=np.int64))))


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    """Mann-Whitney AUROC with average ranks for ties (= sklearn's roc_auc_score; +inf allowed);
    NaN when a class is missing or a value is NaN."""
    from scipy.stats import rankdata

    y = np.asarray(y).astype(bool)
    p = np.asarray(p, dtype=np.float64)
    npos, nneg = int(y.sum()), int((~y).sum())
    if npos == 0 or nneg == 0 or np.isnan(p).any():
        return float("nan")
    r = rankdata(p, method="average")
    return float((r[y].sum() - npos * (npos + 1) / 2.0) / (npos * nneg))


def binary_metrics(pred: np.ndarray, p: np.ndarray, y: np.ndarray, rank: np.ndarray | None = None) -> dict:
    """OOD positive. AUROC ranks by `rank` when given (the evaluation passes the filtered score, a
    refused window ranking above every score): p is a monotone function of it, but a steep
    logistic saturates p to exactly 1.0 in float64 and would turn the top of the ranking into ties."""
    y = np.asarray(y).astype(bool)
    pred = np.asarray(pred).astype(bool)
    tp = int((pred & y).sum())
    tn = int((~pred & ~y).sum())
    fp = int((pred & ~y).sum())
    fn = int((~pred & y).sum())
    n = len(y)
    r0 = lambda a, b: a / b if b else 0.0  # noqa: E731 - 0 for an empty denominator (as the server)
    acc = (tp + tn) / n if n else float("nan")
    prec, rec, spec = r0(tp, tp + fp), r0(tp, tp + fn), r0(tn, tn + fp)
    f1 = r0(2 * tp, 2 * tp + fp + fn)
    j = rec + spec - 1 if (tp + fn) and (tn + fp) else float("nan")
    return {
        "accuracy": acc, "precision": prec, "recall": rec, "f1": f1, "j": j,
        "auroc": auroc(p if rank is None else rank, y.astype(int)), "ece": ece_l1(p, y.astype(int)), "brier": brier(p, y),
        "n": n, "ood_fraction": float(y.mean()) if n else float("nan"),
        "tp": tp, "tn": tn, "fp": fp, "fn": fn,
    }
