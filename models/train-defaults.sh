#!/usr/bin/env bash
# Retrain the four default bundles (models/repository/<arch>/1) from the generated data, then write
# models/repository/EVALUATION.md. Usage, from the repository root:
#   models/train-defaults.sh                      # ~30-45 min on 2 CPU cores
#   ARCHS="ae-lof gan" models/train-defaults.sh   # a subset
# Data (seed 42) must exist: see models/README.md for the exo-sim commands that regenerate it.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
py=.venv/bin/python
exo=.venv/bin/exogate-train
data="${DATA:-data}"
archs="${ARCHS:-ae-lof gan ensemble-gait-phase ensemble-synthetic}"
for s in train val test; do
    [ -f "$data/$s/index.json" ] || { echo "missing $data/$s/index.json (generate the data first)" >&2; exit 1; }
done
mkdir -p models/.cache/logs
start=$(date +%s)
for arch in $archs; do
    t0=$(date +%s)
    echo "== $arch: $(date -u +%H:%M:%S)"
    nice -n "${NICE:-10}" "$exo" fit --arch "$arch" --data "$data/train" --val "$data/val" \
        --out "models/repository/$arch/1" --seed 0 --threads "${THREADS:-1}" \
        --checkpoint-dir "models/.cache/checkpoints/$arch" --save-weights models/.cache/weights \
        2>&1 | tee "models/.cache/logs/$arch.log"
    echo "== $arch: $(( $(date +%s) - t0 )) s"
done
echo "== all trained in $(( $(date +%s) - start )) s"
"$exo" validate models/repository/*/1
"$exo" evaluate --repository models/repository --data "$data/test" --no-progress \
    --json models/repository/evaluation.json --markdown models/repository/EVALUATION.md \
    --command ".venv/bin/exogate-train evaluate --repository models/repository --data data/test --json models/repository/evaluation.json --markdown models/repository/EVALUATION.md   # models/train-defaults.sh retrains the four bundles first"
