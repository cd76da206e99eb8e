//! Data collection: a robot wanders a world under a random-walk policy, the camera records
//! what it sees, and every step becomes a dataset row. After a collision the episode ends and
//! the robot is put back at a random free pose. A collection may span many worlds
//! ([`CollectConfig::worlds`]): the steps are shared equally between world seeds `seed,
//! seed + 1, ..`, and the episode running when a world's share is used up ends there.
//!
//! Row `t` holds the image, state and (odometry) pose at `t`, whether the robot is in
//! collision at `t`, and the action executed from `t` with the pose change it caused. A
//! collision row is its episode's last (`done`): no action is executed from it.

use std::fmt;
use std::str::FromStr;

use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, IMAGE_BYTES};
use crate::dataset::{DatasetMeta, Step};
use crate::geometry::Pose;
use crate::robot::{RobotKind, RobotSim, gauss};
use crate::world::{EnvKind, World};

/// How actions are drawn during collection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Policy {
    /// Ornstein-Uhlenbeck random walk: each action drifts from the last, so the robot drives
    /// smooth curves and straight runs (the paper's perception data).
    Correlated,
    /// Independent uniform actions within the bounds (the paper's dynamics data).
    Uniform,
    /// **Diagnosis only, never a product recipe**: [`FAN_PATHS`] episodes of at most
    /// [`FAN_STEPS`] steps from each start pose, the robot put back at the same pose after each,
    /// actions drawn as MPPI draws its samples (noise of half the action range, smoothed 0.6,
    /// around the middle of the bounds). Many paths from one image, which no real robot can
    /// drive (it cannot be put back), to ask whether the perception network *can* learn which
    /// way is dangerous when the data show it (docs/RESULTS.md, section 3).
    Fan,
}

/// Paths per start pose of [`Policy::Fan`].
pub const FAN_PATHS: u32 = 8;
/// Longest episode of [`Policy::Fan`], steps.
pub const FAN_STEPS: u32 = 10;

impl Policy {
    /// Name on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            Self::Correlated => "correlated",
            Self::Uniform => "uniform",
            Self::Fan => "fan",
        }
    }
}

impl fmt::Display for Policy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Policy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "correlated" => Ok(Self::Correlated),
            "uniform" => Ok(Self::Uniform),
            "fan" => Ok(Self::Fan),
            _ => Err(format!("unknown policy '{s}'; valid policies: correlated, uniform, fan")),
        }
    }
}

/// Random-walk action source for one robot.
#[derive(Clone, Debug)]
pub struct RandomWalk {
    policy: Policy,
    low: Vec<f32>,
    high: Vec<f32>,
    /// Mean the correlated walk reverts to, per component (forward speeds lean fast).
    mean: Vec<f32>,
    current: Vec<f32>,
}

impl RandomWalk {
    /// A walk within `kind`'s action bounds.
    pub fn new(kind: RobotKind, policy: Policy) -> Self {
        let spec = kind.spec();
        let mean: Vec<f32> = (0..spec.action_dim())
            .map(|i| {
                let (lo, hi) = (spec.action_low[i], spec.action_high[i]);
                // Linear velocity components drive mostly forward; turn rates centre.
                if spec.action_names[i] == "linear_velocity" {
                    lo + 0.75 * (hi - lo)
                } else {
                    0.5 * (lo + hi)
                }
            })
            .collect();
        Self {
            policy,
            low: spec.action_low.clone(),
            high: spec.action_high,
            current: mean.clone(),
            mean,
        }
    }

    /// Starts afresh (after a reset).
    pub fn reset(&mut self) {
        self.current.clone_from(&self.mean);
    }

    /// Next action.
    pub fn sample(&mut self, rng: &mut impl rand::Rng) -> Vec<f32> {
        for i in 0..self.current.len() {
            let (lo, hi) = (self.low[i], self.high[i]);
            self.current[i] = match self.policy {
                Policy::Uniform => {
                    if hi > lo {
                        rng.random_range(lo..=hi)
                    } else {
                        lo
                    }
                }
                Policy::Fan => {
                    let half = 0.5 * (hi - lo);
                    let mid = 0.5 * (hi + lo);
                    (0.6 * (mid + half * gauss(rng)) + 0.4 * self.current[i]).clamp(lo, hi)
                }
                Policy::Correlated => {
                    let half = 0.5 * (hi - lo);
                    let a = self.current[i]
                        + 0.15 * (self.mean[i] - self.current[i])
                        + 0.35 * half * gauss(rng);
                    a.clamp(lo, hi)
                }
            };
        }
        self.current.clone()
    }
}

/// What to collect.
#[derive(Clone, Debug)]
pub struct CollectConfig {
    /// Robot kind.
    pub robot: RobotKind,
    /// Environment family.
    pub env: EnvKind,
    /// Steps (rows) to record.
    pub steps: u64,
    /// Seed of the (first) world and of everything random in the collection.
    pub seed: u64,
    /// Action source.
    pub policy: Policy,
    /// Worlds to spread the steps over (seeds `seed .. seed + worlds`); at least 1.
    pub worlds: u64,
    /// **Diagnosis only**: record the person's true poses instead of its drifting IMU-like
    /// estimate ([`RobotSim::set_exact_odometry`]); other kinds record the truth anyway.
    pub exact_odometry: bool,
}

impl CollectConfig {
    /// The dataset metadata this collection writes.
    pub fn meta(&self) -> DatasetMeta {
        DatasetMeta::simulated(
            self.robot,
            self.env,
            self.policy.name(),
            (self.seed, self.worlds),
            &format!(
                "hint-sim {}{}",
                env!("CARGO_PKG_VERSION"),
                if self.exact_odometry { ", exact odometry (diagnosis)" } else { "" }
            ),
        )
    }
}

/// A running collection: yields one [`Step`] per call until `steps` are done.
pub struct Collector {
    config: CollectConfig,
    world: World,
    robot: RobotSim,
    camera: Camera,
    walk: RandomWalk,
    rng: rand_pcg::Pcg64,
    emitted: u64,
    episode: u32,
    step_in_episode: u32,
    in_collision: bool,
    /// Index of the current world (`seed + world_index`).
    world_index: u64,
    /// [`Policy::Fan`]: the start pose of the current fan and the paths driven from it.
    fan: (Pose, u32),
}

impl Collector {
    /// Generates the world from the seed and places the robot.
    pub fn new(config: CollectConfig) -> Self {
        let world = World::generate(config.env, config.seed);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(config.seed.wrapping_add(0x5eed));
        let spec = config.robot.spec();
        let start = world.random_free_pose(spec.footprint_radius, spec.collides_above, &mut rng);
        let mut robot = RobotSim::new(config.robot, start);
        robot.set_exact_odometry(config.exact_odometry);
        Self {
            robot,
            camera: Camera::new(spec.camera),
            walk: RandomWalk::new(config.robot, config.policy),
            world,
            rng,
            config,
            emitted: 0,
            episode: 0,
            step_in_episode: 0,
            in_collision: false,
            world_index: 0,
            fan: (start, 0),
        }
    }

    /// Whether the current world's share of the steps is used up (more worlds to come).
    fn world_done(&self) -> bool {
        let worlds = self.config.worlds.max(1);
        self.world_index + 1 < worlds
            && self.emitted + 1 >= (self.world_index + 1) * self.config.steps / worlds
    }

    /// The world being collected in.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// Produces the next row into `step` (reusing its buffers); returns false when done.
    pub fn next_into(&mut self, step: &mut Step) -> bool {
        if self.emitted >= self.config.steps {
            return false;
        }
        let last_row = self.emitted + 1 == self.config.steps;
        step.image.resize(IMAGE_BYTES, 0);
        self.camera.render(
            &self.world,
            self.robot.pose,
            self.robot.camera_height(),
            &mut step.image,
        );
        step.episode = self.episode;
        step.step = self.step_in_episode;
        step.state = self.robot.state();
        step.pose = self.robot.measured;
        step.collision = self.in_collision;
        let a_dim = self.robot.spec().action_dim();
        let fan_done = self.config.policy == Policy::Fan && self.step_in_episode >= FAN_STEPS;
        if self.in_collision || last_row || self.world_done() || fan_done {
            step.action = vec![0.0; a_dim];
            step.pose_change = Pose::default();
            step.done = true;
            self.start_episode();
        } else {
            let action = self.walk.sample(&mut self.rng);
            let before = self.robot.measured;
            let path = self.robot.step(&action, &mut self.rng);
            let spec = self.robot.spec();
            let hit = path.iter().position(|p| {
                self.world.collides(p.position(), spec.footprint_radius, spec.collides_above)
            });
            if let Some(i) = hit {
                // The bumper stops the robot where it first touched.
                self.robot.stop_at(path[i]);
            }
            self.in_collision = hit.is_some();
            let spec = self.robot.spec();
            step.action = spec.clip_action(&action);
            step.pose_change = before.relative(self.robot.measured);
            step.done = false;
            self.step_in_episode += 1;
        }
        self.emitted += 1;
        true
    }

    fn start_episode(&mut self) {
        // A fan goes on from the same pose until it has all its paths (or the world changes).
        let mut fresh = true;
        if self.world_done() {
            self.world_index += 1;
            self.world = World::generate(self.config.env, self.config.seed + self.world_index);
        } else if self.config.policy == Policy::Fan && self.fan.1 + 1 < FAN_PATHS {
            fresh = false;
        }
        let spec = self.robot.spec().clone();
        let pose = if fresh {
            let p = self.world.random_free_pose(
                spec.footprint_radius,
                spec.collides_above,
                &mut self.rng,
            );
            self.fan = (p, 0);
            p
        } else {
            self.fan.1 += 1;
            self.fan.0
        };
        self.robot.reset(pose);
        self.walk.reset();
        self.in_collision = false;
        self.episode += 1;
        self.step_in_episode = 0;
    }
}

impl Iterator for Collector {
    type Item = Step;
    fn next(&mut self) -> Option<Step> {
        let mut s = Step::default();
        self.next_into(&mut s).then_some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(robot: RobotKind, env: EnvKind, seed: u64) -> CollectConfig {
        CollectConfig {
            robot,
            env,
            steps: 400,
            seed,
            policy: Policy::Correlated,
            worlds: 1,
            exact_odometry: false,
        }
    }

    #[test]
    fn a_fan_drives_short_paths_from_one_pose() {
        let steps: Vec<Step> = Collector::new(CollectConfig {
            steps: 600,
            policy: Policy::Fan,
            ..config(RobotKind::Car, EnvKind::Room, 3)
        })
        .collect();
        let firsts: Vec<&Step> = steps.iter().filter(|s| s.step == 0).collect();
        assert!(firsts.len() > FAN_PATHS as usize * 2);
        assert!(steps.iter().all(|s| s.step <= FAN_STEPS));
        // The paths of a fan start from the same pose and image, and go different ways.
        for fan in firsts.chunks_exact(FAN_PATHS as usize).take(2) {
            assert!(fan.iter().all(|s| s.pose == fan[0].pose && s.image == fan[0].image));
            assert!(fan.iter().any(|s| s.action != fan[0].action));
        }
        assert_ne!(firsts[0].pose, firsts[FAN_PATHS as usize].pose, "then a new pose");
    }

    #[test]
    fn same_seed_same_data() {
        let a: Vec<Step> = Collector::new(config(RobotKind::Jackal, EnvKind::Urban, 4)).collect();
        let b: Vec<Step> = Collector::new(config(RobotKind::Jackal, EnvKind::Urban, 4)).collect();
        let c: Vec<Step> = Collector::new(config(RobotKind::Jackal, EnvKind::Urban, 5)).collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.len(), 400);
    }

    #[test]
    fn exact_odometry_changes_the_persons_poses_only() {
        let person = config(RobotKind::Person, EnvKind::Industrial, 40_011);
        let noisy: Vec<Step> = Collector::new(person.clone()).collect();
        let mut exact = Collector::new(CollectConfig { exact_odometry: true, ..person });
        let mut steps = Vec::new();
        let mut step = Step::default();
        while exact.next_into(&mut step) {
            // The recorded pose is the truth, all along (resets included).
            let (m, t) = (exact.robot.measured, exact.robot.pose);
            assert!((m.x - t.x).abs() < 1e-3 && (m.y - t.y).abs() < 1e-3, "{m:?} vs {t:?}");
            steps.push(step.clone());
        }
        assert_eq!(steps.len(), noisy.len());
        for (a, b) in steps.iter().zip(&noisy) {
            assert!(a.image == b.image && a.action == b.action, "the same images and actions");
            assert_eq!((a.collision, a.episode, a.step), (b.collision, b.episode, b.step));
        }
        assert!(steps.iter().zip(&noisy).any(|(a, b)| a.pose_change != b.pose_change));
        assert!(noisy.iter().any(|s| s.collision), "the walk collides somewhere");
        // Other robots record the truth anyway: the flag changes nothing for them.
        let jackal = config(RobotKind::Jackal, EnvKind::Urban, 4);
        let a: Vec<Step> = Collector::new(jackal.clone()).collect();
        let b: Vec<Step> =
            Collector::new(CollectConfig { exact_odometry: true, ..jackal }).collect();
        assert_eq!(a, b);
    }

    #[test]
    fn collisions_end_episodes_and_reset() {
        let steps: Vec<Step> = Collector::new(CollectConfig {
            steps: 3000,
            ..config(RobotKind::Car, EnvKind::Room, 1)
        })
        .collect();
        let collisions: Vec<usize> = (0..steps.len()).filter(|&i| steps[i].collision).collect();
        assert!(
            collisions.len() > 5,
            "a random car in a cluttered room collides: {}",
            collisions.len()
        );
        for &i in &collisions {
            assert!(steps[i].done, "collision row {i} ends its episode");
            if i + 1 < steps.len() {
                assert_eq!(steps[i + 1].episode, steps[i].episode + 1);
                assert_eq!(steps[i + 1].step, 0);
                assert!(!steps[i + 1].collision);
            }
        }
        assert!(steps.last().unwrap().done);
    }

    #[test]
    fn many_worlds_share_the_steps_and_end_episodes_at_each_switch() {
        let c =
            CollectConfig { steps: 900, worlds: 3, ..config(RobotKind::Jackal, EnvKind::Urban, 7) };
        let mut collector = Collector::new(c.clone());
        let mut seeds = Vec::new();
        let mut step = Step::default();
        let mut rows = 0;
        while collector.next_into(&mut step) {
            rows += 1;
            if seeds.last() != Some(&collector.world().seed) {
                seeds.push(collector.world().seed);
            }
            if rows == 300 || rows == 600 {
                assert!(step.done, "row {rows} ends the episode of its world");
            }
        }
        assert_eq!(rows, 900);
        assert_eq!(seeds, vec![7, 8, 9]);
        // One world's share is the same data as a one-world collection of that world up to the
        // switch.
        let one: Vec<Step> = Collector::new(config(RobotKind::Jackal, EnvKind::Urban, 7)).collect();
        let many: Vec<Step> = Collector::new(c).take(250).collect();
        assert_eq!(one[..250], many[..]);
    }

    #[test]
    fn actions_within_bounds_for_every_robot() {
        for robot in RobotKind::ALL {
            let spec = robot.spec();
            for policy in [Policy::Correlated, Policy::Uniform] {
                let c = CollectConfig {
                    robot,
                    env: EnvKind::Office,
                    steps: 200,
                    seed: 2,
                    policy,
                    worlds: 1,
                    exact_odometry: false,
                };
                for s in Collector::new(c) {
                    assert_eq!(s.state.len(), spec.state_dim());
                    if s.done {
                        assert!(s.action.iter().all(|&a| a == 0.0), "done rows carry zero actions");
                        continue;
                    }
                    for (i, a) in s.action.iter().enumerate() {
                        assert!(
                            *a >= spec.action_low[i] && *a <= spec.action_high[i],
                            "{robot}: {a}"
                        );
                    }
                }
            }
        }
    }
}
