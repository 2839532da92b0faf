"""Bundle writer (a real `fit` on a tiny config) and validator: every way a bundle can be
incomplete or inconsistent is rejected with a message naming the problem."""

import json
import shutil

import numpy as np
import onnx
import pytest

from conftest import tiny_cfg
from exogate_train.bundle import BundleError, Scorer, validate_bundle
from exogate_train.data import load_dataset
from exogate_train.scoring import lof_scores, threshold_of
from exogate_train.train import fit


@pytest.fixture(scope="module")
def bundles(toy, tmp_path_factory):
    root = tmp_path_factory.mktemp("repo")
    out = {}
    for arch in ("ensemble-synthetic", "ae-lof", "gan", "baseline-lof"):
        d = root / arch / "1"
        fit(arch, str(toy["train"]), str(d), tiny_cfg(arch), val_dir=str(toy["val"]), progress=False,
            checkpoint_dir=str(root / f".{arch}-ck"))
        out[arch] = d
    return out


def _copy(src, tmp_path):
    dst = tmp_path / "b"
    shutil.copytree(src, dst)
    return dst


def _manifest(d):
    return json.loads((d / "manifest.json").read_text())


def _write(d, m):
    (d / "manifest.json").write_text(json.dumps(m))


def test_written_bundles_are_valid_and_complete(bundles, toy):
    for arch, d in bundles.items():
        m = validate_bundle(d)
        assert m["architecture"] == arch and m["version"] == 1 and m["window"] == 50
        assert len(m["channels"]) == 6 and len(m["scaler"]["mean"]) == 6
        for f in ("manifest.json", "model.onnx", "golden_inputs.npy", "golden_scores.npy", "training_log.json"):
            assert (d / f).is_file(), f
        gi, gs = np.load(d / "golden_inputs.npy"), np.load(d / "golden_scores.npy")
        assert gi.dtype == np.float32 and gi.shape == (24, 6, 50) and gs.dtype == np.float64
        # golden windows are raw (not standardised) and hold ID and OOD windows of the val split
        assert m["provenance"]["golden_windows"]["ood"] == 12
        prov = m["provenance"]
        for k in ("dataset_id", "dataset_sha256", "seed", "code_revision", "date", "epochs", "train_windows",
                  "window_stride", "torch_version", "duration_s"):
            assert k in prov, k
        assert prov["dataset_sha256"] == load_dataset(toy["train"]).sha256
        log = json.loads((d / "training_log.json").read_text())
        assert log["architecture"] == arch
    gan = _manifest(bundles["gan"])
    assert gan["calibration"] == {"kind": "identity"} and gan["score"]["head"] == "one_minus_d"
    ens = _manifest(bundles["ensemble-synthetic"])
    assert ens["calibration"]["kind"] == "logistic" and ens["calibration"]["steepness"] > 0
    assert ens["score"] == {"head": "ensemble_variance", "output": "branches", "branches": 3, "heads": 1}
    assert len(ens["evaluation"]["calibration"]["per_subject"]) == 2  # leave-one-val-subject-out
    assert ens["provenance"]["epochs"]["selected"] >= 1


def test_lof_bundle_reference_and_threshold(bundles):
    d = bundles["ae-lof"]
    m = _manifest(d)
    ref = np.load(d / "lof_reference.npy")
    assert ref.dtype == np.float64 and ref.shape == (60, m["score"]["latent_dim"] + 2)
    assert m["score"]["subsample"]["kept"] == 60 and m["score"]["subsample"]["from"] > 60
    # threshold = 99.5th percentile of the leave-self-out LOF of the reference itself
    from sklearn.neighbors import LocalOutlierFactor

    lof = LocalOutlierFactor(n_neighbors=20, novelty=True).fit(ref[:, :-2])
    assert m["threshold"] == pytest.approx(threshold_of(-lof.negative_outlier_factor_), rel=1e-12)
    gi = np.load(d / "golden_inputs.npy")
    sc = Scorer(d)
    lat = sc.outputs(((gi - np.array(m["scaler"]["mean"])[None, :, None]) / np.array(m["scaler"]["std"])[None, :, None]).astype(np.float32), "latent")
    np.testing.assert_allclose(lof_scores(lat, ref), -lof.score_samples(lat.astype(np.float64)), rtol=1e-9)


def test_golden_scores_reproduce(bundles):
    for d in bundles.values():
        gs = np.load(d / "golden_scores.npy")
        np.testing.assert_allclose(Scorer(d).scores(np.load(d / "golden_inputs.npy")), gs, rtol=1e-12)


@pytest.mark.parametrize("edit, message", [
    (lambda d: (d / "manifest.json").unlink(), "manifest.json is missing"),
    (lambda d: (d / "manifest.json").write_text("{not json"), "malformed JSON"),
    (lambda d: (d / "model.onnx").unlink(), "file 'model.onnx' named in the manifest is missing"),
    (lambda d: (d / "golden_scores.npy").unlink(), "'golden_scores.npy' named in the manifest is missing"),
    (lambda d: _write(d, {**_manifest(d), "window": 60, "window_s": 1.2}), "the manifest says [batch, 6, 60]"),
    (lambda d: _write(d, {**_manifest(d), "channels": _manifest(d)["channels"][:5]}), "scaler has 6 means and 6 stds for 5 channels"),
    (lambda d: _write(d, {**_manifest(d), "onnx": {"file": "model.onnx", "input": "x"}}), "the manifest says one input 'x'"),
    (lambda d: _write(d, {**_manifest(d), "score": {**_manifest(d)["score"], "branches": 7}}), "ONNX output 'branches' has shape"),
    (lambda d: _write(d, {**_manifest(d), "score": {"head": "lof", "output": "latent", "latent_dim": 28, "k": 20,
                                                    "reference": "r.npy"}}), "cannot use the score head 'lof'"),
    (lambda d: _write(d, {**_manifest(d), "calibration": {"kind": "logistic", "steepness": -1}}), "steepness -1 must be positive"),
    (lambda d: _write(d, {**_manifest(d), "median_filter": {"seconds": -0.5}}), "median_filter seconds must be positive"),
    (lambda d: _write(d, {**_manifest(d), "median_filter": {"seconds": 0.5, "length": 88}}), "median_filter needs either"),
    (lambda d: _write(d, {**_manifest(d), "window_s": 2.0}), "is not the window of 50 samples"),
    (lambda d: _write(d, {**_manifest(d), "decision": {"hold_s": -1, "ramp_s": 0.5}}), "decision.hold_s -1 must be"),
    (lambda d: _write(d, {k: v for k, v in _manifest(d).items() if k != "threshold"}), "lacks 'threshold'"),
    (lambda d: np.save(d / "golden_scores.npy", np.load(d / "golden_scores.npy") + 1.0), "golden window 0: score"),
    (lambda d: np.save(d / "golden_inputs.npy", np.load(d / "golden_inputs.npy")[:10]), "golden scores are float64 [24], expected float64 [10]"),
])
def test_validator_rejects(bundles, tmp_path, edit, message):
    d = _copy(bundles["ensemble-synthetic"], tmp_path)
    validate_bundle(d)
    edit(d)
    with pytest.raises(BundleError) as e:
        validate_bundle(d)
    assert message in str(e.value), str(e.value)


def test_validator_rejects_lof_problems(bundles, tmp_path):
    d = _copy(bundles["ae-lof"], tmp_path)
    ref = np.load(d / "lof_reference.npy")
    (d / "lof_reference.npy").unlink()
    with pytest.raises(BundleError, match="'lof_reference.npy' named in the manifest is missing"):
        validate_bundle(d)
    np.save(d / "lof_reference.npy", ref[:, :-1])
    with pytest.raises(BundleError, match=r"expected float64 \[m, 30\]"):
        validate_bundle(d)
    np.save(d / "lof_reference.npy", ref[:20])
    with pytest.raises(BundleError, match="fewer than k \\+ 1 = 21"):
        validate_bundle(d)


def test_validator_rejects_wrong_onnx_output_and_fixed_batch(bundles, tmp_path):
    d = _copy(bundles["gan"], tmp_path)
    m = onnx.load(str(d / "model.onnx"))
    m.graph.output[0].name = "prob"
    for node in m.graph.node:
        node.output[:] = ["prob" if o == "d" else o for o in node.output]
    onnx.save(m, str(d / "model.onnx"))
    with pytest.raises(BundleError, match="ONNX model has no output 'd'"):
        validate_bundle(d)
    d2 = _copy(bundles["gan"], tmp_path / "x")
    m = onnx.load(str(d2 / "model.onnx"))
    m.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 4
    onnx.save(m, str(d2 / "model.onnx"))
    with pytest.raises(BundleError, match="fixed batch axis 4"):
        validate_bundle(d2, check_golden=False)


def test_the_method_is_in_seconds_and_old_bundles_still_validate(bundles, tmp_path):
    """0.5 s filter at the toy data's 50 Hz = 25 samples; window 1 s; hold and ramp recorded. A
    bundle with the older `{"length", "at_hop"}` filter still validates, and gives the same length."""
    from exogate_train.scoring import median_len

    for arch, d in bundles.items():
        m = _manifest(d)
        assert m["median_filter"] == {"seconds": 0.5}, arch
        assert m["window_s"] == 1.0 and m["decision"] == {"hold_s": 0.5, "ramp_s": 0.5}
        assert median_len(m, 1) == 25 and median_len(m, 10) == 3  # 2.5 rounds half away from zero
        assert m["provenance"]["spans"]["median_filter_samples"] == 25
    old = _copy(bundles["ae-lof"], tmp_path)
    m = _manifest(old)
    m["median_filter"] = {"length": 25, "at_hop": 1}
    del m["window_s"], m["decision"]
    _write(old, m)
    validate_bundle(old)
    assert median_len(m, 10) == 3


def test_baseline_lof_bundle_is_lof_on_window_statistics(bundles, toy):
    """The served baseline: its ONNX `features` are the per-channel mean and population std of the
    standardised window, and its scores are scikit-learn's LOF (novelty mode) of those features."""
    from sklearn.neighbors import LocalOutlierFactor

    from exogate_train.data import standardise
    from exogate_train.judge import window_stats

    d = bundles["baseline-lof"]
    m = validate_bundle(d)
    assert m["architecture"] == "baseline-lof"
    assert m["score"]["head"] == "lof" and m["score"]["output"] == "features" and m["score"]["latent_dim"] == 12
    sc = Scorer(d)
    gi = np.load(d / "golden_inputs.npy")
    x = standardise(gi, sc.mean, sc.std)
    feats = sc.outputs(x, "features").astype(np.float64)
    np.testing.assert_allclose(feats, window_stats(x), rtol=1e-5, atol=1e-5)
    ref = np.load(d / "lof_reference.npy")
    lof = LocalOutlierFactor(n_neighbors=20, novelty=True).fit(ref[:, :12])
    np.testing.assert_allclose(sc.scores(gi), -lof.score_samples(feats), rtol=1e-9, atol=1e-12)
    assert m["evaluation"]["judgement"]["verdict"]["status"] == "this is the baseline"


def test_fit_judges_every_model_against_the_baseline(bundles):
    for arch in ("ensemble-synthetic", "ae-lof", "gan"):
        j = _manifest(bundles[arch])["evaluation"]["judgement"]
        for who in ("model", "baseline"):
            fig = j[who]
            assert 0.0 <= fig["raw_auroc"] <= 1.0 and 0.0 <= fig["auroc"] <= 1.0, (arch, who, fig)
            assert 0.0 <= fig["false_disengage"] <= 1.0 and fig["id_windows"] > 0 and fig["ood_windows"] > 0
        v = j["verdict"]
        assert v["line"].startswith(arch) and "baseline-lof" in v["line"]
        assert v["below_baseline"] == (j["model"]["auroc"] < j["baseline"]["auroc"] - v["margin"])
