//! An experiment for `hint-bench navigate --stride N`: **a longer horizon from the same
//! models**. The models look 10 steps ahead (2.5 s for the cars), too short for the right-only
//! car's loop or for a Jackal to see its way round a long obstacle. The perception model was
//! trained on time-stretched windows (paths resampled every 2nd or 3rd step: the same path driven
//! 2-3x as fast), so it can judge a path that takes `N x 10` steps from its every `N`-th pose.
//! [`StrideEvaluator`] holds each of a sample's 10 actions for `N` control steps, rolls the
//! `N x 10` steps out through the robot's own dynamics model in `N` blocks of 10 (each block
//! from the pose and state the one before ended in), and scores every `N`-th pose with
//! perception and the reward. The planner still replans every control step and executes the
//! first action once. Not served: the robots it applies to are those whose state after a block
//! the actions fix (no state: the cars; the lagged car's buffer holds its last actions).

use std::sync::Arc;

use hint_engine::eval::blocks::BlockRollout;
use hint_engine::eval::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, Samples,
    check_outputs, check_request, learned_collisions, rescore,
};
use hint_sim::RobotKind;

/// Wraps an evaluator with a strided horizon (module docs).
pub struct StrideEvaluator {
    inner: Arc<dyn Evaluator>,
    stride: usize,
    rollout: BlockRollout,
}

impl StrideEvaluator {
    /// Each action held `stride` (> 1) steps, for `robot`.
    ///
    /// # Errors
    /// A robot whose state after a block the actions alone do not fix (the differential drives,
    /// the drones).
    pub fn new(inner: Arc<dyn Evaluator>, stride: usize, robot: RobotKind) -> Result<Self, String> {
        let spec = robot.spec();
        if spec.state_dim() != 0 && robot != RobotKind::CarLag {
            return Err(format!(
                "--stride: {robot}'s state ({}) after a block is not fixed by its actions; the \
                 experiment covers the cars",
                spec.state_names.join(", ")
            ));
        }
        let names: Vec<String> = spec.state_names.iter().map(|n| n.to_string()).collect();
        let rollout = BlockRollout::new(stride, &names, spec.action_dim(), spec.dt)
            .map_err(|e| format!("--stride: {e}"))?;
        Ok(Self { inner, stride, rollout })
    }

    /// Pose changes `[K][H][3]` of the actions `a` (`[K][H][A]`), each held `stride` steps:
    /// the `stride x H` steps rolled out block after block, every `stride`-th pose kept.
    fn rollout(&self, r: &EvalRequest<'_>, a: &[f32], k: usize) -> Result<Vec<f32>, EvalError> {
        let (h, adim) = (r.dynamics.horizon, r.dynamics.action_dim);
        let n = h * self.stride;
        // Step s of the long sequence holds action s / stride.
        let held: Vec<f32> = (0..k * n)
            .flat_map(|j| {
                let (i, s) = (j / n, j % n);
                let src = (i * h + s / self.stride) * adim;
                a[src..src + adim].iter().copied()
            })
            .collect();
        let full = self.rollout.poses(&*self.inner, r.dynamics, r, &held, k)?;
        Ok((0..k * h)
            .flat_map(|j| {
                let (i, t) = (j / h, j % h);
                let from = (i * n + (t + 1) * self.stride - 1) * 3;
                full[from..from + 3].iter().copied()
            })
            .collect())
    }
}

impl Evaluator for StrideEvaluator {
    fn backend(&self) -> String {
        format!("{} (stride {})", self.inner.backend(), self.stride)
    }

    fn embedding_len(&self) -> usize {
        self.inner.embedding_len()
    }

    fn perception(&self) -> &PackedPerception {
        self.inner.perception()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        self.inner.encode(images)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        check_outputs(batch, out)?;
        let h = self.inner.perception().horizon;
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            let Samples::Actions(a) = r.samples else {
                // Pose-change samples (the hierarchy's first stage): as they are.
                self.inner.evaluate(std::slice::from_ref(r), std::slice::from_mut(o))?;
                continue;
            };
            let k = check_request(self.inner.perception(), self.inner.embedding_len(), r)?;
            let dp = self.rollout(r, a, k)?;
            let collision = if r.reward.needs_perception() {
                learned_collisions(&*self.inner, r, &dp)?
            } else {
                vec![0.0; k * h]
            };
            o.resize(k, h);
            rescore(r.reward, r.dynamics.turning, a, &dp, &collision, h, &mut o.reward);
            o.pose_changes = dp;
            o.collision = collision;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{self, Shipped};
    use hint_engine::eval::views::Views;
    use hint_engine::reward::{Reward, RewardKind};

    #[test]
    fn a_stride_of_two_drives_twice_as_far_with_the_same_models() {
        let shipped = Shipped::load();
        let cpu = shipped.cpu.clone();
        let car = shipped.car();
        let emb = testkit::encode(&*cpu, &vec![90u8; hint_sim::IMAGE_BYTES]);
        let h = 10;
        let actions = vec![0.0f32; h];
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let req = testkit::request(&emb, car, &actions, &reward, Views::ONE);
        let one = testkit::evaluate(&*cpu, req);
        let strided = StrideEvaluator::new(cpu.clone(), 2, RobotKind::Car).unwrap();
        let two = testkit::evaluate(&strided, req);
        // Straight ahead: step t of the strided path is step 2t + 1 of the plain one's
        // continuation, twice as far.
        let (y1, y2) = (one.pose_changes[(h - 1) * 3 + 1], two.pose_changes[(h - 1) * 3 + 1]);
        assert!((y2 / y1 - 2.0).abs() < 0.05, "{y1} {y2}");
        let y_mid = two.pose_changes[4 * 3 + 1];
        assert!((y_mid - y1).abs() < 0.05, "step 5 of the strided path is step 10: {y_mid} {y1}");
        assert!(StrideEvaluator::new(cpu, 2, RobotKind::Jackal).is_err());
    }
}
