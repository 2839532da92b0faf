"""The controller's gait-phase model (exogate_train/phase.py): the numpy forward, the bundle that
fit-phase writes, determinism, the circular error."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from exogate_train import incremental, nets, phase
from exogate_train.cli import main
from exogate_train.testdata import write_dataset

TINY = ["--branches", "2", "--filters", "4", "--kernel", "3", "--dilations", "1,2", "--steps", "12",
        "--batch", "4", "--crop-outputs", "32", "--eval-every", "6", "--no-progress"]


@pytest.fixture(scope="module")
def toy16(tmp_path_factory):
    """16 channels at 175 Hz (the phase model's input): train ID walking, val walking + standing."""
    root = tmp_path_factory.mktemp("phase")
    train = write_dataset(root / "train", subjects=2, trials_per_subject=1, samples=500, channels=16, rate=175.0,
                          seed=11)
    val = write_dataset(root / "val", subjects=2, trials_per_subject=1, samples=400, channels=16, rate=175.0,
                        ood_kinds=("stand",), seed=12)
    return {"train": train, "val": val, "root": root}


def _fit(toy16, out, seed=0):
    rc = main(["fit-phase", "--data", str(toy16["train"]), "--val", str(toy16["val"]), "--out", str(out),
               "--seed", str(seed), "--threads", "1", *TINY])
    assert rc == 0
    return json.loads((out / "manifest.json").read_text())


def test_circular_error_hand_cases():
    assert phase.circular_error(0.99, 0.01) == pytest.approx(-0.02)
    assert phase.circular_error(0.01, 0.99) == pytest.approx(0.02)
    assert abs(phase.circular_error(0.99, 0.01)) == pytest.approx(0.02)
    assert phase.circular_error(0.30, 0.10) == pytest.approx(0.20)
    assert phase.circular_error(0.10, 0.70) == pytest.approx(0.40)
    assert phase.circular_error(0.75, 0.25) == pytest.approx(-0.5)  # half a stride: the convention's end
    assert phase.circular_rmse_pct([0.99, 0.01], [0.01, 0.99]) == pytest.approx(2.0)
    assert phase.circular_rmse_pct([0.5, 0.5], [0.5, 0.5]) == 0.0


def test_ensemble_phase_and_spread():
    ph = np.array([[0.05, 0.55], [0.95, 0.45]])  # [branches, legs]: left 0.05 / 0.95, right 0.55 / 0.45
    a = 2 * np.pi * ph
    br = np.concatenate([np.sin(a), np.cos(a)], axis=1)  # [B, 4]
    est, spread = phase.ensemble_phase(br[None])
    assert abs(phase.circular_error(est[0, 0], 0.0)) < 1e-12  # the circular mean, not 0.5
    assert est[0, 1] == pytest.approx(0.5)
    assert spread[0] == pytest.approx([0.05, 0.05])
    t = phase.phase_targets(np.array([0.25]), np.array([0.5]))
    assert t[0] == pytest.approx([1.0, 0.0, 0.0, -1.0], abs=1e-12)  # [sin_l, sin_r, cos_l, cos_r]


def test_lane_macs_and_receptive_field():
    spec = {"branches": 5, "filters": 16, "kernel": 20, "channels": 16, "dilations": [1, 2, 4]}
    assert phase.lane_macs(spec) == 96 * 16 * 20 + 2 * 5 * 32 * 16 * 20
    assert phase.lane_macs({**spec, "branches": 3, "filters": 8, "kernel": 12, "dilations": [1, 2, 4, 8]}) == \
        32 * 16 * 12 + 3 * 3 * 32 * 8 * 12
    assert phase.receptive_field(20, [1, 2, 4]) == 134
    assert phase.receptive_field(12, [1, 2, 4, 8]) == 166


def test_numpy_forward_equals_torch_full():
    torch.manual_seed(3)
    m = nets.Ensemble(16, 175, heads=4, tanh=True, n_branches=3, filters=5, kernel=4, dilations=[1, 2, 4])
    with torch.no_grad():  # non-trivial batch norms
        for br in m.branches:
            for bn in br.norms:
                bn.running_mean.uniform_(-0.5, 0.5)
                bn.running_var.uniform_(0.5, 2.0)
                bn.weight.uniform_(0.5, 1.5)
                bn.bias.uniform_(-0.3, 0.3)
    m.eval()
    spec = incremental.tcn_spec(m)
    w = incremental.tcn_weights(m)
    assert w.size == incremental.expected_len(spec)
    branches = phase.unpack_weights(w, spec)
    rng = np.random.default_rng(0)
    for length in (175, 9):  # 9 < the receptive field (22): the zero history matters
        x = rng.standard_normal((6, 16, length)).astype(np.float32)
        with torch.no_grad():
            ref = m(torch.from_numpy(x), full=True).numpy()
        np.testing.assert_allclose(phase.numpy_last(branches, spec, x), ref, atol=1e-5, rtol=0)
    # every step of the dense forward is the window ending there, from zero history
    x = rng.standard_normal((2, 16, 40)).astype(np.float32)
    dense = phase.numpy_forward(branches, spec, x)
    with torch.no_grad():
        tdense = phase.dense_forward(m, torch.from_numpy(x), pad=True).numpy()
        for t in (0, 5, 21, 39):
            np.testing.assert_allclose(dense[:, t], m(torch.from_numpy(x[:, :, :t + 1]), full=True).numpy(),
                                       atol=1e-5, rtol=0)
    np.testing.assert_allclose(dense, tdense, atol=1e-5, rtol=0)
    with pytest.raises(phase.PhaseError):
        phase.unpack_weights(w[:-1], spec)


def test_fit_phase_bundle_golden_and_weights(toy16, tmp_path):
    out = tmp_path / "1"
    m = _fit(toy16, out)
    assert m["format"] == "exogate-phase-model" and m["format_version"] == 1 and m["version"] == 1
    assert m["outputs"] == ["sin_left", "sin_right", "cos_left", "cos_right"]
    spec = m["incremental"]
    assert set(spec) == {"kind", "weights", "branches", "heads", "channels", "filters", "kernel", "dilations",
                         "order", "tanh"}
    assert (spec["branches"], spec["heads"], spec["channels"], spec["filters"], spec["kernel"], spec["dilations"]) \
        == (2, 4, 16, 4, 3, [1, 2])
    assert m["receptive_field"] == 7
    w = np.load(out / "tcn_weights.npy")
    assert w.dtype == np.float32 and w.ndim == 1 and w.size == incremental.expected_len(spec)
    gi, go = np.load(out / "golden_inputs.npy"), np.load(out / "golden_outputs.npy")
    assert gi.shape == (16, 175, 16) and gi.dtype == np.float32
    assert go.shape == (16, 2, 4) and go.dtype == np.float32
    assert m["provenance"]["golden_windows"]["id_gait"] == 8 and m["provenance"]["golden_windows"]["other"] == 8
    b = phase.read_bundle(out)  # raises unless the numpy forward reproduces the golden outputs
    np.testing.assert_allclose(phase.predict_windows(b, gi), go, atol=1e-5, rtol=0)
    assert len(m["scaler"]["mean"]) == 16 and len(m["channels"]) == 16
    for k in ("dataset_id", "dataset_sha256", "seed", "steps", "torch_version", "exogate_train_version", "date",
              "duration_s", "code_revision", "hyperparameters"):
        assert k in m["provenance"], k
    ev = m["evaluation"]
    assert ev["split"] == "val" and set(ev["phase_rmse_pct"]) == {"left", "right", "mean"}
    assert set(ev["by_activity"]) == {"walk"} and ev["windows"] > 0


def test_fit_phase_deterministic_and_evaluate_without_torch(toy16, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    ma, mb = _fit(toy16, a), _fit(toy16, b)
    for f in ("tcn_weights.npy", "golden_inputs.npy", "golden_outputs.npy"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    for m in (ma, mb):
        del m["provenance"]["date"], m["provenance"]["duration_s"]
    assert ma == mb
    # evaluate-phase is numpy only: it runs with torch unimportable
    js = tmp_path / "ev.json"
    code = ("import sys; sys.modules['torch'] = None; from exogate_train.cli import main; "
            f"sys.exit(main(['evaluate-phase', '--model', {str(a)!r}, '--data', {str(toy16['val'])!r}, "
            f"'--json', {str(js)!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ev = json.loads(js.read_text())
    assert ev["phase_rmse_pct"] == pytest.approx(ma["evaluation"]["phase_rmse_pct"], abs=1e-9)
    assert ev["other_windows"]["by_activity"]["stand"]["windows"] > 0
