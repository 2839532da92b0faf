import numpy as np
import pytest
import torch

from exogate_train.config import resolve
from exogate_train.testdata import write_dataset

torch.set_num_threads(2)

# a tiny configuration of every architecture (fast, still the real code paths)
TINY = {
    "ensemble-gait-phase": {"n_branches": 3, "filters": 6, "kernel": 5, "epochs": 1, "batch_size": 64,
                            "stride": 5, "golden_n": 24},
    "ensemble-synthetic": {"n_branches": 3, "filters": 6, "kernel": 5, "loso_folds": 2, "loso_max_epochs": 2,
                           "patience": 1, "batch_size": 64, "stride": 5, "golden_n": 24},
    "ae-lof": {"max_epochs": 2, "batch_size": 64, "lr": 1e-3, "stride": 5, "lof_reference_size": 60, "golden_n": 24},
    "gan": {"epochs": 2, "batch_size": 64, "stride": 5, "checkpoint_every": 1, "golden_n": 24},
    "baseline-lof": {"stride": 5, "lof_reference_size": 60, "golden_n": 24},
}


def tiny_cfg(arch, **kw):
    return resolve(arch, overrides={**TINY[arch], **kw})


@pytest.fixture(scope="session")
def toy(tmp_path_factory):
    """Small train (ID only, labelled) and val (ID + OOD) datasets: 6 channels, 50 Hz, 300 samples."""
    root = tmp_path_factory.mktemp("toy")
    train = write_dataset(root / "train", subjects=3, trials_per_subject=1, samples=300, channels=6, rate=50.0, seed=1)
    val = write_dataset(root / "val", subjects=2, trials_per_subject=1, samples=300, channels=6, rate=50.0,
                        ood_kinds=("stand",), seed=2)
    return {"train": train, "val": val, "root": root}


@pytest.fixture
def rng():
    return np.random.default_rng(0)
