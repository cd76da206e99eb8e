//! An experiment for `hint-bench navigate --margin-deg E`: **a safety margin in heading**. The
//! oracle rows (docs/RESULTS.md, section 3) say the failing cells misjudge obstacles their
//! image shows, and the failure pictures show close calls: the right-only car clips the corner
//! of a box it drove past in full view. [`MarginEvaluator`] judges each sampled path also
//! rotated about its start by `+E` and `-E` degrees (the same image and views) and takes each
//! step's largest probability: a path is as dangerous as its neighbours. The margin grows with
//! distance (at 3 m, 5 degrees is 0.26 m either side), where the model is least precise, and
//! only paths near something the model sees are penalised, unlike a reshaped collision term
//! ([`crate::reshape`]) that makes every path look a little dangerous. Not served: it triples
//! the head's work.

use std::sync::Arc;

use hint_engine::eval::{EvalError, EvalOutput, EvalRequest, Evaluator, learned_collisions};
use hint_sim::geometry::turned;

use hint_engine::eval::rescored::{CollisionTerm, Rescored};

/// Each step's collision probability the largest over the path and the path rotated by
/// `±margin` radians (module docs).
pub struct Margin {
    margin: f32,
}

/// Wraps an evaluator with a heading [`Margin`].
pub type MarginEvaluator = Rescored<Margin>;

/// `inner` with a margin of `degrees` either side.
///
/// # Errors
/// A margin that is not in (0, 45] degrees.
pub fn margin_evaluator(
    inner: Arc<dyn Evaluator>,
    degrees: f32,
) -> Result<MarginEvaluator, String> {
    if !(degrees > 0.0 && degrees <= 45.0) {
        return Err(format!("--margin-deg {degrees}: must be in (0, 45]"));
    }
    Ok(Rescored::new(inner, Margin { margin: degrees.to_radians() }))
}

impl CollisionTerm for Margin {
    fn values(
        &self,
        inner: &dyn Evaluator,
        r: &EvalRequest<'_>,
        o: &EvalOutput,
        _: usize,
    ) -> Result<Option<Vec<f32>>, EvalError> {
        let mut c = o.collision.clone();
        for angle in [self.margin, -self.margin] {
            let other = learned_collisions(inner, r, &turned(&o.pose_changes, angle))?;
            for (a, b) in c.iter_mut().zip(other) {
                *a = a.max(b);
            }
        }
        Ok(Some(c))
    }

    fn are_probabilities(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{self, Room, Shipped};
    use hint_engine::eval::views::Views;
    use hint_engine::reward::{Reward, RewardKind};

    #[test]
    fn the_margin_only_adds_caution_and_the_reward_follows() {
        let shipped = Shipped::load();
        let cpu = shipped.cpu.clone();
        let car = shipped.car();
        let h = car.horizon;
        // A room image from a free pose: boxes in view, so some paths come near them.
        let room = Room::new(1_000_001);
        let e = testkit::encode(&*cpu, &room.image(room.free_pose(3)));
        let actions: Vec<f32> = (0..16).flat_map(|i| vec![(i as f32 - 7.5) / 4.0; h]).collect();
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let req = testkit::request(&e, car, &actions, &reward, Views::ONE);
        let plain = testkit::evaluate(&*cpu, req);
        let m = margin_evaluator(cpu.clone(), 8.0).unwrap();
        let wide = testkit::evaluate(&m, req);
        assert_eq!(plain.pose_changes, wide.pose_changes);
        assert!(plain.collision.iter().zip(&wide.collision).all(|(a, b)| b >= a));
        assert!(plain.collision.iter().zip(&wide.collision).any(|(a, b)| b > a));
        // More caution, never a better score (the collision term is a cost).
        assert!(plain.reward.iter().zip(&wide.reward).all(|(a, b)| b <= &(a + 1e-4)));
        assert!(margin_evaluator(cpu, 0.0).is_err());
    }
}
