//! The shared perception model `f_per(o_t, dp_{t:t+H}) -> collision logits` (BADGR's network).
//!
//! It is split the way the planners use it: [`ImageEncoder`] runs once per plan and turns the
//! image into the LSTM's initial state; [`PerceptionHead`] is the per-sample part (pose-change
//! branch, LSTM, output MLP) that the planners evaluate K times.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::lstm::LstmCell;

/// Sizes of the perception network. Saved as `config.json` beside the weights.
#[derive(Config, Debug, PartialEq)]
pub struct PerceptionConfig {
    /// Prediction horizon H (steps).
    #[config(default = 10)]
    pub horizon: usize,
    /// Stack the previous frame with the current one (6 input channels instead of 3).
    #[config(default = false)]
    pub stack_previous: bool,
    /// Output channels of the three convolutions (5x5/2, 3x3/2, 3x3/2, valid padding).
    #[config(default = "vec![32, 64, 64]")]
    pub conv_channels: Vec<usize>,
    /// Widths of the dense layers after the convolutions; the last one is split into the LSTM's
    /// initial `(h, c)` and must be twice `lstm_hidden`.
    #[config(default = "vec![256, 128, 128, 128]")]
    pub dense: Vec<usize>,
    /// LSTM hidden size.
    #[config(default = 64)]
    pub lstm_hidden: usize,
    /// Widths of the pose-change branch (ReLU after the first only).
    #[config(default = "vec![16, 16]")]
    pub pose_embed: Vec<usize>,
    /// Width of the hidden layer of the per-step output MLP.
    #[config(default = 32)]
    pub head_hidden: usize,
    /// Pose changes are divided by these (dx, dy, dyaw) before entering the network; set from
    /// the training data so that every source's motion is in range.
    #[config(default = "[1.0, 1.0, 1.0]")]
    pub pose_scale: [f32; 3],
}

/// Image rows, columns.
pub const IMAGE_HW: [usize; 2] = [hint_sim::IMAGE_HEIGHT, hint_sim::IMAGE_WIDTH];

impl PerceptionConfig {
    /// Input channels (3, or 6 with the previous frame).
    pub fn in_channels(&self) -> usize {
        if self.stack_previous { 6 } else { 3 }
    }

    /// Spatial size after the convolutions, `[rows, cols]`.
    pub fn conv_output_hw(&self) -> [usize; 2] {
        let mut hw = IMAGE_HW;
        for k in [5, 3, 3] {
            hw = hw.map(|n| (n - k) / 2 + 1);
        }
        hw
    }

    /// Checks the sizes fit together.
    ///
    /// # Errors
    /// A message naming the field that is off.
    pub fn check(&self) -> Result<(), String> {
        if self.horizon == 0 {
            return Err("horizon must be at least 1".into());
        }
        if self.conv_channels.len() != 3 {
            return Err(format!(
                "conv_channels must have 3 entries, has {}",
                self.conv_channels.len()
            ));
        }
        if self.dense.is_empty() || *self.dense.last().expect("non-empty") != 2 * self.lstm_hidden {
            return Err(format!(
                "the last of dense {:?} must be 2 * lstm_hidden ({})",
                self.dense,
                2 * self.lstm_hidden
            ));
        }
        if self.pose_embed.is_empty() {
            return Err("pose_embed must have at least one layer".into());
        }
        if !self.pose_scale.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(format!("pose_scale {:?} must be positive", self.pose_scale));
        }
        Ok(())
    }

    /// A freshly initialised model.
    ///
    /// # Panics
    /// When [`PerceptionConfig::check`] fails.
    pub fn init(&self, device: &Device) -> PerceptionModel {
        if let Err(e) = self.check() {
            panic!("invalid perception config: {e}");
        }
        let c = &self.conv_channels;
        let conv = |i: usize, o: usize, k: usize| {
            Conv2dConfig::new([i, o], [k, k]).with_stride([2, 2]).init(device)
        };
        let [h, w] = self.conv_output_hw();
        let mut dense = Vec::new();
        let mut width = c[2] * h * w;
        for &d in &self.dense {
            dense.push(LinearConfig::new(width, d).init(device));
            width = d;
        }
        let mut pose = Vec::new();
        let mut width = 3;
        for &d in &self.pose_embed {
            pose.push(LinearConfig::new(width, d).init(device));
            width = d;
        }
        PerceptionModel {
            encoder: ImageEncoder {
                conv1: conv(self.in_channels(), c[0], 5),
                conv2: conv(c[0], c[1], 3),
                conv3: conv(c[1], c[2], 3),
                dense,
            },
            head: PerceptionHead {
                pose,
                lstm: LstmCell::new(width, self.lstm_hidden, device),
                out1: LinearConfig::new(self.lstm_hidden, self.head_hidden).init(device),
                out2: LinearConfig::new(self.head_hidden, 1).init(device),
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
}

impl ImageEncoder {
    /// `images` `[B, C, 54, 96]` scaled to `[-1, 1]` -> `[B, 2 * lstm_hidden]` (`h0 ++ c0`).
    pub fn forward(&self, images: Tensor<4>) -> Tensor<2> {
        let x = relu(self.conv1.forward(images)); // [B, 32, 25, 46]
        let x = relu(self.conv2.forward(x)); // [B, 64, 12, 22]
        let x = relu(self.conv3.forward(x)); // [B, 64, 5, 10]
        let mut x: Tensor<2> = x.flatten(1, 3); // [B, 3200]
        let n = self.dense.len();
        for (i, layer) in self.dense.iter().enumerate() {
            x = layer.forward(x);
            if i % 2 == 0 && i + 1 < n {
                x = relu(x);
            }
        }
        x
    }
}

/// Initial state and pose changes -> per-step collision logits. The planners run this K times.
#[derive(Module, Debug)]
pub struct PerceptionHead {
    /// Pose-change branch; ReLU after all but the last layer.
    pub pose: Vec<Linear>,
    /// The recurrent core.
    pub lstm: LstmCell,
    /// Output MLP hidden layer (ReLU).
    pub out1: Linear,
    /// Output logit.
    pub out2: Linear,
}

impl PerceptionHead {
    /// `init` `[B, 2 * hidden]` (from the encoder), `pose_changes` `[B, H, 3]` already divided by
    /// `pose_scale` -> logits `[B, H]`.
    pub fn forward(&self, init: Tensor<2>, pose_changes: Tensor<3>) -> Tensor<2> {
        let [batch, horizon, _] = pose_changes.dims();
        let hidden = self.lstm.hidden_size();
        let mut h = init.clone().narrow(1, 0, hidden);
        let mut c = init.narrow(1, hidden, hidden);
        let mut x: Tensor<2> = pose_changes.reshape([batch * horizon, 3]);
        let n = self.pose.len();
        for (i, layer) in self.pose.iter().enumerate() {
            x = layer.forward(x);
            if i + 1 < n {
                x = relu(x);
            }
        }
        let width = x.dims()[1];
        let x: Tensor<3> = x.reshape([batch, horizon, width]); // [B, H, 16]
        let mut outs = Vec::with_capacity(horizon);
        for t in 0..horizon {
            let xt: Tensor<2> = x.clone().narrow(1, t, 1).squeeze_dim(1); // [B, 16]
            (h, c) = self.lstm.forward(xt, h, c.clone());
            outs.push(self.out2.forward(relu(self.out1.forward(h.clone())))); // [B, 1]
        }
        Tensor::cat(outs, 1) // [B, H]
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
    /// `images` `[B, C, 54, 96]`, `pose_changes` `[B, H, 3]` (scaled) -> logits `[B, H]`.
    pub fn forward(&self, images: Tensor<4>, pose_changes: Tensor<3>) -> Tensor<2> {
        self.head.forward(self.encoder.forward(images), pose_changes)
    }
}

/// Converts `u8` RGB images (`[54][96][3]` each, `count` of them back to back, optionally each
/// followed by its previous frame) into the `[count, C, 54, 96]` layout in `[-1, 1]`.
pub fn images_to_chw(frames: &[&[u8]], channels_per_frame: usize, out: &mut Vec<f32>) {
    let [h, w] = IMAGE_HW;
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
