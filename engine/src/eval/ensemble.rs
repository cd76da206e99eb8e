//! A committee of perception models: [`ModelEnsemble`] judges every sampled path with two or
//! more perception models (each in its own views, [`super::views`]) and takes, step by step,
//! the largest of their collision probabilities, as the views of one model do. Where the models
//! disagree at least one is guessing; the planner then keeps away from the path. The first
//! member evaluator also rolls out the dynamics, so pose changes and every term but collision
//! are the first member's alone.
//!
//! The image embedding of a request is every member's embedding, in member order
//! ([`ModelEnsemble::encode`] builds it). Members must take the same images and predict over the
//! same horizon; a model trained over a longer one is unrolled over the first's
//! ([`super::blocks::long_perception`]: no weight of the head depends on the horizon).
//! `hint-bench navigate --second-opinion` tries it (docs/RESULTS.md, section 2).

use std::sync::Arc;

use super::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, check_outputs,
    learned_collisions, rescore,
};

/// Perception models judging every path together (module docs).
pub struct ModelEnsemble {
    members: Vec<Arc<dyn Evaluator>>,
}

impl ModelEnsemble {
    /// A committee of `members`, the first of which rolls out the dynamics.
    ///
    /// # Errors
    /// Fewer than two members, or members that differ in image size, channels or horizon.
    pub fn new(members: Vec<Arc<dyn Evaluator>>) -> Result<Self, String> {
        if members.len() < 2 {
            return Err(format!("{} member(s): a committee needs at least 2", members.len()));
        }
        let first = members[0].perception();
        for (i, m) in members.iter().enumerate().skip(1) {
            let p = m.perception();
            if p.image_hw != first.image_hw || p.in_channels != first.in_channels {
                return Err(format!(
                    "member {i} takes {:?} images with {} channels, member 0 {:?} with {}",
                    p.image_hw, p.in_channels, first.image_hw, first.in_channels
                ));
            }
            if p.horizon != first.horizon {
                return Err(format!(
                    "member {i} predicts {} steps, member 0 {}: unroll it over the same horizon",
                    p.horizon, first.horizon
                ));
            }
        }
        Ok(Self { members })
    }

    /// Where member `i`'s embedding lies within a request's.
    fn span(&self, i: usize) -> std::ops::Range<usize> {
        let start: usize = self.members[..i].iter().map(|m| m.embedding_len()).sum();
        start..start + self.members[i].embedding_len()
    }
}

impl Evaluator for ModelEnsemble {
    fn backend(&self) -> String {
        format!("{}, {} perception models", self.members[0].backend(), self.members.len())
    }

    fn perception(&self) -> &PackedPerception {
        self.members[0].perception()
    }

    fn embedding_len(&self) -> usize {
        self.members.iter().map(|m| m.embedding_len()).sum()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        let mut out = self.members[0].encode(images)?;
        for m in &self.members[1..] {
            for (all, e) in out.iter_mut().zip(m.encode(images)?) {
                all.extend(e);
            }
        }
        Ok(out)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        check_outputs(batch, out)?;
        let total = self.embedding_len();
        let first: Vec<EvalRequest<'_>> = batch
            .iter()
            .map(|r| {
                if r.reward.needs_perception() && r.embedding.len() != total {
                    return Err(EvalError::Invalid(format!(
                        "embedding has {} values, expected {total} ({} perception models)",
                        r.embedding.len(),
                        self.members.len()
                    )));
                }
                let embedding =
                    if r.reward.needs_perception() { &r.embedding[self.span(0)] } else { &[] };
                Ok(EvalRequest { embedding, ..*r })
            })
            .collect::<Result<_, _>>()?;
        self.members[0].evaluate(&first, out)?;
        let h = self.perception().horizon;
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            if !r.reward.needs_perception() {
                continue;
            }
            for i in 1..self.members.len() {
                let req = EvalRequest { embedding: &r.embedding[self.span(i)], ..*r };
                let p = learned_collisions(&*self.members[i], &req, &o.pose_changes)?;
                for (c, p) in o.collision.iter_mut().zip(p) {
                    *c = c.max(p);
                }
            }
            rescore(
                r.reward,
                r.dynamics.turning,
                r.samples.actions(),
                &o.pose_changes,
                &o.collision,
                h,
                &mut o.reward,
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Samples;
    use crate::eval::blocks::long_perception;
    use crate::eval::cpu::CpuEvaluator;
    use crate::eval::views::Views;
    use crate::models::{PlanModels, default_repository};
    use crate::reward::{Reward, RewardKind};

    #[test]
    fn a_committee_takes_the_larger_probability_and_rescores() {
        let models = PlanModels::load(&default_repository()).expect("shipped models");
        let h = models.perception.horizon;
        let (_, long) = models.long_perception.clone().expect("shipped perception-long");
        let a: Arc<dyn Evaluator> = Arc::new(CpuEvaluator::new(models.perception.clone()));
        let b: Arc<dyn Evaluator> =
            Arc::new(CpuEvaluator::new(Arc::new(long_perception(&long, h))));
        let both = ModelEnsemble::new(vec![a.clone(), b.clone()]).unwrap();
        assert_eq!(both.embedding_len(), a.embedding_len() + b.embedding_len());
        // An image with something in it: a dark block in the lower middle.
        let mut image = vec![120u8; 54 * 96 * 3];
        for r in 25..54 {
            for c in 35..60 {
                image[(r * 96 + c) * 3..(r * 96 + c) * 3 + 3].copy_from_slice(&[20, 20, 30]);
            }
        }
        let im = [ImageInput { current: &image, previous: None }];
        let (ea, eb, eab) =
            (a.encode(&im).unwrap(), b.encode(&im).unwrap(), both.encode(&im).unwrap());
        assert_eq!(eab[0], [ea[0].clone(), eb[0].clone()].concat());
        let car = models.robot("car").unwrap();
        // 16 samples: turning harder and harder either way (yaw rates -1.9 to 1.9 rad/s).
        assert_eq!(car.dynamics.action_dim, 1, "the car's one action is its yaw rate");
        let actions: Vec<f32> = (0..16).flat_map(|i| vec![(i as f32 - 7.5) / 4.0; h]).collect();
        let reward = Reward::preset(RewardKind::GoalHeading, [0.0, 5.0]);
        let base = EvalRequest {
            embedding: &[],
            dynamics: &car.dynamics,
            state: &[],
            samples: Samples::Actions(&actions),
            reward: &reward,
            views: Views::ONE,
        };
        let run = |ev: &dyn Evaluator, embedding: &[f32]| {
            let mut o = [EvalOutput::default()];
            ev.evaluate(&[EvalRequest { embedding, ..base }], &mut o).unwrap();
            o.into_iter().next().unwrap()
        };
        let (oa, ob, oab) = (run(&*a, &ea[0]), run(&*b, &eb[0]), run(&both, &eab[0]));
        assert_eq!(oab.pose_changes, oa.pose_changes);
        let mut differ = false;
        for ((x, y), z) in oa.collision.iter().zip(&ob.collision).zip(&oab.collision) {
            assert!((x.max(*y) - z).abs() < 1e-6, "{x} {y} {z}");
            differ |= (x - y).abs() > 1e-3;
        }
        assert!(differ, "the two models should disagree somewhere");
        let mut expected = vec![0.0; 16];
        rescore(
            &reward,
            car.dynamics.turning,
            &actions,
            &oab.pose_changes,
            &oab.collision,
            h,
            &mut expected,
        );
        assert_eq!(oab.reward, expected);
        assert!(oab.reward.iter().zip(&oa.reward).all(|(c, a)| c <= &(a + 1e-5)));
        // A request with one model's embedding is refused, naming the count.
        let mut o = [EvalOutput::default()];
        let e = both.evaluate(&[EvalRequest { embedding: &ea[0], ..base }], &mut o);
        assert!(matches!(e, Err(EvalError::Invalid(m)) if m.contains("2 perception models")));
        // Members that predict over other horizons are refused.
        let c: Arc<dyn Evaluator> = Arc::new(CpuEvaluator::new(long));
        let e = ModelEnsemble::new(vec![a.clone(), c]).err().unwrap();
        assert!(e.contains("unroll"), "{e}");
        assert!(ModelEnsemble::new(vec![a]).is_err());
    }
}
