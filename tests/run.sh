#!/usr/bin/env bash
# The project's test command (`make test`; CI's .ci/run calls it). On a fresh machine it installs
# the Python venv (PyTorch, onnxruntime==1.31.1, ...; ~3 GB, reused after), then runs every check:
# formatting, lints, the Rust tests (real ONNX Runtime, real server on 127.0.0.1:0), a short
# coverage-guided fuzz run of the stream's untrusted input (cargo-fuzz, stable toolchain) and the
# Python tests (real PyTorch, real onnxruntime).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

step() { printf '\n==> %s (%s)\n' "$*" "$(date +%T)"; }

# A clean run builds every crate once: incremental caches would only add gigabytes to the disk.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
df -h . | tail -1 | awk '{print "disk before: " $4 " free"}'
trap 'df -h . | tail -1 | awk "{print \"disk after: \" \$4 \" free\"}"' EXIT

step "system tools for the observability and deployment tests (prometheus, chromium, systemd, strace)"
missing=()
command -v prometheus >/dev/null && command -v promtool >/dev/null || missing+=(prometheus)
command -v chromium >/dev/null || missing+=(chromium)
command -v systemd-analyze >/dev/null && command -v systemd-sysusers >/dev/null || missing+=(systemd)
command -v strace >/dev/null || missing+=(strace)
if ((${#missing[@]})); then
    apt-get update && apt-get install -y --no-install-recommends "${missing[@]}"
fi
# Every test whose tool is installed above must run: a missing one fails instead of skipping.
export EXOGATE_STRICT_TESTS=1

step "python venv (models/setup-venv.sh)"
bash models/setup-venv.sh

step "cargo fmt --check"
cargo fmt --all --check

# Disk: the fuzz build (its own target directory, sanitizer flags) runs before the workspace's
# and is removed once its runs are done (EXOGATE_FUZZ_CLEAN=1), so the two never sit on the disk
# together beside the ~5 GB venv.
step "fuzz targets (tests/fuzz.sh: harness tests, regressions, 30 s of libFuzzer per target)"
EXOGATE_FUZZ_CLEAN="${EXOGATE_FUZZ_CLEAN:-1}" bash tests/fuzz.sh

step "cargo clippy -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings

# Every cargo command from here on selects the whole workspace: `-p exogate` alone unifies
# other features, which rebuilt zenoh, tonic and the server a second (and third) time, ~1 GB.
step "cargo test"
cargo test --workspace --locked

step "timing tests, each alone (the ignored ones: they measure deadlines on the two shared cores)"
cargo test --workspace --test it --locked -- --ignored

step "pytest (training pipeline)"
.venv/bin/python -m pytest -q models/tests

step "python client (clients/python: stubs generated from proto/ by its build)"
# Built with the venv's own setuptools + grpcio-tools (so the stubs match its grpcio; works offline).
.venv/bin/python -c 'import setuptools, grpc_tools' 2>/dev/null ||
    .venv/bin/python -m pip install --disable-pip-version-check --no-cache-dir -q "setuptools>=77" grpcio-tools
.venv/bin/python -m pip install --disable-pip-version-check --no-cache-dir -q --no-build-isolation -e clients/python
.venv/bin/python -m pytest -q clients/python/tests

step "deployment files (systemd-analyze, promtool, strace, manifests; tests/test_deploy.py)"
# The unit's seccomp and system-call rules are tried on the server that cargo test built.
target_dir="$(cargo metadata --format-version 1 --no-deps --locked |
    .venv/bin/python -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
cargo build -q --locked --workspace --tests --bin exogate
EXOGATE_BIN="$target_dir/debug/exogate" .venv/bin/python -m pytest -q -rs tests/test_deploy.py

step "cross-language: exogate eval (Rust) and exogate-train evaluate (Python) agree"
.venv/bin/python -m pytest -q tests/test_eval_agreement.py

step "the base controller on the generated test split (tests/test_controller_eval.py)"
.venv/bin/python -m pytest -q tests/test_controller_eval.py

step "a real recording end to end (tests/test_realdata.py: BasicMotions from the aeon wheel, trained at the defaults)"
.venv/bin/python -m pytest -q tests/test_realdata.py
