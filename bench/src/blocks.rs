//! An experiment for `hint-bench navigate --horizon-blocks B`: **a longer horizon with every
//! step planned**. The models look 10 steps ahead (2.5 s), too short for the right-only car's
//! loop or for a Jackal to find its way round a long obstacle. Unlike `--stride`, which held
//! each action for several steps and judged every N-th pose, this plans `B x 10` distinct
//! actions: the planner samples `B x 10`-step sequences, [`BlockEvaluator`] rolls them out
//! through the robot's own dynamics model in `B` blocks of 10 (each from the pose the block
//! before ended in, and from the state it left the robot in), and the perception head, a
//! recurrent network over the steps, is unrolled over all `B x 10` poses (the perception model
//! as trained for 10, or a model trained for the longer horizon). Not served.
//!
//! The state a block starts from: none for the cars; the lagged car's buffer is the last three
//! actions of the block before; the differential drives' velocities and the drones' yaw rate
//! are read off the last predicted step of the block before (distance and yaw change over one
//! control period), so nothing but the learned models is used.

use std::sync::Arc;

use hint_engine::eval::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedDynamics, PackedPerception,
    Samples, check_outputs, check_request,
};
use hint_engine::reward::Reward;
use hint_sim::{Pose, RobotKind};

use crate::oracle::{learned_collisions, rescore};

/// The dynamics model as the planner sees it under [`BlockEvaluator`]: the same network, its
/// horizon `blocks` times as long (the planner's action space follows it).
pub fn long_dynamics(d: &PackedDynamics, blocks: usize) -> PackedDynamics {
    let mut long = d.clone();
    long.horizon = d.horizon * blocks;
    long
}

/// The perception model unrolled over `horizon` steps (its weights do not depend on it).
pub fn long_perception(p: &PackedPerception, horizon: usize) -> PackedPerception {
    let mut long = p.clone();
    long.horizon = horizon;
    long
}

/// How a block's start state is found from the block before.
#[derive(Clone, Copy, Debug, PartialEq)]
enum StateRule {
    /// No state (the cars).
    None,
    /// The last `n` actions, oldest first (the lagged car's buffer).
    LastActions(usize),
    /// Forward speed and yaw rate over the last step (the differential drives).
    SpeedAndYawRate,
    /// Yaw rate over the last step (the drones).
    YawRate,
}

impl StateRule {
    fn of(robot: RobotKind) -> Result<Self, String> {
        let names = robot.spec().state_names;
        Ok(match names {
            [] => Self::None,
            _ if robot == RobotKind::CarLag => Self::LastActions(names.len()),
            ["linear_velocity", "angular_velocity"] => Self::SpeedAndYawRate,
            ["yaw_rate"] => Self::YawRate,
            _ => {
                return Err(format!(
                    "--horizon-blocks: no rule for {robot}'s state ({})",
                    names.join(", ")
                ));
            }
        })
    }
}

/// Rolls action sequences of `blocks` horizons out through a dynamics model trained for one,
/// block after block, each from the pose and state the block before left (module docs). Shared
/// by [`BlockEvaluator`] and the `--stride` experiment.
#[derive(Clone, Copy, Debug)]
pub struct BlockRollout {
    blocks: usize,
    rule: StateRule,
    dt: f32,
}

impl BlockRollout {
    /// `blocks` horizons for `robot`.
    ///
    /// # Errors
    /// A robot whose state has no rule.
    pub fn new(blocks: usize, robot: RobotKind) -> Result<Self, String> {
        Ok(Self { blocks, rule: StateRule::of(robot)?, dt: robot.spec().dt })
    }

    /// The start state of the block that begins at step `end` (> 0), from a sample's actions
    /// `[B H][A]` and the poses rolled out so far (relative to the start).
    fn state_for(&self, actions: &[f32], poses: &[Pose], end: usize, adim: usize) -> Vec<f32> {
        match self.rule {
            StateRule::None => Vec::new(),
            StateRule::LastActions(n) => actions[(end - n) * adim..end * adim].to_vec(),
            StateRule::SpeedAndYawRate | StateRule::YawRate => {
                let before = if end >= 2 { poses[end - 2] } else { Pose::default() };
                let last = before.relative(poses[end - 1]);
                let w = last.yaw / self.dt;
                if self.rule == StateRule::YawRate {
                    vec![w]
                } else {
                    vec![last.x.hypot(last.y) / self.dt, w]
                }
            }
        }
    }

    /// Pose changes `[K][B H][3]` (relative to the start) of the action sequences `a`
    /// (`[K][B H][A]`) through `dynamics` (horizon H) on `short`, from `r`'s state.
    pub fn poses(
        &self,
        short: &dyn Evaluator,
        dynamics: &PackedDynamics,
        r: &EvalRequest<'_>,
        a: &[f32],
        k: usize,
    ) -> Result<Vec<f32>, EvalError> {
        let (h, adim) = (dynamics.horizon, dynamics.action_dim);
        let n = h * self.blocks;
        let no_perception = Reward { collision: 0.0, ..r.reward.clone() };
        let mut poses = vec![Pose::default(); k * n];
        for b in 0..self.blocks {
            let block: Vec<f32> = (0..k)
                .flat_map(|i| {
                    a[(i * n + b * h) * adim..(i * n + (b + 1) * h) * adim].iter().copied()
                })
                .collect();
            let dp = if b == 0 || self.rule == StateRule::None {
                let req = EvalRequest {
                    dynamics,
                    state: if b == 0 { r.state } else { &[] },
                    samples: Samples::Actions(&block),
                    reward: &no_perception,
                    ..*r
                };
                let mut o = [EvalOutput::default()];
                short.evaluate(&[req], &mut o)?;
                std::mem::take(&mut o[0].pose_changes)
            } else {
                let states: Vec<Vec<f32>> = (0..k)
                    .map(|i| {
                        self.state_for(
                            &a[i * n * adim..(i + 1) * n * adim],
                            &poses[i * n..(i + 1) * n],
                            b * h,
                            adim,
                        )
                    })
                    .collect();
                let reqs: Vec<EvalRequest<'_>> = (0..k)
                    .map(|i| EvalRequest {
                        dynamics,
                        state: &states[i],
                        samples: Samples::Actions(&block[i * h * adim..(i + 1) * h * adim]),
                        reward: &no_perception,
                        ..*r
                    })
                    .collect();
                let mut o = vec![EvalOutput::default(); k];
                short.evaluate(&reqs, &mut o)?;
                o.into_iter().flat_map(|o| o.pose_changes).collect()
            };
            for i in 0..k {
                let start = if b == 0 { Pose::default() } else { poses[i * n + b * h - 1] };
                for t in 0..h {
                    let d = &dp[(i * h + t) * 3..(i * h + t) * 3 + 3];
                    poses[i * n + b * h + t] = start.compose(Pose::new(d[0], d[1], d[2]));
                }
            }
        }
        Ok(poses.iter().flat_map(|p| [p.x, p.y, p.yaw]).collect())
    }
}

/// Plans `blocks` horizons of the models at once (module docs).
pub struct BlockEvaluator {
    /// Rolls out the dynamics, one block at a time.
    short: Arc<dyn Evaluator>,
    /// Judges the whole path: the perception head unrolled over every block.
    long: Arc<dyn Evaluator>,
    /// The robot's dynamics model as trained (one block).
    dynamics: Arc<PackedDynamics>,
    rollout: BlockRollout,
}

impl BlockEvaluator {
    /// `short` evaluates the models as trained, `long` has the perception head unrolled over
    /// `blocks` of the dynamics model's horizon; `dynamics` is the robot's.
    ///
    /// # Errors
    /// Fewer than 2 blocks, a `long` evaluator of another horizon, a robot whose state has no
    /// rule.
    pub fn new(
        short: Arc<dyn Evaluator>,
        long: Arc<dyn Evaluator>,
        dynamics: Arc<PackedDynamics>,
        blocks: usize,
        robot: RobotKind,
    ) -> Result<Self, String> {
        if blocks < 2 {
            return Err("--horizon-blocks: at least 2 blocks (1 is the plain planner)".into());
        }
        if long.perception().horizon != dynamics.horizon * blocks {
            return Err(format!(
                "--horizon-blocks: the long evaluator's horizon {} is not {blocks} x {}",
                long.perception().horizon,
                dynamics.horizon
            ));
        }
        let rollout = BlockRollout::new(blocks, robot)?;
        Ok(Self { short, long, dynamics, rollout })
    }
}

impl Evaluator for BlockEvaluator {
    fn backend(&self) -> String {
        format!("{} ({} blocks)", self.short.backend(), self.rollout.blocks)
    }

    fn embedding_len(&self) -> usize {
        self.long.embedding_len()
    }

    fn perception(&self) -> &PackedPerception {
        self.long.perception()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        self.long.encode(images)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        check_outputs(batch, out)?;
        let n = self.long.perception().horizon;
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            let Samples::Actions(a) = r.samples else {
                // Pose-change samples (the hierarchy's first stage): judged over the long horizon.
                self.long.evaluate(std::slice::from_ref(r), std::slice::from_mut(o))?;
                continue;
            };
            let k = check_request(self.long.perception(), self.long.embedding_len(), r)?;
            let dp = self.rollout.poses(&*self.short, &self.dynamics, r, a, k)?;
            let collision = if r.reward.needs_perception() {
                learned_collisions(&*self.long, r, &dp)?
            } else {
                vec![0.0; k * n]
            };
            o.resize(k, n);
            rescore(r.reward, a, &dp, &collision, n, &mut o.reward);
            o.pose_changes = dp;
            o.collision = collision;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hint_engine::eval::cpu::CpuEvaluator;
    use hint_engine::models::{PlanModels, default_repository};
    use hint_engine::reward::RewardKind;

    fn setup(robot: &str) -> (PlanModels, Arc<dyn Evaluator>, Arc<dyn Evaluator>, Vec<f32>) {
        let m = PlanModels::load(&default_repository()).expect("shipped models");
        let short: Arc<dyn Evaluator> = Arc::new(CpuEvaluator::new(m.perception.clone()));
        let h = m.robot(robot).unwrap().dynamics.horizon;
        let long: Arc<dyn Evaluator> =
            Arc::new(CpuEvaluator::new(Arc::new(long_perception(&m.perception, 2 * h))));
        let emb = short
            .encode(&[ImageInput { current: &vec![90u8; 54 * 96 * 3], previous: None }])
            .unwrap()
            .remove(0);
        (m, short, long, emb)
    }

    #[test]
    fn two_blocks_continue_the_first_and_judge_its_steps_as_the_plain_model_does() {
        let (m, short, long, emb) = setup("car");
        let car = m.robot("car").unwrap().dynamics.clone();
        let h = car.horizon;
        let long_car = long_dynamics(&car, 2);
        // One sample turning one way for a block, then the other.
        let actions: Vec<f32> = (0..2 * h).map(|t| if t < h { 0.8 } else { -0.8 }).collect();
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let req = |d, samples| EvalRequest {
            embedding: &emb,
            dynamics: d,
            state: &[],
            samples,
            reward: &reward,
            views: hint_engine::eval::views::Views::ONE,
        };
        let mut one = [EvalOutput::default()];
        short.evaluate(&[req(&car, Samples::Actions(&actions[..h]))], &mut one).unwrap();
        let blocks =
            BlockEvaluator::new(short.clone(), long.clone(), car.clone(), 2, RobotKind::Car)
                .unwrap();
        assert_eq!(blocks.perception().horizon, 2 * h);
        let mut two = [EvalOutput::default()];
        blocks.evaluate(&[req(&long_car, Samples::Actions(&actions))], &mut two).unwrap();
        let (p1, p2) = (&one[0].pose_changes, &two[0].pose_changes);
        assert_eq!(p2.len(), 2 * h * 3);
        // The first block is the plain rollout; the second starts where it ended and turns back.
        for (a, b) in p1.iter().zip(&p2[..h * 3]) {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
        let end = Pose::new(p1[(h - 1) * 3], p1[(h - 1) * 3 + 1], p1[(h - 1) * 3 + 2]);
        let last = Pose::new(p2[(2 * h - 1) * 3], p2[(2 * h - 1) * 3 + 1], p2[(2 * h - 1) * 3 + 2]);
        assert!(end.y > 1.0 && last.y > end.y, "{end:?} {last:?}");
        assert!(last.yaw.abs() < end.yaw.abs() * 0.5, "turned back: {end:?} {last:?}");
        // A recurrent head is causal: the first h steps' probabilities are the plain model's.
        for (a, b) in one[0].collision.iter().zip(&two[0].collision[..h]) {
            assert!((a - b).abs() < 1e-4, "{a} {b}");
        }
        assert_eq!(two[0].collision.len(), 2 * h);
    }

    #[test]
    fn a_differential_drive_continues_at_the_speed_it_reached() {
        let (m, short, long, emb) = setup("jackal");
        let d = m.robot("jackal").unwrap().dynamics.clone();
        let h = d.horizon;
        let long_d = long_dynamics(&d, 2);
        // Full speed straight on, from rest: the second block, started from the speed the first
        // block's last step shows, covers more ground than the first (which accelerated).
        let actions: Vec<f32> = (0..2 * h).flat_map(|_| [1.2, 0.0]).collect();
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let req = EvalRequest {
            embedding: &emb,
            dynamics: &long_d,
            state: &[0.0, 0.0],
            samples: Samples::Actions(&actions),
            reward: &reward,
            views: hint_engine::eval::views::Views::ONE,
        };
        let blocks = BlockEvaluator::new(short, long, d.clone(), 2, RobotKind::Jackal).unwrap();
        let mut o = [EvalOutput::default()];
        blocks.evaluate(&[req], &mut o).unwrap();
        let y = |t: usize| o[0].pose_changes[t * 3 + 1];
        let (first, second) = (y(h - 1), y(2 * h - 1) - y(h - 1));
        assert!(first > 0.5 && second > first, "{first} {second}");
        // 2 blocks need a long evaluator of twice the horizon.
        let (m2, short2, _, _) = setup("jackal");
        assert!(
            BlockEvaluator::new(
                short2.clone(),
                short2,
                m2.robot("jackal").unwrap().dynamics.clone(),
                2,
                RobotKind::Jackal
            )
            .is_err()
        );
    }
}
