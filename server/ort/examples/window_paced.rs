//! One whole-window ONNX Runtime run, back to back and paced as a light fleet paces it.
//!
//! `cargo run --release -p exogate-ort --example window_paced [BUNDLE_DIR] [RUNS]`

use std::path::PathBuf;
use std::time::{Duration, Instant};

use exogate_gate::bundle::GateModel;
use exogate_gate::infer::Backend;
use exogate_ort::{SessionConfig, open_bundle};

/// This thread's time on a CPU, seconds (the kernel's schedstat, in ns).
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .unwrap_or_else(|| "models/repository/ensemble-gait-phase/1".into()),
    );
    let runs: usize = args.next().map_or(Ok(400), |s| s.parse())?;
    exogate_ort::init_default(None).map_err(anyhow::Error::msg)?;
    let model = GateModel::load(&dir)?;
    let mut backend = open_bundle(&model, SessionConfig::default()).map_err(anyhow::Error::msg)?;
    let input = vec![0.1f32; model.window_len()];
    for _ in 0..20 {
        backend.run(&input, 1)?;
    }
    let mut other = vec![0u8; 48 << 20];
    let gap = Duration::from_micros(5714);
    for how in [
        "back to back",
        "sleep 5.7 ms",
        "spin 5.7 ms",
        "touch 48 MiB, then sleep",
    ] {
        let (mut wall, mut cpu) = (Vec::new(), 0.0);
        for _ in 0..runs {
            match how {
                "sleep 5.7 ms" => std::thread::sleep(gap),
                "spin 5.7 ms" => {
                    let t = Instant::now();
                    while t.elapsed() < gap {
                        std::hint::spin_loop();
                    }
                }
                "touch 48 MiB, then sleep" => {
                    for i in (0..other.len()).step_by(64) {
                        other[i] = other[i].wrapping_add(1);
                    }
                    std::thread::sleep(gap);
                }
                _ => {}
            }
            let (t, c) = (Instant::now(), thread_cpu());
            backend.run(&input, 1)?;
            cpu += thread_cpu() - c;
            wall.push(t.elapsed().as_secs_f64() * 1e6);
        }
        wall.sort_by(f64::total_cmp);
        println!(
            "{how:26} wall p50 {:6.0} us  p90 {:6.0} us  mean CPU {:6.0} us",
            wall[runs / 2],
            wall[runs * 9 / 10],
            cpu / runs as f64 * 1e6
        );
    }
    Ok(())
}
