//! The HTTP port (axum): `/live`, `/ready`, `/metrics`, `/v1/models`, and the dashboard (`/`,
//! `/v1/events`, `/assets/...`; see `crate::dashboard`).

use axum::Router;
use axum::extract::{Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;

use crate::http_state::HttpState;

/// `/live` and `/ready` are always open (probes); `/metrics` and the dashboard need the admin
/// token when `protect_read` is set; `/v1/` checks its own access (`crate::admin`).
pub fn router(state: HttpState) -> Router {
    let guarded = Router::new()
        .route("/metrics", get(metrics))
        .merge(crate::dashboard::routes())
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            guard_reads,
        ));
    Router::new()
        .route("/live", get(live))
        .route("/ready", get(ready))
        .merge(crate::admin::routes())
        .merge(crate::profiles::routes())
        .merge(guarded)
        .with_state(state)
}

async fn guard_reads(State(s): State<HttpState>, req: Request, next: Next) -> Response {
    let h = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    if s.admin.check(h, false).is_err() {
        return (
            StatusCode::UNAUTHORIZED,
            [(header::WWW_AUTHENTICATE, "Bearer realm=\"exogate\"")],
            "this server protects its read endpoints: authorization: Bearer <admin token>\n",
        )
            .into_response();
    }
    next.run(req).await
}

async fn live() -> &'static str {
    "ok\n"
}

/// Ready once at least one model is loaded (the latch: models load before the ports open).
async fn ready(State(s): State<HttpState>) -> Response {
    match s.serving.check(&s.registry) {
        Ok(()) => (StatusCode::OK, "ready\n").into_response(),
        Err(why) => (StatusCode::SERVICE_UNAVAILABLE, format!("{why}\n")).into_response(),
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
