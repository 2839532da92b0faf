import json

import numpy as np
import pytest

from conftest import TINY
from exogate_train.cli import main
from exogate_train.data import load_dataset
from exogate_train.evaluation import Filtered, TrialScores, decide, evaluate_filtered, filter_trial, filter_trials
from exogate_train.testdata import write_dataset
from exogate_train.train import TrainError, training_windows
from exogate_train.config import resolve
from exogate_train.scoring import logistic


def test_filter_warm_up_and_faults():
    s = np.arange(10, dtype=float)
    f, keep = filter_trial(s, np.zeros(10, bool), 3)
    assert keep.tolist() == [False, False] + [True] * 8
    assert f[2:].tolist() == [1, 2, 3, 4, 5, 6, 7, 8]
    fault = np.zeros(10, bool)
    fault[5] = True
    f, keep = filter_trial(s, fault, 3)
    # a refused window is kept (predicted OOD, p = 1) and empties the filter: 2 warm-up windows follow
    assert keep.tolist() == [False, False, True, True, True, True, False, False, True, True]
    assert f[8] == 7.0 and np.isnan(f[5])
    f4, _ = filter_trial(np.array([1.0, 5.0, 2.0, 10.0]), np.zeros(4, bool), 4)
    assert f4[3] == 3.5  # even count: mean of the two middle values


def test_decide_strict_threshold_and_fault_p1():
    fl = Filtered(np.array(["a"] * 3, object), np.array([1.0, 1.5, np.nan]), np.array([False, False, True]),
                  np.array([0, 1, 1], np.int8), np.array(["x"] * 3, object))
    pred, p = decide(fl, 1.0, lambda f: np.full(len(f), 0.25))
    assert pred.tolist() == [False, True, True] and p.tolist() == [0.25, 0.25, 1.0]


def test_auroc_ranks_by_filtered_score_not_saturated_p():
    # a steep logistic makes p exactly 1.0 for an ID window and the OOD windows: AUROC on p would tie them
    trials = [TrialScores("s1", "t1", np.array([0.0, 0.5, 2.0, 3.0, 4.0]), np.zeros(5, bool), np.array([0, 0, 0, 1, 1]),
                          np.array(["w", "w", "w", "j", "j"], object))]
    fl = filter_trials(trials, 1)
    r = evaluate_filtered(fl, 1.0, lambda f: logistic(f, 1.0, 1e4))
    assert r["per_subject"]["s1"]["auroc"] == 1.0
    fault = np.array([False, False, False, False, True])
    trials[0].fault = fault
    r = evaluate_filtered(filter_trials(trials, 1), 10.0, lambda f: f * 0)
    assert r["per_subject"]["s1"]["auroc"] == 1.0 - 0.0  # the refused OOD window ranks above all


def test_per_subject_mean_std():
    trials = [TrialScores("s1", "t1", np.array([0, 0, 0, 5, 5, 5.0]), np.zeros(6, bool), np.array([0, 0, 0, 1, 1, 1]),
                          np.array(["w", "w", "w", "j", "j", "j"], object)),
              TrialScores("s2", "t1", np.array([0, 0, 5, 5, 0, 0.0]), np.zeros(6, bool), np.array([0, 0, 0, 1, 1, 1]),
                          np.array(["w", "w", "w", "j", "j", "j"], object))]
    r = evaluate_filtered(filter_trials(trials, 1), 1.0, lambda f: (f > 1).astype(float))
    a1 = r["per_subject"]["s1"]["accuracy"]
    a2 = r["per_subject"]["s2"]["accuracy"]
    assert (a1, a2) == (1.0, 3 / 6)
    assert r["summary"]["accuracy"]["mean"] == pytest.approx(0.75)
    assert r["summary"]["accuracy"]["std"] == pytest.approx(np.std([1.0, 0.5]))
    assert r["per_activity"]["j"]["accuracy"] == pytest.approx(4 / 6)


def test_gait_phase_refuses_unlabelled_data(tmp_path, capsys):
    d = write_dataset(tmp_path / "u", subjects=2, samples=120, channels=4, rate=50.0, labels=False)
    with pytest.raises(TrainError, match="needs gait phase labels.*'l_phase'"):
        training_windows("ensemble-gait-phase", load_dataset(d), resolve("ensemble-gait-phase"), 50)
    rc = main(["fit", "--arch", "ensemble-gait-phase", "--data", str(d), "--out", str(tmp_path / "b"), "--no-progress"])
    assert rc == 2 and "needs gait phase labels" in capsys.readouterr().err
    # the label-free architectures accept it
    win, _ = training_windows("ensemble-synthetic", load_dataset(d), resolve("ensemble-synthetic", overrides={"stride": 5}), 50)
    assert len(win) > 0


def test_cli_fit_config_file_and_evaluate(toy, tmp_path, capsys):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({k: v for k, v in TINY["ensemble-gait-phase"].items() if k != "epochs"}))
    out = tmp_path / "repo" / "ensemble-gait-phase" / "3"
    rc = main(["fit", "--arch", "ensemble-gait-phase", "--data", str(toy["train"]), "--val", str(toy["val"]),
               "--out", str(out), "--config", str(cfg), "--epochs", "1", "--filters", "4", "--seed", "5", "--no-progress"])
    assert rc == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["version"] == 3 and m["provenance"]["seed"] == 5
    assert m["provenance"]["hyperparameters"]["filters"] == 4 and m["provenance"]["hyperparameters"]["n_branches"] == 3
    assert {k: m["provenance"]["epochs"][k] for k in ("selected", "trained")} == {"selected": 1, "trained": 1}
    capsys.readouterr()
    md = tmp_path / "eval.md"
    js = tmp_path / "eval.json"
    assert main(["evaluate", "--repository", str(tmp_path / "repo"), "--data", str(toy["val"]), "--markdown", str(md),
                 "--json", str(js), "--no-progress"]) == 0
    text = md.read_text()
    assert "| Ensemble, gait phase |" in text and "stand" in text
    res = json.loads(js.read_text())["results"]["ensemble-gait-phase"]
    # the method in seconds at the toy data's 50 Hz: the default hop is 10/175 s = round(2.86) = 3
    # samples, the 0.5 s filter 25 samples = round(8.33) = 8 scores at that hop (the filter was 88
    # samples whatever the rate before the method was given in seconds)
    assert res["hop"] == 3 and res["median_filter"] == 8 and set(res["per_subject"]) == {"s01", "s02"}


def test_cli_rejects_unknown_hyperparameter(tmp_path, toy, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"filterz": 3}))
    assert main(["fit", "--arch", "gan", "--data", str(toy["train"]), "--out", str(tmp_path / "b"), "--config", str(cfg)]) == 2
    assert "unknown hyperparameter 'filterz'" in capsys.readouterr().err


def test_compare_eval_flags_differences():
    from exogate_train.cli import compare_eval

    summ = {k: {"mean": 0.5, "std": 0.1} for k in ("accuracy", "precision", "recall", "f1", "j", "auroc", "ece", "brier")}
    py = {"results": {"m": {"windows": 10, "summary": summ, "per_activity": {"walk": {"accuracy": 0.9}}}}}
    rust = {"models": [{"model": "m", "windows": 10, "summary": json.loads(json.dumps(summ)),
                        "per_activity": {"walk": {"accuracy": 0.9}}}]}
    assert compare_eval(rust, py) == (0.0, [])
    rust["models"][0]["summary"]["auroc"]["mean"] = 0.6
    rust["models"][0]["windows"] = 11
    worst, problems = compare_eval(rust, py)
    assert worst == pytest.approx(0.1) and "11 windows (Rust) vs 10 (Python)" in problems[0]
