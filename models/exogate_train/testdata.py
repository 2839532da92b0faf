"""A small writer of datasets in the exogate format, for tests and the slow training check.

The signals are a toy, not a biomechanical model: ID trials are noisy multi-harmonic cycles
(walking, a gait phase ramp per leg), OOD trials are standing (near-constant) or random jerky
movement. Enough to tell the two apart.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

DEFAULT_CHANNELS = [
    (f"{side}_{q}", unit, lo, hi)
    for side in ("l", "r")
    for q, unit, lo, hi in (
        ("accel_x", "g", -4.0, 4.0), ("accel_y", "g", -4.0, 4.0), ("accel_z", "g", -4.0, 4.0),
        ("gyro_x", "deg/s", -1000.0, 1000.0), ("gyro_y", "deg/s", -1000.0, 1000.0),
        ("gyro_z", "deg/s", -1000.0, 1000.0), ("ankle_angle", "deg", -90.0, 63.0),
        ("ankle_velocity", "deg/s", -2000.0, 2000.0),
    )
]


def channels_spec(n: int) -> list[tuple[str, str, float, float]]:
    if n <= len(DEFAULT_CHANNELS):
        return DEFAULT_CHANNELS[:n]
    return [(f"ch{i}", "au", -100.0, 100.0) for i in range(n)]


def synth_trial(rng, kind: str, samples: int, rate: float, n_ch: int, subject_gain: float):
    t = np.arange(samples) / rate
    x = np.zeros((samples, n_ch))
    lp = np.full(samples, np.nan)
    rp = np.full(samples, np.nan)
    if kind == "walk":
        f = rng.uniform(0.8, 1.1) * (rate / 175.0 if rate < 50 else 1.0)
        ph = (f * t + rng.uniform()) % 1.0
        lp, rp = ph, (ph + 0.5) % 1.0
        for c in range(n_ch):
            p = lp if c < n_ch // 2 else rp
            a1, a2 = rng.uniform(0.5, 1.5, 2) * subject_gain
            x[:, c] = a1 * np.sin(2 * np.pi * p + c) + a2 * np.sin(4 * np.pi * p + 0.5 * c)
        x += 0.05 * rng.standard_normal(x.shape)
    elif kind == "stand":
        x += rng.uniform(-0.3, 0.3, n_ch) + 0.02 * rng.standard_normal(x.shape)
    else:  # "jerk"
        steps = rng.standard_normal((samples, n_ch)).cumsum(0) * 0.15
        x += steps - steps.mean(0) + 0.3 * rng.standard_normal(x.shape)
    return x, lp, rp


def write_dataset(out: str | Path, subjects: int = 3, trials_per_subject: int = 2, samples: int = 700,
                  channels: int = 16, rate: float = 175.0, ood_kinds=(), labels: bool = True, seed: int = 0,
                  gzip_files: bool = False, dataset_id: str | None = None) -> Path:
    """ID trials ("walk") per subject, then one trial per kind in `ood_kinds` ("stand", "jerk")."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    spec = channels_spec(channels)
    trials = []
    for s in range(subjects):
        subj = f"s{s + 1:02d}"
        gain = rng.uniform(0.8, 1.2)
        kinds = ["walk"] * trials_per_subject + list(ood_kinds)
        for ti, kind in enumerate(kinds):
            x, lp, rp = synth_trial(rng, kind, samples, rate, channels, gain)
            ood = kind != "walk"
            name = f"{subj}_t{ti + 1:03d}.csv" + (".gz" if gzip_files else "")
            header = [c[0] for c in spec] + (["activity", "ood", "l_phase", "r_phase"] if labels else [])
            lines = [",".join(header)]
            for i in range(samples):
                row = [f"{v:.6g}" for v in x[i]]
                if labels:
                    row += [kind, "1" if ood else "0",
                            "" if np.isnan(lp[i]) else f"{lp[i]:.6f}", "" if np.isnan(rp[i]) else f"{rp[i]:.6f}"]
                lines.append(",".join(row))
            data = ("\n".join(lines) + "\n").encode()
            (out / name).write_bytes(gzip.compress(data) if gzip_files else data)
            trials.append({"file": name, "subject": subj, "trial": f"t{ti + 1:03d}", "samples": samples,
                           "condition": {"setting": "toy"},
                           "segments": [{"start": 0, "end": samples, "activity": kind, "ood": ood}]})
    index = {"format": "exogate-dataset", "format_version": 1,
             "dataset_id": dataset_id or f"toy/seed-{seed}", "sample_rate_hz": rate,
             "channels": [{"name": n, "unit": u, "min": lo, "max": hi} for n, u, lo, hi in spec],
             "trials": trials, "generator": {"name": "exogate_train.testdata", "seed": seed}}
    (out / "index.json").write_text(json.dumps(index, indent=1))
    return out
