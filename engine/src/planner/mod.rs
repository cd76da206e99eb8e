//! Sampling planners over the integrated model. [`Mppi`] and [`Cem`] optimise action sequences
//! scored by `f_per(o, f_dyn(s, a))` (HInt); [`HierarchyBaseline`] is the paper's conventional
//! hierarchy built from the same networks and evaluator.
//!
//! All planners are stateless: what they need from the last control step comes in the request
//! ([`PlanRequest::warm_start`], the previous plan, which the planner shifts by one step) and the
//! new plan goes out. Requests of a batch are optimised together, one evaluator pass per round
//! for all of them, which is how the server batches robots. Every random number is drawn from
//! the request's seed with the counter-based generator of [`crate::rng`], so a plan depends only
//! on its inputs.

pub mod cem;
pub mod hierarchy;
pub mod mppi;

pub use cem::Cem;
pub use hierarchy::{HierarchyBaseline, KinematicPrior};
pub use mppi::Mppi;

pub use crate::plan::{
    ActionSpace, CemConfig, DevicePlanner, MppiConfig, Plan, PlanRequest, PlannerKind,
    PlannerSettings,
};

use crate::eval::{EvalError, EvalOutput, EvalRequest, Evaluator, Samples};

/// One optimisation problem of a batch.
#[derive(Clone, Debug)]
pub struct Problem<'a> {
    /// Where the sequences live.
    pub space: ActionSpace,
    /// The previous plan (shifted by the optimiser), if any.
    pub warm_start: Option<&'a [f32]>,
    /// Seed of every random draw.
    pub seed: u64,
}

/// Scores sampled sequences: `samples[i]` holds problem `i`'s sequences (`[K][H][dim]`), the
/// results go to `out[i]`.
pub type Objective<'o> = dyn FnMut(&[&[f32]], &mut [EvalOutput]) -> Result<(), EvalError> + 'o;

/// What an optimiser returns per problem.
#[derive(Clone, Debug, PartialEq)]
pub struct Optimized {
    /// The chosen sequence `[H][dim]`.
    pub sequence: Vec<f32>,
    /// Sequences evaluated for it.
    pub samples: usize,
}

/// Plans for a batch of robots.
pub trait Planner: Send + Sync {
    /// One plan per request; every request's samples go through `evaluator` together.
    ///
    /// # Errors
    /// [`EvalError`] from the evaluator (a request that does not fit the models).
    fn plan(
        &self,
        evaluator: &dyn Evaluator,
        requests: &[PlanRequest<'_>],
    ) -> Result<Vec<Plan>, EvalError>;
}

/// The planner `settings` describe.
pub fn build(settings: &PlannerSettings) -> std::sync::Arc<dyn Planner> {
    match settings {
        PlannerSettings::Mppi(c) => std::sync::Arc::new(Mppi::new(c.clone())),
        PlannerSettings::Cem(c) => std::sync::Arc::new(Cem::new(c.clone())),
        PlannerSettings::Hierarchy(c) => {
            std::sync::Arc::new(HierarchyBaseline::new(Mppi::new(c.clone())))
        }
    }
}

/// Scores action sequences with the integrated model (HInt's objective).
pub(crate) fn integrated<'o>(
    evaluator: &'o dyn Evaluator,
    requests: &'o [PlanRequest<'o>],
) -> impl FnMut(&[&[f32]], &mut [EvalOutput]) -> Result<(), EvalError> + 'o {
    move |samples, out| {
        let batch: Vec<EvalRequest<'_>> = requests
            .iter()
            .zip(samples)
            .map(|(r, s)| EvalRequest::of(r, Samples::Actions(s), r.reward))
            .collect();
        evaluator.evaluate(&batch, out)
    }
}

/// A HInt plan: whole on the evaluator's device when it can (`device`), else `optimize` over
/// the integrated objective and [`finish`].
pub(crate) fn plan_integrated(
    evaluator: &dyn Evaluator,
    requests: &[PlanRequest<'_>],
    device: DevicePlanner<'_>,
    optimize: impl FnOnce(&[Problem<'_>], &mut Objective<'_>) -> Result<Vec<Optimized>, EvalError>,
) -> Result<Vec<Plan>, EvalError> {
    if let Some(plans) = evaluator.plan_on_device(device, requests) {
        return plans;
    }
    let chosen = optimize(&problems(requests), &mut integrated(evaluator, requests))?;
    finish(evaluator, requests, chosen)
}

/// Evaluates each chosen sequence once more with the integrated model and makes the plans.
pub(crate) fn finish(
    evaluator: &dyn Evaluator,
    requests: &[PlanRequest<'_>],
    chosen: Vec<Optimized>,
) -> Result<Vec<Plan>, EvalError> {
    let seqs: Vec<&[f32]> = chosen.iter().map(|c| c.sequence.as_slice()).collect();
    let mut out = vec![EvalOutput::default(); requests.len()];
    integrated(evaluator, requests)(&seqs, &mut out)?;
    Ok(chosen
        .into_iter()
        .zip(out)
        .zip(requests)
        .map(|((c, o), r)| Plan {
            first_action: c.sequence[..r.dynamics.action_dim].to_vec(),
            actions: c.sequence,
            pose_changes: o.pose_changes,
            collision: o.collision,
            score: o.reward[0],
            samples: c.samples + 1,
        })
        .collect())
}

/// The spaces and seeds of a batch of requests.
pub(crate) fn problems<'a>(requests: &[PlanRequest<'a>]) -> Vec<Problem<'a>> {
    requests
        .iter()
        .map(|r| Problem {
            space: ActionSpace::of(r.dynamics),
            warm_start: r.warm_start,
            seed: r.seed,
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    //! Planners against synthetic objectives with known optima, and on the shipped models.
    use super::*;
    use crate::eval::cpu::CpuEvaluator;
    use crate::models::{PlanModels, default_repository};
    use crate::reward::Reward;
    use std::sync::OnceLock;

    /// The shipped repository, loaded once for all tests of this crate.
    pub(crate) fn shipped() -> &'static PlanModels {
        static MODELS: OnceLock<PlanModels> = OnceLock::new();
        MODELS.get_or_init(|| PlanModels::load(&default_repository()).expect("shipped models load"))
    }

    /// `R = -sum (a - target)^2`, recording every sample it sees.
    fn quadratic<'a>(
        targets: &'a [Vec<f32>],
        seen: &'a mut Vec<Vec<f32>>,
    ) -> impl FnMut(&[&[f32]], &mut [EvalOutput]) -> Result<(), EvalError> + 'a {
        move |samples, out| {
            for ((s, o), t) in samples.iter().zip(out.iter_mut()).zip(targets) {
                o.reward = s
                    .chunks_exact(t.len())
                    .map(|seq| -seq.iter().zip(t).map(|(a, b)| (a - b).powi(2)).sum::<f32>())
                    .collect();
                seen.push(s.to_vec());
            }
            Ok(())
        }
    }

    fn space() -> ActionSpace {
        ActionSpace { horizon: 6, dim: 2, low: vec![-1.0, 0.0], high: vec![1.0, 2.0] }
    }

    /// A target inside the box for value 0, and beyond the upper bound (optimum on the bound) at
    /// the last step of value 1.
    fn target() -> Vec<f32> {
        let mut t: Vec<f32> = (0..12)
            .map(|i| {
                if i % 2 == 0 {
                    0.5 * ((i as f32) * 0.7).sin()
                } else {
                    1.0 + 0.4 * ((i as f32) * 0.3).cos()
                }
            })
            .collect();
        t[11] = 3.0;
        t
    }

    fn check_optimum(found: &[f32], tol: f32) {
        let mut want = target();
        want[11] = 2.0; // clipped
        for (i, (f, w)) in found.iter().zip(&want).enumerate() {
            assert!((f - w).abs() < tol, "value {i}: found {f}, optimum {w} (all: {found:?})");
        }
    }

    fn check_bounds(space: &ActionSpace, seen: &[Vec<f32>]) {
        for s in seen {
            for (i, v) in s.iter().enumerate() {
                let d = i % space.dim;
                assert!(
                    *v >= space.low[d] && *v <= space.high[d],
                    "sample value {v} outside [{}, {}]",
                    space.low[d],
                    space.high[d]
                );
            }
        }
    }

    fn run_mppi(config: MppiConfig, targets: Vec<Vec<f32>>) -> Vec<f32> {
        let mut seen = Vec::new();
        let problems = [Problem { space: space(), warm_start: None, seed: 9 }];
        let found = Mppi::new(config.clone())
            .optimize(&problems, &mut quadratic(&targets, &mut seen))
            .unwrap();
        check_bounds(&space(), &seen);
        assert_eq!(found[0].samples, config.iterations * config.samples);
        found[0].sequence.clone()
    }

    #[test]
    fn mppi_finds_the_optimum_of_a_quadratic() {
        // BADGR's temperature and smoothing, less noise than its 1.0 so that 4096 samples cover
        // the neighbourhood of the optimum in 12 dimensions. Smoothing averages each sample with
        // its previous step, so MPPI's fixed point is a smooth sequence: a constant target here
        // (value 1 beyond its bound, so the optimum is on the bound).
        let constant: Vec<f32> = (0..12).map(|i| if i % 2 == 0 { 0.3 } else { 3.0 }).collect();
        let found = run_mppi(
            MppiConfig { iterations: 25, noise: 0.25, ..MppiConfig::default() },
            vec![constant],
        );
        for (i, f) in found.iter().enumerate() {
            let want = if i % 2 == 0 { 0.3 } else { 2.0 };
            assert!(
                (f - want).abs() < 0.05,
                "value {i}: found {f}, optimum {want} (all: {found:?})"
            );
        }
        // Without smoothing it finds any sequence.
        let found = run_mppi(
            MppiConfig { iterations: 25, noise: 0.1, smoothing: 1.0, ..MppiConfig::default() },
            vec![target()],
        );
        check_optimum(&found, 0.06);
    }

    #[test]
    fn cem_finds_the_optimum_of_a_quadratic() {
        let targets = vec![target()];
        let mut seen = Vec::new();
        let cem = Cem::new(CemConfig { rounds: 10, ..CemConfig::default() });
        let problems = [Problem { space: space(), warm_start: None, seed: 9 }];
        let found = cem.optimize(&problems, &mut quadratic(&targets, &mut seen)).unwrap();
        check_optimum(&found[0].sequence, 0.06);
        check_bounds(&space(), &seen);
        assert_eq!(seen[0].len(), 8192 * 12, "first round is 8192 samples");
        assert_eq!(seen[1].len(), 4096 * 12);
    }

    #[test]
    fn warm_start_is_the_shifted_previous_plan() {
        let s = space();
        let prev: Vec<f32> = (0..12).map(|i| i as f32 * 0.1).collect();
        let w = s.warm_start(Some(&prev));
        assert_eq!(&w[..10], &prev[2..], "shifted one step earlier");
        assert_eq!(
            &w[10..],
            &[1.0, prev[11]],
            "last step repeated, value 0 clipped to its bound 1"
        );
        assert_eq!(
            s.warm_start(Some(&[0.0; 3])),
            s.middle(),
            "a warm start of the wrong size is ignored"
        );
    }

    fn plan_all(planner: &dyn Planner, robot: &str, seed: u64) -> Plan {
        let m = shipped();
        let eval = CpuEvaluator::new(m.perception.clone());
        let rm = m.robot(robot).unwrap();
        let img: Vec<u8> =
            (0..m.perception.frame_bytes()).map(|i| ((i * 7 + 3) % 251) as u8).collect();
        let emb = eval
            .encode(&[crate::eval::ImageInput { current: &img, previous: None }])
            .unwrap()
            .remove(0);
        let state = vec![0.1; rm.dynamics.state_dim];
        let reward = Reward::preset(crate::reward::RewardKind::GoalAngle, [-3.0, 5.0]);
        let req = PlanRequest {
            views: crate::eval::views::Views::ALL,
            embedding: &emb,
            dynamics: &rm.dynamics,
            state: &state,
            reward: &reward,
            warm_start: None,
            seed,
        };
        planner.plan(&eval, &[req]).unwrap().remove(0)
    }

    #[test]
    fn plans_respect_every_robots_bounds_and_are_deterministic() {
        let small_mppi = Mppi::new(MppiConfig { samples: 256, ..MppiConfig::default() });
        let small_cem = Cem::new(CemConfig {
            first_samples: 256,
            samples: 128,
            elites: 16,
            ..CemConfig::default()
        });
        let hierarchy = HierarchyBaseline::new(small_mppi.clone());
        let planners: [(&str, &dyn Planner); 3] =
            [("mppi", &small_mppi), ("cem", &small_cem), ("hierarchy", &hierarchy)];
        for robot in shipped().robots.keys() {
            let d = &shipped().robots[robot].dynamics;
            for (name, planner) in planners {
                let plan = plan_all(planner, robot, 5);
                for (i, a) in plan.actions.iter().enumerate() {
                    let j = i % d.action_dim;
                    assert!(
                        *a >= d.action_low[j] && *a <= d.action_high[j],
                        "{name} on {robot}: action {a} outside [{}, {}]",
                        d.action_low[j],
                        d.action_high[j]
                    );
                }
                assert_eq!(plan.first_action, plan.actions[..d.action_dim]);
                assert_eq!(plan.pose_changes.len(), 30);
                assert!(plan.collision.iter().all(|p| (0.0..=1.0).contains(p)));
                let again = plan_all(planner, robot, 5);
                assert_eq!(plan, again, "{name} on {robot}: same seed, same plan");
                if robot == "jackal" {
                    let other = plan_all(planner, robot, 6);
                    assert_ne!(plan.actions, other.actions, "{name}: another seed, another plan");
                }
            }
        }
    }

    #[test]
    fn batched_plans_equal_single_plans() {
        let m = shipped();
        let eval = CpuEvaluator::new(m.perception.clone());
        let mppi = Mppi::new(MppiConfig { samples: 300, ..MppiConfig::default() });
        let img: Vec<u8> =
            (0..m.perception.frame_bytes()).map(|i| ((i * 13) % 256) as u8).collect();
        let emb = eval
            .encode(&[crate::eval::ImageInput { current: &img, previous: None }])
            .unwrap()
            .remove(0);
        let reward = Reward::preset(crate::reward::RewardKind::GoalHeading, [1.0, 4.0]);
        let robots = ["car-right-only", "jackal-limited", "drone-fast"];
        let states: Vec<Vec<f32>> =
            robots.iter().map(|r| vec![0.2; m.robot(r).unwrap().dynamics.state_dim]).collect();
        let reqs: Vec<PlanRequest<'_>> = robots
            .iter()
            .zip(&states)
            .enumerate()
            .map(|(i, (r, s))| PlanRequest {
                views: crate::eval::views::Views::ALL,
                embedding: &emb,
                dynamics: &m.robot(r).unwrap().dynamics,
                state: s,
                reward: &reward,
                warm_start: None,
                seed: i as u64,
            })
            .collect();
        let together = mppi.plan(&eval, &reqs).unwrap();
        for (req, plan) in reqs.iter().zip(&together) {
            assert_eq!(
                &mppi.plan(&eval, std::slice::from_ref(req)).unwrap()[0],
                plan,
                "a robot's plan does not depend on its batch"
            );
        }
    }
}
