//! The shared perception model `f_per(o_t, dp_{t:t+H}) -> collision logits` (BADGR's network).
//!
//! It is split the way the planners use it: [`ImageEncoder`] runs once per plan and turns the
//! image into the LSTM's initial state; [`PerceptionHead`] is the per-sample part (pose-change
//! branch, LSTM, output MLP) that the planners evaluate K times.
//!
//! With [`PerceptionConfig::attention`] the head also looks at the image at every step: a
//! softmax over the cells of the last convolution's map, computed from the pose branch, weighs
//! those cells' features, and the weighted features enter the LSTM beside the pose embedding.
//! BADGR's head sees the image only through the LSTM's initial state, so it must judge where a
//! path goes from one summary of the whole image; with attention it can read the part of the
//! image a step's pose is in. BADGR's network ranks the paths of one image much worse than
//! the ground truth of what that image shows; with attention (shipped since perception version
//! 3) it ranks them far better (docs/RESULTS.md, sections 2 and 3).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, softmax};

use crate::lstm::LstmCell;

pub use hint_format::config::PerceptionConfig;

impl PerceptionModel {
    /// A freshly initialised model of `config`'s sizes.
    ///
    /// # Panics
    /// When [`PerceptionConfig::check`] fails.
    pub fn init(config: &PerceptionConfig, device: &Device) -> PerceptionModel {
        if let Err(e) = config.check() {
            panic!("invalid perception config: {e}");
        }
        let c = &config.conv_channels;
        let conv = |i: usize, o: usize, k: usize| {
            Conv2dConfig::new([i, o], [k, k]).with_stride([2, 2]).init(device)
        };
        let [h, w] = config.conv_output_hw();
        let mut dense = Vec::new();
        let mut width = c[2] * h * w;
        for &d in &config.dense {
            dense.push(LinearConfig::new(width, d).init(device));
            width = d;
        }
        let mut pose = Vec::new();
        let mut width = 3;
        let mut attend_input = 3;
        for &d in &config.pose_embed {
            pose.push(LinearConfig::new(width, d).init(device));
            attend_input = width;
            width = d;
        }
        let cells = config.attention_cells();
        let attend = config.attention.then(|| LinearConfig::new(attend_input, cells).init(device));
        PerceptionModel {
            encoder: ImageEncoder {
                conv1: conv(config.in_channels(), c[0], 5),
                conv2: conv(c[0], c[1], 3),
                conv3: conv(c[1], c[2], 3),
                dense,
                attention: config.attention,
            },
            head: PerceptionHead {
                pose,
                attend,
                lstm: LstmCell::new(
                    width + config.attention_features(),
                    config.lstm_hidden,
                    device,
                ),
                out1: LinearConfig::new(config.lstm_hidden, config.head_hidden).init(device),
                out2: LinearConfig::new(config.head_hidden, 1).init(device),
            },
        }
    }
}

/// Image -> initial LSTM state. Runs once per plan.
#[derive(Module, Debug)]
pub struct ImageEncoder {
    /// 5x5 stride 2.
    pub conv1: Conv2d,
    /// 3x3 stride 2.
    pub conv2: Conv2d,
    /// 3x3 stride 2.
    pub conv3: Conv2d,
    /// Dense layers; ReLU after every other one (BADGR: 256 ReLU, 128, 128 ReLU, 128).
    pub dense: Vec<Linear>,
    /// Whether the embedding carries the last convolution's map for the head's attention.
    pub attention: bool,
}

impl ImageEncoder {
    /// `images` `[B, C, 54, 96]` scaled to `[-1, 1]` -> `[B, 2 * lstm_hidden]` (`h0 ++ c0`), with
    /// attention followed by the last convolution's map channel-last (`[cells][channels]`, cell
    /// `row * cols + col`: the order the CPU evaluator's convolutions leave it in).
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        let x = relu(self.conv1.forward(images)); // [B, 32, 25, 46]
        let x = relu(self.conv2.forward(x)); // [B, 64, 12, 22]
        let x = relu(self.conv3.forward(x)); // [B, 64, 5, 10]
        let map = self.attention.then(|| {
            let [b, c, h, w] = x.dims();
            x.clone().reshape([b, c, h * w]).swap_dims(1, 2).reshape([b, h * w * c])
        });
        let mut x: Tensor<2> = x.flatten(1, 3); // [B, 3200]
        let n = self.dense.len();
        for (i, layer) in self.dense.iter().enumerate() {
            x = layer.forward(x);
            if i % 2 == 0 && i + 1 < n {
                x = relu(x);
            }
        }
        match map {
            Some(map) => Tensor::cat(vec![x, map], 1),
            None => x,
        }
    }
}

/// Initial state and pose changes -> per-step collision logits. The planners run this K times.
#[derive(Module, Debug)]
pub struct PerceptionHead {
    /// Pose-change branch; ReLU after all but the last layer.
    pub pose: Vec<Linear>,
    /// Attention logits over the map's cells, from the input of the last pose-branch layer.
    pub attend: Option<Linear>,
    /// The recurrent core.
    pub lstm: LstmCell,
    /// Output MLP hidden layer (ReLU).
    pub out1: Linear,
    /// Output logit.
    pub out2: Linear,
}

impl PerceptionHead {
    /// `init` `[B, 2 * hidden]` (from the encoder; with attention followed by the map),
    /// `pose_changes` `[B, H, 3]` already divided by `pose_scale` -> logits `[B, H]`.
    pub fn forward(&self, init: Tensor<2>, pose_changes: Tensor<3>) -> Tensor<2> {
        self.forward_offset(init, pose_changes, None)
    }

    /// [`Self::forward`] with `offset` `[B, width]` added to each window's first pose-branch
    /// layer at every step (before its activation): a one-hot input of the window's platform
    /// beside its pose changes, as `hint-train perception --platform-input` trains it. Folded
    /// into that layer's bias for one platform ([`Self::fold_offset`]) it is the plain head.
    pub fn forward_offset(
        &self,
        init: Tensor<2>,
        pose_changes: Tensor<3>,
        offset: Option<Tensor<2>>,
    ) -> Tensor<2> {
        let [batch, horizon, _] = pose_changes.dims();
        let hidden = self.lstm.hidden_size();
        let mut h = init.clone().narrow(1, 0, hidden);
        let mut c = init.clone().narrow(1, hidden, hidden);
        let mut x: Tensor<2> = pose_changes.reshape([batch * horizon, 3]);
        let n = self.pose.len();
        let mut last_input = x.clone();
        for (i, layer) in self.pose.iter().enumerate() {
            if i + 1 == n {
                last_input = x.clone();
            }
            x = layer.forward(x);
            if let (0, Some(offset)) = (i, &offset) {
                let width = offset.dims()[1];
                let per_step: Tensor<3> = offset.clone().unsqueeze_dim(1);
                x = x + per_step.repeat_dim(1, horizon).reshape([batch * horizon, width]);
            }
            if i + 1 < n {
                x = relu(x);
            }
        }
        if let Some(attend) = &self.attend {
            // Softmax over the cells, then the weighted features of each step's cells.
            let cells = attend.weight.dims()[1];
            let channels = (init.dims()[1] - 2 * hidden) / cells;
            let map: Tensor<3> =
                init.narrow(1, 2 * hidden, cells * channels).reshape([batch, cells, channels]);
            let weights = softmax(attend.forward(last_input), 1).reshape([batch, horizon, cells]);
            let features = weights.matmul(map).reshape([batch * horizon, channels]);
            x = Tensor::cat(vec![x, features], 1);
        }
        let width = x.dims()[1];
        let x: Tensor<3> = x.reshape([batch, horizon, width]); // [B, H, 16 (+ 64)]
        let mut outs = Vec::with_capacity(horizon);
        for t in 0..horizon {
            let xt: Tensor<2> = x.clone().narrow(1, t, 1).squeeze_dim(1); // [B, 16]
            (h, c) = self.lstm.forward(xt, h, c.clone());
            outs.push(self.out2.forward(relu(self.out1.forward(h.clone())))); // [B, 1]
        }
        Tensor::cat(outs, 1) // [B, H]
    }

    /// Adds `offset` `[width]` to the first pose-branch layer's bias: the head as
    /// [`Self::forward_offset`] runs it with that offset on every window.
    pub fn fold_offset(&mut self, offset: Tensor<1>) {
        let first = &mut self.pose[0];
        let bias = match first.bias.take() {
            Some(b) => b.val() + offset,
            None => offset,
        };
        first.bias = Some(burn::module::Param::from_tensor(bias));
    }
}

/// The perception model: encoder and head.
#[derive(Module, Debug)]
pub struct PerceptionModel {
    /// Once per image.
    pub encoder: ImageEncoder,
    /// Per sampled pose sequence.
    pub head: PerceptionHead,
}

impl PerceptionModel {
    /// `images` `[B, C, rows, cols]`, `pose_changes` `[B, H, 3]` (scaled) -> logits `[B, H]`.
    pub fn forward(&self, images: Tensor<4>, pose_changes: Tensor<3>) -> Tensor<2> {
        self.head.forward(self.encoder.forward(images), pose_changes)
    }
}

/// Converts `u8` RGB images (`[rows][cols][3]` each, `count` of them back to back, optionally
/// each followed by its previous frame) into the `[count, C, rows, cols]` layout in `[-1, 1]`.
pub fn images_to_chw(
    frames: &[&[u8]],
    image_hw: [usize; 2],
    channels_per_frame: usize,
    out: &mut Vec<f32>,
) {
    let [h, w] = image_hw;
    let plane = h * w;
    let frames_per_item = channels_per_frame / 3;
    out.clear();
    out.resize(frames.len() / frames_per_item * channels_per_frame * plane, 0.0);
    for (item, group) in frames.chunks(frames_per_item).enumerate() {
        for (f, frame) in group.iter().enumerate() {
            for ch in 0..3 {
                let base = (item * channels_per_frame + f * 3 + ch) * plane;
                for p in 0..plane {
                    out[base + p] = frame[p * 3 + ch] as f32 * (2.0 / 255.0) - 1.0;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::values;

    #[test]
    fn an_offset_folded_into_the_first_layer_is_the_head_run_with_that_offset() {
        let device = Device::flex();
        let config = PerceptionConfig::new().with_horizon(3).with_attention(true);
        let model = PerceptionModel::init(&config, &device);
        let [h, w] = config.image_hw;
        let frames: Vec<Vec<u8>> = (0..2)
            .map(|k| (0..h * w * 3).map(|i| ((i * 7 + k * 31) % 251) as u8).collect())
            .collect();
        let mut pixels = Vec::new();
        images_to_chw(&[&frames[0], &frames[1]], config.image_hw, 3, &mut pixels);
        let init = model
            .encoder
            .forward(Tensor::from_data(TensorData::new(pixels, [2, 3, h, w]), &device));
        let dp: Vec<f32> = (0..18).map(|i| i as f32 * 0.07 - 0.5).collect();
        let dp = Tensor::<3>::from_data(TensorData::new(dp, [2, 3, 3]), &device);
        let width = config.pose_embed[0];
        let rows: Vec<f32> = (0..2 * width).map(|i| ((i * 13 % 17) as f32 - 8.0) * 0.1).collect();
        let offset = Tensor::<2>::from_data(TensorData::new(rows.clone(), [2, width]), &device);
        let with = values(model.head.forward_offset(init.clone(), dp.clone(), Some(offset)));
        let plain = values(model.head.forward(init.clone(), dp.clone()));
        assert!(
            with.iter().zip(&plain).any(|(a, b)| (a - b).abs() > 1e-3),
            "the offset changed no logit: {with:?}"
        );
        for i in 0..2 {
            let mut head = model.head.clone();
            let row = Tensor::<1>::from_data(
                TensorData::new(rows[i * width..(i + 1) * width].to_vec(), [width]),
                &device,
            );
            head.fold_offset(row);
            let one = |t: Tensor<2>| t.narrow(0, i, 1);
            let folded = values(head.forward(one(init.clone()), dp.clone().narrow(0, i, 1)));
            for (a, b) in folded.iter().zip(&with[i * 3..(i + 1) * 3]) {
                assert!((a - b).abs() < 1e-5, "window {i}: folded {folded:?}, offset {with:?}");
            }
        }
    }
}
