//! In-process planning for the simulator's closed loop ([`hint_sim::closed_loop`]):
//! [`LocalPlanner`] answers the loop's observations with the engine's evaluator and planner, the
//! code the service runs, without the network.

use std::sync::Arc;

use hint_engine::eval::device::Ensemble;
use hint_engine::eval::views::Views;
use hint_engine::eval::{Evaluator, ImageInput, PackedDynamics};
use hint_engine::models::RobotModel;
use hint_engine::planner::{PlanRequest, Planner};
use hint_engine::reward::{Reward, RewardKind};
use hint_format::profile::RewardProfile;
use hint_sim::closed_loop::{Observation, PlanReply, PlanSource};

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
    /// Weights that replace the preset's (`Reward::set_weight` names), e.g. for tuning.
    pub weights: Vec<(String, f32)>,
    /// Which of the evaluator's views judge this robot (the server's choice for it:
    /// [`hint_engine::eval::device::Ensemble::views_for`]).
    pub views: Views,
    /// Start each plan from the previous one, shifted a step (as the robots do); `false` plans
    /// every step cold (around the middle of the action space).
    pub warm_start: bool,
}

impl LocalPlanner {
    /// Plans for `robot` as the server does under `ensemble`: its profile's reward preset and
    /// weights and its views (of those `evaluator` encodes), warm-started.
    pub fn served(
        evaluator: Arc<dyn Evaluator>,
        robot: &RobotModel,
        planner: Arc<dyn Planner>,
        ensemble: Ensemble,
    ) -> Self {
        Self {
            evaluator,
            dynamics: robot.dynamics.clone(),
            planner,
            reward: robot.reward_kind(),
            weights: profile_weights(&robot.profile.reward),
            views: ensemble.views_for(robot.views()),
            warm_start: true,
        }
    }
}

/// The weights a serving profile's `[reward]` sets, as [`LocalPlanner::weights`] holds them.
pub fn profile_weights(reward: &RewardProfile) -> Vec<(String, f32)> {
    reward.weights().into_iter().map(|(n, v)| (n.to_string(), v)).collect()
}

impl PlanSource for LocalPlanner {
    fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String> {
        let stacked = self.evaluator.perception().in_channels == 6;
        let input = ImageInput { current: obs.image, previous: stacked.then_some(obs.previous) };
        // In this robot's views alone, as the server encodes it.
        let embedding = self
            .evaluator
            .encode_judged(&[input], &[self.views])
            .map_err(|e| e.to_string())?
            .remove(0);
        let mut reward = Reward::preset(self.reward, obs.goal).with_goal_radius(obs.goal_radius);
        for (name, v) in &self.weights {
            reward.set_weight(name, *v)?;
        }
        let req = PlanRequest {
            embedding: &embedding,
            dynamics: &self.dynamics,
            state: obs.state,
            reward: &reward,
            warm_start: obs.warm_start.filter(|_| self.warm_start),
            seed: obs.seed,
            views: self.views,
        };
        let plan =
            self.planner.plan(&*self.evaluator, &[req]).map_err(|e| e.to_string())?.remove(0);
        Ok(PlanReply { first_action: plan.first_action, plan: plan.actions })
    }
}
