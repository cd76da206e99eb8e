//! Sampling planners over the integrated model. [`Mppi`] and [`Cem`] optimise action sequences
//! scored by `f_per(o, f_dyn(s, a))` (HInt); [`HierarchyBaseline`] is the paper's conventional
//! hierarchy built from the same networks and evaluator.
//!
//! All planners are stateless: what they need from the last control step comes in the request
//! ([`PlanRequest::warm_start`], the previous plan, which the planner shifts by one step) and the
//! new plan goes out. Requests of a batch are optimised together, one evaluator pass per round
//! for all of them, which is how the server batches robots. Every random number is drawn from
//! the request's seed with the counter-based generator of [`crate::rng`], so a plan depends only
//! on its inputs.

pub mod cem;
pub mod hierarchy;
pub mod mppi;

pub use cem::{Cem, CemConfig};
pub use hierarchy::{HierarchyBaseline, KinematicPrior};
pub use mppi::{Mppi, MppiConfig};

use serde::{Deserialize, Serialize};

use crate::eval::{EvalError, EvalOutput, EvalRequest, Evaluator, PackedDynamics, Samples};
use crate::reward::Reward;

/// A box of action sequences: `horizon` steps of `dim` values within `[low, high]`.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionSpace {
    /// Steps H.
    pub horizon: usize,
    /// Values per step.
    pub dim: usize,
    /// Lower bound per value.
    pub low: Vec<f32>,
    /// Upper bound per value.
    pub high: Vec<f32>,
}

impl ActionSpace {
    /// The action space of a dynamics model.
    pub fn of(dynamics: &PackedDynamics) -> Self {
        Self { horizon: dynamics.horizon, dim: dynamics.action_dim, low: dynamics.action_low.clone(), high: dynamics.action_high.clone() }
    }

    /// Values in a sequence, `H * dim`.
    pub fn len(&self) -> usize {
        self.horizon * self.dim
    }

    /// Whether the space is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `v` clipped to the bounds of value `i % dim`.
    #[inline(always)]
    pub fn clip(&self, i: usize, v: f32) -> f32 {
        let d = i % self.dim;
        v.clamp(self.low[d], self.high[d])
    }

    /// The middle of the box, as a sequence.
    pub fn middle(&self) -> Vec<f32> {
        (0..self.len()).map(|i| 0.5 * (self.low[i % self.dim] + self.high[i % self.dim])).collect()
    }

    /// The previous plan shifted one step earlier (last step repeated) and clipped; the middle
    /// of the box when there is none or it does not fit.
    pub fn warm_start(&self, previous: Option<&[f32]>) -> Vec<f32> {
        match previous {
            Some(p) if p.len() == self.len() && self.horizon > 0 => {
                let mut out: Vec<f32> = p[self.dim..].to_vec();
                out.extend_from_slice(&p[self.len() - self.dim..]);
                out.iter_mut().enumerate().for_each(|(i, v)| *v = self.clip(i, *v));
                out
            }
            _ => self.middle(),
        }
    }
}

/// One optimisation problem of a batch.
#[derive(Clone, Debug)]
pub struct Problem<'a> {
    /// Where the sequences live.
    pub space: ActionSpace,
    /// The previous plan (shifted by the optimiser), if any.
    pub warm_start: Option<&'a [f32]>,
    /// Seed of every random draw.
    pub seed: u64,
}

/// Scores sampled sequences: `samples[i]` holds problem `i`'s sequences (`[K][H][dim]`), the
/// results go to `out[i]`.
pub type Objective<'o> = dyn FnMut(&[&[f32]], &mut [EvalOutput]) -> Result<(), EvalError> + 'o;

/// What an optimiser returns per problem.
#[derive(Clone, Debug, PartialEq)]
pub struct Optimized {
    /// The chosen sequence `[H][dim]`.
    pub sequence: Vec<f32>,
    /// Sequences evaluated for it.
    pub samples: usize,
}

/// The planner to run (wire and CLI names: `hint-mppi`, `hint-cem`, `hierarchy`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlannerKind {
    /// HInt with MPPI.
    HintMppi,
    /// HInt with CEM.
    HintCem,
    /// The conventional hierarchy (MPPI in both stages).
    Hierarchy,
}

impl PlannerKind {
    /// Name as used on the wire and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::HintMppi => "hint-mppi",
            Self::HintCem => "hint-cem",
            Self::Hierarchy => "hierarchy",
        }
    }
}

impl std::str::FromStr for PlannerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "hint-mppi" | "mppi" => Ok(Self::HintMppi),
            "hint-cem" | "cem" => Ok(Self::HintCem),
            "hierarchy" => Ok(Self::Hierarchy),
            _ => Err(format!("unknown planner '{s}'; valid: hint-mppi, hint-cem, hierarchy")),
        }
    }
}

/// One robot's plan request, as the planners see it.
#[derive(Clone, Copy, Debug)]
pub struct PlanRequest<'a> {
    /// Image embedding (from [`Evaluator::encode`]).
    pub embedding: &'a [f32],
    /// The robot's dynamics model.
    pub dynamics: &'a PackedDynamics,
    /// The robot's state.
    pub state: &'a [f32],
    /// Task reward.
    pub reward: &'a Reward,
    /// The previous plan (`[H][A]`), if any.
    pub warm_start: Option<&'a [f32]>,
    /// Seed.
    pub seed: u64,
}

/// A plan.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The action to execute now.
    pub first_action: Vec<f32>,
    /// The planned sequence `[H][A]` (send it back as the next warm start).
    pub actions: Vec<f32>,
    /// Predicted pose changes of the plan `[H][3]`.
    pub pose_changes: Vec<f32>,
    /// Predicted collision probabilities of the plan `[H]`.
    pub collision: Vec<f32>,
    /// The plan's reward under the request's reward function.
    pub score: f32,
    /// Sequences evaluated to find it.
    pub samples: usize,
}

/// Plans for a batch of robots.
pub trait Planner: Send + Sync {
    /// One plan per request; every request's samples go through `evaluator` together.
    ///
    /// # Errors
    /// [`EvalError`] from the evaluator (a request that does not fit the models).
    fn plan(&self, evaluator: &dyn Evaluator, requests: &[PlanRequest<'_>]) -> Result<Vec<Plan>, EvalError>;
}

/// Scores action sequences with the integrated model (HInt's objective).
pub(crate) fn integrated<'o>(evaluator: &'o dyn Evaluator, requests: &'o [PlanRequest<'o>]) -> impl FnMut(&[&[f32]], &mut [EvalOutput]) -> Result<(), EvalError> + 'o {
    move |samples, out| {
        let batch: Vec<EvalRequest<'_>> = requests
            .iter()
            .zip(samples)
            .map(|(r, s)| EvalRequest { embedding: r.embedding, dynamics: r.dynamics, state: r.state, samples: Samples::Actions(s), reward: r.reward })
            .collect();
        evaluator.evaluate(&batch, out)
    }
}

/// Evaluates each chosen sequence once more with the integrated model and makes the plans.
pub(crate) fn finish(evaluator: &dyn Evaluator, requests: &[PlanRequest<'_>], chosen: Vec<Optimized>) -> Result<Vec<Plan>, EvalError> {
    let seqs: Vec<&[f32]> = chosen.iter().map(|c| c.sequence.as_slice()).collect();
    let mut out = vec![EvalOutput::default(); requests.len()];
    integrated(evaluator, requests)(&seqs, &mut out)?;
    Ok(chosen
        .into_iter()
        .zip(out)
        .zip(requests)
        .map(|((c, o), r)| Plan {
            first_action: c.sequence[..r.dynamics.action_dim].to_vec(),
            actions: c.sequence,
            pose_changes: o.pose_changes,
            collision: o.collision,
            score: o.reward[0],
            samples: c.samples + 1,
        })
        .collect())
}

/// The spaces and seeds of a batch of requests.
pub(crate) fn problems<'a>(requests: &[PlanRequest<'a>]) -> Vec<Problem<'a>> {
    requests.iter().map(|r| Problem { space: ActionSpace::of(r.dynamics), warm_start: r.warm_start, seed: r.seed }).collect()
}
