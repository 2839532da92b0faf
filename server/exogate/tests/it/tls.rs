//! TLS and mTLS against the real server, with a CA and certificates generated at test time
//! (rcgen): TLS streams work, a plaintext client is refused, with a client CA each device proves
//! its identity and a device id that does not match its certificate is refused; HTTPS serves the
//! probes (checked with curl).

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use exogate::tls::TlsFiles;
use exogate_proto::v1 as pb;
use exogate_testkit::*;
use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

struct Pki {
    dir: tempfile::TempDir,
    ca_pem: String,
    issuer: Issuer<'static, KeyPair>,
}

impl Pki {
    fn new() -> Self {
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        params
            .distinguished_name
            .push(DnType::CommonName, "exogate test CA");
        let key = KeyPair::generate().unwrap();
        let cert = params.self_signed(&key).unwrap();
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("ca.pem"), cert.pem()).unwrap();
        Self {
            dir,
            ca_pem: cert.pem(),
            issuer: Issuer::new(params, key),
        }
    }

    /// A certificate for `names` (common name = the first), signed by the CA; (cert, key) PEM.
    fn issue(&self, names: &[&str], file: &str) -> (PathBuf, PathBuf, String, String) {
        let mut params =
            CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>())
                .unwrap();
        params.distinguished_name.push(DnType::CommonName, names[0]);
        let key = KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        let c = self.dir.path().join(format!("{file}.pem"));
        let k = self.dir.path().join(format!("{file}.key"));
        std::fs::write(&c, cert.pem()).unwrap();
        std::fs::write(&k, key.serialize_pem()).unwrap();
        (c, k, cert.pem(), key.serialize_pem())
    }

    fn ca_path(&self) -> PathBuf {
        self.dir.path().join("ca.pem")
    }
}

fn tls_config(repo: &Path, pki: &Pki, mtls: bool) -> exogate::ServerConfig {
    let (cert, key, _, _) = pki.issue(&["localhost", "127.0.0.1"], "server");
    let mut cfg = config(repo);
    cfg.tls = Some(TlsFiles {
        cert,
        key,
        client_ca: mtls.then(|| pki.ca_path()),
    });
    cfg
}

async fn tls_channel(
    server: &exogate::server::RunningServer,
    pki: &Pki,
    client: Option<(&str, &str)>,
) -> Result<Channel, tonic::transport::Error> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&pki.ca_pem))
        .domain_name("localhost");
    if let Some((cert, key)) = client {
        tls = tls.identity(Identity::from_pem(cert, key));
    }
    Channel::from_shared(format!("https://127.0.0.1:{}", server.grpc_addr.port()))
        .unwrap()
        .tls_config(tls)?
        .connect()
        .await
}

fn open_device(device: &str) -> pb::StreamRequest {
    let mut m = open_msg(MODEL, channels(), 175.0, 25);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
        o.device_id = device.into();
    }
    m
}

/// Opens a stream for `device` on `channel`, sends one window of frames; the first decision or
/// the RPC's status.
async fn first_decision(channel: Channel, device: &str) -> Result<pb::Decision, tonic::Status> {
    let mut c = pb::gate_client::GateClient::new(channel);
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tx.send(open_device(device)).await.unwrap();
    tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    let mut s = c.stream(ReceiverStream::new(rx)).await?.into_inner();
    let d = s.message().await?;
    Ok(d.expect("a decision"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_streams_work_and_plaintext_clients_are_refused() {
    let pki = Pki::new();
    let server = start(tls_config(&repository(), &pki, false)).await;
    let ch = tls_channel(&server, &pki, None).await.unwrap();
    let d = first_decision(ch, "exo-tls").await.unwrap();
    assert_eq!(d.device_id, "exo-tls");

    // Plaintext HTTP/2 to the TLS port: no stream opens.
    let plain = async {
        let mut c =
            pb::gate_client::GateClient::connect(format!("http://{}", server.grpc_addr)).await?;
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(open_device("exo-plain")).await.unwrap();
        c.stream(ReceiverStream::new(rx)).await?;
        Ok::<_, Box<dyn std::error::Error>>(())
    };
    let r = tokio::time::timeout(std::time::Duration::from_secs(20), plain)
        .await
        .expect("the refusal is prompt");
    assert!(r.is_err(), "a plaintext client must not get a stream");

    // HTTPS on the HTTP port, checked by curl against the test CA.
    let port = server.http_addr.port();
    let out = std::process::Command::new("curl")
        .args([
            "-sS",
            "--max-time",
            "10",
            "--cacert",
            pki.ca_path().to_str().unwrap(),
            "--resolve",
            &format!("localhost:{port}:127.0.0.1"),
            &format!("https://localhost:{port}/live"),
        ])
        .output()
        .expect("curl runs");
    assert!(
        out.status.success() && String::from_utf8_lossy(&out.stdout).contains("ok"),
        "curl https /live: {:?} {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let out = std::process::Command::new("curl")
        .args([
            "-sS",
            "--max-time",
            "10",
            &format!("http://127.0.0.1:{port}/live"),
        ])
        .output()
        .expect("curl runs");
    assert!(
        !String::from_utf8_lossy(&out.stdout).contains("ok"),
        "plaintext HTTP to the TLS port is refused"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_mtls_each_device_proves_its_id_and_a_mismatch_is_refused() {
    let pki = Pki::new();
    let server = start(tls_config(&repository(), &pki, true)).await;
    let (_, _, cert, key) = pki.issue(&["exo-7"], "exo-7");

    let ch = tls_channel(&server, &pki, Some((&cert, &key)))
        .await
        .unwrap();
    let d = first_decision(ch.clone(), "exo-7").await.unwrap();
    assert_eq!(d.device_id, "exo-7");

    let err = first_decision(ch, "exo-8").await.unwrap_err();
    assert_eq!(err.code(), Code::PermissionDenied, "{err}");
    assert!(err.message().contains("exo-7"), "{}", err.message());

    // Without a client certificate the handshake (or the first call) fails.
    let refused = match tls_channel(&server, &pki, None).await {
        Err(_) => true,
        Ok(ch) => first_decision(ch, "exo-7").await.is_err(),
    };
    assert!(refused, "a client without a certificate must not stream");

    // A certificate from another CA is refused too.
    let other = Pki::new();
    let (_, _, cert, key) = other.issue(&["exo-7"], "rogue");
    let refused = match tls_channel(&server, &pki, Some((&cert, &key))).await {
        Err(_) => true,
        Ok(ch) => first_decision(ch, "exo-7").await.is_err(),
    };
    assert!(refused, "a certificate from an unknown CA must not stream");
    server.stop().await.unwrap();
}

/// Seconds until `addr` closes a connection that sent `sent` and then nothing (`None`: still
/// open after `within`).
async fn closed_after(
    addr: std::net::SocketAddr,
    sent: &[u8],
    within: std::time::Duration,
) -> Option<f64> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(sent).await.unwrap();
    let t0 = std::time::Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(within.saturating_sub(t0.elapsed()), tcp.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return Some(t0.elapsed().as_secs_f64()),
            Ok(Ok(_)) => {}
            Err(_) => return None,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_handshake_that_never_finishes_is_closed_on_both_ports() {
    let pki = Pki::new();
    let mut cfg = tls_config(&repository(), &pki, true);
    cfg.limits.tls_handshake_timeout = std::time::Duration::from_secs(1);
    let server = start(cfg).await;
    // A client that connects and sends nothing, or the first bytes of a ClientHello only.
    for addr in [server.grpc_addr, server.http_addr] {
        for sent in [&b""[..], &[0x16, 0x03, 0x01, 0x02, 0x00][..]] {
            let t = closed_after(addr, sent, std::time::Duration::from_secs(8)).await;
            assert!(
                t.is_some_and(|t| (0.9..4.0).contains(&t)),
                "{addr} after {sent:?}: closed after {t:?} s"
            );
        }
    }
    // A real client still gets through.
    let (_, _, cert, key) = pki.issue(&["exo-tls"], "exo-tls");
    let channel = tls_channel(&server, &pki, Some((&cert, &key)))
        .await
        .unwrap();
    first_decision(channel, "exo-tls").await.unwrap();
    server.stop().await.unwrap();
}
