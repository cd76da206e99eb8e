//! `hint-bench` end to end on the shipped models.

use std::process::Command;

fn bench(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hint-bench"))
        .args(args)
        .env("HINT_PYTHON", "/nonexistent/python")
        .output()
        .expect("runs")
}

#[test]
fn plan_prints_the_documented_json() {
    let out =
        bench(&["plan", "--samples", "256", "--iterations", "3", "--robot", "car-lag", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    for key in ["median_ms", "p99_ms", "gflops", "first_action", "backend", "sgemm_peak_gflops"] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["backend"], "cpu");
    let a = v["first_action"][0].as_f64().unwrap();
    assert!(a.abs() <= 2.0944, "car-lag action within its bounds: {a}");
    assert!(
        v["torch"].as_str().unwrap().starts_with("not run"),
        "says why torch did not run: {}",
        v["torch"]
    );
    assert!(v.get("speedup_vs_torch").is_none());
}

#[test]
fn bad_arguments_are_named() {
    let out = bench(&["plan", "--robot", "tank"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("tank") && err.contains("jackal"), "{err}");
    let out = bench(&["plan", "--horizon", "6"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("trained for horizon 10"));
}

#[test]
fn closed_loop_reports_episodes() {
    let out = bench(&[
        "closed-loop",
        "--robot",
        "drone-fast",
        "--env",
        "urban",
        "--starts",
        "1",
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(v["episodes"], 1);
    assert!(v["success_rate"].as_f64().unwrap() <= 1.0);
}
