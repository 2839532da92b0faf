"""Weights of the ensembles' causal TCNs for the server's incremental (sample-by-sample) mode.

The gate server evaluates an ensemble stream one sample at a time from these weights (natively, with
per-layer ring buffers), instead of running the whole 175-sample window through ONNX Runtime for
every decision. The file is `tcn_weights.npy` (float32, 1-D) and the manifest's `incremental`
entry describes it (models/BUNDLE.md):

    {"kind": "tcn", "weights": "tcn_weights.npy", "branches": B, "heads": H, "channels": C,
     "filters": F, "kernel": K, "dilations": [1, 2, 4], "order": "conv_relu_bn", "tanh": true}

Flat layout, branch after branch; per branch, per layer l (input channels c_l = C, then F):
conv weight [F, c_l, K] (row-major), conv bias [F], BN scale [F] = gamma / sqrt(var + eps),
BN shift [F] = beta - mean * scale; then the head weight [H, F] and head bias [H]. Per layer:
y = scale * relu(conv(x)) + shift (PyTorch's Conv1d -> ReLU -> BatchNorm1d in eval mode).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from . import nets


def tcn_spec(model: nets.Ensemble) -> dict:
    b0 = model.branches[0]
    return {
        "kind": "tcn",
        "weights": "tcn_weights.npy",
        "branches": len(model.branches),
        "heads": int(b0.head.out_features),
        "channels": int(b0.convs[0].in_channels),
        "filters": int(b0.convs[0].out_channels),
        "kernel": int(b0.kernel),
        "dilations": [int(d) for d in b0.dilations],
        "order": "conv_relu_bn",
        "tanh": bool(b0.tanh),
    }


@torch.no_grad()
def tcn_weights(model: nets.Ensemble) -> np.ndarray:
    parts: list[np.ndarray] = []
    for br in model.branches:
        for conv, bn in zip(br.convs, br.norms):
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            shift = bn.bias - bn.running_mean * scale
            parts += [conv.weight.reshape(-1), conv.bias, scale, shift]
        parts += [br.head.weight.reshape(-1), br.head.bias]
    return torch.cat([p.detach().float().reshape(-1) for p in parts]).numpy().astype(np.float32)


def expected_len(spec: dict) -> int:
    c, f, k, h = spec["channels"], spec["filters"], spec["kernel"], spec["heads"]
    per = 0
    cin = c
    for _ in spec["dilations"]:
        per += f * cin * k + 3 * f
        cin = f
    per += h * f + h
    return spec["branches"] * per


def write_tcn_weights(bundle_dir: str | Path, model: nets.Ensemble, manifest: dict | None = None) -> dict:
    """Writes `tcn_weights.npy` into the bundle and returns the manifest entry (also stored into
    `manifest` when given)."""
    spec = tcn_spec(model)
    w = tcn_weights(model)
    assert w.size == expected_len(spec), (w.size, expected_len(spec))
    np.save(Path(bundle_dir) / spec["weights"], w)
    if manifest is not None:
        manifest["incremental"] = spec
    return spec


def add_to_bundle(bundle_dir: str | Path, state_dict_path: str | Path) -> dict:
    """Adds the incremental weights to an existing ensemble bundle from its saved state dict."""
    bundle_dir = Path(bundle_dir)
    m = json.loads((bundle_dir / "manifest.json").read_text())
    sd = torch.load(state_dict_path, map_location="cpu")
    n_branches = m["score"]["branches"]
    heads = m["score"]["heads"]
    conv0 = sd["branches.0.convs.0.weight"]
    filters, channels, kernel = conv0.shape
    dil = []
    i = 0
    while f"branches.0.convs.{i}.weight" in sd:
        i += 1
    cfg_dil = m.get("provenance", {}).get("config", {}).get("dilations")
    dil = list(cfg_dil) if cfg_dil else [1, 2, 4][:i]
    model = nets.Ensemble(channels, m["window"], heads=heads, tanh=m["architecture"] == "ensemble-gait-phase",
                          n_branches=n_branches, filters=filters, kernel=kernel, dilations=dil)
    model.load_state_dict(sd)
    model.eval()
    spec = write_tcn_weights(bundle_dir, model, m)
    (bundle_dir / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
    return spec
