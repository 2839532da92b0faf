"""ONNX export: input `window` float32 [batch, channels, samples] (dynamic batch), outputs as in
models/BUNDLE.md, BatchNorm in inference mode, one file (no external data), opset 18."""

from __future__ import annotations

import io
import logging
import warnings
from pathlib import Path

import torch

OPSET = 18
log = logging.getLogger(__name__)


def export_onnx(module: torch.nn.Module, example: torch.Tensor, path: Path, output_names: list[str]) -> str:
    """Export `module` (switched to eval mode) to `path`; returns the exporter used."""
    module = module.eval()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    errors = []
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            batch = torch.export.Dim("batch", min=1)
            prog = torch.onnx.export(
                module, (example,), input_names=["window"], output_names=output_names,
                dynamic_shapes=({0: batch},), dynamo=True, external_data=False, opset_version=OPSET,
                verbose=False, report=False,
            )
            prog.save(str(path), external_data=False)
        _check(path, output_names)
        return "dynamo"
    except Exception as e:  # noqa: BLE001 - fall back to the legacy exporter
        errors.append(repr(e))
        log.warning("dynamo export failed (%s); using the legacy exporter", e)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module, (example,), str(path), input_names=["window"], output_names=output_names,
            dynamic_axes={"window": {0: "batch"}, **{o: {0: "batch"} for o in output_names}},
            opset_version=OPSET, dynamo=False,
        )
    _check(path, output_names)
    return "legacy"


def _check(path: Path, output_names: list[str]) -> None:
    import onnx

    m = onnx.load(str(path))
    onnx.checker.check_model(m)
    names = [o.name for o in m.graph.output]
    if names != output_names:
        raise RuntimeError(f"exported outputs {names} != {output_names}")
    ins = [i.name for i in m.graph.input]
    if ins != ["window"]:
        raise RuntimeError(f"exported inputs {ins} != ['window']")
    d0 = m.graph.input[0].type.tensor_type.shape.dim[0]
    if d0.HasField("dim_value"):
        raise RuntimeError("batch axis is not dynamic")
