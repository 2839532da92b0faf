//! The committed phase model: it loads, its golden outputs (PyTorch's) hold through the native
//! kernel, and on its own golden gait windows the tracker's phase is the branches' angle.

use std::path::PathBuf;
use std::sync::Arc;

use exogate_control::phase::{PhaseModel, PhaseTracker};

fn bundle() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/controller/phase/1")
}

#[test]
fn the_committed_phase_model_loads_and_its_golden_outputs_hold() {
    let m = PhaseModel::load(&bundle()).expect("the committed phase model loads");
    assert!(m.golden_deviation < 1e-4, "{}", m.golden_deviation);
    assert_eq!(m.manifest.incremental.heads, 4);
    assert!(m.manifest.receptive_field <= 175);
    let rmse = m.manifest.evaluation["phase_rmse_pct"]["mean"]
        .as_f64()
        .expect("the manifest reports its val phase RMSE");
    assert!(rmse < 5.0, "val phase RMSE {rmse} % of a stride");
}

#[test]
fn the_tracker_streams_the_golden_windows_to_an_estimate_at_their_last_sample() {
    let m = Arc::new(PhaseModel::load(&bundle()).expect("loads"));
    let inputs: ndarray::Array3<f32> =
        ndarray_npy::read_npy(bundle().join("golden_inputs.npy")).expect("golden inputs");
    let outputs: ndarray::Array3<f32> =
        ndarray_npy::read_npy(bundle().join("golden_outputs.npy")).expect("golden outputs");
    let (n, t, _) = inputs.dim();
    let tau = std::f64::consts::TAU;
    for i in 0..n {
        let mut tr = PhaseTracker::new(m.clone(), 1024);
        let flat: Vec<f32> = inputs
            .slice(ndarray::s![i, .., ..])
            .iter()
            .copied()
            .collect();
        tr.push_frames(1000, &flat);
        let e = tr
            .take_at(1000 + t as u64 - 1)
            .expect("an estimate at the last sample");
        let Some(legs) = e.legs else {
            // A window with a sample outside its channel's range (an OOD fault window).
            continue;
        };
        for (k, leg) in legs.iter().enumerate() {
            let b = outputs.slice(ndarray::s![i, .., ..]);
            let (s, c) = (0..b.dim().0).fold((0.0f64, 0.0f64), |(s, c), br| {
                (s + f64::from(b[[br, k]]), c + f64::from(b[[br, 2 + k]]))
            });
            let want = (s.atan2(c) / tau).rem_euclid(1.0);
            let d = exogate_control::phase::wrap(leg.phase - want).abs();
            assert!(d < 1e-4, "window {i} leg {k}: {} vs {want}", leg.phase);
            assert!((0.0..1.0).contains(&leg.phase));
        }
    }
}
