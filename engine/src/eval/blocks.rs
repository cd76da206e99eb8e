//! Planning past the models' horizon: **blocks**. The dynamics models predict 10 steps (2.5 s)
//! at once, too short for some robots to find their way round an obstacle. A robot planned in
//! `B` blocks gets `B x H`-step action sequences from the planner (its action space follows
//! [`BlockRobot::planned`], the same network with its horizon `B` times as long); the
//! [`BlockEvaluator`] rolls each out through the robot's own dynamics model block after block,
//! each block from the pose the block before ended in and from the state it left the robot in,
//! and the perception head, a recurrent network over the steps, judges all `B x H` poses (a
//! perception model trained over the long horizon, `perception-long/` of the repository).
//!
//! The state a block starts from is read off the learned models alone: none for the cars; the
//! lagged car's buffer (`yaw_rate_t-3 ..`) is the last actions of the block before; the
//! differential drives' speed and yaw rate and the drones' yaw rate are read off the last
//! predicted step of the block before (distance and yaw change over one control period).
//!
//! Which robots the service plans in blocks their serving profiles say
//! ([`crate::models::RobotModel::in_blocks`]);
//! `hint-bench navigate --horizon-blocks` tries it on any.
//!
//! **Continued share.** The long model's recurrent head is most of such a plan's cost, and its
//! work grows with the steps it judges. A robot whose profile continues only a share of its
//! samples (`[horizon] continued`, [`BlockRobot::continued`]) has every sample's first steps
//! judged by the long model unrolled over them alone (a block, or `[horizon] first_steps`,
//! [`BlockRobot::first_steps`]; causal: the same probabilities it gives those steps over the
//! whole horizon), each sample scored with the last of them held over the steps after, and only
//! the best share by that score judged over the whole horizon. Those get exactly the
//! probabilities and rewards a plan of all samples gives them; the rest get the reward `-inf` (no
//! weight in MPPI's average, never a CEM elite) and their held probabilities.

use std::sync::Arc;

use hint_format::profile::HorizonProfile;

use super::cpu::rollout::task_reward;
use super::views::Views;
use super::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedDynamics, PackedPerception,
    Samples, check_outputs, check_request, learned_collisions, rescore,
};
use crate::reward::Reward;

/// The dynamics model as the planner sees it in `blocks` blocks: the same network, its horizon
/// `blocks` times as long.
pub fn long_dynamics(d: &PackedDynamics, blocks: usize) -> PackedDynamics {
    let mut long = d.clone();
    long.horizon = d.horizon * blocks;
    long
}

/// The perception model unrolled over `horizon` steps (no weight depends on the horizon).
pub fn long_perception(p: &PackedPerception, horizon: usize) -> PackedPerception {
    let mut long = p.clone();
    long.horizon = horizon;
    long
}

/// The long model unrolled over the first steps that rank the samples of those of `robots` that
/// continue only a share of them: [`BlockEvaluator::new`]'s `first`, `None` when none does. One
/// count serves them all (the evaluator refuses robots that rank on another).
pub fn ranking_perception(
    long: &PackedPerception,
    robots: &[BlockRobot],
) -> Option<PackedPerception> {
    robots.iter().find(|r| r.continued < 1.0).map(|r| long_perception(long, r.first_steps))
}

/// A planar pose relative to the start (x left, y forward, yaw right), as the models predict.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Pose {
    x: f32,
    y: f32,
    yaw: f32,
}

fn wrap(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let w = a.rem_euclid(TAU);
    if w > PI { w - TAU } else { w }
}

fn rotate(x: f32, y: f32, angle: f32) -> (f32, f32) {
    let (s, c) = angle.sin_cos();
    (c * x - s * y, s * x + c * y)
}

impl Pose {
    /// A pose change composed onto this pose.
    fn compose(self, d: Pose) -> Pose {
        let (x, y) = rotate(d.x, d.y, self.yaw);
        Pose { x: self.x + x, y: self.y + y, yaw: wrap(self.yaw + d.yaw) }
    }

    /// `other` in this pose's frame.
    fn relative(self, other: Pose) -> Pose {
        let (x, y) = rotate(other.x - self.x, other.y - self.y, -self.yaw);
        Pose { x, y, yaw: wrap(other.yaw - self.yaw) }
    }
}

/// How a block's start state is found from the block before.
#[derive(Clone, Copy, Debug, PartialEq)]
enum StateRule {
    /// No state (the cars).
    None,
    /// The last `n` actions, oldest first (the lagged car's buffer, `yaw_rate_t-3 ..`).
    LastActions(usize),
    /// Forward speed and yaw rate over the last step (the differential drives).
    SpeedAndYawRate,
    /// Yaw rate over the last step (the drones).
    YawRate,
}

impl StateRule {
    fn of(state_names: &[String], action_dim: usize) -> Result<Self, String> {
        let names: Vec<&str> = state_names.iter().map(String::as_str).collect();
        Ok(match names.as_slice() {
            [] => Self::None,
            ["linear_velocity", "angular_velocity"] => Self::SpeedAndYawRate,
            ["yaw_rate"] => Self::YawRate,
            buffer
                if action_dim == 1
                    && buffer.iter().rev().enumerate().all(|(i, n)| {
                        n.strip_suffix(&format!("_t-{}", i + 1)).is_some_and(|a| !a.is_empty())
                    }) =>
            {
                Self::LastActions(buffer.len())
            }
            _ => {
                return Err(format!(
                    "no rule for the start state of a block from the state ({}): planned in \
                     blocks are robots with no state, a buffer of past actions, speed and yaw \
                     rate, or yaw rate",
                    names.join(", ")
                ));
            }
        })
    }
}

/// Rolls action sequences of `blocks` horizons out through a dynamics model trained for one,
/// block after block, each from the pose and state the block before left (module docs).
#[derive(Clone, Copy, Debug)]
pub struct BlockRollout {
    blocks: usize,
    rule: StateRule,
    dt: f32,
}

impl BlockRollout {
    /// `blocks` horizons for a robot with these state names, `action_dim` actions and control
    /// period `dt` seconds.
    ///
    /// # Errors
    /// Fewer than 1 block, a state with no rule, a period that is not positive.
    pub fn new(
        blocks: usize,
        state_names: &[String],
        action_dim: usize,
        dt: f32,
    ) -> Result<Self, String> {
        if blocks == 0 {
            return Err("at least 1 block".into());
        }
        if dt.is_nan() || dt <= 0.0 {
            return Err(format!("control period {dt} s is not positive"));
        }
        Ok(Self { blocks, rule: StateRule::of(state_names, action_dim)?, dt })
    }

    /// How many horizons.
    pub fn blocks(&self) -> usize {
        self.blocks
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
    /// (`[K][B H][A]`) through `dynamics` (as trained, horizon H) on `short`, from `r`'s state.
    ///
    /// # Errors
    /// What `short` refuses.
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
        if a.len() != k * n * adim {
            return Err(EvalError::Invalid(format!(
                "samples have {} values, expected {k} x {n} steps x {adim}",
                a.len()
            )));
        }
        // Only the pose changes are wanted from `short`: a reward that needs no perception and
        // no target (the hierarchy's tracking target spans every block).
        let no_perception = Reward { collision: 0.0, ..Reward::default() };
        let mut poses = vec![Pose::default(); k * n];
        for b in 0..self.blocks {
            let block: Vec<f32> = (0..k)
                .flat_map(|i| {
                    a[(i * n + b * h) * adim..(i * n + (b + 1) * h) * adim].iter().copied()
                })
                .collect();
            let dp = if b == 0 || self.rule == StateRule::None {
                // Every sample starts from the same state: one request.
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
                // Each sample left the robot in its own state.
                let states: Vec<f32> = (0..k)
                    .flat_map(|i| {
                        self.state_for(
                            &a[i * n * adim..(i + 1) * n * adim],
                            &poses[i * n..(i + 1) * n],
                            b * h,
                            adim,
                        )
                    })
                    .collect();
                short.pose_changes(dynamics, &states, &block)?
            };
            for i in 0..k {
                let start = if b == 0 { Pose::default() } else { poses[i * n + b * h - 1] };
                for t in 0..h {
                    let d = &dp[(i * h + t) * 3..(i * h + t) * 3 + 3];
                    poses[i * n + b * h + t] = start.compose(Pose { x: d[0], y: d[1], yaw: d[2] });
                }
            }
        }
        Ok(poses.iter().flat_map(|p| [p.x, p.y, p.yaw]).collect())
    }
}

/// A robot planned in blocks: its dynamics model as trained, as the planner sees it, and how
/// its blocks are rolled out.
#[derive(Clone, Debug)]
pub struct BlockRobot {
    /// The model as trained (one block).
    pub trained: Arc<PackedDynamics>,
    /// The same network with `blocks` times its horizon: the action space the planner samples
    /// and the model the requests name.
    pub planned: Arc<PackedDynamics>,
    /// How its blocks follow one another.
    pub rollout: BlockRollout,
    /// The share of a plan's samples judged over every block (module docs), in (0, 1]; 1 judges
    /// all of them whole.
    pub continued: f32,
    /// How many first steps of every sample are judged to rank them when only a share is
    /// continued: one block unless the profile says fewer.
    pub first_steps: usize,
}

impl BlockRobot {
    /// `trained` planned in `blocks` blocks, for a robot with these state names and control
    /// period.
    ///
    /// # Errors
    /// A state with no rule ([`BlockRollout::new`]), fewer than 2 blocks.
    pub fn new(
        trained: Arc<PackedDynamics>,
        blocks: usize,
        state_names: &[String],
        dt: f32,
    ) -> Result<Self, String> {
        if blocks < 2 {
            return Err(format!("{blocks} block(s): at least 2 (1 is the plain planner)"));
        }
        let rollout = BlockRollout::new(blocks, state_names, trained.action_dim, dt)?;
        let planned = Arc::new(long_dynamics(&trained, blocks));
        let first_steps = trained.horizon;
        Ok(Self { trained, planned, rollout, continued: 1.0, first_steps })
    }

    /// The same robot with its samples ranked on their first `steps` steps (at most one block)
    /// when only a share is continued.
    ///
    /// # Errors
    /// No steps, or more than a block.
    pub fn ranked_on(mut self, steps: usize) -> Result<Self, String> {
        if steps == 0 || steps > self.trained.horizon {
            return Err(format!(
                "{steps} first steps to rank on: 1 to a block's {}",
                self.trained.horizon
            ));
        }
        self.first_steps = steps;
        Ok(self)
    }

    /// The same robot with only the share `continued` of its samples judged past the first
    /// block (module docs).
    ///
    /// # Errors
    /// A share outside (0, 1].
    pub fn continuing(mut self, continued: f32) -> Result<Self, String> {
        if !(continued > 0.0 && continued <= 1.0) {
            return Err(format!("continued share {continued} is not in (0, 1]"));
        }
        self.continued = continued;
        Ok(self)
    }

    /// The same robot with the share it continues and the steps it ranks on as a serving
    /// profile's `[horizon]` says (absent keys: every sample whole, ranked on a block).
    ///
    /// # Errors
    /// A share or a step count [`Self::continuing`] or [`Self::ranked_on`] refuses.
    pub fn following(self, horizon: &HorizonProfile) -> Result<Self, String> {
        let b = self.continuing(horizon.continued.unwrap_or(1.0))?;
        match horizon.first_steps {
            Some(n) => b.ranked_on(n),
            None => Ok(b),
        }
    }

    /// How many of `k` samples are judged over every block: at least 1, at most `k`.
    pub fn kept(&self, k: usize) -> usize {
        ((k as f64 * f64::from(self.continued)).ceil() as usize).clamp(1, k.max(1))
    }
}

/// Evaluates the requests of robots planned in blocks (module docs): requests name a
/// [`BlockRobot::planned`] model; pose-change samples (the hierarchy's first stage) are judged
/// over the long horizon as they are.
pub struct BlockEvaluator {
    /// Rolls out the dynamics, one block at a time.
    short: Arc<dyn Evaluator>,
    /// Judges the whole path: a perception model of the long horizon.
    long: Arc<dyn Evaluator>,
    /// The same model unrolled over the first steps alone, for the robots that continue only a
    /// share of their samples (module docs).
    first: Option<Arc<dyn Evaluator>>,
    robots: Vec<BlockRobot>,
}

impl BlockEvaluator {
    /// `short` evaluates the dynamics models as trained, `long` judges paths of the long
    /// horizon; `robots` are the robots it plans. `first`, the long model unrolled over the
    /// first steps those robots rank on ([`long_perception`], [`BlockRobot::first_steps`]),
    /// judges them for the robots that continue only a share of their samples
    /// ([`BlockRobot::continued`]).
    ///
    /// # Errors
    /// A robot whose blocks do not span `long`'s horizon; one that continues a share with no
    /// `first`, or a `first` whose horizon is not the steps it ranks on.
    pub fn new(
        short: Arc<dyn Evaluator>,
        long: Arc<dyn Evaluator>,
        first: Option<Arc<dyn Evaluator>>,
        robots: Vec<BlockRobot>,
    ) -> Result<Self, String> {
        let h = long.perception().horizon;
        if let Some(r) = robots.iter().find(|r| r.planned.horizon != h) {
            return Err(format!(
                "{} blocks of a {}-step dynamics model do not span the long perception model's \
                 {h} steps",
                r.rollout.blocks, r.trained.horizon
            ));
        }
        for r in robots.iter().filter(|r| r.continued < 1.0) {
            match &first {
                None => {
                    return Err(format!(
                        "a robot continues {} of its samples past the first block, and no \
                         evaluator judges first steps",
                        r.continued
                    ));
                }
                Some(f) if f.perception().horizon != r.first_steps => {
                    return Err(format!(
                        "the first-block evaluator judges {} steps, the robot ranks on {}",
                        f.perception().horizon,
                        r.first_steps
                    ));
                }
                Some(_) => {}
            }
        }
        Ok(Self { short, long, first, robots })
    }

    /// The collision probabilities `[K][B H]` of the paths `dp` (`[K][B H][3]`) when only the
    /// best `kept` of the `k` samples, ranked on their first `h` steps, are judged whole (module
    /// docs), and every sample's reward into `reward`: the exact one for those, `-inf` for the
    /// rest.
    fn judge_best(
        &self,
        first: &dyn Evaluator,
        r: &EvalRequest<'_>,
        a: &[f32],
        dp: &[f32],
        (k, kept, h): (usize, usize, usize),
        reward: &mut [f32],
    ) -> Result<Vec<f32>, EvalError> {
        let n = self.long.perception().horizon;
        let heads: Vec<f32> =
            (0..k).flat_map(|i| dp[i * n * 3..(i * n + h) * 3].iter().copied()).collect();
        let early = learned_collisions(first, r, &heads)?;
        // Each sample's first steps, the last one's probability held over the steps after.
        let mut collision: Vec<f32> = early
            .chunks_exact(h)
            .flat_map(|c| c.iter().copied().chain(std::iter::repeat_n(c[h - 1], n - h)))
            .collect();
        rescore(r.reward, r.dynamics.turning, a, dp, &collision, n, reward);
        let mut order: Vec<usize> = (0..k).collect();
        if kept < k {
            order.select_nth_unstable_by(kept - 1, |&x, &y| reward[y].total_cmp(&reward[x]));
        }
        let best = &mut order[..kept];
        best.sort_unstable();
        let paths: Vec<f32> =
            best.iter().flat_map(|&i| dp[i * n * 3..(i + 1) * n * 3].iter().copied()).collect();
        let whole = learned_collisions(&*self.long, r, &paths)?;
        // The rest take no part; those judged whole are rescored alone.
        reward.fill(f32::NEG_INFINITY);
        let adim = a.len() / k;
        for (&i, c) in best.iter().zip(whole.chunks_exact(n)) {
            collision[i * n..(i + 1) * n].copy_from_slice(c);
            let (path, seq) = (&dp[i * n * 3..(i + 1) * n * 3], &a[i * adim..(i + 1) * adim]);
            reward[i] = task_reward(r.reward, r.dynamics.turning, path, c, seq);
        }
        Ok(collision)
    }
}

impl Evaluator for BlockEvaluator {
    fn backend(&self) -> String {
        self.short.backend()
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

    fn encode_judged(
        &self,
        images: &[ImageInput<'_>],
        judged: &[Views],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        self.long.encode_judged(images, judged)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        check_outputs(batch, out)?;
        let n = self.long.perception().horizon;
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            let Samples::Actions(a) = r.samples else {
                self.long.evaluate(std::slice::from_ref(r), std::slice::from_mut(o))?;
                continue;
            };
            let robot =
                self.robots.iter().find(|b| std::ptr::eq(&*b.planned, r.dynamics)).ok_or_else(
                    || {
                        EvalError::Invalid(format!(
                            "a dynamics model of horizon {} that is not planned in blocks here",
                            r.dynamics.horizon
                        ))
                    },
                )?;
            let k = check_request(self.long.perception(), self.long.embedding_len(), r)?;
            let dp = robot.rollout.poses(&*self.short, &robot.trained, r, a, k)?;
            o.resize(k, n);
            let kept = robot.kept(k);
            let collision = match &self.first {
                Some(first) if kept < k && r.reward.needs_perception() => self.judge_best(
                    &**first,
                    r,
                    a,
                    &dp,
                    (k, kept, robot.first_steps),
                    &mut o.reward,
                )?,
                _ => {
                    let collision = if r.reward.needs_perception() {
                        learned_collisions(&*self.long, r, &dp)?
                    } else {
                        vec![0.0; k * n]
                    };
                    rescore(r.reward, r.dynamics.turning, a, &dp, &collision, n, &mut o.reward);
                    collision
                }
            };
            o.pose_changes = dp;
            o.collision = collision;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::cpu::CpuEvaluator;
    use crate::eval::views::Views;
    use crate::models::{PlanModels, default_repository};
    use crate::reward::RewardKind;

    struct Setup {
        models: PlanModels,
        short: Arc<dyn Evaluator>,
        long: Arc<dyn Evaluator>,
        embedding: Vec<f32>,
    }

    /// The shipped models; the long evaluator is the base perception model unrolled over two
    /// horizons (causal: its first steps are the plain model's).
    fn setup() -> Setup {
        let models = PlanModels::load(&default_repository()).expect("shipped models");
        let short: Arc<dyn Evaluator> = Arc::new(CpuEvaluator::new(models.perception.clone()));
        let h = models.perception.horizon;
        let long: Arc<dyn Evaluator> =
            Arc::new(CpuEvaluator::new(Arc::new(long_perception(&models.perception, 2 * h))));
        let embedding = short
            .encode(&[ImageInput { current: &vec![90u8; 54 * 96 * 3], previous: None }])
            .unwrap()
            .remove(0);
        Setup { models, short, long, embedding }
    }

    /// A request for a differential drive at rest, planned in blocks, on the setup's image.
    fn drive_request<'a>(
        s: &'a Setup,
        robot: &'a BlockRobot,
        actions: &'a [f32],
        reward: &'a Reward,
    ) -> EvalRequest<'a> {
        EvalRequest {
            embedding: &s.embedding,
            dynamics: &robot.planned,
            state: &[0.0, 0.0],
            samples: Samples::Actions(actions),
            reward,
            views: Views::ONE,
        }
    }

    fn block_robot(s: &Setup, robot: &str) -> BlockRobot {
        let m = s.models.robot(robot).unwrap();
        BlockRobot::new(m.dynamics.clone(), 2, &m.manifest.state_names, m.manifest.dt.unwrap())
            .unwrap()
    }

    #[test]
    fn two_blocks_continue_the_first_and_judge_its_steps_as_the_plain_model_does() {
        let s = setup();
        let car = block_robot(&s, "car");
        let h = car.trained.horizon;
        // One sample turning one way for a block, then the other.
        let actions: Vec<f32> = (0..2 * h).map(|t| if t < h { 0.8 } else { -0.8 }).collect();
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let req = |d, samples| EvalRequest {
            embedding: &s.embedding,
            dynamics: d,
            state: &[],
            samples,
            reward: &reward,
            views: Views::ONE,
        };
        let mut one = [EvalOutput::default()];
        s.short.evaluate(&[req(&car.trained, Samples::Actions(&actions[..h]))], &mut one).unwrap();
        let blocks =
            BlockEvaluator::new(s.short.clone(), s.long.clone(), None, vec![car.clone()]).unwrap();
        assert_eq!(blocks.perception().horizon, 2 * h);
        let mut two = [EvalOutput::default()];
        blocks.evaluate(&[req(&car.planned, Samples::Actions(&actions))], &mut two).unwrap();
        let (p1, p2) = (&one[0].pose_changes, &two[0].pose_changes);
        assert_eq!(p2.len(), 2 * h * 3);
        // The first block is the plain rollout; the second starts where it ended and turns back.
        for (a, b) in p1.iter().zip(&p2[..h * 3]) {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
        let at = |p: &[f32], t: usize| Pose { x: p[t * 3], y: p[t * 3 + 1], yaw: p[t * 3 + 2] };
        let (end, last) = (at(p1, h - 1), at(p2, 2 * h - 1));
        assert!(end.y > 1.0 && last.y > end.y, "{end:?} {last:?}");
        assert!(last.yaw.abs() < end.yaw.abs() * 0.5, "turned back: {end:?} {last:?}");
        // A recurrent head is causal: the first h steps' probabilities are the plain model's.
        for (a, b) in one[0].collision.iter().zip(&two[0].collision[..h]) {
            assert!((a - b).abs() < 1e-4, "{a} {b}");
        }
        assert_eq!(two[0].collision.len(), 2 * h);
        // The hierarchy's tracking stage: a target over every block.
        let target: Vec<f32> = p2.clone();
        let track = Reward::track(target);
        let mut tracked = [EvalOutput::default()];
        let r = EvalRequest { reward: &track, ..req(&car.planned, Samples::Actions(&actions)) };
        blocks.evaluate(&[r], &mut tracked).unwrap();
        assert!(tracked[0].reward[0].abs() < 1e-3, "its own path tracks perfectly");
        // The model as trained is not one it plans in blocks.
        let e = blocks.evaluate(&[req(&car.trained, Samples::Actions(&actions))], &mut two);
        assert!(matches!(e, Err(EvalError::Invalid(m)) if m.contains("not planned in blocks")));
    }

    #[test]
    fn a_differential_drive_continues_at_the_speed_it_reached() {
        let s = setup();
        let jackal = block_robot(&s, "jackal");
        let h = jackal.trained.horizon;
        // Full speed straight on, from rest: the second block, started from the speed the first
        // block's last step shows, covers more ground than the first (which accelerated).
        let actions: Vec<f32> = (0..2 * h).flat_map(|_| [1.2, 0.0]).collect();
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let req = drive_request(&s, &jackal, &actions, &reward);
        let blocks =
            BlockEvaluator::new(s.short.clone(), s.long.clone(), None, vec![jackal.clone()])
                .unwrap();
        let mut o = [EvalOutput::default()];
        blocks.evaluate(&[req], &mut o).unwrap();
        let y = |t: usize| o[0].pose_changes[t * 3 + 1];
        let (first, second) = (y(h - 1), y(2 * h - 1) - y(h - 1));
        assert!(first > 0.5 && second > first, "{first} {second}");
        // 2 blocks need a long evaluator of twice the horizon.
        assert!(BlockEvaluator::new(s.short.clone(), s.short.clone(), None, vec![jackal]).is_err());
    }

    #[test]
    fn a_continued_share_judges_the_best_samples_whole_and_drops_the_rest() {
        let s = setup();
        let jackal = block_robot(&s, "jackal");
        let h = jackal.trained.horizon;
        let n = 2 * h;
        let k = 64;
        // Samples that differ: speeds and turns of a fixed pattern.
        let actions: Vec<f32> = (0..k)
            .flat_map(|i| {
                let (v, w) = (0.2 + (i % 8) as f32 * 0.15, ((i / 8) as f32 - 3.5) * 0.25);
                (0..n).flat_map(move |t| [v, if t < h { w } else { -w }])
            })
            .collect();
        let reward = Reward::preset(RewardKind::GoalAngle, [1.0, 5.0]);
        let req = drive_request(&s, &jackal, &actions, &reward);
        let first: Arc<dyn Evaluator> =
            Arc::new(CpuEvaluator::new(Arc::new(long_perception(s.long.perception(), h))));
        let whole =
            BlockEvaluator::new(s.short.clone(), s.long.clone(), None, vec![jackal.clone()])
                .unwrap();
        let quarter = jackal.clone().continuing(0.25).unwrap();
        assert_eq!(quarter.kept(k), 16);
        assert_eq!((quarter.kept(1), quarter.kept(3)), (1, 1), "at least one, rounded up");
        let part = BlockEvaluator::new(
            s.short.clone(),
            s.long.clone(),
            Some(first.clone()),
            vec![quarter.clone()],
        )
        .unwrap();
        let (mut a, mut b) = ([EvalOutput::default()], [EvalOutput::default()]);
        whole.evaluate(&[req], &mut a).unwrap();
        part.evaluate(&[req], &mut b).unwrap();
        assert_eq!(a[0].pose_changes, b[0].pose_changes, "the same paths");
        let kept: Vec<usize> = (0..k).filter(|&i| b[0].reward[i].is_finite()).collect();
        assert_eq!(kept.len(), 16);
        for i in 0..k {
            let (ca, cb) =
                (&a[0].collision[i * n..(i + 1) * n], &b[0].collision[i * n..(i + 1) * n]);
            // The first block is judged the same for every sample (the long head is causal).
            for t in 0..h {
                assert!((ca[t] - cb[t]).abs() < 1e-5, "sample {i} step {t}: {} {}", ca[t], cb[t]);
            }
            if kept.contains(&i) {
                // Judged whole: today's probabilities and reward.
                for t in h..n {
                    assert!((ca[t] - cb[t]).abs() < 1e-5, "sample {i} step {t}");
                }
                assert!((a[0].reward[i] - b[0].reward[i]).abs() < 1e-4, "sample {i}");
            } else {
                assert_eq!(b[0].reward[i], f32::NEG_INFINITY, "sample {i} takes no part");
                assert!(cb[h..].iter().all(|&c| c == cb[h - 1]), "its last probability held");
            }
        }
        // The kept are the best by the first block's judgement, the rest held: every dropped
        // sample scores no better so than the worst kept.
        let mut held = vec![0.0; k];
        rescore(
            &reward,
            jackal.planned.turning,
            &actions,
            &b[0].pose_changes,
            &{
                let mut c = b[0].collision.clone();
                for i in 0..k {
                    let last = c[i * n + h - 1];
                    c[i * n + h..(i + 1) * n].fill(last);
                }
                c
            },
            n,
            &mut held,
        );
        let worst_kept = kept.iter().map(|&i| held[i]).fold(f32::INFINITY, f32::min);
        assert!((0..k).filter(|i| !kept.contains(i)).all(|i| held[i] <= worst_kept + 1e-5));
        // A plan in MPPI runs on what is kept; a share with no first-block evaluator is refused.
        let e = BlockEvaluator::new(s.short.clone(), s.long.clone(), None, vec![quarter.clone()]);
        assert!(e.err().unwrap().contains("first steps"));
        let e = BlockEvaluator::new(
            s.short.clone(),
            s.long.clone(),
            Some(s.long.clone()),
            vec![quarter],
        );
        assert!(e.err().unwrap().contains("ranks on"));
        assert!(
            jackal.clone().continuing(0.0).is_err() && jackal.clone().continuing(f32::NAN).is_err()
        );
        // Ranked on the first 5 steps: those judged for every sample, the best quarter whole.
        let five = jackal.clone().continuing(0.25).unwrap().ranked_on(5).unwrap();
        assert!(jackal.clone().ranked_on(0).is_err() && jackal.clone().ranked_on(h + 1).is_err());
        let first5: Arc<dyn Evaluator> =
            Arc::new(CpuEvaluator::new(Arc::new(long_perception(s.long.perception(), 5))));
        let e = BlockEvaluator::new(
            s.short.clone(),
            s.long.clone(),
            Some(first.clone()),
            vec![five.clone()],
        );
        assert!(e.err().unwrap().contains("ranks on 5"), "a first evaluator of a whole block");
        let part =
            BlockEvaluator::new(s.short.clone(), s.long.clone(), Some(first5), vec![five]).unwrap();
        let mut c = [EvalOutput::default()];
        part.evaluate(&[req], &mut c).unwrap();
        let kept: Vec<usize> = (0..k).filter(|&i| c[0].reward[i].is_finite()).collect();
        assert_eq!(kept.len(), 16);
        for i in 0..k {
            let (ca, cc) =
                (&a[0].collision[i * n..(i + 1) * n], &c[0].collision[i * n..(i + 1) * n]);
            let judged = if kept.contains(&i) { n } else { 5 };
            for t in 0..judged {
                assert!((ca[t] - cc[t]).abs() < 1e-5, "sample {i} step {t}: {} {}", ca[t], cc[t]);
            }
            if kept.contains(&i) {
                assert!((a[0].reward[i] - c[0].reward[i]).abs() < 1e-4, "sample {i}");
            } else {
                assert!(cc[5..].iter().all(|&v| v == cc[4]), "its 5th step's probability held");
            }
        }
    }

    #[test]
    fn block_states_follow_the_robots_state_names() {
        let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let rule = |n: &[&str], a| StateRule::of(&names(n), a);
        assert_eq!(rule(&[], 1), Ok(StateRule::None));
        assert_eq!(
            rule(&["yaw_rate_t-3", "yaw_rate_t-2", "yaw_rate_t-1"], 1),
            Ok(StateRule::LastActions(3))
        );
        assert_eq!(
            rule(&["linear_velocity", "angular_velocity"], 2),
            Ok(StateRule::SpeedAndYawRate)
        );
        assert_eq!(rule(&["yaw_rate"], 1), Ok(StateRule::YawRate));
        assert!(rule(&["yaw_rate_t-1", "yaw_rate_t-2"], 1).is_err(), "newest last");
        assert!(rule(&["battery"], 1).unwrap_err().contains("battery"));
        // The lagged car's buffer continues from the block's last actions.
        let lag = BlockRollout::new(2, &names(&["a_t-2", "a_t-1"]), 1, 0.25).unwrap();
        let actions: Vec<f32> = (0..8).map(|t| t as f32).collect();
        assert_eq!(lag.state_for(&actions, &[Pose::default(); 8], 4, 1), [2.0, 3.0]);
        // A drive's speed and yaw rate come from its last step.
        let drive =
            BlockRollout::new(2, &names(&["linear_velocity", "angular_velocity"]), 2, 0.5).unwrap();
        let poses = [Pose { x: 0.0, y: 0.5, yaw: 0.0 }, Pose { x: 0.0, y: 1.0, yaw: 0.1 }];
        let s = drive.state_for(&[0.0; 8], &poses, 2, 2);
        assert!((s[0] - 1.0).abs() < 1e-5 && (s[1] - 0.2).abs() < 1e-5, "{s:?}");
        assert!(BlockRollout::new(2, &[], 1, 0.0).is_err());
    }
}
