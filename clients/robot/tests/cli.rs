//! `hint-robot` end to end against a real server on port 0: the documented JSON, a mixed fleet,
//! trajectory PNGs, a clear error for a robot the server does not serve, and on-policy logs.

use std::process::Command;

use hint_server::service::DeviceChoice;
use hint_server::service::{Server, ServerConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drives_a_mixed_fleet_and_prints_the_documented_json() {
    let config = ServerConfig { device: DeviceChoice::Cpu, ..ServerConfig::default() };
    let server = Server::new(config).unwrap().spawn("127.0.0.1:0".parse().unwrap()).await.unwrap();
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
    // The backend as the server names it (its precision and views depend on the CPU and the
    // served defaults), each robot's plans naming the views that judge them, as ListRobots says.
    assert_eq!(v["backend"], server.handle.backend());
    let mut c =
        hint_client::Client::connect(&url, hint_client::ClientConfig::default()).await.unwrap();
    let listed = c.list_robots().await.unwrap();
    for r in robots {
        let name = r["robot"].as_str().unwrap();
        let info = listed.robots.iter().find(|i| i.robot == name).unwrap();
        // The hierarchy plans one horizon: its backend has no blocks in it.
        let want = info.backend.split(", ").next().unwrap();
        assert_eq!(r["backends"], serde_json::json!([want]), "{name}");
    }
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

    // On-policy logging: two training worlds, one episode each, a dataset any trainer reads.
    let logs = tempfile::tempdir().unwrap();
    let (u, l) = (url.clone(), logs.path().to_path_buf());
    let out = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_hint-robot"))
            .args(["--server", &u, "--robot", "car", "--env", "room", "--episodes", "1"])
            .args(["--world-seed", "60000", "--worlds", "2", "--samples", "128"])
            .args(["--explore", "0.3", "--record"])
            .arg(&l)
            .output()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let log = hint_sim::dataset::Dataset::load(&logs.path().join("car-room")).expect("a dataset");
    assert_eq!(log.manifest.episodes, 2);
    assert!(log.meta().policy.starts_with("on-policy hint-mppi"), "{}", log.meta().policy);
    let (u, l) = (url.clone(), logs.path().to_path_buf());
    let refused = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_hint-robot"))
            .args(["--server", &u, "--robot", "car", "--env", "room", "--record"])
            .arg(&l)
            .output()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("training worlds"), "a test world is never logged for training: {err}");
    server.stop().await.unwrap();
}
