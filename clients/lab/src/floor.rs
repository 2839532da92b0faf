//! The transport floor: a `Gate` server that answers every sample with a decision the shape of
//! exogate's and runs no model, gate or intake. Put under the bench's load, its CPU per decision
//! is what a connection per device costs before exogate does any work of its own: HTTP/2, tonic,
//! tokio and the kernel's TCP on loopback. Held against exogate's CPU per decision at the same
//! level, it splits the server's cost into the transport, the model and the rest.
//!
//! Two shapes, as exogate's stream path could be built:
//! - `direct`: the response stream is the inbound stream mapped (the fewest tasks tonic allows:
//!   hyper's connection task and the stream's own);
//! - `task`: a spawned task reads the inbound stream and sends decisions through a bounded
//!   channel that the response stream drains (exogate's shape: one more task and a channel hop
//!   per decision).

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Instant;

use anyhow::Context as _;
use exogate_proto::v1 as pb;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

/// How the floor server answers a stream (see the module's text).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Shape {
    Direct,
    Task,
}

/// The samples a window holds at 175 Hz: the first decision comes at sample `WINDOW - 1`.
const WINDOW: u64 = 175;

#[derive(Clone)]
struct Floor {
    shape: Shape,
}

/// One stream's answers: its identity (echoed in every decision, as exogate does) and the
/// decisions due but not yet sent, with when their sample came (the decision's server latency).
struct Answers {
    device_id: String,
    model: String,
    group: String,
    hop: u64,
    due: VecDeque<(u64, Instant)>,
}

impl Answers {
    fn new(open: &pb::Open) -> Self {
        Self {
            device_id: open.device_id.clone(),
            model: open.model.clone(),
            group: "default".into(),
            hop: u64::from(open.hop.max(1)),
            due: VecDeque::new(),
        }
    }

    /// Queues the decisions `frames` completes: one every `hop` samples once a window is full.
    fn take(&mut self, frames: &pb::Frames, channels: usize) {
        let n = (frames.samples.len() / channels.max(1)) as u64;
        let now = Instant::now();
        for seq in frames.seq..frames.seq + n {
            if seq + 1 >= WINDOW && (seq + 1 - WINDOW).is_multiple_of(self.hop) {
                self.due.push_back((seq, now));
            }
        }
    }

    fn decision(&self, (seq, came): (u64, Instant)) -> pb::Decision {
        pb::Decision {
            seq,
            device_id: self.device_id.clone(),
            model: self.model.clone(),
            version: 1,
            score: Some(0.01),
            filtered_score: Some(0.01),
            threshold: 0.1,
            p_ood: Some(0.02),
            assist: true,
            torque_scale: 1.0,
            reason: pb::Reason::InDistribution as i32,
            server_latency_us: came.elapsed().as_micros() as u64,
            detail: String::new(),
            group: self.group.clone(),
            shadows: Vec::new(),
            command: None,
        }
    }
}

/// Reads the stream's `Open`: its identity and channel count.
async fn open(inbound: &mut Streaming<pb::StreamRequest>) -> Result<(Answers, usize), Status> {
    match inbound.message().await? {
        Some(pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Open(o)),
        }) => {
            let channels = o.channels.len();
            Ok((Answers::new(&o), channels))
        }
        _ => Err(Status::invalid_argument("the first message must be open")),
    }
}

/// The `direct` shape: the inbound stream, polled by the response stream itself.
struct Direct {
    inbound: Streaming<pb::StreamRequest>,
    answers: Answers,
    channels: usize,
}

impl Stream for Direct {
    type Item = Result<pb::Decision, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        loop {
            if let Some(due) = this.answers.due.pop_front() {
                return Poll::Ready(Some(Ok(this.answers.decision(due))));
            }
            match Pin::new(&mut this.inbound).poll_next(cx) {
                Poll::Ready(Some(Ok(pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Frames(f)),
                }))) => this.answers.take(&f, this.channels),
                Poll::Ready(Some(Ok(_))) => {}
                Poll::Ready(Some(Err(e))) => return Poll::Ready(Some(Err(e))),
                Poll::Ready(None) => return Poll::Ready(None),
                Poll::Pending => return Poll::Pending,
            }
        }
    }
}

type Decisions = Pin<Box<dyn Stream<Item = Result<pb::Decision, Status>> + Send>>;

#[tonic::async_trait]
impl pb::gate_server::Gate for Floor {
    type StreamStream = Decisions;

    async fn stream(
        &self,
        request: Request<Streaming<pb::StreamRequest>>,
    ) -> Result<Response<Self::StreamStream>, Status> {
        let mut inbound = request.into_inner();
        let (answers, channels) = open(&mut inbound).await?;
        match self.shape {
            Shape::Direct => Ok(Response::new(Box::pin(Direct {
                inbound,
                answers,
                channels,
            }))),
            Shape::Task => {
                let (tx, rx) = tokio::sync::mpsc::channel(64);
                tokio::spawn(async move {
                    let mut answers = answers;
                    while let Ok(Some(req)) = inbound.message().await {
                        if let Some(pb::stream_request::Msg::Frames(f)) = req.msg {
                            answers.take(&f, channels);
                        }
                        while let Some(due) = answers.due.pop_front() {
                            if tx.send(Ok(answers.decision(due))).await.is_err() {
                                return;
                            }
                        }
                    }
                });
                Ok(Response::new(Box::pin(
                    tokio_stream::wrappers::ReceiverStream::new(rx),
                )))
            }
        }
    }

    async fn score(
        &self,
        _request: Request<pb::ScoreRequest>,
    ) -> Result<Response<pb::ScoreResponse>, Status> {
        Err(Status::unimplemented(
            "the transport floor answers streams only",
        ))
    }
}

/// Serves the floor on `addr` with exogate's transport settings (its own code:
/// [`ConnectionLimits::grpc_server`](exogate::server::ConnectionLimits::grpc_server) and
/// `grpc_incoming`: TCP_NODELAY, keepalives, per-connection stream limit, connection limits) until the process ends; prints `grpc listening on ADDR` once
/// bound, as `exogate serve` does, so the bench starts it the same way.
pub async fn serve(addr: SocketAddr, shape: Shape) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("cannot bind {addr}"))?;
    let bound = listener.local_addr()?;
    let limits = exogate::server::ConnectionLimits::default();
    println!("grpc listening on {bound}");
    limits
        .grpc_server()
        .add_service(pb::gate_server::GateServer::new(Floor { shape }))
        .serve_with_incoming(limits.grpc_incoming(listener))
        .await
        .context("the floor server failed")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn answers(hop: u32) -> Answers {
        Answers::new(&pb::Open {
            device_id: "d".into(),
            model: "m".into(),
            hop,
            ..Default::default()
        })
    }

    fn frames(seq: u64, n: usize) -> pb::Frames {
        pb::Frames {
            seq,
            samples: vec![0.0; n * 2],
        }
    }

    fn due(a: &Answers) -> Vec<u64> {
        a.due.iter().map(|&(s, _)| s).collect()
    }

    #[test]
    fn the_floor_answers_as_exogate_does_once_a_window_is_full_then_every_hop() {
        let mut a = answers(1);
        a.take(&frames(0, 174), 2);
        assert!(a.due.is_empty(), "no decision before the window is full");
        a.take(&frames(174, 3), 2);
        assert_eq!(due(&a), [174, 175, 176]);
        let mut a = answers(5);
        a.take(&frames(170, 20), 2);
        assert_eq!(due(&a), [174, 179, 184, 189]);
        let d = a.decision(a.due[0]);
        assert_eq!(
            (d.seq, d.device_id.as_str(), d.model.as_str()),
            (174, "d", "m")
        );
    }
}
