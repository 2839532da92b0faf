//! What the client connects to, what it declares in `Open`, and its timing.

use std::time::Duration;

use crate::error::ClientError;

/// Configuration of one device's gate stream. Build with [`ClientConfig::new`] and adjust fields.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientConfig {
    /// The gate servers of the fleet, e.g. `["http://127.0.0.1:50051"]`, or one address per box
    /// (`http://exogate-0.exogate-headless.exogate.svc:50051`, ...). The device streams to one box
    /// at a time: its home box, chosen by a stable hash of `device_id` over this list
    /// ([`crate::rendezvous_order`]), and on a lost stream or a refusal that retrying elsewhere
    /// can fix (UNAVAILABLE, RESOURCE_EXHAUSTED, ...) the next box of its order. The order of the
    /// list does not matter; at least one.
    pub endpoints: Vec<String>,
    /// The device's identity, echoed in every decision.
    pub device_id: String,
    /// Model name, e.g. `ensemble-gait-phase`.
    pub model: String,
    /// Model version; 0 = the model's default version.
    pub version: u32,
    /// Channel names in the order of the samples pushed; must equal the model's.
    pub channels: Vec<String>,
    /// The device's sample rate (Hz); must equal the model's.
    pub sample_rate_hz: f64,
    /// Samples between two evaluated windows (0 is treated as 1).
    pub hop: u32,
    /// The torque profile the server's controller assists with (`name` or `name@version`;
    /// empty: no controller, decisions carry no command).
    pub profile: String,
    /// Watchdog deadline: from the moment the last sample of a window is pushed until its decision
    /// must have arrived. `None` = one control period (`hop / sample_rate_hz`).
    pub deadline: Option<Duration>,
    /// Reconnect when an open stream has sent samples but received no decision for this long
    /// (a silent server or a half-open connection). Must exceed the server's warm-up (one window).
    /// Zero: never.
    pub silence_timeout: Duration,
    /// Capacity of the push queue, in `push_samples` calls; a push into a full queue is dropped.
    pub queue_capacity: usize,
    /// Most samples coalesced into one `Frames` message when the sender is behind.
    pub max_frame_samples: usize,
    /// Limit for connecting and for the server to accept the stream.
    pub connect_timeout: Duration,
    /// Reconnection delays.
    pub backoff: Backoff,
    /// Decisions buffered per [`crate::Decisions`] subscriber before the slowest loses the oldest.
    pub decision_buffer: usize,
    /// TLS to the server (an `https://` endpoint); with a device certificate, mTLS: the server
    /// then checks that the certificate names `device_id`.
    pub tls: Option<ClientTls>,
    /// This device's token for a server started with `--device-tokens`: sent as the metadata
    /// [`DEVICE_TOKEN_METADATA_KEY`] on every stream open, reconnections included. Set it with
    /// [`ClientConfig::device_token`]; it is never logged and `Debug` shows only whether it is
    /// set.
    pub(crate) device_token: Option<DeviceToken>,
}

/// The gRPC metadata key a device's token travels in (the server's
/// `exogate::device_tokens::METADATA_KEY`).
pub const DEVICE_TOKEN_METADATA_KEY: &str = "x-exogate-device-token";

/// A device token: a bearer secret, shown by `Debug` as `<redacted>`.
#[derive(Clone, PartialEq, Eq)]
pub(crate) struct DeviceToken(String);

impl std::fmt::Debug for DeviceToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("<redacted>")
    }
}

impl DeviceToken {
    /// The metadata value, marked sensitive (HTTP/2 does not index it; `Debug` hides it).
    pub(crate) fn metadata(
        &self,
    ) -> Result<tonic::metadata::MetadataValue<tonic::metadata::Ascii>, ClientError> {
        // gRPC ASCII metadata: printable ASCII; HTTP/2 peers strip spaces at the ends, which
        // would change the token's hash on the server.
        let t = &self.0;
        let printable = t.bytes().all(|b| (0x20..=0x7e).contains(&b));
        if t.is_empty() || !printable || t.trim() != t {
            return Err(ClientError::Config(
                "the device token must be non-empty printable ASCII without spaces at its ends"
                    .into(),
            ));
        }
        let mut v = tonic::metadata::MetadataValue::try_from(t.as_str()).map_err(|_| {
            ClientError::Config("the device token is not a valid metadata value".into())
        })?;
        v.set_sensitive(true);
        Ok(v)
    }
}

/// TLS settings of a device: PEM bytes, never logged.
#[derive(Clone, PartialEq, Eq)]
pub struct ClientTls {
    /// CA bundle that signed the server's certificate.
    pub ca_pem: Vec<u8>,
    /// This device's certificate chain and private key (mTLS).
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// Name to check in the server's certificate (default: the endpoint's host).
    pub domain: Option<String>,
}

impl std::fmt::Debug for ClientTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientTls")
            .field("ca_pem", &format_args!("{} bytes", self.ca_pem.len()))
            .field("identity", &self.identity.as_ref().map(|_| "<set>"))
            .field("domain", &self.domain)
            .finish()
    }
}

impl ClientTls {
    pub(crate) fn tonic(&self) -> tonic::transport::ClientTlsConfig {
        let mut t = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(&self.ca_pem));
        if let Some((cert, key)) = &self.identity {
            t = t.identity(tonic::transport::Identity::from_pem(cert, key));
        }
        if let Some(d) = &self.domain {
            t = t.domain_name(d.clone());
        }
        t
    }
}

impl ClientConfig {
    /// A configuration for one server with the defaults: hop 1, default version, deadline of one
    /// control period.
    pub fn new(
        endpoint: impl Into<String>,
        device_id: impl Into<String>,
        model: impl Into<String>,
        channels: Vec<String>,
        sample_rate_hz: f64,
    ) -> Self {
        Self::fleet(
            [endpoint.into()],
            device_id,
            model,
            channels,
            sample_rate_hz,
        )
    }

    /// A configuration for a fleet of servers (see [`ClientConfig::endpoints`]) with the
    /// defaults of [`ClientConfig::new`].
    pub fn fleet<I, S>(
        endpoints: I,
        device_id: impl Into<String>,
        model: impl Into<String>,
        channels: Vec<String>,
        sample_rate_hz: f64,
    ) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        Self {
            endpoints: endpoints.into_iter().map(Into::into).collect(),
            device_id: device_id.into(),
            model: model.into(),
            version: 0,
            channels,
            sample_rate_hz,
            hop: 1,
            profile: String::new(),
            deadline: None,
            silence_timeout: Duration::from_secs(5),
            queue_capacity: 1024,
            max_frame_samples: 256,
            connect_timeout: Duration::from_secs(3),
            backoff: Backoff::default(),
            decision_buffer: 1024,
            tls: None,
            device_token: None,
        }
    }

    /// Sends `token` as this device's token ([`DEVICE_TOKEN_METADATA_KEY`]) on every stream open,
    /// for a server started with `--device-tokens`. The server refuses a stream without it
    /// (UNAUTHENTICATED) or with a token that is not `device_id`'s (PERMISSION_DENIED); both are
    /// permanent refusals. A token travels in the clear without TLS: use an `https://` endpoint.
    #[must_use]
    pub fn device_token(mut self, token: impl Into<String>) -> Self {
        self.device_token = Some(DeviceToken(token.into()));
        self
    }

    /// This device's order over [`endpoints`](Self::endpoints): its home box first, then the
    /// boxes it fails over to (see [`crate::rendezvous_order`]).
    pub fn server_order(&self) -> Vec<&str> {
        crate::fleet::rendezvous_order(&self.device_id, &self.endpoints)
            .into_iter()
            .map(|i| self.endpoints[i].as_str())
            .collect()
    }

    /// Whether a device token is set.
    pub fn has_device_token(&self) -> bool {
        self.device_token.is_some()
    }

    /// Samples between two evaluated windows (at least 1).
    pub fn hop(&self) -> u32 {
        self.hop.max(1)
    }

    /// One control period: the time between two evaluated windows, `hop / sample_rate_hz`.
    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(f64::from(self.hop()) / self.sample_rate_hz)
    }

    /// The watchdog deadline in effect.
    pub fn deadline(&self) -> Duration {
        self.deadline.unwrap_or_else(|| self.period())
    }

    pub(crate) fn validate(&self) -> Result<(), ClientError> {
        let bad = |m: String| Err(ClientError::Config(m));
        if self.device_id.trim().is_empty() {
            return bad("device_id is empty".into());
        }
        if self.model.trim().is_empty() {
            return bad("model is empty".into());
        }
        if self.channels.is_empty() {
            return bad("no channels".into());
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return bad(format!(
                "sample rate {} Hz is not positive",
                self.sample_rate_hz
            ));
        }
        if self.deadline() < Duration::from_micros(100) {
            return bad(format!("deadline {:?} is below 100 us", self.deadline()));
        }
        if self.queue_capacity == 0 || self.max_frame_samples == 0 || self.decision_buffer == 0 {
            return bad("queue_capacity, max_frame_samples and decision_buffer must be > 0".into());
        }
        if self.endpoints.is_empty() {
            return bad("no endpoints".into());
        }
        let mut keys = std::collections::HashSet::new();
        for e in &self.endpoints {
            if let Err(err) = tonic::transport::Endpoint::from_shared(e.clone()) {
                return bad(format!("endpoint {e:?}: {err}"));
            }
            if self.tls.is_some() && !e.starts_with("https://") {
                return bad(format!(
                    "TLS is configured but the endpoint {e:?} is not https://"
                ));
            }
            if !keys.insert(crate::fleet::endpoint_key(e)) {
                return bad(format!("endpoint {e:?} is listed twice"));
            }
        }
        if let Some(t) = &self.device_token {
            t.metadata()?;
        }
        self.backoff.validate()
    }
}

/// Exponential backoff between reconnection attempts: `initial * multiplier^n`, capped at `max`,
/// optionally with jitter (a uniform draw in `[d/2, d]`, so that a fleet does not reconnect in
/// lockstep). Without jitter the delays are deterministic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
    pub multiplier: f64,
    pub jitter: bool,
    /// Consecutive failed attempts after which the client gives up; `None` = never.
    pub max_retries: Option<u32>,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            initial: Duration::from_millis(50),
            max: Duration::from_secs(2),
            multiplier: 2.0,
            jitter: true,
            max_retries: None,
        }
    }
}

impl Backoff {
    /// Deterministic backoff (no jitter), for tests and reproducible runs.
    pub fn deterministic(initial: Duration, max: Duration) -> Self {
        Self {
            initial,
            max,
            jitter: false,
            ..Self::default()
        }
    }

    /// The delay before retry number `attempt` (0 = the first retry). `rng` is the jitter state.
    pub fn delay(&self, attempt: u32, rng: &mut u64) -> Duration {
        let exp = self.multiplier.powi(attempt.min(64) as i32);
        let base = (self.initial.as_secs_f64() * exp).min(self.max.as_secs_f64());
        let d = if self.jitter {
            base * (0.5 + 0.5 * unit(rng))
        } else {
            base
        };
        Duration::from_secs_f64(d.max(0.0))
    }

    fn validate(&self) -> Result<(), ClientError> {
        if !(self.multiplier.is_finite() && self.multiplier >= 1.0) || self.initial > self.max {
            return Err(ClientError::Config(format!(
                "backoff: need multiplier >= 1 and initial <= max, got {self:?}"
            )));
        }
        Ok(())
    }
}

/// A uniform draw in `[0, 1)` from a splitmix64 state.
fn unit(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_backoff_doubles_up_to_the_cap() {
        let b = Backoff::deterministic(Duration::from_millis(10), Duration::from_millis(100));
        let mut rng = 0;
        let d: Vec<u128> = (0..7).map(|a| b.delay(a, &mut rng).as_millis()).collect();
        assert_eq!(d, vec![10, 20, 40, 80, 100, 100, 100]);
        assert_eq!(b.delay(u32::MAX, &mut rng), Duration::from_millis(100));
    }

    #[test]
    fn jitter_stays_within_half_to_full_delay() {
        let b = Backoff::default();
        let mut rng = 42;
        for a in 0..20 {
            let full = Backoff { jitter: false, ..b }.delay(a, &mut rng);
            let d = b.delay(a, &mut rng);
            assert!(d <= full && d >= full / 2, "attempt {a}: {d:?} vs {full:?}");
        }
    }

    #[test]
    fn default_deadline_is_one_control_period() {
        let mut c = ClientConfig::new("http://127.0.0.1:1", "d", "m", vec!["a".into()], 175.0);
        c.hop = 35;
        assert_eq!(c.deadline(), Duration::from_millis(200));
        c.hop = 0;
        assert_eq!(c.hop(), 1);
        c.deadline = Some(Duration::from_millis(7));
        assert_eq!(c.deadline(), Duration::from_millis(7));
        assert!(c.validate().is_ok());
        c.endpoints = vec!["not a uri".into()];
        assert!(matches!(c.validate(), Err(ClientError::Config(_))));
        c.endpoints = vec![];
        assert!(matches!(c.validate(), Err(ClientError::Config(_))));
        c.endpoints = vec!["http://127.0.0.1:1".into(), "http://127.0.0.1:1/".into()];
        assert!(matches!(c.validate(), Err(ClientError::Config(m)) if m.contains("twice")));
        c.endpoints = vec!["http://127.0.0.1:1".into(), "http://127.0.0.1:2".into()];
        assert!(c.validate().is_ok());
        c.tls = Some(ClientTls {
            ca_pem: Vec::new(),
            identity: None,
            domain: None,
        });
        assert!(matches!(c.validate(), Err(ClientError::Config(m)) if m.contains("https")));
    }

    #[test]
    fn a_device_token_is_validated_and_never_shown() {
        let base = ClientConfig::new("http://127.0.0.1:1", "d", "m", vec!["a".into()], 175.0);
        assert!(!base.has_device_token());
        let c = base.clone().device_token("s3cr3t-t0ken");
        assert!(c.has_device_token());
        assert!(c.validate().is_ok());
        let shown = format!("{c:?} {c:#?}");
        assert!(!shown.contains("s3cr3t-t0ken"), "{shown}");
        assert!(shown.contains("<redacted>"), "{shown}");
        let m = c
            .device_token
            .as_ref()
            .and_then(|t| t.metadata().ok())
            .expect("a valid token");
        assert!(m.is_sensitive());
        assert_eq!(m.to_str().ok(), Some("s3cr3t-t0ken"));
        assert!(!format!("{m:?}").contains("s3cr3t"));
        for bad in ["", "line\nbreak", "tab\tinside", "caf\u{e9}", " padded"] {
            let e = base.clone().device_token(bad).validate();
            match e {
                Err(ClientError::Config(msg)) => {
                    assert!(bad.is_empty() || !msg.contains(bad), "{msg}")
                }
                other => panic!("{bad:?}: {other:?}"),
            }
        }
    }
}
