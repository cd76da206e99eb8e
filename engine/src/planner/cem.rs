//! The cross-entropy method as LaND runs it: a first round of samples uniform over the bounds
//! (plus the shifted previous plan, when one comes in), later rounds from a Gaussian with full
//! covariance fitted to the elites (plus a jitter on the diagonal), samples clipped to the
//! bounds; the plan is the best sample seen in any round.

use rayon::prelude::*;

use super::{
    CemConfig, DevicePlanner, Objective, Optimized, Plan, PlanRequest, Planner, Problem,
    plan_integrated,
};
use crate::eval::{EvalError, EvalOutput, Evaluator};
use crate::rng;

/// HInt planning with CEM.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cem {
    /// Settings.
    pub config: CemConfig,
}

/// A Gaussian over sequences: mean and lower-triangular Cholesky factor of the covariance.
struct Gaussian {
    mean: Vec<f32>,
    chol: Vec<f64>,
}

impl Cem {
    /// A CEM planner.
    pub fn new(config: CemConfig) -> Self {
        Self { config }
    }

    /// Runs CEM on every problem; the objective scores all problems' samples of a round at once.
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
        let n = problems.len();
        let mut best: Vec<(f32, Vec<f32>)> =
            problems.iter().map(|p| (f32::NEG_INFINITY, p.space.middle())).collect();
        let mut gaussians: Vec<Option<Gaussian>> = (0..n).map(|_| None).collect();
        let mut samples: Vec<Vec<f32>> = vec![Vec::new(); n];
        let mut out = vec![EvalOutput::default(); n];
        let mut evaluated = 0;
        for round in 0..c.rounds {
            let k = if round == 0 { c.first_samples } else { c.samples };
            evaluated += k;
            for ((p, g), buf) in problems.iter().zip(&gaussians).zip(&mut samples) {
                let s = &p.space;
                let len = s.len();
                buf.resize(k * len, 0.0);
                let seed = rng::substream(p.seed, round as u32);
                match g {
                    None => {
                        for (i, v) in buf.iter_mut().enumerate() {
                            let d = i % s.dim;
                            *v = s.low[d] + (s.high[d] - s.low[d]) * rng::uniform(seed, i as u32);
                        }
                        if p.warm_start.is_some() {
                            buf[..len].copy_from_slice(&s.warm_start(p.warm_start));
                        }
                    }
                    Some(g) => {
                        // Counter-based draws: the split over threads changes no number.
                        const CHUNK: usize = 256;
                        buf.par_chunks_mut(CHUNK * len).enumerate().for_each(|(chunk, block)| {
                            let mut z = vec![0.0f64; len];
                            for (kk, seq) in block.chunks_exact_mut(len).enumerate() {
                                let base = ((chunk * CHUNK + kk) * len) as u32;
                                for (i, zi) in z.iter_mut().enumerate() {
                                    *zi = rng::normal(seed, base + i as u32) as f64;
                                }
                                for (i, v) in seq.iter_mut().enumerate() {
                                    let row = &g.chol[i * len..i * len + i + 1];
                                    let lz: f64 = row.iter().zip(&z).map(|(l, zj)| l * zj).sum();
                                    *v = s.clip(i, g.mean[i] + lz as f32);
                                }
                            }
                        });
                    }
                }
            }
            let views: Vec<&[f32]> = samples.iter().map(Vec::as_slice).collect();
            objective(&views, &mut out)?;
            for (i, p) in problems.iter().enumerate() {
                let len = p.space.len();
                let rewards = &out[i].reward;
                let mut order: Vec<usize> =
                    (0..rewards.len()).filter(|&j| rewards[j].is_finite()).collect();
                if order.is_empty() {
                    continue;
                }
                let e = c.elites.min(order.len());
                order.select_nth_unstable_by(e - 1, |&a, &b| rewards[b].total_cmp(&rewards[a]));
                let elites = &order[..e];
                let top = *elites
                    .iter()
                    .max_by(|&&a, &&b| rewards[a].total_cmp(&rewards[b]))
                    .expect("non-empty");
                if rewards[top] > best[i].0 {
                    best[i] = (rewards[top], samples[i][top * len..(top + 1) * len].to_vec());
                }
                gaussians[i] = Some(fit(&samples[i], len, elites, c.jitter as f64));
            }
        }
        Ok(best
            .into_iter()
            .map(|(_, sequence)| Optimized { sequence, samples: evaluated })
            .collect())
    }
}

/// Mean and Cholesky factor of the elites' covariance (+ jitter, raised until it factors).
/// Twin of the second half of `shaders/cem_update.wgsl`.
fn fit(samples: &[f32], len: usize, elites: &[usize], jitter: f64) -> Gaussian {
    let e = elites.len() as f64;
    let mut mean = vec![0.0f64; len];
    for &j in elites {
        for (m, &v) in mean.iter_mut().zip(&samples[j * len..(j + 1) * len]) {
            *m += v as f64 / e;
        }
    }
    let mut cov = vec![0.0f64; len * len];
    for &j in elites {
        let x = &samples[j * len..(j + 1) * len];
        for a in 0..len {
            let da = x[a] as f64 - mean[a];
            for b in 0..=a {
                cov[a * len + b] += da * (x[b] as f64 - mean[b]) / e;
            }
        }
    }
    let mut jit = jitter.max(1e-9);
    loop {
        if let Some(chol) = cholesky(&cov, len, jit) {
            return Gaussian { mean: mean.iter().map(|&m| m as f32).collect(), chol };
        }
        jit *= 10.0;
    }
}

/// Lower Cholesky factor of `cov + jitter I` (lower triangle of `cov` used), if positive definite.
fn cholesky(cov: &[f64], n: usize, jitter: f64) -> Option<Vec<f64>> {
    let mut l = vec![0.0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = cov[i * n + j] + if i == j { jitter } else { 0.0 };
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    Some(l)
}

impl Planner for Cem {
    fn plan(
        &self,
        evaluator: &dyn Evaluator,
        requests: &[PlanRequest<'_>],
    ) -> Result<Vec<Plan>, EvalError> {
        // Checked here too: the device path does not go through `optimize`.
        self.config.check().map_err(EvalError::Invalid)?;
        let device = DevicePlanner::Cem(&self.config);
        plan_integrated(evaluator, requests, device, |p, o| self.optimize(p, o))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_reconstructs_the_matrix() {
        let a = [4.0, 0.0, 2.0, 3.0];
        let l = cholesky(&a, 2, 0.0).expect("positive definite");
        assert!(
            (l[0] - 2.0).abs() < 1e-12
                && (l[2] - 1.0).abs() < 1e-12
                && (l[3] - 2f64.sqrt()).abs() < 1e-12
        );
        assert!(cholesky(&[-1.0], 1, 0.0).is_none());
    }

    /// The elites' mean, covariance and Cholesky factor of a realistic plan (H = 10, two action
    /// values: 20 x 20) against nalgebra's.
    #[test]
    fn fit_agrees_with_nalgebra_on_a_20_by_20_covariance() {
        use nalgebra::{DMatrix, DVector};
        let (len, k) = (20, 400);
        let mut rng = 12345u64;
        let mut next = || {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((rng >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        // Correlated samples: a random mixing of independent noise, as smoothed sequences are.
        let mix: Vec<f64> = (0..len * len).map(|_| next()).collect();
        let samples: Vec<f32> = (0..k)
            .flat_map(|_| {
                let z: Vec<f64> = (0..len).map(|_| next()).collect();
                (0..len)
                    .map(|a| (0..len).map(|b| mix[a * len + b] * z[b]).sum::<f64>() as f32)
                    .collect::<Vec<f32>>()
            })
            .collect();
        let elites: Vec<usize> = (0..k).step_by(3).collect();
        let jitter = 1e-3;
        let g = fit(&samples, len, &elites, jitter);

        let x = DMatrix::from_fn(elites.len(), len, |r, c| samples[elites[r] * len + c] as f64);
        let mean = DVector::from_fn(len, |c, _| x.column(c).mean());
        let centred = DMatrix::from_fn(elites.len(), len, |r, c| x[(r, c)] - mean[c]);
        let cov = centred.transpose() * &centred / elites.len() as f64
            + DMatrix::identity(len, len) * jitter;
        let l = cov.clone().cholesky().expect("positive definite").l();
        for c in 0..len {
            assert!((g.mean[c] as f64 - mean[c]).abs() < 1e-6, "mean[{c}]");
            for r in 0..len {
                let ours = if c <= r { g.chol[r * len + c] } else { 0.0 };
                assert!(
                    (ours - l[(r, c)]).abs() < 1e-9 * (1.0 + l[(r, c)].abs()),
                    "L[{r}][{c}]: {ours} vs nalgebra {}",
                    l[(r, c)]
                );
            }
        }
        // L L^T gives the covariance back.
        let ll = &l * l.transpose();
        assert!((ll - cov).abs().max() < 1e-12);
    }
}
