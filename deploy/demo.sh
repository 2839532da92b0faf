#!/usr/bin/env bash
# The main job (`make demo`): set up ONNX Runtime (`deploy/setup-ort.sh`: the onnxruntime wheel
# alone in .venv-ort, no PyTorch), build exogate and exogate-lab, then `exogate-lab demo`: the server on the bundled
# default models on 127.0.0.1 (gRPC :50051, HTTP :8080 with the live dashboard at /)
# and four simulated exoskeletons running the outdoor course against it, live in the terminal.
# Ctrl-C stops the fleet, prints its report (the paper's Tables II and III for this run, latency,
# deadline misses) and drains the server. Arguments go to `exogate-lab demo` (see `--help`);
# `--serve-only` (`make serve`) serves the models without the fleet.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
bash deploy/setup-ort.sh
cargo build --release -p exogate -p exogate-lab
if [[ "${1:-}" == "--serve-only" ]]; then
    shift
    exec ./target/release/exogate serve --repository models/repository "$@"
fi
exec ./target/release/exogate-lab demo --repository models/repository "$@"
