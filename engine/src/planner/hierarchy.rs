//! The conventional hierarchy the paper compares against, built from the same networks and the
//! same evaluator: first plan a pose sequence with perception alone,
//! `p* = argmax_p R(f_per(o, p), p, g)`, over sequences a kinematic prior can produce; then plan
//! the actions that track it with the dynamics model, `a* = argmin_a sum_h |f_dyn(s, a)_h - p*_h|^2`.
//!
//! The kinematic prior is a unicycle (a speed and a yaw change per step) whose ranges come from
//! the robot's own motion envelope: the dynamics model rolled out under constant extreme
//! actions gives the largest speed and yaw change per step, and the yaw range is made
//! symmetric. That is what a kinematic planner knows about a robot — how fast it goes and how
//! sharply it turns — and not what the integrated model knows: that a right-turn-only car
//! cannot turn left, or that a lagging car turns late. Both stages use the same optimiser.

use super::{
    ActionSpace, Mppi, Objective, Optimized, Plan, PlanRequest, Planner, Problem, finish,
    integrated,
};
use crate::eval::{EvalError, EvalOutput, EvalRequest, Evaluator, PackedDynamics, Samples};
use crate::reward::Reward;
use crate::rng;

/// A unicycle prior: per step, a distance in `[speed_low, speed_high]` (metres) and a yaw change
/// in `[-yaw_rate, yaw_rate]` (radians).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KinematicPrior {
    /// Least distance per step.
    pub speed_low: f32,
    /// Largest distance per step.
    pub speed_high: f32,
    /// Largest yaw change per step (either way).
    pub yaw_rate: f32,
}

impl KinematicPrior {
    /// The control space of the prior over `horizon` steps: `[distance, yaw change]` per step.
    pub fn space(&self, horizon: usize) -> ActionSpace {
        ActionSpace {
            horizon,
            dim: 2,
            low: vec![self.speed_low, -self.yaw_rate],
            high: vec![self.speed_high.max(self.speed_low), self.yaw_rate],
        }
    }

    /// Integrates controls `[H][2]` into pose changes `[H][3]` (yaw first, then move along the
    /// new heading, as the simulated car does).
    pub fn integrate(controls: &[f32], out: &mut [f32]) {
        let (mut x, mut y, mut yaw) = (0.0f32, 0.0f32, 0.0f32);
        for (u, p) in controls.chunks_exact(2).zip(out.chunks_exact_mut(3)) {
            yaw += u[1];
            x -= u[0] * yaw.sin();
            y += u[0] * yaw.cos();
            p.copy_from_slice(&[x, y, yaw]);
        }
    }
}

/// The conventional two-stage hierarchy (see the module docs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HierarchyBaseline {
    /// The optimiser of both stages.
    pub optimizer: Mppi,
}

/// Constant sequences at the corners and middle of the action box, `[n][H][A]`.
fn envelope_sequences(d: &PackedDynamics) -> Vec<f32> {
    let a = d.action_dim;
    let mut out = Vec::new();
    for code in 0..3usize.pow(a as u32) {
        let mut action = vec![0.0; a];
        let mut c = code;
        for (j, v) in action.iter_mut().enumerate() {
            *v = [d.action_low[j], 0.5 * (d.action_low[j] + d.action_high[j]), d.action_high[j]]
                [c % 3];
            c /= 3;
        }
        for _ in 0..d.horizon {
            out.extend_from_slice(&action);
        }
    }
    out
}

impl HierarchyBaseline {
    /// A hierarchy whose stages both run `optimizer`.
    pub fn new(optimizer: Mppi) -> Self {
        Self { optimizer }
    }

    /// The kinematic prior of each request's robot, from its dynamics model (module docs).
    ///
    /// # Errors
    /// From the evaluator.
    pub fn priors(
        &self,
        evaluator: &dyn Evaluator,
        requests: &[PlanRequest<'_>],
    ) -> Result<Vec<KinematicPrior>, EvalError> {
        let seqs: Vec<Vec<f32>> = requests.iter().map(|r| envelope_sequences(r.dynamics)).collect();
        let none = Reward { collision: 0.0, ..Reward::default() };
        let batch: Vec<EvalRequest<'_>> = requests
            .iter()
            .zip(&seqs)
            .map(|(r, s)| EvalRequest::of(r, Samples::Actions(s), &none))
            .collect();
        let mut out = vec![EvalOutput::default(); requests.len()];
        evaluator.evaluate(&batch, &mut out)?;
        Ok(out
            .iter()
            .zip(requests)
            .map(|(o, r)| {
                let h = r.dynamics.horizon;
                let (mut lo, mut hi, mut yaw) = (f32::INFINITY, 0.0f32, 0.0f32);
                for seq in o.pose_changes.chunks_exact(h * 3) {
                    let mut prev = [0.0f32; 3];
                    let mut dist = 0.0f32;
                    for p in seq.chunks_exact(3) {
                        let step = ((p[0] - prev[0]).powi(2) + (p[1] - prev[1]).powi(2)).sqrt();
                        dist += step;
                        hi = hi.max(step);
                        yaw = yaw.max((p[2] - prev[2]).abs());
                        prev = [p[0], p[1], p[2]];
                    }
                    lo = lo.min(dist / h as f32);
                }
                KinematicPrior { speed_low: lo.min(hi), speed_high: hi, yaw_rate: yaw }
            })
            .collect())
    }

    /// Stage one: the best pose sequence for each request under perception alone.
    ///
    /// # Errors
    /// From the evaluator.
    pub fn plan_poses(
        &self,
        evaluator: &dyn Evaluator,
        requests: &[PlanRequest<'_>],
        priors: &[KinematicPrior],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        let horizon = evaluator.perception().horizon;
        let problems: Vec<Problem<'_>> = priors
            .iter()
            .zip(requests)
            .map(|(p, r)| Problem {
                space: p.space(horizon),
                warm_start: None,
                seed: rng::substream(r.seed, 1000),
            })
            .collect();
        let mut poses: Vec<Vec<f32>> = Vec::new();
        let mut objective = |samples: &[&[f32]], out: &mut [EvalOutput]| -> Result<(), EvalError> {
            poses.clear();
            for s in samples {
                let mut p = vec![0.0f32; s.len() / 2 * 3];
                for (u, q) in s.chunks_exact(horizon * 2).zip(p.chunks_exact_mut(horizon * 3)) {
                    KinematicPrior::integrate(u, q);
                }
                poses.push(p);
            }
            let batch: Vec<EvalRequest<'_>> = requests
                .iter()
                .zip(&poses)
                .map(|(r, p)| EvalRequest::of(r, Samples::PoseChanges(p), r.reward))
                .collect();
            evaluator.evaluate(&batch, out)
        };
        let chosen = self.optimizer.optimize(&problems, &mut objective)?;
        Ok(chosen
            .iter()
            .map(|c| {
                let mut p = vec![0.0f32; horizon * 3];
                KinematicPrior::integrate(&c.sequence, &mut p);
                p
            })
            .collect())
    }
}

impl Planner for HierarchyBaseline {
    fn plan(
        &self,
        evaluator: &dyn Evaluator,
        requests: &[PlanRequest<'_>],
    ) -> Result<Vec<Plan>, EvalError> {
        let priors = self.priors(evaluator, requests)?;
        let targets = self.plan_poses(evaluator, requests, &priors)?;
        // Stage two: track the poses with the dynamics model only.
        let rewards: Vec<Reward> = targets.into_iter().map(Reward::track).collect();
        let tracking: Vec<PlanRequest<'_>> =
            requests.iter().zip(&rewards).map(|(r, rw)| PlanRequest { reward: rw, ..*r }).collect();
        let problems = super::problems(&tracking);
        let mut objective = integrated(evaluator, &tracking);
        let objective: &mut Objective<'_> = &mut objective;
        let chosen: Vec<Optimized> = self.optimizer.optimize(&problems, objective)?;
        let samples_stage1 = self.optimizer.config.samples * self.optimizer.config.iterations;
        let mut plans = finish(evaluator, requests, chosen)?;
        for p in &mut plans {
            p.samples += samples_stage1;
        }
        Ok(plans)
    }
}
