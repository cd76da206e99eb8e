//! The packed weight layout the plan-time evaluators read: one contiguous `f32` buffer per model,
//! built deterministically from a model directory's `weights.safetensors` and `config.json`
//! (the PyTorch-layout tensors documented in `hint_format::weights`). The GPU evaluator uploads
//! the same buffer as one storage buffer, so the offsets below are the whole interface.
//!
//! Every dense layer is stored as its weight **transposed to `[in][out]`** (row-major, so a block
//! of samples `[n][in]` times it is a plain row-major product) followed by its bias `[out]`.
//! Constant affine steps are folded in at pack time (in f64), so a kernel only multiplies, adds
//! and applies activations:
//!
//! Perception buffer, in this order:
//! 1. `conv{1,2,3}`: weight `[(ky, kx, c_in)][c_out]`, bias `[c_out]`. Activations are
//!    channel-last (`[row][col][channel]`, the camera's own byte order), valid padding, stride 2.
//! 2. `dense.{i}`: `[in][out]` + bias; the rows of `dense.0` are permuted from PyTorch's
//!    `[C][H][W]` flatten order to the channel-last order. ReLU after layers 0 and 2 (as trained).
//!    The last layer's output is `h0 ++ c0`.
//! 3. `pose.{i}` for all but the last pose-branch layer, ReLU after each; `1 / pose_scale` is folded
//!    into the first layer's rows (the kernels take pose changes in metres and radians).
//! 4. `attend` `[pose_embed][cells]` + bias, only with attention
//!    ([`PerceptionConfig::attention`]): softmax logits over the last convolution's cells from
//!    the pose embedding (the input of the last pose-branch layer, which is folded away below;
//!    `1 / pose_scale` folded in when that input is the pose changes themselves).
//! 5. `lstm`: `[(embed + hidden)][4 * hidden]` + bias, gate order i, f, g, o. Rows `0..embed`
//!    take the LSTM's input: the pose embedding (`pose_embed` rows), then with attention the
//!    attended image features (`features` rows); rows `embed..` the previous `h`. The last
//!    pose-branch layer (linear, no activation) is folded into the pose embedding's rows:
//!    `W_ih (P x + p) = (W_ih P) x + W_ih p`.
//! 6. `out1` `[hidden][head_hidden]` + bias (ReLU), `out2` `[head_hidden][1]` + bias (logit).
//!
//! An image embedding is `h0 ++ c0`, with attention followed by the last convolution's map
//! channel-last (`[cells][features]`, cell `row * cols + col`).
//!
//! Dynamics buffer: `layers.{i}` `[in][out]` + bias, ReLU between layers; the input is the raw
//! `[state, a_0, ..., a_{H-1}]` (the state scale and the action normalisation `(a - mid) / half`
//! are folded into layer 0) and the output is the raw `[H][dx, dy, dyaw]` (the output scale is
//! folded into the last layer).

use hint_format::config::{DynamicsArch, DynamicsConfig, PerceptionConfig};
use hint_format::weights::{NamedTensor, TensorMap};

/// Where one dense layer lives in a packed buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DenseRef {
    /// Input width (rows of the stored weight).
    pub input: usize,
    /// Output width.
    pub output: usize,
    /// Offset of the `[input][output]` weight.
    pub weight: usize,
    /// Offset of the `[output]` bias.
    pub bias: usize,
}

impl DenseRef {
    /// The weight, `[input][output]` row-major.
    pub fn weight<'a>(&self, buffer: &'a [f32]) -> &'a [f32] {
        &buffer[self.weight..self.weight + self.input * self.output]
    }

    /// The bias.
    pub fn bias<'a>(&self, buffer: &'a [f32]) -> &'a [f32] {
        &buffer[self.bias..self.bias + self.output]
    }
}

/// A convolution in a packed buffer (stride 2, valid padding, channel-last).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvRef {
    /// Kernel size.
    pub kernel: usize,
    /// Input channels.
    pub in_channels: usize,
    /// Input `[rows, cols]`.
    pub in_hw: [usize; 2],
    /// Output `[rows, cols]`.
    pub out_hw: [usize; 2],
    /// The layer as a dense product over `(ky, kx, c_in)` patches.
    pub dense: DenseRef,
}

/// Packing failed: the model does not have the tensors or sizes its config promises.
#[derive(Debug, thiserror::Error)]
#[error("{model}: {message}")]
pub struct PackError {
    /// Which model (directory or name).
    pub model: String,
    /// What is wrong.
    pub message: String,
}

/// `v` as f32, with subnormal values flushed to zero. Weight decay leaves many weights of a
/// long-trained model at subnormal magnitudes (a fifth of one fine-tuned perception model's);
/// they change no sum by anything a float can hold, but every product with one takes the slow
/// path on x86 and made whole plans six times slower.
fn flush(v: f64) -> f32 {
    let f = v as f32;
    if f.abs() < f32::MIN_POSITIVE { 0.0 } else { f }
}

struct Builder<'a> {
    model: &'a str,
    tensors: &'a TensorMap,
    buffer: Vec<f32>,
}

impl Builder<'_> {
    fn err(&self, message: impl Into<String>) -> PackError {
        PackError { model: self.model.to_string(), message: message.into() }
    }

    /// A PyTorch `[out, in]` weight and `[out]` bias as f64, shape-checked.
    fn linear(&self, prefix: &str) -> Result<(Vec<Vec<f64>>, Vec<f64>), PackError> {
        let w = self.tensor(&format!("{prefix}.weight"))?;
        let b = self.tensor(&format!("{prefix}.bias"))?;
        let &[out, inp] = w.shape.as_slice() else {
            return Err(self.err(format!("{prefix}.weight has shape {:?}, expected 2-D", w.shape)));
        };
        if b.shape != [out] {
            return Err(
                self.err(format!("{prefix}.bias has shape {:?}, expected [{out}]", b.shape))
            );
        }
        let rows = (0..out)
            .map(|o| w.data[o * inp..(o + 1) * inp].iter().map(|&v| v as f64).collect())
            .collect();
        Ok((rows, b.data.iter().map(|&v| v as f64).collect()))
    }

    fn tensor(&self, name: &str) -> Result<&NamedTensor, PackError> {
        self.tensors.get(name).ok_or_else(|| self.err(format!("tensor '{name}' is missing")))
    }

    /// Appends a layer given as `w[out][in]`, `b[out]`; stored transposed.
    fn push(&mut self, w: &[Vec<f64>], b: &[f64]) -> DenseRef {
        let (output, input) = (w.len(), w.first().map_or(0, Vec::len));
        let weight = self.buffer.len();
        for i in 0..input {
            for row in w {
                self.buffer.push(flush(row[i]));
            }
        }
        let bias = self.buffer.len();
        self.buffer.extend(b.iter().map(|&v| flush(v)));
        DenseRef { input, output, weight, bias }
    }
}

/// The perception model in the packed layout.
#[derive(Clone, Debug)]
pub struct PackedPerception {
    /// The whole model, laid out as the module docs say.
    pub buffer: Vec<f32>,
    /// Horizon H the head was trained for.
    pub horizon: usize,
    /// Camera image `[rows, cols]` (3 bytes a pixel), from the model's config.
    pub image_hw: [usize; 2],
    /// Input channels: 3, or 6 with the previous frame (current frame's channels first).
    pub in_channels: usize,
    /// The three convolutions.
    pub conv: Vec<ConvRef>,
    /// Encoder dense layers.
    pub dense: Vec<DenseRef>,
    /// Pose-branch layers with ReLU (may be empty).
    pub pose: Vec<DenseRef>,
    /// LSTM cell, `[embed + hidden][4 hidden]`.
    pub lstm: DenseRef,
    /// Output hidden layer.
    pub out1: DenseRef,
    /// Output logit.
    pub out2: DenseRef,
    /// LSTM hidden size.
    pub hidden: usize,
    /// Width of the LSTM's input besides `h`: the pose embedding, then the attended features.
    pub embed: usize,
    /// Width of the pose embedding (`embed` without attention).
    pub pose_embed: usize,
    /// The attention logits layer, `[pose_embed][cells]`, with attention.
    pub attend: Option<DenseRef>,
    /// Channels of an attended feature (0 without attention).
    pub features: usize,
}

impl PackedPerception {
    /// Packs a perception model.
    ///
    /// # Errors
    /// [`PackError`] naming the missing or mis-shaped tensor.
    pub fn pack(
        model: &str,
        config: &PerceptionConfig,
        tensors: &TensorMap,
    ) -> Result<Self, PackError> {
        let mut b = Builder { model, tensors, buffer: Vec::new() };
        config.check().map_err(|e| b.err(e))?;
        let in_channels = config.in_channels();
        let mut conv = Vec::new();
        let mut hw = config.image_hw;
        let mut channels = in_channels;
        for (i, kernel) in [5usize, 3, 3].into_iter().enumerate() {
            let name = format!("encoder.conv{}", i + 1);
            let w = b.tensor(&format!("{name}.weight"))?.clone();
            let bias = b.tensor(&format!("{name}.bias"))?.clone();
            let out_c = config.conv_channels[i];
            if w.shape != [out_c, channels, kernel, kernel] || bias.shape != [out_c] {
                return Err(b.err(format!(
                    "{name} has shapes {:?}/{:?}, expected [{out_c}, {channels}, {kernel}, {kernel}]/[{out_c}]",
                    w.shape, bias.shape
                )));
            }
            // Rows in (ky, kx, c) order.
            let rows: Vec<Vec<f64>> = (0..out_c)
                .map(|o| {
                    let mut r = Vec::with_capacity(kernel * kernel * channels);
                    for ky in 0..kernel {
                        for kx in 0..kernel {
                            for c in 0..channels {
                                r.push(
                                    w.data[((o * channels + c) * kernel + ky) * kernel + kx] as f64,
                                );
                            }
                        }
                    }
                    r
                })
                .collect();
            let biasv: Vec<f64> = bias.data.iter().map(|&v| v as f64).collect();
            let out_hw = hw.map(|n| (n - kernel) / 2 + 1);
            conv.push(ConvRef {
                kernel,
                in_channels: channels,
                in_hw: hw,
                out_hw,
                dense: b.push(&rows, &biasv),
            });
            hw = out_hw;
            channels = out_c;
        }
        let mut dense = Vec::new();
        for i in 0..config.dense.len() {
            let (mut w, bias) = b.linear(&format!("encoder.dense.{i}"))?;
            if i == 0 {
                let [rows, cols] = hw;
                if w[0].len() != rows * cols * channels {
                    return Err(b.err(format!(
                        "encoder.dense.0 takes {} inputs, the convolutions give {}",
                        w[0].len(),
                        rows * cols * channels
                    )));
                }
                for row in &mut w {
                    let torch = row.clone();
                    for y in 0..rows {
                        for x in 0..cols {
                            for c in 0..channels {
                                row[(y * cols + x) * channels + c] =
                                    torch[(c * rows + y) * cols + x];
                            }
                        }
                    }
                }
            }
            dense.push(b.push(&w, &bias));
        }
        let hidden = config.lstm_hidden;
        // Pose branch: the first layer absorbs 1 / pose_scale; the last is folded into the LSTM.
        let n_pose = config.pose_embed.len();
        let mut pose_layers = Vec::new();
        for i in 0..n_pose {
            pose_layers.push(b.linear(&format!("head.pose.{i}"))?);
        }
        let scale_inputs = |w: &mut Vec<Vec<f64>>| {
            for row in w.iter_mut() {
                for (v, s) in row.iter_mut().zip(config.pose_scale) {
                    *v /= s as f64;
                }
            }
        };
        let (mut w_ih, b_ih) = {
            let w = b.tensor("head.lstm.weight_ih")?;
            let bias = b.tensor("head.lstm.bias")?;
            let inp = config.pose_embed.last().copied().unwrap_or(3) + config.attention_features();
            if w.shape != [4 * hidden, inp] || bias.shape != [4 * hidden] {
                return Err(b.err(format!(
                    "head.lstm.weight_ih/bias have shapes {:?}/{:?}, expected [{}, {inp}]/[{}]",
                    w.shape,
                    bias.shape,
                    4 * hidden,
                    4 * hidden
                )));
            }
            let rows: Vec<Vec<f64>> = (0..4 * hidden)
                .map(|g| w.data[g * inp..(g + 1) * inp].iter().map(|&v| v as f64).collect())
                .collect();
            (rows, bias.data.iter().map(|&v| v as f64).collect::<Vec<f64>>())
        };
        let mut b_gates = b_ih;
        let mut pose = Vec::new();
        let features = config.attention_features();
        let mut attend = None;
        if let Some((p_w, p_b)) = pose_layers.pop() {
            // gates = W_ih (P e + p) + b  ->  (W_ih P) e + (W_ih p + b); the attended features'
            // columns (after the pose embedding's) stay as they are.
            let emb_last = p_w.len();
            let mut folded = vec![vec![0.0f64; p_w[0].len() + features]; 4 * hidden];
            for g in 0..4 * hidden {
                for (k, prow) in p_w.iter().enumerate() {
                    for (j, v) in prow.iter().enumerate() {
                        folded[g][j] += w_ih[g][k] * v;
                    }
                    b_gates[g] += w_ih[g][k] * p_b[k];
                }
                folded[g][p_w[0].len()..].copy_from_slice(&w_ih[g][emb_last..]);
            }
            w_ih = folded;
            for (i, (mut w, bias)) in pose_layers.into_iter().enumerate() {
                if i == 0 {
                    scale_inputs(&mut w);
                }
                pose.push(b.push(&w, &bias));
            }
            if config.attention {
                let (mut w, bias) = b.linear("head.attend")?;
                let expect = p_w[0].len();
                if w.len() != config.attention_cells() || w[0].len() != expect {
                    return Err(b.err(format!(
                        "head.attend has shape [{}, {}], expected [{}, {expect}]",
                        w.len(),
                        w[0].len(),
                        config.attention_cells()
                    )));
                }
                if n_pose == 1 {
                    scale_inputs(&mut w);
                }
                attend = Some(b.push(&w, &bias));
            }
            if n_pose == 1 {
                scale_inputs(&mut w_ih);
            }
        } else {
            scale_inputs(&mut w_ih);
        }
        let embed = w_ih[0].len();
        let pose_embed = embed - features;
        let w_hh = b.tensor("head.lstm.weight_hh")?;
        if w_hh.shape != [4 * hidden, hidden] {
            return Err(b.err(format!(
                "head.lstm.weight_hh has shape {:?}, expected [{}, {hidden}]",
                w_hh.shape,
                4 * hidden
            )));
        }
        let gates: Vec<Vec<f64>> = (0..4 * hidden)
            .map(|g| {
                let mut r = w_ih[g].clone();
                r.extend(w_hh.data[g * hidden..(g + 1) * hidden].iter().map(|&v| v as f64));
                r
            })
            .collect();
        let lstm = b.push(&gates, &b_gates);
        let (w1, b1) = b.linear("head.out1")?;
        let out1 = b.push(&w1, &b1);
        let (w2, b2) = b.linear("head.out2")?;
        let out2 = b.push(&w2, &b2);
        if out1.input != hidden || out2.input != out1.output || out2.output != 1 {
            return Err(b.err("head.out1/out2 do not chain hidden -> head_hidden -> 1"));
        }
        if dense.last().map(|d| d.output) != Some(2 * hidden) {
            return Err(b.err("the encoder's last dense layer must give 2 * lstm_hidden values"));
        }
        Ok(Self {
            buffer: b.buffer,
            horizon: config.horizon,
            image_hw: config.image_hw,
            in_channels,
            conv,
            dense,
            pose,
            lstm,
            out1,
            out2,
            hidden,
            embed,
            pose_embed,
            attend,
            features,
        })
    }

    /// Bytes of one camera frame (`rows * cols * 3`).
    pub fn frame_bytes(&self) -> usize {
        self.image_hw[0] * self.image_hw[1] * 3
    }

    /// Values of one network input (`rows * cols * in_channels`): a frame, or two stacked.
    pub fn image_floats(&self) -> usize {
        self.image_hw[0] * self.image_hw[1] * self.in_channels
    }

    /// Length of an image embedding (`h0 ++ c0`, with attention followed by the map).
    pub fn embedding_len(&self) -> usize {
        2 * self.hidden + self.cells() * self.features
    }

    /// Cells of the map the head attends over (0 without attention).
    pub fn cells(&self) -> usize {
        self.attend.map_or(0, |a| a.output)
    }
}

/// A dynamics model in the packed layout.
#[derive(Clone, Debug)]
pub struct PackedDynamics {
    /// The whole model, laid out as the module docs say.
    pub buffer: Vec<f32>,
    /// Horizon H.
    pub horizon: usize,
    /// State length.
    pub state_dim: usize,
    /// Action length.
    pub action_dim: usize,
    /// Lower action bounds.
    pub action_low: Vec<f32>,
    /// Upper action bounds.
    pub action_high: Vec<f32>,
    /// MLP layers, ReLU between.
    pub layers: Vec<DenseRef>,
    /// The tightest curvature the robot turns at, `[right, left]` (1/m), which the reward's
    /// cost-to-go assumes ([`crate::reward::cost_to_go`]): measured when a repository is loaded
    /// ([`crate::models::measure_turning`]); `[0, 0]` (goes straight) until then.
    pub turning: [f32; 2],
    /// The layers' weights in bf16 for the CPU evaluator's bf16 path, packed on first use.
    bf16: std::sync::OnceLock<Vec<crate::eval::cpu::bf16::PackedBf16>>,
}

impl PackedDynamics {
    /// The layers' weights rounded to bf16 and packed (once, on the first call).
    pub fn bf16_layers(&self) -> &[crate::eval::cpu::bf16::PackedBf16] {
        self.bf16.get_or_init(|| {
            self.layers
                .iter()
                .map(|l| {
                    crate::eval::cpu::bf16::PackedBf16::pack(
                        l.weight(&self.buffer),
                        l.input,
                        l.output,
                    )
                })
                .collect()
        })
    }

    /// Packs an MLP dynamics model.
    ///
    /// # Errors
    /// [`PackError`] if the model is not an MLP or its tensors do not match its config.
    pub fn pack(
        model: &str,
        config: &DynamicsConfig,
        tensors: &TensorMap,
    ) -> Result<Self, PackError> {
        let mut b = Builder { model, tensors, buffer: Vec::new() };
        config.check().map_err(|e| b.err(e))?;
        if config.arch != DynamicsArch::Mlp {
            return Err(
                b.err("the plan-time evaluators run MLP dynamics models only (arch is lstm)")
            );
        }
        let n = config.hidden.len() + 1;
        let (s, a, h) = (config.state_dim, config.action_dim, config.horizon);
        let mut layers = Vec::new();
        for i in 0..n {
            let (mut w, mut bias) = b.linear(&format!("dynamics.layers.{i}"))?;
            if i == 0 {
                if w[0].len() != s + h * a {
                    return Err(b.err(format!(
                        "dynamics.layers.0 takes {} inputs, expected {}",
                        w[0].len(),
                        s + h * a
                    )));
                }
                for (row, bo) in w.iter_mut().zip(bias.iter_mut()) {
                    for (j, v) in row.iter_mut().enumerate() {
                        if j < s {
                            *v /= config.state_scale.get(j).copied().unwrap_or(1.0) as f64;
                        } else {
                            let c = (j - s) % a;
                            let lo = config.action_low[c] as f64;
                            let hi = config.action_high[c] as f64;
                            let (mid, half) = ((lo + hi) / 2.0, (hi - lo) / 2.0);
                            // w (x - mid) / half = (w / half) x - w mid / half
                            *v /= half;
                            *bo -= *v * mid;
                        }
                    }
                }
            }
            if i + 1 == n {
                if w.len() != h * 3 {
                    return Err(b.err(format!(
                        "the last dynamics layer gives {} outputs, expected {}",
                        w.len(),
                        h * 3
                    )));
                }
                for (o, (row, bo)) in w.iter_mut().zip(bias.iter_mut()).enumerate() {
                    let scale = config.output_scale[o % 3] as f64;
                    row.iter_mut().for_each(|v| *v *= scale);
                    *bo *= scale;
                }
            }
            layers.push(b.push(&w, &bias));
        }
        for pair in layers.windows(2) {
            if pair[0].output != pair[1].input {
                return Err(b.err("dynamics layers do not chain"));
            }
        }
        Ok(Self {
            buffer: b.buffer,
            horizon: h,
            state_dim: s,
            action_dim: a,
            action_low: config.action_low.clone(),
            action_high: config.action_high.clone(),
            layers,
            turning: [0.0, 0.0],
            bf16: std::sync::OnceLock::new(),
        })
    }

    /// Input width of the first layer: `state_dim + horizon * action_dim`.
    pub fn input_len(&self) -> usize {
        self.state_dim + self.horizon * self.action_dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tensors of `shapes` with every third value `fill`.
    fn tensors(shapes: hint_format::config::Shapes, fill: f32) -> TensorMap {
        hint_format::testkit::tensors_of(&shapes)
            .into_iter()
            .map(|mut t| {
                t.data.iter_mut().step_by(3).for_each(|v| *v = fill);
                (t.name.clone(), t)
            })
            .collect()
    }

    #[test]
    fn subnormal_weights_are_packed_as_zero() {
        let tiny = f32::MIN_POSITIVE / 8.0;
        assert!(tiny > 0.0 && tiny.is_subnormal());
        let pc = PerceptionConfig::new().with_horizon(3);
        let p = PackedPerception::pack("p", &pc, &tensors(pc.tensor_shapes(), tiny)).unwrap();
        let dc = DynamicsConfig::new(3, 0, 1, vec![-1.0], vec![1.0]).with_hidden(vec![8]);
        let d = PackedDynamics::pack("d", &dc, &tensors(dc.tensor_shapes(), tiny)).unwrap();
        for (what, buffer) in [("perception", &p.buffer), ("dynamics", &d.buffer)] {
            assert!(!buffer.iter().any(|v| v.is_subnormal()), "{what} keeps a subnormal weight");
            assert!(buffer.contains(&0.0), "{what}: the tiny weights became zeros");
        }
    }

    #[test]
    fn attention_packs_its_layer_and_names_what_is_missing() {
        let pc = PerceptionConfig::new().with_attention(true);
        let p = PackedPerception::pack("p", &pc, &tensors(pc.tensor_shapes(), 0.1)).unwrap();
        assert_eq!((p.pose_embed, p.features, p.embed, p.cells()), (16, 64, 80, 50));
        assert_eq!(p.attend.map(|a| (a.input, a.output)), Some((16, 50)));
        assert_eq!(p.lstm.input, 80 + 64);
        assert_eq!(p.embedding_len(), 128 + 50 * 64);
        // A model without attention, served with a config that asks for it.
        let plain = tensors(PerceptionConfig::new().tensor_shapes(), 0.1);
        let e = PackedPerception::pack("m", &pc, &plain).unwrap_err().to_string();
        assert!(e.contains("head.lstm.weight_ih"), "{e}");
        let mut no_attend = tensors(pc.tensor_shapes(), 0.1);
        no_attend.remove("head.attend.weight");
        let e = PackedPerception::pack("m", &pc, &no_attend).unwrap_err().to_string();
        assert!(e.contains("head.attend.weight") && e.starts_with("m:"), "{e}");
    }
}
