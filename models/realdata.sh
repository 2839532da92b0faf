#!/usr/bin/env bash
# A real recording end to end, as a lab would run it: UEA BasicMotions (a smart watch's 3D
# accelerometer + gyroscope at 10 Hz, shipped inside the aeon==1.6.0 wheel that
# models/setup-venv.sh installs) imported into the dataset format, the label-free architectures and
# the baseline trained at their defaults (the method in seconds: 1 s windows = 10 samples, a 0.5 s
# filter = 5 scores at hop 1), each judged on val against the baseline, then Table I on the held-out
# test cases through the served path (`exogate eval`: the gate library + ONNX Runtime).
# Usage, from the repository root:   models/realdata.sh [OUT]      (default models/.cache/realdata)
# Writes OUT/data (train/val/test), OUT/repository (four bundles), OUT/eval.json, OUT/eval.md,
# OUT/scores_by_activity.{json,md} (each activity's raw scores as multiples of each threshold) and
# OUT/fit-ARCH.log; models/REALDATA.md quotes a run of it. Two lanes of one torch thread each.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
out="${1:-models/.cache/realdata}"
exo="${EXOGATE_TRAIN:-.venv/bin/exogate-train}"
exogate="${EXOGATE:-}"
for b in target/release/exogate target/debug/exogate; do
    [ -z "$exogate" ] && [ -x "$b" ] && exogate="$b"
done
[ -n "$exogate" ] || { echo "no exogate binary: cargo build -p exogate" >&2; exit 1; }
archs=(${ARCHS:-baseline-lof ae-lof gan ensemble-synthetic})
mkdir -p "$out"
"$exo" realdata basicmotions --out "$out/data" --force > "$out/realdata.json"
start=$(date +%s)
fit_one() {
    local arch="$1" t0
    t0=$(date +%s)
    "$exo" fit --arch "$arch" --data "$out/data/train" --val "$out/data/val" --out "$out/repository/$arch/1" \
        --seed 0 --threads 1 --checkpoint-dir "$out/checkpoints/$arch" --no-progress > "$out/fit-$arch.json" \
        2> "$out/fit-$arch.log" || { echo "== $arch: FAILED ($out/fit-$arch.log)" >&2; tail -5 "$out/fit-$arch.log" >&2; return 1; }
    echo "== $arch: $(( $(date +%s) - t0 )) s; $(grep -E '^(training|verdict|WARNING)' "$out/fit-$arch.log" | tr '\n' ' ')"
}
lane() { local a; for a in "$@"; do fit_one "$a" || return 1; done; }
# two lanes of about equal length: the GAN | the rest
lane "${archs[@]:1:2}" & a=$!
lane "${archs[0]}" "${archs[@]:3}" & b=$!
ra=0; rb=0
wait "$a" || ra=$?
wait "$b" || rb=$?
[ "$ra" -eq 0 ] && [ "$rb" -eq 0 ] || { echo "== a lane failed" >&2; exit 1; }
echo "== trained in $(( $(date +%s) - start )) s"
"$exo" validate "$out"/repository/*/1
"$exogate" eval --repository "$out/repository" --data "$out/data/test" --hop 1 --intra-threads 1 \
    --json "$out/eval.json" --markdown "$out/eval.md" > "$out/eval.log" 2>&1 \
    || { tail -20 "$out/eval.log" >&2; exit 1; }
echo "== Table I (test cases, hop 1) in $out/eval.md"
# what limits each model: its ranking, or a threshold above the OOD scores
"${PYTHON:-.venv/bin/python}" -m exogate_train.scores_by_activity --repository "$out/repository" \
    --data "$out/data/test" --hop 1 --json "$out/scores_by_activity.json" --markdown "$out/scores_by_activity.md" > /dev/null
echo "== raw scores by activity against each threshold in $out/scores_by_activity.md"
