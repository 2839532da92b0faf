#!/usr/bin/env bash
# ONNX Runtime for the server, and nothing else: a small venv at <repo>/.venv-ort holding only the
# onnxruntime==1.31.1 wheel (no dependencies, no PyTorch), whose onnxruntime/capi/ carries the
# libonnxruntime.so.1.31.1 that exogate loads. The server finds it there by itself (server/ort's
# discovery searches .venv-ort, then .venv, in its start directories and their ancestors); elsewhere
# point ORT_DYLIB_PATH at the printed path. Idempotent: a second run only checks.
# Usage: deploy/setup-ort.sh        (`make demo` runs it; `make test` uses models/setup-venv.sh)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo/.venv-ort"
version="1.31.1"
python="${PYTHON:-python3}"
lib_glob="$venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.$version"
dist_glob="$venv/lib/python3*/site-packages/onnxruntime-$version.dist-info"

found() {
    compgen -G "$lib_glob" > /dev/null && compgen -G "$dist_glob" > /dev/null
}

if ! found; then
    if [ ! -x "$venv/bin/python" ]; then
        "$python" -m venv "$venv"
    fi
    # --no-deps: the server needs the shared library only, not numpy, protobuf or sympy.
    "$venv/bin/python" -m pip install --disable-pip-version-check --no-cache-dir -q --no-deps \
        "onnxruntime==$version"
    found || { echo "setup-ort: no libonnxruntime.so.$version under $venv after the install" >&2; exit 1; }
fi
lib="$(compgen -G "$lib_glob" | sort | head -n 1)"
echo "ONNX Runtime ready: $lib"
