//! The listeners' accept loop: connections per peer address and in total are bounded, TCP
//! options are set, and a failing `accept` (descriptors run out, say) backs off instead of
//! spinning.
//!
//! A connection past a limit is accepted and closed at once (left in the backlog it would hold a
//! kernel slot and make every later peer wait), counted in `exogate_limit_refusals_total` as
//! `connections` (the total) or `peer_connections` (one address), and logged at most once a
//! second ([`crate::logs`]). What a connection may buffer is bounded by HTTP/2 flow control (the
//! stream and connection windows of [`crate::server::ConnectionLimits`]), so a peer's buffered
//! bytes are bounded by its connections times the connection window.

use std::collections::HashMap;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use exogate_gate::sync::lock;
use futures::Stream;
use prometheus::IntCounterVec;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};

/// How many connections the accept loop lets in.
#[derive(Debug, Clone, Copy)]
pub struct AcceptLimits {
    /// Connections open at once, over all peers.
    pub max_connections: usize,
    /// Connections open at once from one peer address (a fleet behind one gateway shares it).
    pub max_per_peer: usize,
    /// TCP keepalive idle time (`None`: off).
    pub tcp_keepalive: Option<Duration>,
    /// Time from accept to the connection's first byte (its HTTP/2 preface, its TLS
    /// ClientHello, its HTTP/1 request line); a connection that sends nothing is closed.
    pub first_byte_timeout: Option<Duration>,
}

/// Longest backoff after a failed `accept`.
const MAX_BACKOFF: Duration = Duration::from_secs(1);

#[derive(Debug, Default)]
struct Counts {
    total: usize,
    per_peer: HashMap<IpAddr, usize>,
}

/// What is open (connections on a port, gate streams), in all and by peer address.
#[derive(Debug, Clone, Default)]
pub struct PeerCounts(Arc<Mutex<Counts>>);

/// The limit an [`PeerCounts::admit`] is past.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Past {
    Total,
    Peer,
}

impl PeerCounts {
    /// Open now, in all and from `peer`.
    pub fn open(&self, peer: IpAddr) -> (usize, usize) {
        let c = lock(&self.0);
        (c.total, c.per_peer.get(&peer).copied().unwrap_or(0))
    }

    /// A place for one more from `peer` within `max_total` and `max_per_peer`, or the limit
    /// it is past.
    pub fn admit(
        &self,
        peer: IpAddr,
        max_total: usize,
        max_per_peer: usize,
    ) -> Result<PeerSlot, Past> {
        let mut c = lock(&self.0);
        if c.total >= max_total {
            return Err(Past::Total);
        }
        let n = c.per_peer.entry(peer).or_insert(0);
        if *n >= max_per_peer {
            return Err(Past::Peer);
        }
        *n += 1;
        c.total += 1;
        Ok(PeerSlot {
            counts: self.clone(),
            peer,
        })
    }
}

/// A place in the counts, given back when it is dropped.
#[derive(Debug)]
pub struct PeerSlot {
    counts: PeerCounts,
    peer: IpAddr,
}

impl Drop for PeerSlot {
    fn drop(&mut self) {
        let mut c = lock(&self.counts.0);
        c.total = c.total.saturating_sub(1);
        if let Some(n) = c.per_peer.get_mut(&self.peer) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                c.per_peer.remove(&self.peer);
            }
        }
    }
}

/// An accepted TCP connection that holds its slot until it is dropped.
#[derive(Debug)]
pub struct Counted {
    io: TcpStream,
    _slot: PeerSlot,
    /// Until the first byte arrives: when the connection is closed if none has.
    first_byte: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Counted {
    pub fn peer_addr(&self) -> io::Result<SocketAddr> {
        self.io.peer_addr()
    }
}

impl AsyncRead for Counted {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let polled = Pin::new(&mut self.io).poll_read(cx, buf);
        if let Some(deadline) = self.first_byte.as_mut() {
            match &polled {
                Poll::Ready(Ok(())) if buf.filled().len() > before => self.first_byte = None,
                Poll::Ready(_) => {}
                Poll::Pending => {
                    if deadline.as_mut().poll(cx).is_ready() {
                        return Poll::Ready(Err(io::Error::new(
                            io::ErrorKind::TimedOut,
                            "no byte from the client within the handshake timeout",
                        )));
                    }
                }
            }
        }
        polled
    }
}

impl AsyncWrite for Counted {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl tonic::transport::server::Connected for Counted {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

/// The connections `listener` accepts within `limits` (see the module docs); it never ends
/// and never yields an error (a failed accept is logged and retried after a backoff).
pub fn incoming(
    listener: TcpListener,
    limits: AcceptLimits,
    connections: PeerCounts,
    refusals: IntCounterVec,
) -> impl Stream<Item = io::Result<Counted>> + Send + 'static {
    futures::stream::unfold(
        (listener, Duration::ZERO),
        move |(listener, mut backoff)| {
            let connections = connections.clone();
            let refusals = refusals.clone();
            async move {
                loop {
                    let (io, addr) = match listener.accept().await {
                        Ok(x) => x,
                        Err(e) => {
                            // EMFILE, ENFILE, ENOBUFS...: the error repeats until something
                            // closes; retrying at once would spin a core.
                            backoff = (backoff * 2).clamp(Duration::from_millis(5), MAX_BACKOFF);
                            crate::logs::refusal(
                                "accept",
                                format_args!(
                                    "accepting a connection failed ({e}); retrying in {backoff:?}"
                                ),
                            );
                            tokio::time::sleep(backoff).await;
                            continue;
                        }
                    };
                    backoff = Duration::ZERO;
                    let admitted =
                        connections.admit(addr.ip(), limits.max_connections, limits.max_per_peer);
                    match admitted {
                        Ok(slot) => {
                            configure(&io, &limits);
                            let first_byte = limits
                                .first_byte_timeout
                                .map(|t| Box::pin(tokio::time::sleep(t)));
                            let io = Counted {
                                io,
                                _slot: slot,
                                first_byte,
                            };
                            return Some((Ok(io), (listener, backoff)));
                        }
                        Err(past) => {
                            let limit = match past {
                                Past::Total => "connections",
                                Past::Peer => "peer_connections",
                            };
                            refusals.with_label_values(&[limit]).inc();
                            crate::logs::refusal(
                                limit,
                                format_args!(
                                    "connection from {addr} refused: {limit} at its limit \
                                     ({} in all, {} per peer)",
                                    limits.max_connections, limits.max_per_peer
                                ),
                            );
                            drop(io);
                        }
                    }
                }
            }
        },
    )
}

/// TCP_NODELAY (a decision is a small write that must leave at once; with Nagle it waits for
/// the device's next frame to carry the ACK, one period) and TCP keepalive.
fn configure(io: &TcpStream, limits: &AcceptLimits) {
    if let Err(e) = io.set_nodelay(true) {
        tracing::debug!(%e, "TCP_NODELAY");
    }
    if let Some(idle) = limits.tcp_keepalive {
        let ka = socket2::TcpKeepalive::new().with_time(idle);
        if let Err(e) = socket2::SockRef::from(io).set_tcp_keepalive(&ka) {
            tracing::debug!(%e, "TCP keepalive");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_count_per_peer_and_in_all_and_come_back_when_dropped() {
        let c = PeerCounts::default();
        let admit = |c: &PeerCounts, peer| c.admit(peer, 3, 2);
        let a = IpAddr::from([127, 0, 0, 2]);
        let b: IpAddr = IpAddr::from([127, 0, 0, 3]);
        let a1 = admit(&c, a).ok();
        let a2 = admit(&c, a).ok();
        assert!(a1.is_some() && a2.is_some());
        assert_eq!(admit(&c, a).err(), Some(Past::Peer));
        let b1 = admit(&c, b).ok();
        assert!(b1.is_some());
        assert_eq!(admit(&c, b).err(), Some(Past::Total));
        drop(a1);
        assert_eq!(c.open(a), (2, 1));
        assert!(admit(&c, b).is_ok(), "a closed connection frees its slot");
        drop((a2, b1));
        assert_eq!(c.open(b), (0, 0));
    }
}
