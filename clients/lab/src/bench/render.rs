//! The report: the issue's ratios computed from the sweeps, and the report as Markdown and SVG.

use super::*;

/// The run's ratios: exogate against the peer and against the ceiling, per-connection against
/// shared, with shadows against without.
pub(super) fn ratios(
    sweeps: &[Sweep],
    ceiling: &[Ceiling],
    overhead: &[Overhead],
) -> BTreeMap<String, f64> {
    let mut ratios = BTreeMap::new();
    let best = |server: &str, mode: &str, rate: f64, hop: usize, by_server: bool| {
        sweeps
            .iter()
            .find(|w| w.server == server && w.mode == mode && w.rate_hz == rate && w.hop == hop)
            .map(|w| {
                if by_server {
                    w.max_devices_server_within_period
                } else {
                    w.max_devices_within_period
                }
            })
    };
    let full_ceiling = ceiling
        .iter()
        .filter(|c| c.model == BENCH_MODEL && c.mode == "full-window")
        .map(|c| c.per_second)
        .fold(0.0f64, f64::max);
    for (by_server, what) in [(false, "end to end"), (true, "server latency")] {
        for rate in [175.0, 105.0] {
            for hop in [1usize, 5] {
                let e = best("exogate", "full-window", rate, hop, by_server);
                if let (Some(e), Some(p)) = (e, best("peer", "full-window", rate, hop, by_server)) {
                    ratios.insert(
                        format!("devices exogate full-window / peer, {rate} Hz hop {hop} ({what})"),
                        e as f64 / (p.max(1) as f64),
                    );
                }
                if let Some(e) = e {
                    let allowed = full_ceiling / (SAMPLE_RATE / hop as f64);
                    ratios.insert(
                        format!("devices full-window / ceiling-allowed ({allowed:.1}), {rate} Hz hop {hop} ({what})"),
                        e as f64 / allowed,
                    );
                }
            }
            if let (Some(e), Some(p)) = (
                best("exogate", "incremental", rate, 1, by_server),
                best("peer", "full-window", rate, 1, by_server),
            ) {
                ratios.insert(
                    format!(
                        "devices exogate incremental / peer full-window, {rate} Hz hop 1 ({what})"
                    ),
                    e as f64 / (p.max(1) as f64),
                );
            }
        }
    }
    for o in overhead {
        ratios.insert(
            format!(
                "server windows/s / raw ONNX Runtime at batch {} (full-window)",
                o.max_batch
            ),
            o.ratio,
        );
        ratios.insert(
            format!(
                "server CPU per window / raw ONNX Runtime CPU per window at batch {} (full-window, windows in flight)",
                o.max_batch
            ),
            o.cpu_us_per_window / o.ceiling_cpu_us_per_window,
        );
    }
    // What the server spends per decision against what the model itself costs, at the largest
    // level each exogate sweep ran.
    let exogate_sweep = |mode: &str, rate: f64, hop: usize| {
        sweeps
            .iter()
            .find(|w| w.server == "exogate" && w.mode == mode && w.rate_hz == rate && w.hop == hop)
    };
    let kernel_64 = ceiling
        .iter()
        .find(|c| c.model == BENCH_MODEL && c.mode == "incremental" && c.batch == 64);
    if let (Some(l), Some(k)) = (
        exogate_sweep("incremental", 175.0, 1).and_then(|w| w.levels.last()),
        kernel_64,
    ) {
        ratios.insert(
            "incremental server CPU per decision / step kernel CPU per sample at batch 64, 175 Hz hop 1 (largest level run)".into(),
            l.server_cpu_us_per_decision / k.cpu_us_per_item,
        );
        // The same level against the transport floor: what a decision's transport costs without
        // a model, and what the server spends besides it, both in step kernels.
        for floor in [FLOOR_DIRECT, FLOOR_TASK] {
            let Some(f) = sweeps
                .iter()
                .filter(|w| w.server == floor)
                .flat_map(|w| &w.levels)
                .find(|f| f.devices == l.devices)
            else {
                continue;
            };
            ratios.insert(
                format!("{floor} CPU per decision / step kernel CPU per sample at batch 64, 175 Hz hop 1 ({} devices)", l.devices),
                f.server_cpu_us_per_decision / k.cpu_us_per_item,
            );
            ratios.insert(
                format!("(incremental server - {floor}) CPU per decision / step kernel CPU per sample at batch 64, 175 Hz hop 1 ({} devices)", l.devices),
                (l.server_cpu_us_per_decision - f.server_cpu_us_per_decision) / k.cpu_us_per_item,
            );
        }
    }
    let windows: Vec<(f64, f64)> = ceiling
        .iter()
        .filter(|c| c.model == BENCH_MODEL && c.mode == "full-window")
        .map(|c| (c.batch as f64, c.cpu_us_per_item))
        .collect();
    let paced = ceiling
        .iter()
        .find(|c| c.model == BENCH_MODEL && c.mode == PACED);
    for rate in [175.0, 105.0] {
        for hop in [1usize, 5] {
            let Some(sweep) = exogate_sweep("full-window", rate, hop) else {
                continue;
            };
            if let (Some(l), Some(p)) = (sweep.levels.first(), paced) {
                ratios.insert(
                    format!(
                        "full-window server CPU per decision / raw ONNX Runtime CPU per window paced at 175 Hz, {rate} Hz hop {hop} (lightest level, {} devices)",
                        l.devices
                    ),
                    l.server_cpu_us_per_decision / p.cpu_us_per_item,
                );
            }
            // The largest level whose windows nearly all ran: past it, windows that expire in
            // the queue are answered `deadline` without running, and a decision's CPU falls
            // below the model's.
            let Some(l) = sweep
                .levels
                .iter()
                .rev()
                .find(|l| l.decisions > 0 && l.missed * 100 < l.decisions)
            else {
                continue;
            };
            if let Some(raw) = at_batch(&windows, l.mean_batch) {
                ratios.insert(
                    format!(
                        "full-window server CPU per decision / raw ONNX Runtime CPU per window at the batch formed, {rate} Hz hop {hop} (largest level with < 1 % missed, {} devices)",
                        l.devices
                    ),
                    l.server_cpu_us_per_decision / raw,
                );
            }
        }
    }
    if let (Some(per_device), Some(one)) = (
        best("exogate", "incremental", 175.0, 1, false),
        best("exogate", SHARED_CONNECTION, 175.0, 1, false),
    ) {
        ratios.insert(
            "devices incremental, a connection per device / one shared connection, 175 Hz hop 1 (end to end)".into(),
            per_device as f64 / one.max(1) as f64,
        );
    }
    if let (Some(with), Some(without)) = (
        best("exogate", "incremental+shadows", 175.0, 1, false),
        best("exogate", "incremental", 175.0, 1, false),
    ) {
        ratios.insert(
            "devices incremental with 3 shadows / without, 175 Hz hop 1 (end to end)".into(),
            with as f64 / without.max(1) as f64,
        );
    }
    ratios
}

/// The value at `batch` of a curve measured at a few batch sizes (`(batch, value)`, ascending):
/// linear between the measured sizes, the nearest end outside them; `None` for a NaN batch or an
/// empty curve.
pub(super) fn at_batch(curve: &[(f64, f64)], batch: f64) -> Option<f64> {
    if !batch.is_finite() {
        return None;
    }
    let (first, last) = (curve.first()?, curve.last()?);
    if batch <= first.0 {
        return Some(first.1);
    }
    curve
        .windows(2)
        .find(|w| batch <= w[1].0)
        .map(|w| w[0].1 + (w[1].1 - w[0].1) * (batch - w[0].0) / (w[1].0 - w[0].0))
        .or(Some(last.1))
}

pub(super) fn chrono_now() -> String {
    Command::new("date")
        .args(["-u", "+%Y-%m-%dT%H:%M:%SZ"])
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

pub(super) fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    format!("{cpu}, {cores} cores")
}

/// Markdown tables of the report.
pub fn markdown(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Machine: {}. Date: {}. {} s per load level. Server under test: `{}`.\n",
        r.machine, r.date, r.seconds_per_level, r.server_exe
    );
    let _ = writeln!(
        s,
        "### Ceiling (in-process, no server)\n\n| model | mode | batch | per second |\n|---|---|---|---|"
    );
    for c in &r.ceiling {
        let unit = if c.mode.starts_with("incremental") {
            "samples"
        } else {
            "windows"
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.0} {unit} |",
            c.model, c.mode, c.batch, c.per_second
        );
    }
    let _ = writeln!(
        s,
        "\n### Largest fleet within the control period (p99 latency <= 1 / rate)\n\nEnd to end: client send to decision received, the load generator sharing the two cores. Server: the server's own window-complete-to-decision-sent latency.\n\n| server | mode | rate | hop | devices (end to end) | devices (server latency) |\n|---|---|---|---|---|---|"
    );
    for w in &r.sweeps {
        let _ = writeln!(
            s,
            "| {} | {} | {} Hz | {} | {} | {} |",
            w.server,
            w.mode,
            w.rate_hz,
            w.hop,
            w.max_devices_within_period,
            w.max_devices_server_within_period
        );
    }
    let _ = writeln!(s, "\n### Ratios\n\n| ratio | value |\n|---|---|");
    for (k, v) in &r.ratios {
        let _ = writeln!(s, "| {k} | {v:.2} |");
    }
    if !r.overhead.is_empty() {
        let _ = writeln!(
            s,
            "\n### Server overhead (full-window, streams keeping whole windows in flight)\n\n| max batch | streams | server windows/s | mean batch formed | ceiling windows/s | ratio | server CPU % | server CPU us per window | ceiling CPU us per window |\n|---|---|---|---|---|---|---|---|---|"
        );
        for o in &r.overhead {
            let _ = writeln!(
                s,
                "| {} | {} | {:.0} | {:.1} | {:.0} | {:.2} | {:.0} | {:.0} | {:.0} |",
                o.max_batch,
                o.streams,
                o.windows_per_s,
                o.mean_batch,
                o.ceiling_per_s,
                o.ratio,
                o.cpu_percent,
                o.cpu_us_per_window,
                o.ceiling_cpu_us_per_window
            );
        }
    }
    if let Some(m) = &r.memory {
        let _ = writeln!(
            s,
            "\n### Memory\n\n{} open incremental streams: server RSS {:.0} MB (idle {:.0} MB); incremental state {} bytes per stream.",
            m.streams, m.rss_open_mb, m.rss_idle_mb, m.state_bytes_per_stream
        );
    }
    if let Some(c) = &r.client {
        let _ = writeln!(
            s,
            "\n### The Rust client\n\nOne device, 175 Hz, hop 1, {:.1} s: {} messages, {} decisions; client CPU {:.1} us per message, server CPU {:.1} us per decision.",
            c.seconds,
            c.messages,
            c.decisions,
            c.client_cpu_us_per_message,
            c.server_cpu_us_per_decision
        );
    }
    let _ = writeln!(
        s,
        "\n### Every load level\n\n| server | mode | rate | hop | devices | decisions/s | p50 ms | p90 ms | p99 ms | max ms | server p99 ms | missed | lost | server CPU % | server CPU us per decision | mean batch | load generator CPU % | RSS MB |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for w in &r.sweeps {
        for l in &w.levels {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {:.0} | {:.2} | {:.2} | {:.2} | {:.1} | {:.2} | {} | {} | {:.0} | {:.0} | {:.1} | {:.0} | {:.0} |",
                l.server,
                l.mode,
                l.rate_hz,
                l.hop,
                l.devices,
                l.decisions_per_s,
                l.p50_ms,
                l.p90_ms,
                l.p99_ms,
                l.max_ms,
                l.server_p99_ms,
                l.missed,
                l.lost,
                l.cpu_percent,
                l.server_cpu_us_per_decision,
                l.mean_batch,
                l.load_cpu_percent,
                l.rss_mb
            );
        }
    }
    s
}

/// p99 latency against devices, one line per sweep, as SVG.
pub fn svg(r: &Report) -> String {
    use std::fmt::Write;
    let (w, h, pad) = (760.0, 420.0, 60.0);
    let max_n = r
        .sweeps
        .iter()
        .flat_map(|s| s.levels.iter().map(|l| l.devices))
        .max()
        .unwrap_or(1) as f64;
    let max_ms = r
        .sweeps
        .iter()
        .flat_map(|s| s.levels.iter().map(|l| l.p99_ms))
        .filter(|v| v.is_finite())
        .fold(10.0f64, f64::max)
        .min(100.0);
    let x = |n: f64| pad + (w - 2.0 * pad) * (n.max(1.0).ln() / max_n.max(2.0).ln());
    let y = |ms: f64| h - pad - (h - 2.0 * pad) * (ms.min(max_ms) / max_ms);
    let colors = [
        "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
        "#bcbd22", "#17becf",
    ];
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(
        s,
        r#"<rect width="100%" height="100%" fill="white"/><text x="{pad}" y="20" font-size="14">p99 decision latency vs devices (log x)</text>"#
    );
    let _ = writeln!(
        s,
        r#"<line x1="{pad}" y1="{}" x2="{}" y2="{}" stroke="black"/><line x1="{pad}" y1="{pad}" x2="{pad}" y2="{}" stroke="black"/>"#,
        h - pad,
        w - pad,
        h - pad,
        h - pad
    );
    for p in [1000.0 / 175.0, 1000.0 / 105.0] {
        let _ = writeln!(
            s,
            r##"<line x1="{pad}" y1="{0}" x2="{1}" y2="{0}" stroke="#999" stroke-dasharray="4"/><text x="{2}" y="{0}">{p:.1} ms</text>"##,
            y(p),
            w - pad,
            w - pad + 2.0
        );
    }
    for t in [1.0, 10.0, 100.0, 1000.0] {
        if t <= max_n {
            let _ = writeln!(s, r#"<text x="{}" y="{}">{t}</text>"#, x(t), h - pad + 14.0);
        }
    }
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}">devices</text><text x="8" y="{pad}">ms</text>"#,
        w / 2.0,
        h - 20.0
    );
    for (i, sw) in r.sweeps.iter().enumerate() {
        let c = colors[i % colors.len()];
        let pts: Vec<String> = sw
            .levels
            .iter()
            .filter(|l| l.p99_ms.is_finite())
            .map(|l| format!("{:.1},{:.1}", x(l.devices as f64), y(l.p99_ms)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{c}" stroke-width="2" points="{}"/>"#,
            pts.join(" ")
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" fill="{c}">{} {} {} Hz hop {}</text>"#,
            w - pad - 200.0,
            pad + 14.0 * i as f64,
            sw.server,
            sw.mode,
            sw.rate_hz,
            sw.hop
        );
    }
    s.push_str("</svg>\n");
    s
}
