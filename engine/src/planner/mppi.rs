//! MPPI as BADGR runs it: one iteration per control step around the shifted previous mean,
//! Gaussian noise of `noise x half the action range`, temporal smoothing
//! `a_h = beta (mean_h + eps_h) + (1 - beta) a_{h-1}` (with `a_{-1} = mean_0`), samples clipped to
//! the bounds, and the new mean the reward-weighted average `sum_k exp(gamma (R_k - max R)) a_k`.
//! The plan is the new mean.

use rayon::prelude::*;

use super::{
    DevicePlanner, MppiConfig, Objective, Optimized, Plan, PlanRequest, Planner, Problem,
    plan_integrated,
};
use crate::eval::{EvalError, EvalOutput, Evaluator};
use crate::rng;

/// HInt planning with MPPI.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mppi {
    /// Settings.
    pub config: MppiConfig,
}

impl Mppi {
    /// An MPPI planner.
    pub fn new(config: MppiConfig) -> Self {
        Self { config }
    }

    /// Runs MPPI on every problem; the objective scores all problems' samples in one call.
    ///
    /// # Errors
    /// Whatever the objective returns.
    pub fn optimize(
        &self,
        problems: &[Problem<'_>],
        objective: &mut Objective<'_>,
    ) -> Result<Vec<Optimized>, EvalError> {
        self.config.check().map_err(EvalError::Invalid)?;
        let c = &self.config;
        let k = c.samples;
        let mut means: Vec<Vec<f32>> =
            problems.iter().map(|p| p.space.warm_start(p.warm_start)).collect();
        let mut samples: Vec<Vec<f32>> =
            problems.iter().map(|p| vec![0.0; k * p.space.len()]).collect();
        let mut out = vec![EvalOutput::default(); problems.len()];
        for iteration in 0..c.iterations {
            // Problems of a batch in parallel too, so that many small requests fill the cores.
            problems.par_iter().zip(&means).zip(&mut samples).for_each(|((p, mean), buf)| {
                sample(c, p, mean, iteration as u32, buf);
            });
            let views: Vec<&[f32]> = samples.iter().map(Vec::as_slice).collect();
            objective(&views, &mut out)?;
            problems.par_iter().zip(&mut means).zip(samples.par_iter().zip(&out)).for_each(
                |((p, mean), (buf, o))| {
                    mppi_update(c.temperature, p.space.len(), buf, &o.reward, mean);
                },
            );
        }
        Ok(means
            .into_iter()
            .map(|sequence| Optimized { sequence, samples: k * c.iterations })
            .collect())
    }
}

/// Draws the smoothed, clipped samples around `mean` into `out` (`[K][H][dim]`).
/// Twin of `MODE_MPPI` in `make_sequence` of `shaders/rollout.wgsl`.
fn sample(c: &MppiConfig, p: &Problem<'_>, mean: &[f32], iteration: u32, out: &mut [f32]) {
    let s = &p.space;
    let (len, dim) = (s.len(), s.dim);
    let sigma: Vec<f32> = (0..dim).map(|d| c.noise * 0.5 * (s.high[d] - s.low[d])).collect();
    let seed = rng::substream(p.seed, iteration);
    let beta = c.smoothing;
    // Counter-based draws: the split over threads does not change a single number.
    const CHUNK: usize = 256;
    out.par_chunks_mut(CHUNK * len).enumerate().for_each_init(Vec::new, |z, (chunk, block)| {
        // Sample k's draw i has counter k * len + i: a block's counters are contiguous, so one
        // batched draw covers it.
        z.resize(block.len(), 0.0);
        rng::normals(seed, (chunk * CHUNK * len) as u32, z);
        for (seq, z) in block.chunks_exact_mut(len).zip(z.chunks_exact(len)) {
            for i in 0..len {
                let d = i % dim;
                let u = mean[i] + sigma[d] * z[i];
                let prev = if i < dim { mean[d] } else { seq[i - dim] };
                seq[i] = s.clip(i, beta * u + (1.0 - beta) * prev);
            }
        }
    });
}

/// `mean = sum_k w_k a_k / sum_k w_k` with `w_k = exp(gamma (R_k - max R))`.
/// Twin of `shaders/mppi_update.wgsl` (which reduces in f32 over a workgroup).
fn mppi_update(gamma: f32, len: usize, samples: &[f32], reward: &[f32], mean: &mut [f32]) {
    let best = reward.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !best.is_finite() {
        return; // every reward NaN or -inf: keep the previous mean
    }
    let mut acc = vec![0.0f64; len];
    let mut total = 0.0f64;
    for (seq, &r) in samples.chunks_exact(len).zip(reward) {
        let w = ((gamma * (r - best)) as f64).exp();
        if !w.is_finite() || w == 0.0 {
            continue;
        }
        total += w;
        for (a, &v) in acc.iter_mut().zip(seq) {
            *a += w * v as f64;
        }
    }
    if total > 0.0 {
        for (m, a) in mean.iter_mut().zip(acc) {
            *m = (a / total) as f32;
        }
    }
}

impl Planner for Mppi {
    fn plan(
        &self,
        evaluator: &dyn Evaluator,
        requests: &[PlanRequest<'_>],
    ) -> Result<Vec<Plan>, EvalError> {
        // Checked here too: the device path does not go through `optimize`.
        self.config.check().map_err(EvalError::Invalid)?;
        let device = DevicePlanner::Mppi(&self.config);
        plan_integrated(evaluator, requests, device, |p, o| self.optimize(p, o))
    }
}
