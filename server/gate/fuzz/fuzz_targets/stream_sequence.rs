//! A stream built by the fuzzer: frames, whole windows, second opens and empty messages with
//! extreme sequence numbers and values, clock jumps, scores and failures per step, rebinds
//! (see `gate_fuzz::run_sequence`); every step and decision is checked against the gate's safety
//! invariants.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    gate_fuzz::run_sequence(data);
});
