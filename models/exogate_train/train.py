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
from .judge import Baseline, judge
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
# budget and early stopping

# The automatic budget (budget_s = 0): seconds per training window, with a floor so that a small
# dataset still reaches min_steps. On the default data (13,527 / 26,973 / 13,527 windows) and this
# machine (2 shared cores, one torch thread; models/README.md, "Deviations from the paper"):
# ensembles 1,353 s each (a fold needs ~60 epochs, about an hour here, to converge: the budget, not
# patience, usually ends them), AE 674 s (it converges in 200-400 s), GAN 879 s (the default
# schedule takes 300-600 s).
AUTO_BUDGET = {"ensemble": (0.1, 120.0), "ae-lof": (0.025, 60.0), "gan": (0.065, 120.0)}


def _budget_kind(arch: str) -> str:
    return "ensemble" if arch.startswith("ensemble") else arch


def auto_budget_s(arch: str, n_windows: int) -> float:
    """The automatic training budget in seconds: max(floor, per-window seconds x training windows)."""
    per, floor = AUTO_BUDGET[_budget_kind(arch)]
    return float(max(floor, per * n_windows))


def training_budget(arch: str, n_windows: int, cfg: dict) -> tuple[float, str]:
    """(seconds, the rule that gave them): `budget_s` if > 0, else auto_budget_s."""
    if cfg["budget_s"] > 0:
        return float(cfg["budget_s"]), "budget_s"
    per, floor = AUTO_BUDGET[_budget_kind(arch)]
    return auto_budget_s(arch, n_windows), f"automatic: max({floor:g} s, {per:g} s x {n_windows} training windows)"


def _steps_per_epoch(n: int, bs: int) -> int:
    return max(1, math.ceil(n / bs))


def _num(v: float):
    """An int when whole, else 2 decimals (epochs in the log and the manifest)."""
    return int(round(v)) if abs(v - round(v)) < 1e-9 else round(float(v), 2)


def _run_steps(step, n: int, bs: int, gen, deadline: float, *, evaluate=None, patience: int = 0, min_steps: int = 0,
               eval_steps: int = 1, max_epochs: int = 0, fixed_epochs: int = 0, snapshot=None, progress=False,
               desc: str = "", log_name: str = "") -> dict:
    """Optimiser steps `step(batch_indices) -> loss` over reshuffled epochs of n windows.

    The held-out loss `evaluate()` is computed every max(1, ceil(eval_steps / steps per epoch))
    epochs, i.e. every max(1 epoch, eval_steps steps), and once more where the run stops. It stops:
    "patience" (converged) after `patience` evaluations without improvement, never before
    `min_steps` steps; "schedule" after `fixed_epochs` epochs (> 0: patience and min_steps ignored);
    "cap" after `max_epochs` epochs (> 0); "budget" at the first step that ends past `deadline`
    (time.monotonic()). `snapshot()` is taken at each new best held-out loss."""
    spe = _steps_per_epoch(n, bs)
    every = max(1, math.ceil(eval_steps / spe))
    t0 = time.monotonic()
    rec = {"steps_per_epoch": spe, "eval_every_epochs": every, "step": [], "train_loss": [], "val_loss": [],
           "elapsed_s": []}
    steps, tot, cnt = 0, 0.0, 0
    best, best_step, since, snap = math.inf, 0, 0, None
    stop = None
    limit_epochs = fixed_epochs if fixed_epochs > 0 else max_epochs
    bar = tqdm(total=limit_epochs * spe if limit_epochs > 0 else None, disable=not progress, mininterval=5,
               unit="step", desc=desc)
    ep = 0
    while stop is None:
        ep += 1
        last_epoch = limit_epochs > 0 and ep >= limit_epochs
        for i, b in enumerate(_batches(n, bs, gen)):
            tot += step(b) * len(b)
            cnt += len(b)
            steps += 1
            bar.update(1)
            if time.monotonic() >= deadline and not (last_epoch and i == spe - 1):
                stop = "budget"
                break
        if stop is None and limit_epochs > 0 and ep >= limit_epochs:
            stop = "schedule" if fixed_epochs > 0 else "cap"
        if ep % every == 0 or stop is not None:
            lt = tot / max(cnt, 1)
            tot, cnt = 0.0, 0
            rec["step"].append(steps)
            rec["train_loss"].append(lt)
            rec["elapsed_s"].append(round(time.monotonic() - t0, 2))
            if evaluate is not None:
                lv = float(evaluate())
                rec["val_loss"].append(lv)
                if lv < best:
                    best, best_step, since = lv, steps, 0
                    if snapshot is not None:
                        snap = snapshot()
                else:
                    since += 1
                bar.set_postfix(train=f"{lt:.4g}", val=f"{lv:.4g}")
                log.info("%s step %d (epoch %s) train %.5g val %.5g", log_name, steps, _num(steps / spe), lt, lv)
                if stop is None and fixed_epochs <= 0 and since >= patience and steps >= min_steps:
                    stop = "patience"
            else:
                bar.set_postfix(train=f"{lt:.4g}")
                log.info("%s step %d (epoch %s) train %.5g", log_name, steps, _num(steps / spe), lt)
    bar.close()
    if evaluate is None:
        best_step = steps
    rec.update(stopped_by=stop, steps=steps, epochs=_num(steps / spe), seconds=round(time.monotonic() - t0, 1),
               best_step=best_step, best_epoch=_num(best_step / spe),
               best_val_loss=best if math.isfinite(best) else None, evals_since_best=since)
    if evaluate is None:
        del rec["val_loss"], rec["best_val_loss"], rec["evals_since_best"]
    rec["_snapshot"] = snap
    return rec


def _public(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if not k.startswith("_")}


def _summary_of(rec: dict) -> dict:
    keys = ("stopped_by", "steps", "epochs", "seconds", "best_step", "best_epoch", "best_val_loss", "evals_since_best",
            "steps_per_epoch")
    return {k: rec[k] for k in keys if k in rec}


def _fmt_n(v) -> str:
    return f"{int(v):,}"


def _fmt_s(v) -> str:
    return f"{v:,.0f} s" if v >= 10 else f"{v:.1f} s"


def _fmt_ep(v) -> str:
    return f"{v:,}" if isinstance(v, int) else f"{v:,.2f}".rstrip("0").rstrip(".")


def _plural(v, word: str) -> str:
    return f"{_fmt_ep(v)} {word}" + ("" if v == 1 else "s")


def _falling(rec: dict, patience: int) -> str:
    since = rec.get("evals_since_best", 0)
    if since == 0:
        return "the held-out loss was still falling"
    return (f"the held-out loss had not improved for {_plural(since, 'evaluation')} "
            f"(best at step {_fmt_n(rec['best_step'])}; patience {patience})")


def describe_training(epochs: dict) -> str:
    """One line for a human: how the training stopped (converged, stopped by the budget, by a cap, or
    a fixed schedule), with steps and seconds. `epochs`: a train_* function's dict (the manifest's
    provenance.epochs)."""
    if "stopped_by" not in epochs:  # a bundle from before the budget
        return f"{_plural(epochs.get('trained', 0), 'epoch')} (selected {epochs.get('selected')})"
    stop, steps, secs = epochs["stopped_by"], epochs["steps"], epochs["seconds"]
    budget = f"STOPPED BY THE BUDGET ({_fmt_s(epochs['budget_s'])})"
    raise_it = "raise --budget-s"
    method = epochs.get("method")
    if method == "schedule":  # GAN
        gsteps = f"{_fmt_n(steps)} discriminator and {_fmt_n(epochs['generator_steps'])} generator steps"
        if stop == "budget":
            return (f"{budget} after {_fmt_ep(epochs['trained'])} of the fixed schedule's "
                    f"{_plural(epochs['schedule_epochs'], 'epoch')} ({gsteps}, {_fmt_s(secs)}): the schedule was not "
                    f"finished; {raise_it}")
        return (f"fixed schedule: {_plural(epochs['trained'], 'epoch')} ({gsteps}, {_fmt_s(secs)}); "
                f"no held-out loss to stop on")
    if method == "leave-subject-out":  # ensembles
        final = epochs["final"]
        fit_all = f"final fit {_plural(epochs['selected'], 'epoch')} on all subjects"
        if final["stopped_by"] == "budget":
            fit_all = (f"final fit on all subjects cut at {_fmt_ep(final['epochs'])} of its "
                       f"{_plural(epochs['selected'], 'epoch')}")
        if epochs.get("selected_rule") == "epochs":
            head = f"fixed schedule: {_plural(epochs['selected'], 'epoch')} (--epochs) on all subjects"
            if stop == "budget":
                return f"{budget} after {_fmt_n(steps)} steps ({_fmt_s(secs)}): {fit_all}; {raise_it}"
            return f"{head}, {_fmt_n(steps)} steps, {_fmt_s(secs)}"
        folds = epochs["folds"]
        bests = ", ".join(_fmt_ep(f["best_epoch"]) for f in folds)
        what = (f"{len(folds)} leave-subject-out folds (best held-out loss at epochs {bests}, "
                f"patience {epochs['patience']})")
        if stop == "patience":
            return f"converged after {_fmt_n(steps)} steps ({_fmt_s(secs)}): {what}, {fit_all}"
        if stop == "budget":
            cut = [f for f in folds if f["stopped_by"] == "budget"]
            why = (f"fold {folds.index(cut[0]) + 1}: {_falling(cut[0], epochs['patience'])}" if cut
                   else "the folds converged but the final fit did not finish")
            return f"{budget} after {_fmt_n(steps)} steps ({_fmt_s(secs)}): {what}, {fit_all}; {why}; {raise_it}"
        return f"STOPPED BY A CAP ({epochs['cap']}) after {_fmt_n(steps)} steps ({_fmt_s(secs)}): {what}, {fit_all}"
    # AE: early stopping on the held-out split
    at = f"best held-out loss at step {_fmt_n(epochs['best_step'])}"
    done = f"{_fmt_n(steps)} steps ({_plural(epochs['trained'], 'epoch')}, {_fmt_s(secs)}; {at})"
    if stop == "patience":
        return f"converged after {done}"
    if stop == "budget":
        return f"{budget} after {done}: {_falling(epochs, epochs['patience'])}; {raise_it}"
    if stop == "cap":
        return f"STOPPED BY A CAP ({epochs['cap']}) after {done}: {_falling(epochs, epochs['patience'])}"
    return f"fixed schedule: {_plural(epochs['trained'], 'epoch')} (--epochs), {done}, best weights kept"


# ---------------------------------------------------------------------------------------------
# ensemble


def _make_ensemble(arch: str, c: int, w: int, cfg: dict, seed: int) -> nets.Ensemble:
    torch.manual_seed(seed)
    gait = arch == "ensemble-gait-phase"
    k = nets.tcn_kernel_for(w, cfg["kernel"], cfg["dilations"])
    return nets.Ensemble(c, w, heads=2 if gait else 1, tanh=gait, n_branches=cfg["n_branches"],
                         filters=cfg["filters"], kernel=k, dilations=cfg["dilations"])


def _ens_step(model, opt, x, y):
    """One optimiser step on a batch; returns a closure over the batch indices."""
    def step(b):
        model.train()
        xb, yb = x[b], y[b]
        opt.zero_grad(set_to_none=True)
        out = model(xb)  # [b, B, H]
        loss = F.mse_loss(out, yb[:, None, :].expand_as(out))
        loss.backward()
        opt.step()
        return loss.item()
    return step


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
    """Leave-subject-out early stopping within the budget, then a final fit on all subjects.

    Each fold trains on the other subjects until its held-out subjects' MSE has not improved for
    `patience` evaluations (every max(1 epoch, eval_steps steps), at least min_steps steps); the
    final fit trains round(mean of the folds' best epochs) epochs on every subject. The budget is
    shared out in proportion to the windows each stage trains on (fold i ends at the budget's
    cumulative share; time a fold leaves passes to the next ones and to the final fit)."""
    t_start = time.monotonic()
    c, w = x.shape[1], x.shape[2]
    xt, yt = torch.from_numpy(x), torch.from_numpy(y.astype(np.float32))
    bs, n = cfg["batch_size"], len(x)
    budget, budget_rule = training_budget(arch, n, cfg)
    deadline = t_start + budget
    selected = cfg["epochs"]
    tlog["loso"] = []
    folds_out, capped = [], []
    if selected <= 0:
        subjects = list(dict.fromkeys(subj.tolist()))
        if len(subjects) < 2:
            raise TrainError("leave-subject-out early stopping needs at least 2 subjects; pass --epochs N")
        folds = subject_folds(subjects, cfg["loso_folds"])
        sizes = [int((~np.isin(subj, held)).sum()) for held in folds]
        share, done = sum(sizes) + n, 0
        bests = []
        for fi, held in enumerate(folds):
            done += sizes[fi]
            tr = torch.from_numpy(~np.isin(subj, held))
            va = ~tr
            model = _make_ensemble(arch, c, w, cfg, cfg["seed"] + 1000 * (fi + 1))
            opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
            gen = torch.Generator().manual_seed(cfg["seed"] + fi + 1)
            xtr, ytr, xva, yva = xt[tr], yt[tr], xt[va], yt[va]
            r = _run_steps(_ens_step(model, opt, xtr, ytr), len(xtr), bs, gen, t_start + budget * done / share,
                           evaluate=lambda: _ens_loss(model, xva, yva), patience=cfg["patience"],
                           min_steps=cfg["min_steps"], eval_steps=cfg["eval_steps"], max_epochs=cfg["loso_max_epochs"],
                           progress=progress, desc=f"{arch} fold {fi + 1}/{len(folds)}",
                           log_name=f"{arch} fold {fi + 1}")
            rec = {"held_out": held, "train_windows": int(tr.sum()), "val_windows": int(va.sum()), **_public(r)}
            tlog["loso"].append(rec)
            folds_out.append({"held_out": held, **_summary_of(r)})
            if r["stopped_by"] == "cap":
                capped.append(f"--loso-max-epochs {cfg['loso_max_epochs']}")
            bests.append(r["best_step"] / r["steps_per_epoch"])
        selected = max(1, scoring.round_half_away(float(np.mean(bests))))
        if cfg["max_epochs"] > 0 and selected > cfg["max_epochs"]:
            selected = cfg["max_epochs"]
            capped.append(f"--max-epochs {cfg['max_epochs']}")
        tlog["loso_best_epochs"] = [_num(b) for b in bests]
    tlog["selected_epochs"] = selected
    model = _make_ensemble(arch, c, w, cfg, cfg["seed"])
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    gen = torch.Generator().manual_seed(cfg["seed"])
    r = _run_steps(_ens_step(model, opt, xt, yt), n, bs, gen, deadline, fixed_epochs=selected, progress=progress,
                   desc=f"{arch} final fit", log_name=f"{arch} final")
    tlog["final"] = _public(r)
    final = {k: r[k] for k in ("stopped_by", "steps", "epochs", "seconds", "steps_per_epoch")}
    stops = [f["stopped_by"] for f in folds_out] + [r["stopped_by"]]
    stopped_by = ("budget" if "budget" in stops else "cap" if capped else "schedule" if cfg["epochs"] > 0
                  else "patience")
    out = {"selected": selected, "trained": r["epochs"], "stopped_by": stopped_by,
           "converged": stopped_by == "patience", "method": "leave-subject-out",
           "selected_rule": "epochs" if cfg["epochs"] > 0 else "round(mean of the folds' best epochs)",
           "steps": sum(f["steps"] for f in folds_out) + r["steps"],
           "seconds": round(time.monotonic() - t_start, 1), "budget_s": round(budget, 1), "budget_rule": budget_rule,
           "patience": cfg["patience"], "min_steps": cfg["min_steps"], "eval_steps": cfg["eval_steps"],
           "folds": folds_out, "final": final}
    if capped:
        out["cap"] = ", ".join(dict.fromkeys(capped))
    tlog["stopping"] = {**out, "summary": describe_training(out)}
    log.info("%s: %s", arch, tlog["stopping"]["summary"])
    return model.eval(), out


# ---------------------------------------------------------------------------------------------
# autoencoder


def train_ae(x, cfg, progress, tlog):
    """Early stopping on the held-out 20 % (patience evaluations every max(1 epoch, eval_steps
    steps), at least min_steps steps), within the budget; the best held-out state is kept."""
    t_start = time.monotonic()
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
    budget, budget_rule = training_budget("ae-lof", len(x), cfg)
    tlog.update(train_windows=len(xtr), val_windows=len(xva), strides=model.strides, lengths=model.lengths)

    def step(b):
        model.train()
        opt.zero_grad(set_to_none=True)
        _, rec = model(xtr[b])
        loss = F.mse_loss(rec, xtr[b])
        loss.backward()
        opt.step()
        return loss.item()

    @torch.no_grad()
    def evaluate():
        model.eval()
        return sum(float(F.mse_loss(model(xva[i:i + 4096])[1], xva[i:i + 4096], reduction="sum"))
                   for i in range(0, len(xva), 4096)) / (len(xva) * c * w)

    r = _run_steps(step, len(xtr), cfg["batch_size"], gen, t_start + budget, evaluate=evaluate,
                   patience=cfg["patience"], min_steps=cfg["min_steps"], eval_steps=cfg["eval_steps"],
                   max_epochs=cfg["max_epochs"], fixed_epochs=cfg["epochs"],
                   snapshot=lambda: copy.deepcopy(model.state_dict()), progress=progress, desc="ae-lof",
                   log_name="ae-lof")
    if r["_snapshot"] is not None:  # else no finite held-out loss: the last state
        model.load_state_dict(r["_snapshot"])
    tlog.update(_public(r))
    out = {"selected": r["best_epoch"], "trained": r["epochs"], "stopped_by": r["stopped_by"],
           "converged": r["stopped_by"] == "patience", "method": "held-out",
           "steps": r["steps"], "seconds": round(time.monotonic() - t_start, 1), "budget_s": round(budget, 1),
           "budget_rule": budget_rule, "best_step": r["best_step"], "best_val_loss": r["best_val_loss"],
           "evals_since_best": r["evals_since_best"], "patience": cfg["patience"], "min_steps": cfg["min_steps"],
           "eval_steps": cfg["eval_steps"], "steps_per_epoch": r["steps_per_epoch"]}
    if r["stopped_by"] == "cap":
        out["cap"] = f"--max-epochs {cfg['max_epochs']}"
    tlog["stopping"] = {**out, "summary": describe_training(out)}
    log.info("ae-lof: %s", tlog["stopping"]["summary"])
    return model.eval(), out


# ---------------------------------------------------------------------------------------------
# GAN


def _gan_latent_steps(w: int, cfg: dict) -> int:
    return cfg["latent_steps"] if cfg["latent_steps"] > 0 else max(1, scoring.round_half_away(w / 5))


def gan_schedule_epochs(n_train: int, cfg: dict) -> int:
    """The GAN's fixed schedule in epochs: `epochs` if > 0, else max(schedule_epochs, the epochs
    that reach min_steps discriminator steps)."""
    if cfg["epochs"] > 0:
        return cfg["epochs"]
    spe = _steps_per_epoch(n_train, cfg["batch_size"])
    return max(cfg["schedule_epochs"], math.ceil(cfg["min_steps"] / spe))


def train_gan(x, cfg, progress, tlog, checkpoint_dir: Path):
    """A fixed schedule (there is no held-out loss to stop on), stopped by the budget if it gets
    there first. A period is max(1 epoch, eval_steps discriminator steps) in whole epochs: the
    learning rates decay once per period (to lr x lr_decay ** the schedule's epochs at its end),
    D(val real) is logged per period, checkpoints every checkpoint_every periods and at the end."""
    t_start = time.monotonic()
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
    rng = np.random.default_rng(cfg["seed"])
    perm = rng.permutation(len(x))
    nv = max(1, int(round(cfg["val_fraction"] * len(x))))
    xt = torch.from_numpy(x)
    xva, xtr = xt[perm[:nv]], xt[perm[nv:]]
    gen = torch.Generator().manual_seed(cfg["seed"])
    zgen = torch.Generator().manual_seed(cfg["seed"] + 1)
    bce = nn.BCEWithLogitsLoss()
    budget, budget_rule = training_budget("gan", len(x), cfg)
    deadline = t_start + budget
    spe = _steps_per_epoch(len(xtr), cfg["batch_size"])
    epochs = gan_schedule_epochs(len(xtr), cfg)
    every = max(1, math.ceil(cfg["eval_steps"] / spe))
    # the learning rates end at lr x lr_decay ** (the schedule's epochs) whatever the data size: one
    # decay of lr_decay per period when a period is an epoch, spread over the periods otherwise (a
    # small dataset extended to min_steps, or periods of several epochs)
    ref_epochs = cfg["epochs"] if cfg["epochs"] > 0 else cfg["schedule_epochs"]
    gamma = cfg["lr_decay"] ** (ref_epochs / math.ceil(epochs / every))
    sg = torch.optim.lr_scheduler.ExponentialLR(og, gamma=gamma)
    sd = torch.optim.lr_scheduler.ExponentialLR(od, gamma=gamma)
    schedule = (f"fixed schedule: {epochs} epochs (--epochs)" if cfg["epochs"] > 0 else
                f"fixed schedule: {epochs} epochs (max(schedule_epochs {cfg['schedule_epochs']}, "
                f"min_steps {cfg['min_steps']} / {spe} steps per epoch))")
    tlog.update(d_loss=[], g_loss=[], d_real_val=[], d_fake=[], epoch=[], train_windows=len(xtr),
                val_windows=len(xva), checkpoints=[], latent_steps=ls, steps_per_epoch=spe, period_epochs=every,
                lr_decay_per_period=gamma)
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=epochs * spe, disable=not progress, mininterval=5, unit="step", desc="gan")
    steps, stop, ep, period = 0, None, 0, 0
    tl_d, tl_g, nb = 0.0, 0.0, 0
    while stop is None:
        ep += 1
        G.train()
        D.train()
        for i, b in enumerate(_batches(len(xtr), cfg["batch_size"], gen)):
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
            steps += 1
            bar.update(1)
            if time.monotonic() >= deadline and not (ep >= epochs and i == spe - 1):
                stop = "budget"
                break
        if stop is None and ep >= epochs:
            stop = "schedule"
        if ep % every != 0 and stop is None:
            continue
        period += 1
        sg.step()
        sd.step()
        D.eval()
        G.eval()
        with torch.no_grad():
            dr = float(torch.sigmoid(D(xva[:4096])).mean())
            z = torch.randn(1024, cfg["latent_channels"], ls, generator=zgen)
            dfk = float(torch.sigmoid(D(G(z))).mean())
        tlog["epoch"].append(_num(steps / spe))
        tlog["d_loss"].append(tl_d / nb)
        tlog["g_loss"].append(tl_g / nb)
        tlog["d_real_val"].append(dr)
        tlog["d_fake"].append(dfk)
        bar.set_postfix(d=f"{tl_d / nb:.3f}", g=f"{tl_g / nb:.3f}", d_val=f"{dr:.3f}", d_fake=f"{dfk:.3f}")
        log.info("gan epoch %s d_loss %.4f g_loss %.4f D(val real) %.4f D(fake) %.4f", _num(steps / spe), tl_d / nb,
                 tl_g / nb, dr, dfk)
        tl_d, tl_g, nb = 0.0, 0.0, 0
        if cfg["checkpoint_every"] > 0 and (period % cfg["checkpoint_every"] == 0 or stop is not None):
            p = checkpoint_dir / f"epoch_{math.ceil(steps / spe):04d}.pt"
            torch.save({"epoch": _num(steps / spe), "step": steps, "G": G.state_dict(), "D": D.state_dict(),
                        "opt_g": og.state_dict(), "opt_d": od.state_dict()}, p)
            tlog["checkpoints"].append(str(p))
    bar.close()
    out = {"selected": epochs, "trained": _num(steps / spe), "stopped_by": stop, "converged": False,
           "method": "schedule", "schedule": schedule, "schedule_epochs": epochs, "steps": steps,
           "generator_steps": steps * cfg["g_steps"], "seconds": round(time.monotonic() - t_start, 1),
           "budget_s": round(budget, 1), "budget_rule": budget_rule, "min_steps": cfg["min_steps"],
           "steps_per_epoch": spe}
    tlog["stopping"] = {**out, "summary": describe_training(out)}
    log.info("gan: %s", tlog["stopping"]["summary"])
    return D.eval(), out


# ---------------------------------------------------------------------------------------------
# the whole fit


def resolve_spans(cfg: dict, rate_hz: float) -> dict:
    """The method is in seconds: the training stride and the calibration hop in samples at the
    dataset's rate, unless given in samples (`stride`, `eval_hop` > 0)."""
    cfg = dict(cfg)
    cfg["stride"] = cfg["stride"] or scoring.samples_of(cfg["stride_s"], rate_hz)
    cfg["eval_hop"] = cfg["eval_hop"] or scoring.samples_of(cfg["eval_hop_s"], rate_hz)
    return cfg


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
    cfg = resolve_spans(cfg, ds.sample_rate_hz)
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
    elif arch == "baseline-lof":
        # nothing to learn: the "network" computes each window's per-channel mean and std
        model = nets.WindowStats()
        epochs = {"selected": 0, "trained": 0, "steps": 0, "stopped_by": "no training", "method": "window statistics + LOF"}
        tlog["stopping"] = {**epochs, "summary": "no training (window statistics + LOF)"}
        export_module, outputs = model, ["features"]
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
    elif arch == "baseline-lof":
        score = {"head": "lof", "output": "features", "latent_dim": 2 * xs.shape[1], "k": cfg["lof_k"],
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
        "median_filter": {"seconds": cfg["median_s"]},
        "window_s": w / ds.sample_rate_hz,
        "decision": {"hold_s": cfg["hold_s"], "ramp_s": cfg["ramp_s"]},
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
    if score["head"] == "lof":
        lat = scorer.outputs(xs, score["output"]).astype(np.float64)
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
    judgement = None
    if val is not None:
        vt = score_dataset(scorer, val, w, cfg["eval_hop"], progress, desc="scoring val")
        evaluation = calibrate_on_val(scorer, manifest, val, cfg["eval_hop"], progress, trials=vt)
        # judged before it is served: the same figures for the baseline on the same windows
        median_n = scoring.median_len(manifest, cfg["eval_hop"])
        base = bt = None
        if arch != "baseline-lof":
            base = Baseline(xs, mean, std, k=cfg.get("lof_k", 20), reference_size=cfg.get("lof_reference_size", 2000),
                            seed=cfg["seed"])
            bt = score_dataset(base, val, w, cfg["eval_hop"], False)
        judgement = judge(arch, vt, threshold, median_n, cfg["eval_hop"], base, bt)
        evaluation["judgement"] = judgement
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
    # what the shape adaptation chose for this window length (models/README.md, the architectures)
    manifest["provenance"]["spans"] = {
        "window_s": w / ds.sample_rate_hz, "window": w, "stride": cfg["stride"], "eval_hop": cfg["eval_hop"],
        "median_filter_samples": scoring.median_samples(manifest["median_filter"], ds.sample_rate_hz)}
    if arch == "ae-lof":
        manifest["provenance"]["shape"] = {"strides": list(model.strides), "lengths": list(model.lengths),
                                           "latent_dim": model.latent_dim}
    elif arch == "gan":
        manifest["provenance"]["shape"] = {"latent_steps": tlog.get("latent_steps")}
    manifest["evaluation"] = evaluation
    write_manifest(out, manifest)
    tlog["duration_s"] = manifest["provenance"]["duration_s"]
    (out / "training_log.json").write_text(json.dumps(tlog, indent=1, default=_json_default) + "\n")
    validate_bundle(out)
    log.info("%s: bundle written to %s in %.0f s (threshold %.6g)", arch, out, time.time() - t0, threshold)
    if judgement is not None:
        v = judgement["verdict"]
        if v["below_baseline"]:
            log.warning("!" * 78)
            log.warning("%s", v["line"])
            log.warning("this model ranks ID against OOD WORSE than LOF on per-channel window mean/std: do not "
                        "serve it as it is (train longer, check the data) or serve baseline-lof")
            log.warning("!" * 78)
        else:
            log.info("%s", v["line"])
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
