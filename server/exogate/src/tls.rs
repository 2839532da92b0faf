//! TLS (rustls, ring provider) for the gRPC and HTTP ports, and device identity from client
//! certificates (mTLS).
//!
//! With `--tls-client-ca`, every gRPC client must present a certificate signed by that CA, and a
//! stream's `Open.device_id` must equal the certificate's subject common name or one of its
//! subject alternative names (DNS or URI); otherwise the stream is refused with
//! PERMISSION_DENIED. The HTTP port serves TLS with the same server certificate; its admin
//! routes are guarded by the bearer token (`crate::admin`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tonic::Request;

/// The PEM files of the server's TLS setup.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
    /// CA bundle for client certificates: set, it turns on mTLS for gRPC.
    pub client_ca: Option<PathBuf>,
}

fn read(path: &Path, what: &str) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read the {what} {}", path.display()))
}

impl TlsFiles {
    /// tonic's TLS configuration for the gRPC port.
    pub fn grpc(&self) -> anyhow::Result<tonic::transport::ServerTlsConfig> {
        let identity = tonic::transport::Identity::from_pem(
            read(&self.cert, "TLS certificate")?,
            read(&self.key, "TLS key")?,
        );
        let mut cfg = tonic::transport::ServerTlsConfig::new().identity(identity);
        if let Some(ca) = &self.client_ca {
            let pem = read(ca, "client CA bundle")?;
            // Fail at start, not at the first handshake, on a file with no certificate.
            let n = CertificateDer::pem_slice_iter(&pem)
                .filter_map(Result::ok)
                .count();
            anyhow::ensure!(n > 0, "{} holds no PEM certificate", ca.display());
            cfg = cfg
                .client_ca_root(tonic::transport::Certificate::from_pem(pem))
                .client_auth_optional(false);
        }
        Ok(cfg)
    }

    /// rustls configuration for the HTTP port (server certificate only).
    pub fn http(&self) -> anyhow::Result<Arc<rustls::ServerConfig>> {
        let certs: Vec<CertificateDer<'static>> =
            CertificateDer::pem_slice_iter(&read(&self.cert, "TLS certificate")?)
                .collect::<Result<_, _>>()
                .with_context(|| {
                    format!("{} is not a PEM certificate chain", self.cert.display())
                })?;
        anyhow::ensure!(
            !certs.is_empty(),
            "{} holds no PEM certificate",
            self.cert.display()
        );
        let key = PrivateKeyDer::from_pem_slice(&read(&self.key, "TLS key")?)
            .with_context(|| format!("{} is not a PEM private key", self.key.display()))?;
        // ring, not aws-lc-rs: it builds with only a C compiler (no cmake, no NASM) on every
        // target exogate runs on, Jetson included; tonic uses the same provider (`tls-ring`).
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let mut cfg = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
            .with_safe_default_protocol_versions()
            .context("TLS protocol versions")?
            .with_no_client_auth()
            .with_single_cert(certs, key)
            .context("the TLS certificate and key do not match")?;
        cfg.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
        Ok(Arc::new(cfg))
    }
}

/// The names a client certificate proves: subject common name and alternative names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerIdentity {
    pub names: Vec<String>,
}

impl PeerIdentity {
    /// The identity of the request's TLS client certificate, if it presented one.
    pub fn of<T>(req: &Request<T>) -> Option<Self> {
        let certs = req.peer_certs()?;
        Self::from_der(certs.first()?.as_ref())
    }

    /// Names from a DER certificate.
    pub fn from_der(der: &[u8]) -> Option<Self> {
        let (_, cert) = x509_parser::parse_x509_certificate(der).ok()?;
        let mut names: Vec<String> = cert
            .subject()
            .iter_common_name()
            .filter_map(|cn| cn.as_str().ok().map(str::to_string))
            .collect();
        if let Ok(Some(san)) = cert.subject_alternative_name() {
            for n in &san.value.general_names {
                match n {
                    x509_parser::extensions::GeneralName::DNSName(s)
                    | x509_parser::extensions::GeneralName::URI(s) => names.push(s.to_string()),
                    _ => {}
                }
            }
        }
        Some(Self { names })
    }

    pub fn matches(&self, device_id: &str) -> bool {
        !device_id.is_empty() && self.names.iter().any(|n| n == device_id)
    }

    pub fn describe(&self) -> String {
        if self.names.is_empty() {
            "a certificate without a common name or alternative name".into()
        } else {
            format!("certificate names {:?}", self.names)
        }
    }
}
