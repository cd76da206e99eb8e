//! Evaluation metrics: collision accuracy and ROC AUC over masked per-step predictions, and
//! per-step pose RMSE.

use serde::{Deserialize, Serialize};

/// Area under the ROC curve of `scores` for binary `labels` (Mann-Whitney U, ties counted
/// half). `None` when one class is absent.
pub fn roc_auc(scores: &[f32], labels: &[bool]) -> Option<f64> {
    assert_eq!(scores.len(), labels.len());
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let (mut rank_sum, mut pos) = (0.0f64, 0u64);
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && scores[idx[j + 1]] == scores[idx[i]] {
            j += 1;
        }
        let avg_rank = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            if labels[k] {
                rank_sum += avg_rank;
                pos += 1;
            }
        }
        i = j + 1;
    }
    let neg = labels.len() as u64 - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    let (p, n) = (pos as f64, neg as f64);
    Some((rank_sum - p * (p + 1.0) / 2.0) / (p * n))
}

/// Collision metrics of one data set.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CollisionMetrics {
    /// Fraction of masked steps where `P(collision) > 0.5` matches the label.
    pub collision_accuracy: f64,
    /// ROC AUC of `P(collision)`; `None` when the data has one class only.
    pub collision_auc: Option<f64>,
    /// Masked steps evaluated.
    pub steps: usize,
    /// Of which labelled collided.
    pub positives: usize,
    /// Mean masked sigmoid cross-entropy.
    pub loss: f64,
    /// ROC AUC of `P(collision by step h)` among the windows still driving at step `h`
    /// (positives: the first collision is at `h`), per horizon step: how far ahead the model
    /// sees. Empty when the steps were not given ([`CollisionMetrics::compute`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub auc_by_step: Vec<Option<f64>>,
}

impl CollisionMetrics {
    /// Metrics of probabilities `probs` against `labels` (only masked-in steps are passed).
    pub fn compute(probs: &[f32], labels: &[bool]) -> Self {
        let correct = probs.iter().zip(labels).filter(|(p, l)| (**p > 0.5) == **l).count();
        let loss = probs
            .iter()
            .zip(labels)
            .map(|(&p, &l)| {
                let p = (p as f64).clamp(1e-7, 1.0 - 1e-7);
                if l { -p.ln() } else { -(1.0 - p).ln() }
            })
            .sum::<f64>();
        let n = probs.len().max(1) as f64;
        Self {
            collision_accuracy: correct as f64 / n,
            collision_auc: roc_auc(probs, labels),
            steps: probs.len(),
            positives: labels.iter().filter(|l| **l).count(),
            loss: loss / n,
            auc_by_step: Vec::new(),
        }
    }

    /// [`CollisionMetrics::compute`] plus [`CollisionMetrics::auc_by_step`]: `steps[i]` is the
    /// horizon step (0-based, below `horizon`) of `probs[i]`.
    pub fn compute_by_step(
        probs: &[f32],
        labels: &[bool],
        steps: &[usize],
        horizon: usize,
    ) -> Self {
        let mut m = Self::compute(probs, labels);
        let mut by_step = vec![(Vec::new(), Vec::new()); horizon];
        for ((&p, &l), &s) in probs.iter().zip(labels).zip(steps) {
            by_step[s].0.push(p);
            by_step[s].1.push(l);
        }
        m.auc_by_step = by_step.iter().map(|(p, l)| roc_auc(p, l)).collect();
        m
    }
}

/// Pose error of a dynamics model per horizon step.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseMetrics {
    /// RMSE of the position (metres) per horizon step.
    pub pose_rmse: Vec<f64>,
    /// RMSE of the yaw (radians) per horizon step.
    pub yaw_rmse: Vec<f64>,
    /// Mean of the squared error over x, y, yaw and all steps (metres^2 and rad^2 mixed).
    pub mse: f64,
    /// The training loss on these windows: squared errors divided by the model's output scale.
    pub loss: f64,
    /// Windows evaluated.
    pub windows: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_of_perfect_random_and_inverted_scores() {
        let labels = [false, false, true, true];
        assert_eq!(roc_auc(&[0.1, 0.2, 0.8, 0.9], &labels), Some(1.0));
        assert_eq!(roc_auc(&[0.9, 0.8, 0.2, 0.1], &labels), Some(0.0));
        assert_eq!(roc_auc(&[0.5; 4], &labels), Some(0.5));
        assert_eq!(roc_auc(&[0.1, 0.6, 0.4, 0.9], &labels), Some(0.75));
        assert_eq!(roc_auc(&[0.1, 0.2], &[true, true]), None);
    }

    #[test]
    fn accuracy_counts_threshold_matches() {
        let m = CollisionMetrics::compute(&[0.9, 0.1, 0.6, 0.4], &[true, false, false, false]);
        assert!((m.collision_accuracy - 0.75).abs() < 1e-12);
        assert_eq!((m.steps, m.positives), (4, 1));
    }

    #[test]
    fn auc_by_step_ranks_within_each_step() {
        // Step 0 ranks perfectly; step 1 inverted; step 2 has no positive.
        let probs = [0.9, 0.1, 0.2, 0.8, 0.5];
        let labels = [true, false, true, false, false];
        let m = CollisionMetrics::compute_by_step(&probs, &labels, &[0, 0, 1, 1, 2], 3);
        assert_eq!(m.auc_by_step, [Some(1.0), Some(0.0), None]);
        assert_eq!(m.collision_auc, roc_auc(&probs, &labels));
    }
}
