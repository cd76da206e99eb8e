//! `hint-bench flywheel`: the fleet teaches the server, end to end, through the real server.
//!
//! 1. **drive**: a server on the start repository captures plans (`--capture`); a mixed fleet
//!    of simulated robots drives training worlds through it and reports every step (the Report
//!    RPC) with exploration noise, as robots report from their bump sensors and odometry.
//! 2. **train**: `hint-train perception` fine-tunes the start perception model on the captured
//!    episodes (`--init`, `--data <capture dir>`) into a candidate repository (the start's
//!    dynamics models, the new perception model).
//! 3. **shadow**: a server on the start repository with the candidate as `--shadow` captures
//!    further drives on other training worlds and judges both models on them. The promotion
//!    rule, fixed before the run ([`crate::flywheel::RULE`]), reads its figures, and the
//!    candidate is promoted (the Promote RPC) when the rule says it is better.
//! 4. **evaluate**: dev-world success of the start models and of the promoted server, on the same
//!    episodes (paired), with Wilson intervals. After promotion the responses must carry the
//!    candidate's version.
//!
//! Each stage has a progress bar and its compute time. The result goes to `flywheel.json`, with
//! a chart, `flywheel.png`. Start from a weak model (e.g. `assets/models/weak/kobuki`, `--perception`), so that there is
//! room to show a gain.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use hint_client::{Client, ClientConfig};
use hint_robot::{GrpcPlanner, OutcomeReporter};
use hint_server::service::capture::CaptureConfig;
use hint_server::service::{DeviceChoice, Server, ServerConfig, ShadowConfig};
use hint_sim::closed_loop::{Scenario, run_episode_recorded};
use hint_sim::dataset::Step;
use hint_sim::{EnvKind, RobotKind, WorldSplit};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{Value, json};

use crate::navigate::wilson95;

/// The promotion rule, fixed before any run (`hint-bench shadow --promote-if-better` applies
/// the same).
pub const RULE: &str = "promote iff, on the shadow drives, the candidate's collision AUC is \
    higher than the served model's and its Brier score no higher";

/// Arguments of `hint-bench flywheel`.
#[derive(Args, Clone)]
pub struct FlywheelArgs {
    /// Start repository (its dynamics models and serving profiles are kept throughout).
    #[arg(long)]
    from: Option<PathBuf>,
    /// Start from this perception model instead of the repository's (a weaker one shows the
    /// loop's gain: e.g. assets/models/weak/kobuki, trained on office random walks only).
    #[arg(long)]
    perception: Option<PathBuf>,
    /// The fleet: ROBOT:ENV, comma separated.
    #[arg(long, default_value = "jackal:urban,car:room,kobuki:office")]
    fleet: String,
    /// Episodes per robot per training world while capturing (stage 1).
    #[arg(long, default_value_t = 8)]
    episodes: usize,
    /// Training worlds per robot while capturing (stage 1); the shadow drives use as many
    /// further ones.
    #[arg(long, default_value_t = 8)]
    worlds: u64,
    /// Episodes per robot per training world on the shadow drives (stage 3).
    #[arg(long, default_value_t = 3)]
    shadow_episodes: usize,
    /// First training world index (worlds `--world .. --world + 2 * --worlds` are used).
    #[arg(long, default_value_t = 700_000)]
    world: u64,
    /// Exploration noise on the executed actions while capturing (fraction of half the range).
    #[arg(long, default_value_t = 0.6)]
    explore: f32,
    /// Consecutive plans of a robot captured as one episode (the server's --capture-segment;
    /// training holds out every tenth episode, so it needs ten at least).
    #[arg(long, default_value_t = 16)]
    segment: usize,
    /// Samples per plan (0: each robot's served default).
    #[arg(long, default_value_t = 0)]
    samples: u32,
    /// Fine-tuning steps of the candidate (stage 2).
    #[arg(long, default_value_t = 4000)]
    train_steps: usize,
    /// Learning rate of the fine-tuning.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Batch size of the fine-tuning.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Dev-world episodes per robot for the before/after comparison (stage 4).
    #[arg(long, default_value_t = 25)]
    eval_episodes: usize,
    /// Dev worlds those episodes are spread over (indices from --dev-world).
    #[arg(long, default_value_t = 5)]
    eval_worlds: u64,
    /// First dev world index.
    #[arg(long, default_value_t = 0)]
    dev_world: u64,
    /// Windows and collided steps each model needs before the rule decides.
    #[arg(long, default_value_t = 200)]
    min_windows: u64,
    /// See --min-windows.
    #[arg(long, default_value_t = 20)]
    min_collisions: u64,
    /// Working directory (captures, candidate, results).
    #[arg(long, default_value = "target/flywheel")]
    out: PathBuf,
    /// hint-train (default: beside this program).
    #[arg(long)]
    train_bin: Option<PathBuf>,
    /// Print the result as JSON only.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy)]
struct Member {
    robot: RobotKind,
    env: EnvKind,
}

fn fleet(spec: &str) -> anyhow::Result<Vec<Member>> {
    spec.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|item| {
            let (r, e) = item
                .trim()
                .split_once(':')
                .with_context(|| format!("--fleet '{item}': expected ROBOT:ENV"))?;
            Ok(Member {
                robot: r.parse().map_err(|e| anyhow::anyhow!("--fleet '{item}': {e}"))?,
                env: e.parse().map_err(|e| anyhow::anyhow!("--fleet '{item}': {e}"))?,
            })
        })
        .collect()
}

fn bar(len: u64, stage: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template("{prefix:>9} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .expect("static template")
            .progress_chars("=> "),
    );
    b.set_prefix(stage.to_string());
    b
}

/// A repository at `into`: links to everything of `base` but its perception model, which is
/// `perception`'s.
fn assemble(base: &Path, perception: &Path, into: &Path) -> anyhow::Result<()> {
    if into.exists() {
        std::fs::remove_dir_all(into).with_context(|| format!("clearing {}", into.display()))?;
    }
    std::fs::create_dir_all(into)?;
    let abs = |p: &Path| std::fs::canonicalize(p).with_context(|| format!("{}", p.display()));
    for e in std::fs::read_dir(base).with_context(|| format!("{}", base.display()))? {
        let e = e?;
        let name = e.file_name();
        if name == "perception" {
            continue;
        }
        std::os::unix::fs::symlink(abs(&e.path())?, into.join(&name))?;
    }
    std::os::unix::fs::symlink(abs(perception)?, into.join("perception"))?;
    Ok(())
}

/// A running server with capture (and a shadow candidate) on `repository`.
struct Running {
    runtime: tokio::runtime::Runtime,
    local: hint_server::service::LocalServer,
}

fn serve(
    repository: &Path,
    capture: Option<(&Path, usize)>,
    shadow: Option<&Path>,
) -> anyhow::Result<Running> {
    let runtime = tokio::runtime::Runtime::new()?;
    let config = ServerConfig {
        models: repository.to_path_buf(),
        device: DeviceChoice::Cpu,
        max_queue: 256,
        capture: capture.map(|(d, segment)| CaptureConfig {
            fraction: 1.0,
            segment,
            ..CaptureConfig::new(d.to_string_lossy())
        }),
        shadow: shadow.map(|r| ShadowConfig { repository: r.to_path_buf(), plan_fraction: 0.1 }),
        ..ServerConfig::default()
    };
    let server = Server::new(config)
        .with_context(|| format!("starting a server on {}", repository.display()))?;
    let local = runtime.block_on(server.spawn("127.0.0.1:0".parse()?))?;
    Ok(Running { runtime, local })
}

impl Running {
    fn stop(self) -> anyhow::Result<()> {
        self.runtime.block_on(self.local.stop())?;
        Ok(())
    }
}

/// One episode's outcome, and the perception versions its plans came back with.
#[derive(Clone, Debug)]
struct Outcome {
    success: bool,
    collided: bool,
    versions: Vec<String>,
}

/// Drives every member's episodes (each in its own thread) through `url`; reports every step
/// when `report`. Returns per member its episodes' outcomes, in scenario order.
#[allow(clippy::type_complexity)]
fn drive(
    url: &str,
    members: &[Member],
    scenarios: &dyn Fn(Member) -> Vec<Scenario>,
    (samples, explore, report): (u32, f32, bool),
    progress: &ProgressBar,
) -> anyhow::Result<Vec<Vec<Outcome>>> {
    let done = Arc::new(AtomicUsize::new(0));
    std::thread::scope(|scope| {
        let handles: Vec<_> = members
            .iter()
            .map(|&m| {
                let list = scenarios(m);
                let done = done.clone();
                scope.spawn(move || -> anyhow::Result<Vec<Outcome>> {
                    let runtime = tokio::runtime::Builder::new_multi_thread()
                        .worker_threads(1)
                        .enable_all()
                        .build()?;
                    let cfg = ClientConfig {
                        timeout: Duration::from_secs(60),
                        ..ClientConfig::default()
                    };
                    let client = runtime.block_on(Client::connect(url, cfg))?;
                    let mut planner =
                        GrpcPlanner::new(client, runtime.handle().clone(), m.robot.name(), samples);
                    let mut reporter = report.then(|| OutcomeReporter::new(&mut planner));
                    let mut out = Vec::new();
                    for (i, s) in list.iter().enumerate() {
                        let mut rec = |row: Step| -> Result<(), String> {
                            if let Some(r) = reporter.as_mut() {
                                r.row(&row).map_err(|e| format!("reporting: {e}"))?;
                            }
                            Ok(())
                        };
                        let e = run_episode_recorded(
                            s,
                            &mut planner,
                            i as u64,
                            if report { explore } else { 0.0 },
                            Some(&mut rec),
                        )
                        .map_err(anyhow::Error::msg)?;
                        out.push(Outcome {
                            success: e.success,
                            collided: e.collided,
                            versions: std::mem::take(&mut planner.versions),
                        });
                        done.fetch_add(1, Ordering::Relaxed);
                        progress.set_position(done.load(Ordering::Relaxed) as u64);
                    }
                    if let Some(r) = reporter {
                        r.finish().context("reporting")?;
                    }
                    Ok(out)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a robot thread panicked"))))
            .collect()
    })
}

fn training_scenarios(
    first: u64,
    worlds: u64,
    episodes: usize,
) -> impl Fn(Member) -> Vec<Scenario> {
    move |m: Member| {
        (0..worlds)
            .flat_map(|w| {
                Scenario::fixed(m.env, WorldSplit::Train.seed(first + w), m.robot, episodes)
            })
            .collect()
    }
}

/// Runs the loop.
///
/// # Errors
/// A missing binary or model, a server that does not start, a failed drive or training run.
pub fn run(a: FlywheelArgs) -> anyhow::Result<()> {
    let members = fleet(&a.fleet)?;
    if members.is_empty()
        || a.episodes == 0
        || a.worlds == 0
        || a.eval_episodes == 0
        || a.segment == 0
    {
        bail!(
            "--fleet, --episodes, --worlds, --eval-episodes and --segment must not be empty or 0"
        );
    }
    WorldSplit::Train
        .check_indices(a.world, 2 * a.worlds)
        .map_err(|e| anyhow::anyhow!("--world: {e}"))?;
    WorldSplit::Dev
        .check_indices(a.dev_world, a.eval_worlds)
        .map_err(|e| anyhow::anyhow!("--dev-world: {e}"))?;
    let base = a.from.clone().unwrap_or_else(hint_engine::models::default_repository);
    let train_bin =
        crate::sibling_binary(a.train_bin.as_deref(), "hint-train", "hint-models", "--train-bin")?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let out = std::fs::canonicalize(&a.out)?;
    let start_perception = a.perception.clone().unwrap_or_else(|| base.join("perception"));
    let start = out.join("start");
    assemble(&base, &start_perception, &start)?;
    let quiet = a.json;
    let mut stages = serde_json::Map::new();

    // 1. Drive with capture and reports.
    let t = Instant::now();
    let capture = out.join("capture");
    if capture.exists() {
        std::fs::remove_dir_all(&capture)?;
    }
    let server = serve(&start, Some((&capture, a.segment)), None)?;
    let n = (members.len() * a.episodes * a.worlds as usize) as u64;
    let b = bar(n, "drive", quiet);
    let driven = drive(
        &server.local.url(),
        &members,
        &training_scenarios(a.world, a.worlds, a.episodes),
        (a.samples, a.explore, true),
        &b,
    )?;
    let capturing = server.local.handle.capture().context("the server captures")?;
    server.stop()?;
    b.finish();
    // Stopped: the writer has joined and written everything.
    let (rows, dropped) = (capturing.written.rows.load(Ordering::Relaxed), capturing.dropped());
    stages.insert(
        "drive".into(),
        json!({ "seconds": t.elapsed().as_secs_f64(), "episodes": n, "rows_captured": rows,
                "dropped": dropped,
                "collisions": driven.iter().flatten().filter(|o| o.collided).count() }),
    );

    // 2. Train the candidate from the captures.
    let t = Instant::now();
    let candidate = out.join("candidate");
    let perception = out.join("candidate-perception");
    let manifest: Value = serde_json::from_slice(
        &std::fs::read(start_perception.join("manifest.json"))
            .with_context(|| format!("{}", start_perception.display()))?,
    )?;
    let attention = manifest["tensors"].get("head.attend.weight").is_some();
    let version = format!("{}-fleet", manifest["version"].as_str().unwrap_or("0"));
    if !quiet {
        eprintln!(
            "    train: fine-tuning {} on the captures ({} steps)",
            start_perception.display(),
            a.train_steps
        );
    }
    let mut cmd = Command::new(&train_bin);
    cmd.arg("perception")
        .arg("--data")
        .arg(&capture)
        .arg("--init")
        .arg(&start_perception)
        .arg("--out")
        .arg(&perception)
        .args(["--force", "--name", "perception-fleet", "--model-version", &version])
        .args(["--steps", &a.train_steps.to_string(), "--lr", &a.lr.to_string()])
        .args(["--batch-size", &a.batch_size.to_string()])
        .args(["--val-every", &(a.train_steps / 2).max(1).to_string()]);
    if attention {
        cmd.arg("--attention");
    }
    if quiet {
        cmd.stderr(std::process::Stdio::null()).stdout(std::process::Stdio::null());
    }
    let status = cmd.status().with_context(|| format!("running {}", train_bin.display()))?;
    if !status.success() {
        bail!("hint-train failed on the captures in {}", capture.display());
    }
    assemble(&base, &perception, &candidate)?;
    stages.insert(
        "train".into(),
        json!({ "seconds": t.elapsed().as_secs_f64(), "steps": a.train_steps, "version": version }),
    );

    // 3. Shadow the candidate on further drives; promote it by the rule.
    let t = Instant::now();
    let shadow_capture = out.join("capture-shadow");
    if shadow_capture.exists() {
        std::fs::remove_dir_all(&shadow_capture)?;
    }
    let server = serve(&start, Some((&shadow_capture, a.segment)), Some(&candidate))?;
    let n = (members.len() * a.shadow_episodes * a.worlds as usize) as u64;
    let b = bar(n, "shadow", quiet);
    drive(
        &server.local.url(),
        &members,
        &training_scenarios(a.world + a.worlds, a.worlds, a.shadow_episodes),
        (a.samples, a.explore, true),
        &b,
    )?;
    b.finish();
    // The shadow judges episodes as the writer joins them: wait until it has them all.
    let shadow = server.local.handle.shadow().context("the shadow is running")?;
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut last = (u64::MAX, Instant::now());
    loop {
        let r = shadow.report();
        let judged = r.episodes;
        if last.0 == judged && last.1.elapsed() > Duration::from_secs(15)
            || Instant::now() > deadline
        {
            break;
        }
        if last.0 != judged {
            last = (judged, Instant::now());
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    let report = shadow.report();
    let decision = verdict(&report, a.min_windows, a.min_collisions);
    let promoted = match decision {
        Ok(true) => Some(server.runtime.block_on(server.local.handle.promote())?),
        _ => None,
    };
    let models: Vec<Value> = report
        .models
        .iter()
        .map(|m| {
            json!({ "role": m.role, "version": m.perception_version, "windows": m.windows,
                         "collisions": m.collisions,
                         "auc": if m.auc.is_finite() { json!(m.auc) } else { Value::Null },
                         "brier": m.brier })
        })
        .collect();
    stages.insert(
        "shadow".into(),
        json!({ "seconds": t.elapsed().as_secs_f64(), "episodes": n, "models": models,
                "plans_compared": report.plans_compared,
                "first_action_differs": report.first_action_differs,
                "rule": RULE, "better": decision.as_ref().ok(), "undecided": decision.as_ref().err(),
                "promoted": promoted.as_ref().map(|p| p.perception_version.clone()) }),
    );

    // The promoted server answers with the candidate's version from now on.
    let versions_after: std::collections::BTreeSet<String> = {
        let b = ProgressBar::hidden();
        let probe = training_scenarios(a.world, 1, 1);
        drive(&server.local.url(), &members, &probe, (a.samples, 0.0, false), &b)?
            .into_iter()
            .flatten()
            .flat_map(|o| o.versions)
            .collect()
    };
    server.stop()?;

    // 4. Dev-world success before (the start models) and after (what is served now), paired:
    // the same episodes on fresh servers without capture.
    let t = Instant::now();
    let per_world = a.eval_episodes.div_ceil(a.eval_worlds as usize);
    let dev = |m: Member| -> Vec<Scenario> {
        (0..a.eval_worlds)
            .flat_map(|w| {
                Scenario::fixed(m.env, WorldSplit::Dev.seed(a.dev_world + w), m.robot, per_world)
            })
            .take(a.eval_episodes)
            .collect()
    };
    let n = (members.len() * a.eval_episodes) as u64;
    let served_now = if promoted.is_some() { &candidate } else { &start };
    let b = bar(n, "before", quiet);
    let s = serve(&start, None, None)?;
    let before = drive(&s.local.url(), &members, &dev, (a.samples, 0.0, false), &b)?;
    s.stop()?;
    b.finish();
    let b = bar(n, "after", quiet);
    let s = serve(served_now, None, None)?;
    let after = drive(&s.local.url(), &members, &dev, (a.samples, 0.0, false), &b)?;
    s.stop()?;
    b.finish();
    let mut cells = Vec::new();
    let (mut all_b, mut all_a, mut won, mut lost, mut total) = (0, 0, 0, 0, 0);
    for (i, m) in members.iter().enumerate() {
        let (bs, af) = (&before[i], &after[i]);
        let kb = bs.iter().filter(|o| o.success).count();
        let ka = af.iter().filter(|o| o.success).count();
        let w = bs.iter().zip(af).filter(|(x, y)| !x.success && y.success).count();
        let l = bs.iter().zip(af).filter(|(x, y)| x.success && !y.success).count();
        (all_b, all_a, won, lost, total) =
            (all_b + kb, all_a + ka, won + w, lost + l, total + bs.len());
        cells.push(json!({
            "robot": m.robot.name(), "env": m.env.name(), "episodes": bs.len(),
            "before": kb as f64 / bs.len() as f64, "before_wilson95": wilson95(kb, bs.len()),
            "after": ka as f64 / af.len() as f64, "after_wilson95": wilson95(ka, af.len()),
            "won": w, "lost": l,
            "collisions_before": bs.iter().filter(|o| o.collided).count(),
            "collisions_after": af.iter().filter(|o| o.collided).count(),
            "after_versions": af.iter().flat_map(|o| o.versions.clone()).collect::<std::collections::BTreeSet<_>>(),
        }));
    }
    // The paired difference's 95 % interval (normal approximation on the per-episode
    // differences, which are -1, 0 or 1).
    let nn = total as f64;
    let mean = (won as f64 - lost as f64) / nn;
    let var = ((won + lost) as f64 / nn - mean * mean).max(0.0);
    let half = 1.959_964 * (var / nn).sqrt();
    stages.insert(
        "evaluate".into(),
        json!({ "seconds": t.elapsed().as_secs_f64(), "episodes": 2 * n }),
    );
    let result = json!({
        "fleet": a.fleet,
        "start_perception": start_perception.display().to_string(),
        "candidate": candidate.display().to_string(),
        "stages": stages,
        "dev": {
            "cells": cells,
            "before": all_b as f64 / nn, "before_wilson95": wilson95(all_b, total),
            "after": all_a as f64 / nn, "after_wilson95": wilson95(all_a, total),
            "won": won, "lost": lost,
            "difference": mean, "difference95": [mean - half, mean + half],
        },
        "rule": RULE,
        "versions_after_promotion": versions_after,
    });
    std::fs::write(out.join("flywheel.json"), serde_json::to_string_pretty(&result)?)?;
    chart(&result, &out.join("flywheel.png"))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&result)?);
        return Ok(());
    }
    println!(
        "{:<16} {:<11} {:>8} {:>8} {:>8} {:>4} {:>4}",
        "robot", "env", "episodes", "before", "after", "won", "lost"
    );
    for c in result["dev"]["cells"].as_array().into_iter().flatten() {
        println!(
            "{:<16} {:<11} {:>8} {:>7.1}% {:>7.1}% {:>4} {:>4}",
            c["robot"].as_str().unwrap_or(""),
            c["env"].as_str().unwrap_or(""),
            c["episodes"],
            100.0 * c["before"].as_f64().unwrap_or(0.0),
            100.0 * c["after"].as_f64().unwrap_or(0.0),
            c["won"],
            c["lost"]
        );
    }
    println!(
        "dev success {:.1} % -> {:.1} % ({won} won, {lost} lost; difference {:+.1} points, 95 % \
         interval {:+.1} .. {:+.1}); promoted: {}",
        100.0 * all_b as f64 / nn,
        100.0 * all_a as f64 / nn,
        100.0 * mean,
        100.0 * (mean - half),
        100.0 * (mean + half),
        promoted.map_or("no".to_string(), |p| p.perception_version)
    );
    for (name, s) in &stages {
        println!("  {name}: {:.0} s", s["seconds"].as_f64().unwrap_or(0.0));
    }
    println!("{}", out.join("flywheel.json").display());
    Ok(())
}

/// The rule's verdict on a shadow report: `Ok(true)` better, `Ok(false)` not, `Err` not enough
/// data (why).
///
/// # Errors
/// Too few windows or collisions judged for a model, or no AUC.
pub fn verdict(
    r: &hint_client::pb::ShadowReport,
    min_windows: u64,
    min_collisions: u64,
) -> Result<bool, String> {
    let pick = |role: &str| -> Result<&hint_client::pb::ShadowModel, String> {
        let models: Vec<_> = r.models.iter().filter(|m| m.role == role).collect();
        match models.as_slice() {
            [m] => Ok(*m),
            [] => Err(format!("no {role} model judged yet")),
            _ => Err(format!("several {role} versions judged (a reload in between)")),
        }
    };
    let (s, c) = (pick("served")?, pick("candidate")?);
    for m in [s, c] {
        if m.windows < min_windows || m.collisions < min_collisions {
            return Err(format!(
                "{} {} has {} windows and {} collided steps judged; the rule needs {} and {}",
                m.role, m.perception_version, m.windows, m.collisions, min_windows, min_collisions
            ));
        }
        if !m.auc.is_finite() {
            return Err(format!("{} {} has no AUC yet", m.role, m.perception_version));
        }
    }
    Ok(c.auc > s.auc && c.brier <= s.brier)
}

fn chart(result: &Value, path: &Path) -> anyhow::Result<()> {
    use hint_models::plot::{BarSeries, grouped_bars};
    use plotters::style::RGBColor;
    let cells = result["dev"]["cells"].as_array().cloned().unwrap_or_default();
    let mut groups: Vec<String> = cells
        .iter()
        .map(|c| {
            format!("{} {}", c["robot"].as_str().unwrap_or(""), c["env"].as_str().unwrap_or(""))
        })
        .collect();
    groups.push("fleet".into());
    let series = |key: &str| -> Vec<Option<f64>> {
        cells.iter().map(|c| c[key].as_f64()).chain([result["dev"][key].as_f64()]).collect()
    };
    grouped_bars(
        path,
        "dev-world success before and after the fleet's data",
        &groups,
        &[
            BarSeries {
                name: "start models".into(),
                colour: RGBColor(150, 150, 150),
                values: series("before"),
            },
            BarSeries {
                name: "after the loop".into(),
                colour: RGBColor(30, 110, 200),
                values: series("after"),
            },
        ],
    )
}
