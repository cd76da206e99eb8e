//! Privileged evaluators for diagnosis, behind the planners' [`Evaluator`] interface: they
//! replace the learned perception model by the simulator's ground truth (a predicted pose
//! sequence "collides" where the robot's footprint, placed along it from the robot's true pose,
//! overlaps an obstacle of the real world), the learned dynamics model by the true simulator
//! (pose changes from rolling the sampled actions out through [`RobotSim`] from the robot's real
//! state), or both. Only `hint-bench navigate` uses them, to say whether a failure is the
//! perception, the dynamics, or the planner, reward and scenario; a robot never has this
//! information, and no training label comes from it.

use std::sync::{Arc, Mutex};

use hint_engine::eval::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, Samples,
    check_outputs, check_request, learned_collisions, rescore,
};
use hint_engine::reward::Reward;
use hint_sim::{Pose, RobotKind, RobotSim, World};
use rayon::prelude::*;
use serde::Serialize;

/// Which parts of the integrated model are replaced by ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OracleMode {
    /// Learned perception and learned dynamics: the product as served.
    Learned,
    /// Ground-truth collisions, learned dynamics.
    OraclePerception,
    /// Learned perception, the true simulator's pose changes.
    OracleDynamics,
    /// Ground truth for both.
    OracleBoth,
    /// Ground-truth collisions with only the obstacles a camera saw (see [`Sight`]), everything
    /// else taken as free; learned dynamics: a perfect reading of the images, without the odds
    /// of what they do not show.
    OracleSeen,
}

impl OracleMode {
    /// The four rows of the decomposition, in order.
    pub const ALL: [OracleMode; 4] =
        [Self::Learned, Self::OraclePerception, Self::OracleDynamics, Self::OracleBoth];

    /// Name on the command line and in the JSON.
    pub fn name(self) -> &'static str {
        match self {
            Self::Learned => "learned",
            Self::OraclePerception => "oracle-perception",
            Self::OracleDynamics => "oracle-dynamics",
            Self::OracleBoth => "oracle-both",
            Self::OracleSeen => "oracle-seen",
        }
    }

    fn perception(self) -> bool {
        matches!(self, Self::OraclePerception | Self::OracleBoth | Self::OracleSeen)
    }

    fn dynamics(self) -> bool {
        matches!(self, Self::OracleDynamics | Self::OracleBoth)
    }
}

impl std::str::FromStr for OracleMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().chain([Self::OracleSeen]).find(|m| m.name() == s).ok_or_else(|| {
            format!(
                "unknown oracle mode '{s}'; valid: learned, oracle-perception, oracle-dynamics, \
                 oracle-both, oracle-seen"
            )
        })
    }
}

/// What [`OracleMode::OracleSeen`] may know: the obstacles that a camera of `half_fov`
/// (radians either side of the heading, at the robot's camera height) saw from the robot's
/// true pose now or in the last `frames` plans of the episode. A ray stops at the first
/// obstacle at least as tall as the camera; lower ones are seen and do not hide what is behind.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sight {
    /// Half the horizontal field of view, radians.
    pub half_fov: f32,
    /// Earlier plans of the episode whose views count too.
    pub frames: usize,
}

/// Indices of the obstacles of `world` seen from `pose` by a camera `height` metres up with
/// half field of view `half_fov`; two rays a degree, up to 40 m.
pub fn seen_obstacles(world: &World, pose: Pose, height: f32, half_fov: f32) -> Vec<usize> {
    let mut seen = vec![false; world.obstacles.len()];
    let rays = ((half_fov.to_degrees() * 4.0).ceil() as usize).max(1);
    let mut hits: Vec<(f32, usize)> = Vec::new();
    for k in 0..=rays {
        let b = -half_fov + 2.0 * half_fov * k as f32 / rays as f32;
        let d = hint_sim::Vec2::heading(pose.yaw + b);
        hits.clear();
        for (i, o) in world.obstacles.iter().enumerate() {
            if let Some(h) = o.shape.intersect(pose.position(), d)
                && h.t < 40.0
            {
                hits.push((h.t, i));
            }
        }
        hits.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(_, i) in &hits {
            seen[i] = true;
            if world.obstacles[i].height >= height {
                break;
            }
        }
    }
    seen.iter().enumerate().filter(|(_, s)| **s).map(|(i, _)| i).collect()
}

/// `world` with only the obstacles `known` (indices) and no edge to its area, whose walls are
/// known only where seen: what a camera that saw those alone knows of it.
pub fn world_of(world: &World, known: &[usize]) -> World {
    World {
        obstacles: known.iter().map(|&i| world.obstacles[i]).collect(),
        min: hint_sim::Vec2::new(-1e6, -1e6),
        max: hint_sim::Vec2::new(1e6, 1e6),
        ..world.clone()
    }
}

/// An evaluator that knows the world: ground truth in place of the learned parts that `mode`
/// names, the learned `inner` evaluator for the rest. [`OracleEvaluator::set_pose`] must be
/// called with the robot's true pose before each plan.
pub struct OracleEvaluator {
    inner: Arc<dyn Evaluator>,
    world: Arc<World>,
    robot: RobotKind,
    mode: OracleMode,
    pose: Mutex<Pose>,
    sight: Sight,
    /// For [`OracleMode::OracleSeen`]: the obstacles seen in each of the last plans, newest
    /// last, and the world of those alone.
    seen: Mutex<(std::collections::VecDeque<Vec<usize>>, Arc<World>)>,
}

impl OracleEvaluator {
    /// Wraps `inner` for `robot` in `world`.
    pub fn new(
        inner: Arc<dyn Evaluator>,
        world: Arc<World>,
        robot: RobotKind,
        mode: OracleMode,
    ) -> Self {
        let half_fov = robot.spec().camera.hfov_deg.to_radians() * 0.5;
        let seen = Mutex::new((Default::default(), world.clone()));
        let sight = Sight { half_fov, frames: 0 };
        Self { inner, world, robot, mode, pose: Mutex::new(Pose::default()), sight, seen }
    }

    /// What [`OracleMode::OracleSeen`] may know (default: the robot's own camera, now only).
    pub fn with_sight(mut self, sight: Sight) -> Self {
        self.sight = sight;
        self
    }

    /// The robot's true pose now (the frame the predicted pose changes are relative to);
    /// `first` at the first plan of an episode.
    pub fn set_pose(&self, pose: Pose, first: bool) {
        *self.pose.lock().unwrap_or_else(|p| p.into_inner()) = pose;
        if self.mode != OracleMode::OracleSeen {
            return;
        }
        let height = self.robot.spec().camera.height;
        let now = seen_obstacles(&self.world, pose, height, self.sight.half_fov);
        let mut seen = self.seen.lock().unwrap_or_else(|p| p.into_inner());
        if first {
            seen.0.clear();
        }
        seen.0.push_back(now);
        while seen.0.len() > self.sight.frames + 1 {
            seen.0.pop_front();
        }
        let mut keep = vec![false; self.world.obstacles.len()];
        for &i in seen.0.iter().flatten() {
            keep[i] = true;
        }
        let known: Vec<usize> = (0..keep.len()).filter(|&i| keep[i]).collect();
        seen.1 = Arc::new(world_of(&self.world, &known));
    }

    fn pose(&self) -> Pose {
        *self.pose.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Pose changes `[K][H][3]` of rolling `actions` (`[K][H][A]`) out through the true simulator
/// from `state`, relative to the start (x left, y forward, yaw right, as the models predict).
pub fn true_pose_changes(
    robot: RobotKind,
    state: &[f32],
    actions: &[f32],
    horizon: usize,
) -> Vec<f32> {
    let a = robot.spec().action_dim();
    let mut out = vec![0.0f32; actions.len() / a * 3];
    out.par_chunks_mut(horizon * 3).zip(actions.par_chunks(horizon * a)).for_each(|(dp, seq)| {
        let mut sim = RobotSim::with_state(robot, Pose::default(), state);
        // Deterministic robots ignore the generator; the person (not deployable) is not planned for.
        let mut rng = <rand_pcg::Pcg64 as rand::SeedableRng>::seed_from_u64(0);
        for t in 0..horizon {
            sim.step(&seq[t * a..(t + 1) * a], &mut rng);
            dp[t * 3..t * 3 + 3].copy_from_slice(&[sim.pose.x, sim.pose.y, sim.pose.yaw]);
        }
    });
    out
}

/// Cumulative ground-truth collisions `[K][H]` (1 from the first step whose motion touches an
/// obstacle) of pose-change sequences placed from `pose` in `world`; the footprint is checked
/// along each step's straight segment every 0.1 m.
pub fn true_collisions(
    world: &World,
    robot: RobotKind,
    pose: Pose,
    dp: &[f32],
    horizon: usize,
) -> Vec<f32> {
    let spec = robot.spec();
    let mut out = vec![0.0f32; dp.len() / 3];
    out.par_chunks_mut(horizon).zip(dp.par_chunks(horizon * 3)).for_each(|(coll, seq)| {
        let mut last = pose.position();
        let mut hit = false;
        for t in 0..horizon {
            if !hit {
                let p = pose.compose(Pose::new(seq[t * 3], seq[t * 3 + 1], seq[t * 3 + 2]));
                let to = p.position();
                let n = (((to - last).norm() / 0.1).ceil() as usize).max(1);
                hit = (1..=n).any(|i| {
                    let q = last + (to - last) * (i as f32 / n as f32);
                    world.collides(q, spec.footprint_radius, spec.collides_above)
                });
                last = to;
            }
            coll[t] = if hit { 1.0 } else { 0.0 };
        }
    });
    out
}

impl Evaluator for OracleEvaluator {
    fn backend(&self) -> String {
        format!("{} ({})", self.inner.backend(), self.mode.name())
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
        if self.mode == OracleMode::Learned {
            return self.inner.evaluate(batch, out);
        }
        check_outputs(batch, out)?;
        let h = self.inner.perception().horizon;
        let pose = self.pose();
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            let k = check_request(self.inner.perception(), self.inner.embedding_len(), r)?;
            o.resize(k, h);
            // Pose changes: given, the true simulator's, or the learned model's.
            let (dp, actions): (Vec<f32>, &[f32]) = match r.samples {
                Samples::PoseChanges(p) => (p.to_vec(), &[]),
                Samples::Actions(a) if self.mode.dynamics() => {
                    (true_pose_changes(self.robot, r.state, a, h), a)
                }
                Samples::Actions(a) => {
                    // Only the pose changes are needed: no perception.
                    let rw = Reward { collision: 0.0, ..r.reward.clone() };
                    let mut tmp = [EvalOutput::default()];
                    self.inner.evaluate(&[EvalRequest { reward: &rw, ..*r }], &mut tmp)?;
                    (std::mem::take(&mut tmp[0].pose_changes), a)
                }
            };
            let collision = if !r.reward.needs_perception() {
                vec![0.0; k * h]
            } else if self.mode == OracleMode::OracleSeen {
                let world = self.seen.lock().unwrap_or_else(|p| p.into_inner()).1.clone();
                true_collisions(&world, self.robot, pose, &dp, h)
            } else if self.mode.perception() {
                true_collisions(&self.world, self.robot, pose, &dp, h)
            } else {
                // Learned perception of the (true) pose changes.
                learned_collisions(&*self.inner, r, &dp)?
            };
            rescore(r.reward, r.dynamics.turning, actions, &dp, &collision, h, &mut o.reward);
            o.pose_changes = dp;
            o.collision = collision;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hint_sim::world::{Obstacle, Shape};
    use hint_sim::{EnvKind, Vec2};

    #[test]
    fn true_pose_changes_match_the_simulator_and_collisions_the_world() {
        // Straight ahead for 10 steps of the car: 0.375 m a step.
        let dp = true_pose_changes(RobotKind::Car, &[], &[0.0; 10], 10);
        assert!((dp[27 + 1] - 3.75).abs() < 1e-4 && dp[27].abs() < 1e-5, "{dp:?}");
        let mut w = World::empty(EnvKind::Room, 8.0);
        let wall = w.obstacles[0];
        w.obstacles.push(Obstacle {
            shape: Shape::Rect { c: Vec2::new(0.0, 2.0), half: Vec2::new(1.0, 0.1), angle: 0.0 },
            ..wall
        });
        let c = true_collisions(&w, RobotKind::Car, Pose::default(), &dp, 10);
        // Footprint 0.25-ish: the front touches the wall face at y = 1.9 during step 5.
        let first = c.iter().position(|&v| v == 1.0).unwrap();
        assert!((3..=5).contains(&first), "{c:?}");
        assert!(c[first..].iter().all(|&v| v == 1.0) && c[..first].iter().all(|&v| v == 0.0));
        // Turned around, the same sequence drives away from the wall.
        let c =
            true_collisions(&w, RobotKind::Car, Pose::new(0.0, 0.0, std::f32::consts::PI), &dp, 10);
        assert!(c.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn the_seen_oracle_knows_only_what_the_camera_saw() {
        let mut w = World::empty(EnvKind::Room, 8.0);
        let walls = w.obstacles.len();
        let wall = w.obstacles[0];
        let rect = |x: f32, y: f32, height: f32| Obstacle {
            shape: Shape::Rect { c: Vec2::new(x, y), half: Vec2::new(0.3, 0.3), angle: 0.0 },
            height,
            ..wall
        };
        // Ahead (y forward at yaw 0): a tall box, a tall one hidden behind it, a low box and a
        // tall one behind the low one; one tall box behind the robot, one beside it.
        w.obstacles.extend([
            rect(0.0, 2.0, 1.0),
            rect(0.0, 4.0, 1.0),
            rect(2.0, 2.0, 0.1),
            rect(4.0, 4.0, 1.0),
            rect(0.0, -2.0, 1.0),
            rect(-3.0, 0.0, 1.0),
        ]);
        let seen = seen_obstacles(&w, Pose::default(), 0.3, 50f32.to_radians());
        let boxes: Vec<usize> = seen.iter().filter(|&&i| i >= walls).map(|&i| i - walls).collect();
        assert_eq!(boxes, vec![0, 2, 3], "seen: {seen:?}");
        // A full circle sees the boxes behind and beside too, never the hidden one.
        let all = seen_obstacles(&w, Pose::default(), 0.3, std::f32::consts::PI);
        let boxes: Vec<usize> = all.iter().filter(|&&i| i >= walls).map(|&i| i - walls).collect();
        assert_eq!(boxes, vec![0, 2, 3, 4, 5], "seen: {all:?}");

        // The oracle drives into what it has not seen: the box behind, turned towards, is only
        // a collision once a plan has looked at it.
        let models =
            hint_engine::models::PlanModels::load(&hint_engine::models::default_repository())
                .expect("shipped models");
        let cpu: Arc<dyn Evaluator> =
            Arc::new(hint_engine::eval::cpu::CpuEvaluator::new(models.perception.clone()));
        let o = OracleEvaluator::new(cpu, Arc::new(w), RobotKind::Car, OracleMode::OracleSeen)
            .with_sight(Sight { half_fov: 45f32.to_radians(), frames: 1 });
        let dp = true_pose_changes(RobotKind::Car, &[], &[0.0; 10], 10);
        let back = Pose::new(0.0, 0.0, std::f32::consts::PI);
        o.set_pose(Pose::default(), true);
        let world = o.seen.lock().unwrap().1.clone();
        assert!(true_collisions(&world, RobotKind::Car, back, &dp, 10).iter().all(|&v| v == 0.0));
        o.set_pose(back, false);
        let world = o.seen.lock().unwrap().1.clone();
        assert!(true_collisions(&world, RobotKind::Car, back, &dp, 10).contains(&1.0));
        // Still known one plan later (frames: 1), forgotten at a new episode.
        o.set_pose(Pose::default(), false);
        let known = o.seen.lock().unwrap().1.clone();
        let at = |y: f32| {
            known
                .obstacles
                .iter()
                .any(|k| matches!(k.shape, Shape::Rect { c, .. } if c == Vec2::new(0.0, y)))
        };
        assert!(at(2.0) && at(-2.0) && !at(4.0));
        o.set_pose(Pose::default(), true);
        let world = o.seen.lock().unwrap().1.clone();
        assert!(true_collisions(&world, RobotKind::Car, back, &dp, 10).iter().all(|&v| v == 0.0));
    }
}
