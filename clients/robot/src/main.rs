//! `hint-robot`: simulated robots (hint-sim) driven closed loop through a `hint-server`, one or a
//! whole mixed fleet at once. Each robot renders its camera, sends a Plan request with its own
//! robot id (so the server uses its dynamics model), executes the first action and repeats, from
//! fixed start poses to a goal region; per robot it prints success, collisions and plan latency
//! (round trip, as the robot sees it). With `--record DIR` each robot also logs its drive as
//! a dataset (`DIR/<robot>-<env>`), as a real fleet logs on-policy data for the next round of
//! training; `--explore` adds exploration noise to the executed actions.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Parser;
use hint_client::{Client, ClientConfig, TlsOptions, pb, read_token};
use hint_robot::{GrpcPlanner, OutcomeReporter};
use hint_sim::closed_loop::{
    Episode, Scenario, draw_episode, median_episode, run_episode_recorded,
};
use hint_sim::dataset::{DatasetMeta, DatasetWriter, Step, WriteOptions};
use hint_sim::report::{FleetReport, RobotReport, RunReport, percentile};
use hint_sim::{EnvKind, RobotKind, WorldSplit};

/// Drive simulated robots through a hint-server.
#[derive(Parser, Clone)]
#[command(version)]
struct Args {
    /// Server URL (https:// with --ca for TLS); several replicas comma-separated or repeated:
    /// plans go round-robin over the healthy ones and fail over when one stops.
    #[arg(long, value_delimiter = ',', default_value = "http://127.0.0.1:50051")]
    server: Vec<String>,
    /// CA certificate (PEM) that signed the server's certificate (for https:// URLs).
    #[arg(long)]
    ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS.
    #[arg(long, requires = "key", requires = "ca")]
    cert: Option<PathBuf>,
    /// Client key (PEM) for mutual TLS.
    #[arg(long, requires = "cert")]
    key: Option<PathBuf>,
    /// Name to check the server's certificate against (default: the URL's host).
    #[arg(long, requires = "ca")]
    tls_domain: Option<String>,
    /// File holding this robot's bearer token (`hint-server token --token-out`).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Make every address a --server name resolves to a replica (a Kubernetes headless
    /// Service's name resolves to all its pods).
    #[arg(long)]
    resolve_all: bool,
    /// Robot (when no --fleet is given).
    #[arg(long, default_value = "jackal")]
    robot: String,
    /// Environment family.
    #[arg(long, default_value = "urban")]
    env: String,
    /// Start poses per robot and world (fixed by the world seed).
    #[arg(long, default_value_t = 3)]
    episodes: usize,
    /// Trials from each start pose (trial t plans with seeds offset by 1000 t, and the
    /// simulator's actuation noise differs too); episodes run = episodes x trials.
    #[arg(long, default_value_t = 1)]
    trials: usize,
    /// hint-mppi, hint-cem or hierarchy.
    #[arg(long, default_value = "hint-mppi")]
    planner: String,
    /// Several robots at once: `robot[:env[:planner]],...`, e.g.
    /// `car-right-only:room,jackal-limited:urban,drone-fast:urban`.
    #[arg(long)]
    fleet: Option<String>,
    /// Seed of the first world of the fixed scenarios. The default is the first test world
    /// (hint_sim::split: training worlds 0..1e6 hold the datasets, dev worlds 1e6..2e6 are
    /// for tuning, test worlds 2e6..3e6 for reporting).
    #[arg(long, default_value_t = 2_000_000)]
    world_seed: u64,
    /// Worlds to drive in (seeds WORLD_SEED, WORLD_SEED+1, ...), --episodes start poses each.
    #[arg(long, default_value_t = 1)]
    worlds: u64,
    /// Samples per plan (0: the server's default for the robot, its serving profile's).
    #[arg(long, default_value_t = 0)]
    samples: u32,
    /// Deadline of each plan request, milliseconds.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
    /// Write a top-down trajectory PNG per episode into this folder.
    #[arg(long)]
    png: Option<PathBuf>,
    /// With --png: only each robot's median episode (ranked by final distance to the goal,
    /// then steps), named `<robot>-<env>-<planner>-median.png`.
    #[arg(long, requires = "png")]
    png_median: bool,
    /// Log every robot's drive as a dataset in DIR/ROBOT-ENV (on-policy training data;
    /// only in training worlds, seeds below 1,000,000).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Exploration noise added to each executed action, as a fraction of half the action
    /// range (Gaussian, clipped to the bounds); for --record and --report.
    #[arg(long, default_value_t = 0.0)]
    explore: f32,
    /// Report every executed step to the server (the Report RPC), as a real robot reports from
    /// its sensors: the plan it came from, the action executed, the odometry pose change and
    /// whether the bump sensor fired. A server started with --capture joins them to the plans
    /// it captured into training data.
    #[arg(long)]
    report: bool,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// One fleet member.
#[derive(Clone, Debug)]
struct Member {
    robot: RobotKind,
    env: EnvKind,
    planner: pb::PlannerKind,
    planner_name: String,
}

fn planner_kind(name: &str) -> anyhow::Result<pb::PlannerKind> {
    Ok(match name {
        "hint-mppi" => pb::PlannerKind::HintMppi,
        "hint-cem" => pb::PlannerKind::HintCem,
        "hierarchy" => pb::PlannerKind::Hierarchy,
        _ => bail!("unknown planner '{name}'; valid: hint-mppi, hint-cem, hierarchy"),
    })
}

fn members(a: &Args) -> anyhow::Result<Vec<Member>> {
    let spec = a.fleet.clone().unwrap_or_else(|| format!("{}:{}:{}", a.robot, a.env, a.planner));
    spec.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|item| {
            let mut parts = item.trim().split(':');
            let robot = parts.next().unwrap_or_default();
            let env = parts.next().unwrap_or(&a.env);
            let planner = parts.next().unwrap_or(&a.planner);
            Ok(Member {
                robot: robot.parse().map_err(|e| anyhow::anyhow!("--fleet '{item}': {e}"))?,
                env: env.parse().map_err(|e| anyhow::anyhow!("--fleet '{item}': {e}"))?,
                planner: planner_kind(planner).with_context(|| format!("--fleet '{item}'"))?,
                planner_name: planner.to_string(),
            })
        })
        .collect()
}

fn summarize(m: &Member, episodes: &[Episode], trials: usize, backends: &[String]) -> RobotReport {
    let mut ms: Vec<f64> = episodes.iter().flat_map(|e| e.plan_ms.iter().copied()).collect();
    ms.sort_by(f64::total_cmp);
    let successes = episodes.iter().filter(|e| e.success).count();
    RobotReport {
        robot: m.robot.name().into(),
        env: m.env.name().into(),
        planner: m.planner_name.clone(),
        episodes: episodes.len(),
        successes,
        success_rate: successes as f64 / episodes.len().max(1) as f64,
        collisions: episodes.iter().filter(|e| e.collided).count(),
        p50_ms: percentile(&ms, 0.5),
        p99_ms: percentile(&ms, 0.99),
        steps: episodes.iter().map(|e| e.steps).sum(),
        median_run: median_episode(episodes),
        backends: backends.to_vec(),
        runs: episodes
            .iter()
            .enumerate()
            .map(|(i, e)| RunReport {
                start: i / trials,
                trial: i % trials,
                success: e.success,
                collided: e.collided,
                steps: e.steps,
                final_distance: e.final_distance,
            })
            .collect(),
    }
}

/// One robot's on-policy log.
struct Log {
    writer: DatasetWriter,
    episode: u32,
}

impl Log {
    fn create(dir: &std::path::Path, m: &Member, a: &Args) -> anyhow::Result<Self> {
        let meta = DatasetMeta::simulated(
            m.robot,
            m.env,
            &format!("on-policy {} (explore {})", m.planner_name, a.explore),
            (a.world_seed, a.worlds),
            &format!("hint-robot {}", env!("CARGO_PKG_VERSION")),
        );
        let out = dir.join(format!("{}-{}", m.robot.name(), m.env.name()));
        let options = WriteOptions { force: true, ..WriteOptions::default() };
        let writer = DatasetWriter::create(&out, meta, options)
            .with_context(|| format!("creating the log {}", out.display()))?;
        Ok(Self { writer, episode: 0 })
    }
}

fn save_png(
    dir: &std::path::Path,
    m: &Member,
    name: &str,
    s: &Scenario,
    e: &Episode,
) -> anyhow::Result<()> {
    let path =
        dir.join(format!("{}-{}-{}-{name}.png", m.robot.name(), m.env.name(), m.planner_name));
    draw_episode(s, e).save_png(&path)
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let fleet = members(&a)?;
    if a.episodes == 0 || a.trials == 0 || a.worlds == 0 {
        bail!("--episodes, --trials and --worlds must be at least 1");
    }
    if !(a.explore.is_finite() && a.explore >= 0.0) {
        bail!("--explore must be a non-negative number, got {}", a.explore);
    }
    if a.record.is_some() {
        WorldSplit::check_training(a.world_seed, a.worlds)
            .map_err(|e| anyhow::anyhow!("--record logs training data: {e}"))?;
    }
    if let Some(dir) = &a.png {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let runtime = tokio::runtime::Runtime::new()?;
    let config = ClientConfig {
        timeout: Duration::from_millis(a.timeout_ms),
        tls: a.ca.clone().map(|ca| TlsOptions {
            ca,
            identity: a.cert.clone().zip(a.key.clone()),
            domain: a.tls_domain.clone(),
        }),
        token: a.token_file.as_deref().map(read_token).transpose()?,
        resolve_all: a.resolve_all,
        ..ClientConfig::default()
    };
    let mut client = runtime
        .block_on(Client::connect_many(&a.server, config))
        .with_context(|| "is hint-server running? start it with `hint-server`")?;
    let info = runtime.block_on(client.list_robots())?;
    let served: Vec<String> = info.robots.iter().map(|r| r.robot.clone()).collect();
    for m in &fleet {
        if !served.contains(&m.robot.name().to_string()) {
            bail!(
                "the server has no dynamics model for '{}'; it serves: {}",
                m.robot.name(),
                served.join(", ")
            );
        }
    }
    let stack_previous = info.perception.as_ref().is_some_and(|p| p.stack_previous);
    if !a.json {
        println!(
            "driving {} robot(s) through {} ({} backend), {} episode(s) each",
            fleet.len(),
            a.server.join(", "),
            info.backend,
            a.episodes
        );
        // Each robot's plans are judged in its own views (`--ensemble tuned`): say which.
        for m in &fleet {
            if let Some(r) = info.robots.iter().find(|r| r.robot == m.robot.name())
                && !r.backend.is_empty()
                && r.backend != info.backend
            {
                println!("  {}: {}", r.robot, r.backend);
            }
        }
    }
    // Every robot runs in its own thread; all of them plan through the same server at once.
    let results: Vec<anyhow::Result<RobotReport>> = std::thread::scope(|scope| {
        let handles: Vec<_> = fleet
            .iter()
            .map(|m| {
                let (client, handle, a) = (client.clone(), runtime.handle().clone(), &a);
                scope.spawn(move || -> anyhow::Result<RobotReport> {
                    let mut source = GrpcPlanner {
                        planner: m.planner,
                        stack_previous,
                        ..GrpcPlanner::new(client, handle, m.robot.name(), a.samples)
                    };
                    let scenarios: Vec<Scenario> = (0..a.worlds)
                        .flat_map(|w| Scenario::fixed(m.env, a.world_seed + w, m.robot, a.episodes))
                        .collect();
                    let mut episodes = Vec::new();
                    let mut log = match &a.record {
                        Some(dir) => Some(Log::create(dir, m, a)?),
                        None => None,
                    };
                    let mut reporter = a.report.then(|| OutcomeReporter::new(&mut source));
                    for (i, s) in scenarios.iter().enumerate() {
                        for t in 0..a.trials {
                            let seed = (i + 1000 * t) as u64;
                            let e = if log.is_some() || reporter.is_some() {
                                let ep = log.as_ref().map_or(0, |l| l.episode);
                                let mut rec = |row: Step| -> Result<(), String> {
                                    if let Some(r) = reporter.as_mut() {
                                        r.row(&row).map_err(|e| format!("reporting: {e}"))?;
                                    }
                                    if let Some(log) = log.as_mut() {
                                        let row = Step { episode: ep, ..row };
                                        log.writer.write(&row).map_err(|e| e.to_string())?;
                                    }
                                    Ok(())
                                };
                                let e = run_episode_recorded(
                                    s,
                                    &mut source,
                                    seed,
                                    a.explore,
                                    Some(&mut rec),
                                );
                                if let Some(log) = log.as_mut() {
                                    log.episode += 1;
                                }
                                e
                            } else {
                                run_episode_recorded(s, &mut source, seed, 0.0, None)
                            }
                            .map_err(anyhow::Error::msg)?;
                            if let (Some(dir), false) = (&a.png, a.png_median) {
                                let name =
                                    if a.trials == 1 { i.to_string() } else { format!("{i}-{t}") };
                                save_png(dir, m, &name, s, &e)?;
                            }
                            episodes.push(e);
                        }
                    }
                    if let Some(log) = log {
                        let manifest = log.writer.finish()?;
                        eprintln!(
                            "recorded {} steps ({} episodes, {} collisions) of {} in {}",
                            manifest.steps, manifest.episodes, manifest.collisions, m.robot, m.env
                        );
                    }
                    if let Some(r) = reporter {
                        let t = r.finish().context("reporting")?;
                        eprintln!(
                            "{}: reported {} steps: {} joined to captured plans, {} not captured, \
                             {} unknown, {} invalid",
                            m.robot,
                            t.accepted + t.uncaptured + t.unknown + t.invalid,
                            t.accepted,
                            t.uncaptured,
                            t.unknown,
                            t.invalid
                        );
                    }
                    let result = summarize(m, &episodes, a.trials, &source.backends);
                    if let (Some(dir), true) = (&a.png, a.png_median) {
                        let k = result.median_run;
                        save_png(dir, m, "median", &scenarios[k / a.trials], &episodes[k])?;
                    }
                    Ok(result)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a robot thread panicked"))))
            .collect()
    });
    let results: Vec<RobotReport> = results.into_iter().collect::<anyhow::Result<_>>()?;
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&FleetReport {
                server: a.server.join(","),
                backend: info.backend.clone(),
                robots: results.clone(),
            })?
        );
    } else {
        println!(
            "{:<16} {:<11} {:<10} {:>8} {:>9} {:>10} {:>8} {:>8}",
            "robot", "env", "planner", "episodes", "successes", "collisions", "p50 ms", "p99 ms"
        );
        for r in &results {
            println!(
                "{:<16} {:<11} {:<10} {:>8} {:>9} {:>10} {:>8.1} {:>8.1}",
                r.robot,
                r.env,
                r.planner,
                r.episodes,
                r.successes,
                r.collisions,
                r.p50_ms,
                r.p99_ms
            );
        }
        if let Some(dir) = &a.png {
            println!("trajectories: {}", dir.display());
        }
    }
    Ok(())
}
