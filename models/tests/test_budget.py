"""The training budget and the stopping rules (real short trainings on tiny generated data): the
budget is respected, a tiny dataset still gets min_steps optimiser steps, the held-out loss is
evaluated every max(1 epoch, eval_steps steps), and the log / manifest say how the training stopped."""

import json
import math
import time

import numpy as np
import pytest

from exogate_train.config import resolve
from exogate_train.data import fit_scaler, load_dataset, standardise
from exogate_train.targets import synthetic_target
from exogate_train.testdata import write_dataset
from exogate_train.train import (auto_budget_s, describe_training, fit, train_ae, train_ensemble, train_gan,
                                 training_budget, training_windows, window_length)

SMALL_ENS = {"n_branches": 3, "filters": 6, "golden_n": 24}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 10 Hz recording of 3 subjects x 30 s: windows of 10 samples, 438 training windows at stride 2
    (one optimiser step per epoch at the default batch of 1024)."""
    root = tmp_path_factory.mktemp("budget")
    train = write_dataset(root / "train", subjects=3, trials_per_subject=1, samples=300, channels=6, rate=10.0,
                          seed=3)
    val = write_dataset(root / "val", subjects=2, trials_per_subject=1, samples=300, channels=6, rate=10.0,
                        ood_kinds=("stand",), seed=4)
    return {"train": train, "val": val, "root": root}


def _windows(arch, path, cfg):
    ds = load_dataset(path, progress=False)
    win, _ = training_windows(arch, ds, cfg, window_length(ds, cfg))
    mean, std = fit_scaler(win.x)
    return win, standardise(win.x, mean, std)


def _cfg(arch, **kw):
    return resolve(arch, overrides={"stride": 2, **kw})


def test_auto_budget_scales_with_the_windows_and_budget_s_overrides_it():
    cfg = resolve("ae-lof")
    small, rule = training_budget("ae-lof", 400, cfg)
    big, _ = training_budget("ae-lof", 400_000, cfg)
    assert rule.startswith("automatic") and "400 training windows" in rule
    assert small == auto_budget_s("ae-lof", 400) > 0 and big == auto_budget_s("ae-lof", 400_000) > small
    assert auto_budget_s("ensemble-synthetic", 200_000) == pytest.approx(2 * auto_budget_s("ensemble-synthetic", 100_000))
    assert training_budget("gan", 400, resolve("gan", overrides={"budget_s": 12.5})) == (12.5, "budget_s")
    # every budget key is a hyperparameter of every architecture (hence a fit flag: --budget-s, --min-steps)
    for arch in ("ensemble-gait-phase", "ensemble-synthetic", "ae-lof", "gan"):
        d = resolve(arch)
        assert d["budget_s"] == 0.0 and d["min_steps"] > 0 and d["eval_steps"] > 0


def test_tiny_dataset_gets_min_steps_and_evaluations_every_eval_steps(tiny):
    # patience 0 would stop at the first evaluation (step 7): min_steps holds it to the first one at >= 30
    cfg = _cfg("ae-lof", min_steps=30, eval_steps=7, patience=0, budget_s=120)
    win, xs = _windows("ae-lof", tiny["train"], cfg)
    assert 300 <= len(xs) <= 500  # a few hundred windows: one step per epoch at batch 1024
    tlog = {}
    _, ep = train_ae(xs, cfg, False, tlog)
    assert ep["stopped_by"] == "patience" and ep["converged"]
    assert ep["steps_per_epoch"] == 1 and ep["steps"] == 35, ep
    assert tlog["step"] == [7, 14, 21, 28, 35]  # every max(1 epoch, 7 steps) = 7 steps
    assert len(tlog["val_loss"]) == 5
    assert ep["trained"] == 35 and 1 <= ep["selected"] == ep["best_step"] <= 35
    assert describe_training(ep).startswith("converged after 35 steps (35 epochs, ")
    assert tlog["stopping"]["summary"] == describe_training(ep)


def test_budget_stops_the_training_and_says_so(tiny):
    # patience and min_steps that would never end it: only the budget does
    cfg = _cfg("ae-lof", min_steps=10**9, patience=10**6, budget_s=2.0)
    _, xs = _windows("ae-lof", tiny["train"], cfg)
    t0 = time.monotonic()
    _, ep = train_ae(xs, cfg, False, {})
    took = time.monotonic() - t0
    assert ep["stopped_by"] == "budget" and not ep["converged"]
    assert ep["budget_s"] == 2.0 and ep["budget_rule"] == "budget_s"
    # the overshoot is at most the last step and one evaluation (< 1 s here; slack for a busy machine)
    assert 2.0 <= ep["seconds"] <= took + 0.05 and took < 2.0 + 5.0
    assert ep["steps"] >= 1
    line = describe_training(ep)
    assert line.startswith("STOPPED BY THE BUDGET (2.0 s) after") and "raise --budget-s" in line


def test_ensemble_folds_converge_with_min_steps_then_final_fit(tiny):
    # patience 0: each fold stops at its first evaluation at or past min_steps (deterministic, quick)
    cfg = _cfg("ensemble-synthetic", **SMALL_ENS, min_steps=12, eval_steps=5, patience=0, budget_s=300)
    win, xs = _windows("ensemble-synthetic", tiny["train"], cfg)
    y = synthetic_target(win.x)[:, None]
    tlog = {}
    _, ep = train_ensemble("ensemble-synthetic", xs, y, win.subject, cfg, False, tlog)
    assert ep["stopped_by"] == "patience" and ep["converged"] and ep["method"] == "leave-subject-out"
    assert len(ep["folds"]) == 2 and len(tlog["loso"]) == 2
    for f, rec in zip(ep["folds"], tlog["loso"]):
        assert f["stopped_by"] == "patience" and f["steps"] == 15 and f["steps_per_epoch"] == 1
        assert np.all(np.diff(rec["step"]) == max(1, math.ceil(5 / rec["steps_per_epoch"])) * rec["steps_per_epoch"])
    bests = [f["best_step"] / f["steps_per_epoch"] for f in ep["folds"]]
    assert ep["selected"] == max(1, int(np.floor(np.mean(bests) + 0.5)))
    assert ep["final"]["stopped_by"] == "schedule" and ep["trained"] == ep["selected"]
    assert ep["steps"] == sum(f["steps"] for f in ep["folds"]) + ep["final"]["steps"]
    assert describe_training(ep).startswith(f"converged after {ep['steps']:,} steps")


def test_ensemble_budget_is_shared_between_folds_and_final_fit(tiny):
    cfg = _cfg("ensemble-synthetic", **SMALL_ENS, min_steps=10**9, patience=10**6, budget_s=3.0)
    win, xs = _windows("ensemble-synthetic", tiny["train"], cfg)
    y = synthetic_target(win.x)[:, None]
    t0 = time.monotonic()
    _, ep = train_ensemble("ensemble-synthetic", xs, y, win.subject, cfg, False, {})
    took = time.monotonic() - t0
    assert ep["seconds"] <= took + 0.05 and took < 3.0 + 5.0
    assert ep["stopped_by"] == "budget" and [f["stopped_by"] for f in ep["folds"]] == ["budget", "budget"]
    # fold 1 stops at the budget's share of its windows (each fold trains on about 2/3 of 3 subjects)
    assert ep["folds"][0]["seconds"] < 2.0
    line = describe_training(ep)
    assert line.startswith("STOPPED BY THE BUDGET (3.0 s)") and "raise --budget-s" in line


def test_gan_schedule_reaches_min_steps_and_budget_cuts_it(tiny, tmp_path):
    cfg = _cfg("gan", batch_size=1024, schedule_epochs=2, min_steps=12, eval_steps=4, checkpoint_every=2, budget_s=120)
    _, xs = _windows("gan", tiny["train"], cfg)
    tlog = {}
    _, ep = train_gan(xs, cfg, False, tlog, tmp_path / "ck")
    assert ep["stopped_by"] == "schedule" and not ep["converged"] and ep["method"] == "schedule"
    assert ep["steps_per_epoch"] == 1 and ep["steps"] == 12 and ep["trained"] == ep["selected"] == 12
    assert ep["generator_steps"] == 12 * cfg["g_steps"]
    assert tlog["epoch"] == [4, 8, 12]  # a period: max(1 epoch, 4 steps)
    # the 3 periods decay the learning rates as the 2-epoch schedule would: lr_decay ** 2 in all
    assert tlog["lr_decay_per_period"] ** 3 == pytest.approx(cfg["lr_decay"] ** 2)
    assert len(tlog["checkpoints"]) == 2  # every 2 periods and at the end
    assert describe_training(ep).startswith("fixed schedule: 12 epochs (12 discriminator and 60 generator steps")
    # an explicit --epochs is exactly that schedule
    _, ep = train_gan(xs, {**cfg, "epochs": 3}, False, {}, tmp_path / "ck2")
    assert ep["steps"] == 3 and ep["stopped_by"] == "schedule"
    # the budget ends a schedule that does not fit
    cfg = {**cfg, "schedule_epochs": 10**6, "budget_s": 1.5}
    t0 = time.monotonic()
    _, ep = train_gan(xs, cfg, False, {}, tmp_path / "ck3")
    assert time.monotonic() - t0 < 1.5 + 5.0
    assert ep["stopped_by"] == "budget" and ep["steps"] < 10**6
    assert describe_training(ep).startswith("STOPPED BY THE BUDGET (1.5 s) after")


def test_fit_records_the_stopping_in_manifest_and_log(tiny, tmp_path):
    out = tmp_path / "ae" / "1"
    cfg = _cfg("ae-lof", min_steps=20, eval_steps=5, patience=2, budget_s=60, lof_reference_size=100, golden_n=24)
    m = fit("ae-lof", str(tiny["train"]), str(out), cfg, val_dir=str(tiny["val"]), progress=False)
    ep = m["provenance"]["epochs"]
    assert ep["stopped_by"] == "patience" and ep["steps"] >= 20 and ep["budget_s"] == 60.0
    log = json.loads((out / "training_log.json").read_text())
    assert log["stopping"]["stopped_by"] == "patience"
    assert log["stopping"]["summary"] == describe_training(ep)


def test_describe_training_lines():
    ae = {"selected": 19, "trained": 23, "stopped_by": "patience", "converged": True, "method": "held-out",
          "steps": 1840, "seconds": 41.2, "budget_s": 600.0, "best_step": 1520, "evals_since_best": 5, "patience": 5}
    assert describe_training(ae) == "converged after 1,840 steps (23 epochs, 41 s; best held-out loss at step 1,520)"
    cut = {**ae, "stopped_by": "budget", "converged": False, "seconds": 601.0, "evals_since_best": 0}
    assert describe_training(cut) == ("STOPPED BY THE BUDGET (600 s) after 1,840 steps (23 epochs, 601 s; best "
                                      "held-out loss at step 1,520): the held-out loss was still falling; "
                                      "raise --budget-s")
    cap = {**ae, "stopped_by": "cap", "cap": "--max-epochs 23", "evals_since_best": 2}
    assert describe_training(cap).startswith("STOPPED BY A CAP (--max-epochs 23) after 1,840 steps")
    assert "had not improved for 2 evaluations" in describe_training(cap)
    assert describe_training({"selected": 20, "trained": 20}) == "20 epochs (selected 20)"  # an older bundle
