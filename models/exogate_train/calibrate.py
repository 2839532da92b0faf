"""Calibration on a val split (ID + OOD), the val summary and the golden windows of a bundle.

`fit` calls `calibrate_and_summarise` after the threshold; `exogate-train recalibrate` runs it again
on an existing bundle (e.g. after the val split was regenerated), leaving the network, the scaler and
the threshold (training data only) untouched."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import scoring
from .bundle import Scorer, json_clean, read_manifest, validate_bundle, write_manifest
from .data import Dataset, channel_bounds, load_dataset, make_windows, window_faults
from .evaluation import evaluate_filtered, filter_trials, score_dataset


def p_of(manifest: dict, f: np.ndarray) -> np.ndarray:
    cal = manifest["calibration"]
    if cal["kind"] == "identity":
        return np.clip(f, 0.0, 1.0)
    return scoring.logistic(f, manifest["threshold"], cal["steepness"])


def calibrate_on_val(scorer: Scorer, manifest: dict, val: Dataset, eval_hop: int, progress: bool,
                     trials: list | None = None) -> dict:
    """Sets manifest["calibration"] (logistic: leave-one-val-subject-out Brier, final s on all val
    subjects; GAN: identity) and returns the val summary (manifest["evaluation"]). `trials`: the
    val split already scored at `eval_hop` (`score_dataset`), else it is scored here."""
    arch = manifest["architecture"]
    threshold = manifest["threshold"]
    median_n = scoring.median_len(manifest, eval_hop)
    info: dict = {"eval_hop": eval_hop, "median_filter_at_eval_hop": median_n}
    vt = trials if trials is not None else score_dataset(scorer, val, manifest["window"], eval_hop, progress,
                                                         desc="scoring val")
    fl = filter_trials(vt, median_n)
    if manifest["calibration"]["kind"] != "identity":
        subjects = list(dict.fromkeys(fl.subject.tolist()))
        ok = np.isfinite(fl.f) & ~fl.fault
        held = {}
        for s in subjects:
            tr, te = ok & (fl.subject != s), ok & (fl.subject == s)
            if tr.sum() == 0 or te.sum() == 0 or len(subjects) < 2:
                continue
            s_fit = scoring.fit_steepness(fl.f[tr], fl.y[tr], threshold)
            held[s] = {"steepness_fitted_on_others": s_fit,
                       "held_out_brier": scoring.brier(scoring.logistic(fl.f[te], threshold, s_fit), fl.y[te])}
        steep = scoring.fit_steepness(fl.f[ok], fl.y[ok], threshold)
        manifest["calibration"] = {"kind": "logistic", "steepness": steep}
        hb = [v["held_out_brier"] for v in held.values()]
        info.update(method="leave-one-val-subject-out Brier minimisation; final s fitted on all val subjects "
                           "(windows the gate refuses and warm-up windows left out)",
                    val_dataset=val.dataset_id, per_subject=held,
                    loso_brier_mean=float(np.mean(hb)) if hb else None, steepness=steep)
    else:
        manifest["calibration"] = {"kind": "identity"}
        info.update(method="identity: p(OOD) = filtered 1 - D(x), no fit")
    summ = evaluate_filtered(fl, threshold, lambda f: p_of(manifest, f))
    return {"split": "val", "dataset_id": val.dataset_id, "dataset_sha256": val.sha256, "eval_hop": eval_hop,
            "median_filter": median_n, "windows": summ["windows"], "ood_fraction": summ["ood_fraction"],
            **summ["summary"],
            "per_activity_accuracy": {a: v["accuracy"] for a, v in summ["per_activity"].items()},
            "calibration": info}


def heuristic_calibration(manifest: dict, train_scores: np.ndarray) -> dict:
    """No val data: s = ln(99) / (threshold - median training score) (p = 0.01 at the median)."""
    threshold = manifest["threshold"]
    med = float(np.median(train_scores))
    steep = math.log(99.0) / (threshold - med) if threshold > med else 1.0
    manifest["calibration"] = {"kind": "logistic", "steepness": steep}
    return {"calibration": {"method": "no --val data: heuristic s = ln(99) / (threshold - median training score), "
                                      "i.e. p(OOD) = 0.01 at the median training score"}}


def pick_golden(val: Dataset | None, train_x: np.ndarray | None, w: int, n: int, seed: int) -> tuple[np.ndarray, dict]:
    """n raw windows: half ID, half OOD from the val split (windows the gate would refuse excluded),
    seeded; without val data, training windows."""
    rng = np.random.default_rng(seed + 7)
    if val is not None:
        vw = make_windows(val, w, 10)
        ok = ~window_faults(vw.x, *channel_bounds(val))
        ids = np.nonzero(ok & (vw.ood == 0))[0]
        oods = np.nonzero(ok & (vw.ood == 1))[0]
        n_ood = min(len(oods), n // 2)
        n_id = min(len(ids), n - n_ood)
        sel = np.concatenate([rng.choice(ids, n_id, replace=False), rng.choice(oods, n_ood, replace=False)])
        if len(sel) >= n:
            return vw.x[sel], {"source": val.dataset_id, "dataset_sha256": val.sha256, "id": int(n_id),
                               "ood": int(n_ood), "seed": seed + 7}
    if train_x is None:
        raise ValueError("no windows for golden vectors")
    sel = rng.choice(len(train_x), min(n, len(train_x)), replace=False)
    return train_x[sel], {"source": "training windows", "id": int(len(sel)), "ood": 0, "seed": seed + 7}


def write_golden(bundle_dir: Path, scorer: Scorer, golden: np.ndarray) -> np.ndarray:
    if len(golden) < 24:
        raise ValueError(f"only {len(golden)} windows available for golden vectors (need 24)")
    scores = scorer.scores(golden)
    np.save(bundle_dir / "golden_inputs.npy", golden.astype(np.float32))
    np.save(bundle_dir / "golden_scores.npy", scores.astype(np.float64))
    return scores


def recalibrate(bundle_dir: str, val_dir: str, eval_hop: int = 10, golden_n: int = 32, progress: bool = True) -> dict:
    """Re-fit the calibration, the val summary and the golden windows of an existing bundle."""
    bundle_dir = Path(bundle_dir)
    m = read_manifest(bundle_dir)
    val = load_dataset(val_dir, progress=progress)
    if [c.name for c in val.channels] != [c["name"] for c in m["channels"]]:
        raise ValueError(f"{val_dir}: channels differ from the bundle's")
    scorer = Scorer(bundle_dir, m, threads=1)
    m["evaluation"] = calibrate_on_val(scorer, m, val, eval_hop, progress)
    seed = int(m.get("provenance", {}).get("seed", 0))
    golden, ginfo = pick_golden(val, None, m["window"], golden_n, seed)
    write_golden(bundle_dir, scorer, golden)
    prov = m.setdefault("provenance", {})
    prov.update(val_dataset_id=val.dataset_id, val_dataset_sha256=val.sha256, golden_windows=ginfo)
    prov.setdefault("recalibrated", []).append({"val_dataset_sha256": val.sha256})
    write_manifest(bundle_dir, json_clean(m))
    return validate_bundle(bundle_dir)
