//! `hint-bench` end to end on the shipped models.

use std::process::Command;

fn bench(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hint-bench"))
        .args(args)
        .env("HINT_PYTHON", "/nonexistent/python")
        .output()
        .expect("runs")
}

/// `hint-bench ARGS` that must succeed, its standard output parsed as JSON.
fn bench_json(args: &[&str]) -> serde_json::Value {
    let out = bench(args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON")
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
    let v = bench_json(&[
        "closed-loop",
        "--robot",
        "drone-fast",
        "--env",
        "urban",
        "--starts",
        "1",
        "--json",
    ]);
    assert_eq!(v["episodes"], 1);
    assert!(v["success_rate"].as_f64().unwrap() <= 1.0);
}

#[test]
fn load_prints_the_documented_json() {
    let v = bench_json(&[
        "load",
        "--robots",
        "2",
        "--rate",
        "5",
        "--samples",
        "128",
        "--duration",
        "1.5",
        "--device",
        "cpu",
        "--json",
    ]);
    for key in
        ["achieved_hz", "p50_ms", "p95_ms", "p99_ms", "deadline_misses", "rejected", "mean_batch"]
    {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    let hz = v["achieved_hz"].as_f64().unwrap();
    assert!(hz > 2.0 && hz <= 5.5, "two robots at 5 Hz achieved {hz} Hz each");
    assert!(v["p50_ms"].as_f64().unwrap() <= v["p99_ms"].as_f64().unwrap());
    // Two robots at 5 Hz plan for some of the time, and the share is one of the time.
    let busy = v["server_busy_share"].as_f64().expect("server_busy_share");
    assert!(busy > 0.0 && busy <= 1.05, "busy share {busy}");
    let out = bench(&["load", "--rate", "0"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--rate"));
    let out = bench(&["load", "--robots", "2", "--drive", "3"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--drive 3 is more than --robots 2"));
    let out = bench(&["load", "--search", "--search-repeats", "0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--search-repeats must be at least 1"));
}

#[test]
fn load_drives_robots_calm_and_loaded_on_the_same_episodes() {
    let v = bench_json(&[
        "load",
        "--robots",
        "3",
        "--drive",
        "1",
        "--drive-episodes",
        "1",
        "--samples",
        "128",
        "--device",
        "cpu",
        "--json",
    ]);
    for side in ["calm", "loaded"] {
        let d = &v[side]["driving"];
        assert_eq!(d["episodes"], 1, "{side}: {d}");
        assert!(d["steps"].as_u64().unwrap() > 0, "{side} drove: {d}");
        assert_eq!(d["outcomes"].as_array().unwrap().len(), 1);
    }
    assert_eq!(v["calm"]["open_loop_robots"], 0);
    assert_eq!(v["loaded"]["open_loop_robots"], 2);
    assert!(v["loaded"]["sent"].as_u64().unwrap() > 0, "the others loaded the server");
    assert_eq!(v["paired"]["episodes"], 1);
}

#[test]
fn navigate_reports_cells_with_intervals_spl_and_oracle_rows() {
    let dir = tempfile::tempdir().unwrap();
    let v = bench_json(&[
        "navigate",
        "--cells",
        "car:room,drone-fast:urban",
        "--planners",
        "hint-mppi",
        "--oracle",
        "learned,oracle-both",
        "--worlds",
        "1",
        "--starts",
        "2",
        "--samples",
        "128",
        "--json",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert_eq!(v["split"], "dev");
    assert_eq!(v["worlds"][0], 1_000_000, "the first dev world");
    let cells = v["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 4, "2 cells x 1 planner x 2 oracle modes");
    for c in cells {
        assert_eq!(c["episodes"], 2);
        let (k, n) = (c["successes"].as_u64().unwrap(), c["episodes"].as_u64().unwrap());
        assert_eq!(k + c["collisions"].as_u64().unwrap() + c["timeouts"].as_u64().unwrap(), n);
        let [lo, hi] = [c["wilson95"][0].as_f64().unwrap(), c["wilson95"][1].as_f64().unwrap()];
        let rate = c["success_rate"].as_f64().unwrap();
        assert!(lo <= rate && rate <= hi && lo >= 0.0 && hi <= 1.0, "{c}");
        let spl = c["spl"].as_f64().unwrap();
        assert!((0.0..=rate + 1e-9).contains(&spl), "SPL at most the success rate: {c}");
        for r in c["runs"].as_array().unwrap() {
            assert!(r["shortest"].as_f64().unwrap() > 4.0, "goals are 6-10 m away: {r}");
        }
        assert!(std::path::Path::new(c["median_png"].as_str().unwrap()).exists());
    }
    assert_eq!(cells[1]["oracle"], "oracle-both");
    assert!(dir.path().join("navigate.json").exists());
    let out = bench(&["navigate", "--cells", "tank:room"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("tank"));
    let out = bench(&["navigate", "--split", "holdout"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("valid: train, dev, test"));
    let out = bench(&["navigate", "--oracle", "magic"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("oracle-perception"));
}

/// `navigate` on one car episode with `extra` arguments; its JSON.
fn navigate_one_car(extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["navigate", "--cells", "car:room", "--planners", "hint-mppi"];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--worlds", "1", "--starts", "1", "--samples", "128", "--json"]);
    let out = bench(&args);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON")
}

#[test]
fn navigate_runs_the_mirror_ensemble_under_the_oracle_rows_too() {
    // The tuned views are navigate's default, as the server's: with perception version 5 the
    // image as taken for the car, and its mirror too for the lagged car (decision 039), so the
    // evaluator holds the mirror (navigate's arithmetic is float32 unless asked).
    let v = navigate_one_car(&["--oracle", "learned,oracle-dynamics"]);
    assert_eq!((&v["backend"], &v["ensemble"]), (&"cpu+mirror".into(), &"tuned".into()));
    assert_eq!(v["views"]["car"], "cpu");
    assert_eq!(v["cells"].as_array().unwrap().len(), 2);
    assert_eq!(navigate_one_car(&["--ensemble", "none"])["backend"], "cpu");
    let v = navigate_one_car(&["--ensemble", "mirror-zoom"]);
    assert_eq!(v["views"]["car"], "cpu+mirror+zoom");
    // The memory experiment runs, says so, and refuses an age of 0.
    let v = navigate_one_car(&["--memory", "1,3"]);
    assert_eq!(v["memory"], serde_json::json!([1, 3]));
    let out = bench(&["navigate", "--memory", "0"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--memory: ages are steps back"));
    // The oracle of what a (wider) camera saw runs and records its sight.
    let v =
        navigate_one_car(&["--oracle", "oracle-seen", "--seen-fov", "180", "--seen-frames", "4"]);
    assert_eq!(v["cells"][0]["oracle"], "oracle-seen");
    assert_eq!((&v["seen_fov"], &v["seen_frames"]), (&180.0.into(), &4.into()));
}

#[test]
fn paper_runs_a_table_through_server_and_robots() {
    // hint-robot is another package's binary: `cargo test --workspace` builds it beside this one.
    let robot = std::path::Path::new(env!("CARGO_BIN_EXE_hint-bench")).with_file_name("hint-robot");
    assert!(
        robot.exists(),
        "{} missing: run the workspace's tests (cargo test --workspace)",
        robot.display()
    );
    let dir = tempfile::tempdir().unwrap();
    // An earlier paper.json (the shipped one): the tables not run are kept, and the run is
    // added to its reruns.
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/results/paper.json");
    std::fs::copy(shipped, dir.path().join("paper.json")).unwrap();
    let earlier: serde_json::Value =
        serde_json::from_slice(&std::fs::read(shipped).unwrap()).unwrap();
    let v = bench_json(&[
        "paper",
        "--tables",
        "new-platforms",
        "--starts",
        "1",
        "--trials",
        "1",
        "--worlds",
        "1",
        "--samples",
        "128",
        "--device",
        "cpu",
        "--json",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    let t = &v["tables"]["new_platforms"];
    for row in ["hint", "hierarchy"] {
        for robot in ["jackal", "jackal-limited", "drone-slow", "drone-fast"] {
            let rate = t[row][robot].as_f64().unwrap_or_else(|| panic!("no {row}/{robot} in {t}"));
            assert!((0.0..=1.0).contains(&rate));
        }
    }
    assert_eq!(t["trials"], 1);
    assert_eq!(v["tables"]["data_sources"], earlier["tables"]["data_sources"], "kept");
    let reruns = v["reruns"].as_array().expect("reruns");
    assert_eq!(reruns.len(), earlier["reruns"].as_array().map_or(0, Vec::len) + 1);
    assert_eq!(reruns.last().unwrap()["tables"], serde_json::json!(["new_platforms"]));
    assert_eq!(v["paper"]["new_platforms"]["hint"]["jackal-limited"], 1.0);
    let png = dir.path().join("new_platforms/drone-fast-urban-hierarchy-median.png");
    assert!(png.exists(), "{} written", png.display());
    assert!(dir.path().join("tables.md").exists());
    let out = bench(&["paper", "--tables", "nope", "--robot-bin", robot.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown table 'nope'"));
}

/// The limited Jackal is planned as served: HInt 20 steps ahead (perception-long/), the
/// hierarchy 10; `--horizon-blocks 1` plans it 10 ahead, `--horizon-blocks 2` the plain Jackal
/// 20; bad block settings are refused with the flag named.
#[test]
fn navigate_plans_each_robot_over_its_served_horizon() {
    let run = |extra: &[&str]| {
        let mut args = vec!["navigate", "--planners", "hint-mppi,hierarchy"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--worlds", "1", "--starts", "1", "--samples", "128", "--json"]);
        let v = bench_json(&args);
        v["cells"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| (c["planner"].as_str().unwrap().to_string(), c["horizon"].as_u64().unwrap()))
            .collect::<Vec<_>>()
    };
    let h = |p: &str, n| (p.to_string(), n);
    let served = run(&["--cells", "jackal-limited:urban"]);
    assert_eq!(served, [h("hint-mppi", 20), h("hierarchy", 10)]);
    let plain = run(&["--cells", "jackal-limited:urban", "--horizon-blocks", "1"]);
    assert_eq!(plain, [h("hint-mppi", 10), h("hierarchy", 10)]);
    let both = run(&["--cells", "jackal:urban", "--horizon-blocks", "2"]);
    assert_eq!(both, [h("hint-mppi", 20), h("hierarchy", 20)]);
    for (args, needle) in [
        (&["--horizon-blocks", "0"][..], "--horizon-blocks: at least 1"),
        (&["--long-perception", "unrolled"][..], "--long-perception judges the paths"),
        (&["--horizon-blocks", "2", "--stride", "2"][..], "does not combine"),
    ] {
        let mut a = vec!["navigate", "--cells", "car:room"];
        a.extend_from_slice(args);
        let out = bench(&a);
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains(needle), "{needle}");
    }
}

/// The experiments of `navigate` on the collision term: a second perception model judging beside
/// the first (recorded in the JSON and the backend), and reshaped probabilities; bad settings
/// are refused with the flag named.
#[test]
fn navigate_runs_a_second_opinion_a_reshaped_collision_term_and_a_margin() {
    let common = ["--planners", "hint-mppi", "--worlds", "1", "--starts", "1", "--samples", "128"];
    let run = |extra: &[&str]| {
        let mut args = vec!["navigate", "--cells", "car:room", "--json"];
        args.extend_from_slice(&common);
        args.extend_from_slice(extra);
        let out = bench(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).expect("JSON")
    };
    let v = run(&["--second-opinion", "long"]);
    assert_eq!(v["second_opinion"], "long");
    let backend = v["backend"].as_str().unwrap();
    assert!(backend.ends_with("2 perception models"), "{backend}");
    assert_eq!(v["cells"][0]["episodes"], 1);
    let v = run(&["--collision-power", "0.5", "--far-collision", "1"]);
    assert_eq!(v["collision_power"], 0.5);
    assert_eq!(v["far_collision"], 1.0);
    let v = run(&["--margin-deg", "5"]);
    assert_eq!(v["margin_deg"], 5.0);
    for (args, needle) in [
        (&["--margin-deg", "50"][..], "--margin-deg 50: must be in (0, 45]"),
        (&["--seen-fov", "400"][..], "--seen-fov 400: must be in (0, 360] degrees"),
        (&["--second-opinion", "/nonexistent-model"][..], "--second-opinion /nonexistent-model"),
        (&["--collision-power", "0"][..], "--collision-power 0: must be positive"),
        (&["--far-collision=-1"][..], "--far-collision -1: must be 0 or more"),
    ] {
        let mut a = vec!["navigate", "--cells", "car:room"];
        a.extend_from_slice(&common);
        a.extend_from_slice(args);
        let out = bench(&a);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{needle}: {err}");
    }
}

#[test]
fn rank_reports_within_image_and_pooled_aucs() {
    let v = bench_json(&[
        "rank",
        "--cells",
        "car:room",
        "--worlds",
        "1",
        "--poses",
        "3",
        "--samples",
        "64",
        "--json",
    ]);
    let c = &v["cells"][0];
    assert_eq!((c["robot"].as_str(), c["images"].as_u64()), (Some("car"), Some(3)));
    for key in ["pooled_auc", "base_collision_rate"] {
        let x = c[key].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&x), "{key} {x}");
    }
    let out = bench(&["rank", "--samples", "5"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--samples at least 10"));
}

/// A copy of the shipped repository with `name` added: the Kobuki's dynamics model under
/// another name and no serving profile (a team's own robot).
fn repository_with_new_robot(name: &str) -> tempfile::TempDir {
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/models/default");
    let dir = tempfile::tempdir().unwrap();
    let copy = |from: &std::path::Path, to: &std::path::Path| {
        for e in walk(from) {
            let rel = e.strip_prefix(from).unwrap();
            std::fs::create_dir_all(to.join(rel).parent().unwrap()).unwrap();
            std::fs::copy(&e, to.join(rel)).unwrap();
        }
    };
    copy(&shipped, dir.path());
    let robot = dir.path().join("dynamics").join(name);
    std::fs::create_dir_all(&robot).unwrap();
    for f in ["config.json", "weights.safetensors"] {
        std::fs::copy(shipped.join("dynamics/kobuki").join(f), robot.join(f)).unwrap();
    }
    let mut manifest: serde_json::Value = serde_json::from_slice(
        &std::fs::read(shipped.join("dynamics/kobuki/manifest.json")).unwrap(),
    )
    .unwrap();
    manifest["robot"] = name.into();
    manifest["name"] = format!("dynamics-{name}").into();
    std::fs::write(robot.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap())
        .unwrap();
    dir
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}

#[test]
fn tune_adopts_by_its_rule_and_writes_the_profile_into_the_repository() {
    let repo = repository_with_new_robot("forklift-3");
    let out = tempfile::tempdir().unwrap();
    let tune = |extra: &[&str]| {
        let mut args = vec![
            "tune",
            "--robot",
            "forklift-3",
            "--sim-robot",
            "kobuki",
            "--env",
            "office",
            "--try",
            "progress=3",
            "--try",
            "collision=5",
            "--halves",
            "2",
            "--worlds",
            "1",
            "--starts",
            "2",
            "--confirm",
            "1",
            "--models",
            repo.path().to_str().unwrap(),
            "--out",
            out.path().to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        let o = bench(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("JSON")
    };
    // A rule nothing can meet: the baseline (the generic profile) stays, and the repository is
    // left as it was.
    let v = tune(&["--min-gain", "1000"]);
    assert_eq!(v["adopted"], serde_json::Value::Null);
    let cands = v["candidates"].as_array().unwrap();
    assert_eq!(cands.len(), 3, "the baseline and two candidates");
    assert_eq!(cands[0]["halves"].as_array().unwrap().len(), 2, "the baseline runs every half");
    let halves_run: Vec<usize> =
        cands[1..].iter().map(|c| c["halves"].as_array().unwrap().len()).collect();
    assert_eq!(halves_run.iter().filter(|&&h| h == 2).count(), 1, "one confirmed: {halves_run:?}");
    for c in cands {
        for h in c["halves"].as_array().unwrap() {
            assert_eq!(h["episodes"], 2);
        }
    }
    assert!(!repo.path().join("dynamics/forklift-3/serving.toml").exists());
    for f in ["serving.toml", "tune.json", "tune.png"] {
        assert!(out.path().join(f).exists(), "{f}");
    }
    // A rule anything meets: the confirmed candidate is adopted and written where a Reload
    // serves it, a profile the repository's own parser takes.
    let v = tune(&["--min-gain", "-1000", "--max-half-loss", "1000", "--write"]);
    let adopted = v["adopted"].as_str().expect("adopted").to_string();
    let written =
        std::fs::read_to_string(repo.path().join("dynamics/forklift-3/serving.toml")).unwrap();
    let (name, value) = adopted.split_once('=').unwrap();
    assert!(written.contains(&format!("{name} = {value}")), "{adopted}: {written}");
    // Loaded back as the robot's own profile (the next run's baseline), it plays the adopted
    // candidate's episodes again, episode by episode.
    let adopted_first = v["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["label"] == adopted.as_str())
        .unwrap()["halves"][0]["per_episode"]
        .clone();
    let again = tune(&["--min-gain", "1000"]);
    assert_eq!(again["candidates"][0]["halves"][0]["per_episode"], adopted_first);
    // Bad factors are named.
    let other = tempfile::tempdir().unwrap();
    let o = bench(&[
        "tune",
        "--robot",
        "jackal",
        "--env",
        "urban",
        "--try",
        "fisheye=1",
        "--out",
        other.path().to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("fisheye"));
}

#[test]
fn tune_episodes_pair_with_navigate_at_the_same_precision() {
    let out = tempfile::tempdir().unwrap();
    let o = bench(&[
        "tune",
        "--robot",
        "drone-fast",
        "--env",
        "urban",
        "--try",
        "collision=3",
        "--halves",
        "1",
        "--worlds",
        "2",
        "--starts",
        "2",
        "--first-world",
        "5",
        "--precision",
        "fp32",
        "--json",
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let tuned: Vec<bool> = t["candidates"][0]["halves"][0]["per_episode"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_bool().unwrap())
        .collect();
    let o = bench(&[
        "navigate",
        "--cells",
        "drone-fast:urban",
        "--planners",
        "hint-mppi",
        "--first-world",
        "5",
        "--worlds",
        "2",
        "--starts",
        "2",
        "--precision",
        "fp32",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let n: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let navigated: Vec<bool> = n["cells"][0]["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["success"].as_bool().unwrap())
        .collect();
    assert_eq!(tuned, navigated, "the baseline's episodes are navigate's, episode by episode");
}

#[test]
fn flywheel_runs_the_loop_end_to_end_at_ci_size() {
    // hint-train is another package's binary: `cargo test --workspace` builds it beside this one.
    let train = std::path::Path::new(env!("CARGO_BIN_EXE_hint-bench")).with_file_name("hint-train");
    assert!(train.exists(), "{} missing: run the workspace's tests", train.display());
    let dir = tempfile::tempdir().unwrap();
    let weak = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/models/weak/kobuki");
    let out = bench(&[
        "flywheel",
        "--perception",
        weak,
        "--fleet",
        "car:room",
        "--episodes",
        "2",
        "--worlds",
        "1",
        "--shadow-episodes",
        "2",
        "--segment",
        "3",
        "--train-steps",
        "20",
        "--eval-episodes",
        "2",
        "--eval-worlds",
        "1",
        "--min-windows",
        "1",
        "--min-collisions",
        "0",
        "--json",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let stages = &v["stages"];
    for s in ["drive", "train", "shadow", "evaluate"] {
        assert!(stages[s]["seconds"].as_f64().unwrap() > 0.0, "{s}: {stages}");
    }
    assert!(stages["drive"]["rows_captured"].as_u64().unwrap() > 10, "{stages}");
    assert_eq!(stages["train"]["version"], "1-fleet");
    let models = stages["shadow"]["models"].as_array().unwrap();
    assert_eq!(models.len(), 2, "served and candidate judged: {stages}");
    // Promoted or not by the rule; what answers afterwards says which.
    let promoted = stages["shadow"]["promoted"].as_str();
    let after: Vec<&str> = v["versions_after_promotion"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap())
        .collect();
    assert_eq!(after, vec![promoted.unwrap_or("1")]);
    assert_eq!(v["dev"]["cells"][0]["episodes"], 2);
    assert!(dir.path().join("flywheel.png").exists() && dir.path().join("flywheel.json").exists());
    assert!(dir.path().join("capture/car").is_dir());
}

#[test]
fn throughput_measures_more_clients_than_one_identity_may_queue_by_default() {
    // The clients share one connection, one identity; the server's default share of the
    // queue is 8 requests, so 12 clients measure only if the benchmark sizes it to them.
    let v = bench_json(&[
        "throughput",
        "--clients",
        "12",
        "--samples",
        "64",
        "--duration",
        "0.5",
        "--json",
    ]);
    assert_eq!(v["clients"], 12);
    for side in ["batching_off", "batching_on"] {
        let plans = v[side]["plans"].as_u64().unwrap_or(0);
        assert!(plans >= 12, "{side}: every client planned at least once: {v}");
    }
}
