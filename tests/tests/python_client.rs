//! The Python client (clients/python) against a real server on port 0. Needs an interpreter with
//! `grpcio` and `protobuf` (`$HINT_PYTHON`, default `python3`); where it has none the test says so
//! and passes, unless `HINT_REQUIRE_PYTHON=1` (CI sets it), where it fails.

use std::process::Command;

use hint_server::service::{Server, ServerConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_client_talks_to_a_real_server() {
    let python = std::env::var("HINT_PYTHON").unwrap_or_else(|_| "python3".into());
    let has_grpc = Command::new(&python)
        .args(["-c", "import grpc, google.protobuf"])
        .status()
        .is_ok_and(|s| s.success());
    if !has_grpc {
        assert!(
            std::env::var("HINT_REQUIRE_PYTHON").is_err(),
            "HINT_REQUIRE_PYTHON is set but {python} has no grpcio/protobuf"
        );
        eprintln!("SKIPPED: {python} has no grpcio/protobuf (pip install grpcio protobuf)");
        return;
    }
    let server = Server::new(ServerConfig::default())
        .unwrap()
        .spawn("127.0.0.1:0".parse().unwrap())
        .await
        .unwrap();
    let addr = server.addr;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../clients/python/tests/test_client.py");
    let out = tokio::task::spawn_blocking(move || {
        Command::new(&python).arg(script).env("HINT_SERVER", addr.to_string()).output()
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
