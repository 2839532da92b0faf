"""Hyperparameters: the paper's appendix by default, every one overridable by a flag
(`--key value`, lists comma-separated) or a JSON config file (`--config FILE`, flat keys)."""

from __future__ import annotations

import json
from pathlib import Path

COMMON = {
    # The method is defined in seconds, so it holds at any sample rate: every span below is converted
    # to samples with the dataset's rate (round half away from zero, at least 1 sample).
    "window": 0,  # samples per window; 0 = round(window_s * sample_rate_hz) from the index
    "window_s": 1.0,
    "stride": 0,  # training windows end every `stride` samples; 0 = round(stride_s * rate)
    "stride_s": 10 / 175,  # the paper's "Step: 10" at 175 Hz (1 sample at 10 Hz)
    "max_train_windows": 0,  # 0 = all; else a seeded random subsample of the training windows
    "seed": 0,
    "threads": 1,  # torch intra-op threads (1 is 2-4x faster than 2 on a shared 2-core machine: README)
    "batch_size": 1024,
    "lr": 1e-3,
    "eval_hop": 0,  # windows end every eval_hop samples in calibration/val; 0 = round(eval_hop_s * rate)
    "eval_hop_s": 10 / 175,  # 10 samples at 175 Hz (the evaluation convention's hop)
    "median_s": 0.5,  # causal median filter span (88 samples at 175 Hz, 50 at 100 Hz, 5 at 10 Hz)
    "hold_s": 0.5,  # the decision's hold before re-engaging, recorded in the bundle (`decision`)
    "ramp_s": 0.5,  # the torque ramp after re-engaging, recorded in the bundle (`decision`)
    "golden_n": 32,
    "golden_rtol": 1e-3,
    "golden_atol": 1e-5,
    "val_max_windows_per_trial": 0,  # 0 = all windows of every val trial
}

ENSEMBLE = {
    "stride_s": 20 / 175,  # 20 samples at 175 Hz; the paper uses 10 (models/README.md, time budget)
    "n_branches": 7,
    "filters": 30,
    "kernel": 20,  # reduced automatically if the receptive field would exceed the window
    "dilations": [1, 2, 4],
    "epochs": 0,  # 0 = from leave-subject-out early stopping; N = skip it and train N epochs
    "loso_folds": 2,  # subjects grouped into this many held-out folds (0 or >= subjects: one per subject)
    "patience": 10,  # held-out evaluations without improvement that end a fold
    "eval_steps": 5,  # the held-out loss is evaluated every max(1 epoch, eval_steps optimiser steps)
    "min_steps": 100,  # no fold stops on patience before this many optimiser steps (small datasets)
    "budget_s": 0.0,  # training wall time, folds + final fit; 0 = automatic (train.auto_budget_s)
    "loso_max_epochs": 0,  # optional cap on each fold's epochs (0 = none: patience and the budget decide)
    "max_epochs": 0,  # optional cap on the final fit's epochs (0 = none)
}

DEFAULTS = {
    # The baseline every deep model is judged against (and a servable fifth architecture): LOF with
    # scikit-learn's defaults on each standardised window's per-channel mean and std. No training.
    "baseline-lof": {
        **COMMON,
        "lof_k": 20,
        "lof_reference_size": 2000,
    },
    "ensemble-gait-phase": {**COMMON, **ENSEMBLE},
    "ensemble-synthetic": {**COMMON, **ENSEMBLE},
    "ae-lof": {
        **COMMON,
        "lr": 1e-3 * (1024 / 16),
        "hidden": [19, 24],
        "latent_channels": 4,
        "kernels": [15, 17, 19],
        "latent_steps": 7,
        "strides": [],  # [] = chosen so that window -> latent_steps (5, 5, 1 at 175 samples)
        "val_fraction": 0.2,
        "patience": 5,  # held-out evaluations without improvement that end the training
        "eval_steps": 20,  # the held-out loss is evaluated every max(1 epoch, eval_steps optimiser steps)
        "min_steps": 300,  # no stop on patience before this many optimiser steps (small datasets)
        "budget_s": 0.0,  # training wall time; 0 = automatic (train.auto_budget_s)
        "max_epochs": 0,  # optional cap on the epochs (0 = none: patience and the budget decide)
        "epochs": 0,  # N > 0: train exactly N epochs (still keeping the best validation state)
        "lof_k": 20,
        "lof_reference_size": 2000,
    },
    "gan": {
        **COMMON,
        "stride_s": 20 / 175,  # "Step: 20" at 175 Hz
        "batch_size": 256,
        "lr_g": 2e-4,
        "lr_d": 5e-5,
        "beta1": 0.5,
        "beta2": 0.999,
        "lr_decay": 0.99,
        "g_steps": 5,  # generator updates per discriminator update
        "epochs": 0,  # 0 = the default schedule (schedule_epochs, at least min_steps); N > 0: exactly N epochs
        "schedule_epochs": 20,  # the paper trains 500; the default schedule measured in models/README.md
        "min_steps": 1000,  # discriminator steps the default schedule reaches at least (small datasets)
        "eval_steps": 20,  # a period = max(1 epoch, eval_steps discriminator steps): lr decay, D(val), checkpoints
        "budget_s": 0.0,  # training wall time; 0 = automatic (train.auto_budget_s); the schedule stops there
        "checkpoint_every": 5,  # periods
        "val_fraction": 0.2,
        "latent_channels": 10,
        "latent_steps": 0,  # 0 = round(window / 5) (35 at 175 samples)
        "g_hidden": [10, 12],
        "g_kernel": 3,
        "leaky_slope": 0.2,
        "d_hidden": [30, 30],
        "d_kernel": 5,
        "d_stride": 2,
        "dropout": 0.2,
    },
}


def _convert(key: str, default, value):
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        return str(value).lower() in ("1", "true", "yes", "on")
    if isinstance(default, list):
        if isinstance(value, list):
            items = value
        else:
            items = [v for v in str(value).split(",") if v.strip() != ""]
        return [int(v) if str(v).strip().lstrip("-").isdigit() else float(v) for v in items]
    if isinstance(default, int):
        f = float(value)
        if f != int(f):
            raise ValueError(f"{key} must be an integer, got {value!r}")
        return int(f)
    if isinstance(default, float):
        return float(value)
    return value


def resolve(arch: str, config_file: str | None = None, overrides: dict | None = None) -> dict:
    cfg = dict(DEFAULTS[arch])
    sources = {}
    if config_file:
        data = json.loads(Path(config_file).read_text())
        if arch in data and isinstance(data[arch], dict):
            data = data[arch]
        for k, v in data.items():
            if k not in cfg:
                raise ValueError(f"{config_file}: unknown hyperparameter {k!r} for {arch} "
                                 f"(known: {', '.join(sorted(cfg))})")
            sources[k] = v
    for k, v in (overrides or {}).items():
        if v is None:
            continue
        if k not in cfg:
            raise ValueError(f"hyperparameter {k!r} does not apply to {arch}")
        sources[k] = v
    for k, v in sources.items():
        cfg[k] = _convert(k, DEFAULTS[arch][k], v)
    return cfg


def all_keys() -> dict:
    keys = {}
    for d in DEFAULTS.values():
        for k, v in d.items():
            keys.setdefault(k, v)
    return keys
