//! `hint-bench closed-loop`: in-process episodes (no server) from fixed start poses.

use std::path::PathBuf;
use std::sync::Arc;

use crate::local::LocalPlanner;
use anyhow::Context;
use clap::Args;
use hint_engine::eval::cpu::CpuEvaluator;
use hint_engine::eval::device::Ensemble;
use hint_engine::models::{PlanModels, default_repository};
use hint_engine::planner::{self, PlannerKind, PlannerSettings};
use hint_sim::closed_loop::{Scenario, run_episode};
use hint_sim::{EnvKind, RobotKind};
use serde_json::json;

use crate::percentile;

/// Arguments of `hint-bench closed-loop`.
#[derive(Args)]
pub struct ClosedLoopArgs {
    /// Robot (its dynamics model must be in the repository).
    #[arg(long, default_value = "jackal")]
    robot: String,
    /// Environment family.
    #[arg(long, default_value = "urban")]
    env: String,
    /// hint-mppi, hint-cem or hierarchy.
    #[arg(long, default_value = "hint-mppi")]
    planner: String,
    /// Start poses (fixed per world seed).
    #[arg(long, default_value_t = 5)]
    starts: usize,
    /// Trials per start pose (different plan seeds).
    #[arg(long, default_value_t = 1)]
    trials: usize,
    /// World seed.
    #[arg(long, default_value_t = 1)]
    world_seed: u64,
    /// Model repository.
    #[arg(long)]
    models: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs the episodes.
///
/// # Errors
/// Unknown names, unreadable models, a failing plan.
pub fn run(args: ClosedLoopArgs) -> anyhow::Result<()> {
    let robot: RobotKind = args.robot.parse().map_err(|e| anyhow::anyhow!("--robot: {e}"))?;
    let env: EnvKind = args.env.parse().map_err(|e| anyhow::anyhow!("--env: {e}"))?;
    let kind: PlannerKind = args.planner.parse().map_err(anyhow::Error::msg)?;
    let dir = args.models.clone().unwrap_or_else(default_repository);
    let models =
        PlanModels::load(&dir).with_context(|| format!("loading models from {}", dir.display()))?;
    let rm = models.robot(&args.robot).map_err(anyhow::Error::msg)?;
    let planner = planner::build(&PlannerSettings::of(kind, 0));
    // The server's default evaluator and the views it judges this robot in.
    let views = Ensemble::default().views(models.tuned_views());
    let evaluator = Arc::new(CpuEvaluator::new(models.perception.clone()).with_views(views));
    let mut local = LocalPlanner::served(evaluator, rm, planner, Ensemble::default());
    let mut episodes = Vec::new();
    for (i, s) in Scenario::fixed(env, args.world_seed, robot, args.starts).iter().enumerate() {
        for t in 0..args.trials {
            let ep =
                run_episode(s, &mut local, (i * 1000 + t) as u64).map_err(anyhow::Error::msg)?;
            if !args.json {
                println!(
                    "start {i} trial {t}: {} after {} steps ({:.1} m to go)",
                    if ep.success {
                        "success"
                    } else if ep.collided {
                        "collision"
                    } else {
                        "timeout"
                    },
                    ep.steps,
                    ep.final_distance
                );
            }
            episodes.push(ep);
        }
    }
    let n = episodes.len();
    let successes = episodes.iter().filter(|e| e.success).count();
    let collisions = episodes.iter().filter(|e| e.collided).count();
    let mut ms: Vec<f64> = episodes.iter().flat_map(|e| e.plan_ms.iter().copied()).collect();
    ms.sort_by(f64::total_cmp);
    let pct = |q: f64| percentile(&ms, q);
    let out = json!({
        "robot": args.robot, "env": args.env, "planner": kind.name(), "episodes": n,
        "successes": successes, "success_rate": successes as f64 / n.max(1) as f64, "collisions": collisions,
        "p50_ms": pct(0.5), "p99_ms": pct(0.99),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{successes}/{n} successes, {collisions} collisions, plan p50 {:.1} ms p99 {:.1} ms",
            pct(0.5),
            pct(0.99)
        );
    }
    Ok(())
}
