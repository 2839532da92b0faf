//! `Gate/Score`: a unary call that scores a batch of whole windows through a session of its own,
//! below streaming priority (each model's background score thread and bounded queue).

use std::time::Instant;

use exogate_core::session::{
    self, Output, ScoreCall, Session, SessionConfig, SessionSpec, StreamCtx,
};
use exogate_gate::intake::Message;
use exogate_proto::v1 as pb;
use tonic::{Request, Response, Status};

use super::GateService;
use crate::wire::{decision_to_pb, open_error_status};

impl GateService {
    pub(super) async fn score_call(
        &self,
        request: Request<pb::ScoreRequest>,
    ) -> Result<Response<pb::ScoreResponse>, Status> {
        let peer = request
            .remote_addr()
            .map_or_else(|| "unknown".to_string(), |a| a.to_string());
        if self.admin.protect_read {
            let header = request
                .metadata()
                .get("authorization")
                .and_then(|v| v.to_str().ok());
            if self.admin.check(header, false).is_err() {
                crate::logs::refusal(
                    "score_auth",
                    format_args!(
                        "score refused: reads are protected and the call has no valid admin token (peer {peer})"
                    ),
                );
                return Err(self.refuse(
                    "score_auth",
                    Status::unauthenticated(
                        "reads are protected (--protect-read): Gate/Score needs authorization: Bearer <admin token>",
                    ),
                ));
            }
        }
        let req = request.into_inner();
        let limits = self.config.score;
        if req.windows.len() > limits.max_windows {
            crate::logs::refusal(
                "score_windows",
                format_args!(
                    "score refused: {} windows in one call, the limit is {} (peer {peer})",
                    req.windows.len(),
                    limits.max_windows
                ),
            );
            return Err(self.refuse(
                "score_windows",
                Status::resource_exhausted(format!(
                    "{} windows in one call; at most {} are allowed: split the call",
                    req.windows.len(),
                    limits.max_windows
                )),
            ));
        }
        let Ok(_slot) = self.score_calls.clone().try_acquire_owned() else {
            crate::logs::refusal(
                "score_concurrency",
                format_args!(
                    "score refused: {} calls at once already (peer {peer})",
                    limits.concurrency
                ),
            );
            return Err(self.refuse(
                "score_concurrency",
                Status::resource_exhausted(format!(
                    "{} score calls are running (the limit); retry later",
                    limits.concurrency
                )),
            ));
        };
        let loaded = self
            .registry
            .snapshot()
            .resolve(&req.model, req.version)
            .map_err(|e| Status::not_found(e.to_string()))?;
        let m = &loaded.model.manifest;
        let open = session::OpenRequest {
            device_id: "score",
            model: &req.model,
            version: m.version,
            channels: &req.channels,
            sample_rate_hz: m.sample_rate_hz,
            hop: req.hop,
            profile: "",
        };
        let hop =
            session::check_open(&open, &loaded, m.window).map_err(|e| open_error_status(&e))?;
        // The first call starts the model's score thread (an ONNX Runtime session: blocking
        // work, kept off the async workers that serve the streams).
        let l = loaded.clone();
        tokio::task::spawn_blocking(move || {
            l.score_batcher();
        })
        .await
        .map_err(|e| Status::internal(format!("cannot start the score thread: {e}")))?;
        let started = Instant::now();
        let ctx = StreamCtx {
            model: m.name.clone(),
            version: m.version,
            ..StreamCtx::default()
        };
        let mut s = Session::new(
            SessionSpec {
                device_id: String::new(),
                group: String::new(),
                primary: ScoreCall(loaded.clone()),
                follow: None,
                hop,
                shadows: Vec::new(),
                peer,
                control: None,
            },
            SessionConfig::offline(self.config.gate, limits.window_deadline),
            None,
            started,
        );
        let mut resp = pb::ScoreResponse {
            model: m.name.clone(),
            version: m.version,
            scores: Vec::with_capacity(req.windows.len()),
            decisions: Vec::with_capacity(req.windows.len()),
        };
        // At most `in_flight` windows of this call queued at once, resolved in order. Window i
        // ends at sample (window - 1) + i * hop.
        let mut windows = req.windows.iter().enumerate();
        loop {
            while s.in_flight() < limits.in_flight.max(1) {
                let Some((i, w)) = windows.next() else { break };
                let seq = (m.window - 1 + i * hop) as u64;
                s.on_message(Message::Window { seq, data: &w.data }, Instant::now());
            }
            if !futures::future::poll_fn(|cx| s.poll_result(cx, Instant::now())).await {
                break;
            }
            for out in s.take_output() {
                if let Output::Decision(mut d) = out {
                    d.latency = started.elapsed();
                    resp.scores.push(d.gate.score.unwrap_or(f64::NAN));
                    resp.decisions.push(decision_to_pb(&ctx, d));
                }
            }
        }
        Ok(Response::new(resp))
    }
}
