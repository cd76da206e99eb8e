//! [`Rescored`]: an evaluator whose reward's collision term is scored from values other than its
//! own collision probabilities: the inner evaluator runs as it would, then a [`CollisionTerm`]
//! derives per-step values from its output (judging the paths again on other embeddings, paths
//! turned or moved, a power of the probabilities...) and the reward is computed again from them
//! ([`super::rescore`]). The collision-term experiments of `hint-bench navigate` (reshaped
//! probabilities, a heading margin, a risk map of earlier plans, perception memory) are each a
//! term over this one wrapper; none is served.

use std::sync::Arc;

use super::views::Views;
use super::{EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, rescore};

/// How an experiment derives the values its reward's collision term scores.
pub trait CollisionTerm: Send + Sync {
    /// The per-step values `[K][H]` the reward's collision term scores for `r`, given the inner
    /// evaluator's output `o` (horizon `h`); `None` leaves the inner output as it is.
    ///
    /// # Errors
    /// Whatever a further evaluation on `inner` returns.
    fn values(
        &self,
        inner: &dyn Evaluator,
        r: &EvalRequest<'_>,
        o: &EvalOutput,
        h: usize,
    ) -> Result<Option<Vec<f32>>, EvalError>;

    /// Whether the values are collision probabilities, reported in place of the inner
    /// evaluator's (otherwise the inner ones are reported and only the reward changes).
    fn are_probabilities(&self) -> bool;

    /// The backend name, given the inner evaluator's.
    fn backend(&self, inner: String) -> String {
        inner
    }

    /// Sees the embeddings of every encode (an experiment that remembers past images).
    fn encoded(&self, _embeddings: &[Vec<f32>]) {}
}

/// Wraps an evaluator, scoring its reward's collision term from `term`'s values.
pub struct Rescored<T> {
    inner: Arc<dyn Evaluator>,
    term: T,
}

impl<T> Rescored<T> {
    /// `inner` with its collision term from `term`.
    pub fn new(inner: Arc<dyn Evaluator>, term: T) -> Self {
        Self { inner, term }
    }

    /// The collision term.
    pub fn term(&self) -> &T {
        &self.term
    }
}

impl<T: CollisionTerm> Evaluator for Rescored<T> {
    fn backend(&self) -> String {
        self.term.backend(self.inner.backend())
    }

    fn perception(&self) -> &PackedPerception {
        self.inner.perception()
    }

    fn embedding_len(&self) -> usize {
        self.inner.embedding_len()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        self.encode_judged(images, &vec![Views::ALL; images.len()])
    }

    fn encode_judged(
        &self,
        images: &[ImageInput<'_>],
        judged: &[Views],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        let out = self.inner.encode_judged(images, judged)?;
        self.term.encoded(&out);
        Ok(out)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        self.inner.evaluate(batch, out)?;
        let h = self.perception().horizon;
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            if !r.reward.needs_perception() {
                continue;
            }
            let Some(c) = self.term.values(&*self.inner, r, o, h)? else {
                continue;
            };
            rescore(
                r.reward,
                r.dynamics.turning,
                r.samples.actions(),
                &o.pose_changes,
                &c,
                h,
                &mut o.reward,
            );
            if self.term.are_probabilities() {
                o.collision = c;
            }
        }
        Ok(())
    }
}
