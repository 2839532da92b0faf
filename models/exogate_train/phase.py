"""The controller's gait-phase model: `exogate-train fit-phase` / `evaluate-phase`.

A small causal dilated TCN ensemble (`nets.Ensemble`, 16 channels, 4 tanh heads per branch) that
the server runs per stream one sample at a time with its native incremental kernel
(server/gate/src/tcn.rs, weights in `incremental.tcn_weights`' layout). Each branch predicts, at
the current (last) sample, [sin_left, sin_right, cos_left, cos_right] = sin/cos(2 pi phase); the
ensemble's phase per leg is atan2(mean sin, mean cos) / (2 pi) mod 1 and its spread the RMS
circular deviation of the branches' own phases from it.

Semantics of the exported model: the branch outputs at a window's last sample given zero history
before it (`TCNBranch.forward(full=True)`, the incremental kernel started from a zero state). With
a receptive field RF <= the window, that is the output at any sample t >= RF - 1 of a trial run
from its start, which is what the dense training below fits (valid convolutions over crops, the
head at every time step past the receptive field, the loss over all of them).

Training: data/train only (ID windows), a fixed number of optimiser steps (Adam, linear warm-up then
cosine decay), crops drawn by a seeded numpy Generator, model init by torch.manual_seed, one torch
thread: byte-identical weights for a seed on one machine. The snapshot with the lowest val circular
phase RMSE (ID windows whose last sample has phase labels on both legs) is exported.

Evaluation (`evaluate_dataset`, `evaluate-phase`) is numpy only: a numpy forward of the TCN from
`tcn_weights.npy` and the manifest (the served path), no torch.

Bundle (`models/controller/phase/<version>`): manifest.json, tcn_weights.npy, golden_inputs.npy
(float32 [N, window, channels], raw sensor units), golden_outputs.npy (float32 [N, B, 4]).
"""

from __future__ import annotations

import copy
import datetime as dt
import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from .jsonio import json_clean

from . import __version__
from .data import (Dataset, channel_bounds, fit_scaler, load_dataset, standardise, window_ends, window_faults,
                   window_gaps)

log = logging.getLogger("exogate_train")

FORMAT = "exogate-phase-model"
FORMAT_VERSION = 1
OUTPUTS = ["sin_left", "sin_right", "cos_left", "cos_right"]
HEADS = 4
CHANNELS = 16
WINDOW_S = 1.0  # the gate's window: 175 samples at 175 Hz; the receptive field must fit in it
MAX_RF = 175
GOLDEN_ID = 8
GOLDEN_OTHER = 8
GOLDEN_ATOL = 1e-4
REFERENCE_MANIFEST = Path(__file__).resolve().parents[1] / "repository" / "ensemble-gait-phase" / "1" / "manifest.json"

# the chosen configuration (models/README.md, "The controller's phase model")
DEFAULTS = {
    "branches": 3,
    "filters": 8,
    "kernel": 12,
    "dilations": [1, 2, 4, 8],
    "steps": 4000,
    "batch": 16,  # crops per step
    "crop_outputs": 128,  # supervised time steps per crop (the crop is receptive_field - 1 + this long)
    "lr": 3e-3,
    "weight_decay": 0.0,
    "warmup_frac": 0.05,
    "eval_every": 200,  # steps between val evaluations (and once at the end)
    "eval_hop": 1,  # val windows end at every sample
    "seed": 0,
    "threads": 1,
}


class PhaseError(RuntimeError):
    pass


# ---------------------------------------------------------------------------------------------
# circular phase arithmetic


def circular_error(pred, true) -> np.ndarray:
    """e = ((pred - true + 0.5) mod 1) - 0.5, in strides (phases in [0, 1))."""
    return np.mod(np.asarray(pred, np.float64) - np.asarray(true, np.float64) + 0.5, 1.0) - 0.5


def circular_rmse_pct(pred, true) -> float:
    e = circular_error(pred, true)
    return float(np.sqrt(np.mean(e ** 2)) * 100.0) if e.size else float("nan")


def phase_of(sin, cos) -> np.ndarray:
    return np.mod(np.arctan2(sin, cos) / (2 * np.pi), 1.0)


def ensemble_phase(branches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """branches [..., B, 4] ([sin_l, sin_r, cos_l, cos_r]) -> (phase [..., 2], spread [..., 2]):
    phase = atan2(mean sin, mean cos) / (2 pi) mod 1 per leg; spread = sqrt(mean over branches of
    the squared circular error of each branch's own phase against it), in strides."""
    b = np.asarray(branches, np.float64)
    s, c = b[..., 0:2], b[..., 2:4]
    ph = phase_of(s.mean(axis=-2), c.mean(axis=-2))
    pb = phase_of(s, c)
    spread = np.sqrt(np.mean(circular_error(pb, ph[..., None, :]) ** 2, axis=-2))
    return ph, spread


def phase_targets(l_phase: np.ndarray, r_phase: np.ndarray) -> np.ndarray:
    """[..., 4]: sin(2 pi phase) left, right, cos(2 pi phase) left, right."""
    a = 2 * np.pi * np.stack([l_phase, r_phase], axis=-1)
    return np.concatenate([np.sin(a), np.cos(a)], axis=-1)


def receptive_field(kernel: int, dilations) -> int:
    return 1 + (kernel - 1) * sum(dilations)


def lane_macs(spec: dict) -> int:
    """The kernel's cost per sample: layer 0 = ceil(B F / 32) 32 C K; each later layer =
    B ceil(F / 32) 32 F K (32-lane SIMD blocks)."""
    b, f, k, c = spec["branches"], spec["filters"], spec["kernel"], spec["channels"]
    lanes = lambda n: math.ceil(n / 32) * 32  # noqa: E731
    cost = lanes(b * f) * c * k
    cost += (len(spec["dilations"]) - 1) * b * lanes(f) * f * k
    return int(cost)


# ---------------------------------------------------------------------------------------------
# the numpy forward (the served path)


def unpack_weights(w: np.ndarray, spec: dict) -> list[dict]:
    """Per branch {"layers": [(W [F, c, K], bias, scale, shift)], "head": (W [H, F], b [H])} from the
    flat `tcn_weights.npy` (incremental.py's layout); raises if the length does not match."""
    w = np.asarray(w)
    c, f, k, h = spec["channels"], spec["filters"], spec["kernel"], spec["heads"]
    pos = 0

    def take(n, shape=None):
        nonlocal pos
        if pos + n > w.size:
            raise PhaseError(f"tcn_weights: {w.size} values, the spec needs more")
        a = w[pos:pos + n].astype(np.float64)
        pos += n
        return a.reshape(shape) if shape else a

    out = []
    for _ in range(spec["branches"]):
        layers, cin = [], c
        for _ in spec["dilations"]:
            layers.append((take(f * cin * k, (f, cin, k)), take(f), take(f), take(f)))
            cin = f
        out.append({"layers": layers, "head": (take(h * f, (h, f)), take(h))})
    if pos != w.size:
        raise PhaseError(f"tcn_weights: {w.size} values, the spec needs {pos}")
    return out


def numpy_forward(branches: list[dict], spec: dict, x: np.ndarray, dtype=np.float64) -> np.ndarray:
    """x [N, C, T] standardised -> [N, T, B, H]: the branch outputs at every sample t with zero
    history before sample 0 (each layer's input zero-padded on the left by (K - 1) d), i.e.
    TCNBranch.forward(full=True) of the window x[..., :t + 1]. float64 unless `dtype` says
    otherwise (float32 measures what the server's float arithmetic changes)."""
    x = np.asarray(x, dtype)
    n, _, t = x.shape
    k = spec["kernel"]
    outs = []
    for br in branches:
        h = x
        for (wc, bias, scale, shift), d in zip(br["layers"], spec["dilations"]):
            hp = np.concatenate([np.zeros((n, h.shape[1], (k - 1) * d), dtype), h], axis=2)
            y = np.broadcast_to(bias[None, :, None], (n, wc.shape[0], t)).astype(dtype)
            for j in range(k):
                y += np.matmul(wc[:, :, j], hp[:, :, j * d:j * d + t])
            h = scale[None, :, None] * np.maximum(y, dtype(0)) + shift[None, :, None]
        hw, hb = br["head"]
        z = np.einsum("hf,nft->nth", hw, h) + hb
        outs.append(np.tanh(z) if spec["tanh"] else z)
    return np.stack(outs, axis=2)


def numpy_last(branches: list[dict], spec: dict, x: np.ndarray) -> np.ndarray:
    """Windows x [N, C, W] standardised -> [N, B, H] at each window's last sample (zero history)."""
    rf = receptive_field(spec["kernel"], spec["dilations"])
    x = np.asarray(x)
    if x.shape[2] > rf:  # only the last rf samples matter (same result, less work)
        x = x[:, :, x.shape[2] - rf:]
    return numpy_forward(branches, spec, x)[:, -1]


# ---------------------------------------------------------------------------------------------
# bundles: reading, checking, evaluating (numpy only)


def read_bundle(bundle_dir: str | Path) -> dict:
    """The manifest, the unpacked weights and the scaler; checks the format, the weights' length and
    the golden outputs (numpy forward within the manifest's atol)."""
    d = Path(bundle_dir)
    p = d / "manifest.json"
    if not p.is_file():
        raise PhaseError(f"{d}: manifest.json is missing")
    m = json.loads(p.read_text())
    if m.get("format") != FORMAT or m.get("format_version") != FORMAT_VERSION:
        raise PhaseError(f"{p}: not an {FORMAT} v{FORMAT_VERSION} manifest")
    spec = m["incremental"]
    if spec.get("kind") != "tcn" or spec.get("order") != "conv_relu_bn" or spec.get("heads") != HEADS:
        raise PhaseError(f"{p}: incremental entry {spec} is not a 4-head conv_relu_bn TCN")
    w = np.load(d / spec["weights"])
    if w.dtype != np.float32 or w.ndim != 1:
        raise PhaseError(f"{d / spec['weights']}: not a float32 1-D array")
    branches = unpack_weights(w, spec)
    mean = np.asarray(m["scaler"]["mean"], np.float64)
    std = np.asarray(m["scaler"]["std"], np.float64)
    if len(mean) != spec["channels"] or len(m["channels"]) != spec["channels"]:
        raise PhaseError(f"{p}: scaler/channels do not match the TCN's {spec['channels']} channels")
    rf = receptive_field(spec["kernel"], spec["dilations"])
    if m.get("receptive_field") != rf:
        raise PhaseError(f"{p}: receptive_field {m.get('receptive_field')} != 1 + (K-1) sum(d) = {rf}")
    b = {"dir": d, "manifest": m, "spec": spec, "branches": branches, "mean": mean, "std": std, "rf": rf}
    g = m.get("golden")
    if g:
        gi = np.load(d / g["inputs"])
        go = np.load(d / g["outputs"])
        got = predict_windows(b, gi)
        err = float(np.max(np.abs(got - go))) if go.size else 0.0
        if go.shape != got.shape or err > g["atol"]:
            raise PhaseError(f"{d}: golden outputs not reproduced (max |diff| {err:.3g} > atol {g['atol']})")
        b["golden_max_diff"] = err
    return b


def predict_windows(bundle: dict, raw_windows: np.ndarray) -> np.ndarray:
    """Raw windows [N, W, C] (the golden layout) -> branch outputs [N, B, 4] (numpy)."""
    x = standardise(np.ascontiguousarray(np.asarray(raw_windows).transpose(0, 2, 1)), bundle["mean"], bundle["std"])
    return numpy_last(bundle["branches"], bundle["spec"], x)


def _trial_ends(t, w: int, hop: int, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Window ends of a trial (every hop samples, windows fully inside) and whether each is usable:
    no sequence gap, no non-finite or out-of-range value inside the window."""
    ends = window_ends(t.samples, w, hop)
    if len(ends) == 0:
        return ends, np.zeros(0, bool)
    bad = (~np.isfinite(t.x) | (t.x < lo[:, None]) | (t.x > hi[:, None])).any(axis=0)
    cs = np.concatenate([[0], np.cumsum(bad)])
    ok = (cs[ends + 1] - cs[ends + 1 - w]) == 0
    ok &= ~window_gaps(t, w, ends)
    return ends, ok


def _gait_mask(t, ends: np.ndarray) -> np.ndarray:
    if t.l_phase is None or t.r_phase is None:
        return np.zeros(len(ends), bool)
    return (t.ood[ends] == 0) & np.isfinite(t.l_phase[ends]) & np.isfinite(t.r_phase[ends])


def dataset_outputs(forward, ds: Dataset, mean, std, w: int, hop: int, all_windows: bool = False) -> dict:
    """Branch outputs at the usable window ends of every trial; `forward(x [1, C, T]) -> [1, T, B, 4]`.
    ID gait windows only (ood 0, phase on both legs at the last sample) unless all_windows."""
    lo, hi = channel_bounds(ds)
    outs, lp, rp, act, ood, gait = [], [], [], [], [], []
    for t in ds.trials:
        ends, ok = _trial_ends(t, w, hop, lo, hi)
        g = _gait_mask(t, ends)
        sel = ok & (g | all_windows)
        if not sel.any():
            continue
        ends, g = ends[sel], g[sel]
        x = np.nan_to_num(t.x[:, :ends[-1] + 1])
        xs = standardise(x[None], mean, std)
        # only what the windows need: from the first window's start (the receptive field fits in it)
        start = ends[0] - (w - 1)
        y = forward(xs[:, :, start:])[0]  # [T', B, 4]
        outs.append(y[ends - start])
        lp.append(t.l_phase[ends] if t.l_phase is not None else np.full(len(ends), np.nan))
        rp.append(t.r_phase[ends] if t.r_phase is not None else np.full(len(ends), np.nan))
        act.append(t.activity[ends])
        ood.append(t.ood[ends])
        gait.append(g)
    if not outs:
        return {"outputs": np.zeros((0, 0, HEADS)), "l_phase": np.zeros(0), "r_phase": np.zeros(0),
                "activity": np.zeros(0, object), "ood": np.zeros(0, np.int8), "gait": np.zeros(0, bool)}
    return {"outputs": np.concatenate(outs), "l_phase": np.concatenate(lp), "r_phase": np.concatenate(rp),
            "activity": np.concatenate(act), "ood": np.concatenate(ood), "gait": np.concatenate(gait)}


def _figures(ph: np.ndarray, spread: np.ndarray, lp: np.ndarray, rp: np.ndarray) -> dict:
    left, right = circular_rmse_pct(ph[:, 0], lp), circular_rmse_pct(ph[:, 1], rp)
    return {"left": left, "right": right, "mean": (left + right) / 2, "windows": int(len(lp)),
            "spread_pct": float(spread.mean() * 100) if len(spread) else float("nan")}


def phase_figures(res: dict) -> dict:
    """Circular phase RMSE (% of stride) per leg on the ID gait windows, per ID activity, and the
    mean circular spread across branches (%), from `dataset_outputs`."""
    g = res["gait"]
    ph, spread = ensemble_phase(res["outputs"]) if len(res["outputs"]) else (np.zeros((0, 2)), np.zeros((0, 2)))
    pg, sg, lp, rp, act = ph[g], spread[g], res["l_phase"][g], res["r_phase"][g], res["activity"][g]
    allf = _figures(pg, sg, lp, rp)
    out = {"phase_rmse_pct": {k: allf[k] for k in ("left", "right", "mean")}, "by_activity": {},
           "mean_spread_pct": allf["spread_pct"], "windows": allf["windows"]}
    for a in sorted(set(act.tolist())):
        m = act == a
        out["by_activity"][a] = _figures(pg[m], sg[m], lp[m], rp[m])
    if (~g).any():  # the other windows (OOD, no phase label): how far the branches disagree there
        other = {}
        for a in sorted(set(res["activity"][~g].tolist())):
            m = (~g) & (res["activity"] == a)
            other[a] = {"windows": int(m.sum()), "spread_pct": float(spread[m].mean() * 100)}
        out["other_windows"] = {"windows": int((~g).sum()), "mean_spread_pct": float(spread[~g].mean() * 100),
                                "by_activity": other}
    return out


def evaluate_dataset(bundle: dict, ds: Dataset, hop: int = 1, all_windows: bool = False) -> dict:
    """Numpy evaluation of a read_bundle() on a dataset."""
    m = bundle["manifest"]
    if [c.name for c in ds.channels] != [c["name"] for c in m["channels"]]:
        raise PhaseError(f"{ds.path}: channels differ from the bundle's")
    w = window_of(ds.sample_rate_hz)
    res = dataset_outputs(lambda x: numpy_forward(bundle["branches"], bundle["spec"], x), ds, bundle["mean"],
                          bundle["std"], w, hop, all_windows=all_windows)
    out = {"dataset_id": ds.dataset_id, "dataset_sha256": ds.sha256, "window": w, "hop": hop}
    out.update(phase_figures(res))
    return out


def write_json(path: str | Path, obj) -> None:
    Path(path).write_text(json.dumps(json_clean(obj), indent=2, allow_nan=False) + "\n")


def window_of(rate_hz: float) -> int:
    return max(2, int(math.floor(WINDOW_S * rate_hz + 0.5)))


# ---------------------------------------------------------------------------------------------
# training (torch)


def _git_revision() -> str:
    from .train import _git_revision as rev

    return rev()


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _runs(t, lo, hi) -> list[tuple[int, int]]:
    """[start, end) runs of a trial's samples usable for training: ID, phase on both legs, every
    channel finite and inside [min, max], no sequence gap between neighbours."""
    ok = (t.ood == 0) & np.isfinite(t.x).all(axis=0) & ((t.x >= lo[:, None]) & (t.x <= hi[:, None])).all(axis=0)
    if t.l_phase is None or t.r_phase is None:
        return []
    ok &= np.isfinite(t.l_phase) & np.isfinite(t.r_phase)
    brk = np.zeros(t.samples, bool)
    if t.seq is not None:
        brk[1:] = np.diff(t.seq) != 1
    out, s = [], None
    for i in range(t.samples):
        if s is not None and (not ok[i] or brk[i]):
            out.append((s, i))
            s = None
        if ok[i] and s is None:
            s = i
    if s is not None:
        out.append((s, t.samples))
    return out


def training_runs(ds: Dataset) -> list[tuple[np.ndarray, np.ndarray]]:
    lo, hi = channel_bounds(ds)
    runs = []
    for t in ds.trials:
        for s, e in _runs(t, lo, hi):
            runs.append((t.x[:, s:e], np.stack([t.l_phase[s:e], t.r_phase[s:e]])))
    return runs


def make_model(cfg: dict, channels: int, window: int):
    import torch

    from . import nets

    torch.manual_seed(cfg["seed"])
    return nets.Ensemble(channels, window, heads=HEADS, tanh=True, n_branches=cfg["branches"],
                         filters=cfg["filters"], kernel=cfg["kernel"], dilations=cfg["dilations"])


def dense_forward(model, x, pad: bool):
    """x [N, C, T] -> [N, T', B, 4]: every branch's head at every time step; valid convolutions
    (T' = T - RF + 1: the steps past the receptive field) or, with pad, zero history before sample 0
    (T' = T, TCNBranch.forward(full=True) at every step)."""
    import torch
    import torch.nn.functional as F

    ys = []
    for br in model.branches:
        h = x
        for conv, bn in zip(br.convs, br.norms):
            if pad:
                h = F.pad(h, ((br.kernel - 1) * conv.dilation[0], 0))
            h = bn(F.relu(conv(h)))
        ys.append(torch.tanh(br.head(h.transpose(1, 2))))
    return torch.stack(ys, dim=2)


def fit_phase(data_dir: str, out_dir: str, val_dir: str, cfg: dict | None = None, version: int = 1,
              progress: bool = True) -> dict:
    import torch
    import torch.nn.functional as F
    from tqdm import tqdm

    from . import incremental

    t0 = time.time()
    cfg = {**DEFAULTS, **(cfg or {})}
    cfg["dilations"] = [int(d) for d in cfg["dilations"]]
    torch.set_num_threads(int(cfg["threads"]))
    torch.manual_seed(cfg["seed"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("manifest.json", "tcn_weights.npy", "golden_inputs.npy", "golden_outputs.npy"):
        (out / stale).unlink(missing_ok=True)
    ds = load_dataset(data_dir, progress=progress)
    val = load_dataset(val_dir, progress=progress)
    if len(ds.channels) != CHANNELS:
        raise PhaseError(f"{ds.path}: {len(ds.channels)} channels, the phase model takes {CHANNELS}")
    if val.channel_names != ds.channel_names:
        raise PhaseError(f"val dataset {val.path} has channels {val.channel_names}, training has {ds.channel_names}")
    if val.sample_rate_hz != ds.sample_rate_hz:
        raise PhaseError(f"val dataset {val.path} is at {val.sample_rate_hz} Hz, training at {ds.sample_rate_hz} Hz")
    if REFERENCE_MANIFEST.is_file():
        ref = json.loads(REFERENCE_MANIFEST.read_text())["channels"]
        if ref != [c.to_json() for c in ds.channels]:
            log.warning("the dataset's channels differ from %s's", REFERENCE_MANIFEST)
    w = window_of(ds.sample_rate_hz)
    rf = receptive_field(cfg["kernel"], cfg["dilations"])
    if rf > min(MAX_RF, w):
        raise PhaseError(f"receptive field 1 + (K-1) sum(d) = {rf} exceeds {min(MAX_RF, w)} samples")
    runs = training_runs(ds)
    n_samples = int(sum(r[0].shape[1] for r in runs))
    if not runs:
        raise PhaseError(f"{ds.path}: no ID samples with gait phase labels on both legs")
    mean, std = fit_scaler(np.concatenate([r[0] for r in runs], axis=1)[None])
    crop = rf - 1 + int(cfg["crop_outputs"])
    usable = [r for r in runs if r[0].shape[1] >= crop]
    if not usable:
        longest = max(r[0].shape[1] for r in runs)
        raise PhaseError(f"no training run of {crop} samples (receptive field {rf} + {cfg['crop_outputs']} outputs); "
                         f"the longest is {longest}: lower --crop-outputs")
    xs_runs = [standardise(r[0][None], mean, std)[0] for r in usable]
    ys_runs = [phase_targets(r[1][0], r[1][1]).astype(np.float32) for r in usable]  # [T, 4]
    starts = np.array([x.shape[1] - crop + 1 for x in xs_runs], np.float64)
    p_run = starts / starts.sum()
    log.info("phase: %d training runs (%d samples), crop %d, receptive field %d", len(usable), n_samples, crop, rf)

    model = make_model(cfg, CHANNELS, w)
    spec = incremental.tcn_spec(model)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    steps = int(cfg["steps"])
    warm = max(1, int(round(cfg["warmup_frac"] * steps)))

    def lr_at(i):  # step i (0-based): linear warm-up, then cosine to 0
        if i < warm:
            return cfg["lr"] * (i + 1) / warm
        return cfg["lr"] * 0.5 * (1 + math.cos(math.pi * (i - warm) / max(1, steps - warm)))

    # val: torch over whole trials (zero history at the start), the ID gait windows
    def val_forward(x):
        with torch.no_grad():
            return dense_forward(model, torch.from_numpy(x.astype(np.float32)), pad=True).numpy()

    def evaluate():
        model.eval()
        res = dataset_outputs(val_forward, val, mean, std, w, int(cfg["eval_hop"]))
        if not res["gait"].any():
            raise PhaseError(f"{val.path}: no ID window with phase labels on both legs")
        return phase_figures(res)

    rng = np.random.default_rng(cfg["seed"])
    bs = int(cfg["batch"])
    curve, best, best_step, snap = [], math.inf, 0, None
    bar = tqdm(total=steps, disable=not progress, mininterval=5, unit="step", desc="phase")
    tot, cnt = 0.0, 0
    for i in range(steps):
        ri = rng.choice(len(usable), size=bs, p=p_run)
        st = np.floor(rng.random(bs) * starts[ri]).astype(np.int64)
        xb = np.stack([xs_runs[r][:, s:s + crop] for r, s in zip(ri, st)])
        yb = np.stack([ys_runs[r][s + rf - 1:s + crop] for r, s in zip(ri, st)])
        xb, yb = torch.from_numpy(xb), torch.from_numpy(yb)
        for g in opt.param_groups:
            g["lr"] = lr_at(i)
        model.train()
        opt.zero_grad(set_to_none=True)
        y = dense_forward(model, xb, pad=False)  # [bs, S, B, 4]
        loss = F.mse_loss(y, yb[:, :, None, :].expand_as(y))
        loss.backward()
        opt.step()
        tot += loss.item()
        cnt += 1
        bar.update(1)
        if (i + 1) % int(cfg["eval_every"]) == 0 or i + 1 == steps:
            fig = evaluate()
            v = fig["phase_rmse_pct"]["mean"]
            curve.append([i + 1, round(tot / cnt, 6), round(v, 4)])
            tot, cnt = 0.0, 0
            if v < best:
                best, best_step, snap = v, i + 1, copy.deepcopy(model.state_dict())
            bar.set_postfix(loss=f"{curve[-1][1]:.4f}", val_rmse=f"{v:.2f}%")
            log.info("phase step %d train loss %.5f val circular RMSE %.3f %% (best %.3f at %d)", i + 1,
                     curve[-1][1], v, best, best_step)
    bar.close()
    model.load_state_dict(snap)
    model.eval()

    # export: weights, golden windows, the val figures on the served (numpy) path
    weights = incremental.tcn_weights(model)
    assert weights.size == incremental.expected_len(spec), (weights.size, incremental.expected_len(spec))
    np.save(out / spec["weights"], weights)
    gi, ginfo = pick_golden_windows(val, w, cfg["seed"])
    with torch.no_grad():
        go = model(torch.from_numpy(standardise(gi, mean, std)), full=True).numpy().astype(np.float32)
    np.save(out / "golden_inputs.npy", np.ascontiguousarray(gi.transpose(0, 2, 1)).astype(np.float32))
    np.save(out / "golden_outputs.npy", go)
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "name": "gait-phase", "version": int(version),
        "sample_rate_hz": ds.sample_rate_hz,
        "channels": [c.to_json() for c in ds.channels],
        "scaler": {"mean": mean.tolist(), "std": std.tolist()},
        "incremental": spec,
        "outputs": list(OUTPUTS),
        "receptive_field": rf,
        "golden": {"inputs": "golden_inputs.npy", "outputs": "golden_outputs.npy", "atol": GOLDEN_ATOL},
    }
    write_json(out / "manifest.json", manifest)
    b = read_bundle(out)  # checks the weights' length and the golden outputs through the numpy forward
    ev = evaluate_dataset(b, val, hop=int(cfg["eval_hop"]), all_windows=True)
    manifest["evaluation"] = {
        "split": "val", "dataset_id": val.dataset_id, "dataset_sha256": val.sha256,
        "phase_rmse_pct": ev["phase_rmse_pct"], "by_activity": ev["by_activity"],
        "mean_spread_pct": ev["mean_spread_pct"], "windows": ev["windows"],
        "hop": ev["hop"], "window": w,
        "windows_rule": "windows of the val split (every hop samples, fully inside a trial, no invalid value) whose "
                        "last sample is ID with phase labels on both legs; numpy forward of tcn_weights.npy",
        "mean_rule": "mean of the left and right RMSE",
        "spread_rule": "per window and leg, sqrt(mean over branches of the squared circular error of the branch's "
                       "own phase atan2(sin, cos) against the ensemble phase), in % of stride; mean over windows "
                       "and legs",
        "other_windows": ev.get("other_windows"),
    }
    manifest["provenance"] = {
        "dataset_id": ds.dataset_id, "dataset_sha256": ds.sha256,
        "dataset_sha256_method": "sha256 over index.json then each trial file's bytes, in index order",
        "val_dataset_id": val.dataset_id, "val_dataset_sha256": val.sha256,
        "seed": cfg["seed"], "steps": steps, "best_step": best_step,
        "torch_version": torch.__version__, "exogate_train_version": __version__,
        "date": _now(), "duration_s": round(time.time() - t0, 1), "code_revision": _git_revision(),
        "torch_threads": int(cfg["threads"]),
        "train_samples": n_samples, "train_runs": len(usable),
        "subjects": ds.subjects,
        "scaler_rule": "per-channel mean and population std over every usable training sample (ID, phase labels on "
                       "both legs), float64; std 0 written as 1",
        "lane_macs_per_sample": lane_macs(spec),
        "hyperparameters": {**cfg, "crop": crop,
                            "loss": "MSE on the 4 tanh heads, every branch, every time step past the receptive "
                                    "field of each crop (valid convolutions)",
                            "optimiser": "Adam, linear warm-up over warmup_frac of the steps then cosine decay to 0",
                            "selection": "the evaluation (every eval_every steps and at the end) with the lowest val "
                                         "mean circular phase RMSE on ID gait windows"},
        "curve": {"columns": ["step", "train_loss", "val_rmse_pct"], "rows": curve},
        "golden_windows": ginfo,
    }
    write_json(out / "manifest.json", manifest)
    read_bundle(out)
    log.info("phase: bundle written to %s in %.0f s (val RMSE %.3f %%)", out, time.time() - t0,
             ev["phase_rmse_pct"]["mean"])
    return manifest


def pick_golden_windows(val: Dataset, w: int, seed: int) -> tuple[np.ndarray, dict]:
    """Raw windows [N, C, W] from the val split: GOLDEN_ID ID gait windows (phase labels on both
    legs at the last sample), then GOLDEN_OTHER others (OOD or unlabelled; ID gait ones if too few),
    windows every 10 samples that the gate would not refuse, numpy default_rng(seed + 7)."""
    from .data import make_windows

    vw = make_windows(val, w, 10)
    ok = ~window_faults(vw.x, *channel_bounds(val))
    gait = (vw.ood == 0) & np.isfinite(vw.l_phase) & np.isfinite(vw.r_phase)
    ids, others = np.nonzero(ok & gait)[0], np.nonzero(ok & ~gait)[0]
    rng = np.random.default_rng(seed + 7)
    n_other = min(len(others), GOLDEN_OTHER)
    n_id = min(len(ids), GOLDEN_ID + GOLDEN_OTHER - n_other)
    if n_id + n_other < GOLDEN_ID + GOLDEN_OTHER:
        raise PhaseError(f"{val.path}: only {n_id + n_other} windows for the golden vectors "
                         f"(need {GOLDEN_ID + GOLDEN_OTHER})")
    sel = np.concatenate([rng.choice(ids, n_id, replace=False), rng.choice(others, n_other, replace=False)])
    info = {"source": val.dataset_id, "dataset_sha256": val.sha256, "id_gait": int(n_id), "other": int(n_other),
            "seed": seed + 7, "layout": "[N, window, channels] raw sensor units",
            "windows": [{"trial": val.trials[int(vw.trial_index[i])].file, "end": int(vw.end[i]),
                         "activity": str(vw.activity[i])} for i in sel]}
    return vw.x[sel], info
