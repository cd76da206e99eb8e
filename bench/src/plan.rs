//! `hint-bench plan`: latency of one full plan, and the same plan in PyTorch and in JAX. One view
//! of the image, as the PyTorch and JAX twins compute it: the server's default mirror ensemble
//! (`--ensemble mirror`) costs about 1.7x this on the CPU; `hint-bench load` measures it served.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use hint_engine::eval::cpu::Precision;
use hint_engine::eval::device::{Device, DeviceChoice};
use hint_engine::eval::views::Views;
use hint_engine::eval::{Evaluator, ImageInput, PackedDynamics, PackedPerception};
use hint_engine::models::{PlanModels, default_repository};
use hint_engine::planner::{self, PlanRequest, Planner, PlannerKind, PlannerSettings};
use hint_engine::reward::{Reward, RewardKind};
use hint_sim::{Camera, EnvKind, RobotKind, RobotSim, World};
use serde_json::json;

use crate::percentile;

/// Arguments of `hint-bench plan`.
#[derive(Args)]
pub struct PlanArgs {
    /// Sampled action sequences per plan (MPPI), or per later round (CEM).
    #[arg(long, default_value_t = 4096)]
    samples: usize,
    /// Planning horizon; must be the models' horizon (10 for the shipped ones).
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// mppi or cem (HInt's integrated model either way).
    #[arg(long, default_value = "mppi")]
    planner: String,
    /// Robot whose dynamics model is used.
    #[arg(long, default_value = "jackal")]
    robot: String,
    /// Seed of the plans (and of the rendered scene).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Evaluator: cpu, gpu (any adapter, llvmpipe included: then the figures are not
    /// performance figures), or auto (a hardware GPU if there is one, else cpu).
    #[arg(long, value_enum, default_value = "cpu")]
    device: DeviceChoice,
    /// The CPU evaluator's matrix-product arithmetic: fp32, bf16 (needs avx512_bf16) or auto
    /// (bf16 where it is faster: AMX or AMD's avx512_bf16). The PyTorch and JAX comparisons are float32 either way.
    #[arg(long, value_enum, default_value = "fp32")]
    precision: Precision,
    /// Also time batched plans: comma-separated batch sizes (requests planned together in one
    /// evaluator pass, each with its own seed), reported as plans/s per batch size.
    #[arg(long, value_delimiter = ',')]
    batches: Vec<usize>,
    /// Timed plans (after 3 warm-up plans).
    #[arg(long, default_value_t = 30)]
    iterations: usize,
    /// Model repository.
    #[arg(long)]
    models: Option<PathBuf>,
    /// Skip the PyTorch and JAX comparisons.
    #[arg(long)]
    no_torch: bool,
    /// Where each robot's served plan spends its time instead (`--profile`): every robot of the
    /// repository (or those of `--robots`) in its served configuration (views, horizon
    /// blocks, default reward, `--ensemble`) on the CPU evaluator, part by part (image
    /// encodes, dynamics MLP, pose embedding, attention, LSTM gates and cell, output layer,
    /// view transforms, reward, sampling and MPPI update) at each of `--profile-samples`, plus
    /// the queueing and transport of the same plans through a server on loopback.
    #[arg(long)]
    profile: bool,
    /// Robots to profile (comma-separated; default every robot of the repository).
    #[arg(long, value_delimiter = ',')]
    robots: Vec<String>,
    /// Sample counts to profile.
    #[arg(long, value_delimiter = ',', default_value = "1024,4096")]
    profile_samples: Vec<usize>,
    /// The served views to profile (as hint-server's --ensemble).
    #[arg(long, value_enum, default_value = "tuned")]
    ensemble: hint_engine::eval::device::Ensemble,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// Multiply-adds x 2 of one plan: the encoder once, the dynamics MLP and the head per sample.
fn plan_flops(p: &PackedPerception, d: &PackedDynamics, samples: usize) -> f64 {
    let dense = |i: usize, o: usize| 2.0 * (i * o) as f64;
    let mut encoder = 0.0;
    for c in &p.conv {
        encoder += dense(c.dense.input, c.dense.output) * (c.out_hw[0] * c.out_hw[1]) as f64;
    }
    encoder += p.dense.iter().map(|l| dense(l.input, l.output)).sum::<f64>();
    let dynamics: f64 = d.layers.iter().map(|l| dense(l.input, l.output)).sum();
    let step: f64 = p.pose.iter().map(|l| dense(l.input, l.output)).sum::<f64>()
        + dense(p.lstm.input, p.lstm.output)
        + dense(p.out1.input, p.out1.output)
        + dense(p.out2.input, p.out2.output);
    encoder + samples as f64 * (dynamics + step * p.horizon as f64)
}

/// Runs the benchmark.
///
/// # Errors
/// Unknown robot or planner, a horizon the models were not trained for, unreadable models.
pub fn run(args: PlanArgs) -> anyhow::Result<()> {
    let kind: PlannerKind = args.planner.parse().map_err(anyhow::Error::msg)?;
    if args.samples == 0 || args.iterations == 0 {
        bail!("--samples and --iterations must be at least 1");
    }
    let dir = args.models.clone().unwrap_or_else(default_repository);
    if args.profile {
        let device =
            Device::open_with(DeviceChoice::Cpu, args.precision).map_err(anyhow::Error::msg)?;
        let run = crate::profile::ProfileRun {
            models: &dir,
            robots: args.robots.clone(),
            samples: args.profile_samples.clone(),
            iterations: args.iterations,
            device,
            ensemble: args.ensemble,
            seed: args.seed,
        };
        return crate::profile::run(run, args.json);
    }
    let models =
        PlanModels::load(&dir).with_context(|| format!("loading models from {}", dir.display()))?;
    if args.horizon != models.perception.horizon {
        bail!(
            "--horizon {}: the models in {} were trained for horizon {}",
            args.horizon,
            dir.display(),
            models.perception.horizon
        );
    }
    let robot = models.robot(&args.robot).map_err(anyhow::Error::msg)?;
    let robot_kind: RobotKind = args.robot.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
    let world = World::generate(EnvKind::Urban, args.seed);
    let spec = robot_kind.spec();
    let sim = RobotSim::new(
        robot_kind,
        world.random_free_pose(spec.footprint_radius, 0.0, &mut rand_seed(args.seed)),
    );
    let mut image = vec![0u8; hint_sim::IMAGE_BYTES];
    Camera::new(spec.camera).render(&world, sim.pose, sim.camera_height(), &mut image);
    let state = sim.state();
    let reward = Reward::preset(RewardKind::GoalAngle, [2.0, 8.0]);
    if kind == PlannerKind::Hierarchy {
        bail!("--planner: the benchmark times mppi or cem");
    }
    let settings = PlannerSettings::of(kind, args.samples);
    let planner = planner::build(&settings);
    let device = Device::open_with(args.device, args.precision).map_err(anyhow::Error::msg)?;
    let software = device.gpu.as_ref().is_some_and(|g| g.is_software());
    let evaluator = device.evaluator(models.perception.clone(), Views::ONE);
    let evaluator = &*evaluator;
    let mut times = Vec::with_capacity(args.iterations);
    let mut first_action = Vec::new();
    let mut warm: Option<Vec<f32>> = None;
    for i in 0..args.iterations + 3 {
        let t0 = Instant::now();
        let embedding =
            evaluator.encode(&[ImageInput { current: &image, previous: None }])?.remove(0);
        let req = PlanRequest {
            views: Views::ALL,
            embedding: &embedding,
            dynamics: &robot.dynamics,
            state: &state,
            reward: &reward,
            warm_start: warm.as_deref(),
            seed: args.seed,
        };
        let plan = planner.plan(evaluator, &[req])?.remove(0);
        let dt = t0.elapsed().as_secs_f64() * 1e3;
        if i == 0 {
            first_action = plan.first_action.clone();
            warm = Some(plan.actions.clone());
        }
        if i >= 3 {
            times.push(dt);
        }
    }
    times.sort_by(f64::total_cmp);
    let median = percentile(&times, 0.5);
    let samples_per_plan = settings.samples_per_plan();
    let flops = plan_flops(&models.perception, &robot.dynamics, samples_per_plan);
    let mut out = json!({
        "planner": kind.name(),
        "robot": args.robot,
        "samples": args.samples,
        "horizon": args.horizon,
        "iterations": args.iterations,
        "median_ms": median,
        "p99_ms": percentile(&times, 0.99),
        "min_ms": times[0],
        "gflops": flops / (median * 1e-3) / 1e9,
        "gflop_per_plan": flops / 1e9,
        "first_action": first_action,
        "backend": evaluator.backend(),
        "precision": device.precision.name(),
        "device": device.reason,
        "software_adapter": software,
        "threads": cores(),
        "sgemm_peak_gflops": sgemm_peak_gflops(),
    });
    if !args.batches.is_empty() {
        let mut rows = Vec::new();
        for &b in &args.batches {
            rows.push(batched(
                evaluator,
                &*planner,
                &image,
                &robot.dynamics,
                &state,
                &reward,
                b,
                args.iterations,
            )?);
        }
        out["batched"] = json!(rows);
    }
    if !args.no_torch && kind == PlannerKind::HintMppi {
        // The same plan in PyTorch and in JAX (jit), each when $HINT_PYTHON has it.
        for (name, script) in [("torch", "torch_plan.py"), ("jax", "jax_plan.py")] {
            match python_plan(
                script,
                &dir.join("perception"),
                &dir.join("dynamics").join(&args.robot),
                &image,
                &state,
                &args,
            ) {
                Ok(t) => {
                    let tm = t["median_ms"].as_f64().unwrap_or(f64::NAN);
                    out[format!("{name}_median_ms")] = json!(tm);
                    out[format!("speedup_vs_{name}")] = json!(tm / median);
                    out[name] = t;
                }
                Err(e) => out[name] = json!(format!("not run: {e:#}")),
            }
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} plan, K = {}, H = {}, robot {}: median {:.2} ms, p99 {:.2} ms, {:.1} GFLOP/s ({} threads; a large sgemm here: {:.0} GFLOP/s)",
            kind.name(),
            args.samples,
            args.horizon,
            args.robot,
            median,
            out["p99_ms"].as_f64().unwrap_or(0.0),
            out["gflops"].as_f64().unwrap_or(0.0),
            out["threads"],
            out["sgemm_peak_gflops"].as_f64().unwrap_or(0.0)
        );
        if let Some(rows) = out["batched"].as_array() {
            for r in rows {
                println!(
                    "batch {:>4}: median {:.2} ms per batch, {:.0} plans/s",
                    r["batch"],
                    r["median_ms"].as_f64().unwrap_or(0.0),
                    r["plans_per_s"].as_f64().unwrap_or(0.0)
                );
            }
        }
        for (name, label) in [("torch", "PyTorch"), ("jax", "JAX (jit)")] {
            match out.get(format!("{name}_median_ms")) {
                Some(t) => println!(
                    "{label}, same plan: median {:.2} ms -> {:.1}x",
                    t.as_f64().unwrap_or(0.0),
                    out[format!("speedup_vs_{name}")].as_f64().unwrap_or(0.0)
                ),
                None => println!(
                    "{label}: {}",
                    out.get(name).map(|t| t.to_string()).unwrap_or_else(|| "not run".into())
                ),
            }
        }
    }
    Ok(())
}

/// The machine's fp32 matrix-product roofline here: a large product (2 x 2048 x 512 x 512) split
/// over the cores with the same `gemm` kernels the evaluator uses, median of 5.
fn sgemm_peak_gflops() -> f64 {
    use hint_engine::eval::cpu::gemm::{Mat, matmul};
    let threads = cores();
    let (m, k, n) = (2048usize, 512usize, 512usize);
    let lhs: Vec<f32> = (0..m * k).map(|i| (i % 17) as f32 * 0.01).collect();
    let rhs: Vec<f32> = (0..k * n).map(|i| (i % 13) as f32 * 0.01).collect();
    let mut times = Vec::new();
    for _ in 0..6 {
        let t0 = Instant::now();
        std::thread::scope(|scope| {
            for _ in 0..threads {
                scope.spawn(|| {
                    let mut dst = vec![0.0f32; m * n];
                    matmul(&mut dst, n, Mat::dense(&lhs, m, k), Mat::dense(&rhs, k, n), false);
                    std::hint::black_box(&dst);
                });
            }
        });
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    2.0 * (threads * m * k * n) as f64 / times[times.len() / 2] / 1e9
}

fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

fn rand_seed(seed: u64) -> impl rand::Rng {
    use rand::SeedableRng;
    rand_pcg::Pcg64::seed_from_u64(seed)
}

/// `bench/<name>`: beside the working directory's checkout if there is one (a binary built
/// elsewhere), else where this crate was built.
fn bench_script(name: &str) -> PathBuf {
    let here = PathBuf::from("bench").join(name);
    if here.is_file() { here } else { PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(name) }
}

/// Runs `bench/<script>` (torch_plan.py or jax_plan.py) with `$HINT_PYTHON` (default `python3`).
fn python_plan(
    script: &str,
    perception: &std::path::Path,
    dynamics: &std::path::Path,
    image: &[u8],
    state: &[f32],
    args: &PlanArgs,
) -> anyhow::Result<serde_json::Value> {
    let python = std::env::var("HINT_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = bench_script(script);
    let tmp = tempfile::tempdir()?;
    let image_path = tmp.path().join("image.bin");
    std::fs::write(&image_path, image)?;
    let out = Command::new(&python)
        .arg(&script)
        .args(["--perception", &perception.display().to_string()])
        .args(["--dynamics", &dynamics.display().to_string()])
        .args(["--image", &image_path.display().to_string()])
        .args(["--state", &state.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",")])
        .args([
            "--samples",
            &args.samples.to_string(),
            "--iterations",
            &args.iterations.to_string(),
        ])
        .args(["--seed", &args.seed.to_string()])
        .output()
        .with_context(|| {
            format!("running {python} (set HINT_PYTHON to an interpreter with torch or jax)")
        })?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!("{python} {}: {}", script.display(), err.lines().last().unwrap_or("failed"));
    }
    serde_json::from_slice(&out.stdout)
        .with_context(|| format!("reading {}'s JSON", script.display()))
}

/// Plans `batch` requests together (one encode call, one planner call) `iterations` times after
/// two warm-ups; the median time per batch and the plans per second it gives.
#[allow(clippy::too_many_arguments)]
fn batched(
    evaluator: &dyn Evaluator,
    planner: &dyn Planner,
    image: &[u8],
    dynamics: &PackedDynamics,
    state: &[f32],
    reward: &Reward,
    batch: usize,
    iterations: usize,
) -> anyhow::Result<serde_json::Value> {
    if batch == 0 {
        bail!("--batches: a batch size must be at least 1");
    }
    let images = vec![ImageInput { current: image, previous: None }; batch];
    let mut times = Vec::with_capacity(iterations);
    for i in 0..iterations + 2 {
        let t0 = Instant::now();
        let embeddings = evaluator.encode(&images)?;
        let reqs: Vec<PlanRequest<'_>> = embeddings
            .iter()
            .enumerate()
            .map(|(j, e)| PlanRequest {
                views: Views::ALL,
                embedding: e,
                dynamics,
                state,
                reward,
                warm_start: None,
                seed: j as u64,
            })
            .collect();
        let plans = planner.plan(evaluator, &reqs)?;
        debug_assert_eq!(plans.len(), batch);
        if i >= 2 {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    let median = percentile(&times, 0.5);
    Ok(json!({
        "batch": batch,
        "median_ms": median,
        "p99_ms": percentile(&times, 0.99),
        "plans_per_s": batch as f64 / (median * 1e-3),
    }))
}
