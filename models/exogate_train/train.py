"""`exogate-train fit`: train, export, threshold, calibrate and write a bundle."""

from __future__ import annotations

import copy
import datetime as dt
import json
import logging
import math
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from . import __version__, nets, scoring
from .bundle import Scorer, validate_bundle, write_manifest
from .data import (Dataset, channel_bounds, fit_scaler, load_dataset, make_windows, standardise, window_faults,
                   window_invalid)
from .evaluation import evaluate_filtered, filter_trials, score_dataset
from .calibrate import calibrate_on_val, heuristic_calibration, pick_golden, write_golden
from .export import export_onnx
from .incremental import write_tcn_weights
from .targets import gait_phase_target, synthetic_target

log = logging.getLogger("exogate_train")


class TrainError(RuntimeError):
    pass


def _git_revision() -> str:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                           cwd=Path(__file__).resolve().parent)
        if r.returncode == 0:
            rev = r.stdout.strip()
            d = subprocess.run(["git", "status", "--porcelain", "--", "."], capture_output=True, text=True,
                               timeout=5, cwd=Path(__file__).resolve().parent)
            return rev + ("-dirty" if d.stdout.strip() else "")
    except Exception:  # noqa: BLE001
        pass
    return "unknown"


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _batches(n: int, bs: int, gen: torch.Generator | None):
    idx = torch.randperm(n, generator=gen) if gen is not None else torch.arange(n)
    for i in range(0, n, bs):
        yield idx[i:i + bs]


def _bar(iterable, progress: bool, **kw):
    return tqdm(iterable, disable=not progress, mininterval=5, **kw)


# ---------------------------------------------------------------------------------------------
# ensemble


def _make_ensemble(arch: str, c: int, w: int, cfg: dict, seed: int) -> nets.Ensemble:
    torch.manual_seed(seed)
    gait = arch == "ensemble-gait-phase"
    k = nets.tcn_kernel_for(w, cfg["kernel"], cfg["dilations"])
    return nets.Ensemble(c, w, heads=2 if gait else 1, tanh=gait, n_branches=cfg["n_branches"],
                         filters=cfg["filters"], kernel=k, dilations=cfg["dilations"])


def _ens_epoch(model, opt, x, y, bs, gen):
    model.train()
    tot, n = 0.0, 0
    for b in _batches(len(x), bs, gen):
        xb, yb = x[b], y[b]
        opt.zero_grad(set_to_none=True)
        out = model(xb)  # [b, B, H]
        loss = F.mse_loss(out, yb[:, None, :].expand_as(out))
        loss.backward()
        opt.step()
        tot += loss.item() * len(b)
        n += len(b)
    return tot / max(n, 1)


@torch.no_grad()
def _ens_loss(model, x, y, bs=4096):
    model.eval()
    tot = 0.0
    for i in range(0, len(x), bs):
        out = model(x[i:i + bs])
        yb = y[i:i + bs]
        tot += float(F.mse_loss(out, yb[:, None, :].expand_as(out), reduction="sum")) / out.shape[1] / out.shape[2]
    return tot / max(len(x), 1)


def subject_folds(subjects: list[str], k: int) -> list[list[str]]:
    """Subjects (in order of appearance) dealt round-robin into k held-out folds; k = 0 or k >=
    len(subjects) gives leave-one-subject-out."""
    if k <= 0 or k >= len(subjects):
        return [[s] for s in subjects]
    return [subjects[i::k] for i in range(k)]


def train_ensemble(arch, x, y, subj, cfg, progress, tlog):
    c, w = x.shape[1], x.shape[2]
    xt, yt = torch.from_numpy(x), torch.from_numpy(y.astype(np.float32))
    bs = cfg["batch_size"]
    selected = cfg["epochs"]
    tlog["loso"] = []
    if selected <= 0:
        subjects = list(dict.fromkeys(subj.tolist()))
        if len(subjects) < 2:
            raise TrainError("leave-subject-out early stopping needs at least 2 subjects; pass --epochs N")
        folds = subject_folds(subjects, cfg["loso_folds"])
        bests = []
        for fi, held in enumerate(folds):
            tr = torch.from_numpy(~np.isin(subj, held))
            va = ~tr
            model = _make_ensemble(arch, c, w, cfg, cfg["seed"] + 1000 * (fi + 1))
            opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
            gen = torch.Generator().manual_seed(cfg["seed"] + fi + 1)
            xtr, ytr, xva, yva = xt[tr], yt[tr], xt[va], yt[va]
            rec = {"held_out": held, "train_windows": int(tr.sum()), "val_windows": int(va.sum()),
                   "train_loss": [], "val_loss": []}
            best, best_ep, since = math.inf, 0, 0
            bar = _bar(range(1, cfg["loso_max_epochs"] + 1), progress, desc=f"{arch} fold {fi + 1}/{len(folds)}",
                       unit="epoch")
            for ep in bar:
                lt = _ens_epoch(model, opt, xtr, ytr, bs, gen)
                lv = _ens_loss(model, xva, yva)
                rec["train_loss"].append(lt)
                rec["val_loss"].append(lv)
                bar.set_postfix(train=f"{lt:.4g}", val=f"{lv:.4g}")
                log.info("%s fold %d epoch %d train %.5g val %.5g", arch, fi + 1, ep, lt, lv)
                if lv < best:
                    best, best_ep, since = lv, ep, 0
                else:
                    since += 1
                    if since >= cfg["patience"]:
                        break
            rec["best_epoch"] = best_ep
            rec["stopped_early"] = since >= cfg["patience"]
            tlog["loso"].append(rec)
            bests.append(best_ep)
        selected = max(1, scoring.round_half_away(float(np.mean(bests))))
        selected = min(selected, cfg["max_epochs"])
        tlog["loso_best_epochs"] = bests
    tlog["selected_epochs"] = selected
    model = _make_ensemble(arch, c, w, cfg, cfg["seed"])
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    gen = torch.Generator().manual_seed(cfg["seed"])
    tlog["final"] = {"train_loss": []}
    bar = _bar(range(1, selected + 1), progress, desc=f"{arch} final fit", unit="epoch")
    for ep in bar:
        lt = _ens_epoch(model, opt, xt, yt, bs, gen)
        tlog["final"]["train_loss"].append(lt)
        bar.set_postfix(train=f"{lt:.4g}")
        log.info("%s final epoch %d train %.5g", arch, ep, lt)
    return model.eval(), {"selected": selected, "trained": selected}


# ---------------------------------------------------------------------------------------------
# autoencoder


def train_ae(x, cfg, progress, tlog):
    c, w = x.shape[1], x.shape[2]
    torch.manual_seed(cfg["seed"])
    model = nets.ConvAE(c, w, hidden=cfg["hidden"], latent_channels=cfg["latent_channels"], kernels=cfg["kernels"],
                        latent_steps=cfg["latent_steps"], strides=cfg["strides"] or None)
    rng = np.random.default_rng(cfg["seed"])
    perm = rng.permutation(len(x))
    nv = max(1, int(round(cfg["val_fraction"] * len(x))))
    xt = torch.from_numpy(x)
    xva, xtr = xt[perm[:nv]], xt[perm[nv:]]
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    gen = torch.Generator().manual_seed(cfg["seed"])
    max_ep = cfg["epochs"] if cfg["epochs"] > 0 else cfg["max_epochs"]
    tlog.update(train_loss=[], val_loss=[], train_windows=len(xtr), val_windows=len(xva),
                strides=model.strides, lengths=model.lengths)
    best, best_ep, since, best_state = math.inf, 0, 0, None
    bar = _bar(range(1, max_ep + 1), progress, desc="ae-lof", unit="epoch")
    for ep in bar:
        model.train()
        tot = 0.0
        for b in _batches(len(xtr), cfg["batch_size"], gen):
            opt.zero_grad(set_to_none=True)
            _, rec = model(xtr[b])
            loss = F.mse_loss(rec, xtr[b])
            loss.backward()
            opt.step()
            tot += loss.item() * len(b)
        lt = tot / len(xtr)
        model.eval()
        with torch.no_grad():
            lv = sum(float(F.mse_loss(model(xva[i:i + 4096])[1], xva[i:i + 4096], reduction="sum"))
                     for i in range(0, len(xva), 4096)) / (len(xva) * c * w)
        tlog["train_loss"].append(lt)
        tlog["val_loss"].append(lv)
        bar.set_postfix(train=f"{lt:.4g}", val=f"{lv:.4g}")
        log.info("ae-lof epoch %d train %.5g val %.5g", ep, lt, lv)
        if lv < best:
            best, best_ep, since, best_state = lv, ep, 0, copy.deepcopy(model.state_dict())
        else:
            since += 1
            if cfg["epochs"] <= 0 and since >= cfg["patience"]:
                break
    model.load_state_dict(best_state)
    tlog["best_epoch"] = best_ep
    return model.eval(), {"selected": best_ep, "trained": len(tlog["train_loss"])}


# ---------------------------------------------------------------------------------------------
# GAN


def _gan_latent_steps(w: int, cfg: dict) -> int:
    return cfg["latent_steps"] if cfg["latent_steps"] > 0 else max(1, scoring.round_half_away(w / 5))


def train_gan(x, cfg, progress, tlog, checkpoint_dir: Path):
    c, w = x.shape[1], x.shape[2]
    torch.manual_seed(cfg["seed"])
    ls = _gan_latent_steps(w, cfg)
    G = nets.Generator(c, w, latent_channels=cfg["latent_channels"], hidden=cfg["g_hidden"], kernel=cfg["g_kernel"],
                       latent_steps=ls, slope=cfg["leaky_slope"])
    D = nets.Discriminator(c, w, hidden=cfg["d_hidden"], kernel=cfg["d_kernel"], stride=cfg["d_stride"],
                           dropout=cfg["dropout"])
    betas = (cfg["beta1"], cfg["beta2"])
    og = torch.optim.Adam(G.parameters(), lr=cfg["lr_g"], betas=betas)
    od = torch.optim.Adam(D.parameters(), lr=cfg["lr_d"], betas=betas)
    sg = torch.optim.lr_scheduler.ExponentialLR(og, gamma=cfg["lr_decay"])
    sd = torch.optim.lr_scheduler.ExponentialLR(od, gamma=cfg["lr_decay"])
    rng = np.random.default_rng(cfg["seed"])
    perm = rng.permutation(len(x))
    nv = max(1, int(round(cfg["val_fraction"] * len(x))))
    xt = torch.from_numpy(x)
    xva, xtr = xt[perm[:nv]], xt[perm[nv:]]
    gen = torch.Generator().manual_seed(cfg["seed"])
    zgen = torch.Generator().manual_seed(cfg["seed"] + 1)
    bce = nn.BCEWithLogitsLoss()
    tlog.update(d_loss=[], g_loss=[], d_real_val=[], d_fake=[], train_windows=len(xtr), val_windows=len(xva),
                checkpoints=[], latent_steps=ls)
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    bar = _bar(range(1, cfg["epochs"] + 1), progress, desc="gan", unit="epoch")
    for ep in bar:
        G.train()
        D.train()
        tl_d, tl_g, nb = 0.0, 0.0, 0
        for b in _batches(len(xtr), cfg["batch_size"], gen):
            real = xtr[b]
            n = len(b)
            z = torch.randn(n, cfg["latent_channels"], ls, generator=zgen)
            with torch.no_grad():
                fake = G(z)
            od.zero_grad(set_to_none=True)
            ld = bce(D(real), torch.ones(n, 1)) + bce(D(fake), torch.zeros(n, 1))
            ld.backward()
            od.step()
            lg_sum = 0.0
            for _ in range(cfg["g_steps"]):
                z = torch.randn(n, cfg["latent_channels"], ls, generator=zgen)
                og.zero_grad(set_to_none=True)
                lg = bce(D(G(z)), torch.ones(n, 1))
                lg.backward()
                og.step()
                lg_sum += lg.item()
            tl_d += ld.item()
            tl_g += lg_sum / cfg["g_steps"]
            nb += 1
        sg.step()
        sd.step()
        D.eval()
        G.eval()
        with torch.no_grad():
            dr = float(torch.sigmoid(D(xva[:4096])).mean())
            z = torch.randn(1024, cfg["latent_channels"], ls, generator=zgen)
            dfk = float(torch.sigmoid(D(G(z))).mean())
        tlog["d_loss"].append(tl_d / nb)
        tlog["g_loss"].append(tl_g / nb)
        tlog["d_real_val"].append(dr)
        tlog["d_fake"].append(dfk)
        bar.set_postfix(d=f"{tl_d / nb:.3f}", g=f"{tl_g / nb:.3f}", d_val=f"{dr:.3f}", d_fake=f"{dfk:.3f}")
        log.info("gan epoch %d d_loss %.4f g_loss %.4f D(val real) %.4f D(fake) %.4f", ep, tl_d / nb, tl_g / nb, dr, dfk)
        if cfg["checkpoint_every"] > 0 and (ep % cfg["checkpoint_every"] == 0 or ep == cfg["epochs"]):
            p = checkpoint_dir / f"epoch_{ep:04d}.pt"
            torch.save({"epoch": ep, "G": G.state_dict(), "D": D.state_dict(), "opt_g": og.state_dict(),
                        "opt_d": od.state_dict()}, p)
            tlog["checkpoints"].append(str(p))
    return D.eval(), {"selected": cfg["epochs"], "trained": cfg["epochs"]}


# ---------------------------------------------------------------------------------------------
# the whole fit


def window_length(ds: Dataset, cfg: dict) -> int:
    w = cfg["window"] or scoring.round_half_away(cfg["window_s"] * ds.sample_rate_hz)
    if w < 2:
        raise TrainError(f"window of {w} samples is too short")
    return w


def training_windows(arch: str, ds: Dataset, cfg: dict, w: int):
    if arch == "ensemble-gait-phase" and not ds.has_phase_labels:
        raise TrainError(
            f"ensemble-gait-phase needs gait phase labels, and the dataset {ds.path} has none: its trial files "
            "lack the label columns 'l_phase'/'r_phase' (or they are empty everywhere). Train a label-free "
            "architecture instead (ensemble-synthetic, ae-lof, gan)."
        )
    win = make_windows(ds, w, cfg["stride"])
    if len(win) == 0:
        raise TrainError(f"no training windows: every trial of {ds.path} is shorter than the window ({w} samples)")
    lo, hi = channel_bounds(ds)
    invalid = window_invalid(win.x, lo, hi)
    keep = ~invalid & (win.ood == 0)
    notes = {"windows_total": int(len(win)),
             "dropped_invalid": int(invalid.sum()),  # a non-finite value or one outside [min, max]
             "kept_with_refused_by_gate": int((keep & window_faults(win.x, lo, hi)).sum()),  # saturated/frozen: kept
             "dropped_ood_labelled": int((win.ood != 0).sum())}
    if arch == "ensemble-gait-phase":
        ph = np.isfinite(win.l_phase) & np.isfinite(win.r_phase)
        notes["dropped_no_phase"] = int((keep & ~ph).sum())
        keep &= ph
    win = win.select(keep)
    if cfg["max_train_windows"] and len(win) > cfg["max_train_windows"]:
        rng = np.random.default_rng(cfg["seed"])
        sel = np.sort(rng.choice(len(win), cfg["max_train_windows"], replace=False))
        notes["subsampled_from"] = int(len(win))
        win = win.select(sel)
    if len(win) < 2:
        raise TrainError("fewer than 2 usable training windows")
    return win, notes


def fit(arch: str, data_dir: str, out_dir: str, cfg: dict, val_dir: str | None = None, name: str | None = None,
        version: int = 1, progress: bool = True, checkpoint_dir: str | None = None,
        cache_dir: str | None = None) -> dict:
    t0 = time.time()
    torch.set_num_threads(cfg["threads"])
    torch.manual_seed(cfg["seed"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("manifest.json", "model.onnx", "lof_reference.npy", "golden_inputs.npy", "golden_scores.npy",
                  "tcn_weights.npy"):
        (out / stale).unlink(missing_ok=True)
    ds = load_dataset(data_dir, progress=progress)
    val = load_dataset(val_dir, progress=progress) if val_dir else None
    if val is not None and val.channel_names != ds.channel_names:
        raise TrainError(f"val dataset {val.path} has channels {val.channel_names}, training has {ds.channel_names}")
    w = window_length(ds, cfg)
    win, notes = training_windows(arch, ds, cfg, w)
    mean, std = fit_scaler(win.x)
    xs = standardise(win.x, mean, std)
    log.info("%s: %d training windows of %d x %d from %s", arch, len(xs), xs.shape[1], w, ds.path)
    tlog: dict = {"architecture": arch, "config": cfg}
    t_train = time.time()
    if arch.startswith("ensemble"):
        if arch == "ensemble-gait-phase":
            y = gait_phase_target(win.l_phase, win.r_phase)
        else:
            y = synthetic_target(win.x)[:, None]
        model, epochs = train_ensemble(arch, xs, y, win.subject, cfg, progress, tlog)
        export_module, outputs = nets.EnsembleExport(model), ["branches"]
    elif arch == "ae-lof":
        model, epochs = train_ae(xs, cfg, progress, tlog)
        export_module, outputs = nets.AEExport(model), ["latent", "reconstruction"]
    elif arch == "gan":
        ck = Path(checkpoint_dir) if checkpoint_dir else out.parent / f".{out.name}.checkpoints"
        model, epochs = train_gan(xs, cfg, progress, tlog, ck)
        export_module, outputs = nets.DOutput(model), ["d"]
    else:
        raise TrainError(f"unknown architecture {arch!r}")
    train_s = time.time() - t_train
    if cache_dir:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        torch.save(model.state_dict(), Path(cache_dir) / f"{name or arch}.pt")
    exporter = export_onnx(export_module, torch.from_numpy(xs[:2]), out / "model.onnx", outputs)

    if arch.startswith("ensemble"):
        score = {"head": "ensemble_variance", "output": "branches", "branches": cfg["n_branches"],
                 "heads": 2 if arch == "ensemble-gait-phase" else 1}
    elif arch == "ae-lof":
        score = {"head": "lof", "output": "latent", "latent_dim": model.latent_dim, "k": cfg["lof_k"],
                 "reference": "lof_reference.npy"}
    else:
        score = {"head": "one_minus_d", "output": "d"}
    manifest = {
        "format": "exogate-bundle", "format_version": 1,
        "name": name or arch, "version": int(version), "architecture": arch,
        "sample_rate_hz": ds.sample_rate_hz, "window": w,
        "channels": [c.to_json() for c in ds.channels],
        "scaler": {"mean": mean.tolist(), "std": std.tolist()},
        "onnx": {"file": "model.onnx", "input": "window"},
        "score": score, "threshold": 0.0,
        "median_filter": {"length": cfg["median_length"], "at_hop": cfg["median_at_hop"]},
        "calibration": {"kind": "identity"} if arch == "gan" else {"kind": "logistic", "steepness": 1.0},
        "golden": {"inputs": "golden_inputs.npy", "scores": "golden_scores.npy", "rtol": cfg["golden_rtol"],
                   "atol": cfg["golden_atol"]},
    }
    scorer = Scorer.__new__(Scorer)
    # threshold on the served path: ONNX Runtime outputs + numpy head
    t_post = time.time()
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = cfg["threads"]
    scorer.dir, scorer.m = out, manifest
    scorer.sess = ort.InferenceSession(str(out / "model.onnx"), opts, providers=["CPUExecutionProvider"])
    scorer.mean, scorer.std, scorer.score, scorer.reference = mean, std, score, None
    if arch == "ae-lof":
        lat = scorer.outputs(xs, "latent").astype(np.float64)
        m_ref = min(cfg["lof_reference_size"], len(lat)) if cfg["lof_reference_size"] > 0 else len(lat)
        rng = np.random.default_rng(cfg["seed"] + 11)
        sel = np.sort(rng.choice(len(lat), m_ref, replace=False))
        lof, ref = scoring.fit_lof(lat[sel], k=cfg["lof_k"])
        np.save(out / "lof_reference.npy", ref)
        scorer.reference = ref
        train_scores = scoring.lof_training_scores(lof)
        score["subsample"] = {"from": int(len(lat)), "kept": int(m_ref),
                              "method": f"uniform random without replacement, numpy default_rng(seed + 11 = "
                                        f"{cfg['seed'] + 11}), sorted; LOF fitted on the subsample"}
    else:
        train_scores = scorer.head(scorer.outputs(xs, score["output"]))
    threshold = scoring.threshold_of(train_scores)
    manifest["threshold"] = threshold
    tlog["train_scores"] = {"n": int(len(train_scores)), "mean": float(np.mean(train_scores)),
                            "p50": float(np.percentile(train_scores, 50)), "p99.5": threshold,
                            "max": float(np.max(train_scores))}

    # calibration and the val summary (on the served path), golden windows
    if val is not None:
        evaluation = calibrate_on_val(scorer, manifest, val, cfg["eval_hop"], progress)
    elif arch != "gan":
        evaluation = heuristic_calibration(manifest, train_scores)
    else:
        evaluation = {"calibration": {"method": "identity: p(OOD) = filtered 1 - D(x), no fit"}}
    golden, ginfo = pick_golden(val, win.x, w, cfg["golden_n"], cfg["seed"])
    write_golden(out, scorer, golden)
    if arch.startswith("ensemble"):
        # weights for the server's incremental (sample-by-sample) mode, verified there on load
        write_tcn_weights(out, model, manifest)
    post_s = time.time() - t_post

    manifest["provenance"] = {
        "dataset_id": ds.dataset_id, "dataset_sha256": ds.sha256,
        "dataset_sha256_method": "sha256 over index.json then each trial file's bytes, in index order",
        "dataset_path": str(ds.path), "val_dataset_id": val.dataset_id if val else None,
        "val_dataset_sha256": val.sha256 if val else None,
        "seed": cfg["seed"], "code_revision": _git_revision(), "date": _now(), "epochs": epochs,
        "train_windows": int(len(xs)), "window_stride": cfg["stride"], "window_notes": notes,
        "subjects": list(dict.fromkeys(win.subject.tolist())),
        "torch_version": torch.__version__, "exogate_train_version": __version__, "onnx_exporter": exporter,
        "torch_threads": cfg["threads"],
        "duration_s": round(time.time() - t0, 1), "train_duration_s": round(train_s, 1),
        "postprocess_duration_s": round(post_s, 1),
        "hyperparameters": cfg, "golden_windows": ginfo,
        "threshold": {"percentile": scoring.THRESHOLD_PERCENTILE, "interpolation": "numpy linear",
                      "n_scores": int(len(train_scores))},
    }
    if arch.startswith("ensemble"):
        manifest["provenance"]["tcn"] = {"kernel": nets.tcn_kernel_for(w, cfg["kernel"], cfg["dilations"]),
                                         "receptive_field": model.branches[0].receptive_field}
    manifest["evaluation"] = evaluation
    write_manifest(out, manifest)
    tlog["duration_s"] = manifest["provenance"]["duration_s"]
    (out / "training_log.json").write_text(json.dumps(tlog, indent=1, default=_json_default) + "\n")
    validate_bundle(out)
    log.info("%s: bundle written to %s in %.0f s (threshold %.6g)", arch, out, time.time() - t0, threshold)
    return manifest


def scorer_p(manifest: dict, f: np.ndarray) -> np.ndarray:
    cal = manifest["calibration"]
    if cal["kind"] == "identity":
        return np.clip(f, 0.0, 1.0)
    return scoring.logistic(f, manifest["threshold"], cal["steepness"])


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
