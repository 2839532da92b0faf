//! The live terminal view: progress and, per device, the current activity (ground truth), the
//! filtered score, the gate's current decision and torque scale, redrawn four times a second with
//! ANSI cursor moves (only drawn when stdout is a terminal).

use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use exogate_gate::sync::lock;

use super::DeviceShared;

/// Most device rows drawn; the rest is summarised in one line.
const MAX_ROWS: usize = 24;

fn bar(x: f64, width: usize) -> String {
    let n = ((x.clamp(0.0, 1.0) * width as f64).round() as usize).min(width);
    format!("{}{}", "#".repeat(n), ".".repeat(width - n))
}

/// One frame of the view.
pub(crate) fn frame(
    devices: &[Arc<DeviceShared>],
    header: &[String],
    elapsed: Duration,
    duration: Duration,
) -> String {
    let mut out = String::new();
    for h in header {
        out.push_str(h);
        out.push_str("\x1b[K\n");
    }
    let total: u64 = devices.iter().map(|d| lock(&d.live).decisions).sum();
    let secs = elapsed.as_secs_f64();
    let dur = duration.as_secs_f64();
    // A run of a day or more is "until Ctrl-C" (the demo without --duration).
    let progress = if dur.is_finite() && dur < 86_400.0 {
        format!(
            "{:6.1} / {:.0} s [{}]",
            secs,
            dur,
            bar(secs / dur.max(1e-9), 30)
        )
    } else {
        format!("{secs:6.1} s (Ctrl-C to stop)")
    };
    out.push_str(&format!(
        "{progress}  {total} decisions ({:.0}/s)\x1b[K\n\x1b[K\n",
        total as f64 / secs.max(1e-9)
    ));
    out.push_str(&format!(
        "{:<8} {:<5} {:<20} {:<20} {:>5} {:>10} {:>10} {:<32} {:<12}\x1b[K\n",
        "device",
        "subj",
        "model",
        "activity",
        "truth",
        "score",
        "threshold",
        "decision",
        "scale, torque L/R (N·m)"
    ));
    for d in devices.iter().take(MAX_ROWS) {
        let l = lock(&d.live).clone();
        let state = lock(&d.client).as_ref().map(|c| c.current());
        let (decision, torque, nm) = match (&l.error, state) {
            (Some(e), _) => (format!("error: {e}"), 0.0, [0.0; 2]),
            (None, _) if l.done => ("done".to_string(), 0.0, [0.0; 2]),
            (None, Some(s)) => (
                format!(
                    "{} ({})",
                    if s.assist { "ASSIST" } else { "disengage" },
                    s.reason
                ),
                s.torque_scale,
                s.torque_nm,
            ),
            (None, None) => ("connecting".to_string(), 0.0, [0.0; 2]),
        };
        let score = l.filtered.map_or("-".to_string(), |f| format!("{f:.4}"));
        let thr = if l.threshold.is_finite() && l.threshold != 0.0 {
            format!("{:.4}", l.threshold)
        } else {
            "-".into()
        };
        let activity: String = l.activity.chars().take(20).collect();
        let model: String = l.model.chars().take(20).collect();
        let decision: String = decision.chars().take(40).collect();
        out.push_str(&format!(
            "{:<8} {:<5} {:<20} {:<20} {:>5} {:>10} {:>10} {:<32} {} {:.2} {:5.1} {:5.1}\x1b[K\n",
            l.id,
            l.subject,
            model,
            activity,
            if l.truth_ood { "OOD" } else { "ID" },
            score,
            thr,
            decision,
            bar(torque, 10),
            torque,
            nm[0],
            nm[1]
        ));
    }
    if devices.len() > MAX_ROWS {
        out.push_str(&format!(
            "... and {} more devices\x1b[K\n",
            devices.len() - MAX_ROWS
        ));
    }
    out.push_str("\x1b[J");
    out
}

/// Redraws until `finished` is set (then draws a last frame).
pub(crate) async fn run(
    devices: Arc<Vec<Arc<DeviceShared>>>,
    header: Vec<String>,
    t0: Instant,
    duration: Duration,
    finished: Arc<AtomicBool>,
) {
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    print!("\x1b[2J");
    loop {
        tick.tick().await;
        let done = finished.load(Ordering::Acquire);
        let f = frame(&devices, &header, t0.elapsed().min(duration), duration);
        let mut so = std::io::stdout().lock();
        let _ = write!(so, "\x1b[H{f}");
        let _ = so.flush();
        if done {
            break;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::Live;

    #[test]
    fn a_frame_shows_every_device_and_the_header() {
        let d = DeviceShared::default();
        *lock(&d.live) = Live {
            id: "exo-001".into(),
            model: "ae-lof".into(),
            subject: "c01".into(),
            activity: "stair_ascent".into(),
            truth_ood: true,
            decisions: 12,
            filtered: Some(1.25),
            threshold: 1.19,
            ..Live::default()
        };
        let devices = vec![Arc::new(d)];
        let f = frame(
            &devices,
            &["dashboard: http://127.0.0.1:8080/".into()],
            Duration::from_secs(5),
            Duration::from_secs(20),
        );
        for s in [
            "dashboard: http://127.0.0.1:8080/",
            "5.0 / 20 s",
            "12 decisions",
            "exo-001",
            "stair_ascent",
            "OOD",
            "1.2500",
            "connecting",
        ] {
            assert!(f.contains(s), "{s} missing from\n{f}");
        }
        let f = frame(
            &devices,
            &[],
            Duration::from_secs(5),
            Duration::from_secs(86_400),
        );
        assert!(f.contains("Ctrl-C"), "{f}");
    }
}
