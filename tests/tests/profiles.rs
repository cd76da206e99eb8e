//! A robot is data: a robot no code names, brought into a running server by adding its
//! directory (dynamics model and serving profile) and a Reload, is served with its profile; a
//! broken profile is refused as a whole and the old repository keeps serving.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use hint_client::{Client, ClientConfig, image, pb};
use hint_server::service::{DeviceChoice, Precision, Server, ServerConfig};

/// A new robot, `name`, in `repo`: the Jackal's dynamics model under another name, with
/// `profile` as its serving profile.
fn add_robot(repo: &Path, name: &str, profile: &str) -> PathBuf {
    let dir = repo.join("dynamics").join(name);
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["config.json", "weights.safetensors"] {
        std::fs::copy(repo.join("dynamics/jackal").join(f), dir.join(f)).unwrap();
    }
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(repo.join("dynamics/jackal/manifest.json")).unwrap())
            .unwrap();
    manifest["robot"] = name.into();
    manifest["name"] = format!("dynamics-{name}").into();
    std::fs::write(dir.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap())
        .unwrap();
    std::fs::write(dir.join("serving.toml"), profile).unwrap();
    dir
}

fn plan_for(robot: &str) -> pb::PlanRequest {
    pb::PlanRequest {
        robot: robot.into(),
        image: Some(image((0..54 * 96 * 3).map(|i| (i * 7 % 251) as u8).collect())),
        state: vec![0.0, 0.0],
        goal: Some(pb::Goal { x: 1.0, y: 5.0, radius: 1.0 }),
        seed: 4,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_no_code_names_is_served_with_its_profile_after_reload() {
    let dir = tempfile::tempdir().unwrap();
    let repo = common::copy_repository(dir.path());
    let config = ServerConfig {
        models: repo.clone(),
        device: DeviceChoice::Cpu,
        precision: Precision::Fp32,
        ..ServerConfig::default()
    };
    let s = Server::new(config).unwrap().spawn("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let mut c = Client::connect(
        &s.url(),
        ClientConfig { timeout: Duration::from_secs(30), ..ClientConfig::default() },
    )
    .await
    .unwrap();
    let (code, _) = match c.plan(plan_for("forklift-3")).await {
        Err(hint_client::ClientError::Status(st)) => (st.code(), st.message().to_string()),
        other => panic!("an unknown robot: {other:?}"),
    };
    assert_eq!(code, tonic::Code::NotFound);

    add_robot(
        &repo,
        "forklift-3",
        "[reward]\npreset = \"goal-heading\"\ncollision = 5.0\nprogress = 1.5\n\n[planner]\nsamples = 512\n",
    );
    s.handle.reload().await.expect("the new robot's directory reloads");
    let info = c.list_robots().await.unwrap();
    let forklift = info.robots.iter().find(|r| r.robot == "forklift-3").expect("listed");
    let profile = forklift.profile.as_ref().expect("its profile is reported");
    assert_eq!(profile.reward_preset, "goal-heading");
    assert_eq!(profile.weights.get("collision"), Some(&5.0));
    assert_eq!(profile.weights.get("progress"), Some(&1.5));
    assert_eq!(profile.mppi.as_ref().map(|m| m.samples), Some(512));
    // A request that leaves the samples unset gets the profile's.
    let r = c.plan(plan_for("forklift-3")).await.expect("planned");
    assert_eq!(r.round_samples, 512);
    assert!(!r.degraded);
    // The same request for the Jackal (same dynamics model, another profile: the goal-angle
    // preset, its weights and samples) plans otherwise.
    let jackal = c.plan(plan_for("jackal")).await.unwrap();
    assert_eq!(jackal.round_samples, 1024);
    // The plans are scored by each robot's own reward (on this synthetic image both may pick
    // the same sample: MPPI at BADGR's temperature is close to the best one).
    assert_ne!(jackal.score, r.score);

    // A broken profile (an unknown key) is refused as a whole; the old repository serves on.
    add_robot(&repo, "forklift-4", "[reward]\ncolision = 5.0\n");
    let e = s.handle.reload().await.expect_err("refused").to_string();
    assert!(e.contains("forklift-4/serving.toml") && e.contains("colision"), "{e}");
    c.plan(plan_for("forklift-3")).await.expect("the old repository serves on");
    // So is one that names a perception model the repository lacks.
    add_robot(&repo, "forklift-4", "[horizon]\nblocks = 2\nperception = \"perception-far\"\n");
    let e = s.handle.reload().await.expect_err("refused").to_string();
    assert!(e.contains("forklift-4/serving.toml") && e.contains("perception-far"), "{e}");
    assert!(c.list_robots().await.unwrap().robots.iter().all(|r| r.robot != "forklift-4"));
    s.stop().await.unwrap();
}
