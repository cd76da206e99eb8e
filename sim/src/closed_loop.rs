//! Closed-loop episodes: a simulated robot is driven step by step (render, plan, act) from a start
//! pose towards a goal region, and the episode reports success (goal region reached without
//! collision within the step limit), collision and time. The planner is behind [`PlanSource`], so
//! the same loop runs in-process (`hint_bench::local::LocalPlanner`) or through the server
//! (`hint-robot`, over gRPC). It lives in the simulator so that the robot client needs no model
//! code.

use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::Serialize;

use crate::dataset::Step;
use crate::nav::DistanceField;
use crate::{Camera, EnvKind, Pose, RobotKind, RobotSim, Vec2, World};

/// Radius of the goal region of [`Scenario::fixed`], metres.
pub const GOAL_RADIUS: f32 = 1.0;

/// Free straight run ahead of every start pose of [`Scenario::fixed`], metres.
pub const START_CLEAR_AHEAD: f32 = 2.0;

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
    /// Length of the shortest collision-free path from the start to the goal region, metres
    /// ([`crate::nav::DistanceField`]; the "shortest path" of SPL).
    pub shortest: f32,
}

impl Scenario {
    /// `count` fixed scenarios in world `(env, world_seed)`: start poses with clearance and
    /// [`START_CLEAR_AHEAD`] metres free straight ahead, each with a free goal 6-10 m away that a
    /// collision-free path reaches; the same arguments always give the same scenarios.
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
            // Room to react: constant-speed robots (the cars, the drones) cannot stop, and the
            // lagged car drives its first 1.1 m on the zero actions in its buffer, so a start
            // facing an obstacle closer than that is lost whatever the planner does.
            let ahead = Vec2::heading(start.yaw);
            let blocked = (1..=(START_CLEAR_AHEAD / 0.1) as usize).any(|i| {
                let p = start.position() + ahead * (i as f32 * 0.1);
                world.collides(p, spec.footprint_radius, spec.collides_above)
            });
            if blocked {
                continue;
            }
            let field = DistanceField::to_goal(
                &world,
                goal,
                GOAL_RADIUS,
                spec.footprint_radius,
                spec.collides_above,
                0.1,
            );
            let shortest = field.at(start.position());
            if !shortest.is_finite() {
                continue;
            }
            // Time to cover the distance at 0.5 m/s on average: the slowest robot (kobuki) tops at 0.5.
            let max_steps = (d / (0.5 * spec.dt)).ceil() as usize;
            out.push(Scenario {
                world: world.clone(),
                robot,
                start,
                goal,
                goal_radius: GOAL_RADIUS,
                max_steps,
                shortest,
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
    /// Radius of the goal region, metres.
    pub goal_radius: f32,
    /// The previous plan, if any.
    pub warm_start: Option<&'a [f32]>,
    /// Seed for this step's plan.
    pub seed: u64,
    /// Ground-truth pose in the world: privileged, for diagnosis only (the oracle evaluators of
    /// `hint-bench navigate`); a planner of a real robot never has it.
    pub pose: Pose,
    /// The robot's own dead-reckoned pose (odometry, with its noise and drift): what a real
    /// robot knows of where it has been.
    pub odometry: Pose,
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
    /// Length of the path driven, metres.
    pub path_length: f32,
    /// Poses after each step (start included).
    pub path: Vec<Pose>,
}

/// The median episode of a cell: ranked by final distance to the goal, then by steps.
pub fn median_episode<'a>(episodes: impl IntoIterator<Item = &'a Episode>) -> usize {
    let mut order: Vec<(f32, usize, usize)> =
        episodes.into_iter().enumerate().map(|(i, e)| (e.final_distance, e.steps, i)).collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    order.get(order.len() / 2).map_or(0, |o| o.2)
}

/// A top-down picture of an episode: the world, the goal region (green), the path (blue on
/// success, red on failure) and the robot at its start with its field of view.
pub fn draw_episode(s: &Scenario, e: &Episode) -> crate::viz::Canvas {
    use crate::viz::{draw_path, draw_robot, draw_world};
    let (mut canvas, proj) = draw_world(&s.world, 600);
    let goal = proj.to_px(s.goal);
    let r = s.goal_radius * proj.scale;
    for k in 0..64 {
        let (a0, a1) = (
            k as f32 / 64.0 * std::f32::consts::TAU,
            (k + 1) as f32 / 64.0 * std::f32::consts::TAU,
        );
        canvas.line(
            (goal.0 + r * a0.cos(), goal.1 + r * a0.sin()),
            (goal.0 + r * a1.cos(), goal.1 + r * a1.sin()),
            [40, 200, 60],
            2,
        );
    }
    let colour = if e.success { [30, 120, 255] } else { [230, 40, 40] };
    draw_path(&mut canvas, &proj, &e.path, colour);
    draw_robot(&mut canvas, &proj, &s.robot.spec(), s.start, [255, 200, 0]);
    canvas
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
    run_episode_recorded(s, source, seed, 0.0, None)
}

/// How an on-policy episode is logged: like a robot's own log, one dataset row per control
/// step (see [`crate::dataset::Step`]), the executed action and its pose change, the collision
/// the robot experienced, and a last row (`done`, zero action) when the episode ends.
pub type Recorder<'a> = dyn FnMut(Step) -> Result<(), String> + 'a;

/// [`run_episode`] with exploration and logging, for on-policy data: each executed action is
/// the plan's first action plus Gaussian noise of `explore` x half the action range (clipped to
/// the bounds), and every step is handed to `record`, if any, as a dataset row (episode index 0;
/// the caller renumbers). The labels are what the robot experienced: nothing privileged.
///
/// # Errors
/// The planner's or the recorder's message.
pub fn run_episode_recorded(
    s: &Scenario,
    source: &mut dyn PlanSource,
    seed: u64,
    explore: f32,
    mut record: Option<&mut Recorder<'_>>,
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
        path_length: 0.0,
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
            goal_radius: s.goal_radius,
            warm_start: warm.as_deref(),
            seed: seed.wrapping_add(ep.steps as u64 * 0x9e37),
            pose: sim.pose,
            odometry: sim.measured,
        };
        let t0 = Instant::now();
        let reply = source.plan(&obs)?;
        ep.plan_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let mut action = spec.clip_action(&reply.first_action);
        if explore > 0.0 {
            for (i, a) in action.iter_mut().enumerate() {
                let half = 0.5 * (spec.action_high[i] - spec.action_low[i]);
                *a += explore * half * crate::robot::gauss(&mut rng);
            }
            action = spec.clip_action(&action);
        }
        let before = sim.measured;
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
        if let Some(record) = record.as_mut() {
            // `image` is still the frame the plan saw.
            record(Step {
                episode: 0,
                step: ep.steps as u32 - 1,
                image: image.clone(),
                state,
                action,
                pose: before,
                pose_change: before.relative(sim.measured),
                collision: false,
                done: false,
            })?;
        }
        std::mem::swap(&mut image, &mut previous);
        camera.render(&s.world, sim.pose, sim.camera_height(), &mut image);
        if ep.collided {
            break;
        }
        warm = Some(reply.plan);
    }
    // The last row: where the episode ended (in collision, at the goal, or out of time).
    if let Some(record) = record {
        record(Step {
            episode: 0,
            step: ep.steps as u32,
            image,
            state: sim.state(),
            action: vec![0.0; spec.action_dim()],
            pose: sim.measured,
            pose_change: Pose::default(),
            collision: ep.collided,
            done: true,
        })?;
    }
    ep.success = !ep.collided && reached(sim.pose);
    ep.final_distance = (sim.pose.position() - s.goal).norm();
    ep.path_length = ep.path.windows(2).map(|w| (w[1].position() - w[0].position()).norm()).sum();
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
            shortest: 0.0,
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
        assert!((ep.path_length - 3.75).abs() < 1e-3, "{}", ep.path_length);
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
    fn a_recorded_episode_is_a_valid_log_of_what_happened() {
        let s = scenario(World::empty(EnvKind::Room, 3.0), Vec2::new(0.0, 10.0), 40);
        let mut rows = Vec::new();
        let mut rec = |r: Step| {
            rows.push(r);
            Ok(())
        };
        let ep =
            run_episode_recorded(&s, &mut Constant(vec![0.0]), 1, 0.3, Some(&mut rec)).unwrap();
        assert!(ep.collided);
        assert_eq!(rows.len(), ep.steps + 1);
        let last = rows.last().unwrap();
        assert!(last.done && last.collision && last.action == vec![0.0]);
        assert!(rows[..ep.steps].iter().all(|r| !r.done && !r.collision));
        // Exploration noise moved the executed actions off the plan's 0.
        assert!(rows[..ep.steps].iter().any(|r| r.action[0] != 0.0));
        // Pose changes chain the recorded poses.
        for w in rows.windows(2) {
            let next = w[0].pose.compose(w[0].pose_change);
            assert!((next.position() - w[1].pose.position()).norm() < 1e-4);
        }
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
            // The geodesic is at least the straight line to the region's edge.
            assert!(
                x.shortest >= d - x.goal_radius - 0.2 && x.shortest.is_finite(),
                "{} {d}",
                x.shortest
            );
        }
    }
}
