//! The per-robot dynamics model `f_dyn(s_t, a_{t:t+H}) -> dp_{t:t+H}`: pose changes relative to
//! the pose at `t` (robot frame at `t`: dx left, dy forward, dyaw right turn), cumulative, one
//! per horizon step.
//!
//! Two architectures, chosen by measuring held-out pose error (see `assets/models/default/README.md`):
//! - [`DynamicsArch::Mlp`]: an MLP over `[s_t, a_t, ..., a_{t+H-1}]` (normalised) that outputs all
//!   `H * 3` pose changes at once. This is what the plan-time evaluators implement.
//! - [`DynamicsArch::Lstm`]: an LSTM over the action sequence whose initial state comes from the
//!   state, one pose change per step. Kept for the comparison.
//!
//! Normalisation is part of the model: actions are mapped to `[-1, 1]` by the robot's bounds and
//! outputs are multiplied by `output_scale`, so callers pass raw actions and get metres/radians.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use crate::lstm::LstmCell;

pub use hint_format::config::{DynamicsArch, DynamicsConfig};

impl DynamicsModel {
    /// A freshly initialised model.
    ///
    /// # Panics
    /// When [`DynamicsConfig::check`] fails.
    pub fn init(config: &DynamicsConfig, device: &Device) -> DynamicsModel {
        if let Err(e) = config.check() {
            panic!("invalid dynamics config: {e}");
        }
        let (mid, half): (Vec<f32>, Vec<f32>) = config
            .action_low
            .iter()
            .zip(&config.action_high)
            .map(|(l, h)| (0.5 * (l + h), 0.5 * (h - l)))
            .unzip();
        let norm = Normalisation {
            action_mid: mid,
            action_half: half,
            state_scale: config.state_scale.clone(),
            output_scale: config.output_scale.to_vec(),
        };
        match config.arch {
            DynamicsArch::Mlp => {
                let mut layers = Vec::new();
                let mut width = config.mlp_input();
                for &h in &config.hidden {
                    layers.push(LinearConfig::new(width, h).init(device));
                    width = h;
                }
                layers.push(LinearConfig::new(width, config.horizon * 3).init(device));
                DynamicsModel { layers, lstm: None, init: None, norm: norm.tensors(device) }
            }
            DynamicsArch::Lstm => {
                let h = config.hidden[0];
                DynamicsModel {
                    layers: vec![LinearConfig::new(h, 3).init(device)],
                    lstm: Some(LstmCell::new(config.action_dim, h, device)),
                    init: Some(LinearConfig::new(config.state_dim.max(1), 2 * h).init(device)),
                    norm: norm.tensors(device),
                }
            }
        }
    }
}

struct Normalisation {
    action_mid: Vec<f32>,
    action_half: Vec<f32>,
    state_scale: Vec<f32>,
    output_scale: Vec<f32>,
}

impl Normalisation {
    fn tensors(self, device: &Device) -> NormTensors {
        let t = |v: Vec<f32>| {
            let n = v.len();
            burn::module::Param::from_tensor(Tensor::<1>::from_data(
                TensorData::new(v, [n]),
                device,
            ))
            .set_require_grad(false)
        };
        NormTensors {
            action_mid: t(self.action_mid),
            action_half: t(self.action_half),
            state_scale: if self.state_scale.is_empty() { None } else { Some(t(self.state_scale)) },
            output_scale: t(self.output_scale),
        }
    }
}

/// Constant normalisation vectors (not trained; stored as parameters so that they move with
/// the module between devices).
#[derive(Module, Debug)]
pub struct NormTensors {
    /// Middle of each action range.
    pub action_mid: burn::module::Param<Tensor<1>>,
    /// Half width of each action range.
    pub action_half: burn::module::Param<Tensor<1>>,
    /// Divisor per state component (absent when the state is empty).
    pub state_scale: Option<burn::module::Param<Tensor<1>>>,
    /// Multiplier per output component.
    pub output_scale: burn::module::Param<Tensor<1>>,
}

/// A dynamics model (see the module docs).
#[derive(Module, Debug)]
pub struct DynamicsModel {
    /// MLP layers (ReLU between), or the LSTM's per-step output layer.
    pub layers: Vec<Linear>,
    /// LSTM architecture only: the recurrent core.
    pub lstm: Option<LstmCell>,
    /// LSTM architecture only: state -> initial `(h, c)`.
    pub init: Option<Linear>,
    /// Normalisation constants.
    pub norm: NormTensors,
}

impl DynamicsModel {
    /// `state` `[B, S]` (S may be 0), `actions` `[B, H, A]` raw -> pose changes `[B, H, 3]`.
    pub fn forward(&self, state: Tensor<2>, actions: Tensor<3>) -> Tensor<3> {
        let [batch, horizon, a_dim] = actions.dims();
        let mid: Tensor<3> = self.norm.action_mid.val().reshape([1, 1, a_dim]);
        let half: Tensor<3> = self.norm.action_half.val().reshape([1, 1, a_dim]);
        let actions = (actions - mid) / half;
        let state = match &self.norm.state_scale {
            Some(scale) => {
                let s = state.dims()[1];
                Some(state / scale.val().reshape([1, s]))
            }
            None => None,
        };
        let scale: Tensor<3> = self.norm.output_scale.val().reshape([1, 1, 3]);
        let out = match (&self.lstm, &self.init) {
            (Some(lstm), Some(init)) => {
                let hidden = lstm.hidden_size();
                let s = state.unwrap_or_else(|| Tensor::zeros([batch, 1], &actions.device()));
                let hc = init.forward(s);
                let (mut h, mut c) =
                    (hc.clone().narrow(1, 0, hidden), hc.narrow(1, hidden, hidden));
                let mut outs = Vec::with_capacity(horizon);
                for t in 0..horizon {
                    let at: Tensor<2> = actions.clone().narrow(1, t, 1).squeeze_dim(1);
                    (h, c) = lstm.forward(at, h, c.clone());
                    outs.push(self.layers[0].forward(h.clone()).unsqueeze_dim::<3>(1)); // [B, 1, 3]
                }
                Tensor::cat(outs, 1)
            }
            _ => {
                let flat: Tensor<2> = actions.reshape([batch, horizon * a_dim]);
                let mut x = match state {
                    Some(s) => Tensor::cat(vec![s, flat], 1),
                    None => flat,
                };
                let n = self.layers.len();
                for (i, layer) in self.layers.iter().enumerate() {
                    x = layer.forward(x);
                    if i + 1 < n {
                        x = relu(x);
                    }
                }
                x.reshape([batch, horizon, 3])
            }
        };
        out * scale
    }
}
