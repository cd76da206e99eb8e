//! `hint-bench rank`: **how well the perception model ranks the paths of one image**, against
//! the simulator's ground truth. Diagnosis only, like the oracle rows of `navigate`.
//!
//! The held-out AUC of `hint-train` pools windows of many images, one path each: a model can
//! score well there by telling dangerous scenes from open ones. The planner asks something
//! else: of the thousands of paths it samples from *this* image, which are safe. Here, from
//! random free poses of dev (or test) worlds, each robot's camera image is rendered, K action
//! sequences are sampled as MPPI samples them (smoothed noise around driving straight), rolled
//! out through the robot's dynamics model and judged by the perception model in the served
//! views (a sample's score is its collision term, the sum of its step probabilities), and
//! checked against the world with the robot's footprint ([`crate::oracle::true_collisions`]).
//! Per cell: the mean **within-image AUC** (over images with both safe and colliding samples),
//! the pooled AUC over all samples of all images, and the **collision rate of the model's
//! safest tenth** of each image's samples beside the base rate: what the planner meets when it
//! trusts the model.
//!
//! Every robot's paths are judged over the perception model's own horizon (10 steps), the
//! limited Jackal's too, whose served plans run 20 steps in two blocks.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use hint_engine::eval::cpu::{CpuEvaluator, Precision};
use hint_engine::eval::device::Ensemble;
use hint_engine::eval::ensemble::ModelEnsemble;
use hint_engine::eval::{EvalOutput, EvalRequest, Evaluator, ImageInput, Samples};
use hint_engine::models::{PlanModels, default_repository};
use hint_engine::reward::{Reward, RewardKind};
use hint_sim::{Camera, EnvKind, IMAGE_BYTES, RobotKind, World, WorldSplit};
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, RngExt, SeedableRng};
use serde::Serialize;

use hint_models::metrics::roc_auc as auc;

use crate::oracle::{seen_obstacles, true_collisions, world_of};

/// Arguments of `hint-bench rank`.
#[derive(Args, Debug)]
pub struct RankArgs {
    /// Cells as ROBOT:ENV, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = crate::navigate::DEFAULT_CELLS)]
    cells: Vec<String>,
    /// World split: dev or test.
    #[arg(long, default_value = "dev")]
    split: WorldSplit,
    /// First world index within the split.
    #[arg(long, default_value_t = 0)]
    first_world: u64,
    /// Worlds per cell.
    #[arg(long, default_value_t = 5)]
    worlds: u64,
    /// Random free poses (images) per world.
    #[arg(long, default_value_t = 20)]
    poses: usize,
    /// Sampled action sequences per image.
    #[arg(long, default_value_t = 512)]
    samples: usize,
    /// Model repository (default: the shipped one).
    #[arg(long)]
    models: Option<PathBuf>,
    /// A second perception model judging beside the repository's (a committee, as `navigate
    /// --second-opinion DIR`): each step's probability is the larger.
    #[arg(long)]
    second_opinion: Option<PathBuf>,
    /// The CPU evaluator's arithmetic.
    #[arg(long, value_enum, default_value = "fp32")]
    precision: Precision,
    /// Views that judge each path, as served by default.
    #[arg(long, value_enum, default_value = "tuned")]
    ensemble: Ensemble,
    /// Print JSON instead of the table.
    #[arg(long)]
    json: bool,
}

/// One cell's figures.
#[derive(Debug, Serialize)]
pub struct RankCell {
    /// Robot.
    pub robot: String,
    /// Environment.
    pub env: String,
    /// Images judged.
    pub images: usize,
    /// Images with both safe and colliding samples (the within-image AUC's).
    pub mixed_images: usize,
    /// Mean over mixed images of the AUC of the sample scores against collision.
    pub within_image_auc: f64,
    /// AUC over all samples of all images together.
    pub pooled_auc: f64,
    /// The within-image AUC of the ground truth of only the obstacles this image shows (the
    /// `oracle-seen` of `navigate`; the rest counted free): what a perfect reading of the image
    /// would rank, without the odds of what it does not show.
    pub seen_within_image_auc: f64,
    /// Fraction of all samples that collide within the horizon.
    pub base_collision_rate: f64,
    /// Over mixed images: the collision rate of each image's tenth of samples the model scores
    /// safest.
    pub safest_tenth_collision_rate: f64,
}

/// MPPI-like samples `[K][H][dim]`: noise of half the action range, smoothed 0.6, around the
/// middle of the bounds, clipped.
fn sample_actions(low: &[f32], high: &[f32], k: usize, h: usize, rng: &mut impl Rng) -> Vec<f32> {
    let dim = low.len();
    let mut out = vec![0.0f32; k * h * dim];
    for seq in out.chunks_exact_mut(h * dim) {
        for d in 0..dim {
            let (mid, half) = ((low[d] + high[d]) * 0.5, (high[d] - low[d]) * 0.5);
            let mut prev = mid;
            for t in 0..h {
                // Box-Muller.
                let (u1, u2): (f32, f32) = (1.0 - rng.random::<f32>(), rng.random::<f32>());
                let z = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
                let a = (0.6 * (mid + half * z) + 0.4 * prev).clamp(low[d], high[d]);
                seq[t * dim + d] = a;
                prev = a;
            }
        }
    }
    out
}

/// Runs `hint-bench rank`.
///
/// # Errors
/// Unknown cells, unreadable models, a failing evaluation.
pub fn run(args: RankArgs) -> anyhow::Result<()> {
    if args.worlds == 0 || args.poses == 0 || args.samples < 10 {
        anyhow::bail!("--worlds and --poses must be at least 1, --samples at least 10");
    }
    args.split
        .check_indices(args.first_world, args.worlds)
        .map_err(|e| anyhow::anyhow!("--first-world/--worlds: {e}"))?;
    let cells: Vec<(RobotKind, EnvKind)> =
        args.cells.iter().map(|c| crate::navigate::parse_cell(c)).collect::<Result<_, _>>()?;
    let dir = args.models.clone().unwrap_or_else(default_repository);
    let models =
        PlanModels::load(&dir).with_context(|| format!("loading models from {}", dir.display()))?;
    let cpu_of = |p| -> anyhow::Result<Arc<dyn Evaluator>> {
        Ok(Arc::new(
            CpuEvaluator::with_precision(p, args.precision)
                .map_err(anyhow::Error::msg)?
                .with_views(args.ensemble.views(models.tuned_views())),
        ))
    };
    let eval: Arc<dyn Evaluator> = match &args.second_opinion {
        None => cpu_of(models.perception.clone())?,
        Some(d) => {
            let second = crate::navigate::second_opinion_for(d, &models)?;
            Arc::new(
                ModelEnsemble::new(vec![cpu_of(models.perception.clone())?, cpu_of(second)?])
                    .map_err(|e| anyhow::anyhow!("--second-opinion {}: {e}", d.display()))?,
            )
        }
    };
    let bar = ProgressBar::new((cells.len() as u64) * args.worlds * args.poses as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:30} [{bar:30}] {pos}/{len} images, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut results = Vec::new();
    for &(robot, env) in &cells {
        bar.set_message(format!("{robot} {env}"));
        let rm = models.robot(robot.name()).map_err(anyhow::Error::msg)?;
        let spec = robot.spec();
        let camera = Camera::new(spec.camera);
        let h = rm.dynamics.horizon;
        let state = vec![0.0f32; rm.manifest.state_names.len()];
        // Only the collision term: the ranking is the model's, not the goal's.
        let reward =
            Reward { collision: 1.0, ..Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]) };
        let views = args.ensemble.views_for(rm.views());
        let (mut all_scores, mut all_labels) = (Vec::new(), Vec::new());
        let (mut images, mut mixed, mut auc_sum, mut safest_sum) = (0, 0, 0.0, 0.0);
        let (mut seen_sum, mut seen_n) = (0.0, 0usize);
        let half_fov = spec.camera.hfov_deg.to_radians() * 0.5;
        for wi in args.first_world..args.first_world + args.worlds {
            let seed = args.split.seed(wi);
            let world = World::generate(env, seed);
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0x5eed_0a11);
            for _ in 0..args.poses {
                let pose =
                    world.random_free_pose(spec.footprint_radius, spec.collides_above, &mut rng);
                let mut image = vec![0u8; IMAGE_BYTES];
                camera.render(&world, pose, spec.camera.height, &mut image);
                let emb = eval.encode(&[ImageInput { current: &image, previous: None }])?.remove(0);
                let actions = sample_actions(
                    &rm.dynamics.action_low,
                    &rm.dynamics.action_high,
                    args.samples,
                    h,
                    &mut rng,
                );
                let req = EvalRequest {
                    embedding: &emb,
                    dynamics: &rm.dynamics,
                    state: &state,
                    samples: Samples::Actions(&actions),
                    reward: &reward,
                    views,
                };
                let mut out = [EvalOutput::default()];
                eval.evaluate(&[req], &mut out)?;
                let truth = true_collisions(&world, robot, pose, &out[0].pose_changes, h);
                let scores: Vec<f32> =
                    out[0].collision.chunks_exact(h).map(|c| c.iter().sum()).collect();
                let labels: Vec<bool> = truth.chunks_exact(h).map(|c| c[h - 1] > 0.5).collect();
                images += 1;
                let shown = seen_obstacles(&world, pose, spec.camera.height, half_fov);
                let seen = world_of(&world, &shown);
                let seen_truth = true_collisions(&seen, robot, pose, &out[0].pose_changes, h);
                let seen_scores: Vec<f32> =
                    seen_truth.chunks_exact(h).map(|c| c.iter().sum()).collect();
                if let Some(a) = auc(&seen_scores, &labels) {
                    seen_sum += a;
                    seen_n += 1;
                }
                if let Some(a) = auc(&scores, &labels) {
                    mixed += 1;
                    auc_sum += a;
                    let mut order: Vec<usize> = (0..scores.len()).collect();
                    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
                    let tenth = (scores.len() / 10).max(1);
                    safest_sum +=
                        order[..tenth].iter().filter(|&&i| labels[i]).count() as f64 / tenth as f64;
                }
                all_scores.extend(scores);
                all_labels.extend(labels);
                bar.inc(1);
            }
        }
        let n = all_labels.len().max(1) as f64;
        let cell = RankCell {
            robot: robot.name().into(),
            env: env.name().into(),
            images,
            mixed_images: mixed,
            within_image_auc: if mixed > 0 { auc_sum / mixed as f64 } else { f64::NAN },
            pooled_auc: auc(&all_scores, &all_labels).unwrap_or(f64::NAN),
            seen_within_image_auc: if seen_n > 0 { seen_sum / seen_n as f64 } else { f64::NAN },
            base_collision_rate: all_labels.iter().filter(|&&l| l).count() as f64 / n,
            safest_tenth_collision_rate: if mixed > 0 {
                safest_sum / mixed as f64
            } else {
                f64::NAN
            },
        };
        bar.suspend(|| eprintln!("{}", line(&cell)));
        results.push(cell);
    }
    bar.finish_and_clear();
    if args.json {
        let out = serde_json::json!({
            "split": args.split,
            "first_world": args.first_world,
            "worlds": args.worlds,
            "poses": args.poses,
            "samples": args.samples,
            "models": dir,
            "second_opinion": args.second_opinion,
            "backend": eval.backend(),
            "cells": results,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{:<15} {:<10} {:>6} {:>6} {:>12} {:>10} {:>10} {:>6} {:>12}",
            "robot",
            "env",
            "images",
            "mixed",
            "within AUC",
            "pooled",
            "seen AUC",
            "base",
            "safest 10%"
        );
        for c in &results {
            println!("{}", line(c));
        }
    }
    Ok(())
}

fn line(c: &RankCell) -> String {
    format!(
        "{:<15} {:<10} {:>6} {:>6} {:>12.3} {:>10.3} {:>10.3} {:>6.3} {:>12.3}",
        c.robot,
        c.env,
        c.images,
        c.mixed_images,
        c.within_image_auc,
        c.pooled_auc,
        c.seen_within_image_auc,
        c.base_collision_rate,
        c.safest_tenth_collision_rate
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_stay_in_bounds_and_vary() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let a = sample_actions(&[0.0, -1.0], &[1.2, 1.0], 50, 10, &mut rng);
        assert_eq!(a.len(), 50 * 10 * 2);
        for p in a.chunks_exact(2) {
            assert!((0.0..=1.2).contains(&p[0]) && (-1.0..=1.0).contains(&p[1]));
        }
        assert!(a.iter().step_by(2).any(|&v| v < 0.3) && a.iter().step_by(2).any(|&v| v > 0.9));
    }
}
