//! The HTTP port (axum): `/live`, `/ready`, `/metrics`, `/v1/models`, and the dashboard (`/`,
//! `/v1/events`, `/assets/...`; see `crate::dashboard`).

use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Json, Response};
use axum::routing::get;
use serde_json::json;

use crate::metrics::Metrics;
use crate::registry::Registry;
use crate::telemetry::Feed;

#[derive(Debug, Clone)]
pub struct HttpState {
    pub registry: Arc<Registry>,
    pub metrics: Metrics,
    /// The dashboard's data (`crate::dashboard`).
    pub feed: Feed,
}

pub fn router(state: HttpState) -> Router {
    Router::new()
        .route("/live", get(live))
        .route("/ready", get(ready))
        .route("/metrics", get(metrics))
        .route("/v1/models", get(models))
        .merge(crate::dashboard::routes())
        .with_state(state)
}

async fn live() -> &'static str {
    "ok\n"
}

/// Ready once at least one model is loaded (the latch: models load before the ports open).
async fn ready(State(s): State<HttpState>) -> Response {
    if s.registry.is_empty() {
        (StatusCode::SERVICE_UNAVAILABLE, "no model loaded\n").into_response()
    } else {
        (StatusCode::OK, "ready\n").into_response()
    }
}

async fn metrics(State(s): State<HttpState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        s.metrics.render(),
    )
        .into_response()
}

async fn models(State(s): State<HttpState>) -> Json<serde_json::Value> {
    Json(json!({
        "models": s.registry.infos(),
        "refused": s.registry.refused,
    }))
}
