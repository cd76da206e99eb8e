//! Training data: datasets split into train and validation windows, and batches drawn with the
//! paper's rebalancing (collision windows 50:50, sources in set ratios).
//!
//! The split is by episode (every tenth episode is held out), so validation windows never share
//! an episode with training windows.

use std::path::Path;

use anyhow::{Context, Result, bail};
use rand::RngExt;

use hint_sim::dataset::Dataset;

/// `data` with each capture directory (`hint-server --capture`) replaced by its robots'
/// datasets, one per robot folder, in name order; other paths stay as they are.
///
/// # Errors
/// A capture directory that cannot be listed, or that holds no shards yet.
pub fn expand_captures(data: &[std::path::PathBuf]) -> Result<Vec<std::path::PathBuf>> {
    let mut out = Vec::with_capacity(data.len());
    for d in data {
        match hint_sim::dataset::capture::robot_datasets(d)? {
            Some(robots) if robots.is_empty() => {
                bail!("{}: a capture directory with no shards written yet", d.display())
            }
            Some(robots) => {
                eprintln!(
                    "{}: capture directory, one dataset per robot: {}",
                    d.display(),
                    robots
                        .iter()
                        .filter_map(|r| r.file_name().map(|n| n.to_string_lossy().into_owned()))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                out.extend(robots);
            }
            None => out.push(d.clone()),
        }
    }
    Ok(out)
}

/// Every `HOLDOUT`-th episode is validation data.
pub const HOLDOUT: u32 = 10;

/// One dataset with its windows split for training.
pub struct Source {
    /// `robot-env` (or the directory name for logs with the same pair twice).
    pub name: String,
    /// The loaded data.
    pub data: Dataset,
    /// Training window starts that hold a collision within the horizon.
    pub train_collision: Vec<usize>,
    /// Training window starts that do not.
    pub train_free: Vec<usize>,
    /// Validation window starts.
    pub val: Vec<usize>,
}

impl Source {
    /// Loads `dir` and splits its windows for horizon `horizon`. Training needs held-out
    /// windows too ([`Source::require_holdout`]); evaluation does not.
    ///
    /// # Errors
    /// When the dataset does not load, or has no training windows.
    pub fn load(dir: &Path, horizon: usize) -> Result<Self> {
        let data =
            Dataset::load(dir).with_context(|| format!("loading dataset {}", dir.display()))?;
        let name = format!("{}-{}", data.meta().robot, data.meta().env);
        let mut s = Source {
            name,
            train_collision: Vec::new(),
            train_free: Vec::new(),
            val: Vec::new(),
            data,
        };
        for t in s.data.window_starts() {
            if s.data.episodes[t] % HOLDOUT == HOLDOUT - 1 {
                s.val.push(t);
            } else if s.data.window_has_collision(t, horizon) {
                s.train_collision.push(t);
            } else {
                s.train_free.push(t);
            }
        }
        if s.train_collision.is_empty() && s.train_free.is_empty() {
            bail!("{}: no training windows (is the dataset too short?)", dir.display());
        }
        Ok(s)
    }

    /// Fails unless the held-out split has windows (it needs at least [`HOLDOUT`] episodes).
    ///
    /// # Errors
    /// Naming the dataset.
    pub fn require_holdout(&self) -> Result<()> {
        if self.val.is_empty() {
            bail!(
                "{}: no held-out windows: a dataset for training needs at least {HOLDOUT} episodes",
                self.data.dir.display()
            );
        }
        Ok(())
    }

    /// Number of training windows.
    pub fn train_len(&self) -> usize {
        self.train_collision.len() + self.train_free.len()
    }

    /// A training window start; with probability `collision_fraction` one that holds a
    /// collision (when there are any).
    pub fn sample_train(&self, collision_fraction: f32, rng: &mut impl rand::Rng) -> usize {
        let want_collision = rng.random::<f32>() < collision_fraction;
        let pool =
            match (want_collision, self.train_collision.is_empty(), self.train_free.is_empty()) {
                (true, false, _) | (false, false, true) => &self.train_collision,
                _ => &self.train_free,
            };
        pool[rng.random_range(0..pool.len())]
    }
}

/// Chooses sources in proportion to `ratios` (equal when `None`).
pub struct SourceSampler {
    cumulative: Vec<f32>,
}

impl SourceSampler {
    /// A sampler for `n` sources.
    ///
    /// # Errors
    /// When the ratios do not match the sources or are not positive.
    pub fn new(n: usize, ratios: Option<&[f32]>) -> Result<Self> {
        let r: Vec<f32> = match ratios {
            None => vec![1.0; n],
            Some(r) if r.len() == n => r.to_vec(),
            Some(r) => bail!("--env-ratio has {} values for {n} datasets", r.len()),
        };
        if r.iter().any(|v| !(v.is_finite() && *v >= 0.0)) || r.iter().sum::<f32>() <= 0.0 {
            bail!("--env-ratio values must be non-negative with a positive sum, got {r:?}");
        }
        let total: f32 = r.iter().sum();
        let mut acc = 0.0;
        Ok(Self {
            cumulative: r
                .iter()
                .map(|v| {
                    acc += v / total;
                    acc
                })
                .collect(),
        })
    }

    /// Index of the next source.
    pub fn sample(&self, rng: &mut impl rand::Rng) -> usize {
        let u: f32 = rng.random();
        self.cumulative.iter().position(|&c| u < c).unwrap_or(self.cumulative.len() - 1)
    }
}

/// Per-component standard deviation of valid pose changes over some training windows, used
/// as the models' `pose_scale` / `output_scale` (floored so no component divides by ~0).
pub fn pose_change_std(sources: &[Source], horizon: usize, per_source: usize) -> [f32; 3] {
    let mut sum = [0.0f64; 3];
    let mut sq = [0.0f64; 3];
    let mut n = 0.0f64;
    for s in sources {
        let starts: Vec<usize> = s.train_free.iter().chain(&s.train_collision).copied().collect();
        let step = (starts.len() / per_source.max(1)).max(1);
        for &t in starts.iter().step_by(step) {
            let w = s.data.window(t, horizon);
            for h in 0..horizon {
                if w.mask[h] > 0.0 {
                    for k in 0..3 {
                        let v = w.pose_changes[h * 3 + k] as f64;
                        sum[k] += v;
                        sq[k] += v * v;
                    }
                    n += 1.0;
                }
            }
        }
    }
    std::array::from_fn(|k| {
        let mean = sum[k] / n.max(1.0);
        ((sq[k] / n.max(1.0) - mean * mean).max(0.0).sqrt() as f32).max(0.05)
    })
}
