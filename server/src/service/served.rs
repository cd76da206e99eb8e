//! The snapshot a request is planned with: the repository's models, packed, and the evaluators
//! that serve them (the robots planned in blocks have their own), swapped whole on reload.

use std::sync::Arc;

use hint_engine::eval::Evaluator;
use hint_engine::eval::blocks::{BlockEvaluator, ranking_perception};
use hint_engine::eval::device::Device;
use hint_engine::eval::views::Views;
use hint_engine::models::{PlanModels, RobotModel};

use super::Ensemble;

/// Models and the evaluators that serve them; swapped whole on reload.
pub struct Served {
    /// The repository, packed.
    pub models: PlanModels,
    /// The evaluator for its perception model.
    pub evaluator: Arc<dyn Evaluator>,
    /// The evaluator of the robots planned in blocks ([`hint_engine::eval::blocks`]): their
    /// dynamics on `evaluator`, their paths judged by the repository's long perception model.
    /// `None` when the repository plans no robot so.
    pub blocks: Option<Arc<dyn Evaluator>>,
    /// Its views, and which of them judge each robot ([`Ensemble::views_for`]).
    pub ensemble: Ensemble,
    /// The views its evaluators encode ([`Ensemble::views`] of the repository's profiles).
    pub views: Views,
}

impl Served {
    /// The evaluator's backend name as `robot`'s plans read it: with the views that judge them
    /// (`cpu`; `cpu+mirror` for a robot whose profile has the mirror, under `tuned`), and for
    /// plans made `in_blocks` how many (`cpu, 2 x 10 steps`).
    /// `robot` is the model a request was validated with: nothing is looked up by name again.
    pub fn backend_for(&self, robot: &RobotModel, in_blocks: bool) -> String {
        let judged = self.ensemble.views_for(robot.views());
        let views = self.views.backend_judging(&self.evaluator.backend(), judged);
        match robot.blocks.as_ref() {
            Some(b) if in_blocks && self.blocks.is_some() => {
                format!("{views}, {} x {} steps", b.rollout.blocks(), b.trained.horizon)
            }
            _ => views,
        }
    }

    /// The evaluators of `models` on `device`.
    ///
    /// # Errors
    /// A robot planned in blocks that do not span the long perception model's horizon.
    pub fn new(models: PlanModels, device: &Device) -> Result<Self, String> {
        let views = device.ensemble.views(models.tuned_views());
        // A GPU serves only once its plan for a robot agrees with the CPU's.
        let probe = models.robots.values().next().map(|r| r.dynamics.clone());
        let evaluator =
            device.evaluator_checked(models.perception.clone(), views, probe.as_deref());
        let robots = models.block_robots();
        let blocks = match &models.long_perception {
            Some((_, long)) if !robots.is_empty() => {
                // The long model over the first steps that rank the samples of the robots that
                // continue only a share of them.
                let first =
                    ranking_perception(long, &robots).map(|f| device.evaluator(Arc::new(f), views));
                let long = device.evaluator(long.clone(), views);
                let b = BlockEvaluator::new(evaluator.clone(), long, first, robots)?;
                Some(Arc::new(b) as Arc<dyn Evaluator>)
            }
            _ => None,
        };
        Ok(Self { models, evaluator, blocks, ensemble: device.ensemble, views })
    }

    /// The evaluator of plans made in blocks or not.
    pub fn evaluator_for(&self, in_blocks: bool) -> &Arc<dyn Evaluator> {
        match &self.blocks {
            Some(b) if in_blocks => b,
            _ => &self.evaluator,
        }
    }

    /// The version of the perception model that judges plans made in blocks or not.
    pub fn perception_version_for(&self, in_blocks: bool) -> &str {
        match &self.models.long_perception {
            Some((m, _)) if in_blocks => &m.version,
            _ => &self.models.perception_manifest.version,
        }
    }
}
