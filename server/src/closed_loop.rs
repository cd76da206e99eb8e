//! In-process planning for the closed loop of [`hint_sim::closed_loop`]: [`LocalPlanner`] answers
//! the loop's observations with an evaluator and a planner, without the network.

use std::sync::Arc;

use hint_sim::closed_loop::{Observation, PlanReply, PlanSource};

use crate::eval::{Evaluator, ImageInput, PackedDynamics};
use crate::planner::{PlanRequest, Planner};
use crate::reward::{Reward, RewardKind};

/// The reward preset the paper uses for a robot: goal heading for the cars, angle to the goal
/// (with action magnitude) for the others.
pub fn default_reward(robot: &str) -> RewardKind {
    if robot.starts_with("car") { RewardKind::GoalHeading } else { RewardKind::GoalAngle }
}

/// Plans in-process with an evaluator, one robot's dynamics model and a planner.
pub struct LocalPlanner {
    /// Scores samples.
    pub evaluator: Arc<dyn Evaluator>,
    /// The robot's dynamics model.
    pub dynamics: Arc<PackedDynamics>,
    /// HInt (MPPI or CEM) or the hierarchy.
    pub planner: Arc<dyn Planner>,
    /// Reward preset (the goal comes from each observation).
    pub reward: RewardKind,
}

impl PlanSource for LocalPlanner {
    fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String> {
        let stacked = self.evaluator.perception().in_channels == 6;
        let input = ImageInput { current: obs.image, previous: stacked.then_some(obs.previous) };
        let embedding = self.evaluator.encode(&[input]).map_err(|e| e.to_string())?.remove(0);
        let reward = Reward::preset(self.reward, obs.goal).with_goal_radius(obs.goal_radius);
        let req = PlanRequest {
            embedding: &embedding,
            dynamics: &self.dynamics,
            state: obs.state,
            reward: &reward,
            warm_start: obs.warm_start,
            seed: obs.seed,
        };
        let plan =
            self.planner.plan(&*self.evaluator, &[req]).map_err(|e| e.to_string())?.remove(0);
        Ok(PlanReply { first_action: plan.first_action, plan: plan.actions })
    }
}
