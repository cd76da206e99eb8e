//! `hint-robot`: simulated robots (hint-sim) driven closed loop through a `hint-server`, one or a
//! whole mixed fleet at once. Each robot renders its camera, sends a Plan request with its own
//! robot id (so the server uses its dynamics model), executes the first action and repeats, from
//! fixed start poses to a goal region; per robot it prints success, collisions and plan latency
//! (round trip, as the robot sees it).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Parser;
use hint_client::{Client, ClientConfig, image, pb};
use hint_sim::closed_loop::{Episode, Observation, PlanReply, PlanSource, Scenario, run_episode};
use hint_sim::{EnvKind, RobotKind};
use serde::Serialize;

/// Drive simulated robots through a hint-server.
#[derive(Parser, Clone)]
#[command(version)]
struct Args {
    /// Server URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Robot (when no --fleet is given).
    #[arg(long, default_value = "jackal")]
    robot: String,
    /// Environment family.
    #[arg(long, default_value = "urban")]
    env: String,
    /// Start poses per robot (fixed by --world-seed).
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
    /// World seed of the fixed scenarios.
    #[arg(long, default_value_t = 1)]
    world_seed: u64,
    /// Samples per plan (0: the server's default, 4096).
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

/// Plans over gRPC for one robot.
struct GrpcPlanner {
    client: Client,
    runtime: tokio::runtime::Handle,
    robot: String,
    planner: pb::PlannerKind,
    samples: u32,
    stack_previous: bool,
}

impl PlanSource for GrpcPlanner {
    fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String> {
        let req = pb::PlanRequest {
            robot: self.robot.clone(),
            image: Some(image(obs.image.to_vec())),
            previous_image: self.stack_previous.then(|| image(obs.previous.to_vec())),
            state: obs.state.to_vec(),
            goal: Some(pb::Goal { x: obs.goal[0], y: obs.goal[1] }),
            planner: self.planner as i32,
            mppi: Some(pb::MppiParams { samples: self.samples, ..Default::default() }),
            warm_start: obs.warm_start.map(<[f32]>::to_vec).unwrap_or_default(),
            seed: obs.seed,
            ..Default::default()
        };
        let reply = self
            .runtime
            .block_on(self.client.plan(req))
            .map_err(|e| format!("plan for {}: {e}", self.robot))?;
        Ok(PlanReply { first_action: reply.first_action, plan: reply.actions })
    }
}

/// One episode in the JSON (`robots[].runs`).
#[derive(Serialize)]
struct Run {
    start: usize,
    trial: usize,
    success: bool,
    collided: bool,
    steps: usize,
    final_distance: f32,
}

/// Per-robot results (the JSON's `robots` entries).
#[derive(Serialize)]
struct RobotResult {
    robot: String,
    env: String,
    planner: String,
    episodes: usize,
    successes: usize,
    success_rate: f64,
    collisions: usize,
    p50_ms: f64,
    p99_ms: f64,
    steps: usize,
    /// Index into `runs` of the median episode.
    median_run: usize,
    runs: Vec<Run>,
}

/// The median episode: ranked by final distance to the goal, then by steps.
fn median_episode(episodes: &[Episode]) -> usize {
    let mut order: Vec<usize> = (0..episodes.len()).collect();
    order.sort_by(|&a, &b| {
        let (ea, eb) = (&episodes[a], &episodes[b]);
        ea.final_distance.total_cmp(&eb.final_distance).then(ea.steps.cmp(&eb.steps))
    });
    order.get(order.len() / 2).copied().unwrap_or(0)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn summarize(m: &Member, episodes: &[Episode], trials: usize) -> RobotResult {
    let mut ms: Vec<f64> = episodes.iter().flat_map(|e| e.plan_ms.iter().copied()).collect();
    ms.sort_by(f64::total_cmp);
    let successes = episodes.iter().filter(|e| e.success).count();
    RobotResult {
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
        runs: episodes
            .iter()
            .enumerate()
            .map(|(i, e)| Run {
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

fn save_png(
    dir: &std::path::Path,
    m: &Member,
    name: &str,
    s: &Scenario,
    e: &Episode,
) -> anyhow::Result<()> {
    use hint_sim::viz::{draw_path, draw_robot, draw_world};
    let (mut canvas, proj) = draw_world(&s.world, 600);
    let spec = m.robot.spec();
    let goal = proj.to_px(s.goal);
    let r = s.goal_radius * proj.scale;
    for k in 0..64 {
        let (a0, a1) = (
            k as f32 / 64.0 * std::f32::consts::TAU,
            (k + 1) as f32 / 64.0 * std::f32::consts::TAU,
        );
        canvas.line(
            (goal.0 + r * a0.cos(), goal.1 + r * a0.sin()),
            (goal.0 + r * a1.cos(), goal.1 + r * a1.sin()),
            [40, 200, 60],
            2,
        );
    }
    let colour = if e.success { [30, 120, 255] } else { [230, 40, 40] };
    draw_path(&mut canvas, &proj, &e.path, colour);
    draw_robot(&mut canvas, &proj, &spec, s.start, [255, 200, 0]);
    let path =
        dir.join(format!("{}-{}-{}-{name}.png", m.robot.name(), m.env.name(), m.planner_name));
    canvas.save_png(&path)
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let fleet = members(&a)?;
    if a.episodes == 0 || a.trials == 0 {
        bail!("--episodes and --trials must be at least 1");
    }
    if let Some(dir) = &a.png {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let runtime = tokio::runtime::Runtime::new()?;
    let config =
        ClientConfig { timeout: Duration::from_millis(a.timeout_ms), ..ClientConfig::default() };
    let mut client = runtime
        .block_on(Client::connect(&a.server, config))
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
            a.server,
            info.backend,
            a.episodes
        );
    }
    // Every robot runs in its own thread; all of them plan through the same server at once.
    let results: Vec<anyhow::Result<RobotResult>> = std::thread::scope(|scope| {
        let handles: Vec<_> = fleet
            .iter()
            .map(|m| {
                let (client, handle, a) = (client.clone(), runtime.handle().clone(), &a);
                scope.spawn(move || -> anyhow::Result<RobotResult> {
                    let mut source = GrpcPlanner {
                        client,
                        runtime: handle,
                        robot: m.robot.name().into(),
                        planner: m.planner,
                        samples: a.samples,
                        stack_previous,
                    };
                    let scenarios = Scenario::fixed(m.env, a.world_seed, m.robot, a.episodes);
                    let mut episodes = Vec::new();
                    for (i, s) in scenarios.iter().enumerate() {
                        for t in 0..a.trials {
                            let seed = (i + 1000 * t) as u64;
                            let e =
                                run_episode(s, &mut source, seed).map_err(anyhow::Error::msg)?;
                            if let (Some(dir), false) = (&a.png, a.png_median) {
                                let name =
                                    if a.trials == 1 { i.to_string() } else { format!("{i}-{t}") };
                                save_png(dir, m, &name, s, &e)?;
                            }
                            episodes.push(e);
                        }
                    }
                    let result = summarize(m, &episodes, a.trials);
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
    let results: Vec<RobotResult> = results.into_iter().collect::<anyhow::Result<_>>()?;
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "server": a.server, "backend": info.backend, "robots": results })
            )?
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
