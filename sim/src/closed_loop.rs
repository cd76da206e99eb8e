//! Closed-loop episodes: a simulated robot is driven step by step (render, plan, act) from a start
//! pose towards a goal region, and the episode reports success (goal region reached without
//! collision within the step limit), collision and time. The planner is behind [`PlanSource`], so
//! the same loop runs in-process (`hint_server::closed_loop::LocalPlanner`) or through the server
//! (`hint-robot`, over gRPC). It lives in the simulator so that the robot client needs no model
//! code.

use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::Serialize;

use crate::{Camera, EnvKind, Pose, RobotKind, RobotSim, Vec2, World};

/// One episode's setting.
#[derive(Clone, Debug)]
pub struct Scenario {
    /// The world.
    pub world: Arc<World>,
    /// The robot.
    pub robot: RobotKind,
    /// Where it starts.
    pub start: Pose,
    /// Centre of the goal region (world frame).
    pub goal: Vec2,
    /// Radius of the goal region, metres.
    pub goal_radius: f32,
    /// Control steps before the episode counts as failed.
    pub max_steps: usize,
}

impl Scenario {
    /// `count` fixed scenarios in world `(env, world_seed)`: start poses with clearance, each with
    /// a free goal 6-10 m away; the same arguments always give the same scenarios.
    pub fn fixed(env: EnvKind, world_seed: u64, robot: RobotKind, count: usize) -> Vec<Scenario> {
        let world = Arc::new(World::generate(env, world_seed));
        let spec = robot.spec();
        let mut rng = Pcg64::seed_from_u64(world_seed.wrapping_mul(31).wrapping_add(7));
        let mut out = Vec::with_capacity(count);
        while out.len() < count {
            let start =
                world.random_free_pose(spec.footprint_radius, spec.collides_above, &mut rng);
            let goal = world
                .random_free_pose(spec.footprint_radius, spec.collides_above, &mut rng)
                .position();
            let d = (goal - start.position()).norm();
            if !(6.0..=10.0).contains(&d) {
                continue;
            }
            // Time to cover the distance at 0.5 m/s on average: the slowest robot (kobuki) tops at 0.5.
            let max_steps = (d / (0.5 * spec.dt)).ceil() as usize;
            out.push(Scenario {
                world: world.clone(),
                robot,
                start,
                goal,
                goal_radius: 1.0,
                max_steps,
            });
        }
        out
    }
}

/// What a planner sees at one control step.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// Camera image now, `[54][96][3]`.
    pub image: &'a [u8],
    /// Camera image one step ago (equal to `image` at the first step).
    pub previous: &'a [u8],
    /// Robot state.
    pub state: &'a [f32],
    /// Goal centre in the robot's frame (x left, y forward), metres.
    pub goal: [f32; 2],
    /// The previous plan, if any.
    pub warm_start: Option<&'a [f32]>,
    /// Seed for this step's plan.
    pub seed: u64,
}

/// A planner's answer.
#[derive(Clone, Debug)]
pub struct PlanReply {
    /// Action to execute.
    pub first_action: Vec<f32>,
    /// Whole plan (next warm start).
    pub plan: Vec<f32>,
}

/// Anything that plans for one robot: in-process, or a client of the server.
pub trait PlanSource {
    /// Plans one step.
    ///
    /// # Errors
    /// A message; the episode stops with it.
    fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String>;
}

/// How an episode went.
#[derive(Clone, Debug, Serialize)]
pub struct Episode {
    /// Reached the goal region without collision within the step limit.
    pub success: bool,
    /// Hit something.
    pub collided: bool,
    /// Control steps taken.
    pub steps: usize,
    /// Simulated time, seconds.
    pub sim_time_s: f32,
    /// Wall-clock time of each plan, milliseconds.
    pub plan_ms: Vec<f64>,
    /// Distance to the goal centre at the end, metres.
    pub final_distance: f32,
    /// Poses after each step (start included).
    pub path: Vec<Pose>,
}

/// Runs one episode; `seed` seeds the plans.
///
/// # Errors
/// The planner's message if a plan fails.
pub fn run_episode(
    s: &Scenario,
    source: &mut dyn PlanSource,
    seed: u64,
) -> Result<Episode, String> {
    let spec = s.robot.spec();
    let camera = Camera::new(spec.camera);
    let mut sim = RobotSim::new(s.robot, s.start);
    let mut rng = Pcg64::seed_from_u64(seed ^ 0xa5a5);
    let mut image = vec![0u8; crate::IMAGE_BYTES];
    let mut previous = vec![0u8; crate::IMAGE_BYTES];
    camera.render(&s.world, sim.pose, sim.camera_height(), &mut image);
    previous.copy_from_slice(&image);
    let mut warm: Option<Vec<f32>> = None;
    let mut ep = Episode {
        success: false,
        collided: false,
        steps: 0,
        sim_time_s: 0.0,
        plan_ms: Vec::new(),
        final_distance: 0.0,
        path: vec![sim.pose],
    };
    let reached = |p: Pose| (p.position() - s.goal).norm() <= s.goal_radius;
    while ep.steps < s.max_steps && !reached(sim.pose) {
        let rel = sim.pose.relative(Pose::new(s.goal.x, s.goal.y, 0.0));
        let state = sim.state();
        let obs = Observation {
            image: &image,
            previous: &previous,
            state: &state,
            goal: [rel.x, rel.y],
            warm_start: warm.as_deref(),
            seed: seed.wrapping_add(ep.steps as u64 * 0x9e37),
        };
        let t0 = Instant::now();
        let reply = source.plan(&obs)?;
        ep.plan_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let action = spec.clip_action(&reply.first_action);
        let path = sim.step(&action, &mut rng);
        ep.steps += 1;
        ep.sim_time_s += spec.dt;
        let mut last_free = ep.path.last().copied().unwrap_or(s.start);
        for p in path {
            if s.world.collides(p.position(), spec.footprint_radius, spec.collides_above) {
                sim.stop_at(last_free);
                ep.collided = true;
                break;
            }
            last_free = p;
            if reached(p) {
                break;
            }
        }
        ep.path.push(sim.pose);
        if ep.collided {
            break;
        }
        std::mem::swap(&mut image, &mut previous);
        camera.render(&s.world, sim.pose, sim.camera_height(), &mut image);
        warm = Some(reply.plan);
    }
    ep.success = !ep.collided && reached(sim.pose);
    ep.final_distance = (sim.pose.position() - s.goal).norm();
    Ok(ep)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Always sends the same action.
    struct Constant(Vec<f32>);

    impl PlanSource for Constant {
        fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String> {
            assert_eq!(obs.image.len(), crate::IMAGE_BYTES);
            Ok(PlanReply { first_action: self.0.clone(), plan: self.0.clone() })
        }
    }

    fn scenario(world: World, goal: Vec2, max_steps: usize) -> Scenario {
        Scenario {
            world: Arc::new(world),
            robot: RobotKind::Car,
            start: Pose::new(0.0, 0.0, 0.0),
            goal,
            goal_radius: 0.5,
            max_steps,
        }
    }

    #[test]
    fn straight_to_a_goal_ahead_succeeds() {
        let s = scenario(World::empty(EnvKind::Room, 8.0), Vec2::new(0.0, 4.0), 40);
        let ep = run_episode(&s, &mut Constant(vec![0.0]), 1).unwrap();
        assert!(ep.success && !ep.collided, "{ep:?}");
        // 3.5 m at 0.375 m per step: the goal region is entered during step 10.
        assert_eq!(ep.steps, 10);
        assert_eq!(ep.plan_ms.len(), 10);
        assert!((ep.sim_time_s - 2.5).abs() < 1e-4);
    }

    #[test]
    fn a_wall_ends_the_episode_with_a_collision() {
        let s = scenario(World::empty(EnvKind::Room, 3.0), Vec2::new(0.0, 10.0), 40);
        let ep = run_episode(&s, &mut Constant(vec![0.0]), 1).unwrap();
        assert!(ep.collided && !ep.success, "{ep:?}");
        let last = *ep.path.last().unwrap();
        assert!(last.y < 3.0 - 0.25 + 1e-3 && last.y > 2.4, "stopped where it touched: {last:?}");
    }

    #[test]
    fn the_step_limit_ends_the_episode() {
        let s = scenario(World::empty(EnvKind::Room, 8.0), Vec2::new(0.0, 7.0), 5);
        let ep = run_episode(&s, &mut Constant(vec![2.0]), 1).unwrap();
        assert!(!ep.success && !ep.collided && ep.steps == 5, "{ep:?}");
    }

    #[test]
    fn fixed_scenarios_are_fixed() {
        let a = Scenario::fixed(EnvKind::Urban, 3, RobotKind::Jackal, 4);
        let b = Scenario::fixed(EnvKind::Urban, 3, RobotKind::Jackal, 4);
        assert_eq!(a.len(), 4);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!((x.start, x.goal), (y.start, y.goal));
            let d = (x.goal - x.start.position()).norm();
            assert!((6.0..=10.0).contains(&d));
        }
    }
}
