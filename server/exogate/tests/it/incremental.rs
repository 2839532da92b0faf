//! Incremental (sample-by-sample) TCN evaluation against full-window ONNX Runtime on long
//! generated streams, batched across several streams.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use exo_sim::{GenerateConfig, Split, generate_split};
use exogate_gate::bundle::{GateModel, Incremental};
use exogate_gate::infer::Backend;
use exogate_gate::score::ensemble_variance;
use exogate_gate::tcn::{TcnScratch, within_tolerance};
use exogate_ort::{SessionConfig, open_bundle};
use exogate_testkit::*;

const HOP: usize = 7;

fn streams(n: usize, seconds: usize) -> Vec<Vec<f32>> {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = GenerateConfig::new(dir.path(), 11, Split::Course);
    cfg.subjects = Some(n);
    cfg.duration_s = Some(4.0);
    generate_split(&cfg).unwrap();
    let ds = exo_data::Dataset::open(dir.path()).unwrap();
    (0..n)
        .map(|i| {
            let t = ds.load_trial(i).unwrap();
            let len = (seconds * 175).min(t.samples());
            t.data[..len * t.channels].to_vec()
        })
        .collect()
}

#[test]
fn incremental_scores_match_full_window_on_long_streams() {
    init_ort();
    let model = Arc::new(GateModel::load(repository().join(MODEL).join("1")).unwrap());
    let Incremental::Ready {
        model: tcn,
        max_deviation,
    } = &model.incremental
    else {
        panic!(
            "the default gait-phase ensemble must run incrementally: {:?}",
            model.incremental
        );
    };
    assert!(*max_deviation < 1e-4, "{max_deviation}");
    let mut backend = open_bundle(&model, SessionConfig::default()).unwrap();
    let data = streams(3, 24);
    let c = model.channels();
    let w = model.window();
    let n = data.iter().map(|d| d.len() / c).min().unwrap();
    // All three streams step together in one batch per sample, as the server batches them.
    let mut states: Vec<_> = data.iter().map(|_| tcn.new_state()).collect();
    let mut scratch = TcnScratch::default();
    let mut out = Vec::new();
    let mut inputs = vec![0.0f32; data.len() * c];
    let (mut checked, mut worst) = (0usize, 0.0f64);
    let mut windows = Vec::new();
    for t in 0..n {
        for (s, d) in data.iter().enumerate() {
            for ch in 0..c {
                inputs[s * c + ch] = (d[t * c + ch] - model.mean[ch]) * model.inv_std[ch];
            }
        }
        let mut refs: Vec<_> = states.iter_mut().collect();
        tcn.step(&mut refs, &inputs, &mut out, &mut scratch);
        if t + 1 >= w && (t + 1 - w).is_multiple_of(HOP) {
            let per = tcn.spec.branches * tcn.spec.heads;
            for (s, d) in data.iter().enumerate() {
                let inc = ensemble_variance(
                    &out[s * per..(s + 1) * per],
                    tcn.spec.branches,
                    tcn.spec.heads,
                );
                let mut win = vec![0.0f32; c * w];
                model.standardise_into(&d[(t + 1 - w) * c..(t + 1) * c], &mut win);
                windows.push((inc, win));
            }
        }
        if windows.len() >= 64 || (t + 1 == n && !windows.is_empty()) {
            let input: Vec<f32> = windows
                .iter()
                .flat_map(|(_, x)| x.iter().copied())
                .collect();
            let outs = backend.run(&input, windows.len()).unwrap();
            let full = model.scorer.scores(&outs, windows.len()).unwrap();
            for ((inc, _), f) in windows.iter().zip(full) {
                assert!(
                    within_tolerance(*inc, f),
                    "incremental {inc} vs full window {f} at sample {t}"
                );
                worst = worst.max((inc - f).abs() / f.abs().max(1e-3));
                checked += 1;
            }
            windows.clear();
        }
    }
    assert!(checked > 250, "{checked} windows compared");
    eprintln!("{checked} windows, worst relative deviation {worst:.2e}");
}

#[test]
fn corrupted_incremental_weights_fall_back_to_full_window_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let src = repository().join(MODEL).join("1");
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.path().join(e.file_name())).unwrap();
    }
    let p = dir.path().join("tcn_weights.npy");
    let mut w: ndarray::Array1<f32> = ndarray_npy::read_npy(&p).unwrap();
    w[0] += 0.5;
    ndarray_npy::write_npy(&p, &w).unwrap();
    let model = GateModel::load(dir.path()).unwrap();
    let Incremental::Refused(why) = &model.incremental else {
        panic!("expected a refusal, got {:?}", model.incremental);
    };
    assert!(
        why.contains("golden window") && why.contains("incremental score"),
        "{why}"
    );
    assert_eq!(model.incremental.mode(), "full-window");

    // Truncated weights: refused with the count.
    let w = ndarray::Array1::<f32>::zeros(10);
    ndarray_npy::write_npy(&p, &w).unwrap();
    let model = GateModel::load(dir.path()).unwrap();
    let Incremental::Refused(why) = &model.incremental else {
        panic!()
    };
    assert!(why.contains("10 weights"), "{why}");
}

/// The batcher's two waits: incremental advances queued together step in one batch (they wait for
/// company), whole windows run with what is queued and never wait for more (`window_max_wait` 0)
/// even when the advance window is long.
#[test]
fn advances_wait_for_company_and_windows_do_not() {
    use exogate_core::batcher::{BatchConfig, Batcher};
    use std::time::{Duration, Instant};
    init_ort();
    let model = Arc::new(GateModel::load(repository().join(MODEL).join("1")).unwrap());
    let backend = open_bundle(&model, SessionConfig::default()).unwrap();
    let metrics = exogate_core::metrics::Metrics::new();
    let cfg = BatchConfig {
        max_batch: 64,
        max_wait: Duration::from_secs(2),
        window_max_wait: Duration::ZERO,
        queue: 64,
    };
    let batcher = Batcher::spawn(model.clone(), Box::new(backend), cfg, metrics.clone()).unwrap();
    // The batch-size histogram is recorded just after the replies are sent: poll it (bounded).
    let sizes = |want: (u64, f64)| {
        let h = metrics.batch_size.with_label_values(&[MODEL, "1"]);
        let until = Instant::now() + Duration::from_secs(10);
        loop {
            let got = (h.get_sample_count(), h.get_sample_sum());
            if got == want || Instant::now() > until {
                return got;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let far = Instant::now() + Duration::from_secs(60);

    // Three streams' advances submitted back to back: one batch of three, after the window.
    let c = model.channels();
    let replies: Vec<_> = (0..3)
        .map(|_| {
            let state = batcher.new_state().unwrap();
            batcher.submit_advance(state, true, vec![0.1; 4 * c], far)
        })
        .collect();
    for r in replies {
        assert!(rt.block_on(r).unwrap().unwrap().is_finite());
    }
    assert_eq!(sizes((1, 3.0)), (1, 3.0), "three advances in one batch");

    // A whole window alone: answered without waiting out the (2 s) advance window. The bound is
    // the configured wait, not a speed: a window that waited for company would take >= 2 s.
    let t = Instant::now();
    let r = batcher.submit(vec![0.1; model.window_len()], far);
    assert!(rt.block_on(r).unwrap().unwrap().is_finite());
    assert!(
        t.elapsed() < Duration::from_secs(2),
        "a window waited {:?} for company",
        t.elapsed()
    );
    assert_eq!(
        sizes((2, 4.0)),
        (2, 4.0),
        "the window in a batch of its own"
    );
}
