//! `hint-bench plan --profile`: where a served plan's time goes. For each robot, its served
//! configuration as `hint-server` builds it (the views that judge it, its horizon blocks, its
//! default reward, the repository's models) on the CPU evaluator, timed part by part at each
//! sample count: the image encodes (one per view the evaluator holds), the evaluator's stages
//! ([`hint_engine::eval::cpu::profile`]: dynamics MLP, pose embedding, attention, LSTM gates
//! and cell, output layer, view transforms, reward), the planner's own work around them
//! (sampling and the MPPI update), and, through a real server on loopback, the queueing and
//! transport a lone robot's plan adds.
//!
//! Each plan is warm-started from the one before, as a driving robot's are. The evaluator's
//! parts are measured in thread time (summed over the cores) and reported as their share of
//! it, scaled to the evaluator's wall time per plan.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use hint_client::{Client, ClientConfig, image, pb};
use hint_engine::eval::cpu::profile;
use hint_engine::eval::device::{Device, Ensemble};
use hint_engine::eval::{EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput};
use hint_engine::eval::{PackedPerception, views::Views};
use hint_engine::models::PlanModels;
use hint_engine::planner::{self, PlanRequest, PlannerKind, PlannerSettings};
use hint_engine::reward::Reward;
use hint_server::service::{Served, Server, ServerConfig};
use hint_sim::{Camera, EnvKind, RobotKind, RobotSim, World};
use serde_json::{Value, json};

use crate::percentile;

/// What to profile.
pub struct ProfileRun<'a> {
    /// The model repository.
    pub models: &'a std::path::Path,
    /// Robots (all of the repository's when empty).
    pub robots: Vec<String>,
    /// Sample counts.
    pub samples: Vec<usize>,
    /// Timed plans per robot and count (after 3 warm-ups).
    pub iterations: usize,
    /// The device (CPU, at the precision asked for).
    pub device: Device,
    /// The served views.
    pub ensemble: Ensemble,
    /// Seed of the scenes and plans.
    pub seed: u64,
}

/// An evaluator that clocks its inner one's encode and evaluate calls.
struct Timed<'a> {
    inner: &'a dyn Evaluator,
    encode_ns: AtomicU64,
    evaluate_ns: AtomicU64,
}

impl Evaluator for Timed<'_> {
    fn backend(&self) -> String {
        self.inner.backend()
    }
    fn perception(&self) -> &PackedPerception {
        self.inner.perception()
    }
    fn embedding_len(&self) -> usize {
        self.inner.embedding_len()
    }
    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        let t0 = Instant::now();
        let out = self.inner.encode(images);
        self.encode_ns.fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        out
    }
    fn encode_judged(
        &self,
        images: &[ImageInput<'_>],
        judged: &[Views],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        let t0 = Instant::now();
        let out = self.inner.encode_judged(images, judged);
        self.encode_ns.fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        out
    }
    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        let t0 = Instant::now();
        let r = self.inner.evaluate(batch, out);
        self.evaluate_ns.fetch_add(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        r
    }
}

/// A camera frame and state of `robot` at a random free pose of its usual environment.
fn scene(robot: RobotKind, seed: u64) -> (Vec<u8>, Vec<f32>) {
    use rand::SeedableRng;
    let env = match robot.name() {
        n if n.starts_with("car") => EnvKind::Room,
        "kobuki" => EnvKind::Office,
        _ => EnvKind::Urban,
    };
    let world = World::generate(env, seed);
    let spec = robot.spec();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let pose = world.random_free_pose(spec.footprint_radius, spec.collides_above, &mut rng);
    let sim = RobotSim::new(robot, pose);
    let mut img = vec![0u8; hint_sim::IMAGE_BYTES];
    Camera::new(spec.camera).render(&world, sim.pose, sim.camera_height(), &mut img);
    (img, sim.state())
}

/// The served default reward of `robot` (its profile's) towards a goal 6 m ahead and 1 m to
/// the left.
fn served_reward(robot: &hint_engine::models::RobotModel) -> anyhow::Result<Reward> {
    Ok(robot.default_reward([1.0, 6.0]).map_err(anyhow::Error::msg)?.with_goal_radius(1.0))
}

/// One robot at one sample count, in-process.
fn profile_one(
    served: &Served,
    robot: &str,
    k: usize,
    run: &ProfileRun<'_>,
) -> anyhow::Result<Value> {
    let kind: RobotKind = robot.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    let model = served.models.robot(robot).map_err(anyhow::Error::msg)?;
    let in_blocks = model.in_blocks(PlannerKind::HintMppi);
    let timed = Timed {
        inner: &**served.evaluator_for(in_blocks),
        encode_ns: AtomicU64::new(0),
        evaluate_ns: AtomicU64::new(0),
    };
    let views: Views = served.ensemble.views_for(model.views());
    let reward = served_reward(model)?;
    let (img, state) = scene(kind, run.seed);
    let settings = PlannerSettings::of(PlannerKind::HintMppi, k);
    let planner = planner::build(&settings);
    let dynamics = model.planned(in_blocks);
    let mut warm: Option<Vec<f32>> = None;
    let mut times = Vec::with_capacity(run.iterations);
    for i in 0..run.iterations + 3 {
        if i == 3 {
            profile::reset();
            timed.encode_ns.store(0, Ordering::Relaxed);
            timed.evaluate_ns.store(0, Ordering::Relaxed);
        }
        let t0 = Instant::now();
        // As the server encodes it: in the views that judge this robot.
        let image = [ImageInput { current: &img, previous: None }];
        let embedding = timed.encode_judged(&image, &[views])?.remove(0);
        let req = PlanRequest {
            views,
            embedding: &embedding,
            dynamics,
            state: &state,
            reward: &reward,
            warm_start: warm.as_deref(),
            seed: run.seed + i as u64,
        };
        let plan = planner.plan(&timed, &[req])?.remove(0);
        if i >= 3 {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        warm = Some(plan.actions);
    }
    let n = run.iterations as f64;
    let wall: f64 = times.iter().sum::<f64>() / n;
    times.sort_by(f64::total_cmp);
    let encode = timed.encode_ns.load(Ordering::Relaxed) as f64 / n / 1e6;
    let evaluate = timed.evaluate_ns.load(Ordering::Relaxed) as f64 / n / 1e6;
    let totals = profile::totals();
    let thread_ns: u64 = totals.iter().map(|(_, ns)| ns).sum();
    let parts: Vec<Value> = totals
        .iter()
        .map(|(part, ns)| {
            let share = if thread_ns > 0 { *ns as f64 / thread_ns as f64 } else { 0.0 };
            json!({"part": part.name(), "share": share, "ms": share * evaluate})
        })
        .collect();
    Ok(json!({
        "robot": robot,
        "samples": k,
        "views": views.and(served.views).count(),
        "encoded_views": views.count(),
        "in_blocks": in_blocks,
        "horizon": dynamics.horizon,
        "backend": served.backend_for(model, in_blocks),
        "plan_ms_mean": wall,
        "plan_ms_median": percentile(&times, 0.5),
        "encode_ms": encode,
        "evaluate_ms": evaluate,
        "planner_ms": (wall - encode - evaluate).max(0.0),
        "evaluator_thread_ms": thread_ns as f64 / n / 1e6,
        "parts": parts,
    }))
}

/// The same robot and count through a server on loopback, one request at a time: what
/// queueing and the transport add to a lone robot's plan.
async fn served_one(
    url: &str,
    robot: &str,
    k: usize,
    run: &ProfileRun<'_>,
) -> anyhow::Result<Value> {
    let kind: RobotKind = robot.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    let (img, state) = scene(kind, run.seed);
    let config = ClientConfig { timeout: Duration::from_secs(30), ..ClientConfig::default() };
    let mut client = Client::connect(url, config).await?;
    let (mut queue, mut total, mut server_total) = (Vec::new(), Vec::new(), Vec::new());
    let mut warm = Vec::new();
    for i in 0..run.iterations + 3 {
        let req = pb::PlanRequest {
            robot: robot.into(),
            image: Some(image(img.clone())),
            state: state.clone(),
            goal: Some(pb::Goal { x: 1.0, y: 6.0, radius: 1.0 }),
            mppi: Some(pb::MppiParams { samples: k as u32, ..Default::default() }),
            warm_start: std::mem::take(&mut warm),
            seed: run.seed + i as u64,
            ..Default::default()
        };
        let t0 = Instant::now();
        let r = client.plan(req).await?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if i >= 3 {
            let t = r.timings.unwrap_or_default();
            queue.push(t.queue_us as f64 / 1e3);
            server_total.push(t.total_us as f64 / 1e3);
            total.push(ms);
        }
        warm = r.actions;
    }
    for v in [&mut queue, &mut total, &mut server_total] {
        v.sort_by(f64::total_cmp);
    }
    let (round_trip, in_server) = (percentile(&total, 0.5), percentile(&server_total, 0.5));
    Ok(json!({
        "queue_ms_median": percentile(&queue, 0.5),
        "server_ms_median": in_server,
        "round_trip_ms_median": round_trip,
        "transport_ms_median": (round_trip - in_server).max(0.0),
    }))
}

/// Runs the profile; prints a table per robot and count, or the JSON with `json`.
///
/// # Errors
/// Unreadable models, an unknown robot, a failed plan.
pub fn run(run: ProfileRun<'_>, json_only: bool) -> anyhow::Result<()> {
    let models = PlanModels::load(run.models)
        .with_context(|| format!("loading models from {}", run.models.display()))?;
    let robots: Vec<String> = if run.robots.is_empty() {
        models.robots.keys().cloned().collect()
    } else {
        run.robots.clone()
    };
    let device = run.device.clone().with_ensemble(run.ensemble);
    let served = Served::new(models, &device).map_err(anyhow::Error::msg)?;
    profile::enable(true);
    let mut rows = Vec::new();
    for robot in &robots {
        for &k in &run.samples {
            rows.push(profile_one(&served, robot, k, &run)?);
        }
    }
    profile::enable(false);
    // Queueing and transport through a real server with the same settings.
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async {
        let config = ServerConfig {
            models: run.models.to_path_buf(),
            device: hint_engine::eval::device::DeviceChoice::Cpu,
            precision: device.precision,
            ensemble: run.ensemble,
            ..ServerConfig::default()
        };
        let local = Server::new(config)?.spawn("127.0.0.1:0".parse()?).await?;
        let url = local.url();
        for row in &mut rows {
            let robot = row["robot"].as_str().unwrap_or_default().to_string();
            let k = row["samples"].as_u64().unwrap_or(0) as usize;
            row["served"] = served_one(&url, &robot, k, &run).await?;
        }
        local.stop().await?;
        Ok::<_, anyhow::Error>(())
    })?;
    let out = json!({
        "device": device.reason,
        "precision": device.precision.name(),
        "ensemble": run.ensemble.name(),
        "threads": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "iterations": run.iterations,
        "profiles": rows,
    });
    if json_only {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} ({} threads, ensemble {})",
        out["device"].as_str().unwrap_or(""),
        out["threads"],
        run.ensemble.name()
    );
    for r in out["profiles"].as_array().into_iter().flatten() {
        let f = |k: &str| r[k].as_f64().unwrap_or(0.0);
        let s = &r["served"];
        let g = |k: &str| s[k].as_f64().unwrap_or(0.0);
        println!(
            "\n{} K = {} ({}; {} of {} views judge, horizon {}): plan {:.2} ms median, {:.2} mean",
            r["robot"].as_str().unwrap_or(""),
            r["samples"],
            r["backend"].as_str().unwrap_or(""),
            r["views"],
            r["encoded_views"],
            r["horizon"],
            f("plan_ms_median"),
            f("plan_ms_mean"),
        );
        let plan = f("plan_ms_mean").max(1e-9);
        let line = |name: &str, ms: f64| {
            println!("  {name:<34} {ms:>8.2} ms {:>5.1} %", 100.0 * ms / plan)
        };
        line(&format!("image encodes ({} views)", r["encoded_views"]), f("encode_ms"));
        for p in r["parts"].as_array().into_iter().flatten() {
            line(p["part"].as_str().unwrap_or(""), p["ms"].as_f64().unwrap_or(0.0));
        }
        line("sampling and MPPI update", f("planner_ms"));
        println!(
            "  through a server, alone: queue {:.2} ms, in server {:.2} ms, transport {:.2} ms, round trip {:.2} ms",
            g("queue_ms_median"),
            g("server_ms_median"),
            g("transport_ms_median"),
            g("round_trip_ms_median"),
        );
    }
    Ok(())
}
