//! The report as text: markdown tables in the layout of the paper's Tables II and III, the A/B
//! comparison, the sensor faults and the latency figures. (The JSON is the report's `Serialize`
//! form, see `fleet::write_json`.)

use std::fmt::Write;

use exogate_gate::evaluation::MeanStd;

use super::{AbReport, BoxesReport, FleetReport, LatencyReport, ModelReport, QuantilesMs};

fn pct(m: &MeanStd) -> String {
    if m.mean.is_nan() {
        return "-".into();
    }
    format!("{:.1} ± {:.1}", 100.0 * m.mean, 100.0 * m.std)
}

fn frac(m: &MeanStd) -> String {
    if m.mean.is_nan() {
        return "-".into();
    }
    format!("{:.3} ± {:.3}", m.mean, m.std)
}

fn f2(x: f64) -> String {
    if x.is_nan() {
        "-".into()
    } else {
        format!("{x:.2}")
    }
}

/// The report as text (markdown tables).
pub fn render(r: &FleetReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\n# Fleet report: {} devices, {}, {}, {:.1} s ({} Hz, hop {}, seed {}{})",
        r.devices,
        r.source,
        r.pacing,
        r.elapsed_s,
        r.rate_hz,
        r.hop,
        r.seed,
        if r.faults_injected { ", faults" } else { "" }
    );
    let _ = writeln!(
        s,
        "{} samples sent ({:.0}/s), {} decisions ({:.1}/s)",
        r.samples_pushed, r.samples_per_s, r.decisions, r.decisions_per_s
    );
    if !r.ab.is_empty() {
        render_ab(&mut s, &r.ab);
    }
    for m in &r.models {
        render_model(&mut s, m);
    }
    if r.faults_injected {
        render_faults(&mut s, r);
    }
    if r.models.len() > 1 {
        let _ = writeln!(s, "\n## All models");
        latency_line(&mut s, &r.latency);
    }
    if let Some(b) = &r.boxes {
        render_boxes(&mut s, b, r);
    }
    for e in &r.errors {
        let _ = writeln!(s, "error: {e}");
    }
    s
}

fn latency_line(s: &mut String, l: &LatencyReport) {
    let _ = writeln!(
        s,
        "latency (client send to decision received, {} decisions): p50 {} ms, p90 {} ms, p99 {} ms, max {} ms; server p50 {} ms, p99 {} ms",
        l.decisions,
        f2(l.p50_ms),
        f2(l.p90_ms),
        f2(l.p99_ms),
        f2(l.max_ms),
        f2(l.server_p50_ms),
        f2(l.server_p99_ms)
    );
    let _ = writeln!(
        s,
        "deadline {} ms: {} server deadline decisions, {} client watchdog disengagements, {} decisions later than the deadline",
        f2(l.deadline_ms),
        l.server_deadline,
        l.watchdog,
        l.late
    );
}

/// The A/B table: each primary against each of its shadows.
fn render_ab(s: &mut String, ab: &[AbReport]) {
    let _ = writeln!(
        s,
        "\n## A/B: primary vs shadow on the same windows (pooled over devices, OOD positive)\n"
    );
    let _ = writeln!(
        s,
        "| primary | shadow | windows | agreement (%) | OOD rate p/s (%) | accuracy p/s (%) | F1 p/s (%) | AUROC p/s | shadow p99 ms |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for a in ab {
        let (p, q) = (&a.primary_metrics, &a.shadow_metrics);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} / {:.1} | {} / {} | {:.2} |",
            a.primary,
            a.shadow,
            a.windows,
            100.0 * a.agreement,
            100.0 * a.primary_ood_rate,
            100.0 * a.shadow_ood_rate,
            100.0 * p.accuracy,
            100.0 * q.accuracy,
            100.0 * p.f1,
            100.0 * q.f1,
            f2(p.auroc),
            f2(q.auroc),
            a.shadow_latency_p99_ms
        );
    }
}

/// One model's section: Tables II and III, the reasons, the latency.
fn render_model(s: &mut String, m: &ModelReport) {
    let _ = writeln!(
        s,
        "\n## {} v{} (threshold {:.4}): {} devices, {} windows, {:.1} % OOD, {} left out (warm-up, draining)",
        m.model,
        m.version,
        m.threshold,
        m.devices,
        m.windows,
        100.0 * m.ood_fraction,
        m.excluded
    );
    let _ = writeln!(
        s,
        "\nTable II: online evaluation, mean ± std across devices (OOD positive)\n"
    );
    let _ = writeln!(
        s,
        "| set | windows | accuracy (%) | precision (%) | recall (%) | F1 (%) | J (%) | AUROC |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for x in &m.sets {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            x.title,
            x.windows,
            pct(&x.summary.accuracy),
            pct(&x.summary.precision),
            pct(&x.summary.recall),
            pct(&x.summary.f1),
            pct(&x.summary.j),
            frac(&x.summary.auroc)
        );
    }
    let _ = writeln!(
        s,
        "\nTable III: accuracy by action group, mean ± std across devices\n"
    );
    let _ = writeln!(s, "| group | windows | OOD | accuracy (%) |");
    let _ = writeln!(s, "|---|---|---|---|");
    for g in &m.groups {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} |",
            g.title,
            g.windows,
            g.ood,
            pct(&g.accuracy)
        );
    }
    if let Some(t) = &m.torque {
        render_torque(s, t);
    }
    let reasons: Vec<String> = m.reasons.iter().map(|(k, v)| format!("{k} {v}")).collect();
    let _ = writeln!(s, "\nreasons: {}", reasons.join(", "));
    latency_line(s, &m.latency);
}

/// The controller's torque by action group.
fn render_torque(s: &mut String, t: &super::TorqueReport) {
    let opt = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.1}"));
    let _ = writeln!(
        s,
        "\nTorque (profile {}): impulse delivered during OOD (N·m·s, both legs), phase RMSE on ID \
         (% of a stride), torque RMSE against the profile at the true phase on ID (% of peak)\n",
        t.profile
    );
    let _ = writeln!(
        s,
        "| group | decisions | OOD impulse | OOD s | phase RMSE | torque RMSE |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for g in &t.groups {
        let _ = writeln!(
            s,
            "| {} | {} | {:.2} | {:.1} | {} | {} |",
            g.title,
            g.decisions,
            g.ood_impulse_nms,
            g.ood_seconds,
            opt(g.id_phase_rmse_pct),
            opt(g.id_torque_rmse_pct_of_peak)
        );
    }
    let _ = writeln!(
        s,
        "| all | | {:.2} | | {} | {} |\ndisengaged decisions: at most {} N·m",
        t.ood_impulse_total_nms,
        opt(t.id_phase_rmse_pct),
        opt(t.id_torque_rmse_pct_of_peak),
        t.max_disengaged_nm
    );
}

/// The sensor-fault table.
fn render_faults(s: &mut String, r: &FleetReport) {
    let _ = writeln!(
        s,
        "\n## Sensor faults: every window the gate's checks must refuse {}\n",
        if r.faults_all_disengaged {
            "was disengaged"
        } else {
            "was NOT disengaged"
        }
    );
    let _ = writeln!(
        s,
        "| fault | injected | faulty windows | disengaged | reasons | other overlapping windows | disengaged |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for f in &r.faults {
        let reasons: Vec<String> = f.reasons.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} |",
            f.kind,
            f.injected,
            f.required_windows,
            f.required_disengaged,
            reasons.join(", "),
            f.overlapping_windows,
            f.overlapping_disengaged
        );
    }
}

fn quantiles(q: &QuantilesMs) -> String {
    format!(
        "max {} ms, p50 {} ms, p90 {} ms, p99 {} ms",
        f2(q.max),
        f2(q.p50),
        f2(q.p90),
        f2(q.p99)
    )
}

fn opt_ms(x: Option<f64>) -> String {
    x.map_or_else(|| "-".into(), |v| format!("{v:.1}"))
}

/// The boxes: devices and decisions per box, the fail-overs and the warm-up check.
fn render_boxes(s: &mut String, b: &BoxesReport, r: &FleetReport) {
    let _ = writeln!(s, "\n## Boxes: {}\n", b.servers.len());
    let _ = writeln!(s, "| box | home devices | decisions |");
    let _ = writeln!(s, "|---|---|---|");
    for srv in &b.servers {
        let _ = writeln!(
            s,
            "| {} | {} | {} |",
            srv,
            b.home_devices.get(srv).copied().unwrap_or(0),
            b.decisions_by_server.get(srv).copied().unwrap_or(0)
        );
    }
    let _ = writeln!(
        s,
        "\nfailovers: {}; loss to the next box's first decision ({} failovers): {}",
        b.failovers,
        b.failover_first_decision_ms.n,
        quantiles(&b.failover_first_decision_ms)
    );
    let _ = writeln!(
        s,
        "loss to the next box's first assist ({} failovers): {}",
        b.failover_first_assist_ms.n,
        quantiles(&b.failover_first_assist_ms)
    );
    let _ = writeln!(
        s,
        "assists before the new box's warm-up and hold after a failover: {}",
        b.assists_before_warmup_after_failover
    );
    if !b.failover_events.is_empty() {
        let _ = writeln!(
            s,
            "\n| device | from | to | lost at (s) | open (ms) | first decision (ms) | first assist (ms) | gap (ms) | warm-up / hold decisions | premature assists |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        for e in &b.failover_events {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.2} | {} | {} | {} | {} | {} / {} | {} |",
                e.device,
                e.from,
                e.to,
                e.lost_at_s,
                opt_ms(e.open_ms),
                opt_ms(e.first_decision_ms),
                opt_ms(e.first_assist_ms),
                opt_ms(e.gap_ms),
                e.warm_up_decisions,
                e.hold_decisions,
                e.premature_assists
            );
        }
    }
    let moved: Vec<String> = r
        .per_device
        .iter()
        .filter_map(|d| {
            let servers = d.servers.as_ref()?;
            (servers.len() > 1).then(|| format!("{} {}", d.id, servers.join(" -> ")))
        })
        .collect();
    if !moved.is_empty() {
        let _ = writeln!(s, "\ndevices that changed box: {}", moved.join("; "));
    }
}
