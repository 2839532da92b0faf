//! The built-in live dashboard on the HTTP port: `/` (the page), `/assets/...` (its script, style
//! and icon, compiled into the binary: no CDN), and `/v1/events`, a Server-Sent-Events stream of
//! the telemetry feed (`crate::telemetry::Feed`):
//! - `snapshot` first (every device with its full score trace, every model's last stats),
//! - `devices` a few times a second (the devices that changed and their new trace points),
//! - `stats` once a second (per model: decision rate, OOD rate, latency quantiles, counts),
//! - `event` for stream open/close and model load/unload (as on Zenoh).
//!
//! The streams end when the server shuts down, so they never hold the drain.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use futures::{Stream, StreamExt};
use tokio::sync::broadcast::error::RecvError;

use crate::http_state::HttpState;
use crate::telemetry::{Feed, Push};

const INDEX_HTML: &str = include_str!("../assets/index.html");
const DASHBOARD_JS: &str = include_str!("../assets/dashboard.js");
const DASHBOARD_CSS: &str = include_str!("../assets/dashboard.css");
const FAVICON_SVG: &str = include_str!("../assets/favicon.svg");

/// The dashboard's routes, merged into the HTTP router.
pub fn routes() -> Router<HttpState> {
    Router::new()
        .route("/", get(|| asset("text/html; charset=utf-8", INDEX_HTML)))
        .route(
            "/assets/dashboard.js",
            get(|| asset("text/javascript; charset=utf-8", DASHBOARD_JS)),
        )
        .route(
            "/assets/dashboard.css",
            get(|| asset("text/css; charset=utf-8", DASHBOARD_CSS)),
        )
        .route(
            "/assets/favicon.svg",
            get(|| asset("image/svg+xml", FAVICON_SVG)),
        )
        .route("/v1/events", get(events))
}

async fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

fn sse(p: &Push) -> Result<Event, Infallible> {
    Ok(Event::default().event(p.event).data(p.data.as_str()))
}

/// The pushes of `feed` as SSE events, starting with a snapshot; a client that falls behind
/// gets a fresh snapshot instead of the pushes it missed.
pub fn event_stream(feed: Feed) -> impl Stream<Item = Result<Event, Infallible>> + Send {
    let rx = feed.subscribe();
    let first = Arc::new(feed.snapshot());
    let stop = feed.shutdown.clone().cancelled_owned();
    futures::stream::unfold(
        (Some(first), rx, feed),
        |(first, mut rx, feed)| async move {
            if let Some(p) = first {
                return Some((sse(&p), (None, rx, feed)));
            }
            let p = match rx.recv().await {
                Ok(p) => p,
                Err(RecvError::Lagged(_)) => Arc::new(feed.snapshot()),
                Err(RecvError::Closed) => return None,
            };
            Some((sse(&p), (None, rx, feed)))
        },
    )
    .take_until(stop)
}

/// At most `--max-sse-clients` event streams at once: each holds a slot until it ends; past
/// the cap a new one gets 503 (and is counted), so viewers cannot pile up fan-out work.
async fn events(State(s): State<HttpState>) -> Response {
    let Ok(slot) = s.sse_slots.clone().try_acquire_owned() else {
        s.metrics
            .limit_refusals
            .with_label_values(&["sse_clients"])
            .inc();
        crate::logs::refusal(
            "sse_clients",
            format_args!("dashboard event stream refused: too many open"),
        );
        return (
            axum::http::StatusCode::SERVICE_UNAVAILABLE,
            "too many dashboard event streams are open; close one or retry later\n",
        )
            .into_response();
    };
    let gauge = s.metrics.sse_clients.clone();
    gauge.inc();
    let held = SlotGuard { _slot: slot, gauge };
    let stream = event_stream(s.feed.clone()).map(move |e| {
        let _ = &held;
        e
    });
    Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// An open event stream's slot; the gauge follows it.
struct SlotGuard {
    _slot: tokio::sync::OwnedSemaphorePermit,
    gauge: prometheus::IntGauge,
}

impl Drop for SlotGuard {
    fn drop(&mut self) {
        self.gauge.dec();
    }
}
