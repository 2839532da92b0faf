//! `/v1/profiles`: the controller's torque profiles over HTTP. `GET` lists the phase model, the
//! server's torque ceiling, every published version and the files refused on load (a read, open
//! unless `--protect-read`); `POST` publishes a new version (the admin token): validated,
//! newer than every version of its name, written atomically into the profile directory, then
//! served; the streams that follow that profile fade it in over at least a stride.

use axum::Json;
use axum::Router;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use exogate_core::controllers::PublishError;
use serde_json::json;

use crate::admin::{http_authorize, http_error};
use crate::http_state::HttpState;

pub fn routes() -> Router<HttpState> {
    Router::new().route("/v1/profiles", get(list).post(publish))
}

async fn list(State(s): State<HttpState>, headers: HeaderMap) -> Response {
    if let Err(r) = http_authorize(&s, "list_profiles", &headers, false) {
        return r;
    }
    let c = &s.controllers;
    let set = c.profiles();
    Json(json!({
        "phase_model": c.phase().map(|m| json!({
            "name": m.manifest.name,
            "version": m.manifest.version,
            "dir": m.dir,
            "receptive_field": m.manifest.receptive_field,
            "evaluation": m.manifest.evaluation,
        })),
        "max_torque_nm": c.config().max_torque_nm,
        "profiles": set.iter().map(|p| json!({
            "name": p.name,
            "version": p.version,
            "devices": p.devices,
            "peak_nm": p.peak_nm(),
            "profile": **p,
        })).collect::<Vec<_>>(),
        "refused": set.refused.iter().map(ToString::to_string).collect::<Vec<_>>(),
    }))
    .into_response()
}

async fn publish(State(s): State<HttpState>, headers: HeaderMap, body: String) -> Response {
    if let Err(r) = http_authorize(&s, "publish_profile", &headers, true) {
        return r;
    }
    let c = s.controllers.clone();
    // A file write: off the async workers.
    let done = tokio::task::spawn_blocking(move || c.publish(&body)).await;
    let outcome = match done {
        Ok(r) => r,
        Err(e) => {
            return http_error(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("publishing failed: {e}"),
            );
        }
    };
    match outcome {
        Ok(p) => (StatusCode::CREATED, Json(json!({"published": *p}))).into_response(),
        Err(e) => {
            s.metrics
                .admin_requests
                .with_label_values(&["publish_profile", "error"])
                .inc();
            let code = match e {
                PublishError::NoDirectory => StatusCode::PRECONDITION_FAILED,
                PublishError::Invalid(_) => StatusCode::UNPROCESSABLE_ENTITY,
                PublishError::NotNewer { .. } => StatusCode::CONFLICT,
                PublishError::Write { .. } => StatusCode::INTERNAL_SERVER_ERROR,
            };
            http_error(code, e.to_string())
        }
    }
}
