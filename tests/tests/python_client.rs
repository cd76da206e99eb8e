//! The Python client (clients/python) against a real server on port 0, over TLS with a token.
//! Needs an interpreter with
//! `grpcio` and `protobuf` (`$HINT_PYTHON`, default `python3`); where it has none the test says so
//! and passes, unless `HINT_REQUIRE_PYTHON=1` (CI sets it), where it fails.

use std::process::Command;

mod common;

use hint_server::service::{DeviceChoice, Server, ServerConfig, TlsFiles};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_client_talks_to_a_real_server() {
    let Some(python) = common::python_with(
        "grpc, google.protobuf, grpc_reflection",
        "HINT_REQUIRE_PYTHON",
        "python_client_talks_to_a_real_server",
        "pip install -r clients/python/requirements.txt, or set HINT_PYTHON",
    ) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let certs = hint_server::certs::make(dir.path(), &["localhost".into()], &[], false).unwrap();
    let tokens = dir.path().join("tokens.toml");
    std::fs::write(
        &tokens,
        hint_server::service::auth::credentials_entry("py", &["plan"], "python-token"),
    )
    .unwrap();
    let config = ServerConfig {
        device: DeviceChoice::Cpu,
        tls: Some(TlsFiles { cert: certs.server_cert, key: certs.server_key, client_ca: None }),
        tokens: Some(tokens),
        // Every plan captured, so that the client's report is joined to one.
        capture: Some(hint_server::service::capture::CaptureConfig {
            fraction: 1.0,
            ..hint_server::service::capture::CaptureConfig::new(
                dir.path().join("capture").to_str().unwrap(),
            )
        }),
        ..ServerConfig::default()
    };
    let server = Server::new(config).unwrap().spawn("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let addr = format!("localhost:{}", server.addr.port());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../clients/python/tests/test_client.py");
    let ca = certs.ca.clone();
    let out = tokio::task::spawn_blocking(move || {
        Command::new(&python)
            .arg(script)
            .env("HINT_SERVER", addr)
            .env("HINT_CA", ca)
            .env("HINT_TOKEN", "python-token")
            .output()
    })
    .await
    .unwrap()
    .expect("runs python");
    server.stop().await.unwrap();
    assert!(
        out.status.success(),
        "python client tests failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
