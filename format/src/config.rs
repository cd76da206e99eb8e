//! The sizes of the two networks, as saved in a model directory's `config.json`, and the
//! tensors a model of those sizes has ([`PerceptionConfig::tensor_shapes`],
//! [`DynamicsConfig::tensor_shapes`]), so that a reader can check a weights file without
//! building the network.
//!
//! Fields missing from a `config.json` take the defaults below (the JSON that burn's `Config`
//! wrote before this crate existed reads unchanged).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Image size every model before `image_hw` was recorded was trained on (the simulator's
/// camera), `[rows, cols]`.
pub const LEGACY_IMAGE_HW: [usize; 2] = [54, 96];

/// Kernel sizes of the three convolutions (stride 2, valid padding).
pub const CONV_KERNELS: [usize; 3] = [5, 3, 3];

/// Tensor name -> shape.
pub type Shapes = BTreeMap<String, Vec<usize>>;

fn default_horizon() -> usize {
    10
}
fn default_conv() -> Vec<usize> {
    vec![32, 64, 64]
}
fn default_dense() -> Vec<usize> {
    vec![256, 128, 128, 128]
}
fn default_lstm_hidden() -> usize {
    64
}
fn default_pose_embed() -> Vec<usize> {
    vec![16, 16]
}
fn default_head_hidden() -> usize {
    32
}
fn ones3() -> [f32; 3] {
    [1.0; 3]
}
fn default_image_hw() -> [usize; 2] {
    LEGACY_IMAGE_HW
}
fn default_hidden() -> Vec<usize> {
    vec![128, 128]
}

/// Sizes of the perception network (BADGR's): three convolutions, dense layers that make the
/// LSTM's initial state, a pose-change branch, an LSTM over the horizon and a per-step output MLP.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerceptionConfig {
    /// Prediction horizon H (steps).
    #[serde(default = "default_horizon")]
    pub horizon: usize,
    /// Stack the previous frame with the current one (6 input channels instead of 3).
    #[serde(default)]
    pub stack_previous: bool,
    /// Camera image `[rows, cols]` (3 channels per frame).
    #[serde(default = "default_image_hw")]
    pub image_hw: [usize; 2],
    /// Output channels of the three convolutions (5x5/2, 3x3/2, 3x3/2, valid padding).
    #[serde(default = "default_conv")]
    pub conv_channels: Vec<usize>,
    /// Widths of the dense layers after the convolutions; the last one is split into the LSTM's
    /// initial `(h, c)` and must be twice `lstm_hidden`.
    #[serde(default = "default_dense")]
    pub dense: Vec<usize>,
    /// LSTM hidden size.
    #[serde(default = "default_lstm_hidden")]
    pub lstm_hidden: usize,
    /// Widths of the pose-change branch (ReLU after all but the last).
    #[serde(default = "default_pose_embed")]
    pub pose_embed: Vec<usize>,
    /// Width of the hidden layer of the per-step output MLP.
    #[serde(default = "default_head_hidden")]
    pub head_hidden: usize,
    /// Pose changes are divided by these (dx, dy, dyaw) before entering the network; set from
    /// the training data so that every source's motion is in range.
    #[serde(default = "ones3")]
    pub pose_scale: [f32; 3],
    /// Spatial attention in the head: at every step a softmax over the cells of the last
    /// convolution's map, from the pose branch (`head.attend`, reading the input of the last
    /// pose-branch layer), picks the image features of where that step's pose is, and those
    /// features (`conv_channels[2]` of them) enter the LSTM beside the pose embedding. The image
    /// embedding then carries the map after `h0 ++ c0`. Off in every model trained before it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub attention: bool,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            horizon: default_horizon(),
            stack_previous: false,
            image_hw: LEGACY_IMAGE_HW,
            conv_channels: default_conv(),
            dense: default_dense(),
            lstm_hidden: default_lstm_hidden(),
            pose_embed: default_pose_embed(),
            head_hidden: default_head_hidden(),
            pose_scale: ones3(),
            attention: false,
        }
    }
}

impl PerceptionConfig {
    /// The default sizes.
    pub fn new() -> Self {
        Self::default()
    }

    /// With horizon `h`.
    pub fn with_horizon(mut self, h: usize) -> Self {
        self.horizon = h;
        self
    }

    /// With or without the previous frame stacked.
    pub fn with_stack_previous(mut self, stack: bool) -> Self {
        self.stack_previous = stack;
        self
    }

    /// For images of `[rows, cols]`.
    pub fn with_image_hw(mut self, hw: [usize; 2]) -> Self {
        self.image_hw = hw;
        self
    }

    /// With these pose-branch widths.
    pub fn with_pose_embed(mut self, widths: Vec<usize>) -> Self {
        self.pose_embed = widths;
        self
    }

    /// With these pose scales.
    pub fn with_pose_scale(mut self, scale: [f32; 3]) -> Self {
        self.pose_scale = scale;
        self
    }

    /// With these convolution output channels.
    pub fn with_conv_channels(mut self, channels: Vec<usize>) -> Self {
        self.conv_channels = channels;
        self
    }

    /// With these dense widths and LSTM size (the last dense width must be `2 * lstm_hidden`).
    pub fn with_dense(mut self, dense: Vec<usize>, lstm_hidden: usize) -> Self {
        self.dense = dense;
        self.lstm_hidden = lstm_hidden;
        self
    }

    /// With or without spatial attention in the head.
    pub fn with_attention(mut self, attention: bool) -> Self {
        self.attention = attention;
        self
    }

    /// Cells of the last convolution's map the head attends over (0 without attention).
    pub fn attention_cells(&self) -> usize {
        let [h, w] = self.conv_output_hw();
        if self.attention { h * w } else { 0 }
    }

    /// Image features that enter the LSTM beside the pose embedding at every step
    /// (`conv_channels[2]` with attention, else 0).
    pub fn attention_features(&self) -> usize {
        if self.attention { self.conv_channels[2] } else { 0 }
    }

    /// Input channels (3, or 6 with the previous frame).
    pub fn in_channels(&self) -> usize {
        if self.stack_previous { 6 } else { 3 }
    }

    /// Bytes of one camera frame (`rows * cols * 3`).
    pub fn frame_bytes(&self) -> usize {
        self.image_hw[0] * self.image_hw[1] * 3
    }

    /// Spatial size after each convolution, `[rows, cols]`.
    pub fn conv_hw(&self) -> [[usize; 2]; 3] {
        let mut hw = self.image_hw;
        CONV_KERNELS.map(|k| {
            hw = hw.map(|n| n.saturating_sub(k) / 2 + 1);
            hw
        })
    }

    /// Spatial size after the convolutions, `[rows, cols]`.
    pub fn conv_output_hw(&self) -> [usize; 2] {
        self.conv_hw()[2]
    }

    /// Checks the sizes fit together.
    ///
    /// # Errors
    /// A message naming the field that is off.
    pub fn check(&self) -> Result<(), String> {
        if self.horizon == 0 {
            return Err("horizon must be at least 1".into());
        }
        if self.conv_channels.len() != 3 || self.conv_channels.contains(&0) {
            return Err(format!(
                "conv_channels must have 3 positive entries, has {:?}",
                self.conv_channels
            ));
        }
        // The smallest image the three valid convolutions leave at least one pixel of.
        let mut min = 1;
        for k in CONV_KERNELS.iter().rev() {
            min = (min - 1) * 2 + k;
        }
        if self.image_hw.iter().any(|&n| n < min) || self.image_hw.iter().any(|&n| n > 4096) {
            return Err(format!(
                "image_hw {:?}: rows and columns must be {min}..=4096",
                self.image_hw
            ));
        }
        if self.lstm_hidden == 0
            || self.dense.is_empty()
            || *self.dense.last().expect("non-empty") != 2 * self.lstm_hidden
        {
            return Err(format!(
                "the last of dense {:?} must be 2 * lstm_hidden ({})",
                self.dense,
                2 * self.lstm_hidden
            ));
        }
        if self.dense.contains(&0) || self.head_hidden == 0 {
            return Err("dense and head_hidden widths must be positive".into());
        }
        if self.pose_embed.is_empty() || self.pose_embed.contains(&0) {
            return Err("pose_embed must have at least one positive width".into());
        }
        if !self.pose_scale.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(format!("pose_scale {:?} must be positive", self.pose_scale));
        }
        Ok(())
    }

    /// Every tensor of a model of these sizes with its shape (`hint_format::weights` layout).
    pub fn tensor_shapes(&self) -> Shapes {
        let mut s = Shapes::new();
        let c = &self.conv_channels;
        let inputs = [self.in_channels(), c[0], c[1]];
        for (i, (&k, (&o, &inp))) in CONV_KERNELS.iter().zip(c.iter().zip(&inputs)).enumerate() {
            s.insert(format!("encoder.conv{}.weight", i + 1), vec![o, inp, k, k]);
            s.insert(format!("encoder.conv{}.bias", i + 1), vec![o]);
        }
        let [h, w] = self.conv_output_hw();
        let mut width = c[2] * h * w;
        for (i, &d) in self.dense.iter().enumerate() {
            linear(&mut s, &format!("encoder.dense.{i}"), width, d);
            width = d;
        }
        let mut width = 3;
        let mut attend_input = 3;
        for (i, &d) in self.pose_embed.iter().enumerate() {
            linear(&mut s, &format!("head.pose.{i}"), width, d);
            attend_input = width;
            width = d;
        }
        if self.attention {
            linear(&mut s, "head.attend", attend_input, self.attention_cells());
        }
        lstm(&mut s, "head.lstm", width + self.attention_features(), self.lstm_hidden);
        linear(&mut s, "head.out1", self.lstm_hidden, self.head_hidden);
        linear(&mut s, "head.out2", self.head_hidden, 1);
        s
    }
}

fn linear(s: &mut Shapes, prefix: &str, input: usize, output: usize) {
    s.insert(format!("{prefix}.weight"), vec![output, input]);
    s.insert(format!("{prefix}.bias"), vec![output]);
}

fn lstm(s: &mut Shapes, prefix: &str, input: usize, hidden: usize) {
    s.insert(format!("{prefix}.weight_ih"), vec![4 * hidden, input]);
    s.insert(format!("{prefix}.weight_hh"), vec![4 * hidden, hidden]);
    s.insert(format!("{prefix}.bias"), vec![4 * hidden]);
}

/// Dynamics network family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DynamicsArch {
    /// MLP over the flattened state and action sequence.
    Mlp,
    /// LSTM over the actions, initial state from the robot state.
    Lstm,
}

impl std::str::FromStr for DynamicsArch {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mlp" => Ok(Self::Mlp),
            "lstm" => Ok(Self::Lstm),
            _ => Err(format!("unknown dynamics architecture '{s}'; valid: mlp, lstm")),
        }
    }
}

fn default_arch() -> DynamicsArch {
    DynamicsArch::Mlp
}

/// Sizes and normalisation of a dynamics model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsConfig {
    /// Horizon H.
    pub horizon: usize,
    /// Length of the state vector (0 for the cars).
    pub state_dim: usize,
    /// Length of one action.
    pub action_dim: usize,
    /// Lower action bounds (for normalisation).
    pub action_low: Vec<f32>,
    /// Upper action bounds.
    pub action_high: Vec<f32>,
    /// Architecture.
    #[serde(default = "default_arch")]
    pub arch: DynamicsArch,
    /// Hidden widths (MLP), or `[hidden]` (LSTM).
    #[serde(default = "default_hidden")]
    pub hidden: Vec<usize>,
    /// State components are divided by these.
    #[serde(default)]
    pub state_scale: Vec<f32>,
    /// Network outputs are multiplied by these (dx, dy, dyaw).
    #[serde(default = "ones3")]
    pub output_scale: [f32; 3],
}

impl DynamicsConfig {
    /// A model of horizon `horizon` for `state_dim` state and `action_dim` action components
    /// within `[action_low, action_high]`, with the default architecture (MLP 128-128), state
    /// scales 1 and output scales 1.
    pub fn new(
        horizon: usize,
        state_dim: usize,
        action_dim: usize,
        action_low: Vec<f32>,
        action_high: Vec<f32>,
    ) -> Self {
        Self {
            horizon,
            state_dim,
            action_dim,
            action_low,
            action_high,
            arch: DynamicsArch::Mlp,
            hidden: default_hidden(),
            state_scale: vec![1.0; state_dim],
            output_scale: ones3(),
        }
    }

    /// With architecture `arch`.
    pub fn with_arch(mut self, arch: DynamicsArch) -> Self {
        self.arch = arch;
        self
    }

    /// With these hidden widths.
    pub fn with_hidden(mut self, hidden: Vec<usize>) -> Self {
        self.hidden = hidden;
        self
    }

    /// With these state scales.
    pub fn with_state_scale(mut self, scale: Vec<f32>) -> Self {
        self.state_scale = scale;
        self
    }

    /// With these output scales.
    pub fn with_output_scale(mut self, scale: [f32; 3]) -> Self {
        self.output_scale = scale;
        self
    }

    /// Input width of the MLP.
    pub fn mlp_input(&self) -> usize {
        self.state_dim + self.horizon * self.action_dim
    }

    /// Checks the sizes fit together.
    ///
    /// # Errors
    /// A message naming the field that is off.
    pub fn check(&self) -> Result<(), String> {
        if self.horizon == 0 || self.action_dim == 0 {
            return Err("horizon and action_dim must be at least 1".into());
        }
        if self.action_low.len() != self.action_dim || self.action_high.len() != self.action_dim {
            return Err(format!(
                "action_low and action_high must have action_dim ({}) entries",
                self.action_dim
            ));
        }
        if self
            .action_low
            .iter()
            .zip(&self.action_high)
            .any(|(l, h)| !l.is_finite() || !h.is_finite() || h <= l)
        {
            return Err("every action_high must exceed its action_low (finite)".into());
        }
        if self.state_scale.len() != self.state_dim {
            return Err(format!(
                "state_scale has {} entries, state_dim is {}",
                self.state_scale.len(),
                self.state_dim
            ));
        }
        if self.hidden.is_empty()
            || self.hidden.contains(&0)
            || (self.arch == DynamicsArch::Lstm && self.hidden.len() != 1)
        {
            return Err(
                "hidden must have one positive width per layer (exactly one for lstm)".into()
            );
        }
        if !self.output_scale.iter().chain(&self.state_scale).all(|s| s.is_finite() && *s > 0.0) {
            return Err("output_scale and state_scale must be positive".into());
        }
        Ok(())
    }

    /// Every tensor of a model of these sizes with its shape.
    pub fn tensor_shapes(&self) -> Shapes {
        let mut s = Shapes::new();
        match self.arch {
            DynamicsArch::Mlp => {
                let mut width = self.mlp_input();
                for (i, &h) in self.hidden.iter().chain([self.horizon * 3].iter()).enumerate() {
                    linear(&mut s, &format!("dynamics.layers.{i}"), width, h);
                    width = h;
                }
            }
            DynamicsArch::Lstm => {
                let h = self.hidden[0];
                linear(&mut s, "dynamics.layers.0", h, 3);
                lstm(&mut s, "dynamics.lstm", self.action_dim, h);
                linear(&mut s, "dynamics.init", self.state_dim.max(1), 2 * h);
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_layout_has_the_documented_shapes() {
        let p = PerceptionConfig::new();
        assert_eq!(p.conv_output_hw(), [5, 10]);
        let s = p.tensor_shapes();
        assert_eq!(s["encoder.conv1.weight"], [32, 3, 5, 5]);
        assert_eq!(s["encoder.dense.0.weight"], [256, 64 * 5 * 10]);
        assert_eq!(s["head.lstm.weight_ih"], [256, 16]);
        assert_eq!(s["head.out2.weight"], [1, 32]);
        assert_eq!(s.len(), 6 + 8 + 4 + 3 + 4);
        let a = PerceptionConfig::new().with_attention(true);
        let s = a.tensor_shapes();
        assert_eq!(s["head.attend.weight"], [50, 16]);
        assert_eq!(s["head.lstm.weight_ih"], [256, 16 + 64]);
        assert_eq!(s.len(), 6 + 8 + 4 + 2 + 3 + 4);
        let json = serde_json::to_string(&p).expect("serialises");
        assert!(!json.contains("attention"), "models without attention keep their config");
        let d = DynamicsConfig::new(10, 2, 2, vec![0.0, -1.0], vec![1.0, 1.0]);
        let s = d.tensor_shapes();
        assert_eq!(s["dynamics.layers.0.weight"], [128, 22]);
        assert_eq!(s["dynamics.layers.2.weight"], [30, 128]);
    }

    #[test]
    fn legacy_json_reads_with_the_defaults_and_bad_sizes_are_named() {
        let p: PerceptionConfig =
            serde_json::from_str(r#"{"horizon": 8, "pose_scale": [1, 2, 3]}"#).unwrap();
        assert_eq!(p.image_hw, LEGACY_IMAGE_HW);
        assert_eq!(p.horizon, 8);
        assert!(p.with_image_hw([10, 96]).check().unwrap_err().contains("image_hw"));
        let mut p = PerceptionConfig::new();
        p.lstm_hidden = 32;
        assert!(p.check().unwrap_err().contains("lstm_hidden"));
        let d = DynamicsConfig::new(4, 1, 1, vec![1.0], vec![0.0]);
        assert!(d.check().unwrap_err().contains("action_high"));
    }
}
