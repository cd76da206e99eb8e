//! `hint-robot` end to end against a real server on port 0: the documented JSON, a mixed fleet,
//! trajectory PNGs, and a clear error for a robot the server does not serve.

use std::process::Command;

use hint_server::service::{Server, ServerConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drives_a_mixed_fleet_and_prints_the_documented_json() {
    let server = Server::new(ServerConfig::default())
        .unwrap()
        .spawn("127.0.0.1:0".parse().unwrap())
        .await
        .unwrap();
    let url = server.url();
    let pngs = tempfile::tempdir().unwrap();
    let (u, p) = (url.clone(), pngs.path().to_path_buf());
    let out = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_hint-robot"))
            .args([
                "--server",
                &u,
                "--fleet",
                "car-right-only:room,jackal-limited:urban:hierarchy",
                "--episodes",
                "1",
                "--samples",
                "256",
                "--json",
                "--png",
            ])
            .arg(&p)
            .output()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let robots = v["robots"].as_array().expect("robots list");
    assert_eq!(robots.len(), 2);
    for r in robots {
        for key in [
            "robot",
            "env",
            "planner",
            "episodes",
            "successes",
            "success_rate",
            "collisions",
            "p50_ms",
            "p99_ms",
        ] {
            assert!(r.get(key).is_some(), "missing {key} in {r}");
        }
        assert_eq!(r["episodes"], 1);
    }
    assert_eq!(robots[1]["planner"], "hierarchy");
    assert_eq!(
        std::fs::read_dir(pngs.path()).unwrap().count(),
        2,
        "one trajectory PNG per episode"
    );

    let u = url.clone();
    let bad = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_hint-robot"))
            .args(["--server", &u, "--robot", "person", "--episodes", "1"])
            .output()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("no dynamics model for 'person'"), "{err}");
    server.stop().await.unwrap();
}
