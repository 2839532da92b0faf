//! Per-device tokens against the real server started with a token file (`--device-tokens`,
//! `<device_id> <sha256 hex>` lines, written to a tempdir with the `sha256sum` command as
//! docs/DEPLOY.md does): the right token streams decisions, also after a reconnection; no token is
//! refused for good with UNAUTHENTICATED, another device's token with PERMISSION_DENIED (neither
//! retried); the token never shows in the client's `Debug` output or its errors.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;
use exogate_client::{ClientConfig, ClientError, Connection, GateClient, Reason};
use tonic::Code;

const TOKEN_A: &str = "9f2c1e7a-device-a-token-0001";
const TOKEN_B: &str = "4b8d0c33-device-b-token-0002";

/// The server's token file for exo-tok-a and exo-tok-b.
fn token_file(dir: &Path) -> PathBuf {
    let path = dir.join("device-tokens.sha256");
    std::fs::write(
        &path,
        format!(
            "# test fleet\nexo-tok-a {}\nexo-tok-b {}\n",
            sha256_hex(TOKEN_A),
            sha256_hex(TOKEN_B)
        ),
    )
    .unwrap();
    path
}

fn config(addr: std::net::SocketAddr, device: &str) -> ClientConfig {
    let mut cfg = client_config(addr, 35);
    cfg.device_id = device.into();
    cfg
}

/// The client's refusal, once it has stopped.
async fn refusal(client: &GateClient) -> (Code, String, ClientError) {
    let err = tokio::time::timeout(LONG, client.ready())
        .await
        .expect("answer in time")
        .expect_err("refused");
    let ClientError::Refused { code, message, .. } = &err else {
        panic!("{err:?}");
    };
    (*code, message.clone(), err.clone())
}

#[test]
fn the_metadata_key_is_the_servers() {
    assert_eq!(
        exogate_client::DEVICE_TOKEN_METADATA_KEY,
        exogate::device_tokens::METADATA_KEY
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_streams_with_its_token_also_after_a_reconnection() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = token_file(dir.path());
    let server = start_server_full(any_port(), None, Some(tokens.clone())).await;
    let addr = server.grpc_addr;

    let cfg = config(addr, "exo-tok-a").device_token(TOKEN_A);
    let shown = format!("{cfg:?}\n{cfg:#?}");
    assert!(
        !shown.contains(TOKEN_A),
        "the config shows the token: {shown}"
    );
    assert!(shown.contains("<redacted>"), "{shown}");
    let client = GateClient::spawn(cfg).unwrap();
    let mut rx = client.decisions();
    tokio::time::timeout(LONG, client.ready())
        .await
        .expect("stream opens in time")
        .expect("stream opens with the device's token");
    let pusher = Pusher::start(client.clone(), RATE, Duration::from_secs(300));
    let before = next_matching(&mut rx, LONG, "server decision on stream 1", |d| {
        !d.reason.is_local()
    })
    .await;
    assert_eq!(before.model, MODEL);
    assert_eq!(before.stream, 1);

    // The server restarts on the same port: the reopened stream carries the token again (without
    // it the server would refuse it for good).
    server.stop().await.unwrap();
    next_matching(&mut rx, LONG, "disconnected", |d| {
        d.reason == Reason::Disconnected
    })
    .await;
    let server = start_server_full(addr, None, Some(tokens)).await;
    let after = next_matching(&mut rx, LONG, "server decision on stream 2", |d| {
        !d.reason.is_local()
    })
    .await;
    assert_eq!(after.stream, 2);
    assert_eq!(client.connection(), Connection::Open { stream: 2 });
    pusher.stop();
    let shown = format!("{client:?} {:?}", client.stats());
    assert!(!shown.contains(TOKEN_A), "{shown}");
    client.close();
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_token_or_another_devices_token_is_refused_for_good() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server_full(any_port(), None, Some(token_file(dir.path()))).await;
    let addr = server.grpc_addr;

    // No token: UNAUTHENTICATED, not retried.
    let client = GateClient::spawn(config(addr, "exo-tok-a")).unwrap();
    let (code, message, _) = refusal(&client).await;
    assert_eq!(code, Code::Unauthenticated, "{message}");
    assert!(message.contains("x-exogate-device-token"), "{message}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(client.stats().connect_attempts, 1, "not retried");
    assert_eq!(client.current().reason, Reason::Refused);
    assert!(!client.current().assist);

    // exo-tok-b's token for exo-tok-a: PERMISSION_DENIED, not retried, and the token is in
    // neither the error nor the client's Debug output.
    let cfg = config(addr, "exo-tok-a").device_token(TOKEN_B);
    let client = GateClient::spawn(cfg.clone()).unwrap();
    let (code, message, err) = refusal(&client).await;
    assert_eq!(code, Code::PermissionDenied, "{message}");
    assert!(message.contains("exo-tok-a"), "{message}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(client.stats().connect_attempts, 1, "not retried");
    let shown = format!(
        "{cfg:?} {cfg:#?} {client:?} {err} {err:?} {:?}",
        client.connection()
    );
    assert!(!shown.contains(TOKEN_B), "{shown}");

    // A device the file does not list, with a listed token: PERMISSION_DENIED too.
    let client = GateClient::spawn(config(addr, "exo-unlisted").device_token(TOKEN_A)).unwrap();
    let (code, message, _) = refusal(&client).await;
    assert_eq!(code, Code::PermissionDenied, "{message}");

    // The right token on the same server: streams.
    let client = GateClient::spawn(config(addr, "exo-tok-b").device_token(TOKEN_B)).unwrap();
    tokio::time::timeout(LONG, client.ready())
        .await
        .expect("stream opens in time")
        .expect("exo-tok-b streams with its own token");
    let mut rx = client.decisions();
    let pusher = Pusher::start(client.clone(), RATE, LONG);
    let d = next_matching(&mut rx, LONG, "server decision", |d| !d.reason.is_local()).await;
    assert_eq!(d.model, MODEL);
    pusher.stop();
    client.close();
    server.stop().await.unwrap();
}

#[test]
fn a_token_that_cannot_travel_as_metadata_is_a_configuration_error() {
    let cfg = config("127.0.0.1:9".parse().unwrap(), "exo-tok-a").device_token("two\nlines");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let _guard = rt.enter();
    match GateClient::spawn(cfg) {
        Err(ClientError::Config(m)) => assert!(!m.contains("two"), "{m}"),
        other => panic!("{other:?}"),
    }
}
