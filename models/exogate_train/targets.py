"""Training targets of the two ensembles."""

from __future__ import annotations

import numpy as np


def synthetic_target(x: np.ndarray) -> np.ndarray:
    """Sum over channel pairs i > j of the Pearson correlation corr(x_i, x_j) over the window.

    x: [n, C, W] (raw or standardised: correlation is invariant to per-channel affine scaling).
    A channel that is constant over the window has no defined correlation; its pairs count 0.
    Returns float64 [n].
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 2:
        x = x[None]
    out = np.empty(len(x))
    for i in range(0, len(x), 2048):
        blk = x[i:i + 2048]
        z = blk - blk.mean(axis=2, keepdims=True)
        sd = np.sqrt((z ** 2).mean(axis=2, keepdims=True))
        ok = sd > 1e-12 * (1.0 + np.abs(blk).max(axis=2, keepdims=True))
        z = np.where(ok, z / np.where(ok, sd, 1.0), 0.0)
        r = np.einsum("nct,ndt->ncd", z, z) / blk.shape[2]
        total = r.sum(axis=(1, 2))
        diag = np.einsum("ncc->n", r)
        out[i:i + 2048] = (total - diag) / 2.0
    return out


def gait_phase_target(l_phase: np.ndarray, r_phase: np.ndarray) -> np.ndarray:
    """[n, 2]: sin(2 pi phase) left, right (phase in [0, 1) at the window's last sample)."""
    return np.stack([np.sin(2 * np.pi * l_phase), np.sin(2 * np.pi * r_phase)], axis=1)
