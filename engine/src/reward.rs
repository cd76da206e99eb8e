//! Task rewards of the paper, computed per sampled sequence from the predicted pose changes, the
//! per-step collision probabilities and the actions. One weighted sum covers all of them, so an
//! evaluator (CPU or GPU) has a single fused reward kernel; the presets set the paper's weights.
//!
//! With `dp_h = (x_h, y_h, yaw_h)` the pose at step `h` relative to now (x left, y forward, yaw
//! positive to the right), `P_h` the collision probability, `g` the goal in the same frame and
//! `bearing(v) = atan2(-v.x, v.y)` (the yaw that faces `v`):
//!
//! ```text
//! R = - collision * sum_h P_h                                  (r̂_h = -P(collision))
//!     - heading   * sum_h |wrap(yaw_h - bearing(g))|           (sim car: goal heading)
//!     - angle     * sum_h |wrap(bearing(g - p_h) - yaw_h)|     (Jackal: angle to the goal)
//!     + progress  * (|g| - |g - p_H|)                          (metres gained towards the goal)
//!     - action    * sum_h |a_h|_1                              (action magnitude)
//!     - pose      * sum_h |dp_h|_1                             (drone, no goal)
//!     - track     * sum_h |dp_h - target_h|^2                  (hierarchy baseline, 2nd stage)
//!     - cost_to_go * L(p_H, g)                                 (turning-aware distance left)
//! ```
//!
//! **Arrival.** With a goal region (`goal_radius > 0`) a sequence whose predicted pose enters
//! the region at step `h*` has arrived: the episode ends there, so what would come after does
//! not count. From `h*` on the heading and angle terms are 0, the collision term counts up to
//! and including `h*` (the probability of having hit something on the way in), and the progress
//! term counts the whole distance `|g|`. Without this the angle to the goal turns to ~180° once a
//! sequence passes through the region, and robots that cannot stop (the drones, the cars)
//! prefer to circle just outside it. Pose, action and track terms are unchanged.
//!
//! The paper's robots drive at a set speed, so its rewards need no progress term; ours choose
//! their speed (Jackal, Kobuki), and a reward that only penalises speed and angle would be best
//! served by standing still. `progress` is our addition for that, off in the car preset.
//!
//! **Cost-to-go.** The other terms judge a sequence by its own H steps, so for a car that can
//! only turn right a goal on its left looks no further away after a right turn than after
//! driving on, though the one leads into the 270-degree loop it needs and the other past the
//! goal towards a wall. `L(p_H, g)` ([`cost_to_go`]) is the length of the shortest forward path,
//! ignoring obstacles, from the last predicted pose to the goal region for a car that turns no
//! tighter than the robot does and only the ways it does (the dynamics model's
//! [`crate::eval::PackedDynamics::turning`], measured when the models are loaded, [`turning_of`]):
//! a turn at the tightest radius until the
//! goal is dead ahead, then straight. A sequence that arrives within the horizon has `L = 0`.
//! Also our addition; only the right-only car's serving profile weights it
//! ([`crate::models::RobotModel::default_reward`]).

use serde::{Deserialize, Serialize};

/// Largest weight a reward term may have: far above any tuned one (the served weights are 8
/// at most), far below where a sum of penalties overflows `f32`.
pub const MAX_WEIGHT: f32 = 1000.0;

/// Reward weights (see the module docs for the formula). Angles in radians, distances in metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reward {
    /// Weight of the summed collision probabilities.
    pub collision: f32,
    /// Goal position in the robot's frame now, `[x (left), y (forward)]` metres.
    pub goal: [f32; 2],
    /// Radius of the goal region around `goal`, metres; 0 for a point goal (no arrival).
    pub goal_radius: f32,
    /// Weight of the heading error to the goal's bearing.
    pub heading: f32,
    /// Weight of the angle between the predicted heading and the direction to the goal.
    pub angle: f32,
    /// Weight of the distance gained towards the goal by the end of the horizon.
    pub progress: f32,
    /// Weight of the summed absolute actions.
    pub action: f32,
    /// Weight of the summed absolute pose changes.
    pub pose: f32,
    /// Weight of the squared distance to `target`.
    pub track: f32,
    /// Pose changes to track, `[H][3]` (empty unless `track > 0`).
    pub target: Vec<f32>,
    /// Weight of the cost-to-go from the last predicted pose to the goal region, metres
    /// ([`cost_to_go`], with the turning of the request's dynamics model).
    pub cost_to_go: f32,
}

impl Default for Reward {
    fn default() -> Self {
        Self {
            collision: 1.0,
            goal: [0.0, 0.0],
            goal_radius: 0.0,
            heading: 0.0,
            angle: 0.0,
            progress: 0.0,
            action: 0.0,
            pose: 0.0,
            track: 0.0,
            target: Vec::new(),
            cost_to_go: 0.0,
        }
    }
}

/// The reward presets of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// Sim car: collisions and heading error to the goal.
    GoalHeading,
    /// Jackal: collisions, angle to the goal, action magnitude (+ progress, see module docs).
    GoalAngle,
    /// Drone without a goal: collisions and pose-change magnitude.
    NoGoal,
}

impl std::str::FromStr for RewardKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "goal-heading" => Ok(Self::GoalHeading),
            "goal-angle" => Ok(Self::GoalAngle),
            "no-goal" => Ok(Self::NoGoal),
            _ => Err(format!("unknown reward '{s}'; valid: goal-heading, goal-angle, no-goal")),
        }
    }
}

impl Reward {
    /// The preset `kind` with the paper's weights, towards `goal` (robot frame).
    pub fn preset(kind: RewardKind, goal: [f32; 2]) -> Self {
        match kind {
            RewardKind::GoalHeading => Self { goal, heading: 0.1, ..Self::default() },
            RewardKind::GoalAngle => {
                Self { goal, angle: 0.3, action: 0.05, progress: 1.0, ..Self::default() }
            }
            RewardKind::NoGoal => Self { pose: 1.0, ..Self::default() },
        }
    }

    /// Sets the weight called `name` (`collision`, `heading`, `angle`, `progress`, `action`,
    /// `pose`, `cost_to_go`), as `RewardWeights` on the wire and `--weight` on the command line
    /// do.
    ///
    /// # Errors
    /// An unknown name, or a value that is not finite or lies outside `[0, MAX_WEIGHT]`.
    pub fn set_weight(&mut self, name: &str, value: f32) -> Result<(), String> {
        let slot = match name {
            "collision" => &mut self.collision,
            "heading" => &mut self.heading,
            "angle" => &mut self.angle,
            "progress" => &mut self.progress,
            "action" => &mut self.action,
            "pose" => &mut self.pose,
            "cost_to_go" => &mut self.cost_to_go,
            _ => {
                return Err(format!(
                    "unknown reward weight '{name}'; valid: collision, heading, angle, progress, \
                     action, pose, cost_to_go"
                ));
            }
        };
        if !value.is_finite() {
            return Err(format!("weights.{name} is not finite"));
        }
        if !(0.0..=MAX_WEIGHT).contains(&value) {
            return Err(format!(
                "weights.{name} is {value:e}, outside [0, {MAX_WEIGHT}] (a weight scales a \
                 penalty; -3.4e38 once planned with score = -inf)"
            ));
        }
        *slot = value;
        Ok(())
    }

    /// The same reward with a goal region of `radius` metres around the goal.
    pub fn with_goal_radius(mut self, radius: f32) -> Self {
        self.goal_radius = radius;
        self
    }

    /// A tracking objective: only the squared distance to `target` (`[H][3]`).
    pub fn track(target: Vec<f32>) -> Self {
        Self { collision: 0.0, track: 1.0, target, ..Self::default() }
    }

    /// Whether the perception head must run (it does unless collisions are weighted 0).
    pub fn needs_perception(&self) -> bool {
        self.collision != 0.0
    }

    /// Checks the weights and the target.
    ///
    /// # Errors
    /// A message naming the field.
    pub fn check(&self, horizon: usize) -> Result<(), String> {
        let fields = [
            ("collision", self.collision),
            ("heading", self.heading),
            ("angle", self.angle),
            ("progress", self.progress),
            ("action", self.action),
            ("pose", self.pose),
            ("track", self.track),
            ("goal.x", self.goal[0]),
            ("goal.y", self.goal[1]),
            ("goal.radius", self.goal_radius),
            ("cost_to_go", self.cost_to_go),
        ];
        for (name, v) in fields {
            if !v.is_finite() {
                return Err(format!("reward.{name} is not finite"));
            }
        }
        if self.goal_radius < 0.0 {
            return Err(format!("reward.goal.radius is {}, must be at least 0", self.goal_radius));
        }
        if self.track != 0.0 && self.target.len() != horizon * 3 {
            return Err(format!(
                "reward.target has {} values, expected horizon * 3 = {}",
                self.target.len(),
                horizon * 3
            ));
        }
        if self.target.iter().any(|v| !v.is_finite()) {
            return Err("reward.target has a non-finite value".into());
        }
        Ok(())
    }
}

/// Curvatures below this (1/m, a 20 m radius) are no turn.
pub const STRAIGHT: f32 = 0.05;

/// A turning direction is usable when its tightest curvature is at least this share of the
/// other direction's (the right-only car's learned dynamics drifts a little left).
pub const USABLE: f32 = 0.25;

/// The robot's tightest curvatures `[right, left]` (1/m) over the predicted paths `dp`
/// (`[K][H][3]`, x left, y forward, yaw right): the 98th percentile of each direction's
/// per-step curvature over the steps that move at least 1 cm, 0 where it never turns that way.
pub fn turning_of(dp: &[f32], h: usize) -> [f32; 2] {
    if h == 0 {
        return [0.0, 0.0];
    }
    let (mut right, mut left) = (Vec::new(), Vec::new());
    for path in dp.chunks_exact(h * 3) {
        let mut prev = [0.0f32; 3];
        for step in path.chunks_exact(3) {
            let ds = ((step[0] - prev[0]).powi(2) + (step[1] - prev[1]).powi(2)).sqrt();
            if ds > 0.01 {
                let k = (step[2] - prev[2]) / ds;
                if k > 0.0 { right.push(k) } else { left.push(-k) }
            }
            prev = [step[0], step[1], step[2]];
        }
    }
    let p98 = |mut v: Vec<f32>| {
        v.retain(|k| k.is_finite());
        if v.is_empty() {
            return 0.0;
        }
        let i = ((v.len() - 1) as f32 * 0.98) as usize;
        *v.select_nth_unstable_by(i, f32::total_cmp).1
    };
    [p98(right), p98(left)]
}

/// The length of the shortest forward path to within `radius` of a goal `forward`, `left`
/// metres away (in the frame of the pose it starts from) for a car turning right at curvature
/// `kappa` at most: a right turn until the goal is dead ahead, then straight. A goal inside the
/// turning circle costs a full circle more (the car must first get away from it); with `kappa`
/// below [`STRAIGHT`] the car goes straight only, and a goal off its line costs a detour of a
/// full circle at that curvature. Twin of `turn_then_straight` in `shaders/rollout.wgsl`.
pub fn turn_then_straight(forward: f32, left: f32, kappa: f32, radius: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let direct = (forward * forward + left * left).sqrt();
    if kappa < STRAIGHT {
        return if forward > 0.0 && left.abs() <= radius {
            (forward - radius).max(0.0)
        } else {
            direct + TAU / STRAIGHT
        };
    }
    let r = 1.0 / kappa;
    // The centre of the right turn is r to the right: (forward 0, left -r).
    let (vx, vy) = (forward, left + r);
    let d = (vx * vx + vy * vy).sqrt();
    if d < r {
        return TAU * r + direct;
    }
    // Clockwise along the circle from the start point (angle pi/2 about the centre) to the
    // tangent point whose heading points at the goal.
    let alpha = vy.atan2(vx) + (r / d).acos();
    let swept = (PI / 2.0 - alpha).rem_euclid(TAU);
    (r * swept + (d * d - r * r).max(0.0).sqrt() - radius).max(0.0)
}

/// `L`, the cost-to-go of a path's last pose `end = (x, y, yaw)` to a goal region of `radius`
/// around `goal` (both in the frame of now), for a robot of curvatures `turning` (`[right,
/// left]`): the shorter of turning right then straight and, where the robot turns left too
/// ([`USABLE`]), turning left then straight ([`turn_then_straight`]). Twin of `cost_to_go` in
/// `shaders/rollout.wgsl`.
pub fn cost_to_go(end: [f32; 3], goal: [f32; 2], radius: f32, turning: [f32; 2]) -> f32 {
    let (dx, dy) = (goal[0] - end[0], goal[1] - end[1]);
    let (s, c) = end[2].sin_cos();
    // The end pose's forward is (-sin yaw, cos yaw) and its left (cos yaw, sin yaw).
    let forward = -dx * s + dy * c;
    let left = dx * c + dy * s;
    let [kr, kl] = turning;
    let right_ok = kr >= STRAIGHT && kr >= USABLE * kl;
    let left_ok = kl >= STRAIGHT && kl >= USABLE * kr;
    let mut best = turn_then_straight(forward, left, if right_ok { kr } else { 0.0 }, radius);
    if left_ok {
        best = best.min(turn_then_straight(forward, -left, kl, radius));
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::cpu::rollout::task_reward;
    use std::f32::consts::PI;

    /// Straight ahead at 1 m a step for `h` steps.
    fn straight(h: usize) -> Vec<f32> {
        (0..h).flat_map(|t| [0.0, (t + 1) as f32, 0.0]).collect()
    }

    #[test]
    fn arrival_ends_the_angle_collision_and_progress_accounting() {
        let h = 6;
        let dp = straight(h);
        // The goal 3 m ahead: the sequence drives through it, then away from it.
        let point = Reward::preset(RewardKind::GoalAngle, [0.0, 3.0]);
        let region = point.clone().with_goal_radius(0.5);
        let collision = [0.0, 0.0, 0.1, 0.2, 0.9, 0.9];
        let actions = [0.0; 12];
        let r_point = task_reward(&point, [0.0; 2], &dp, &collision, &actions);
        let r_region = task_reward(&region, [0.0; 2], &dp, &collision, &actions);
        // Point goal: after passing it the angle to it is ~180 degrees for three steps, the
        // progress is 3 - 3 = 0, and every collision probability counts.
        let angle_after = 3.0 * PI;
        let expected_point = -(0.1 + 0.2 + 0.9 + 0.9) - 0.3 * angle_after + 1.0 * (3.0 - 3.0);
        assert!((r_point - expected_point).abs() < 1e-3, "{r_point} vs {expected_point}");
        // Region: arrived at step 3 (index 2): collisions up to it, no angle after it, full
        // progress.
        let expected_region = -(0.1) + 1.0 * 3.0;
        assert!((r_region - expected_region).abs() < 1e-4, "{r_region} vs {expected_region}");
        // A sequence that stops short of the region is scored as before.
        let short: Vec<f32> = straight(h).iter().map(|v| v * 0.3).collect();
        assert_eq!(
            task_reward(&point, [0.0; 2], &short, &collision, &actions),
            task_reward(&region, [0.0; 2], &short, &collision, &actions)
        );
    }

    #[test]
    fn a_goal_ahead_costs_its_distance_and_one_behind_a_turn() {
        let k = [0.5, 0.5]; // a 2 m radius either way
        assert!((cost_to_go([0.0; 3], [0.0, 10.0], 1.0, k) - 9.0).abs() < 1e-3);
        // Straight behind: half a turn (2 pi) and then about the distance back.
        let behind = cost_to_go([0.0; 3], [0.0, -10.0], 1.0, k);
        assert!(behind > 2.0 * PI + 8.0 && behind < 2.0 * PI + 11.0, "{behind}");
        // Inside the turning circle: a full circle more than the straight line.
        let inside = cost_to_go([0.0; 3], [-2.0, 0.5], 0.1, k);
        assert!(inside > 4.0 * PI, "{inside}");
    }

    #[test]
    fn a_right_only_car_pays_the_loop_for_a_goal_on_its_left() {
        let both = [0.5, 0.5];
        let right_only = [0.5, 0.01];
        let goal_left = [6.0, 0.0]; // x is left
        let goal_right = [-6.0, 0.0];
        let l_both = cost_to_go([0.0; 3], goal_left, 1.0, both);
        let l_right = cost_to_go([0.0; 3], goal_left, 1.0, right_only);
        let r_right = cost_to_go([0.0; 3], goal_right, 1.0, right_only);
        assert!((l_both - r_right).abs() < 1e-3, "mirror images: {l_both} {r_right}");
        // The loop is three quarters of a circle of radius 2 instead of one quarter.
        assert!(l_right > l_both + 2.0 * PI, "{l_right} vs {l_both}");
        // A car that does not turn at all reaches only what lies on its line.
        assert!((cost_to_go([0.0; 3], [0.5, 8.0], 1.0, [0.0, 0.0]) - 7.0).abs() < 1e-3);
        assert!(cost_to_go([0.0; 3], goal_left, 1.0, [0.0, 0.0]) > 100.0);
    }

    #[test]
    fn the_end_pose_frame_is_the_rotated_one() {
        // Facing right (yaw +90 degrees, right positive), a goal to the right of now is ahead.
        let k = [0.5, 0.5];
        let ahead = cost_to_go([0.0, 0.0, PI / 2.0], [-10.0, 0.0], 1.0, k);
        assert!((ahead - 9.0).abs() < 1e-3, "{ahead}");
    }

    #[test]
    fn turning_comes_from_the_paths() {
        // Two 3-step paths: one straight, one turning right 0.5 rad per 1 m step.
        let h = 3;
        let mut dp = vec![0.0f32; 2 * h * 3];
        let (mut x, mut y, mut yaw) = (0.0f32, 0.0f32, 0.0f32);
        for t in 0..h {
            dp[t * 3 + 1] = (t + 1) as f32;
            yaw += 0.5;
            x -= yaw.sin();
            y += yaw.cos();
            dp[(h + t) * 3..(h + t) * 3 + 3].copy_from_slice(&[x, y, yaw]);
        }
        let [kr, kl] = turning_of(&dp, h);
        assert!((kr - 0.5).abs() < 0.01, "{kr}");
        assert_eq!(kl, 0.0);
        assert_eq!(turning_of(&[], 0), [0.0, 0.0]);
    }

    #[test]
    fn the_cost_to_go_term_counts_until_arrival_only() {
        let h = 4;
        let dp = straight(h); // ends 4 m ahead
        let collision = [0.0; 4];
        let base = Reward { collision: 0.0, goal: [0.0, 9.0], ..Reward::default() };
        let ctg = Reward { cost_to_go: 0.5, ..base.clone() };
        let k = [0.5, 0.5];
        let (r0, r1) = (
            task_reward(&base, k, &dp, &collision, &[]),
            task_reward(&ctg, k, &dp, &collision, &[]),
        );
        assert!((r0 - r1 - 0.5 * 5.0).abs() < 1e-4, "{r0} {r1}");
        // Arrived within the horizon: no cost-to-go.
        let near = Reward { goal: [0.0, 3.0], goal_radius: 0.5, ..ctg.clone() };
        let far = Reward { cost_to_go: 0.0, ..near.clone() };
        assert_eq!(
            task_reward(&near, k, &dp, &collision, &[]),
            task_reward(&far, k, &dp, &collision, &[])
        );
        let mut bad = ctg;
        assert!(bad.set_weight("cost_to_go", f32::NAN).unwrap_err().contains("cost_to_go"));
    }

    #[test]
    fn a_negative_or_infinite_radius_is_refused() {
        let r = Reward::preset(RewardKind::GoalAngle, [0.0, 3.0]);
        assert!(r.clone().with_goal_radius(-1.0).check(4).unwrap_err().contains("goal.radius"));
        assert!(r.with_goal_radius(f32::NAN).check(4).unwrap_err().contains("goal.radius"));
    }
}
