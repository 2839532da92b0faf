//! What the controller costs a stream per sample and per decision: the committed phase model
//! stepped sample by sample (one stream, as the session runs it), then a command per decision.
//! `cargo run --release -p exogate-control --example phase_cost [-- <samples>]`; prints ns per
//! sample, best of 7 rounds.

use std::sync::Arc;
use std::time::Instant;

use exogate_control::profile::TorqueProfile;
use exogate_control::{Controller, ControllerConfig, PhaseModel};
use exogate_gate::gate::{GateDecision, Reason};

fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let model = Arc::new(
        PhaseModel::load(&root.join("models/controller/phase/1")).expect("the phase model"),
    );
    let text = std::fs::read_to_string(root.join("models/profiles/reference/1.json"))
        .expect("the reference profile");
    let profile = Arc::new(TorqueProfile::parse(&text, "reference").expect("valid"));
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(50_000);
    let inputs: ndarray::Array3<f32> =
        ndarray_npy::read_npy(root.join("models/controller/phase/1/golden_inputs.npy"))
            .expect("golden inputs");
    // The golden windows end to end, looped: real sensor values.
    let flat: Vec<f32> = inputs.iter().copied().collect();
    let c = model.channels();
    let rows = flat.len() / c;
    let mut best_push = f64::INFINITY;
    let mut best_cmd = f64::INFINITY;
    for _ in 0..7 {
        let mut ctl = Controller::new(
            model.clone(),
            profile.clone(),
            ControllerConfig::default(),
            1,
        );
        let t0 = Instant::now();
        let mut cmd_ns = 0u128;
        for s in 0..n {
            let r = s % rows;
            ctl.push_frames(s as u64, &flat[r * c..(r + 1) * c]);
            let t1 = Instant::now();
            let d = GateDecision {
                seq: s as u64,
                score: Some(0.0),
                filtered_score: Some(0.0),
                threshold: 1.0,
                p_ood: Some(0.0),
                ood: Some(false),
                assist: true,
                torque_scale: 1.0,
                reason: Reason::InDistribution,
                detail: String::new(),
            };
            std::hint::black_box(ctl.command(&d));
            cmd_ns += t1.elapsed().as_nanos();
        }
        let total = t0.elapsed().as_nanos() as f64 / n as f64;
        let cmd = cmd_ns as f64 / n as f64;
        best_push = best_push.min(total - cmd);
        best_cmd = best_cmd.min(cmd);
    }
    println!(
        "phase model {} ({} lanes kernel {}): {:.0} ns per sample pushed, {:.0} ns per command (hop 1: {:.2} us per decision)",
        model.key(),
        exogate_gate::tcn::LANES,
        model.kernel_name(),
        best_push,
        best_cmd,
        (best_push + best_cmd) / 1000.0
    );
}
