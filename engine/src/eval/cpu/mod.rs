//! [`CpuEvaluator`]: the evaluator that runs everywhere. Images are encoded once per request (in
//! parallel across requests); the samples of every request are cut into blocks of
//! [`rollout::BLOCK`] and the blocks of the whole batch are spread over the cores with rayon,
//! each block running the fused dynamics -> perception head -> reward kernel in its thread's
//! reusable buffers.

pub mod encode;
pub mod gemm;
pub mod math;
pub mod rollout;

use std::sync::Arc;

use rayon::prelude::*;

use super::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, check_request,
};
use encode::{EncodeScratch, encode_image};
use rollout::{BLOCK, BlockJob, Scratch, run_block};

/// The fused CPU evaluator (see the module docs).
#[derive(Clone, Debug)]
pub struct CpuEvaluator {
    perception: Arc<PackedPerception>,
}

impl CpuEvaluator {
    /// An evaluator for `perception`; dynamics models come with each request.
    pub fn new(perception: Arc<PackedPerception>) -> Self {
        Self { perception }
    }
}

impl Evaluator for CpuEvaluator {
    fn backend(&self) -> String {
        "cpu".into()
    }

    fn perception(&self) -> &PackedPerception {
        &self.perception
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        let p = &*self.perception;
        let frame = p.frame_bytes();
        super::check_images(p, images)?;
        Ok(images
            .par_iter()
            .map_init(
                || (EncodeScratch::default(), Vec::new()),
                |(scratch, stacked), im| {
                    let bytes: &[u8] = match (p.in_channels == 6, im.previous) {
                        (true, Some(prev)) => {
                            stacked.resize(2 * frame, 0);
                            hint_format::image::stack_frames(im.current, prev, stacked);
                            stacked
                        }
                        _ => im.current,
                    };
                    let mut out = Vec::with_capacity(p.embedding_len());
                    encode_image(p, bytes, scratch, &mut out);
                    out
                },
            )
            .collect())
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        let p = &*self.perception;
        super::check_outputs(batch, out)?;
        let h = p.horizon;
        let mut jobs = Vec::new();
        for (i, (r, o)) in batch.iter().zip(out.iter_mut()).enumerate() {
            let k = check_request(p, r).map_err(|e| match e {
                EvalError::Invalid(m) => EvalError::Invalid(format!("request {i}: {m}")),
                other => other,
            })?;
            o.resize(k, h);
            let blocks = o
                .pose_changes
                .chunks_mut(BLOCK * h * 3)
                .zip(o.collision.chunks_mut(BLOCK * h))
                .zip(o.reward.chunks_mut(BLOCK))
                .enumerate();
            for (b, ((pose_changes, collision), reward)) in blocks {
                jobs.push((r, b * BLOCK, pose_changes, collision, reward));
            }
        }
        jobs.into_par_iter().for_each_init(
            Scratch::default,
            |scratch, (request, start, pose_changes, collision, reward)| {
                run_block(BlockJob {
                    perception: p,
                    request,
                    start,
                    pose_changes,
                    collision,
                    reward,
                    scratch,
                });
            },
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    //! The fused evaluator against burn's forward pass of the same models.
    use super::*;
    use crate::eval::{PackedDynamics, Samples};
    use crate::reward::Reward;
    use burn::prelude::*;
    use burn::tensor::activation::sigmoid;
    use hint_models::dynamics::{DynamicsConfig, DynamicsModel};
    use hint_models::perception::{PerceptionConfig, PerceptionModel, images_to_chw};
    use hint_models::repo::ModelRepository;
    use hint_models::weights::{TensorMap, dynamics_tensors, perception_tensors, values};
    use rand::{RngExt, SeedableRng};
    use rand_pcg::Pcg64;

    fn map(tensors: Vec<hint_format::weights::NamedTensor>) -> TensorMap {
        tensors.into_iter().map(|t| (t.name.clone(), t)).collect()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    /// Burn's encoder and head against the CPU evaluator on seeded images and actions.
    fn compare(
        pc: &PerceptionConfig,
        pm: &PerceptionModel,
        ptensors: &TensorMap,
        dc: &DynamicsConfig,
        dm: &DynamicsModel,
        dtensors: &TensorMap,
        k: usize,
        tol: f32,
    ) {
        let device = Device::flex();
        let packed = Arc::new(PackedPerception::pack("p", pc, ptensors).expect("packs"));
        let dyn_packed = PackedDynamics::pack("d", dc, dtensors).expect("packs");
        let eval = CpuEvaluator::new(packed);
        let mut rng = Pcg64::seed_from_u64(3);
        let frame = pc.frame_bytes();
        let img: Vec<u8> = (0..frame).map(|_| rng.random_range(0..=255u8)).collect();
        let prev: Vec<u8> = (0..frame).map(|_| rng.random_range(0..=255u8)).collect();
        let input =
            ImageInput { current: &img, previous: pc.stack_previous.then_some(prev.as_slice()) };
        let emb = eval.encode(&[input]).expect("encodes").remove(0);

        let frames: Vec<&[u8]> = if pc.stack_previous { vec![&img, &prev] } else { vec![&img] };
        let mut chw = Vec::new();
        images_to_chw(&frames, pc.image_hw, pc.in_channels(), &mut chw);
        let images = Tensor::<4>::from_data(
            TensorData::new(chw, [1, pc.in_channels(), pc.image_hw[0], pc.image_hw[1]]),
            &device,
        );
        let burn_emb = values(pm.encoder.forward(images));
        let d_emb = max_diff(&emb, &burn_emb);
        assert!(d_emb < tol, "embedding differs by {d_emb}");

        let h = pc.horizon;
        let (sd, ad) = (dc.state_dim, dc.action_dim);
        let state: Vec<f32> = (0..sd).map(|_| rng.random_range(-1.0..1.0f32)).collect();
        let actions: Vec<f32> = (0..k * h * ad)
            .map(|i| {
                let j = i % ad;
                rng.random_range(dc.action_low[j]..dc.action_high[j])
            })
            .collect();
        let reward = Reward::default();
        let req = EvalRequest {
            embedding: &burn_emb,
            dynamics: &dyn_packed,
            state: &state,
            samples: Samples::Actions(&actions),
            reward: &reward,
        };
        let mut out = vec![EvalOutput::default()];
        eval.evaluate(&[req], &mut out).expect("evaluates");

        let st = Tensor::<2>::from_data(TensorData::new(state.repeat(k), [k, sd]), &device);
        let at = Tensor::<3>::from_data(TensorData::new(actions.clone(), [k, h, ad]), &device);
        let dp = dm.forward(st, at); // [K, H, 3]
        let burn_dp = values(dp.clone());
        let d_dp = max_diff(&out[0].pose_changes, &burn_dp);
        assert!(d_dp < tol, "pose changes differ by {d_dp}");

        let scale = Tensor::<1>::from_data(TensorData::new(pc.pose_scale.to_vec(), [3]), &device)
            .reshape([1, 1, 3]);
        let init = Tensor::<2>::from_data(
            TensorData::new(burn_emb.repeat(k), [k, burn_emb.len()]),
            &device,
        );
        let probs = values(sigmoid(pm.head.forward(init, dp / scale)));
        let d_p = max_diff(&out[0].collision, &probs);
        assert!(d_p < tol, "collision probabilities differ by {d_p}");
        let want: Vec<f32> = probs.chunks(h).map(|c| -c.iter().sum::<f32>()).collect();
        let d_r = max_diff(&out[0].reward, &want);
        assert!(d_r < tol * h as f32, "rewards differ by {d_r}");
    }

    #[test]
    fn matches_burn_on_the_shipped_models() {
        let repo = ModelRepository::load(&crate::models::default_repository(), &Device::flex())
            .expect("shipped repository loads");
        let p = &repo.perception;
        for robot in ["car-lag", "jackal"] {
            let d = &repo.dynamics[robot];
            // 300 samples: two full blocks and a partial one.
            compare(&p.config, &p.model, &p.tensors, &d.config, &d.model, &d.tensors, 300, 2e-4);
        }
    }

    #[test]
    fn matches_burn_with_stacked_frames_and_other_widths() {
        let device = Device::flex();
        let pc = PerceptionConfig::new()
            .with_stack_previous(true)
            .with_horizon(4)
            .with_pose_embed(vec![8, 12, 6])
            .with_pose_scale([0.5, 2.0, 0.7]);
        let pm = PerceptionModel::init(&pc, &device);
        let dc = DynamicsConfig::new(4, 0, 1, vec![-2.0], vec![1.0])
            .with_hidden(vec![32])
            .with_output_scale([0.3, 1.5, 0.8]);
        let dm = DynamicsModel::init(&dc, &device);
        compare(
            &pc,
            &pm,
            &map(perception_tensors(&pm)),
            &dc,
            &dm,
            &map(dynamics_tensors(&dm)),
            130,
            1e-4,
        );
        let pc1 = PerceptionConfig::new()
            .with_horizon(3)
            .with_pose_embed(vec![16])
            .with_image_hw([40, 72]);
        let pm1 = PerceptionModel::init(&pc1, &device);
        let dc1 = DynamicsConfig::new(3, 2, 2, vec![0.0, -1.0], vec![1.0, 1.0])
            .with_state_scale(vec![0.5, 2.0]);
        let dm1 = DynamicsModel::init(&dc1, &device);
        compare(
            &pc1,
            &pm1,
            &map(perception_tensors(&pm1)),
            &dc1,
            &dm1,
            &map(dynamics_tensors(&dm1)),
            5,
            1e-4,
        );
    }

    #[test]
    fn refuses_requests_that_do_not_fit() {
        let device = Device::flex();
        let pc = PerceptionConfig::new().with_horizon(2);
        let pm = PerceptionModel::init(&pc, &device);
        let dc = DynamicsConfig::new(2, 1, 1, vec![-1.0], vec![1.0]).with_state_scale(vec![1.0]);
        let dm = DynamicsModel::init(&dc, &device);
        let eval = CpuEvaluator::new(Arc::new(
            PackedPerception::pack("p", &pc, &map(perception_tensors(&pm))).unwrap(),
        ));
        let d = PackedDynamics::pack("d", &dc, &map(dynamics_tensors(&dm))).unwrap();
        let emb = vec![0.0; 128];
        let reward = Reward::default();
        let actions = vec![0.0; 6];
        let mut out = vec![EvalOutput::default()];
        let bad_state = EvalRequest {
            embedding: &emb,
            dynamics: &d,
            state: &[],
            samples: Samples::Actions(&actions),
            reward: &reward,
        };
        let e = eval.evaluate(&[bad_state], &mut out).unwrap_err().to_string();
        assert!(e.contains("state has 0 values"), "{e}");
        let odd = [0.0; 5];
        let bad_len = EvalRequest { state: &[0.0], samples: Samples::Actions(&odd), ..bad_state };
        let e = eval.evaluate(&[bad_len], &mut out).unwrap_err().to_string();
        assert!(e.contains("samples have 5 values"), "{e}");
        let e = eval
            .encode(&[ImageInput { current: &[0; 10], previous: None }])
            .unwrap_err()
            .to_string();
        assert!(e.contains("image 0 has 10 bytes"), "{e}");
    }
}
