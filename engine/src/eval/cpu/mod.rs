//! [`CpuEvaluator`]: the evaluator that runs everywhere. Images are encoded once per request (in
//! parallel across requests); the samples of every request are cut into blocks of
//! [`rollout::BLOCK`] and the blocks of the whole batch are spread over the cores with rayon,
//! each block running the fused dynamics -> perception head -> reward kernel in its thread's
//! reusable buffers.
//!
//! [`Precision`] picks the arithmetic of the rollout's matrix products (dynamics MLP, LSTM
//! gates, output layer): float32 (the reference, equal to burn's forward pass) or bf16 weights
//! and activations with float32 sums ([`bf16`]: AMX tiles or `vdpbf16ps`), on CPUs with
//! `avx512_bf16`. The image encoder and all element-wise work stay float32.
//!
//! [`CpuEvaluator::with_views`] turns on test-time **views** ([`super::views`]): each image is
//! also encoded mirrored and/or zoomed, each sample's pose changes are transformed to match, and
//! the collision probability of a step is the largest of the views' heads' among those the
//! request names ([`EvalRequest::views`]; the head is not run for the others). The head's work
//! grows with the number of views. Served by default (`hint-server --ensemble`,
//! [`super::device::Ensemble`]); the GPU evaluator has the same views in its shaders.

pub mod bf16;
pub mod cell;
pub mod encode;
pub mod gemm;
pub mod math;
pub mod profile;
pub mod rollout;

use std::sync::Arc;

use rayon::prelude::*;

use super::views::Views;
use super::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedDynamics, PackedPerception,
    check_request,
};
use encode::{EncodeScratch, encode_image};
use rollout::{BLOCK, BlockJob, HeadBf16, ImageGates, Scratch, StatesJob, run_block};

/// Arithmetic of the rollout's matrix products (`--precision`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Precision {
    /// bf16 where it was measured faster with the quality held (docs/RESULTS.md section 5):
    /// CPUs with AMX, and AMD's with `avx512_bf16`; float32 elsewhere (on Sapphire Rapids
    /// `vdpbf16ps` alone issues at a quarter of the rate of a float32 FMA and is slower).
    #[default]
    Auto,
    /// float32 throughout: the reference, equal to burn's forward pass.
    Fp32,
    /// bf16 weights and activations with float32 sums in the rollout's products (dynamics MLP,
    /// LSTM gates, output layer); needs `avx512_bf16`.
    Bf16,
}

impl Precision {
    /// What `self` means on this CPU: [`Precision::Fp32`] or [`Precision::Bf16`].
    ///
    /// # Errors
    /// `bf16` on a CPU without `avx512_bf16`.
    pub fn resolve(self) -> Result<Precision, String> {
        match self {
            Precision::Fp32 => Ok(Precision::Fp32),
            Precision::Auto if bf16::faster_than_fp32() => Ok(Precision::Bf16),
            Precision::Auto => Ok(Precision::Fp32),
            Precision::Bf16 if bf16::available() => Ok(Precision::Bf16),
            Precision::Bf16 => Err(
                "--precision bf16: this CPU lacks avx512_bf16 (see /proc/cpuinfo); use fp32 or auto"
                    .into(),
            ),
        }
    }

    /// `fp32`, `bf16` or `auto`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Auto => "auto",
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// The fused CPU evaluator (see the module docs).
#[derive(Clone, Debug)]
pub struct CpuEvaluator {
    perception: Arc<PackedPerception>,
    bf16: Option<Arc<HeadBf16>>,
    views: Views,
}

impl CpuEvaluator {
    /// A float32 evaluator for `perception`; dynamics models come with each request.
    pub fn new(perception: Arc<PackedPerception>) -> Self {
        Self { perception, bf16: None, views: Views::ONE }
    }

    /// An evaluator at `precision` (resolved on this CPU; bf16 packs the head's weights now, each
    /// dynamics model's on its first use).
    ///
    /// # Errors
    /// `bf16` on a CPU without `avx512_bf16`.
    pub fn with_precision(
        perception: Arc<PackedPerception>,
        precision: Precision,
    ) -> Result<Self, String> {
        let bf16 = match precision.resolve()? {
            Precision::Bf16 => Some(Arc::new(HeadBf16::pack(&perception))),
            _ => None,
        };
        Ok(Self { perception, bf16, views: Views::ONE })
    }

    /// The same evaluator judging `views` (module docs).
    pub fn with_views(mut self, views: Views) -> Self {
        self.views = views;
        self
    }

    /// The views it judges.
    pub fn views(&self) -> Views {
        self.views
    }

    /// [`Precision::Fp32`] or [`Precision::Bf16`].
    pub fn precision(&self) -> Precision {
        if self.bf16.is_some() { Precision::Bf16 } else { Precision::Fp32 }
    }
}

impl Evaluator for CpuEvaluator {
    fn backend(&self) -> String {
        let name = if self.bf16.is_some() { "cpu-bf16" } else { "cpu" };
        format!("{name}{}", self.views.suffix())
    }

    fn perception(&self) -> &PackedPerception {
        &self.perception
    }

    fn embedding_len(&self) -> usize {
        self.perception.embedding_len() * self.views.count()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        self.encode_judged(images, &vec![Views::ALL; images.len()])
    }

    /// Encodes each image in the views its request is judged in (and as taken), the other
    /// views' parts of the embedding left zero.
    fn encode_judged(
        &self,
        images: &[ImageInput<'_>],
        judged: &[Views],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        let p = &*self.perception;
        super::check_images(p, images)?;
        super::check_judged(images, judged)?;
        let views = self.views.list();
        Ok(images
            .par_iter()
            .zip(judged)
            .map_init(
                || (EncodeScratch::default(), Vec::new(), Vec::new(), Vec::new()),
                |(scratch, stacked, cur, prev), (im, &judged)| {
                    let mut out = Vec::with_capacity(self.embedding_len());
                    let bytes = network_input(p, im.current, im.previous, stacked);
                    encode_image(p, bytes, scratch, &mut out);
                    let [rows, cols] = p.image_hw;
                    for view in views.iter().filter(|v| !v.is_identity()) {
                        if !judged.holds(*view) {
                            out.resize(out.len() + p.embedding_len(), 0.0);
                            continue;
                        }
                        view.frame(im.current, rows, cols, cur);
                        let prev = im.previous.map(|f| {
                            view.frame(f, rows, cols, prev);
                            &prev[..]
                        });
                        let mut e = Vec::with_capacity(p.embedding_len());
                        encode_image(p, network_input(p, cur, prev, stacked), scratch, &mut e);
                        out.extend_from_slice(&e);
                    }
                    out
                },
            )
            .collect())
    }

    /// One batch: blocks of [`BLOCK`] samples over the cores, each sample's state its row's first
    /// values (the default's one request per sample paid a request's overhead per sample).
    fn pose_changes(
        &self,
        dynamics: &PackedDynamics,
        states: &[f32],
        actions: &[f32],
    ) -> Result<Vec<f32>, EvalError> {
        let (k, per) = super::check_states(dynamics, states, actions)?;
        let (h, sd) = (dynamics.horizon, dynamics.state_dim);
        let mut out = vec![0.0; k * h * 3];
        let bf16 = self.bf16.is_some();
        out.par_chunks_mut(BLOCK * h * 3).enumerate().for_each_init(
            Scratch::default,
            |scratch, (b, pose_changes)| {
                let (i, n) = (b * BLOCK, pose_changes.len() / (h * 3));
                rollout::run_states(StatesJob {
                    dynamics,
                    states: &states[i * sd..(i + n) * sd],
                    actions: &actions[i * per..(i + n) * per],
                    pose_changes,
                    scratch,
                    bf16,
                });
            },
        );
        Ok(out)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        let p = &*self.perception;
        super::check_outputs(batch, out)?;
        let h = p.horizon;
        let ks = batch
            .iter()
            .enumerate()
            .map(|(i, r)| {
                check_request(p, self.embedding_len(), r).map_err(|e| match e {
                    EvalError::Invalid(m) => EvalError::Invalid(format!("request {i}: {m}")),
                    other => other,
                })
            })
            .collect::<Result<Vec<usize>, EvalError>>()?;
        let block = block_len(ks.iter().sum(), rayon::current_num_threads());
        let mut jobs = Vec::new();
        for (i, ((r, o), &k)) in batch.iter().zip(out.iter_mut()).zip(&ks).enumerate() {
            o.resize(k, h);
            let blocks = o
                .pose_changes
                .chunks_mut(block * h * 3)
                .zip(o.collision.chunks_mut(block * h))
                .zip(o.reward.chunks_mut(block))
                .enumerate();
            for (b, ((pose_changes, collision), reward)) in blocks {
                jobs.push((i, r, b * block, pose_changes, collision, reward));
            }
        }
        let half = self.bf16.as_deref();
        let views = self.views.list();
        // With attention, each request's image gates, per view that judges (ImageGates).
        let len = p.embedding_len();
        let gates: Vec<Vec<Option<ImageGates>>> = batch
            .par_iter()
            .map(|r| {
                if p.attend.is_none() || !r.reward.needs_perception() {
                    return Vec::new();
                }
                let judges = |v: usize| v == 0 || r.views.holds(views[v]);
                (0..views.len())
                    .map(|v| {
                        let init = &r.embedding[v * len..(v + 1) * len];
                        judges(v).then(|| ImageGates::new(p, half.is_some(), init)).flatten()
                    })
                    .collect()
            })
            .collect();
        jobs.into_par_iter().for_each_init(
            Scratch::default,
            |scratch, (i, request, start, pose_changes, collision, reward)| {
                run_block(BlockJob {
                    perception: p,
                    request,
                    start,
                    pose_changes,
                    collision,
                    reward,
                    scratch,
                    bf16: half,
                    views: &views,
                    gates: &gates[i],
                });
            },
        );
        Ok(())
    }
}

/// Samples per job for a batch of `total` samples on `threads` threads: [`BLOCK`], or fewer (a
/// multiple of 16, at least 16) when the batch has too few samples to give every thread a whole
/// block. A request of 128 samples alone would otherwise run on one core of two (the samples a
/// robot planned in blocks continues past its first block, [`super::blocks`]).
fn block_len(total: usize, threads: usize) -> usize {
    let threads = threads.max(1);
    if total >= threads * BLOCK {
        return BLOCK;
    }
    total.div_ceil(threads).next_multiple_of(16).clamp(16, BLOCK)
}

/// The encoder's input bytes: the current frame, or both frames stacked (in `stacked`) when the
/// model takes two.
fn network_input<'b>(
    p: &PackedPerception,
    current: &'b [u8],
    previous: Option<&'b [u8]>,
    stacked: &'b mut Vec<u8>,
) -> &'b [u8] {
    match (p.in_channels == 6, previous) {
        (true, Some(prev)) => {
            stacked.resize(2 * p.frame_bytes(), 0);
            hint_format::image::stack_frames(current, prev, stacked);
            stacked
        }
        _ => current,
    }
}

#[cfg(test)]
pub(crate) mod tests {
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
            views: Views::ALL,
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
    fn small_batches_are_cut_so_that_every_thread_has_a_block() {
        assert_eq!(block_len(1024, 2), BLOCK, "a served request: whole blocks");
        assert_eq!(block_len(2 * BLOCK, 2), BLOCK);
        assert_eq!(block_len(128, 2), 64, "a request of 128 samples on both cores");
        assert_eq!(block_len(200, 2), 112, "a multiple of 16");
        assert_eq!(block_len(1, 2), 16, "at least 16");
        assert_eq!(block_len(100, 0), 112, "no threads is one");
        // The samples of a small batch come out as they do in whole blocks.
        let repo = ModelRepository::load(&crate::models::default_repository(), &Device::flex())
            .expect("shipped repository loads");
        let p = &repo.perception;
        let d = &repo.dynamics["jackal"];
        compare(&p.config, &p.model, &p.tensors, &d.config, &d.model, &d.tensors, 40, 2e-4);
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

    /// A model with attention whose attention logits are far from uniform (a fresh one starts
    /// at zero): its `head.attend` weights redrawn at a scale that makes the softmax peaked.
    pub(crate) fn attention_model(
        pc: &PerceptionConfig,
        seed: u64,
    ) -> (PerceptionModel, TensorMap) {
        let device = Device::flex();
        let mut tensors = map(perception_tensors(&PerceptionModel::init(pc, &device)));
        let mut rng = Pcg64::seed_from_u64(seed);
        for name in ["head.attend.weight", "head.attend.bias"] {
            let t = tensors.get_mut(name).expect("an attention model has head.attend");
            t.data.iter_mut().for_each(|v| *v = rng.random_range(-3.0..3.0f32));
        }
        let pm = hint_models::weights::perception_from(pc, &tensors, &device).expect("loads");
        (pm, tensors)
    }

    #[test]
    fn matches_burn_with_attention() {
        let device = Device::flex();
        let dc = DynamicsConfig::new(10, 0, 2, vec![0.0, -1.0], vec![1.0, 1.0]);
        let dm = DynamicsModel::init(&dc, &device);
        let dt = map(dynamics_tensors(&dm));
        // The usual two-layer pose branch (attention reads the first layer's output), and one
        // layer (attention reads the scaled pose changes).
        for (pose_embed, seed) in [(vec![16, 16], 1), (vec![16], 2)] {
            let pc = PerceptionConfig::new()
                .with_attention(true)
                .with_pose_embed(pose_embed)
                .with_pose_scale([0.5, 2.0, 0.7]);
            let (pm, pt) = attention_model(&pc, seed);
            let packed = PackedPerception::pack("p", &pc, &pt).expect("packs");
            assert_eq!(packed.embedding_len(), 2 * 64 + 50 * 64);
            compare(&pc, &pm, &pt, &dc, &dm, &dt, 200, 1e-4);
        }
    }

    /// The bf16 evaluator against the float32 one on `p` and the car's dynamics model, over
    /// three seeded images of 300 samples: the largest differences of pose changes, collision
    /// probabilities (and their mean) and rewards, checked against what bf16 may cost.
    fn bf16_stays_near_fp32(p: Arc<PackedPerception>, what: &str) {
        let repo = ModelRepository::load(&crate::models::default_repository(), &Device::flex())
            .expect("shipped repository loads");
        let fp32 = CpuEvaluator::new(p.clone());
        let half = CpuEvaluator {
            perception: p.clone(),
            bf16: Some(Arc::new(HeadBf16::pack(&p))),
            views: Views::ONE,
        };
        assert_eq!(half.backend(), "cpu-bf16");
        let d = &repo.dynamics["car"];
        let dyn_packed = PackedDynamics::pack("d", &d.config, &d.tensors).expect("packs");
        let mut rng = Pcg64::seed_from_u64(9);
        let (h, k) = (p.horizon, 300);
        let mut worst_p = 0.0f32;
        let mut worst_r = 0.0f32;
        let mut mean_p = 0.0f32;
        let mut worst_dp = 0.0f32;
        for _ in 0..3 {
            let img: Vec<u8> = (0..p.frame_bytes()).map(|_| rng.random_range(0..=255u8)).collect();
            let emb =
                fp32.encode(&[ImageInput { current: &img, previous: None }]).unwrap().remove(0);
            let c = &d.config;
            let actions: Vec<f32> = (0..k * h * c.action_dim)
                .map(|i| {
                    rng.random_range(
                        c.action_low[i % c.action_dim]..c.action_high[i % c.action_dim],
                    )
                })
                .collect();
            let state = vec![0.5; c.state_dim];
            let reward = Reward::default();
            let req = EvalRequest {
                views: Views::ALL,
                embedding: &emb,
                dynamics: &dyn_packed,
                state: &state,
                samples: Samples::Actions(&actions),
                reward: &reward,
            };
            let (mut a, mut b) = (vec![EvalOutput::default()], vec![EvalOutput::default()]);
            fp32.evaluate(&[req], &mut a).unwrap();
            half.evaluate(&[req], &mut b).unwrap();
            worst_dp = worst_dp.max(max_diff(&a[0].pose_changes, &b[0].pose_changes));
            worst_p = worst_p.max(max_diff(&a[0].collision, &b[0].collision));
            let n = a[0].collision.len() as f32;
            mean_p +=
                a[0].collision.iter().zip(&b[0].collision).map(|(x, y)| (x - y).abs()).sum::<f32>()
                    / n
                    / 3.0;
            worst_r = worst_r.max(max_diff(&a[0].reward, &b[0].reward));
        }
        eprintln!(
            "{what}: bf16 vs fp32: pose changes differ by at most {worst_dp}; collision \
             probabilities by {mean_p} on average, at most {worst_p}; rewards by at most {worst_r}"
        );
        assert!(worst_dp < 0.02, "pose changes differ by {worst_dp}");
        assert!(mean_p < 0.01, "collision probabilities differ by {mean_p} on average");
        assert!(worst_p < 0.1, "collision probabilities differ by {worst_p}");
        assert!(worst_p > 0.0, "the bf16 head computed exactly the float32 result");
        assert!(worst_r < 0.1 * h as f32, "rewards differ by {worst_r}");
    }

    /// The bf16 evaluator against the float32 one on the shipped models: pose changes,
    /// collision probabilities and rewards close. Runs the AVX-512 BF16
    /// kernel where the CPU has it and the portable loop elsewhere.
    #[test]
    fn bf16_head_stays_near_fp32_on_the_shipped_models() {
        let repo = ModelRepository::load(&crate::models::default_repository(), &Device::flex())
            .expect("shipped repository loads");
        let p = PackedPerception::pack("p", &repo.perception.config, &repo.perception.tensors)
            .expect("packs");
        bf16_stays_near_fp32(Arc::new(p), "shipped");
    }

    /// As above with attention: its LSTM rows for the attended features run in bf16 too.
    #[test]
    fn bf16_head_stays_near_fp32_with_attention() {
        let pc = PerceptionConfig::new().with_attention(true).with_pose_scale([0.8, 0.85, 1.2]);
        let (_, pt) = attention_model(&pc, 4);
        let p = PackedPerception::pack("p", &pc, &pt).expect("packs");
        bf16_stays_near_fp32(Arc::new(p), "attention");
    }

    #[test]
    fn precision_resolves_on_this_cpu() {
        assert_eq!(Precision::Fp32.resolve(), Ok(Precision::Fp32));
        let auto = Precision::Auto.resolve().unwrap();
        let faster = bf16::faster_than_fp32();
        assert_eq!(auto, if faster { Precision::Bf16 } else { Precision::Fp32 });
        if bf16::kernel() == bf16::Kernel::Amx {
            assert_eq!(auto, Precision::Bf16, "AMX is always faster");
        }
        if bf16::available() {
            assert_eq!(Precision::Bf16.resolve(), Ok(Precision::Bf16));
        } else {
            assert_eq!(auto, Precision::Fp32);
            let e = Precision::Bf16.resolve().unwrap_err();
            assert!(e.contains("avx512_bf16"), "{e}");
        }
    }

    #[test]
    fn the_views_take_the_largest_probability_of_the_four() {
        let device = Device::flex();
        // Eight steps: the zoomed views judge the last four (ZOOM_FROM).
        let pc = PerceptionConfig::new().with_horizon(8);
        let pm = PerceptionModel::init(&pc, &device);
        let packed =
            Arc::new(PackedPerception::pack("p", &pc, &map(perception_tensors(&pm))).unwrap());
        let plain = CpuEvaluator::new(packed.clone());
        let all = Views { mirror: true, zoom: true };
        let ensemble = CpuEvaluator::new(packed).with_views(all);
        assert_eq!(ensemble.backend(), "cpu+mirror+zoom");
        let n = plain.embedding_len();
        assert_eq!(ensemble.embedding_len(), 4 * n);
        let mut rng = Pcg64::seed_from_u64(5);
        let img: Vec<u8> = (0..pc.frame_bytes()).map(|_| rng.random_range(0..=255u8)).collect();
        let [rows, cols] = pc.image_hw;
        let one = |e: &CpuEvaluator, im: &[u8]| {
            e.encode(&[ImageInput { current: im, previous: None }]).unwrap().remove(0)
        };
        // The embedding is each view's image encoded alone, in embedding order.
        let emb = one(&ensemble, &img);
        let mut expect = Vec::new();
        for view in all.list() {
            let mut im = Vec::new();
            view.frame(&img, rows, cols, &mut im);
            expect.extend(one(&plain, &im));
        }
        assert_eq!(emb, expect);

        let (k, h) = (200, pc.horizon);
        let dp: Vec<f32> = (0..k * h * 3).map(|_| rng.random_range(-1.0..1.0f32)).collect();
        let dc = DynamicsConfig::new(h, 1, 1, vec![-1.0], vec![1.0]).with_state_scale(vec![1.0]);
        let dm = DynamicsModel::init(&dc, &device);
        let d = PackedDynamics::pack("d", &dc, &map(dynamics_tensors(&dm))).unwrap();
        let reward = Reward::default();
        let run_in = |e: &CpuEvaluator, views: Views, emb: &[f32], poses: &[f32]| {
            let req = EvalRequest {
                views,
                embedding: emb,
                dynamics: &d,
                state: &[0.0],
                samples: Samples::PoseChanges(poses),
                reward: &reward,
            };
            let mut out = vec![EvalOutput::default()];
            e.evaluate(&[req], &mut out).unwrap();
            out.remove(0).collision
        };
        let run = |e: &CpuEvaluator, emb: &[f32], poses: &[f32]| run_in(e, Views::ALL, emb, poses);
        let got = run(&ensemble, &emb, &dp);
        let each: Vec<Vec<f32>> = all
            .list()
            .into_iter()
            .enumerate()
            .map(|(i, view)| {
                let mut poses = Vec::new();
                view.poses(&dp, h, &mut poses);
                run(&plain, &emb[i * n..(i + 1) * n], &poses)
            })
            .collect();
        for (v, other) in each.iter().enumerate().skip(1) {
            let gap = each[0].iter().zip(other).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
            assert!(gap > 1e-5, "view {v} differs from the image as taken (by {gap})");
        }
        let views = all.list();
        // Each step: the largest of the views that judge it, among those the request names.
        let want = |named: Views| -> Vec<f32> {
            (0..k * h)
                .map(|j| {
                    let judged =
                        (0..4).filter(|&v| views[v].judges(j % h) && named.holds(views[v]));
                    judged.map(|v| each[v][j]).fold(f32::MIN, f32::max)
                })
                .collect()
        };
        assert_eq!(got, want(all));
        // A request that names fewer views is judged by those alone (the embedding still
        // holds all four).
        let zoom_only = Views { mirror: false, zoom: true };
        for named in [Views::ONE, Views { mirror: true, zoom: false }, zoom_only] {
            assert_eq!(run_in(&ensemble, named, &emb, &dp), want(named), "{named:?}");
        }
        // (Which fails if a request's views were ignored, or the zoomed ones never counted.)
        assert_ne!(want(Views::ONE), got);
        assert_ne!(want(Views::ONE), want(zoom_only));
        // Encoded in its own views only, a request's embedding holds those views as before and
        // zeros for the others, and it is judged to the bit as with every view encoded.
        let image = [ImageInput { current: &img, previous: None }];
        for named in [Views::ONE, Views { mirror: true, zoom: false }, zoom_only, all] {
            let lean = ensemble.encode_judged(&image, &[named]).unwrap().remove(0);
            for (v, view) in views.iter().enumerate() {
                let part = &lean[v * n..(v + 1) * n];
                if named.holds(*view) {
                    assert_eq!(part, &emb[v * n..(v + 1) * n], "{named:?}: view {v} encoded");
                } else {
                    assert!(part.iter().all(|&x| x == 0.0), "{named:?}: view {v} skipped");
                }
            }
            assert_eq!(run_in(&ensemble, named, &lean, &dp), want(named), "{named:?}");
        }
        let e = ensemble.encode_judged(&image, &[]).unwrap_err().to_string();
        assert!(e.contains("one set of views per image"), "{e}");
        // A single view's embedding does not fit the ensemble.
        let e = ensemble.evaluate(
            &[EvalRequest {
                views: Views::ALL,
                embedding: &emb[..n],
                dynamics: &d,
                state: &[0.0],
                samples: Samples::PoseChanges(&dp),
                reward: &reward,
            }],
            &mut [EvalOutput::default()],
        );
        let e = e.unwrap_err().to_string();
        assert!(e.contains(&format!("expected {}", 4 * n)), "{e}");
    }

    /// An evaluator that keeps [`Evaluator::pose_changes`]'s default (one request per sample).
    struct PerRequest(CpuEvaluator);

    impl Evaluator for PerRequest {
        fn backend(&self) -> String {
            self.0.backend()
        }
        fn perception(&self) -> &PackedPerception {
            self.0.perception()
        }
        fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
            self.0.encode(images)
        }
        fn evaluate(&self, b: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
            self.0.evaluate(b, out)
        }
    }

    /// The batched per-sample-state rollout against the default's one request per sample, in
    /// float32 and bf16, over two full blocks and a partial one; and its errors.
    #[test]
    fn pose_changes_from_each_samples_state_match_one_request_per_sample() {
        let repo = ModelRepository::load(&crate::models::default_repository(), &Device::flex())
            .expect("shipped repository loads");
        let p = Arc::new(
            PackedPerception::pack("p", &repo.perception.config, &repo.perception.tensors)
                .expect("packs"),
        );
        let d = &repo.dynamics["jackal"];
        let packed = PackedDynamics::pack("d", &d.config, &d.tensors).expect("packs");
        let c = &d.config;
        let (h, k) = (c.horizon, 300);
        let mut rng = Pcg64::seed_from_u64(4);
        let actions: Vec<f32> = (0..k * h * c.action_dim)
            .map(|i| {
                rng.random_range(c.action_low[i % c.action_dim]..c.action_high[i % c.action_dim])
            })
            .collect();
        let states: Vec<f32> = (0..k * c.state_dim).map(|_| rng.random_range(-0.5..1.0)).collect();
        let fp32 = CpuEvaluator::new(p.clone());
        // bf16 built directly: the AVX-512 BF16 kernel where the CPU has it, the portable loop
        // elsewhere.
        let half = CpuEvaluator { bf16: Some(Arc::new(HeadBf16::pack(&p))), ..fp32.clone() };
        for (what, eval) in [("fp32", fp32), ("bf16", half)] {
            let batched = eval.pose_changes(&packed, &states, &actions).expect("fits");
            let one_by_one = PerRequest(eval.clone()).pose_changes(&packed, &states, &actions);
            assert_eq!(batched.len(), k * h * 3);
            let d = max_diff(&batched, &one_by_one.unwrap());
            assert!(d < 1e-5, "{what}: batched pose changes differ by {d}");
            // Each sample's own state matters: the first sample from the second's state moves.
            let mut swapped = states.clone();
            swapped[..c.state_dim].copy_from_slice(&states[c.state_dim..2 * c.state_dim]);
            let moved = eval.pose_changes(&packed, &swapped, &actions).unwrap();
            assert!(max_diff(&moved[..h * 3], &batched[..h * 3]) > 1e-4, "{what}: state ignored");
            assert_eq!(moved[h * 3..], batched[h * 3..], "{what}: another sample changed");
            let e = eval.pose_changes(&packed, &states[1..], &actions).unwrap_err().to_string();
            assert!(e.contains(&format!("states have {} values", k * c.state_dim - 1)), "{e}");
            let e = eval.pose_changes(&packed, &states, &actions[1..]).unwrap_err().to_string();
            assert!(e.contains("actions have"), "{e}");
        }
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
            views: Views::ALL,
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
