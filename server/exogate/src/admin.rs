//! The admin surface: `exogate.v1.Models` over gRPC and the same operations over HTTP under
//! `/v1/`, with bearer-token access control.
//!
//! | gRPC             | HTTP                                             |
//! |------------------|--------------------------------------------------|
//! | `List`           | `GET /v1/models`                                 |
//! | `Get`            | `GET /v1/models/{name}`                          |
//! | `Load`           | `POST /v1/models/{name}/load` `{"version": N}`   |
//! | `Unload`         | `POST /v1/models/{name}/unload` `{"version": N}` |
//! | `SetDefault`     | `POST /v1/models/{name}/default` `{"version": N}`|
//! | `SetRouting`     | `PUT /v1/routing` `{"groups": {...}}`            |
//! | (routing)        | `GET /v1/routing`, `POST /v1/routing/reload`     |
//! | `ListProfiles`   | `GET /v1/profiles` (`crate::profiles`)           |
//! | `PublishProfile` | `POST /v1/profiles` (the profile's JSON)         |
//!
//! Writes need `authorization: Bearer <token>`; reads too when `protect_read` is set. Without a
//! configured token the writes are refused outright (PERMISSION_DENIED / 403): a server nobody
//! set a token for must not be reconfigurable by anyone who can reach it.

use std::collections::BTreeMap;
use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Json, Response};
use axum::routing::{get, post};
use exogate_proto::v1 as pb;
use serde::Deserialize;
use serde_json::json;
use tonic::{Request, Status};

use crate::auth::{AdminAuth, Denied};
use crate::http_state::HttpState;
use exogate_core::controllers::{Controllers, PublishError};
use exogate_core::metrics::Metrics;
use exogate_core::registry::{LifecycleError, LifecycleErrorKind, ModelStatus, Registry};
use exogate_core::routing::Group;

use crate::wire::{groups_from_pb, groups_to_pb};

fn denied_status(d: Denied) -> Status {
    match d {
        Denied::Unauthenticated => {
            Status::unauthenticated("the admin API needs authorization: Bearer <admin token>")
        }
        Denied::Disabled => Status::permission_denied(
            "the admin API is off: start the server with --admin-token-file (or EXOGATE_ADMIN_TOKEN)",
        ),
    }
}

fn lifecycle_status(e: LifecycleError) -> Status {
    let m = e.to_string();
    match e.kind() {
        LifecycleErrorKind::NotFound => Status::not_found(m),
        LifecycleErrorKind::Refused => Status::failed_precondition(m),
        LifecycleErrorKind::Invalid => Status::invalid_argument(m),
    }
}

/// The wire form of a model's status.
pub fn status_to_pb(s: &ModelStatus) -> pb::ModelStatus {
    pb::ModelStatus {
        name: s.name.clone(),
        default_version: s.default_version,
        default_pinned: s.default_pinned,
        policy: s.policy.clone(),
        versions: s
            .versions
            .iter()
            .map(|v| pb::ModelVersionStatus {
                version: v.version,
                architecture: v.architecture.clone(),
                mode: v.mode.clone(),
                is_default: v.default,
                threshold: v.threshold,
                golden_max_deviation: v.golden_max_deviation,
                stream_state_bytes: v.stream_state_bytes as u64,
                path: v.path.display().to_string(),
                incremental_refused: v.incremental_refused.clone().unwrap_or_default(),
            })
            .collect(),
    }
}

/// `exogate.v1.Models`.
#[derive(Debug, Clone)]
pub struct ModelsService {
    pub registry: Arc<Registry>,
    pub auth: AdminAuth,
    pub metrics: Metrics,
    /// The base controller's phase model and torque profiles.
    pub controllers: Arc<Controllers>,
}

/// The wire form of a published profile version.
fn profile_to_pb(p: &exogate_control::TorqueProfile) -> pb::TorqueProfileStatus {
    pb::TorqueProfileStatus {
        name: p.name.clone(),
        version: p.version,
        devices: p.devices.clone(),
        peak_nm: p.peak_nm(),
        json: serde_json::to_string(p).expect("a profile serialises"),
    }
}

impl ModelsService {
    fn authorize<T>(&self, op: &str, req: &Request<T>, write: bool) -> Result<(), Status> {
        let header = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        let r = self.auth.check(header, write);
        let result = match r {
            Ok(()) => "ok",
            Err(Denied::Unauthenticated) => "unauthenticated",
            Err(Denied::Disabled) => "disabled",
        };
        self.metrics
            .admin_requests
            .with_label_values(&[op, result])
            .inc();
        if let Err(d) = r {
            crate::logs::refusal("admin", format_args!("admin call {op} refused: {d:?}"));
        }
        r.map_err(denied_status)
    }

    /// Runs a blocking registry change off the async runtime.
    async fn blocking<T: Send + 'static>(
        &self,
        op: &str,
        f: impl FnOnce(&Registry) -> Result<T, LifecycleError> + Send + 'static,
    ) -> Result<T, Status> {
        let reg = self.registry.clone();
        let r = tokio::task::spawn_blocking(move || f(&reg))
            .await
            .map_err(|e| Status::internal(format!("admin task failed: {e}")))?;
        if let Err(e) = &r {
            tracing::warn!(op, %e, "admin call failed");
            self.metrics
                .admin_requests
                .with_label_values(&[op, "error"])
                .inc();
        }
        r.map_err(lifecycle_status)
    }
}

#[tonic::async_trait]
impl pb::models_server::Models for ModelsService {
    async fn list(
        &self,
        request: Request<pb::ListModelsRequest>,
    ) -> Result<tonic::Response<pb::ListModelsResponse>, Status> {
        self.authorize("list", &request, false)?;
        let s = self.registry.snapshot();
        Ok(tonic::Response::new(pb::ListModelsResponse {
            models: s.statuses().iter().map(status_to_pb).collect(),
            refused: s
                .refused
                .iter()
                .map(|r| pb::Refusal {
                    path: r.path.display().to_string(),
                    reason: r.reason.to_string(),
                })
                .collect(),
            routing: Some(groups_to_pb(&s.groups)),
        }))
    }

    async fn get(
        &self,
        request: Request<pb::GetModelRequest>,
    ) -> Result<tonic::Response<pb::ModelStatus>, Status> {
        self.authorize("get", &request, false)?;
        let name = &request.get_ref().name;
        let s = self.registry.snapshot();
        let status = s
            .status(name)
            .ok_or_else(|| Status::not_found(format!("unknown model {name:?}")))?;
        Ok(tonic::Response::new(status_to_pb(&status)))
    }

    async fn load(
        &self,
        request: Request<pb::LoadModelRequest>,
    ) -> Result<tonic::Response<pb::ModelStatus>, Status> {
        self.authorize("load", &request, true)?;
        let r = request.into_inner();
        let s = self
            .blocking("load", move |reg| reg.load(&r.name, r.version))
            .await?;
        Ok(tonic::Response::new(status_to_pb(&s)))
    }

    async fn unload(
        &self,
        request: Request<pb::UnloadModelRequest>,
    ) -> Result<tonic::Response<pb::UnloadModelResponse>, Status> {
        self.authorize("unload", &request, true)?;
        let r = request.into_inner();
        let name = r.name.clone();
        let versions = self
            .blocking("unload", move |reg| reg.unload(&r.name, r.version))
            .await?;
        let model = self
            .registry
            .snapshot()
            .status(&name)
            .map(|s| status_to_pb(&s));
        Ok(tonic::Response::new(pb::UnloadModelResponse {
            versions,
            model,
        }))
    }

    async fn set_default(
        &self,
        request: Request<pb::SetDefaultRequest>,
    ) -> Result<tonic::Response<pb::ModelStatus>, Status> {
        self.authorize("set_default", &request, true)?;
        let r = request.into_inner();
        let s = self
            .blocking("set_default", move |reg| {
                reg.set_default(&r.name, r.version)
            })
            .await?;
        Ok(tonic::Response::new(status_to_pb(&s)))
    }

    async fn set_routing(
        &self,
        request: Request<pb::SetRoutingRequest>,
    ) -> Result<tonic::Response<pb::Routing>, Status> {
        self.authorize("set_routing", &request, true)?;
        let routing = request.into_inner().routing.unwrap_or_default();
        let groups =
            groups_from_pb(&routing).map_err(|e| Status::invalid_argument(e.to_string()))?;
        self.blocking("set_routing", move |reg| reg.set_groups(groups))
            .await?;
        Ok(tonic::Response::new(groups_to_pb(
            &self.registry.snapshot().groups,
        )))
    }

    async fn list_profiles(
        &self,
        request: Request<pb::ListProfilesRequest>,
    ) -> Result<tonic::Response<pb::ListProfilesResponse>, Status> {
        self.authorize("list_profiles", &request, false)?;
        let c = &self.controllers;
        let set = c.profiles();
        Ok(tonic::Response::new(pb::ListProfilesResponse {
            phase_model: c.phase().map(|m| m.key()).unwrap_or_default(),
            max_torque_nm: c.config().max_torque_nm,
            profiles: set.iter().map(|p| profile_to_pb(p)).collect(),
            refused: set.refused.iter().map(ToString::to_string).collect(),
        }))
    }

    async fn publish_profile(
        &self,
        request: Request<pb::PublishProfileRequest>,
    ) -> Result<tonic::Response<pb::TorqueProfileStatus>, Status> {
        self.authorize("publish_profile", &request, true)?;
        let json = request.into_inner().json;
        let c = self.controllers.clone();
        let r = tokio::task::spawn_blocking(move || c.publish(&json))
            .await
            .map_err(|e| Status::internal(format!("admin task failed: {e}")))?;
        match r {
            Ok(p) => Ok(tonic::Response::new(profile_to_pb(&p))),
            Err(e) => {
                self.metrics
                    .admin_requests
                    .with_label_values(&["publish_profile", "error"])
                    .inc();
                let m = e.to_string();
                Err(match e {
                    PublishError::NoDirectory => Status::failed_precondition(m),
                    PublishError::Invalid(_) => Status::invalid_argument(m),
                    PublishError::NotNewer { .. } => Status::already_exists(m),
                    PublishError::Write { .. } => Status::internal(m),
                })
            }
        }
    }
}

// ---- HTTP ----

/// The `/v1/` admin routes (merged into the HTTP router).
pub fn routes() -> Router<HttpState> {
    Router::new()
        .route("/v1/models", get(list))
        .route("/v1/models/{name}", get(get_model))
        .route("/v1/models/{name}/load", post(load))
        .route("/v1/models/{name}/unload", post(unload))
        .route("/v1/models/{name}/default", post(set_default))
        .route("/v1/routing", get(get_routing).put(put_routing))
        .route("/v1/routing/reload", post(reload_routing))
}

pub(crate) fn http_error(code: StatusCode, message: impl Into<String>) -> Response {
    let mut r = (code, Json(json!({"error": message.into()}))).into_response();
    if code == StatusCode::UNAUTHORIZED {
        r.headers_mut().insert(
            header::WWW_AUTHENTICATE,
            header::HeaderValue::from_static("Bearer realm=\"exogate admin\""),
        );
    }
    r
}

pub(crate) fn http_authorize(
    s: &HttpState,
    op: &str,
    headers: &HeaderMap,
    write: bool,
) -> Result<(), Response> {
    let h = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    let r = s.admin.check(h, write);
    let result = match r {
        Ok(()) => "ok",
        Err(Denied::Unauthenticated) => "unauthenticated",
        Err(Denied::Disabled) => "disabled",
    };
    s.metrics
        .admin_requests
        .with_label_values(&[op, result])
        .inc();
    r.map_err(|d| match d {
        Denied::Unauthenticated => http_error(
            StatusCode::UNAUTHORIZED,
            "the admin API needs authorization: Bearer <admin token>",
        ),
        Denied::Disabled => http_error(
            StatusCode::FORBIDDEN,
            "the admin API is off: start the server with --admin-token-file (or EXOGATE_ADMIN_TOKEN)",
        ),
    })
}

fn lifecycle_http(s: &HttpState, op: &str, e: LifecycleError) -> Response {
    s.metrics
        .admin_requests
        .with_label_values(&[op, "error"])
        .inc();
    let code = match e.kind() {
        LifecycleErrorKind::NotFound => StatusCode::NOT_FOUND,
        LifecycleErrorKind::Refused => StatusCode::UNPROCESSABLE_ENTITY,
        LifecycleErrorKind::Invalid => StatusCode::BAD_REQUEST,
    };
    http_error(code, e.to_string())
}

/// Body of the version operations; an empty body means version 0.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct VersionBody {
    #[serde(default)]
    version: u32,
}

/// A version write: the token, then the body's version.
fn authorized_version(
    s: &HttpState,
    op: &str,
    headers: &HeaderMap,
    body: &axum::body::Bytes,
) -> Result<u32, Response> {
    http_authorize(s, op, headers, true)?;
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(0);
    }
    serde_json::from_slice::<VersionBody>(body)
        .map(|b| b.version)
        .map_err(|e| http_error(StatusCode::BAD_REQUEST, format!("body: {e}")))
}

async fn list(State(s): State<HttpState>, headers: HeaderMap) -> Response {
    if let Err(r) = http_authorize(&s, "list", &headers, false) {
        return r;
    }
    let snap = s.registry.snapshot();
    Json(json!({
        "models": snap.infos(),
        "statuses": snap.statuses(),
        "refused": snap.refused,
        "routing": snap.groups,
    }))
    .into_response()
}

async fn get_model(
    State(s): State<HttpState>,
    Path(name): Path<String>,
    headers: HeaderMap,
) -> Response {
    if let Err(r) = http_authorize(&s, "get", &headers, false) {
        return r;
    }
    match s.registry.snapshot().status(&name) {
        Some(st) => Json(st).into_response(),
        None => http_error(StatusCode::NOT_FOUND, format!("unknown model {name:?}")),
    }
}

/// Runs a blocking registry change and answers with `ok`'s JSON.
async fn change<T: Send + 'static>(
    s: &HttpState,
    op: &'static str,
    f: impl FnOnce(&Registry) -> Result<T, LifecycleError> + Send + 'static,
    ok: impl FnOnce(T, &HttpState) -> serde_json::Value,
) -> Response {
    let reg = s.registry.clone();
    match tokio::task::spawn_blocking(move || f(&reg)).await {
        Ok(Ok(v)) => Json(ok(v, s)).into_response(),
        Ok(Err(e)) => lifecycle_http(s, op, e),
        Err(e) => http_error(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("admin task failed: {e}"),
        ),
    }
}

async fn load(
    State(s): State<HttpState>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    let version = match authorized_version(&s, "load", &headers, &body) {
        Ok(v) => v,
        Err(r) => return r,
    };
    change(
        &s,
        "load",
        move |reg| reg.load(&name, version),
        |st, _| json!(st),
    )
    .await
}

async fn unload(
    State(s): State<HttpState>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    let version = match authorized_version(&s, "unload", &headers, &body) {
        Ok(v) => v,
        Err(r) => return r,
    };
    let n = name.clone();
    change(
        &s,
        "unload",
        move |reg| reg.unload(&n, version),
        move |versions, s| json!({"versions": versions, "model": s.registry.snapshot().status(&name)}),
    )
    .await
}

async fn set_default(
    State(s): State<HttpState>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    let version = match authorized_version(&s, "set_default", &headers, &body) {
        Ok(v) => v,
        Err(r) => return r,
    };
    change(
        &s,
        "set_default",
        move |reg| reg.set_default(&name, version),
        |st, _| json!(st),
    )
    .await
}

async fn get_routing(State(s): State<HttpState>, headers: HeaderMap) -> Response {
    if let Err(r) = http_authorize(&s, "get_routing", &headers, false) {
        return r;
    }
    Json(json!({"groups": s.registry.snapshot().groups})).into_response()
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RoutingBody {
    groups: BTreeMap<String, Group>,
}

async fn put_routing(
    State(s): State<HttpState>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    if let Err(r) = http_authorize(&s, "set_routing", &headers, true) {
        return r;
    }
    let body: RoutingBody = match serde_json::from_slice(&body) {
        Ok(b) => b,
        Err(e) => return http_error(StatusCode::BAD_REQUEST, format!("body: {e}")),
    };
    change(
        &s,
        "set_routing",
        move |reg| reg.set_groups(body.groups),
        |(), s| json!({"groups": s.registry.snapshot().groups}),
    )
    .await
}

async fn reload_routing(State(s): State<HttpState>, headers: HeaderMap) -> Response {
    if let Err(r) = http_authorize(&s, "reload_routing", &headers, true) {
        return r;
    }
    change(
        &s,
        "reload_routing",
        |reg| reg.reload_routing(),
        |report, s| json!({"scan": report, "groups": s.registry.snapshot().groups}),
    )
    .await
}
