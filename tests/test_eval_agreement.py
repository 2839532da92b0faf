"""The two offline evaluations agree: `exogate eval` (Rust, the path the server serves: gate library
+ ONNX Runtime through `ort`) and `exogate-train evaluate` (Python, onnxruntime + numpy) give the
same per-subject metrics for every default bundle on the same generated test data.

Run by tests/run.sh after the Rust build; it builds what it needs with cargo if missing.
"""

from __future__ import annotations

import json
import math
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
REPO = ROOT / "models" / "repository"
METRICS = ("accuracy", "precision", "recall", "f1", "j", "auroc", "ece", "brier")


def cargo_bin(name: str, package: str) -> pathlib.Path:
    # The whole workspace with its tests, as `cargo test --workspace` builds it: the binary comes
    # from that build (nothing is compiled again after `make test`'s cargo test). `-p package`
    # alone unified other features and built zenoh, tonic and the server once more (~1 GB).
    del package
    subprocess.run(["cargo", "build", "-q", "--workspace", "--tests", "--bin", name], cwd=ROOT, check=True)
    # The target directory may be elsewhere (CARGO_TARGET_DIR, a shared build cache): ask cargo.
    meta = subprocess.run(["cargo", "metadata", "--format-version", "1", "--no-deps"], cwd=ROOT, check=True,
                          capture_output=True, text=True)
    return pathlib.Path(json.loads(meta.stdout)["target_directory"]) / "debug" / name


@pytest.fixture(scope="module")
def test_split(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("agreement") / "test"
    exo_sim = cargo_bin("exo-sim", "exo-sim")
    subprocess.run([str(exo_sim), "generate", "--out", str(out), "--seed", "5", "--split", "test",
                    "--subjects", "2", "--duration", "4"], check=True, capture_output=True)
    return out


def test_rust_and_python_evaluations_agree(test_split, tmp_path):
    exogate = cargo_bin("exogate", "exogate")
    rust_json, py_json = tmp_path / "rust.json", tmp_path / "python.json"
    subprocess.run([str(exogate), "eval", "--repository", str(REPO), "--data", str(test_split),
                    "--json", str(rust_json)], check=True, capture_output=True)
    subprocess.run([str(ROOT / ".venv" / "bin" / "exogate-train"), "evaluate", "--repository", str(REPO),
                    "--data", str(test_split), "--json", str(py_json), "--no-progress"], check=True,
                   capture_output=True)
    rust = {m["model"]: m for m in json.loads(rust_json.read_text())["models"]}
    py = json.loads(py_json.read_text())["results"]
    assert set(rust) == set(py) == {"ensemble-gait-phase", "ensemble-synthetic", "ae-lof", "gan", "baseline-lof"}
    for name, r in rust.items():
        p = py[name]
        assert r["windows"] == p["windows"], name
        assert set(r["per_subject"]) == set(p["per_subject"]), name
        for subject, rm in r["per_subject"].items():
            pm = p["per_subject"][subject]
            n = rm["n"]
            for k in METRICS:
                a, b = rm[k], pm[k]
                if a is None or b is None or (isinstance(a, float) and math.isnan(a)):
                    assert (a is None or math.isnan(a)) and (b is None or math.isnan(b)), (name, subject, k, a, b)
                    continue
                # Float32 inference in two runtimes: a window whose filtered score sits within
                # float noise of the threshold may flip; allow one window's worth.
                tol = 1e-3 if k == "auroc" else 1.5 / n
                assert abs(a - b) <= tol, (name, subject, k, a, b)
        for act, ra in r["per_activity"].items():
            assert abs(ra["accuracy"] - p["per_activity"][act]["accuracy"]) <= 1.5 / ra["windows"], (name, act)
    # The controller beside every model: phase, torque, impulse and limit counts agree within the
    # tolerances exogate_train.cli.compare_eval documents (float32 kernel vs numpy).
    from exogate_train.cli import compare_eval
    full_rust, full_py = json.loads(rust_json.read_text()), json.loads(py_json.read_text())
    assert full_rust["controller"] is not None and full_py["controller"] is not None
    _, problems = compare_eval(full_rust, full_py)
    assert not problems, problems

