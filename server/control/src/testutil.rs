//! A phase bundle for unit tests: random weights, golden outputs from the kernel itself (the
//! committed bundle's golden outputs come from PyTorch; `tests/bundled.rs` loads that one).

use std::path::Path;
use std::sync::Arc;

use exogate_gate::manifest::TcnSpec;
use exogate_gate::tcn::{TcnModel, TcnScratch};

use crate::phase::PhaseModel;
use crate::profile::TorqueProfile;

pub const CHANNELS: usize = 4;
pub const RATE: f64 = 100.0;

pub fn spec() -> TcnSpec {
    TcnSpec {
        kind: "tcn".into(),
        weights: "tcn_weights.npy".into(),
        branches: 3,
        heads: 4,
        channels: CHANNELS,
        filters: 4,
        kernel: 3,
        dilations: vec![1, 2],
        order: "conv_relu_bn".into(),
        tanh: true,
    }
}

/// Deterministic pseudo-random numbers in [-0.5, 0.5).
pub fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((x >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

pub fn manifest_json(spec: &TcnSpec, golden_atol: f64) -> serde_json::Value {
    let channels: Vec<_> = (0..spec.channels)
        .map(|i| serde_json::json!({"name": format!("c{i}"), "unit": "u", "min": -10.0, "max": 10.0}))
        .collect();
    serde_json::json!({
        "format": "exogate-phase-model", "format_version": 1, "name": "gait-phase", "version": 1,
        "sample_rate_hz": RATE,
        "channels": channels,
        "scaler": {"mean": vec![0.5; spec.channels], "std": vec![2.0; spec.channels]},
        "incremental": spec,
        "outputs": ["sin_left", "sin_right", "cos_left", "cos_right"],
        "receptive_field": spec.receptive_field(),
        "golden": {"inputs": "golden_inputs.npy", "outputs": "golden_outputs.npy", "atol": golden_atol},
    })
}

/// Writes a bundle of random weights into `dir`; the golden outputs are the kernel's own.
pub fn write_bundle(dir: &Path, spec: &TcnSpec) {
    let w = noise(spec.expected_len(), 7);
    let tcn = TcnModel::from_flat(spec.clone(), &w).expect("weights");
    ndarray_npy::write_npy(dir.join("tcn_weights.npy"), &ndarray::Array1::from(w)).expect("npy");
    let (n, t, c) = (3, spec.receptive_field() + 5, spec.channels);
    let raw = noise(n * t * c, 11);
    let mut out = Vec::new();
    let mut golden = Vec::new();
    let mut scratch = TcnScratch::default();
    for i in 0..n {
        let mut st = tcn.new_state();
        for s in 0..t {
            let row: Vec<f32> = raw[(i * t + s) * c..(i * t + s + 1) * c]
                .iter()
                .map(|x| (x - 0.5) / 2.0)
                .collect();
            tcn.step(&mut [&mut st], &row, &mut out, &mut scratch);
        }
        golden.extend_from_slice(&out);
    }
    let inputs = ndarray::Array3::from_shape_vec((n, t, c), raw).expect("shape");
    let outputs =
        ndarray::Array3::from_shape_vec((n, spec.branches, spec.heads), golden).expect("shape");
    ndarray_npy::write_npy(dir.join("golden_inputs.npy"), &inputs).expect("npy");
    ndarray_npy::write_npy(dir.join("golden_outputs.npy"), &outputs).expect("npy");
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_string_pretty(&manifest_json(spec, 1e-5)).expect("json"),
    )
    .expect("manifest");
}

/// A loaded tiny phase model.
pub fn tiny_model() -> Arc<PhaseModel> {
    let dir = tempfile::tempdir().expect("tempdir");
    write_bundle(dir.path(), &spec());
    Arc::new(PhaseModel::load(dir.path()).expect("tiny phase model loads"))
}

pub fn profile_json() -> serde_json::Value {
    serde_json::json!({
        "format": "exogate-torque-profile", "format_version": 1,
        "name": "p1", "version": 1, "devices": ["exo-1", "lab-*"],
        "body_mass_kg": 70.0, "peak_torque_nm_per_kg": 0.4,
        "rise_rate_nm_per_s": 200.0, "device_cap_nm": 25.0,
    })
}

pub fn profile() -> TorqueProfile {
    TorqueProfile::parse(&profile_json().to_string(), "p1/1.json").expect("valid profile")
}
