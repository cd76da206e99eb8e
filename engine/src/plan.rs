//! The vocabulary that the planners and the evaluators share: what a plan request is
//! ([`PlanRequest`], [`ActionSpace`]), what comes back ([`Plan`]), which planner with which
//! settings ([`PlannerKind`], [`MppiConfig`], [`CemConfig`], [`DevicePlanner`] for an evaluator
//! that runs a whole plan on its device). `eval` and `planner` both import it and not each
//! other's insides.

use serde::{Deserialize, Serialize};

use crate::eval::packed::PackedDynamics;
use crate::eval::views::Views;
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
        Self {
            horizon: dynamics.horizon,
            dim: dynamics.action_dim,
            low: dynamics.action_low.clone(),
            high: dynamics.action_high.clone(),
        }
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

/// A planner with its settings: what a plan request asks for.
#[derive(Clone, Debug, PartialEq)]
pub enum PlannerSettings {
    /// HInt with MPPI.
    Mppi(MppiConfig),
    /// HInt with CEM.
    Cem(CemConfig),
    /// The conventional hierarchy, MPPI in both stages.
    Hierarchy(MppiConfig),
}

impl PlannerSettings {
    /// The defaults of `kind`; with `samples > 0`, that many samples per round (CEM: twice as
    /// many in the first, uniform round, and an eighth of them as elites).
    pub fn of(kind: PlannerKind, samples: usize) -> Self {
        let mppi = || {
            let d = MppiConfig::default();
            MppiConfig { samples: if samples > 0 { samples } else { d.samples }, ..d }
        };
        match kind {
            PlannerKind::HintMppi => Self::Mppi(mppi()),
            PlannerKind::Hierarchy => Self::Hierarchy(mppi()),
            PlannerKind::HintCem if samples > 0 => Self::Cem(CemConfig {
                first_samples: 2 * samples,
                samples,
                elites: (samples / 8).max(2),
                ..CemConfig::default()
            }),
            PlannerKind::HintCem => Self::Cem(CemConfig::default()),
        }
    }

    /// Which planner.
    pub fn kind(&self) -> PlannerKind {
        match self {
            Self::Mppi(_) => PlannerKind::HintMppi,
            Self::Cem(_) => PlannerKind::HintCem,
            Self::Hierarchy(_) => PlannerKind::Hierarchy,
        }
    }

    /// Sequences evaluated per plan (the chosen one's final evaluation included).
    pub fn samples_per_plan(&self) -> usize {
        1 + match self {
            Self::Mppi(c) | Self::Hierarchy(c) => c.samples * c.iterations,
            Self::Cem(c) => c.first_samples + c.samples * c.rounds.saturating_sub(1),
        }
    }
}

/// A planner an evaluator may run whole on its device ([`crate::eval::Evaluator::plan_on_device`]).
#[derive(Clone, Copy, Debug)]
pub enum DevicePlanner<'a> {
    /// HInt MPPI with these settings.
    Mppi(&'a MppiConfig),
    /// HInt CEM with these settings.
    Cem(&'a CemConfig),
}

/// One robot's plan request, as the planners see it.
#[derive(Clone, Copy, Debug)]
pub struct PlanRequest<'a> {
    /// Image embedding (from [`crate::eval::Evaluator::encode`]).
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
    /// Which of the evaluator's views judge this robot's collisions
    /// ([`crate::eval::EvalRequest::views`]).
    pub views: Views,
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

/// MPPI settings; the defaults are BADGR's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MppiConfig {
    /// Sampled sequences per iteration.
    pub samples: usize,
    /// Noise standard deviation as a fraction of half the action range.
    pub noise: f32,
    /// Temperature gamma of the exponential weights.
    pub temperature: f32,
    /// Smoothing beta (1 = no smoothing).
    pub smoothing: f32,
    /// Iterations per plan.
    pub iterations: usize,
}

impl Default for MppiConfig {
    fn default() -> Self {
        Self { samples: 4096, noise: 1.0, temperature: 50.0, smoothing: 0.6, iterations: 1 }
    }
}

impl MppiConfig {
    /// Sets the setting called `name` (`samples`, `iterations`, `noise`, `temperature`,
    /// `smoothing`) from `value`, as `--mppi NAME=VALUE` does; [`MppiConfig::check`] still
    /// applies.
    ///
    /// # Errors
    /// An unknown name, or a count that is not a whole non-negative number.
    pub fn set(&mut self, name: &str, value: f32) -> Result<(), String> {
        let count = || {
            if value >= 0.0 && value.fract() == 0.0 && value <= u32::MAX as f32 {
                Ok(value as usize)
            } else {
                Err(format!("mppi.{name} must be a whole number, is {value}"))
            }
        };
        match name {
            "samples" => self.samples = count()?,
            "iterations" => self.iterations = count()?,
            "noise" => self.noise = value,
            "temperature" => self.temperature = value,
            "smoothing" => self.smoothing = value,
            _ => {
                return Err(format!(
                    "unknown MPPI setting '{name}'; valid: samples, iterations, noise, \
                     temperature, smoothing"
                ));
            }
        }
        Ok(())
    }

    /// Checks the settings.
    ///
    /// # Errors
    /// A message naming the field.
    pub fn check(&self) -> Result<(), String> {
        if self.samples == 0 {
            return Err("mppi.samples must be at least 1".into());
        }
        if self.iterations == 0 {
            return Err("mppi.iterations must be at least 1".into());
        }
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            return Err("mppi.noise must be finite and non-negative".into());
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err("mppi.temperature must be finite and positive".into());
        }
        if !(self.smoothing > 0.0 && self.smoothing <= 1.0) {
            return Err("mppi.smoothing must be in (0, 1]".into());
        }
        Ok(())
    }
}

/// CEM settings; the defaults are LaND's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CemConfig {
    /// Samples of the first (uniform) round.
    pub first_samples: usize,
    /// Samples of every later round.
    pub samples: usize,
    /// Elites kept per round.
    pub elites: usize,
    /// Rounds in all.
    pub rounds: usize,
    /// Added to the covariance's diagonal (in squared action units).
    pub jitter: f32,
}

impl Default for CemConfig {
    fn default() -> Self {
        Self { first_samples: 8192, samples: 4096, elites: 512, rounds: 3, jitter: 1e-3 }
    }
}

impl CemConfig {
    /// Checks the settings.
    ///
    /// # Errors
    /// A message naming the field.
    pub fn check(&self) -> Result<(), String> {
        if self.rounds == 0 || self.first_samples == 0 || (self.rounds > 1 && self.samples == 0) {
            return Err("cem.rounds, cem.first_samples and cem.samples must be at least 1".into());
        }
        if self.elites < 2
            || self.elites
                > self.first_samples.min(if self.rounds > 1 { self.samples } else { usize::MAX })
        {
            return Err("cem.elites must be at least 2 and at most the samples of a round".into());
        }
        if !(self.jitter.is_finite() && self.jitter >= 0.0) {
            return Err("cem.jitter must be finite and non-negative".into());
        }
        Ok(())
    }
}
