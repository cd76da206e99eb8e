//! An experiment for `hint-bench navigate --collision-power G --far-collision A`: **reshaped
//! collision probabilities in the reward**. The perception model is weakest far along its
//! horizon, and there it errs on the side of "clear": straight at a row of boxes from 2 m it
//! predicts P < 0.05 at every step (docs/RESULTS.md, section 2). [`ReshapeEvaluator`] scores
//! each sample with step `t`'s probability `p_t` replaced by `p_t^G * (1 + A t / (H - 1))`:
//! a power below 1 lifts the small probabilities the model gives what it barely sees, the ramp
//! weighs the far steps more. The probabilities themselves, and every other term of the
//! reward, are the inner evaluator's. Not served.

//!
//! A [`CollisionTerm`] over the engine's [`Rescored`] wrapper, as are [`crate::margin`],
//! [`crate::riskmap`] and [`crate::memory`].

use std::sync::Arc;

use hint_engine::eval::rescored::{CollisionTerm, Rescored};
use hint_engine::eval::{EvalError, EvalOutput, EvalRequest, Evaluator};

/// Step `t`'s probability `p` scored as `p^power * (1 + far t / (H - 1))` (module docs).
pub struct Reshape {
    power: f32,
    far: f32,
}

/// Wraps an evaluator, reshaping the collision term of its reward (module docs).
pub type ReshapeEvaluator = Rescored<Reshape>;

/// `inner` with `p^power * (1 + far t / (H - 1))` in the reward.
///
/// # Errors
/// A power that is not positive, a ramp below 0.
pub fn reshape_evaluator(
    inner: Arc<dyn Evaluator>,
    power: f32,
    far: f32,
) -> Result<ReshapeEvaluator, String> {
    if power.is_nan() || power <= 0.0 {
        return Err(format!("--collision-power {power}: must be positive"));
    }
    if far.is_nan() || far < 0.0 {
        return Err(format!("--far-collision {far}: must be 0 or more"));
    }
    Ok(Rescored::new(inner, Reshape { power, far }))
}

impl CollisionTerm for Reshape {
    fn values(
        &self,
        _: &dyn Evaluator,
        _: &EvalRequest<'_>,
        o: &EvalOutput,
        h: usize,
    ) -> Result<Option<Vec<f32>>, EvalError> {
        let ramp = |t: usize| 1.0 + self.far * t as f32 / (h.max(2) - 1) as f32;
        Ok(Some(
            o.collision
                .iter()
                .enumerate()
                .map(|(j, &q)| q.max(0.0).powf(self.power) * ramp(j % h))
                .collect(),
        ))
    }

    fn are_probabilities(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{self, Shipped};
    use hint_engine::eval::views::Views;
    use hint_engine::reward::{Reward, RewardKind};

    #[test]
    fn identity_settings_change_nothing_and_others_reshape_the_collision_term() {
        let shipped = Shipped::load();
        let cpu = shipped.cpu.clone();
        let car = shipped.car();
        let h = car.horizon;
        let e = testkit::encode(&*cpu, &vec![70u8; hint_sim::IMAGE_BYTES]);
        let actions: Vec<f32> = (0..8).flat_map(|i| vec![(i as f32 - 3.5) / 2.0; h]).collect();
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let req = testkit::request(&e, car, &actions, &reward, Views::ONE);
        let run = |ev: &dyn Evaluator| testkit::evaluate(ev, req);
        let plain = run(&*cpu);
        let same = run(&reshape_evaluator(cpu.clone(), 1.0, 0.0).unwrap());
        for (a, b) in plain.reward.iter().zip(&same.reward) {
            assert!((a - b).abs() < 1e-4, "{a} {b}");
        }
        // A power below 1 lifts every probability below 1, so every reward falls.
        let lifted = run(&reshape_evaluator(cpu.clone(), 0.5, 1.0).unwrap());
        assert_eq!(lifted.collision, plain.collision);
        for (a, b) in plain.reward.iter().zip(&lifted.reward) {
            assert!(b < a, "{a} {b}");
        }
        assert!(reshape_evaluator(cpu.clone(), 0.0, 0.0).is_err());
        assert!(reshape_evaluator(cpu, 1.0, -1.0).is_err());
    }
}
