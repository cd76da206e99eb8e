//! Training loops for both models, and their evaluation on held-out windows.
//!
//! Both use Adam with L2 weight decay and gradient-norm clipping (the paper's settings, all
//! settable); perception batches are rebalanced 50:50 between windows with and without a
//! collision and across sources by ratio; dynamics batches are uniform over one robot's windows.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{Result, bail};
use burn::grad_clipping::GradientClippingConfig;
use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use indicatif::ProgressBar;
use rand::RngExt;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::data::{Source, SourceSampler};
use crate::dynamics::{DynamicsConfig, DynamicsModel};
use crate::metrics::{CollisionMetrics, PoseMetrics};
use crate::perception::{PerceptionConfig, PerceptionModel, images_to_chw};
use crate::weights::values;
use hint_sim::geometry::turned;

/// Optimiser and schedule settings.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Optimiser steps.
    pub steps: usize,
    /// Windows per batch.
    pub batch_size: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// L2 weight decay added to the gradients.
    pub weight_decay: f64,
    /// Gradient-norm clip.
    pub grad_clip: f64,
    /// Seed of initialisation and sampling.
    pub seed: u64,
    /// Validate every this many steps (0: only at the end).
    pub val_every: usize,
    /// Validation windows per source during training (the final evaluation uses all, up to
    /// `final_val_windows`).
    pub val_windows: usize,
    /// Cap on validation windows per source in the final evaluation.
    pub final_val_windows: usize,
    /// Source ratios (perception); equal when `None`.
    pub env_ratios: Option<Vec<f32>>,
    /// Fraction of each batch from windows that hold a collision (perception).
    pub collision_fraction: f32,
    /// Time-stretch augmentation (perception): the largest stride `s` at which a window's
    /// path is resampled ([`hint_sim::dataset::Dataset::path`]: the same path driven `s` times
    /// as fast, with the collisions the robot experienced on it). 1 turns it off.
    pub time_stretch: usize,
    /// Fraction of the windows resampled at a stride drawn uniformly from `2..=time_stretch`.
    pub stretch_fraction: f32,
    /// Extra loss weight of far horizon steps (perception): step `h` of `H` weighs
    /// `1 + far_weight * h / (H - 1)`, so the last step counts `1 + far_weight` times the first.
    /// 0: every step alike.
    #[serde(default)]
    pub far_weight: f32,
    /// Offset windows (perception memory): the largest number of steps `k` by which a
    /// window's path may start after its image was taken
    /// ([`hint_sim::dataset::Dataset::path_from`]: the path from `t + k`, seen from the frame
    /// at `t`, with that path's own collision labels). 0 turns it off.
    #[serde(default)]
    pub max_offset: usize,
    /// Fraction of the windows offset by a `k` drawn uniformly from `1..=max_offset` (shorter
    /// where the episode ended before `t + k`).
    #[serde(default)]
    pub offset_fraction: f32,
    /// Fraction of the windows mirrored left-right (perception): the image flipped, the path's
    /// lateral offsets and headings negated, the labels kept. A static world mirrored is as
    /// plausible a world and every footprint is symmetric, so a mirrored window is a window
    /// the robot could have driven; the served mirror view asks the model the same question.
    #[serde(default)]
    pub mirror_fraction: f32,
    /// Yaw augmentation (perception): the largest shift, in image columns, of a window's image
    /// sideways, its path turned to match (the camera turned by the shift's angle at the image
    /// centre, the robot setting off that much beside the optical axis). The data hold one path
    /// per image, always along the optical axis, so the model can learn how dangerous a scene
    /// is without learning which way is dangerous; shifted windows bind what the image shows
    /// at a column to paths in that direction. 0 turns it off.
    #[serde(default)]
    pub max_shift: usize,
    /// Fraction of the windows shifted by a nonzero shift drawn uniformly from
    /// `-max_shift..=max_shift`.
    #[serde(default)]
    pub shift_fraction: f32,
    /// Start from these weights (a saved model of the same config) instead of a fresh
    /// initialisation: continued training.
    #[serde(skip)]
    pub init: Option<crate::weights::TensorMap>,
    /// Distillation (perception): a teacher whose judgement the model learns, on the windows'
    /// own paths and on paths borrowed from the batch's other windows ([`Teacher`]).
    #[serde(skip)]
    pub teacher: Option<Teacher>,
    /// Paths borrowed per window for distillation: each window's image also judges this many
    /// paths of other windows of its batch (half of them mirrored), labelled by the teacher
    /// alone. 0: the window's own path only.
    #[serde(default)]
    pub distill_paths: usize,
    /// Weight of the teacher's probabilities against the labels the robot experienced, on the
    /// windows' own paths (the borrowed paths have the teacher's alone): 1 learns the teacher
    /// only, 0 the labels only.
    #[serde(default)]
    pub distill_weight: f32,
    /// An input that says which platform (perception): each window's source, one-hot over the
    /// sources, beside its pose changes at the pose branch's first layer, learned as one offset
    /// of that layer per source. The model is served to the platform of source `N`: its offset
    /// is folded into the layer's bias, so the saved model has the plain architecture (and the
    /// held-out evaluation judges every source's windows as that platform's). `None`: no such
    /// input.
    #[serde(default)]
    pub platform_input: Option<usize>,
}

/// A perception model whose per-step collision probabilities a student learns: with `mirror`,
/// the largest of its probabilities on the image and on the image mirrored left-right with the
/// path mirrored, what the served mirror ensemble judges with two heads, so that one head of
/// the student judges as the two did (docs/RESULTS.md: the served views).
#[derive(Clone, Debug)]
pub struct Teacher {
    /// The teacher, on the training device's inner (non-autodiff) device.
    pub model: PerceptionModel,
    /// Its sizes and pose scale.
    pub config: PerceptionConfig,
    /// Judge each path also mirrored, and take the larger probability.
    pub mirror: bool,
}

/// One point of the training curve.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Optimiser step.
    pub step: usize,
    /// Mean training loss since the previous point.
    pub train_loss: f64,
    /// Validation loss at this step, when validated.
    pub val_loss: Option<f64>,
}

/// What perception training reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PerceptionReport {
    /// Loss curve.
    pub curve: Vec<CurvePoint>,
    /// Held-out metrics per source.
    pub per_source: BTreeMap<String, CollisionMetrics>,
    /// Held-out metrics over all sources together.
    pub overall: CollisionMetrics,
    /// Wall-clock training seconds.
    pub seconds: f64,
    /// Training windows per second.
    pub samples_per_s: f64,
}

/// What dynamics training reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DynamicsReport {
    /// Loss curve.
    pub curve: Vec<CurvePoint>,
    /// Held-out pose error.
    pub validation: PoseMetrics,
    /// Wall-clock training seconds.
    pub seconds: f64,
    /// Training windows per second.
    pub samples_per_s: f64,
}

/// Shows `msg` on the progress bar, or prints it when there is no terminal to draw on (logs of
/// background runs).
fn log_progress(pb: &ProgressBar, step: usize, steps: usize, msg: String) {
    if pb.is_hidden() {
        eprintln!("step {step}/{steps}: {msg}");
    }
    pb.set_message(msg);
}

fn adam(o: &TrainOptions) -> burn::optim::ModuleOptimizer {
    AdamConfig::new()
        .with_weight_decay(
            (o.weight_decay > 0.0).then(|| WeightDecayConfig::new(o.weight_decay as f32)),
        )
        .with_grad_clipping(
            (o.grad_clip > 0.0).then_some(GradientClippingConfig::Norm(o.grad_clip as f32)),
        )
        .init()
}

fn scalar(t: Tensor<1>) -> f64 {
    values(t)[0] as f64
}

/// Loss weight per horizon step for [`TrainOptions::far_weight`]; `None` when it is 0.
pub fn far_step_weights(horizon: usize, far_weight: f32) -> Option<Vec<f32>> {
    (far_weight != 0.0).then(|| {
        let last = horizon.saturating_sub(1).max(1) as f32;
        (0..horizon).map(|h| 1.0 + far_weight * h as f32 / last).collect()
    })
}

/// Masked mean sigmoid cross-entropy of `logits` against `labels`.
pub fn masked_bce(logits: Tensor<2>, labels: Tensor<2>, mask: Tensor<2>) -> Tensor<1> {
    let per =
        logits.clone().clamp_min(0.0) - logits.clone() * labels + logits.abs().neg().exp().log1p();
    (per * mask.clone()).sum() / mask.sum().clamp_min(1.0)
}

/// A batch of perception windows as tensors.
pub struct PerceptionBatch {
    /// `[B, C, 54, 96]` in `[-1, 1]`.
    pub images: Tensor<4>,
    /// `[B, H, 3]`, divided by `pose_scale`.
    pub pose_changes: Tensor<3>,
    /// `[B, H]` cumulative collision labels.
    pub labels: Tensor<2>,
    /// `[B, H]` validity: the steps within the episode (a collision step is the last).
    pub mask: Tensor<2>,
}

/// One training window of a perception batch.
#[derive(Clone, Copy)]
pub struct WindowItem<'a> {
    /// Its dataset.
    pub source: &'a Source,
    /// The step whose image it holds.
    pub t: usize,
    /// Data steps per horizon step (1: the window as driven; [`TrainOptions::time_stretch`]).
    pub stride: usize,
    /// Steps from the image to the path's start (0: the path starts at the camera;
    /// [`TrainOptions::max_offset`]).
    pub offset: usize,
    /// Mirrored left-right ([`TrainOptions::mirror_fraction`]).
    pub mirror: bool,
    /// Image columns the content moves left (the camera turned right; negative: the other
    /// way), [`TrainOptions::max_shift`].
    pub shift: i32,
}

impl<'a> WindowItem<'a> {
    /// The window at `t` as driven.
    pub fn plain(source: &'a Source, t: usize) -> Self {
        Self { source, t, stride: 1, offset: 0, mirror: false, shift: 0 }
    }
}

/// Builds a batch from training windows.
pub fn perception_batch<'a>(
    config: &PerceptionConfig,
    items: &[WindowItem<'a>],
    device: &Device,
) -> PerceptionBatch {
    let h = config.horizon;
    let b = items.len();
    let mut frames: Vec<std::borrow::Cow<'_, [u8]>> = Vec::with_capacity(b * 2);
    let (mut dp, mut labels, mut mask) =
        (Vec::with_capacity(b * h * 3), Vec::with_capacity(b * h), Vec::with_capacity(b * h));
    let [_, iw] = config.image_hw;
    let frame = |image: &'a [u8], mirror: bool, shift: i32| -> std::borrow::Cow<'a, [u8]> {
        let image = match shift {
            0 => std::borrow::Cow::Borrowed(image),
            s => std::borrow::Cow::Owned(shifted(image, iw, s)),
        };
        match mirror {
            false => image,
            true => std::borrow::Cow::Owned(mirrored(&image, iw)),
        }
    };
    for &WindowItem { source: src, t, stride, offset, mirror, shift } in items {
        frames.push(frame(src.data.image(t), mirror, shift));
        if config.stack_previous {
            // A time-stretched window drives `stride` data steps per control step, so its
            // previous frame is `stride` steps back (the window's own at stride 1).
            frames.push(frame(src.data.image_before(t, stride), mirror, shift));
        }
        let mut path = src.data.path_from(t, offset, h, stride);
        if shift != 0 {
            // The camera turned right by the shift's angle: the path, in its frame, sets off
            // that much to the left.
            let angle = shift as f32 * column_angle(src, iw);
            path.pose_changes = turned(&path.pose_changes, -angle);
        }
        for (k, v) in path.pose_changes.iter().enumerate() {
            // Mirrored: x (left) and yaw change sign, y (forward) does not.
            let sign = if mirror && k % 3 != 1 { -1.0 } else { 1.0 };
            dp.push(sign * v / config.pose_scale[k % 3]);
        }
        labels.extend_from_slice(&path.collisions);
        // Steps after a collision lie beyond the episode's end and stay masked. Counting them
        // (label 1: a collision is absorbing) makes the predictions rise with h, but a model
        // fine-tuned that way for 8,000 steps did worse on dev worlds (docs/RESULTS.md).
        mask.extend_from_slice(&path.mask);
    }
    let mut pixels = Vec::new();
    let frames: Vec<&[u8]> = frames.iter().map(|f| &**f).collect();
    images_to_chw(&frames, config.image_hw, config.in_channels(), &mut pixels);
    let [ih, iw] = config.image_hw;
    PerceptionBatch {
        images: Tensor::from_data(
            TensorData::new(pixels, [b, config.in_channels(), ih, iw]),
            device,
        ),
        pose_changes: Tensor::from_data(TensorData::new(dp, [b, h, 3]), device),
        labels: Tensor::from_data(TensorData::new(labels, [b, h]), device),
        mask: Tensor::from_data(TensorData::new(mask, [b, h]), device),
    }
}

/// A row-major RGB image of `width` columns with its content moved `shift` columns left
/// (right when negative), the columns uncovered filled with the nearest edge column.
fn shifted(image: &[u8], width: usize, shift: i32) -> Vec<u8> {
    let mut out = Vec::with_capacity(image.len());
    for row in image.chunks_exact(width * 3) {
        for c in 0..width as i32 {
            let from = (c + shift).clamp(0, width as i32 - 1) as usize;
            out.extend_from_slice(&row[from * 3..from * 3 + 3]);
        }
    }
    out
}

/// The angle one image column spans at the centre of `src`'s camera, radians (0 for a robot
/// the simulator does not know: its windows are not turned).
fn column_angle(src: &Source, width: usize) -> f32 {
    match src.data.meta().robot.parse::<hint_sim::RobotKind>() {
        Ok(r) => 2.0 * (r.spec().camera.hfov_deg.to_radians() * 0.5).tan() / width as f32,
        Err(_) => 0.0,
    }
}

/// A row-major RGB image of `width` columns mirrored left-right.
fn mirrored(image: &[u8], width: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(image.len());
    for row in image.chunks_exact(width * 3) {
        for px in row.chunks_exact(3).rev() {
            out.extend_from_slice(px);
        }
    }
    out
}

fn evenly(starts: &[usize], n: usize) -> Vec<usize> {
    if starts.len() <= n {
        return starts.to_vec();
    }
    (0..n).map(|i| starts[i * starts.len() / n]).collect()
}

/// Collision probabilities, labels and horizon steps of every masked step of the windows
/// `starts` of `src`, their paths starting `offset` steps after the image (each start must
/// allow it: [`hint_sim::dataset::Dataset::can_offset`]).
pub fn predict_collisions(
    model: &PerceptionModel,
    config: &PerceptionConfig,
    src: &Source,
    starts: &[usize],
    offset: usize,
    device: &Device,
) -> (Vec<f32>, Vec<bool>, Vec<usize>) {
    let (mut probs, mut labels, mut steps) = (Vec::new(), Vec::new(), Vec::new());
    for chunk in starts.chunks(128) {
        let items: Vec<WindowItem<'_>> =
            chunk.iter().map(|&t| WindowItem { offset, ..WindowItem::plain(src, t) }).collect();
        let batch = perception_batch(config, &items, device);
        let p = values(sigmoid(model.forward(batch.images, batch.pose_changes)));

        let l = values(batch.labels);
        let m = values(batch.mask);
        for i in 0..p.len() {
            if m[i] > 0.0 {
                probs.push(p[i]);
                labels.push(l[i] > 0.5);
                steps.push(i % config.horizon);
            }
        }
    }
    (probs, labels, steps)
}

/// Held-out collision metrics of `model` per source and overall, on up to `cap` validation
/// windows per source.
pub fn evaluate_perception(
    model: &PerceptionModel,
    config: &PerceptionConfig,
    sources: &[Source],
    cap: usize,
    use_validation_split: bool,
    device: &Device,
) -> (BTreeMap<String, CollisionMetrics>, CollisionMetrics) {
    evaluate_perception_offset(model, config, sources, cap, use_validation_split, 0, device)
}

/// [`evaluate_perception`] on offset windows: each path starts `offset` steps after its image
/// was taken (what perception memory asks of an image `offset` steps old), on the windows
/// whose episode goes on that long.
pub fn evaluate_perception_offset(
    model: &PerceptionModel,
    config: &PerceptionConfig,
    sources: &[Source],
    cap: usize,
    use_validation_split: bool,
    offset: usize,
    device: &Device,
) -> (BTreeMap<String, CollisionMetrics>, CollisionMetrics) {
    let mut per = BTreeMap::new();
    let (mut all_p, mut all_l, mut all_s) = (Vec::new(), Vec::new(), Vec::new());
    let h = config.horizon;
    for s in sources {
        let mut starts = if use_validation_split { s.val.clone() } else { s.data.window_starts() };
        starts.retain(|&t| s.data.can_offset(t, offset));
        let (p, l, st) =
            predict_collisions(model, config, s, &evenly(&starts, cap), offset, device);
        per.insert(s.name.clone(), CollisionMetrics::compute_by_step(&p, &l, &st, h));
        all_p.extend(p);
        all_l.extend(l);
        all_s.extend(st);
    }
    (per, CollisionMetrics::compute_by_step(&all_p, &all_l, &all_s, h))
}

/// What a distillation step feeds the student: every path each image judges and the targets.
struct DistillBatch {
    /// `[B (1 + P)]`: the image of each judged path (own paths first, then P rounds of
    /// borrowed ones).
    image_of: Tensor<1, Int>,
    /// `[B (1 + P), H, 3]` scaled pose changes.
    pose_changes: Tensor<3>,
    /// `[B (1 + P), H]` the teacher's probabilities.
    targets: Tensor<2>,
    /// `[B (1 + P), H]` valid steps.
    mask: Tensor<2>,
}

/// Builds the judged paths of a batch and the teacher's probabilities on them, on the inner
/// device `device`, then moves them to `train`.
fn distill_batch(
    teacher: &Teacher,
    config: &PerceptionConfig,
    batch: &PerceptionBatch,
    paths: usize,
    rng: &mut impl rand::Rng,
    device: &Device,
    train: &Device,
) -> DistillBatch {
    let [b, _, _] = batch.pose_changes.dims();
    let n = b * (1 + paths);
    let mut image_of: Vec<i64> = (0..b as i64).collect();
    let mut path_of: Vec<i64> = (0..b as i64).collect();
    let mut signs = vec![1.0f32; n * 3];
    for round in 0..paths {
        for i in 0..b {
            let j = if b > 1 { (i + rng.random_range(1..b)) % b } else { i };
            image_of.push(i as i64);
            path_of.push(j as i64);
            if rng.random::<bool>() {
                let row = (b * (1 + round) + i) * 3;
                signs[row] = -1.0;
                signs[row + 2] = -1.0;
            }
        }
    }
    let idx =
        |v: &[i64], d: &Device| Tensor::<1, Int>::from_data(TensorData::new(v.to_vec(), [n]), d);
    let (images_idx, paths_idx) = (idx(&image_of, device), idx(&path_of, device));
    let signs = Tensor::<3>::from_data(TensorData::new(signs, [n, 1, 3]), device);
    let pose_changes = batch.pose_changes.clone().select(0, paths_idx.clone()) * signs;
    let mask = batch.mask.clone().select(0, paths_idx);
    // The teacher's pose units may differ from the student's.
    let rescale: Vec<f32> =
        (0..3).map(|k| config.pose_scale[k] / teacher.config.pose_scale[k]).collect();
    let rescale = Tensor::<3>::from_data(TensorData::new(rescale, [1, 1, 3]), device);
    let teacher_dp = pose_changes.clone() * rescale;
    let judge = |images: Tensor<4>, dp: Tensor<3>| {
        let emb = teacher.model.encoder.forward(images).select(0, images_idx.clone());
        sigmoid(teacher.model.head.forward(emb, dp))
    };
    let mut targets = judge(batch.images.clone(), teacher_dp.clone());
    if teacher.mirror {
        let flip =
            Tensor::<3>::from_data(TensorData::new(vec![-1.0f32, 1.0, -1.0], [1, 1, 3]), device);
        let mirrored = judge(batch.images.clone().flip([3]), teacher_dp * flip);
        targets = targets.max_pair(mirrored);
    }
    let move_to = |t: Tensor<2>| Tensor::<2>::from_data(t.into_data(), train);
    DistillBatch {
        image_of: Tensor::<1, Int>::from_data(TensorData::new(image_of, [n]), train),
        pose_changes: Tensor::<3>::from_data(pose_changes.into_data(), train),
        targets: move_to(targets),
        mask: move_to(mask),
    }
}

/// The model being trained and, with [`TrainOptions::platform_input`], its per-source offsets
/// of the pose branch's first layer (`[sources, width]`).
#[derive(Module, Debug)]
struct Trainee {
    model: PerceptionModel,
    platform: Option<burn::module::Param<Tensor<2>>>,
}

impl Trainee {
    /// Logits of a batch whose windows come from the sources `sources_of`.
    fn forward(&self, images: Tensor<4>, pose_changes: Tensor<3>, sources_of: &[i64]) -> Tensor<2> {
        let init = self.model.encoder.forward(images);
        let offset = self.platform.as_ref().map(|p| {
            let device = pose_changes.device();
            let idx = TensorData::new(sources_of.to_vec(), [sources_of.len()]);
            p.val().select(0, Tensor::<1, Int>::from_data(idx, &device))
        });
        self.model.head.forward_offset(init, pose_changes, offset)
    }

    /// The model without autodiff, as served to the platform of source `deployed`.
    fn served(&self, deployed: Option<usize>) -> PerceptionModel {
        let Trainee { mut model, platform } = self.valid();
        if let (Some(p), Some(d)) = (platform, deployed) {
            let [_, width] = p.val().dims();
            model.head.fold_offset(p.val().narrow(0, d, 1).reshape([width]));
        }
        model
    }
}

/// Trains a perception model on `sources`.
///
/// # Errors
/// When the options do not fit the data (ratios, empty sources).
pub fn train_perception(
    config: &PerceptionConfig,
    sources: &[Source],
    o: &TrainOptions,
    device: &Device,
    pb: &ProgressBar,
) -> Result<(PerceptionModel, PerceptionReport)> {
    if sources.is_empty() {
        bail!("no datasets to train on");
    }
    for s in sources {
        s.require_holdout()?;
    }
    let sampler = SourceSampler::new(sources.len(), o.env_ratios.as_deref())?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(o.seed);
    let train_device = device.clone().autodiff();
    Device::seed(&train_device, o.seed);
    let model = match &o.init {
        Some(t) => {
            crate::weights::perception_from(config, t, &train_device).map_err(anyhow::Error::msg)?
        }
        None => PerceptionModel::init(config, &train_device),
    };
    let platform = match o.platform_input {
        None => None,
        Some(_) if o.teacher.is_some() => {
            bail!("--platform-input trains on the labels alone; it does not take a --teacher")
        }
        Some(d) if d >= sources.len() || sources.len() < 2 => bail!(
            "--platform-input {d}: the platform the model is served to is one of its {} \
             datasets, counted from 0, and a one-hot of the platform needs at least two",
            sources.len()
        ),
        Some(_) => {
            let width = config.pose_embed[0];
            let zeros = Tensor::<2>::zeros([sources.len(), width], &train_device);
            Some(burn::module::Param::from_tensor(zeros))
        }
    };
    let mut trainee = Trainee { model, platform };
    let mut optim = adam(o);
    let step_weights = far_step_weights(config.horizon, o.far_weight).map(|w| {
        Tensor::<1>::from_data(TensorData::new(w, [config.horizon]), &train_device)
            .unsqueeze_dim::<2>(0)
    });
    let mut curve = Vec::new();
    let (mut loss_sum, mut loss_n) = (0.0, 0usize);
    let start = Instant::now();
    pb.set_length(o.steps as u64);
    for step in 1..=o.steps {
        let (items, sources_of): (Vec<WindowItem<'_>>, Vec<i64>) = (0..o.batch_size)
            .map(|_| {
                let source = sampler.sample(&mut rng);
                let s = &sources[source];
                let t = s.sample_train(o.collision_fraction, &mut rng);
                let stride = if o.time_stretch > 1 && rng.random::<f32>() < o.stretch_fraction {
                    rng.random_range(2..=o.time_stretch)
                } else {
                    1
                };
                let mut offset = if o.max_offset > 0 && rng.random::<f32>() < o.offset_fraction {
                    rng.random_range(1..=o.max_offset)
                } else {
                    0
                };
                while !s.data.can_offset(t, offset) {
                    offset -= 1;
                }
                let mirror = o.mirror_fraction > 0.0 && rng.random::<f32>() < o.mirror_fraction;
                let shift = if o.max_shift > 0 && rng.random::<f32>() < o.shift_fraction {
                    let m = o.max_shift as i32;
                    let s = rng.random_range(1..=m);
                    if rng.random::<bool>() { s } else { -s }
                } else {
                    0
                };
                (WindowItem { source: s, t, stride, offset, mirror, shift }, source as i64)
            })
            .unzip();
        let weigh = |mask: Tensor<2>| match &step_weights {
            Some(w) => mask * w.clone(),
            None => mask,
        };
        let loss = match &o.teacher {
            None => {
                let batch = perception_batch(config, &items, &train_device);
                let logits = trainee.forward(batch.images, batch.pose_changes, &sources_of);
                masked_bce(logits, batch.labels, weigh(batch.mask))
            }
            Some(teacher) => {
                let inner = perception_batch(config, &items, device);
                let d = distill_batch(
                    teacher,
                    config,
                    &inner,
                    o.distill_paths,
                    &mut rng,
                    device,
                    &train_device,
                );
                let b = items.len();
                let images = Tensor::<4>::from_data(inner.images.into_data(), &train_device);
                let emb = trainee.model.encoder.forward(images).select(0, d.image_of);
                let logits = trainee.model.head.forward(emb, d.pose_changes);
                let soft = masked_bce(logits.clone(), d.targets, weigh(d.mask));
                let w = o.distill_weight as f64;
                if w >= 1.0 {
                    soft
                } else {
                    let labels = Tensor::<2>::from_data(inner.labels.into_data(), &train_device);
                    let mask = Tensor::<2>::from_data(inner.mask.into_data(), &train_device);
                    let own = masked_bce(logits.narrow(0, 0, b), labels, weigh(mask));
                    soft * w + own * (1.0 - w)
                }
            }
        };
        let grads = GradientsParams::from_grads(loss.backward(), &trainee);
        trainee = optim.step(o.learning_rate, trainee, grads);
        loss_sum += scalar(loss);
        loss_n += 1;
        let validate = step == o.steps || (o.val_every > 0 && step % o.val_every == 0);
        if validate {
            let valid = trainee.served(o.platform_input);
            let (_, overall) =
                evaluate_perception(&valid, config, sources, o.val_windows, true, device);
            let train_loss = loss_sum / loss_n as f64;
            let msg = format!(
                "loss {train_loss:.4} val {:.4} auc {:.3}",
                overall.loss,
                overall.collision_auc.unwrap_or(f64::NAN)
            );
            log_progress(pb, step, o.steps, msg);
            curve.push(CurvePoint { step, train_loss, val_loss: Some(overall.loss) });
            (loss_sum, loss_n) = (0.0, 0);
        }
        pb.inc(1);
    }
    let seconds = start.elapsed().as_secs_f64();
    let model = trainee.served(o.platform_input);
    let (per_source, overall) =
        evaluate_perception(&model, config, sources, o.final_val_windows, true, device);
    let report = PerceptionReport {
        curve,
        per_source,
        overall,
        seconds,
        samples_per_s: (o.steps * o.batch_size) as f64 / seconds,
    };
    Ok((model, report))
}

/// A batch of dynamics windows as tensors.
pub struct DynamicsBatch {
    /// `[B, S]`.
    pub state: Tensor<2>,
    /// `[B, H, A]` raw actions.
    pub actions: Tensor<3>,
    /// `[B, H, 3]` pose changes.
    pub targets: Tensor<3>,
    /// `[B, H]` validity (steps up to, not including, a collision).
    pub mask: Tensor<2>,
}

/// Builds a dynamics batch from `(source index, window start)` pairs.
pub fn dynamics_batch(
    config: &DynamicsConfig,
    sources: &[Source],
    starts: &[(usize, usize)],
    device: &Device,
) -> DynamicsBatch {
    let (h, a, s) = (config.horizon, config.action_dim, config.state_dim);
    let b = starts.len();
    let (mut state, mut actions, mut targets, mut mask) = (
        Vec::with_capacity(b * s),
        Vec::with_capacity(b * h * a),
        Vec::with_capacity(b * h * 3),
        Vec::with_capacity(b * h),
    );
    for &(i, t) in starts {
        let w = sources[i].data.window(t, h);
        state.extend_from_slice(w.state);
        actions.extend_from_slice(&w.actions);
        targets.extend_from_slice(&w.pose_changes);
        // A collision stops the robot against the obstacle: that step's motion is not the
        // robot's dynamics, so it (and anything after it) is left out.
        mask.extend(w.mask.iter().zip(&w.collisions).map(|(m, c)| m * (1.0 - c)));
    }
    DynamicsBatch {
        state: Tensor::from_data(TensorData::new(state, [b, s]), device),
        actions: Tensor::from_data(TensorData::new(actions, [b, h, a]), device),
        targets: Tensor::from_data(TensorData::new(targets, [b, h, 3]), device),
        mask: Tensor::from_data(TensorData::new(mask, [b, h]), device),
    }
}

/// Masked mean squared error of scaled pose changes (each component divided by `scale`).
pub fn masked_pose_mse(
    pred: Tensor<3>,
    targets: Tensor<3>,
    mask: Tensor<2>,
    scale: [f32; 3],
) -> Tensor<1> {
    let device = pred.device();
    let inv: Tensor<3> =
        Tensor::<1>::from_data(TensorData::new(scale.map(|s| 1.0 / s).to_vec(), [3]), &device)
            .reshape([1, 1, 3]);
    let err = (pred - targets) * inv;
    let m: Tensor<3> = mask.clone().unsqueeze_dim(2);
    (err.powi_scalar(2) * m).sum() / (mask.sum() * 3.0).clamp_min(1.0)
}

/// Per-step pose error of `model` on the windows `starts[i]` of each `sources[i]`, together.
pub fn evaluate_dynamics_all(
    model: &DynamicsModel,
    config: &DynamicsConfig,
    sources: &[Source],
    starts: &[Vec<usize>],
    device: &Device,
) -> PoseMetrics {
    let picks: Vec<(usize, usize)> =
        starts.iter().enumerate().flat_map(|(i, s)| s.iter().map(move |&t| (i, t))).collect();
    pose_metrics(model, config, sources, &picks, device)
}

/// Per-step pose error of `model` on the windows `starts` of `src`.
pub fn evaluate_dynamics(
    model: &DynamicsModel,
    config: &DynamicsConfig,
    src: &Source,
    starts: &[usize],
    device: &Device,
) -> PoseMetrics {
    let picks: Vec<(usize, usize)> = starts.iter().map(|&t| (0, t)).collect();
    pose_metrics(model, config, std::slice::from_ref(src), &picks, device)
}

fn pose_metrics(
    model: &DynamicsModel,
    config: &DynamicsConfig,
    sources: &[Source],
    starts: &[(usize, usize)],
    device: &Device,
) -> PoseMetrics {
    let h = config.horizon;
    let (mut pos, mut yaw, mut counts) = (vec![0.0f64; h], vec![0.0f64; h], vec![0usize; h]);
    let mut sq_total = 0.0;
    let mut scaled_total = 0.0;
    let scale = config.output_scale.map(f64::from);
    for chunk in starts.chunks(512) {
        let b = dynamics_batch(config, sources, chunk, device);
        let pred = values(model.forward(b.state, b.actions));
        let target = values(b.targets);
        let mask = values(b.mask);
        for (i, &m) in mask.iter().enumerate() {
            if m == 0.0 {
                continue;
            }
            let k = i % h;
            let (dx, dy) = (
                (pred[i * 3] - target[i * 3]) as f64,
                (pred[i * 3 + 1] - target[i * 3 + 1]) as f64,
            );
            let dyaw = (pred[i * 3 + 2] - target[i * 3 + 2]) as f64;
            pos[k] += dx * dx + dy * dy;
            yaw[k] += dyaw * dyaw;
            sq_total += dx * dx + dy * dy + dyaw * dyaw;
            scaled_total +=
                (dx / scale[0]).powi(2) + (dy / scale[1]).powi(2) + (dyaw / scale[2]).powi(2);
            counts[k] += 1;
        }
    }
    let n: usize = counts.iter().sum();
    PoseMetrics {
        pose_rmse: pos.iter().zip(&counts).map(|(s, &c)| (s / c.max(1) as f64).sqrt()).collect(),
        yaw_rmse: yaw.iter().zip(&counts).map(|(s, &c)| (s / c.max(1) as f64).sqrt()).collect(),
        mse: sq_total / (3 * n.max(1)) as f64,
        loss: scaled_total / (3 * n.max(1)) as f64,
        windows: starts.len(),
    }
}

/// Trains a dynamics model on one robot's data.
///
/// # Errors
/// When the source has no windows.
pub fn train_dynamics(
    config: &DynamicsConfig,
    sources: &[Source],
    o: &TrainOptions,
    device: &Device,
    pb: &ProgressBar,
) -> Result<(DynamicsModel, DynamicsReport)> {
    // Every training window of every source, sampled uniformly.
    let train: Vec<(usize, usize)> = sources
        .iter()
        .enumerate()
        .flat_map(|(i, s)| s.train_free.iter().chain(&s.train_collision).map(move |&t| (i, t)))
        .collect();
    if train.is_empty() {
        bail!("no training windows");
    }
    for s in sources {
        s.require_holdout()?;
    }
    let mut rng = rand_pcg::Pcg64::seed_from_u64(o.seed);
    let train_device = device.clone().autodiff();
    Device::seed(&train_device, o.seed);
    let mut model = match &o.init {
        Some(t) => {
            crate::weights::dynamics_from(config, t, &train_device).map_err(anyhow::Error::msg)?
        }
        None => DynamicsModel::init(config, &train_device),
    };
    let mut optim = adam(o);
    let val: Vec<Vec<usize>> =
        sources.iter().map(|s| evenly(&s.val, o.val_windows / sources.len().max(1))).collect();
    let mut curve = Vec::new();
    let (mut loss_sum, mut loss_n) = (0.0, 0usize);
    let start = Instant::now();
    pb.set_length(o.steps as u64);
    for step in 1..=o.steps {
        let picks: Vec<(usize, usize)> =
            (0..o.batch_size).map(|_| train[rng.random_range(0..train.len())]).collect();
        let b = dynamics_batch(config, sources, &picks, &train_device);
        let pred = model.forward(b.state, b.actions);
        let loss = masked_pose_mse(pred, b.targets, b.mask, config.output_scale);
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(o.learning_rate, model, grads);
        loss_sum += scalar(loss);
        loss_n += 1;
        if step == o.steps || (o.val_every > 0 && step % o.val_every == 0) {
            let m = evaluate_dynamics_all(&model.valid(), config, sources, &val, device);
            let train_loss = loss_sum / loss_n as f64;
            let msg = format!(
                "loss {train_loss:.5} val rmse@H {:.3} m",
                m.pose_rmse.last().copied().unwrap_or(0.0)
            );
            log_progress(pb, step, o.steps, msg);
            curve.push(CurvePoint { step, train_loss, val_loss: Some(m.loss) });
            (loss_sum, loss_n) = (0.0, 0);
        }
        pb.inc(1);
    }
    let seconds = start.elapsed().as_secs_f64();
    let model = model.valid();
    let final_val: Vec<Vec<usize>> =
        sources.iter().map(|s| evenly(&s.val, o.final_val_windows)).collect();
    let validation = evaluate_dynamics_all(&model, config, sources, &final_val, device);
    Ok((
        model,
        DynamicsReport {
            curve,
            validation,
            seconds,
            samples_per_s: (o.steps * o.batch_size) as f64 / seconds,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::pose_change_std;
    use crate::dynamics::DynamicsArch;
    use crate::testutil::collect;
    use hint_sim::collect::Policy;
    use hint_sim::{EnvKind, RobotKind};

    fn options(steps: usize, batch: usize, lr: f64) -> TrainOptions {
        TrainOptions {
            steps,
            batch_size: batch,
            learning_rate: lr,
            weight_decay: 0.0,
            grad_clip: 10.0,
            seed: 1,
            val_every: 0,
            val_windows: 300,
            final_val_windows: 300,
            env_ratios: None,
            collision_fraction: 0.5,
            time_stretch: 1,
            stretch_fraction: 0.0,
            far_weight: 0.0,
            max_offset: 0,
            offset_fraction: 0.0,
            mirror_fraction: 0.0,
            max_shift: 0,
            shift_fraction: 0.0,
            init: None,
            teacher: None,
            distill_paths: 0,
            distill_weight: 0.0,
            platform_input: None,
        }
    }

    #[test]
    fn far_weight_rises_linearly_to_the_last_step() {
        assert_eq!(far_step_weights(10, 0.0), None);
        let w = far_step_weights(5, 2.0).unwrap();
        assert_eq!(w, [1.0, 1.5, 2.0, 2.5, 3.0]);
        assert_eq!(far_step_weights(1, 2.0).unwrap(), [1.0]);
    }

    #[test]
    fn perception_loss_falls_on_a_small_dataset() {
        let dir = tempfile::tempdir().unwrap();
        collect(dir.path(), RobotKind::Car, EnvKind::Room, 1500, Policy::Correlated);
        let horizon = 4;
        let sources = vec![Source::load(dir.path(), horizon).unwrap()];
        let mut config = PerceptionConfig::new().with_horizon(horizon);
        config.pose_scale = pose_change_std(&sources, horizon, 500);
        let device = Device::flex();
        let model = PerceptionModel::init(&config, &device);
        let (_, before) = evaluate_perception(&model, &config, &sources, 300, true, &device);
        let (_, report) = train_perception(
            &config,
            &sources,
            &options(60, 16, 1e-3),
            &device,
            &ProgressBar::hidden(),
        )
        .unwrap();
        assert_eq!(report.overall.auc_by_step.len(), horizon);
        assert!(
            report.overall.loss < 0.9 * before.loss,
            "held-out loss {:.4} did not fall below 90% of the untrained {:.4}",
            report.overall.loss,
            before.loss
        );
    }

    #[test]
    fn a_platform_input_is_learned_and_folded_for_the_served_platform() {
        let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
        collect(dirs[0].path(), RobotKind::Car, EnvKind::Room, 800, Policy::Correlated);
        collect(dirs[1].path(), RobotKind::Jackal, EnvKind::Urban, 800, Policy::Correlated);
        let horizon = 4;
        let sources: Vec<Source> =
            dirs.iter().map(|d| Source::load(d.path(), horizon).unwrap()).collect();
        let mut config = PerceptionConfig::new().with_horizon(horizon);
        config.pose_scale = pose_change_std(&sources, horizon, 500);
        let device = Device::flex();
        let train = |platform_input: Option<usize>, sources: &[Source]| {
            let o = TrainOptions { platform_input, ..options(30, 16, 1e-3) };
            train_perception(&config, sources, &o, &device, &ProgressBar::hidden())
        };
        let first_bias = |m: &PerceptionModel| values(m.head.pose[0].bias.as_ref().unwrap().val());
        let (plain, _) = train(None, &sources).unwrap();
        let (as_car, _) = train(Some(0), &sources).unwrap();
        let (as_jackal, _) = train(Some(1), &sources).unwrap();
        // The same draws and initialisation: the folded offsets are what sets them apart.
        let (p, c, j) = (first_bias(&plain), first_bias(&as_car), first_bias(&as_jackal));
        assert!(c.iter().zip(&j).any(|(a, b)| (a - b).abs() > 1e-5), "{c:?} vs {j:?}");
        assert!(p.iter().zip(&j).any(|(a, b)| (a - b).abs() > 1e-5), "{p:?} vs {j:?}");
        let e = train(Some(2), &sources).expect_err("a third platform of two").to_string();
        assert!(e.contains("--platform-input 2") && e.contains("2 datasets"), "{e}");
        let e = train(Some(0), &sources[..1]).expect_err("one dataset").to_string();
        assert!(e.contains("at least two"), "{e}");
    }

    #[test]
    fn offset_windows_carry_the_later_path_and_its_labels() {
        let dir = tempfile::tempdir().unwrap();
        collect(dir.path(), RobotKind::Car, EnvKind::Room, 800, Policy::Correlated);
        let horizon = 4;
        let src = Source::load(dir.path(), horizon).unwrap();
        let config = PerceptionConfig::new().with_horizon(horizon);
        let device = Device::flex();
        let t = src.data.window_starts().into_iter().find(|&t| src.data.can_offset(t, 3)).unwrap();
        let items =
            [WindowItem::plain(&src, t), WindowItem { offset: 3, ..WindowItem::plain(&src, t) }];
        let b = perception_batch(&config, &items, &device);
        let dp = values(b.pose_changes);
        let (plain, offset) = dp.split_at(horizon * 3);
        let path = src.data.path_from(t, 3, horizon, 1);
        for (k, v) in offset.iter().enumerate() {
            assert!((v * config.pose_scale[k % 3] - path.pose_changes[k]).abs() < 1e-5);
        }
        assert_ne!(plain, offset);
        // The same image for both.
        let px = values(b.images);
        let (a, b2) = px.split_at(px.len() / 2);
        assert_eq!(a, b2);
        assert_eq!(values(b.labels)[horizon..], path.collisions[..]);
        // Training with offsets on still lowers the held-out loss.
        let sources = vec![src];
        let model = PerceptionModel::init(&config, &device);
        let (_, before) =
            evaluate_perception_offset(&model, &config, &sources, 300, true, 2, &device);
        let o = TrainOptions { max_offset: 3, offset_fraction: 0.5, ..options(60, 16, 1e-3) };
        let (trained, _) =
            train_perception(&config, &sources, &o, &device, &ProgressBar::hidden()).unwrap();
        let (_, after) =
            evaluate_perception_offset(&trained, &config, &sources, 300, true, 2, &device);
        assert!(after.loss < before.loss, "offset loss {:.4} -> {:.4}", before.loss, after.loss);
    }

    /// A short car/room random walk as a source of 4-step windows, and a model config for it.
    fn car_windows() -> (tempfile::TempDir, Source, PerceptionConfig, usize) {
        let dir = tempfile::tempdir().unwrap();
        collect(dir.path(), RobotKind::Car, EnvKind::Room, 800, Policy::Correlated);
        let horizon = 4;
        let src = Source::load(dir.path(), horizon).unwrap();
        (dir, src, PerceptionConfig::new().with_horizon(horizon), horizon)
    }

    #[test]
    fn mirrored_windows_flip_the_image_and_the_path_and_keep_the_labels() {
        let (_dir, src, config, horizon) = car_windows();
        let device = Device::flex();
        let t = src.data.window_starts()[5];
        let items =
            [WindowItem::plain(&src, t), WindowItem { mirror: true, ..WindowItem::plain(&src, t) }];
        let b = perception_batch(&config, &items, &device);
        let dp = values(b.pose_changes);
        let (plain, mirror) = dp.split_at(horizon * 3);
        for k in 0..horizon * 3 {
            let sign = if k % 3 == 1 { 1.0 } else { -1.0 };
            assert_eq!(mirror[k], sign * plain[k], "component {k}");
        }
        assert!(plain.iter().step_by(3).any(|&x| x != 0.0), "the window turns");
        // CHW: column c of the mirrored image is column W - 1 - c of the plain one.
        let px = values(b.images);
        let (a, m) = px.split_at(px.len() / 2);
        let [h, w] = config.image_hw;
        for ch in 0..3 {
            for r in 0..h {
                for c in 0..w {
                    let i = (ch * h + r) * w;
                    assert_eq!(m[i + c], a[i + w - 1 - c]);
                }
            }
        }
        assert_ne!(a, m);
        let labels = values(b.labels);
        assert_eq!(labels[..horizon], labels[horizon..]);
        let mask = values(b.mask);
        assert_eq!(mask[..horizon], mask[horizon..]);
    }

    #[test]
    fn shifted_windows_move_the_image_and_turn_the_path() {
        let (_dir, src, config, horizon) = car_windows();
        let device = Device::flex();
        let t = src.data.window_starts()[5];
        let plain = WindowItem::plain(&src, t);
        let items = [plain, WindowItem { shift: 3, ..plain }, WindowItem { shift: -3, ..plain }];
        let b = perception_batch(&config, &items, &device);
        let px = values(b.images);
        let n = px.len() / 3;
        let (a, right, left) = (&px[..n], &px[n..2 * n], &px[2 * n..]);
        let [h, w] = config.image_hw;
        for ch in 0..3 {
            for r in 0..h {
                let row = (ch * h + r) * w;
                for c in 0..w {
                    assert_eq!(right[row + c], a[row + (c + 3).min(w - 1)]);
                    assert_eq!(left[row + c], a[row + c.saturating_sub(3)]);
                }
            }
        }
        // The car's 90-degree camera: a column spans 2 / 96 rad at the centre. Turned right,
        // the camera sees the path set off to the left (x up, yaw down), as far from the start.
        let dp = values(b.pose_changes);
        let scale = config.pose_scale;
        let unscale = |v: &[f32]| -> Vec<f32> {
            v.iter().enumerate().map(|(k, x)| x * scale[k % 3]).collect()
        };
        let (p0, p1) = (unscale(&dp[..horizon * 3]), unscale(&dp[horizon * 3..horizon * 6]));
        let angle = 3.0 * 2.0 / 96.0;
        for (q, r) in p0.chunks(3).zip(p1.chunks(3)) {
            assert!((q[0].hypot(q[1]) - r[0].hypot(r[1])).abs() < 1e-4);
            assert!((r[2] - (q[2] - angle)).abs() < 1e-5);
        }
        let last = (horizon - 1) * 3;
        assert!(p1[last] > p0[last], "turned left: x {} -> {}", p0[last], p1[last]);
        let labels = values(b.labels);
        assert_eq!(labels[..horizon], labels[horizon..2 * horizon]);
    }

    #[test]
    fn dynamics_loss_falls_for_both_architectures() {
        let dir = tempfile::tempdir().unwrap();
        collect(dir.path(), RobotKind::Jackal, EnvKind::Urban, 2500, Policy::Uniform);
        let horizon = 5;
        let src = Source::load(dir.path(), horizon).unwrap();
        let meta = src.data.meta().clone();
        for arch in [DynamicsArch::Mlp, DynamicsArch::Lstm] {
            let config = DynamicsConfig::new(
                horizon,
                2,
                2,
                meta.action_low.clone(),
                meta.action_high.clone(),
            )
            .with_arch(arch)
            .with_hidden(if arch == DynamicsArch::Mlp { vec![64, 64] } else { vec![32] })
            .with_state_scale(vec![1.0, 1.0])
            .with_output_scale(pose_change_std(
                std::slice::from_ref(&src),
                horizon,
                500,
            ));
            let device = Device::flex();
            let before = evaluate_dynamics(
                &DynamicsModel::init(&config, &device),
                &config,
                &src,
                &src.val,
                &device,
            );
            let (_, report) = train_dynamics(
                &config,
                std::slice::from_ref(&src),
                &options(300, 64, 3e-3),
                &device,
                &ProgressBar::hidden(),
            )
            .unwrap();
            assert!(
                report.validation.loss < 0.3 * before.loss,
                "{arch:?}: held-out mse {:.5} vs untrained {:.5}",
                report.validation.loss,
                before.loss
            );
        }
    }
}
