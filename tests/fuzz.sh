#!/usr/bin/env bash
# Coverage-guided fuzzing of a stream's untrusted input: the cargo-fuzz / libFuzzer targets in
# server/gate/fuzz (see its README.md). Runs on the stable toolchain (no sanitizer, so no nightly
# flags); installs cargo-fuzz if it is missing.
#
#   tests/fuzz.sh [SECONDS]     libFuzzer time per target (default 30, or EXOGATE_FUZZ_SECONDS)
#   EXOGATE_FUZZ_RUNS=N tests/fuzz.sh [SECONDS]   ... or until N executions, whichever comes first
#
# Steps: the harness's own tests (seed corpus current, every committed input passes), a build of
# the targets, a replay of every saved regression (each must pass), then SECONDS of fuzzing per
# target from the seed corpus (new inputs go to a scratch directory; the committed corpus is not
# touched). Exits non-zero on a crash, a failed check or a regression; prints each target's
# executions.
#
# Environment: EXOGATE_FUZZ_TARGET_DIR (default <repo>/target/fuzz), EXOGATE_FUZZ_SANITIZER
# (default none; address needs a nightly toolchain), EXOGATE_FUZZ_NICE (default 10),
# EXOGATE_FUZZ_UNIT=0 (skip the harness tests: saves their debug build, a few minutes on a cold
# cache), EXOGATE_FUZZ_CLEAN=1 (remove the harness tests' debug build once they pass, and the whole
# fuzz target directory at the end: ~2 GB of disk back, at the price of a cold build next time;
# tests/run.sh sets it).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
fuzz_dir="$repo/server/gate/fuzz"
seconds="${1:-${EXOGATE_FUZZ_SECONDS:-30}}"
runs="${EXOGATE_FUZZ_RUNS:--1}"
sanitizer="${EXOGATE_FUZZ_SANITIZER:-none}"
export CARGO_TARGET_DIR="${EXOGATE_FUZZ_TARGET_DIR:-$repo/target/fuzz}"
targets=(stream_request_decode stream_sequence)
run() { nice -n "${EXOGATE_FUZZ_NICE:-10}" "$@"; }
say() { printf '\n--> fuzz: %s (%s)\n' "$*" "$(date +%T)"; }

if ! [[ "$seconds" =~ ^[0-9]+$ ]] || ((seconds < 1)); then
    echo "fuzz.sh: SECONDS must be a positive integer, not '$seconds'" >&2
    exit 2
fi

if ! cargo fuzz --version >/dev/null 2>&1; then
    say "installing cargo-fuzz (crates.io)"
    run cargo install cargo-fuzz --locked
fi
cargo fuzz --version

cd "$fuzz_dir"
say "the lock file is current"
cargo fetch --locked >/dev/null

clean="${EXOGATE_FUZZ_CLEAN:-0}"
if [[ "$clean" == 1 && "$CARGO_TARGET_DIR" != "$repo/target/fuzz" ]]; then
    # Only the fuzz build's own directory is ever removed, never one given from outside.
    echo "fuzz.sh: EXOGATE_FUZZ_CLEAN ignored: the target directory $CARGO_TARGET_DIR is not $repo/target/fuzz" >&2
    clean=0
fi
if [[ "$clean" == 1 ]]; then
    trap 'rm -rf "$CARGO_TARGET_DIR"' EXIT
fi

if [[ "${EXOGATE_FUZZ_UNIT:-1}" != 0 ]]; then
    say "harness tests (cargo test --lib)"
    run cargo test --locked --lib -q
    [[ "$clean" != 1 ]] || rm -rf "$CARGO_TARGET_DIR/debug"
fi

say "build (sanitizer: $sanitizer)"
run cargo fuzz build --sanitizer "$sanitizer"
host="$(rustc -vV | sed -n 's/^host: //p')"
bin_dir="$CARGO_TARGET_DIR/$host/release"

say "regressions"
failed=0
for t in "${targets[@]}"; do
    for f in regressions/"$t"/*; do
        [[ -f "$f" && "$(basename "$f")" != .gitkeep ]] || continue
        if ! "$bin_dir/$t" -runs=1 "$f" >/tmp/fuzz-regression.$$.log 2>&1; then
            echo "FAIL $t $f"
            tail -40 /tmp/fuzz-regression.$$.log
            failed=1
            continue
        fi
        echo "ok   $t $(basename "$f")"
    done
done
rm -f /tmp/fuzz-regression.$$.log
((failed == 0)) || exit 1

status=0
for t in "${targets[@]}"; do
    say "$t for ${seconds} s"
    work="$(mktemp -d)"
    mkdir "$work/corpus"
    log="$work/fuzz.log"
    start=$SECONDS
    set +e
    run cargo fuzz run --sanitizer "$sanitizer" "$t" "$work/corpus" "corpus/$t" -- \
        -max_total_time="$seconds" -runs="$runs" -print_final_stats=1 -timeout=20 >"$log" 2>&1
    rc=$?
    set -e
    wall=$((SECONDS - start))
    execs="$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)"
    final="$(grep -E '^#[0-9]+[[:space:]]+(DONE|pulse|NEW|REDUCE|INITED)' "$log" | tail -1 || true)"
    if ((rc != 0)); then
        crash="$(sed -n 's/.*Test unit written to //p' "$log" | tail -1)"
        if [[ -n "$crash" ]]; then
            grep -E 'panicked at|^SUMMARY' -A2 "$log" || true
            echo "FAIL $t: libFuzzer found a crash (exit $rc), input $crash; log: $log"
            echo "  reproduce: (cd server/gate/fuzz && cargo fuzz run --sanitizer $sanitizer $t $crash)"
            echo "  minimise:  (cd server/gate/fuzz && cargo fuzz tmin --sanitizer $sanitizer $t $crash)"
            echo "  read it:   EXOGATE_FUZZ_TRACE=1 $bin_dir/$t $crash"
        else
            tail -40 "$log"
            echo "FAIL $t: libFuzzer exited with $rc; log: $log"
        fi
        status=1
        continue
    fi
    rate="$(awk -v n="${execs:-0}" -v s="$wall" 'BEGIN { if (s > 0) printf "%.0f", n / s; else print "?" }')"
    echo "$t: ${execs:-?} executions in ${wall} s wall (${rate} exec/s); final: ${final}"
    rm -rf "$work"
done
exit "$status"
