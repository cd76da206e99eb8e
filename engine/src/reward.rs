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

use serde::{Deserialize, Serialize};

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
    /// `pose`), as `RewardWeights` on the wire and `--weight` on the command line do.
    ///
    /// # Errors
    /// An unknown name or a non-finite value, named.
    pub fn set_weight(&mut self, name: &str, value: f32) -> Result<(), String> {
        let slot = match name {
            "collision" => &mut self.collision,
            "heading" => &mut self.heading,
            "angle" => &mut self.angle,
            "progress" => &mut self.progress,
            "action" => &mut self.action,
            "pose" => &mut self.pose,
            _ => {
                return Err(format!(
                    "unknown reward weight '{name}'; valid: collision, heading, angle, progress, \
                     action, pose"
                ));
            }
        };
        if !value.is_finite() {
            return Err(format!("weights.{name} is not finite"));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::cpu::rollout::task_reward;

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
        let r_point = task_reward(&point, &dp, &collision, &actions);
        let r_region = task_reward(&region, &dp, &collision, &actions);
        // Point goal: after passing it the angle to it is ~180 degrees for three steps, the
        // progress is 3 - 3 = 0, and every collision probability counts.
        let angle_after = 3.0 * std::f32::consts::PI;
        let expected_point = -(0.1 + 0.2 + 0.9 + 0.9) - 0.3 * angle_after + 1.0 * (3.0 - 3.0);
        assert!((r_point - expected_point).abs() < 1e-3, "{r_point} vs {expected_point}");
        // Region: arrived at step 3 (index 2): collisions up to it, no angle after it, full
        // progress.
        let expected_region = -(0.1) + 1.0 * 3.0;
        assert!((r_region - expected_region).abs() < 1e-4, "{r_region} vs {expected_region}");
        // A sequence that stops short of the region is scored as before.
        let short: Vec<f32> = straight(h).iter().map(|v| v * 0.3).collect();
        assert_eq!(
            task_reward(&point, &short, &collision, &actions),
            task_reward(&region, &short, &collision, &actions)
        );
    }

    #[test]
    fn a_negative_or_infinite_radius_is_refused() {
        let r = Reward::preset(RewardKind::GoalAngle, [0.0, 3.0]);
        assert!(r.clone().with_goal_radius(-1.0).check(4).unwrap_err().contains("goal.radius"));
        assert!(r.with_goal_radius(f32::NAN).check(4).unwrap_err().contains("goal.radius"));
    }
}
