"""The base controller on the generated test split, through `exogate eval` (the server's own
session, gate and controller): what issue 24 asks of it, checked on every run.

- circular phase RMSE <= 5 % of a stride on ID walking (each leg);
- torque RMSE <= 10 % of the profile's peak on ID while the gate assists at full scale (the
  controller's own tracking); the figure over every ID decision, disengagements and ramps
  included, is reported beside it;
- exactly 0 N·m in every disengaged decision, for every gate;
- the torque impulse delivered during OOD decisions reported for every OOD activity;
- the gate's figures are those committed in models/repository/evaluation.json (the controller
  changes nothing of Table I).

Run by tests/run.sh; it builds what it needs with cargo if missing.
"""

from __future__ import annotations

import json
import pathlib
import subprocess

import pytest

from test_eval_agreement import cargo_bin

ROOT = pathlib.Path(__file__).resolve().parent.parent
REPO = ROOT / "models" / "repository"


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("controller")
    data = tmp / "test"
    exo_sim = cargo_bin("exo-sim", "exo-sim")
    # The committed evaluation's split: seed 42, test.
    subprocess.run([str(exo_sim), "generate", "--out", str(data), "--seed", "42", "--split", "test"],
                   check=True, capture_output=True)
    exogate = cargo_bin("exogate", "exogate")
    out = tmp / "eval.json"
    subprocess.run([str(exogate), "eval", "--repository", str(REPO), "--data", str(data), "--intra-threads", "1",
                    "--json", str(out)], check=True, capture_output=True)
    return json.loads(out.read_text())


def test_phase_rmse_on_id_walking_is_within_five_percent_of_a_stride(report):
    c = report["controller"]
    assert c["phase_model"] == "gait-phase@1" and c["profile"] == "reference@1"
    walk = c["phase"]["walk"]
    assert walk["n"] > 1000 and walk["missing"] == 0
    assert walk["left_rmse_pct"] <= 5.0 and walk["right_rmse_pct"] <= 5.0, walk
    assert c["id_phase_rmse_pct"] <= 5.0


def test_torque_tracks_the_profile_and_is_zero_whenever_disengaged(report):
    for m in report["models"]:
        t = m["torque"]
        assert t["max_disengaged_nm"] == 0.0, m["model"]
        assert t["limits"]["disengaged"] > 0
        assert t["assisted_decisions"] > 1000, m["model"]
        assert t["assisted_rmse_pct_of_peak"] <= 10.0, (m["model"], t["assisted_rmse_pct_of_peak"])
        assert t["id_rmse_pct_of_peak"] >= t["assisted_rmse_pct_of_peak"]
        ood = {a for a, acc in m["per_activity"].items() if acc["ood"]}
        assert set(t["ood_impulse_nms"]) == ood == set(t["ood_seconds"]), m["model"]
        assert abs(sum(t["ood_impulse_nms"].values()) - t["ood_impulse_total_nms"]) < 1e-6
        assert all(v >= 0.0 for v in t["ood_impulse_nms"].values())
    gate = next(m for m in report["models"] if m["model"] == "ensemble-gait-phase")
    # The default gate: under 15 % of the profile's peak over every ID decision.
    assert gate["torque"]["id_rmse_pct_of_peak"] <= 15.0


def close(a, b, path: str = "") -> None:
    """`a` equals `b`, floats within 1e-6 relative (the kernels are picked per CPU: AVX-512, AVX2
    or portable, each summing in its own order)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9, nan_ok=True), path
    else:
        assert a == b, path


def test_the_gate_figures_are_the_committed_ones(report):
    committed = json.loads((REPO / "evaluation.json").read_text())
    assert [m["model"] for m in report["models"]] == [m["model"] for m in committed["models"]]
    for new, old in zip(report["models"], committed["models"]):
        for k in ("summary", "pooled", "raw_auroc", "torque"):
            close(new[k], old[k], f'{new["model"]}.{k}')
    close(report["controller"], committed["controller"], "controller")
