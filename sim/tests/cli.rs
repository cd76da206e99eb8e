//! The `hint-sim` command line as users and later issues call it.

use std::process::Command;

fn hint_sim(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hint-sim")).args(args).output().expect("hint-sim runs")
}

fn json(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

#[test]
fn collect_then_inspect() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("kobuki");
    let o = out.to_str().unwrap();
    let args = [
        "collect", "--robot", "kobuki", "--env", "office", "--steps", "700", "--seed", "3",
        "--out", o, "--json",
    ];
    let collected = json(&hint_sim(&args));
    assert_eq!(collected["steps"], 700);

    let info = json(&hint_sim(&["inspect", o, "--json"]));
    assert_eq!(info["steps"], 700);
    assert_eq!(info["robot"], "kobuki");
    assert_eq!(info["env"], "office");
    assert_eq!(info["image_shape"], serde_json::json!([54, 96, 3]));
    assert_eq!(info["schema_version"], 1);
    assert_eq!(info["episodes"], collected["episodes"]);
    assert_eq!(info["collisions"], collected["collisions"]);
    assert!(info["episodes"].as_u64().unwrap() >= 1);

    // Same seed, same data: a second collection writes byte-identical chunks.
    let again = dir.path().join("again");
    let a = again.to_str().unwrap();
    let args2 = [
        "collect", "--robot", "kobuki", "--env", "office", "--steps", "700", "--seed", "3",
        "--out", a,
    ];
    assert!(hint_sim(&args2).status.success());
    let chunk = |d: &std::path::Path| std::fs::read(d.join("chunk-00000.parquet")).unwrap();
    assert_eq!(chunk(&out), chunk(&again));

    // Refuses to overwrite without --force, then overwrites with it.
    let refused = hint_sim(&args[..args.len() - 1]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--force"));
    let mut forced = args[..args.len() - 1].to_vec();
    forced.push("--force");
    assert!(hint_sim(&forced).status.success());
}

#[test]
fn unknown_names_list_the_valid_ones() {
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("x");
    let out = hint_sim(&[
        "collect",
        "--robot",
        "tank",
        "--env",
        "room",
        "--steps",
        "5",
        "--out",
        o.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("tank") && err.contains("jackal-limited") && err.contains("drone-fast"),
        "{err}"
    );
    let out =
        hint_sim(&["render", "--robot", "car", "--env", "mars", "--out", o.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("mars") && err.contains("industrial"), "{err}");
}

#[test]
fn inspect_reports_missing_and_corrupt_datasets() {
    let dir = tempfile::tempdir().unwrap();
    let out = hint_sim(&["inspect", dir.path().to_str().unwrap(), "--json"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("manifest.json"));

    let o = dir.path().join("d");
    let os = o.to_str().unwrap();
    assert!(
        hint_sim(&["collect", "--robot", "car", "--env", "room", "--steps", "300", "--out", os])
            .status
            .success()
    );
    let chunk = o.join("chunk-00000.parquet");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() - 100]).unwrap();
    let out = hint_sim(&["inspect", os]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("chunk-00000.parquet"));
}

#[test]
fn render_writes_both_pictures() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = dir.path().join("pics").join("urban");
    let out = hint_sim(&[
        "render",
        "--robot",
        "drone-fast",
        "--env",
        "urban",
        "--seed",
        "2",
        "--out",
        prefix.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for suffix in ["urban-fpv.png", "urban-map.png"] {
        let bytes = std::fs::read(dir.path().join("pics").join(suffix)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{suffix}");
    }
}

#[test]
fn bench_and_list_print_json() {
    let b = json(&hint_sim(&["bench", "--frames", "50", "--steps", "100", "--json"]));
    assert!(b["frames_per_s"].as_f64().unwrap() > 0.0);
    assert!(b["collect_steps_per_s"].as_f64().unwrap() > 0.0);
    let l = json(&hint_sim(&["list", "--json"]));
    assert_eq!(l["robots"].as_array().unwrap().len(), 10);
    assert_eq!(l["envs"], serde_json::json!(["room", "office", "urban", "industrial"]));
}
