"""Slow check (run on demand: `.venv/bin/pytest models/tests -m slow`): each architecture trained
a few epochs on a small generated dataset puts ID windows below OOD windows (AUROC > 0.9)."""

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from exogate_train.bundle import Scorer
from exogate_train.config import resolve
from exogate_train.data import load_dataset, make_windows
from exogate_train.testdata import write_dataset
from exogate_train.train import fit

SETTINGS = {
    "ensemble-gait-phase": {"epochs": 8, "batch_size": 256, "stride": 5},
    "ensemble-synthetic": {"epochs": 8, "batch_size": 256, "stride": 5},
    "ae-lof": {"max_epochs": 15, "batch_size": 256, "stride": 5, "lof_reference_size": 1000},
    "gan": {"epochs": 15, "batch_size": 128, "stride": 5},
}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("slow")
    train = write_dataset(root / "train", subjects=4, trials_per_subject=2, samples=1750, seed=11)
    val = write_dataset(root / "val", subjects=2, trials_per_subject=1, samples=1750, ood_kinds=("stand", "jerk"), seed=12)
    return train, val


@pytest.mark.slow
@pytest.mark.parametrize("arch", list(SETTINGS))
def test_training_separates_id_from_ood(arch, data, tmp_path):
    train, val = data
    out = tmp_path / arch / "1"
    fit(arch, str(train), str(out), resolve(arch, overrides=SETTINGS[arch]), val_dir=str(val), progress=False,
        checkpoint_dir=str(tmp_path / "ck"))
    ds = load_dataset(val)
    w = make_windows(ds, 175, 10)
    lo = np.array([c.min for c in ds.channels]); hi = np.array([c.max for c in ds.channels])
    ok = (w.x > lo[None, :, None]).all(axis=(1, 2)) & (w.x < hi[None, :, None]).all(axis=(1, 2))
    scores = Scorer(out).scores(w.x[ok])
    auc = roc_auc_score(w.ood[ok], scores)
    assert auc > 0.9, f"{arch}: AUROC {auc:.3f}"
