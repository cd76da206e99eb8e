//! An experiment for `hint-bench navigate --zoom S`: **a zoomed second view**, for range. The
//! perception model judges paths well for the first few steps and poorly at the far end of
//! its horizon (AUC 0.97 at steps 1-5, 0.87 at step 10): obstacles 3-4 m ahead are small in a
//! 54 x 96 image. For a pinhole camera with no pitch, magnifying the image `S` times about its
//! centre gives exactly the image the same camera would take of the world squeezed `S` times
//! along the optical axis (a point at lateral `x`, depth `y`, height `z` moves to `x, y / S,
//! z`): the same obstacles, nearer. [`ZoomEvaluator`] encodes each image a second time zoomed,
//! judges every sampled path a second time on it with the path squeezed the same way (forward
//! offsets divided by `S`, headings bent to match), and takes each step's larger probability.
//! The far steps of a path become near steps of the squeezed one, where the model is reliable.
//! Not served: decided on dev worlds first.

use std::sync::Arc;

use hint_engine::eval::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, Samples,
};
use hint_engine::reward::Reward;

use crate::oracle::rescore;

/// Wraps an evaluator with a zoomed second view (module docs).
pub struct ZoomEvaluator {
    inner: Arc<dyn Evaluator>,
    factor: f32,
    from: usize,
}

impl ZoomEvaluator {
    /// The zoomed view `factor` (> 1) times magnified, on top of `inner`, judging the steps
    /// from `from` (0-based) on.
    pub fn new(inner: Arc<dyn Evaluator>, factor: f32, from: usize) -> Self {
        Self { inner, factor, from }
    }
}

/// `image` (`rows x cols x 3`, row-major) magnified `factor` times about its centre, bilinear.
pub fn zoom_image(image: &[u8], [rows, cols]: [usize; 2], factor: f32) -> Vec<u8> {
    let mut out = vec![0u8; image.len()];
    // Pixel centres in normalised coordinates (-1..1); output t samples input t / factor.
    let source = |i: usize, n: usize| {
        let t = ((i as f32 + 0.5) / n as f32 * 2.0 - 1.0) / factor;
        let p = (t + 1.0) * 0.5 * n as f32 - 0.5;
        let p = p.clamp(0.0, (n - 1) as f32);
        let i0 = p.floor() as usize;
        (i0, (i0 + 1).min(n - 1), p - i0 as f32)
    };
    for r in 0..rows {
        let (r0, r1, fr) = source(r, rows);
        for c in 0..cols {
            let (c0, c1, fc) = source(c, cols);
            for ch in 0..3 {
                let px = |rr: usize, cc: usize| image[(rr * cols + cc) * 3 + ch] as f32;
                let top = px(r0, c0) * (1.0 - fc) + px(r0, c1) * fc;
                let bottom = px(r1, c0) * (1.0 - fc) + px(r1, c1) * fc;
                out[(r * cols + c) * 3 + ch] = (top * (1.0 - fr) + bottom * fr).round() as u8;
            }
        }
    }
    out
}

/// Pose changes `[K][H][3]` (x left, y forward, unwrapped yaw) in the world squeezed `factor`
/// times along the forward axis: `y / factor`, and each heading `(-sin, cos)` squeezed the same
/// way, kept continuous along each sequence.
pub fn squeeze_poses(dp: &[f32], h: usize, factor: f32) -> Vec<f32> {
    let mut out = dp.to_vec();
    for seq in out.chunks_mut(h * 3) {
        let mut prev = 0.0f32;
        for p in seq.chunks_mut(3) {
            let yaw = p[2];
            let mut q = yaw.sin().atan2(yaw.cos() / factor);
            // The unwrapped branch nearest the previous step's heading.
            let tau = std::f32::consts::TAU;
            q += ((prev - q) / tau).round() * tau;
            p[1] /= factor;
            p[2] = q;
            prev = q;
        }
    }
    out
}

impl Evaluator for ZoomEvaluator {
    fn backend(&self) -> String {
        format!("{} (zoom {} from step {})", self.inner.backend(), self.factor, self.from)
    }

    fn perception(&self) -> &PackedPerception {
        self.inner.perception()
    }

    fn embedding_len(&self) -> usize {
        2 * self.inner.embedding_len()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        let plain = self.inner.encode(images)?;
        let hw = self.inner.perception().image_hw;
        let zoomed: Vec<(Vec<u8>, Option<Vec<u8>>)> = images
            .iter()
            .map(|im| {
                (
                    zoom_image(im.current, hw, self.factor),
                    im.previous.map(|p| zoom_image(p, hw, self.factor)),
                )
            })
            .collect();
        let inputs: Vec<ImageInput<'_>> =
            zoomed.iter().map(|(c, p)| ImageInput { current: c, previous: p.as_deref() }).collect();
        let far = self.inner.encode(&inputs)?;
        Ok(plain
            .into_iter()
            .zip(far)
            .map(|(mut a, b)| {
                a.extend(b);
                a
            })
            .collect())
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        let n = self.inner.embedding_len();
        for r in batch {
            if r.embedding.len() != 2 * n {
                return Err(EvalError::Invalid(format!(
                    "embedding has {} values, expected {} (the zoom view's two embeddings)",
                    r.embedding.len(),
                    2 * n
                )));
            }
        }
        let plain: Vec<EvalRequest<'_>> =
            batch.iter().map(|r| EvalRequest { embedding: &r.embedding[..n], ..*r }).collect();
        self.inner.evaluate(&plain, out)?;
        let h = self.inner.perception().horizon;
        let only_collision = Reward { collision: 1.0, ..Reward::default() };
        for (r, o) in batch.iter().zip(out.iter_mut()) {
            if !r.reward.needs_perception() {
                continue;
            }
            let squeezed = squeeze_poses(&o.pose_changes, h, self.factor);
            let req = EvalRequest {
                embedding: &r.embedding[n..],
                samples: Samples::PoseChanges(&squeezed),
                reward: &only_collision,
                ..*r
            };
            let mut seen = [EvalOutput::default()];
            self.inner.evaluate(&[req], &mut seen)?;
            for (j, (c, s)) in o.collision.iter_mut().zip(&seen[0].collision).enumerate() {
                if j % h >= self.from {
                    *c = c.max(*s);
                }
            }
            let actions = match r.samples {
                Samples::Actions(a) => a,
                Samples::PoseChanges(_) => &[],
            };
            rescore(r.reward, actions, &o.pose_changes, &o.collision, h, &mut o.reward);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_zoom_of_one_is_the_image_and_the_centre_stays() {
        let hw = [6, 8];
        let im: Vec<u8> = (0..6 * 8 * 3).map(|i| (i * 7 % 251) as u8).collect();
        assert_eq!(zoom_image(&im, hw, 1.0), im);
        // A 2x zoom of a left-dark, right-bright image keeps the edge in the middle and widens
        // the ramp.
        let ramp: Vec<u8> = (0..6 * 8 * 3).map(|i| ((i / 3) % 8 * 30) as u8).collect();
        let z = zoom_image(&ramp, hw, 2.0);
        let row: Vec<u8> = (0..8).map(|c| z[c * 3]).collect();
        assert!(row.windows(2).all(|w| w[0] <= w[1]), "{row:?}");
        assert!(row[0] > ramp[0] && row[7] < ramp[7 * 3], "{row:?}");
    }

    #[test]
    fn squeezing_divides_forward_offsets_and_bends_headings_to_match() {
        let f = 2.0;
        // Straight ahead: only y changes.
        let s = squeeze_poses(&[0.0, 2.0, 0.0, 0.5, 4.0, 0.0], 2, f);
        assert_eq!(s, vec![0.0, 1.0, 0.0, 0.5, 2.0, 0.0]);
        // 45 degrees to the right becomes steeper (the forward part halves): atan(2).
        let s = squeeze_poses(&[0.0, 0.0, std::f32::consts::FRAC_PI_4], 1, f);
        assert!((s[2] - 2.0f32.atan()).abs() < 1e-5, "{s:?}");
        // A full loop stays unwrapped and ends a full turn round.
        let loop_: Vec<f32> =
            (1..=8).flat_map(|i| [0.0, 0.0, i as f32 * std::f32::consts::TAU / 8.0]).collect();
        let s = squeeze_poses(&loop_, 8, f);
        let yaws: Vec<f32> = s.chunks(3).map(|p| p[2]).collect();
        assert!(yaws.windows(2).all(|w| w[1] > w[0]), "{yaws:?}");
        assert!((yaws[7] - std::f32::consts::TAU).abs() < 1e-4, "{yaws:?}");
        // Sideways headings (90 degrees) do not change.
        assert!((yaws[1] - std::f32::consts::FRAC_PI_2).abs() < 1e-5, "{yaws:?}");
    }
}
