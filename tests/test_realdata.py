"""A real recording, end to end at the defaults: `models/realdata.sh` imports UEA BasicMotions (the
recording the aeon==1.6.0 wheel ships: a smart watch at 10 Hz; ID walking/running, OOD
standing/badminton), trains the label-free architectures and the baseline at their defaults, judges
each against the baseline on val and evaluates them on the held-out test cases through the served
path (`exogate eval`). What must hold (models/REALDATA.md has the figures of a run):

- the method is in seconds at 10 Hz: 1 s windows of 10 samples, a 0.5 s median filter of 5 scores
  (not 88), hold and ramp in the bundle;
- every manifest records its training stop, its val AUROC and false-disengage rate, and (deep
  models) the baseline's beside them with a verdict that agrees with the figures;
- the baseline separates ID from OOD on the test cases, and every deep model ranks better than
  chance (what each gets right and wrong is REALDATA.md's subject, not a threshold here).

Run by tests/run.sh after the Rust build (~5 min on 2 cores: two training lanes).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess

import pytest

from test_eval_agreement import ROOT, cargo_bin

DEEP = ("ae-lof", "ensemble-synthetic", "gan")


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("realdata")
    exogate = cargo_bin("exogate", "exogate")
    env = {**os.environ, "EXOGATE": str(exogate), "EXOGATE_TRAIN": str(ROOT / ".venv" / "bin" / "exogate-train")}
    r = subprocess.run(["bash", str(ROOT / "models" / "realdata.sh"), str(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout + r.stderr
    print(r.stdout)
    return out


def manifest(run: pathlib.Path, arch: str) -> dict:
    return json.loads((run / "repository" / arch / "1" / "manifest.json").read_text())


def test_the_recording_is_the_shipped_one(run):
    info = json.loads((run / "realdata.json").read_text())
    text = json.dumps(info)
    assert "aeon" in text and "BasicMotions" in text
    idx = json.loads((run / "data" / "test" / "index.json").read_text())
    assert idx["sample_rate_hz"] == 10.0 and len(idx["channels"]) == 6 and len(idx["trials"]) == 40


def test_the_method_is_in_seconds_at_10_hz(run):
    for arch in DEEP + ("baseline-lof",):
        m = manifest(run, arch)
        assert m["sample_rate_hz"] == 10.0 and m["window"] == 10 and m["window_s"] == 1.0, arch
        assert m["median_filter"] == {"seconds": 0.5}, arch
        assert m["provenance"]["spans"]["median_filter_samples"] == 5, arch
        assert m["provenance"]["spans"]["stride"] >= 1 and m["decision"] == {"hold_s": 0.5, "ramp_s": 0.5}
    report = json.loads((run / "eval.json").read_text())
    assert report["hop"] == 1 and {r["filter_len"] for r in report["models"]} == {5}


def test_every_model_is_judged_against_the_baseline(run):
    for arch in DEEP:
        m = manifest(run, arch)
        stop = m["provenance"]["epochs"]
        assert stop["stopped_by"] in ("patience", "budget", "schedule", "cap") and stop["steps"] > 0, (arch, stop)
        j = m["evaluation"]["judgement"]
        for who in ("model", "baseline"):
            assert 0.0 <= j[who]["auroc"] <= 1.0 and 0.0 <= j[who]["false_disengage"] <= 1.0, (arch, who)
        v = j["verdict"]
        assert v["below_baseline"] == (j["model"]["auroc"] < j["baseline"]["auroc"] - v["margin"]), arch
        log = (run / f"fit-{arch}.log").read_text()
        assert ("WARNING" in log and "BELOW THE BASELINE" in log) == v["below_baseline"], arch
    assert manifest(run, "baseline-lof")["evaluation"]["judgement"]["verdict"]["status"] == "this is the baseline"


def test_table_one_on_the_held_out_cases(run):
    report = {r["model"]: r for r in json.loads((run / "eval.json").read_text())["models"]}
    assert set(report) == set(DEEP) | {"baseline-lof"}
    assert report["baseline-lof"]["pooled"]["auroc"] > 0.9, report["baseline-lof"]["pooled"]
    for arch in DEEP:
        r = report[arch]
        assert r["windows"] == report["baseline-lof"]["windows"] == 40 * (100 - 10 - 5 + 2), arch
        assert r["pooled"]["auroc"] > 0.5 and r["raw_auroc"] > 0.5, (arch, r["pooled"], r["raw_auroc"])
    md = (run / "eval.md").read_text()
    assert "Pooled over every window" in md and "Standing" in md and "Badminton" in md


def test_scores_by_activity_against_the_thresholds(run):
    t = json.loads((run / "scores_by_activity.json").read_text())
    assert set(t["models"]) == set(DEEP) | {"baseline-lof"}
    for name, m in t["models"].items():
        assert set(m["activities"]) == {"Walking", "Running", "Standing", "Badminton"}, name
        for a, r in m["activities"].items():
            assert r["ood"] == (a in ("Standing", "Badminton")) and r["windows"] == 40 // 4 * 91, (name, a)
            assert r["p10"] <= r["p50"] <= r["p90"] and 0.0 <= r["above_threshold"] <= 1.0, (name, a)
        # the training windows' 99.5th percentile is the threshold itself
        assert m["train_p99_5"] == pytest.approx(1.0), name
