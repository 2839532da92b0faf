"""Any rate from 10 to 500 Hz, any channel count, trains at the defaults with the method's spans in
seconds: a 1 s window, a 0.5 s median filter (5 samples at 10 Hz, 250 at 500 Hz), the stride and
calibration hop scaled to the rate, and the shape adaptation (TCN kernel, AE strides, GAN latent)
recorded in the bundle. Real `fit` runs of every architecture at its defaults, only the wall-time
budget shortened (`budget_s`: the default scales with the data) so that the suite stays fast."""

import json

import pytest

from exogate_train.bundle import validate_bundle
from exogate_train.config import resolve
from exogate_train.scoring import median_len
from exogate_train.testdata import write_dataset
from exogate_train.train import fit

ARCHS = ("ensemble-gait-phase", "ensemble-synthetic", "ae-lof", "gan", "baseline-lof")
CASES = [(10.0, 3, 300), (500.0, 20, 1200)]  # rate, channels, samples per trial


@pytest.fixture(scope="module", params=CASES, ids=lambda c: f"{c[0]:g}Hz-{c[1]}ch")
def data(request, tmp_path_factory):
    rate, channels, samples = request.param
    root = tmp_path_factory.mktemp(f"rate{rate:g}")
    train = write_dataset(root / "train", subjects=2, trials_per_subject=1, samples=samples, channels=channels,
                          rate=rate, seed=7)
    val = write_dataset(root / "val", subjects=2, trials_per_subject=1, samples=samples, channels=channels,
                        rate=rate, ood_kinds=("stand",), seed=8)
    return {"train": train, "val": val, "root": root, "rate": rate, "channels": channels}


@pytest.mark.parametrize("arch", ARCHS)
def test_trains_at_the_defaults_with_the_method_in_seconds(data, arch):
    out = data["root"] / "repo" / arch / "1"
    cfg = resolve(arch, overrides={"golden_n": 24, **({} if arch == "baseline-lof" else {"budget_s": 2.0})})
    m = fit(arch, str(data["train"]), str(out), cfg, val_dir=str(data["val"]), progress=False,
            checkpoint_dir=str(data["root"] / f".{arch}-ck"))
    validate_bundle(out)
    rate, c = data["rate"], data["channels"]
    w = int(rate)
    assert m["window"] == w and m["window_s"] == 1.0 and len(m["channels"]) == c
    assert m["median_filter"] == {"seconds": 0.5}
    spans = m["provenance"]["spans"]
    assert spans["median_filter_samples"] == round(0.5 * rate)  # 5 at 10 Hz, 250 at 500 Hz (not 88)
    assert median_len(m, 1) == round(0.5 * rate)
    step = 20 if arch in ("ensemble-gait-phase", "ensemble-synthetic", "gan") else 10  # samples at 175 Hz
    assert spans["stride"] == max(1, round(rate * step / 175))  # e.g. 1 at 10 Hz, 29 or 57 at 500 Hz
    assert spans["eval_hop"] == max(1, round(rate * 10 / 175))
    assert m["decision"] == {"hold_s": 0.5, "ramp_s": 0.5}
    assert "judgement" in m["evaluation"]
    log = json.loads((out / "training_log.json").read_text())
    if arch.startswith("ensemble"):
        tcn = m["provenance"]["tcn"]
        assert tcn["receptive_field"] <= w, tcn  # the kernel shrinks to fit a 10-sample window
        assert m["incremental"]["kernel"] == tcn["kernel"]
    elif arch == "ae-lof":
        shape = m["provenance"]["shape"]
        assert shape["lengths"][0] == w and shape["latent_dim"] == m["score"]["latent_dim"], shape
    elif arch == "gan":
        assert m["provenance"]["shape"]["latent_steps"] == max(1, round(w / 5))
    else:
        assert m["score"]["latent_dim"] == 2 * c
    assert log["architecture"] == arch
