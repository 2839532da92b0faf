//! Arbitrary bytes as one `exogate.v1.StreamRequest` (prost); a message that decodes goes through
//! an `Intake` and a `StreamGate` as the server's stream task drives them (see `gate_fuzz`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    gate_fuzz::run_decode(data);
});
