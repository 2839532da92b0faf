//! A gate stream's loop: its session, driven in hyper's task for the stream through its response
//! body ([`crate::drive`]), and its end.

use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::task::Poll;
use std::time::Instant;

use exogate_core::registry::LoadedModel;
use exogate_core::session::{
    self, Decision, EventKind, OpenPlan, Output, Session, SessionSpec, StreamCtx,
};
use exogate_gate::gate::Reason;
#[cfg(test)]
use exogate_gate::intake::Message;
use exogate_proto::v1 as pb;
use futures::StreamExt;
use serde_json::json;
use tokio_util::sync::CancellationToken;
use tonic::Status;

use super::lenient::Incoming;
use super::{DecisionStream, DeviceClaim, GateService, INPUT_CLOSED, Inbound, StreamSlot};
use crate::drive::{Driven, Outbox};
use crate::wire::{decision_to_pb, end_status, message_from_pb};

/// What a stream's loop has done so far, readable from outside it (for its last word after a
/// panic).
#[derive(Debug, Default)]
struct Progress {
    last_seq: AtomicU64,
    version: AtomicU32,
}

/// A disengaging decision that ends the stream, in wire form.
fn last_word(ctx: &StreamCtx, seq: u64, reason: Reason, detail: &str) -> pb::Decision {
    decision_to_pb(ctx, Decision::last_word(seq, ctx.version, reason, detail))
}

impl GateService {
    /// The stream's response: its loop, driven by the response body ([`crate::drive`]),
    /// holding its slot among the open streams until it ends. A panic inside is caught there:
    /// the device gets a final disengaging decision and INTERNAL.
    pub(super) fn drive(
        &self,
        plan: OpenPlan,
        claim: DeviceClaim,
        inbound: Inbound,
        peer: String,
        slot: StreamSlot,
    ) -> DecisionStream {
        let m = &plan.primary.model.manifest;
        let ctx = StreamCtx {
            device_id: plan.device_id.clone(),
            group: plan.group.clone(),
            model: m.name.clone(),
            version: m.version,
        };
        let progress = Arc::new(Progress::default());
        progress.version.store(ctx.version, Ordering::Relaxed);
        self.metrics.active_streams.inc();
        tracing::info!(
            device = %ctx.device_id, %peer, group = %ctx.group, model = %ctx.model,
            version = ctx.version, hop = plan.hop, shadows = plan.shadows.len(),
            "stream opened"
        );
        // The device id is this stream's (`claim_device`) until it ends or is superseded.
        let DeviceClaim {
            id,
            superseded,
            last_input_ms,
        } = claim;
        let end = StreamEnd {
            svc: self.clone(),
            ctx: ctx.clone(),
            id,
            progress: progress.clone(),
            _slot: slot,
        };
        let outbox = Outbox::new(OUTBOX);
        let session = Session::new(
            SessionSpec {
                device_id: plan.device_id,
                group: plan.group,
                primary: plan.primary,
                follow: plan.follow,
                hop: plan.hop,
                shadows: plan
                    .shadows
                    .into_iter()
                    .map(|s| (s.loaded, s.hop))
                    .collect(),
                peer: peer.clone(),
                control: plan.control,
            },
            self.config.session(),
            Some(&self.metrics),
            Instant::now(),
        )
        .seen(self.registry.generation());
        let task = StreamTask {
            svc: self.clone(),
            session,
            out: outbox.clone(),
            progress: progress.clone(),
            superseded,
            last_input_ms,
            peer: peer.clone(),
            outputs: Vec::new(),
        };
        let svc = self.clone();
        let on_panic = move |what: &str| {
            let version = progress.version.load(Ordering::Relaxed);
            tracing::error!(device = %ctx.device_id, %peer, panic = %what, "stream task panicked; stream ended with INTERNAL");
            svc.metrics
                .stream_errors
                .with_label_values(&["Internal"])
                .inc();
            let ctx = StreamCtx { version, ..ctx };
            let last = last_word(
                &ctx,
                progress.last_seq.load(Ordering::Relaxed),
                Reason::ModelError,
                "internal server error: the stream ends",
            );
            svc.telemetry.decision(&last);
            vec![
                Ok(last),
                Err(Status::internal(
                    "internal server error in this stream (logged); the gate disengaged",
                )),
            ]
        };
        Box::pin(Driven::new(outbox, task.run(inbound), on_panic, end))
    }
}

/// Decisions a stream's run may put out before the response body takes them (one poll's worth:
/// the body takes them all before the run goes on).
const OUTBOX: usize = 64;

/// A stream's end, whichever way it ends (done, panicked, or dropped with its response when the
/// client goes): its live entry, telemetry, gauge and slot among the open streams.
struct StreamEnd {
    svc: GateService,
    ctx: StreamCtx,
    id: u64,
    progress: Arc<Progress>,
    _slot: StreamSlot,
}

impl Drop for StreamEnd {
    fn drop(&mut self) {
        let device = &self.ctx.device_id;
        self.svc.release_device(device, self.id);
        let version = self.progress.version.load(Ordering::Relaxed);
        self.svc
            .telemetry
            .stream_closed(device, &self.ctx.model, version);
        self.svc.metrics.active_streams.dec();
        tracing::info!(device = %device, "stream closed");
    }
}

/// One open stream: its session and what its loop waits on. `run` is the only loop.
struct StreamTask {
    svc: GateService,
    session: Session<Arc<LoadedModel>>,
    out: Outbox<Result<pb::Decision, Status>>,
    progress: Arc<Progress>,
    /// Cancelled when a newer stream opens under the same device id.
    superseded: CancellationToken,
    /// When the stream last sent samples (`GateService::claim_device` reads it).
    last_input_ms: Arc<AtomicU64>,
    peer: String,
    /// What the session put out, on its way to the device (kept for its capacity).
    outputs: Vec<Output>,
}

/// What woke the loop.
enum Wake {
    Shutdown,
    Superseded,
    Result,
    Registry,
    IdleCheck,
    Message(Option<Result<Incoming, Status>>),
}

impl StreamTask {
    async fn run(mut self, mut inbound: Inbound) {
        let mut inbound_open = true;
        // Every wait lives across the loop: one made per message registers with, and leaves, a
        // waiter list that every stream shares (the registry's watch channel), and a poll of the
        // server's shutdown token locks its mutex, one for every stream: each stream waits on a
        // child token of its own.
        let changes = futures::stream::unfold(self.svc.registry.changes(), |mut rx| async move {
            rx.changed().await.ok()?;
            Some(((), rx))
        })
        .fuse();
        let shutdown = self.svc.shutdown.child_token().cancelled_owned();
        let superseded = self.superseded.clone().cancelled_owned();
        // The idle check, every quarter of the idle timeout (`Session::check_idle`).
        let mut idle_check = self.session.idle_check_every().map(|every| {
            let mut t = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
            t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            t
        });
        tokio::pin!(changes, shutdown, superseded);
        self.flush().await;
        loop {
            if let Some(end) = self.session.follow(&self.svc.registry) {
                return self.end(end).await;
            }
            self.flush().await;
            let reading = inbound_open && self.session.reading(self.svc.config.max_in_flight);
            let session = &mut self.session;
            let out = &self.out;
            let idle_check = &mut idle_check;
            // Biased, in this order: the drain, a newer stream, results, registry changes, the
            // idle check, then input.
            let wake = futures::future::poll_fn(|cx| {
                if shutdown.as_mut().poll(cx).is_ready() {
                    return Poll::Ready(Wake::Shutdown);
                }
                if superseded.as_mut().poll(cx).is_ready() {
                    return Poll::Ready(Wake::Superseded);
                }
                if let Poll::Ready(true) = session.poll_result(cx, Instant::now()) {
                    return Poll::Ready(Wake::Result);
                }
                if let Poll::Ready(Some(())) = changes.poll_next_unpin(cx) {
                    return Poll::Ready(Wake::Registry);
                }
                if let Some(t) = idle_check.as_mut()
                    && t.poll_tick(cx).is_ready()
                {
                    return Poll::Ready(Wake::IdleCheck);
                }
                if reading {
                    let polled =
                        out.poll_input(|| futures::Stream::poll_next(inbound.as_mut(), cx));
                    if let Poll::Ready(msg) = polled {
                        return Poll::Ready(Wake::Message(msg));
                    }
                }
                Poll::Pending
            })
            .await;
            match wake {
                Wake::Shutdown => {
                    let d = self.session.draining();
                    return self.send(d).await;
                }
                Wake::Superseded => {
                    let end = self.session.superseded();
                    return self.end(end).await;
                }
                Wake::Result | Wake::Registry => {}
                Wake::IdleCheck => {
                    if let Some(end) = self.session.check_idle(Instant::now()) {
                        self.svc
                            .metrics
                            .limit_refusals
                            .with_label_values(&["idle"])
                            .inc();
                        return self.end(end).await;
                    }
                }
                // From the wake that brought the message in, not from when this loop got to
                // it: time it waited, held by a client that stopped reading or by a busy
                // worker, counts against its deadline (`drive`: the first wake since the
                // input last ran empty).
                Wake::Message(Some(Ok(Incoming::Message(req)))) => {
                    self.on_message(&req, self.out.arrival())
                }
                // Framed bytes that are not a request: answered, and the stream goes on.
                Wake::Message(Some(Ok(Incoming::Undecodable(why)))) => {
                    self.svc
                        .metrics
                        .limit_refusals
                        .with_label_values(&["undecodable"])
                        .inc();
                    self.session.on_undecodable(&why, self.out.arrival());
                }
                Wake::Message(None) => {
                    // The device has said all it will: nothing holds its id any longer, and
                    // its next stream takes over at once.
                    inbound_open = false;
                    self.last_input_ms.store(INPUT_CLOSED, Ordering::Relaxed);
                }
                Wake::Message(Some(Err(status))) => {
                    // A transport or decoding failure (e.g. a message over the size limit):
                    // the stream cannot continue; tell the client why.
                    tracing::warn!(device = %self.session.ctx().device_id, peer = %self.peer, %status, "inbound stream failed");
                    self.svc
                        .metrics
                        .stream_errors
                        .with_label_values(&[&format!("{:?}", status.code())])
                        .inc();
                    self.flush().await;
                    // The device's last word from this stream disengages (0 N·m where it has
                    // a controller), whatever it held before.
                    let last = self.session.last_word(
                        Reason::InvalidInput,
                        &format!("the stream failed: {}", status.message()),
                    );
                    self.send(last).await;
                    self.out.send(Err(status)).await;
                    return;
                }
            }
            self.flush().await;
            if !inbound_open && self.session.in_flight() == 0 {
                return;
            }
        }
    }

    /// The session's own end: what it put out, its last decision, then the status.
    async fn end(&mut self, end: session::End) {
        self.flush().await;
        let status = end_status(&end);
        self.send(end.last).await;
        self.out.send(Err(status)).await;
    }

    /// One decision to the device and telemetry.
    async fn send(&mut self, d: Decision) {
        let d = decision_to_pb(self.session.ctx(), d);
        self.svc.telemetry.decision(&d);
        self.out.send(Ok(d)).await;
    }

    /// One message from the device, into the session.
    fn on_message(&mut self, req: &pb::StreamRequest, received: Instant) {
        let msg = message_from_pb(req);
        #[cfg(test)]
        if let Message::Frames { seq, .. } = msg
            && self.svc.config.panic_at_seq == Some(seq)
        {
            panic!("injected panic in the stream task at seq {seq}");
        }
        // Samples, not messages: an empty frame keeps no claim on the device id alive.
        if self.session.samples_in(msg) > 0 {
            self.last_input_ms
                .store(self.svc.now_ms(), Ordering::Relaxed);
        }
        self.session.follow_profiles(&self.svc.controllers);
        self.session.on_message(msg, received);
        self.progress
            .last_seq
            .store(self.session.last_seq(), Ordering::Relaxed);
    }

    /// What the session put out: decisions to the device and telemetry, events to telemetry.
    /// (Nothing is allocated for it: the outputs move through a buffer kept across calls.)
    async fn flush(&mut self) {
        let mut outputs = std::mem::take(&mut self.outputs);
        outputs.extend(self.session.take_output());
        for o in outputs.drain(..) {
            match o {
                Output::Decision(d) => self.send(d).await,
                Output::Event(e) => self.event(e),
            }
        }
        self.outputs = outputs;
    }

    fn event(&self, e: session::Event) {
        let ctx = self.session.ctx();
        let t = &self.svc.telemetry;
        let extra = match e.kind {
            EventKind::Opened => {
                self.progress.version.store(e.version, Ordering::Relaxed);
                return t.stream_opened(&ctx.device_id, &ctx.model, e.version);
            }
            EventKind::Closed => return t.stream_closed(&ctx.device_id, &ctx.model, e.version),
            EventKind::Moved { from } => json!({ "from": from }),
            EventKind::Stays { to, ref reason } => json!({ "to": to, "reason": reason }),
            EventKind::Ended { ref reason } => json!({ "reason": reason }),
        };
        let mut v = json!({
            "kind": e.kind.name(),
            "device": ctx.device_id,
            "model": ctx.model,
            "version": e.version,
        });
        if let (Some(o), serde_json::Value::Object(x)) = (v.as_object_mut(), extra) {
            o.extend(x);
        }
        t.event(v);
    }
}
