//! The harness shared by the fuzz targets (`fuzz_targets/`):
//!
//! - a small synthetic model built in code ([`build_model`]: any channel count, window, filter,
//!   full-window or with incremental TCN weights), no bundle files;
//! - a [`Driver`] that runs the server's own stream session (`exogate_core::session::Session`:
//!   intake, the gate, steps in flight answered in stream order, moves to a new default version)
//!   over a model version of the harness's ([`Scripted`]: the session hands it every step, the
//!   fuzzer picks each one's score), synchronously and on a clock the fuzzer sets;
//! - an [`Oracle`] that follows the same stream on its own and checks every step and every
//!   decision against the safety invariants of `server/exogate/tests/it/safety.rs` that need no
//!   real model. A violated invariant panics, which libFuzzer reports as a crash.
//!
//! # Invariants checked
//! Per decision:
//! - its `seq` is its step's; the torque scale is finite, in [0, 1], and positive exactly when it
//!   assists; the threshold is the model's;
//! - an assist has reason in-distribution, an in-distribution verdict (`ood == Some(false)`), a
//!   filtered score at or below the threshold and a p(OOD) in [0, 1];
//! - a problem step disengages with the problem's reason; a failed score (deadline, late,
//!   overload, model, unscored, non-finite) disengages with the mapped reason;
//! - the filtered score is the median of the last `filter_len` clean scores since the last
//!   reset, computed here independently, and the verdict is that median against the threshold;
//! - **no assist too soon**: every problem, failure, refusal and rebind empties the oracle's
//!   filter; an assist needs a full filter of clean scores after it, then in-distribution verdicts
//!   spanning the hold time (counted in verdicts, `hop` samples apart, so it cannot be shortened by
//!   a jump in the device's sequence numbers); in incremental mode a failed step (not a late one)
//!   also makes the scores of the next window of samples untrusted;
//! - in-distribution verdicts in a row are one hop apart and all from frames or all from whole
//!   windows;
//! - the hold and ramp exactly as specified, at any sequence number: stream time is
//!   `(seq - origin) / rate`, `origin` the first verdict since the gate last disengaged for a
//!   problem, failure or warm-up (an out-of-distribution verdict keeps it) or was rebound; the
//!   hold passes at the first in-distribution verdict `hold_s` after the run's first, the torque
//!   scale then ramps from 0 to 1 over `ramp_s`, and the gate assists exactly when it is positive.
//!
//! Per step:
//! - a window scored from frames (`Score` or `Advance`) ends where the oracle's own window
//!   schedule says (`window` samples after a restart, then every `hop`), covers `window`
//!   contiguous samples that the stream sent and the gate accepted, none invalid, none at a rail,
//!   no channel frozen; a `Score` carries exactly those samples, standardised, channel-major;
//! - incremental mode: an `Advance` carries the standardised samples since the previous advance
//!   (each sample exactly once), and after a reset the model state has seen at least the whole
//!   window before it is scored;
//! - a window that is not scored is a problem the oracle agrees with (gap, reorder, ragged,
//!   invalid value, saturation, frozen channel, window spacing, length);
//! - whole-window messages are checked like frames;
//! - a frame whose samples run past `u64::MAX` (`seq + n` overflows: the last may end at
//!   `u64::MAX - 1`) is one invalid-input problem at its `seq`, whatever came before, and the
//!   stream starts over with no expected sequence number;
//! - frames after a whole window, or a whole window after frames, start with an invalid-input
//!   problem at the message's `seq` (the two kinds' sequence numbers are unrelated), before the
//!   message's own steps;
//! - intake: a second `Open` or an empty message is invalid input, an oversized frame is invalid
//!   input and lost, a frame or window over the real-time budget is an overload refusal (none
//!   without a budget).
//!
//! Memory: the gate exposes no buffer sizes, so the harness counts the bytes its process holds
//! ([`live_bytes`], a counting global allocator) and checks, whenever nothing is in flight, that
//! the growth since the driver was built stays under a bound that depends on the model and the
//! frame limit only, never on how much input went through.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::Poll;
use std::time::{Duration, Instant};

use arbitrary::{Arbitrary, Unstructured};
use exogate_core::batcher::ScoreReply;
use exogate_core::replies::Reply;
use exogate_core::session::{
    EventKind, Output, Session, SessionConfig, SessionSpec, Version, problem_reply,
};
use exogate_gate::bundle::{GateModel, Golden, Incremental};
use exogate_gate::gate::{GateConfig, GateDecision, GateOverrides, Reason};
use exogate_gate::intake::{Admitted, Intake, IntakeLimits, Message};
use exogate_gate::manifest::{
    Architecture, Calibration, ChannelSpec, GoldenSpec, Manifest, MedianSpec, OnnxSpec, Scaler,
    ScoreSpec,
};
use exogate_gate::pipeline::{ScoreFailure, Step};
use exogate_gate::score::Scorer;
use exogate_gate::tcn::{TcnModel, TcnSpec};
use exogate_proto::v1 as pb;
use tokio::sync::oneshot;

pub use exogate_proto::v1::StreamRequest;
pub use prost::Message as ProstMessage;

// ---------------------------------------------------------------------------------------------
// Memory accounting

/// The system allocator, counting the bytes currently allocated.
#[derive(Debug)]
pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to `System` unchanged; only a counter is updated beside it.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_add(new_size, Ordering::Relaxed);
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Bytes currently allocated by this process through Rust's global allocator.
pub fn live_bytes() -> usize {
    LIVE.load(Ordering::Relaxed)
}

mod driver;
mod model;
mod oracle;
mod seeds;
mod targets;

pub use driver::*;
pub use model::*;
use oracle::*;
pub use seeds::*;
pub use targets::*;

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::{Path, PathBuf};
    use std::sync::Mutex;

    /// The memory check counts the whole process: one test at a time.
    static SERIAL: Mutex<()> = Mutex::new(());

    fn here(p: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
    }

    fn files(dir: &str) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(here(dir))
            .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
            .unwrap_or_default();
        v.retain(|p| p.is_file() && p.file_name().is_some_and(|n| n != ".gitkeep"));
        v.sort();
        v
    }

    #[test]
    fn seed_corpus_is_current() {
        let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let write = std::env::var_os("EXOGATE_FUZZ_WRITE_CORPUS").is_some();
        for (target, name, bytes) in seeds() {
            let path = here(&format!("corpus/{target}/{name}"));
            if write {
                std::fs::create_dir_all(path.parent().unwrap_or(Path::new(".")))
                    .unwrap_or_else(|e| panic!("{e}"));
                std::fs::write(&path, &bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            }
            let on_disk =
                std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(
                on_disk,
                bytes,
                "{} is stale: EXOGATE_FUZZ_WRITE_CORPUS=1 cargo test",
                path.display()
            );
        }
    }

    /// Every committed input (seeds, regressions) passes, and the seeds reach an assist (the
    /// invariants are not checked on streams that never engage).
    #[test]
    fn corpora_and_regressions_pass() {
        let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        for (target, run) in [
            ("stream_request_decode", run_decode as fn(&[u8]) -> Stats),
            ("stream_sequence", run_sequence),
        ] {
            let mut assists = 0;
            for f in files(&format!("corpus/{target}")) {
                let data = std::fs::read(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
                let s = run(&data);
                if target == "stream_sequence" {
                    assert!(s.assists > 0, "{}: no assist ({s:?})", f.display());
                }
                assists += s.assists;
            }
            assert!(assists > 0, "{target}: no seed reaches an assist");
            for f in files(&format!("regressions/{target}")) {
                let data = std::fs::read(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
                run(&data);
            }
        }
    }
}
