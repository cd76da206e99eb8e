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

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;
use serde::{Deserialize, Serialize};

use crate::lstm::LstmCell;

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

/// Sizes and normalisation of a dynamics model. Saved as `config.json` beside the weights.
#[derive(Config, Debug, PartialEq)]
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
    #[config(default = "DynamicsArch::Mlp")]
    pub arch: DynamicsArch,
    /// Hidden widths (MLP), or `[hidden]` (LSTM).
    #[config(default = "vec![128, 128]")]
    pub hidden: Vec<usize>,
    /// State components are divided by these.
    #[config(default = "Vec::new()")]
    pub state_scale: Vec<f32>,
    /// Network outputs are multiplied by these (dx, dy, dyaw).
    #[config(default = "[1.0, 1.0, 1.0]")]
    pub output_scale: [f32; 3],
}

impl DynamicsConfig {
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
            .any(|(l, h)| l.is_nan() || h.is_nan() || h <= l)
        {
            return Err("every action_high must exceed its action_low".into());
        }
        if self.state_scale.len() != self.state_dim {
            return Err(format!(
                "state_scale has {} entries, state_dim is {}",
                self.state_scale.len(),
                self.state_dim
            ));
        }
        if self.hidden.is_empty() || (self.arch == DynamicsArch::Lstm && self.hidden.len() != 1) {
            return Err("hidden must have one width per layer (exactly one for lstm)".into());
        }
        if !self.output_scale.iter().chain(&self.state_scale).all(|s| s.is_finite() && *s > 0.0) {
            return Err("output_scale and state_scale must be positive".into());
        }
        Ok(())
    }

    /// A freshly initialised model.
    ///
    /// # Panics
    /// When [`DynamicsConfig::check`] fails.
    pub fn init(&self, device: &Device) -> DynamicsModel {
        if let Err(e) = self.check() {
            panic!("invalid dynamics config: {e}");
        }
        let (mid, half): (Vec<f32>, Vec<f32>) = self
            .action_low
            .iter()
            .zip(&self.action_high)
            .map(|(l, h)| (0.5 * (l + h), 0.5 * (h - l)))
            .unzip();
        let norm = Normalisation {
            action_mid: mid,
            action_half: half,
            state_scale: self.state_scale.clone(),
            output_scale: self.output_scale.to_vec(),
        };
        match self.arch {
            DynamicsArch::Mlp => {
                let mut layers = Vec::new();
                let mut width = self.mlp_input();
                for &h in &self.hidden {
                    layers.push(LinearConfig::new(width, h).init(device));
                    width = h;
                }
                layers.push(LinearConfig::new(width, self.horizon * 3).init(device));
                DynamicsModel { layers, lstm: None, init: None, norm: norm.tensors(device) }
            }
            DynamicsArch::Lstm => {
                let h = self.hidden[0];
                DynamicsModel {
                    layers: vec![LinearConfig::new(h, 3).init(device)],
                    lstm: Some(LstmCell::new(self.action_dim, h, device)),
                    init: Some(LinearConfig::new(self.state_dim.max(1), 2 * h).init(device)),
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
