//! Every Prometheus metric of the server: names, help texts and bucket sets live here and nowhere
//! else. Served as text at `/metrics`.

use prometheus::{
    Encoder, GaugeVec, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge,
    IntGaugeVec, Opts, Registry, TextEncoder,
};

/// Latency buckets (seconds): fine below 10 ms so a 1 ms p99 and the 5.7 ms control period at
/// 175 Hz can be read off.
pub const LATENCY_BUCKETS: &[f64] = &[
    0.000_05, 0.000_1, 0.000_2, 0.000_3, 0.000_5, 0.000_75, 0.001, 0.001_25, 0.001_5, 0.002,
    0.002_5, 0.003, 0.004, 0.005, 0.005_7, 0.007, 0.009_5, 0.012, 0.016, 0.025, 0.05, 0.1, 0.25,
    1.0,
];

pub const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];

#[derive(Debug, Clone)]
pub struct Metrics {
    pub registry: Registry,
    pub decisions: IntCounterVec,
    pub inference_duration: HistogramVec,
    pub decision_latency: HistogramVec,
    pub batch_size: HistogramVec,
    pub active_streams: IntGauge,
    pub gate_transitions: IntCounterVec,
    pub stream_errors: IntCounterVec,
    pub models_loaded: IntGaugeVec,
    pub model_refusals: IntCounterVec,
    pub build_info: IntGaugeVec,
    pub ood_ratio: GaugeVec,
    pub telemetry_dropped: IntCounter,
    pub shadow_skipped: IntCounterVec,
    pub shadow_agreement: GaugeVec,
    pub admin_requests: IntCounterVec,
    pub limit_refusals: IntCounterVec,
    pub overload: IntCounterVec,
    pub inference_panics: IntCounterVec,
    pub sse_clients: IntGauge,
    pub alive_tasks: IntGauge,
    pub torque_commanded: HistogramVec,
    pub torque_limits: IntCounterVec,
}

/// Commanded torque buckets (N·m): 0 exactly (disengaged or held at zero) is the first.
pub const TORQUE_BUCKETS: &[f64] = &[0.0, 1.0, 2.5, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 60.0];

/// The window over which `exogate_ood_ratio` is computed.
pub const OOD_WINDOW: std::time::Duration = std::time::Duration::from_secs(60);

impl Metrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let decisions = IntCounterVec::new(
            Opts::new("exogate_decisions_total", "Gate decisions, by model, version, role (primary: sent to the device; shadow: evaluated beside it), outcome (assist or disengage) and reason."),
            &["model", "version", "role", "outcome", "reason"],
        )
        .expect("valid metric");
        let inference_duration = HistogramVec::new(
            HistogramOpts::new("exogate_inference_duration_seconds", "Duration of one batched inference call (ONNX Runtime plus score head), per model and version.")
                .buckets(LATENCY_BUCKETS.to_vec()),
            &["model", "version"],
        )
        .expect("valid metric");
        let decision_latency = HistogramVec::new(
            HistogramOpts::new(
                "exogate_decision_latency_seconds",
                "Window complete (message received) to decision sent.",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["model", "version"],
        )
        .expect("valid metric");
        let batch_size = HistogramVec::new(
            HistogramOpts::new("exogate_batch_size", "Windows per inference call.")
                .buckets(BATCH_BUCKETS.to_vec()),
            &["model", "version"],
        )
        .expect("valid metric");
        let active_streams =
            IntGauge::new("exogate_active_streams", "Open gate streams.").expect("valid metric");
        let gate_transitions = IntCounterVec::new(
            Opts::new(
                "exogate_gate_transitions_total",
                "Changes between assist and disengage, by direction (engage, disengage).",
            ),
            &["model", "version", "direction"],
        )
        .expect("valid metric");
        let stream_errors = IntCounterVec::new(
            Opts::new(
                "exogate_stream_errors_total",
                "Gate RPCs that failed, by gRPC status code.",
            ),
            &["code"],
        )
        .expect("valid metric");
        let models_loaded = IntGaugeVec::new(
            Opts::new("exogate_models_loaded", "1 for every loaded model version."),
            &["model", "version", "architecture"],
        )
        .expect("valid metric");
        let model_refusals = IntCounterVec::new(
            Opts::new(
                "exogate_model_refusals_total",
                "Bundles refused on load (invalid or failing their golden vectors).",
            ),
            &["model", "version"],
        )
        .expect("valid metric");
        let build_info = IntGaugeVec::new(
            Opts::new("exogate_build_info", "Build information (always 1)."),
            &["version"],
        )
        .expect("valid metric");
        let ood_ratio = GaugeVec::new(
            Opts::new(
                "exogate_ood_ratio",
                "Share of the decisions judged against the threshold (reason in_distribution, out_of_distribution or hold) that were out_of_distribution, over the last minute; absent without such decisions.",
            ),
            &["model", "version"],
        )
        .expect("valid metric");
        let telemetry_dropped = IntCounter::new(
            "exogate_telemetry_dropped_total",
            "Telemetry events (decisions, stream events) dropped because the telemetry queue was full; the gate never waits for telemetry.",
        )
        .expect("valid metric");
        let shadow_skipped = IntCounterVec::new(
            Opts::new(
                "exogate_shadow_skipped_total",
                "Shadow windows skipped because they would have run past their budget (the primary never waits for a shadow), by primary and shadow (model@version).",
            ),
            &["primary", "shadow"],
        )
        .expect("valid metric");
        let shadow_agreement = GaugeVec::new(
            Opts::new(
                "exogate_shadow_agreement_ratio",
                "Share of shadow results over the last minute whose would-assist equals the primary's assist on the same window, by primary and shadow (model@version).",
            ),
            &["primary", "shadow"],
        )
        .expect("valid metric");
        let admin_requests = IntCounterVec::new(
            Opts::new(
                "exogate_admin_requests_total",
                "Admin and read-only API calls (gRPC Models and HTTP /v1/), by operation and result (ok, unauthenticated, error).",
            ),
            &["op", "result"],
        )
        .expect("valid metric");
        let limit_refusals = IntCounterVec::new(
            Opts::new(
                "exogate_limit_refusals_total",
                "Requests refused by a server limit, by limit: streams (total open streams), open_timeout (no Open in time), device_id, open (a malformed Open), device_token, score_concurrency, score_windows, score_auth, sse_clients.",
            ),
            &["limit"],
        )
        .expect("valid metric");
        let overload = IntCounterVec::new(
            Opts::new(
                "exogate_overload_total",
                "Work refused or dropped to protect the control period, by kind: rate (a stream faster than real time), queue_full (the inference queue), late (a result past its deadline, sent as a deadline decision), expired (dropped before it was computed).",
            ),
            &["kind"],
        )
        .expect("valid metric");
        let inference_panics = IntCounterVec::new(
            Opts::new(
                "exogate_inference_panics_total",
                "Batches whose inference panicked (the thread answers them model_error and carries on), per model and version.",
            ),
            &["model", "version"],
        )
        .expect("valid metric");
        let sse_clients = IntGauge::new(
            "exogate_sse_clients",
            "Open dashboard event streams (/v1/events).",
        )
        .expect("valid metric");
        let alive_tasks = IntGauge::new(
            "exogate_runtime_alive_tasks",
            "Tasks alive in the server's async runtime (streams, connections, telemetry); sampled every 250 ms. Should return to its idle level when the streams close.",
        )
        .expect("valid metric");
        let torque_commanded = HistogramVec::new(
            HistogramOpts::new(
                "exogate_torque_commanded_nm",
                "The torque each decision commands (N·m), per leg; 0 while disengaged.",
            )
            .buckets(TORQUE_BUCKETS.to_vec()),
            &["leg"],
        )
        .expect("valid metric");
        let torque_limits = IntCounterVec::new(
            Opts::new(
                "exogate_torque_limits_total",
                "Commands by what bound them, per leg: none (the profile's torque), disengaged, no_phase, phase_spread, stride_period, backwards (0 N·m), profile_peak, device_cap, server_cap, rise_rate (held).",
            ),
            &["leg", "limit"],
        )
        .expect("valid metric");
        for c in [
            Box::new(decisions.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(torque_commanded.clone()),
            Box::new(torque_limits.clone()),
            Box::new(inference_duration.clone()),
            Box::new(decision_latency.clone()),
            Box::new(batch_size.clone()),
            Box::new(active_streams.clone()),
            Box::new(gate_transitions.clone()),
            Box::new(stream_errors.clone()),
            Box::new(models_loaded.clone()),
            Box::new(model_refusals.clone()),
            Box::new(build_info.clone()),
            Box::new(ood_ratio.clone()),
            Box::new(telemetry_dropped.clone()),
            Box::new(shadow_skipped.clone()),
            Box::new(shadow_agreement.clone()),
            Box::new(admin_requests.clone()),
            Box::new(limit_refusals.clone()),
            Box::new(overload.clone()),
            Box::new(inference_panics.clone()),
            Box::new(sse_clients.clone()),
            Box::new(alive_tasks.clone()),
        ] {
            registry.register(c).expect("metric names are unique");
        }
        build_info
            .with_label_values(&[env!("CARGO_PKG_VERSION")])
            .set(1);
        Self {
            registry,
            decisions,
            inference_duration,
            decision_latency,
            batch_size,
            active_streams,
            gate_transitions,
            stream_errors,
            models_loaded,
            model_refusals,
            build_info,
            ood_ratio,
            telemetry_dropped,
            shadow_skipped,
            shadow_agreement,
            admin_requests,
            limit_refusals,
            overload,
            inference_panics,
            sse_clients,
            alive_tasks,
            torque_commanded,
            torque_limits,
        }
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("text encoding cannot fail");
        String::from_utf8(buf).expect("prometheus text is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
