//! `hint-bench precision`: how far the bf16 evaluator's plans are from the float32 ones. For
//! many observations (every shipped robot, all four environments, dev worlds, random poses and
//! goals) the same MPPI plan (same seed, so the same samples) is made with both evaluators, and
//! the distribution of the first action's difference, as a fraction of each action's range, is
//! reported; with the float32 plan's own spread (the same plan under another seed) beside it as
//! the scale of what a difference means.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use hint_engine::eval::cpu::{CpuEvaluator, Precision};
use hint_engine::eval::{Evaluator, ImageInput};
use hint_engine::models::{PlanModels, default_repository};
use hint_engine::planner::{self, PlanRequest, PlannerKind, PlannerSettings};
use hint_engine::reward::{Reward, RewardKind};
use hint_sim::split::WorldSplit;
use hint_sim::{Camera, EnvKind, RobotKind, RobotSim, World};
use rand::{RngExt, SeedableRng};
use serde_json::json;

use crate::percentile;

/// Arguments of `hint-bench precision`.
#[derive(Args)]
pub struct PrecisionArgs {
    /// Observations (scenes) compared.
    #[arg(long, default_value_t = 400)]
    observations: usize,
    /// Sampled sequences per plan.
    #[arg(long, default_value_t = 1024)]
    samples: usize,
    /// Robots (default: every robot with a shipped dynamics model).
    #[arg(long, value_delimiter = ',')]
    robots: Vec<String>,
    /// First dev world of the scenes.
    #[arg(long, default_value_t = 0)]
    first_world: u64,
    /// Model repository (default: the shipped one).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Print JSON only (the summary table goes to stderr otherwise).
    #[arg(long)]
    json: bool,
}

/// Runs the comparison.
///
/// # Errors
/// No bf16 kernel on this CPU, unreadable models, an unknown robot.
pub fn run(args: PrecisionArgs) -> anyhow::Result<()> {
    if args.observations == 0 || args.samples == 0 {
        anyhow::bail!("--observations and --samples must be at least 1");
    }
    WorldSplit::Dev
        .check_indices(args.first_world, args.observations as u64)
        .map_err(|e| anyhow::anyhow!("--first-world / --observations: {e}"))?;
    let dir = args.models.clone().unwrap_or_else(default_repository);
    let models =
        PlanModels::load(&dir).with_context(|| format!("loading models from {}", dir.display()))?;
    let fp32 = CpuEvaluator::new(models.perception.clone());
    let bf16 = CpuEvaluator::with_precision(models.perception.clone(), Precision::Bf16)
        .map_err(anyhow::Error::msg)?;
    let robots: Vec<String> = if args.robots.is_empty() {
        RobotKind::ALL
            .iter()
            .map(|r| r.name().to_string())
            .filter(|r| models.robot(r).is_ok())
            .collect()
    } else {
        args.robots.clone()
    };
    let settings = PlannerSettings::of(PlannerKind::HintMppi, args.samples);
    let planner = planner::build(&settings);
    let mut diffs = Vec::with_capacity(args.observations);
    let mut spreads = Vec::with_capacity(args.observations);
    let mut per_robot: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    let bar = indicatif::ProgressBar::new(args.observations as u64);
    for i in 0..args.observations {
        let name = &robots[i % robots.len()];
        let kind: RobotKind = name.parse().map_err(|e| anyhow::anyhow!("--robots: {e}"))?;
        let robot = models.robot(name).map_err(anyhow::Error::msg)?;
        let env = EnvKind::ALL[(i / robots.len()) % EnvKind::ALL.len()];
        let world = World::generate(env, WorldSplit::Dev.seed(args.first_world + i as u64));
        let spec = kind.spec();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(i as u64);
        let sim = RobotSim::new(kind, world.random_free_pose(spec.footprint_radius, 0.0, &mut rng));
        let mut image = vec![0u8; hint_sim::IMAGE_BYTES];
        Camera::new(spec.camera).render(&world, sim.pose, sim.camera_height(), &mut image);
        let goal = [rng.random_range(-4.0..4.0f32), rng.random_range(2.0..8.0f32)];
        let reward = Reward::preset(RewardKind::GoalAngle, goal);
        let state = sim.state();
        // The encoder is float32 under either precision: one embedding serves all three plans.
        let embedding = fp32.encode(&[ImageInput { current: &image, previous: None }])?.remove(0);
        let first_action = |eval: &dyn Evaluator, seed: u64| -> anyhow::Result<Vec<f32>> {
            let req = PlanRequest {
                views: hint_engine::eval::views::Views::ALL,
                embedding: &embedding,
                dynamics: &robot.dynamics,
                state: &state,
                reward: &reward,
                warm_start: None,
                seed,
            };
            Ok(planner.plan(eval, &[req])?.remove(0).first_action)
        };
        let seed = 1000 + i as u64;
        let a32 = first_action(&fp32, seed)?;
        let a16 = first_action(&bf16, seed)?;
        let other = first_action(&fp32, seed + 1_000_000)?;
        let d = &robot.dynamics;
        let worst = |b: &[f32]| -> f64 {
            a32.iter()
                .zip(b)
                .enumerate()
                .map(|(j, (x, y))| ((x - y).abs() / (d.action_high[j] - d.action_low[j])) as f64)
                .fold(0.0, f64::max)
        };
        diffs.push(worst(&a16));
        spreads.push(worst(&other));
        per_robot.entry(name.clone()).or_default().push(worst(&a16));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summary = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        json!({
            "median": percentile(&s, 0.5),
            "p90": percentile(&s, 0.9),
            "p99": percentile(&s, 0.99),
            "max": s[s.len() - 1],
            "within_1pct": s.iter().filter(|&&x| x <= 0.01).count() as f64 / s.len() as f64,
            "within_5pct": s.iter().filter(|&&x| x <= 0.05).count() as f64 / s.len() as f64,
        })
    };
    let out = json!({
        "observations": args.observations,
        "samples": args.samples,
        "kernel": hint_engine::eval::cpu::bf16::kernel().name(),
        "metric": "largest |first action bf16 - fp32| over the action's dimensions, as a fraction of that action's range; same seed (same samples)",
        "bf16_vs_fp32": summary(&diffs),
        "fp32_other_seed": summary(&spreads),
        "bf16_vs_fp32_by_robot": per_robot.iter().map(|(r, v)| (r.clone(), summary(v))).collect::<serde_json::Map<_, _>>(),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        let row = |what: &str, v: &serde_json::Value| {
            eprintln!(
                "{what:28} median {:.4}  p90 {:.4}  p99 {:.4}  max {:.4}  within 1%: {:.0}%",
                v["median"].as_f64().unwrap_or(f64::NAN),
                v["p90"].as_f64().unwrap_or(f64::NAN),
                v["p99"].as_f64().unwrap_or(f64::NAN),
                v["max"].as_f64().unwrap_or(f64::NAN),
                100.0 * v["within_1pct"].as_f64().unwrap_or(f64::NAN),
            );
        };
        eprintln!(
            "first action, {} observations, K = {} ({} kernel); fraction of the action range:",
            args.observations,
            args.samples,
            out["kernel"].as_str().unwrap_or("?")
        );
        row("bf16 vs fp32 (same seed)", &out["bf16_vs_fp32"]);
        row("fp32 vs fp32 (other seed)", &out["fp32_other_seed"]);
    }
    Ok(())
}
