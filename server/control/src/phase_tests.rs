use super::*;
use crate::testutil::{CHANNELS, noise, spec, tiny_model, write_bundle};

#[test]
fn wrap_is_the_circular_difference() {
    assert!((wrap(0.01 - 0.99) - 0.02).abs() < 1e-12);
    assert!((wrap(0.99 - 0.01) + 0.02).abs() < 1e-12);
    assert!((wrap(0.25) - 0.25).abs() < 1e-12);
}

#[test]
fn phase_is_the_angle_of_the_branch_means_and_spread_their_circular_deviation() {
    let tau = std::f64::consts::TAU;
    // Three branches agreeing on 0.3 (left) and 0.8 (right).
    let mut out = Vec::new();
    for _ in 0..3 {
        let (l, r) = (0.3 * tau, 0.8 * tau);
        out.extend_from_slice(&[
            l.sin() as f32,
            r.sin() as f32,
            l.cos() as f32,
            r.cos() as f32,
        ]);
    }
    let legs = legs_of(&out, 3);
    assert!((legs[0].phase - 0.3).abs() < 1e-6);
    assert!(
        (legs[1].phase - 0.8).abs() < 1e-6,
        "cos tells 0.8 from 0.7 = 0.5 - 0.8 mod 1"
    );
    assert!(legs[0].spread < 1e-3);
    // Branches at 0.2, 0.3, 0.4: the spread is about the angles' deviation.
    let mut out = Vec::new();
    for a in [0.2f64, 0.3, 0.4] {
        let a = a * tau;
        out.extend_from_slice(&[a.sin() as f32, 0.0, a.cos() as f32, 1.0]);
    }
    let legs = legs_of(&out, 3);
    assert!((legs[0].phase - 0.3).abs() < 1e-6);
    assert!(
        (legs[0].spread - 0.0816).abs() < 0.005,
        "{}",
        legs[0].spread
    );
}

#[test]
fn a_bundle_whose_golden_outputs_do_not_hold_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = spec();
    write_bundle(dir.path(), &s);
    let good = PhaseModel::load(dir.path()).expect("loads");
    assert!(good.golden_deviation < 1e-5);
    // Change one weight: the golden check fails.
    let w: ndarray::Array1<f32> =
        ndarray_npy::read_npy(dir.path().join("tcn_weights.npy")).expect("npy");
    let mut w = w.to_vec();
    let last = w.len() - 1;
    w[last] += 0.5;
    ndarray_npy::write_npy(
        dir.path().join("tcn_weights.npy"),
        &ndarray::Array1::from(w),
    )
    .expect("npy");
    let err = PhaseModel::load(dir.path()).expect_err("refused");
    assert!(matches!(err, PhaseModelError::Golden { .. }), "{err}");
    // Heads in another order are refused before the weights are read.
    write_bundle(dir.path(), &s);
    let mut m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("manifest.json")).expect("read"),
    )
    .expect("json");
    m["outputs"] = serde_json::json!(["sin_left", "cos_left", "sin_right", "cos_right"]);
    std::fs::write(dir.path().join("manifest.json"), m.to_string()).expect("write");
    let err = PhaseModel::load(dir.path()).expect_err("refused");
    assert!(err.to_string().contains("outputs"), "{err}");
}

#[test]
fn estimates_start_after_a_receptive_field_and_again_after_a_gap_or_a_bad_sample() {
    let model = tiny_model();
    let rf = model.manifest.receptive_field as u64;
    let mut t = PhaseTracker::new(model, 10_000);
    let x = noise(CHANNELS * 200, 3);
    t.push_frames(100, &x[..CHANNELS * 50]);
    let e = t.take_at(100 + rf - 2).expect("seen");
    assert!(e.legs.is_none(), "not a receptive field yet");
    let e = t.take_at(100 + rf - 1).expect("seen");
    assert!(e.legs.is_some(), "a receptive field: valid");
    assert!(
        t.take_at(100 + rf - 1).is_some(),
        "taking keeps the estimate at that sample"
    );
    assert!(t.take_at(99).is_none(), "older ones are gone");
    // A gap of 10 samples: the model starts over.
    t.push_frames(160, &x[..CHANNELS * 20]);
    assert!(t.take_at(160).expect("seen").legs.is_none());
    assert!(t.take_at(160 + rf - 1).expect("seen").legs.is_some());
    // A NaN: the next receptive field is not used.
    let mut bad = x[..CHANNELS * 30].to_vec();
    bad[0] = f32::NAN;
    t.push_frames(180, &bad);
    assert!(t.take_at(180).expect("seen").legs.is_none());
    assert!(t.take_at(180 + rf - 1).expect("seen").legs.is_none());
    assert!(t.take_at(180 + rf).expect("seen").legs.is_some());
    // Samples already seen are skipped; a window adds only its new samples.
    let before = t.pending();
    t.push_frames(190, &x[..CHANNELS * 5]);
    assert_eq!(t.pending(), before);
    t.push_window(214, &x[..CHANNELS * 10]);
    assert_eq!(t.pending(), before + 5, "samples 210..=214 are new");
}

#[test]
fn the_tracker_keeps_a_bounded_number_of_estimates() {
    let model = tiny_model();
    let mut t = PhaseTracker::new(model, 8);
    t.push_frames(0, &noise(CHANNELS * 100, 5));
    assert_eq!(t.pending(), 8);
    assert!(t.take_at(50).is_none(), "dropped before its decision");
    assert!(t.take_at(95).is_some());
}
