#!/usr/bin/env bash
# Retrain the default bundles (models/repository/<arch>/1: the four estimators and the baseline-lof
# they are judged against) from the generated data, then write
# models/repository/EVALUATION.md. Usage, from the repository root:
#   models/train-defaults.sh                      # ~26 min on 2 CPU cores (two lanes, 1 torch thread each)
#   ARCHS="ae-lof gan" models/train-defaults.sh   # a subset, one lane
#   ARCHS=phase models/train-defaults.sh          # only the controller's gait-phase model
# The controller's gait-phase model (models/controller/phase/1, `exogate-train fit-phase`) is an
# optional step: trained when ARCHS is unset or names "phase".
# Data (seed 42) must exist: see models/README.md for the exo-sim commands that regenerate it.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
exo=.venv/bin/exogate-train
data="${DATA:-data}"
for s in train val test; do
    [ -f "$data/$s/index.json" ] || { echo "missing $data/$s/index.json (generate the data first)" >&2; exit 1; }
done
mkdir -p models/.cache/logs

fit_one() {
    local arch="$1" t0
    t0=$(date +%s)
    echo "== $arch: start $(date -u +%H:%M:%S)"
    nice -n "${NICE:-10}" "$exo" fit --arch "$arch" --data "$data/train" --val "$data/val" \
        --out "models/repository/$arch/1" --seed 0 --threads "${THREADS:-1}" \
        --checkpoint-dir "models/.cache/checkpoints/$arch" --save-weights models/.cache/weights \
        --no-progress > "models/.cache/logs/$arch.log" 2>&1 \
        || { echo "== $arch: FAILED (models/.cache/logs/$arch.log)"; tail -5 "models/.cache/logs/$arch.log"; return 1; }
    echo "== $arch: $(( $(date +%s) - t0 )) s"
}

fit_phase() {
    local t0
    t0=$(date +%s)
    echo "== phase: start $(date -u +%H:%M:%S)"
    nice -n "${NICE:-10}" "$exo" fit-phase --data "$data/train" --val "$data/val" \
        --out models/controller/phase/1 --seed 0 --threads "${THREADS:-1}" \
        --no-progress > models/.cache/logs/phase.log 2>&1 \
        || { echo "== phase: FAILED (models/.cache/logs/phase.log)"; tail -5 models/.cache/logs/phase.log; return 1; }
    "$exo" evaluate-phase --model models/controller/phase/1 --data "$data/test" \
        --json models/.cache/phase-test.json > models/.cache/logs/phase-test.log 2>&1 \
        || { echo "== phase: evaluate-phase FAILED (models/.cache/logs/phase-test.log)"; return 1; }
    echo "== phase: $(( $(date +%s) - t0 )) s (test figures: models/.cache/logs/phase-test.log)"
}

lane() {
    local a
    for a in "$@"; do
        if [ "$a" = phase ]; then fit_phase || return 1; else fit_one "$a" || return 1; fi
    done
}

start=$(date +%s)
if [ -n "${ARCHS:-}" ]; then
    # shellcheck disable=SC2086
    lane $ARCHS
else
    # two lanes of about equal length on two cores: the gait-phase ensemble and the controller's
    # phase model | the three others
    lane ensemble-gait-phase phase & a=$!
    lane baseline-lof ae-lof gan ensemble-synthetic & b=$!
    ra=0; rb=0
    wait "$a" || ra=$?
    wait "$b" || rb=$?
    [ "$ra" -eq 0 ] && [ "$rb" -eq 0 ] || { echo "== a lane failed" >&2; exit 1; }
fi
echo "== all trained in $(( $(date +%s) - start )) s"
"$exo" validate models/repository/*/1
# Table I twice: the Python pipeline (onnxruntime + numpy heads) and the server's path
# (`exogate eval`, Rust gate library + ONNX Runtime), which writes EVALUATION.md when it is built;
# the two must agree to 1e-6.
"$exo" evaluate --repository models/repository --data "$data/test" --no-progress \
    --json models/.cache/evaluation-python.json --markdown models/.cache/evaluation-python.md \
    --command ".venv/bin/exogate-train evaluate --repository models/repository --data data/test" > /dev/null
exogate="${EXOGATE:-}"
for b in target/release/exogate target/debug/exogate; do
    [ -z "$exogate" ] && [ -x "$b" ] && exogate="$b"
done
if [ -n "$exogate" ]; then
    "$exogate" eval --repository models/repository --data "$data/test" --intra-threads "${THREADS:-1}" \
        --markdown models/repository/EVALUATION.md --json models/repository/evaluation.json \
        > models/.cache/logs/exogate-eval.log 2>&1
    "$exo" compare-eval models/repository/evaluation.json models/.cache/evaluation-python.json --tol 1e-6
else
    echo "== no exogate binary (cargo build --release -p exogate): EVALUATION.md from the Python evaluation" >&2
    cp models/.cache/evaluation-python.md models/repository/EVALUATION.md
    cp models/.cache/evaluation-python.json models/repository/evaluation.json
fi
echo "== evaluation written to models/repository/EVALUATION.md ($(( $(date +%s) - start )) s in all)"
