//! The client over mTLS against the real server, with a CA and certificates made at test time by
//! the openssl command line: the device streams with its certificate; a device id its certificate
//! does not name is refused for good (PERMISSION_DENIED, not retried); TLS settings with a
//! plaintext endpoint are a configuration error.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::*;
use exogate_client::{ClientError, ClientTls, GateClient};
use tonic::Code;

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("openssl runs");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// CA, a server certificate for localhost / 127.0.0.1 and a device certificate for `device`.
fn pki(dir: &Path, device: &str) {
    let ec = [
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
    ];
    let mut ca = vec!["req", "-x509"];
    ca.extend(ec);
    ca.extend([
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "1",
        "-subj",
        "/CN=test CA",
    ]);
    ca.extend(["-addext", "basicConstraints=critical,CA:TRUE"]);
    ca.extend(["-addext", "keyUsage=critical,keyCertSign,cRLSign"]);
    openssl(dir, &ca);
    for (name, cn, san, usage) in [
        (
            "server",
            "localhost",
            "DNS:localhost,IP:127.0.0.1".to_string(),
            "serverAuth",
        ),
        ("device", device, format!("DNS:{device}"), "clientAuth"),
    ] {
        std::fs::write(
            dir.join(format!("{name}.ext")),
            format!("subjectAltName={san}\nextendedKeyUsage={usage}\nbasicConstraints=CA:FALSE\n"),
        )
        .unwrap();
        let (key, csr, pem, ext) = (
            format!("{name}.key"),
            format!("{name}.csr"),
            format!("{name}.pem"),
            format!("{name}.ext"),
        );
        let subj = format!("/CN={cn}");
        let mut req = vec!["req"];
        req.extend(ec);
        req.extend(["-keyout", &key, "-out", &csr, "-subj", &subj]);
        openssl(dir, &req);
        openssl(
            dir,
            &[
                "x509",
                "-req",
                "-in",
                &csr,
                "-CA",
                "ca.pem",
                "-CAkey",
                "ca.key",
                "-CAcreateserial",
                "-out",
                &pem,
                "-days",
                "1",
                "-extfile",
                &ext,
            ],
        );
    }
}

fn tls_config(
    dir: &Path,
    addr: std::net::SocketAddr,
    device: &str,
) -> exogate_client::ClientConfig {
    let mut cfg = client_config(addr, 35);
    cfg.endpoints = vec![format!("https://127.0.0.1:{}", addr.port())];
    cfg.device_id = device.into();
    cfg.tls = Some(ClientTls {
        ca_pem: std::fs::read(dir.join("ca.pem")).unwrap(),
        identity: Some((
            std::fs::read(dir.join("device.pem")).unwrap(),
            std::fs::read(dir.join("device.key")).unwrap(),
        )),
        domain: Some("localhost".into()),
    });
    cfg
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_streams_over_mtls_and_a_foreign_device_id_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    pki(dir.path(), "exo-rust-tls");
    let files = exogate::tls::TlsFiles {
        cert: dir.path().join("server.pem"),
        key: dir.path().join("server.key"),
        client_ca: Some(dir.path().join("ca.pem")),
    };
    let server = start_server_with(any_port(), Some(files)).await;

    let client =
        GateClient::spawn(tls_config(dir.path(), server.grpc_addr, "exo-rust-tls")).unwrap();
    tokio::time::timeout(LONG, client.ready())
        .await
        .expect("stream opens in time")
        .expect("stream opens over mTLS");
    let mut rx = client.decisions();
    let pusher = Pusher::start(client.clone(), RATE, LONG);
    let d = next_matching(&mut rx, LONG, "server decision", |d| !d.reason.is_local()).await;
    assert_eq!(d.model, MODEL);
    pusher.stop();
    client.close();

    let other =
        GateClient::spawn(tls_config(dir.path(), server.grpc_addr, "exo-someone-else")).unwrap();
    let err = tokio::time::timeout(LONG, other.ready())
        .await
        .expect("answer in time")
        .expect_err("refused");
    let ClientError::Refused { code, message, .. } = &err else {
        panic!("{err:?}");
    };
    assert_eq!(*code, Code::PermissionDenied);
    assert!(message.contains("exo-rust-tls"), "{message}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(other.stats().connect_attempts, 1, "not retried");

    // TLS settings with a plaintext endpoint: refused before any connection.
    let mut cfg = tls_config(dir.path(), server.grpc_addr, "exo-rust-tls");
    cfg.endpoints = vec![format!("http://{}", server.grpc_addr)];
    assert!(matches!(
        GateClient::spawn(cfg),
        Err(ClientError::Config(_))
    ));
    server.stop().await.unwrap();
}
