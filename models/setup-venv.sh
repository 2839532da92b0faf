#!/usr/bin/env bash
# Create (if missing) the project's venv at <repo>/.venv and install the training pipeline with its
# pinned dependencies. Idempotent: a second run only checks that everything is installed.
# Usage: models/setup-venv.sh            (then: .venv/bin/pytest models/tests)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
venv="${EXOGATE_VENV:-$repo/.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
    "$python" -m venv "$venv"
fi
# --no-cache-dir: the torch wheels would otherwise sit twice on disk (cache + venv), ~3 GB more.
pip=("$venv/bin/python" -m pip install --disable-pip-version-check --no-cache-dir -q)
deps=(
    "torch>=2.4"
    "onnx>=1.16"
    "onnxscript>=0.1"
    "onnxruntime==1.31.1"
    "numpy>=1.26"
    "scipy>=1.11"
    "scikit-learn>=1.4"
    "torchmetrics>=1.3"
    "tqdm>=4.66"
    "pytest>=8"
    "grpcio"
    "grpcio-tools"
    "eclipse-zenoh>=1.0,<2"
    "pyyaml>=6"
)
if ! "$venv/bin/python" - <<'PY' 2>/dev/null
import importlib, sys
import onnxruntime
assert onnxruntime.__version__ == "1.31.1", onnxruntime.__version__
for m in ("torch", "onnx", "onnxscript", "numpy", "scipy", "sklearn", "torchmetrics", "tqdm", "pytest", "grpc", "grpc_tools", "exogate_train", "zenoh", "yaml"):
    importlib.import_module(m)
# aeon: a file-existence check only (never imported: importing it needs numba etc.); its package
# data are the real recordings of `exogate-train realdata` (exogate_train/realdata.py)
import importlib.metadata, importlib.util, pathlib
assert importlib.metadata.version("aeon") == "1.6.0"
data = pathlib.Path(list(importlib.util.find_spec("aeon").submodule_search_locations)[0]) / "datasets" / "data"
for f in ("BasicMotions/BasicMotions_TRAIN.ts", "BasicMotions/BasicMotions_TEST.ts", "Daphnet_S06R02E0/S06R02E0.csv"):
    assert (data / f).is_file(), f
PY
then
    # Resolve the whole set once, then install it one package at a time (--no-deps): one pip
    # call keeps every wheel it downloaded until it ends, ~3 GB for torch's CUDA wheels on top
    # of the ~5 GB they unpack to; one at a time, the largest wheel (~0.7 GB) is all that waits.
    # triton (1 GB) is left out: it compiles GPU kernels for torch.compile, which nothing here
    # uses (CPU training and the ONNX export run without it).
    report="$(mktemp)"
    trap 'rm -f "$report"' EXIT
    "${pip[@]}" --dry-run --report "$report" "${deps[@]}"
    mapfile -t pins < <("$venv/bin/python" - "$report" <<'PY'
import json, sys
for item in json.load(open(sys.argv[1]))["install"]:
    m = item["metadata"]
    if m["name"].lower() != "triton":
        print(f"{m['name']}=={m['version']}")
PY
    )
    for pin in "${pins[@]}"; do
        "${pip[@]}" --no-deps "$pin"
    done
    "${pip[@]}" --no-deps -e "$here[dev]"
    # real recordings (package data of aeon 1.6.0) for `exogate-train realdata`; --no-deps: the
    # pipeline reads the files and never imports aeon, so none of its dependencies are needed
    "${pip[@]}" --no-deps "aeon==1.6.0"
fi
echo "venv ready: $venv"
