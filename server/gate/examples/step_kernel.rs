//! The incremental step kernel alone: µs per stream-sample at batch 1, 16, 64 and 256, hot (the
//! same states stepped back to back) and cold (48 MiB of other memory touched between two steps,
//! as the server's other work does between two batches), best of 7 runs (this box is shared:
//! the best run is the steadiest figure). `exogate-lab bench` measures the hot case per kernel
//! beside the server; this is the quick loop for work on the kernel itself.
//!
//! `cargo run --release -p exogate-gate --example step_kernel [BUNDLE_DIR] [SECONDS] [BATCH,...]`

use std::path::PathBuf;
use std::time::Instant;

use exogate_gate::bundle::GateModel;
use exogate_gate::tcn::{TcnModel, TcnScratch};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .unwrap_or_else(|| "models/repository/ensemble-gait-phase/1".into()),
    );
    let seconds: f64 = args.next().map_or(Ok(2.0), |s| s.parse())?;
    let batches: Vec<usize> = match args.next() {
        Some(list) => list.split(',').map(str::parse).collect::<Result<_, _>>()?,
        None => vec![1, 16, 64, 256],
    };
    let bundle = GateModel::load(&dir)?;
    let spec = bundle
        .manifest
        .incremental
        .clone()
        .ok_or_else(|| anyhow::anyhow!("{}: no incremental spec", dir.display()))?;
    let tcn = TcnModel::load(&dir, &spec)?;
    let c = spec.channels;
    let mut other = vec![0u8; 48 << 20];
    println!("kernel {}, {}", tcn.kernel().name(), dir.display());
    for cold in [false, true] {
        for &batch in &batches {
            let mut states: Vec<_> = (0..batch).map(|_| tcn.new_state()).collect();
            let mut scratch = TcnScratch::default();
            let mut out = Vec::new();
            let input = vec![0.1f32; batch * c];
            let mut best = f64::MAX;
            for _ in 0..7 {
                let (mut samples, mut busy) = (0usize, 0f64);
                let started = Instant::now();
                while started.elapsed().as_secs_f64() < seconds / 7.0 || samples < 3 * batch {
                    if cold {
                        for i in (0..other.len()).step_by(64) {
                            other[i] = other[i].wrapping_add(1);
                        }
                    }
                    let t = Instant::now();
                    let mut refs: Vec<_> = states.iter_mut().collect();
                    tcn.step(&mut refs, &input, &mut out, &mut scratch);
                    busy += t.elapsed().as_secs_f64();
                    samples += batch;
                }
                best = best.min(busy / samples as f64 * 1e6);
            }
            let how = if cold { "cold" } else { "hot" };
            println!("{how:4} batch {batch:>3}: {best:>7.2} us/sample");
        }
    }
    std::hint::black_box(&other);
    Ok(())
}
