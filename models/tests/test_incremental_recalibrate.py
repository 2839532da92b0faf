"""Incremental TCN weights (the server's sample-by-sample mode) and `recalibrate`."""

import json
import shutil

import numpy as np
import pytest
import torch

from conftest import tiny_cfg
from exogate_train import nets
from exogate_train.bundle import BundleError, validate_bundle
from exogate_train.calibrate import recalibrate
from exogate_train.cli import main
from exogate_train.incremental import expected_len, tcn_spec, tcn_weights
from exogate_train.testdata import write_dataset
from exogate_train.train import fit


def _numpy_tcn(flat: np.ndarray, spec: dict, x: np.ndarray) -> np.ndarray:
    """The documented layout, evaluated directly: per layer y = scale * relu(conv(x) + bias) + shift."""
    B, H, C, F, K = spec["branches"], spec["heads"], spec["channels"], spec["filters"], spec["kernel"]
    pos = 0

    def take(n):
        nonlocal pos
        v = flat[pos:pos + n]
        pos += n
        return v.astype(np.float64)

    outs = []
    for _ in range(B):
        h = x.astype(np.float64)  # [C, W]
        cin = C
        for d in spec["dilations"]:
            w = take(F * cin * K).reshape(F, cin, K)
            b, sc, sh = take(F), take(F), take(F)
            pad = (K - 1) * d
            hp = np.concatenate([np.zeros((cin, pad)), h], axis=1)
            y = np.zeros((F, h.shape[1]))
            for k in range(K):
                y += w[:, :, k] @ hp[:, k * d:k * d + h.shape[1]]
            h = sc[:, None] * np.maximum(y + b[:, None], 0) + sh[:, None]
            cin = F
        hw, hb = take(H * F).reshape(H, F), take(H)
        o = hw @ h[:, -1] + hb
        outs.append(np.tanh(o) if spec["tanh"] else o)
    assert pos == flat.size
    return np.stack(outs)


@pytest.mark.parametrize("tanh", [True, False])
def test_tcn_weight_layout_reproduces_the_network(tanh):
    torch.manual_seed(0)
    m = nets.Ensemble(4, 60, heads=2 if tanh else 1, tanh=tanh, n_branches=3, filters=5, kernel=6)
    m.train()
    with torch.no_grad():
        for _ in range(3):
            m(torch.randn(16, 4, 60) * 2 + 1)
    m.eval()
    spec, flat = tcn_spec(m), tcn_weights(m)
    assert flat.dtype == np.float32 and flat.size == expected_len(spec)
    assert spec["order"] == "conv_relu_bn" and spec["dilations"] == [1, 2, 4] and spec["tanh"] is tanh
    x = torch.randn(2, 4, 60)
    with torch.no_grad():
        ref = m(x).numpy()
    for i in range(2):
        np.testing.assert_allclose(_numpy_tcn(flat, spec, x[i].numpy()), ref[i], atol=1e-5)


@pytest.fixture(scope="module")
def ens_bundle(toy, tmp_path_factory):
    d = tmp_path_factory.mktemp("inc") / "ensemble-gait-phase" / "1"
    fit("ensemble-gait-phase", str(toy["train"]), str(d), tiny_cfg("ensemble-gait-phase"), val_dir=str(toy["val"]),
        progress=False, cache_dir=str(d.parent.parent / "weights"))
    return d


def test_fit_writes_incremental_weights(ens_bundle):
    m = validate_bundle(ens_bundle)
    inc = m["incremental"]
    assert inc["weights"] == "tcn_weights.npy" and inc["branches"] == 3 and inc["heads"] == 2 and inc["tanh"]
    assert np.load(ens_bundle / "tcn_weights.npy").size == expected_len(inc)


def test_validator_rejects_bad_incremental_weights(ens_bundle, tmp_path):
    d = tmp_path / "b"
    shutil.copytree(ens_bundle, d)
    w = np.load(d / "tcn_weights.npy")
    np.save(d / "tcn_weights.npy", w[:-1])
    with pytest.raises(BundleError, match="the spec implies float32"):
        validate_bundle(d)
    (d / "tcn_weights.npy").unlink()
    with pytest.raises(BundleError, match="'tcn_weights.npy' named in the manifest is missing"):
        validate_bundle(d)


def test_add_incremental_from_saved_weights(ens_bundle, tmp_path):
    d = tmp_path / "b"
    shutil.copytree(ens_bundle, d)
    ref = np.load(d / "tcn_weights.npy")
    m = json.loads((d / "manifest.json").read_text())
    del m["incremental"]
    (d / "manifest.json").write_text(json.dumps(m))
    (d / "tcn_weights.npy").unlink()
    assert main(["add-incremental", str(d), "--weights", str(ens_bundle.parent.parent / "weights" / "ensemble-gait-phase.pt")]) == 0
    np.testing.assert_array_equal(np.load(d / "tcn_weights.npy"), ref)


def test_recalibrate_on_a_new_val_split(ens_bundle, tmp_path):
    d = tmp_path / "b"
    shutil.copytree(ens_bundle, d)
    before = json.loads((d / "manifest.json").read_text())
    val2 = write_dataset(tmp_path / "val2", subjects=3, trials_per_subject=1, samples=300, channels=6, rate=50.0,
                         ood_kinds=("stand",), seed=9)
    m = recalibrate(str(d), str(val2), progress=False)
    assert m["threshold"] == before["threshold"] and m["scaler"] == before["scaler"]
    assert m["provenance"]["val_dataset_sha256"] != before["provenance"]["val_dataset_sha256"]
    assert len(m["evaluation"]["calibration"]["per_subject"]) == 3
    assert m["calibration"]["kind"] == "logistic" and m["calibration"]["steepness"] > 0
    validate_bundle(d)
