//! A 175 Hz control loop on a plain thread, with the client's worker on its own small runtime:
//! pushes a synthetic movement, reads `current()` every tick and prints the gate once a second.
//!
//! `cargo run -p exogate-client --example control_loop -- [http://127.0.0.1:50051] [seconds]`

use std::time::{Duration, Instant};

use exogate_client::{ClientConfig, GateClient};

fn channels() -> Vec<String> {
    let kinds = [
        "accel_x",
        "accel_y",
        "accel_z",
        "gyro_x",
        "gyro_y",
        "gyro_z",
        "ankle_angle",
        "ankle_velocity",
    ];
    ["l", "r"]
        .iter()
        .flat_map(|s| kinds.iter().map(move |k| format!("{s}_{k}")))
        .collect()
}

/// A smooth movement well inside the channels' valid ranges.
fn sample(t: u64, out: &mut [f32]) {
    let x = t as f32 / 175.0;
    for (ch, v) in out.iter_mut().enumerate() {
        let amp = [0.8, 0.8, 0.8, 120.0, 120.0, 120.0, 15.0, 90.0][ch % 8];
        *v = amp * (std::f32::consts::TAU * 1.8 * x + ch as f32).sin()
            + if ch % 8 == 1 { 1.0 } else { 0.0 };
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let endpoint = args
        .next()
        .unwrap_or_else(|| "http://127.0.0.1:50051".into());
    let seconds: f64 = args.next().map_or(Ok(10.0), |s| s.parse())?;
    // The client's network work runs here, off the control thread.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let mut cfg = ClientConfig::new(
        endpoint,
        "exo-example",
        "ensemble-gait-phase",
        channels(),
        175.0,
    );
    cfg.hop = 35;
    let client = GateClient::spawn_on(runtime.handle(), cfg)?;

    let rate = 175.0;
    let start = Instant::now();
    let mut buf = vec![0.0f32; 16];
    let mut next_report = Duration::from_secs(1);
    let mut seq = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        let due = start + Duration::from_secs_f64(seq as f64 / rate);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        sample(seq, &mut buf);
        let _ = client.push_samples(seq, &buf); // never waits
        seq += 1;
        let gate = client.current(); // lock-free
        let torque = if gate.assist { gate.torque_scale } else { 0.0 };
        if start.elapsed() >= next_report {
            next_report += Duration::from_secs(1);
            println!(
                "t={:5.1}s seq={seq} assist={} torque={torque:.2} reason={} (decision for sample {}, {:?} old)",
                start.elapsed().as_secs_f64(),
                gate.assist,
                gate.reason,
                gate.seq,
                gate.age
            );
        }
    }
    client.close();
    println!("{:?}", client.stats());
    Ok(())
}
