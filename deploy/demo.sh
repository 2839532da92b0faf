#!/usr/bin/env bash
# The main job (`make demo`): set up ONNX Runtime, build exogate, serve the bundled default models
# on 127.0.0.1 (gRPC :50051, HTTP :8080). Ctrl-C drains and stops.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
bash models/setup-venv.sh
cargo build --release -p exogate
exec ./target/release/exogate serve --repository models/repository
