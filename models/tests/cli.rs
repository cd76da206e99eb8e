//! `hint-train` end to end, and the shipped model repository as users get it.

use std::path::PathBuf;
use std::process::Command;

fn hint_train(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hint-train")).args(args).output().expect("hint-train runs")
}

fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/models/default")
}

#[test]
fn shipped_repository_loads_and_checks_on_fresh_data() {
    let repo = shipped();
    let out = hint_train(&["check", "--repo", repo.to_str().unwrap(), "--steps", "400", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let dynamics = v["dynamics"].as_object().unwrap();
    for robot in [
        "car",
        "car-limited",
        "car-right-only",
        "car-lag",
        "jackal",
        "jackal-limited",
        "kobuki",
        "drone-slow",
        "drone-fast",
    ] {
        let rmse = dynamics[robot]["pose_rmse"].as_array().unwrap();
        assert_eq!(rmse.len(), 10, "{robot}");
        // A trained model is far better than guessing zero motion (metres per step of travel).
        assert!(rmse[9].as_f64().unwrap() < 0.3, "{robot}: {rmse:?}");
    }
    let perception = v["perception"].as_object().unwrap();
    for source in ["car-room", "kobuki-office", "jackal-urban", "person-industrial"] {
        assert!(
            perception[source]["collision_auc"].as_f64().unwrap() > 0.7,
            "{source}: {}",
            perception[source]
        );
    }
}

#[test]
fn train_eval_round_trip_and_refusals() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let sim = |robot: &str, steps: u64| {
        let config = hint_sim::CollectConfig {
            robot: robot.parse().unwrap(),
            env: hint_sim::EnvKind::Urban,
            steps,
            seed: 3,
            policy: hint_sim::Policy::Uniform,
            worlds: 1,
            exact_odometry: false,
        };
        let out = data.join(robot);
        let mut w =
            hint_sim::dataset::DatasetWriter::create(&out, config.meta(), Default::default())
                .unwrap();
        for s in hint_sim::Collector::new(config) {
            w.write(&s).unwrap();
        }
        w.finish().unwrap();
        out
    };
    let jackal = sim("jackal", 1500);
    let kobuki = sim("kobuki", 2500);
    let model = dir.path().join("model");
    let (j, k, m) = (jackal.to_str().unwrap(), kobuki.to_str().unwrap(), model.to_str().unwrap());

    // One robot's data only.
    let out = hint_train(&["dynamics", "--data", j, k, "--out", m, "--steps", "5"]);
    refused(&out, "one robot");

    let out = hint_train(&[
        "dynamics",
        "--data",
        j,
        "--out",
        m,
        "--steps",
        "50",
        "--horizon",
        "5",
        "--json",
        "--force",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in [
        "manifest.json",
        "config.json",
        "weights.safetensors",
        "training.json",
        "training-curve.png",
    ] {
        assert!(model.join(f).exists(), "{f}");
    }
    // Refuses to overwrite without --force.
    let out = hint_train(&["dynamics", "--data", j, "--out", m, "--steps", "5"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--force"));

    let out = hint_train(&["eval", "--model", m, "--data", j, "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["kind"], "dynamics");
    assert_eq!(v["pose_rmse"].as_array().unwrap().len(), 5);
    // The dynamics of one robot is not evaluated on another's data.
    let out = hint_train(&["eval", "--model", m, "--data", k, "--json"]);
    assert!(!out.status.success());
    // Its horizon is its output width: not unrolled.
    let out = hint_train(&["eval", "--model", m, "--data", j, "--horizon", "8"]);
    assert!(
        !out.status.success()
            && String::from_utf8_lossy(&out.stderr).contains("--horizon is for perception models")
    );

    let perception = dir.path().join("perception");
    let p = perception.to_str().unwrap();
    let out = hint_train(&[
        "perception",
        "--data",
        j,
        k,
        "--out",
        p,
        "--steps",
        "3",
        "--batch-size",
        "4",
        "--horizon",
        "4",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = hint_train(&["eval", "--model", p, "--data", j, k, "--max-windows", "200", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["kind"], "perception");
    assert!(
        v["collision_accuracy"].is_number()
            && v["per_dataset"]["kobuki-urban"]["collision_auc"].is_number(),
        "{v}"
    );
    assert_eq!(v["auc_by_step"].as_array().map(Vec::len), Some(4), "{v}");
    // The recurrent head unrolled past the horizon it was trained for.
    let out = hint_train(&[
        "eval",
        "--model",
        p,
        "--data",
        j,
        "--max-windows",
        "200",
        "--horizon",
        "6",
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (v["horizon"].as_u64(), v["auc_by_step"].as_array().map(Vec::len)),
        (Some(6), Some(6))
    );

    // A single-frame model continued with --stack-previous is widened to two frames.
    let wide = dir.path().join("wide");
    let w = wide.to_str().unwrap();
    let continued = |extra: &[&str]| {
        let mut args =
            vec!["perception", "--data", j, "--out", w, "--steps", "2", "--batch-size", "4"];
        args.extend_from_slice(&["--horizon", "4", "--init", p, "--force"]);
        args.extend_from_slice(extra);
        hint_train(&args)
    };
    let out = continued(&["--stack-previous", "--far-weight", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("widened to two frames"));
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(wide.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["stack_previous"], true);
    // Continues the widened model `w` into `out` as a plain one (no --stack-previous, no
    // --attention).
    let from_wide = |out: &str| {
        hint_train(&[
            "perception",
            "--data",
            j,
            "--out",
            out,
            "--steps",
            "2",
            "--horizon",
            "4",
            "--init",
            w,
            "--force",
        ])
    };
    // A two-frame model is not continued as a single-frame one; a negative weight is refused.
    let out = from_wide(p);
    assert!(String::from_utf8_lossy(&out.stderr).contains("stack_previous true"));
    // A model without attention continued with --attention is widened; an attention model is
    // not continued without it.
    let out = continued(&["--attention"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("a model without attention, widened"));
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(wide.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["attention"], true);
    let out = from_wide(dir.path().join("plain").to_str().unwrap());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--attention false"));
    // A model continued over a longer horizon: the same weights, unrolled further.
    let long = dir.path().join("long");
    let out = hint_train(&[
        "perception",
        "--data",
        j,
        "--out",
        long.to_str().unwrap(),
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--horizon",
        "6",
        "--init",
        p,
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("now unrolled over --horizon 6"));
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(long.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["horizon"], 6);
    let out = continued(&["--far-weight=-1"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--far-weight"));

    // The units of a mix measured on one of its datasets: those of a model of that one alone.
    let scale = |dir: &std::path::Path| -> serde_json::Value {
        let config = std::fs::read(dir.join("config.json")).unwrap();
        serde_json::from_slice::<serde_json::Value>(&config).unwrap()["pose_scale"].clone()
    };
    let jackal_alone = dir.path().join("jackal-alone");
    let mix = dir.path().join("mix-in-jackal-units");
    for (out, data, from) in [(&jackal_alone, vec![j], None), (&mix, vec![j, k], Some(j))] {
        let mut args = vec!["perception", "--data"];
        args.extend(data);
        args.extend(["--out", out.to_str().unwrap(), "--steps", "1", "--batch-size", "4"]);
        args.extend(["--horizon", "4"]);
        if let Some(from) = from {
            args.extend(["--pose-scale-from", from]);
        }
        let run = hint_train(&args);
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    }
    assert_eq!(scale(&mix), scale(&jackal_alone));
    assert_ne!(scale(&perception), scale(&jackal_alone), "the mix's own units differ");
    refused(&continued(&["--pose-scale-from", j]), "--pose-scale-from");
    let out = hint_train(&[
        "perception",
        "--data",
        j,
        "--out",
        dir.path().join("nowhere").to_str().unwrap(),
        "--steps",
        "1",
        "--pose-scale-from",
        dir.path().join("missing").to_str().unwrap(),
    ]);
    refused(&out, "missing");
}

/// `out` failed, and its error says `text`.
fn refused(out: &std::process::Output, text: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains(text), "wanted a refusal naming {text}: {err}");
}
