//! An LSTM cell with PyTorch's gate order and parameter layout (`i, f, g, o`; `weight_ih`,
//! `weight_hh`, one bias), so the exported weights load into `torch.nn.LSTMCell` and the plan-time
//! evaluators read the same numbers.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;

/// One LSTM cell: `gates = W_ih x + b + W_hh h`, split into input, forget, cell and output gates.
#[derive(Module, Debug)]
pub struct LstmCell {
    /// `x -> 4h` with the bias.
    pub input: Linear,
    /// `h -> 4h` without bias.
    pub hidden: Linear,
}

impl LstmCell {
    /// A cell from `d_input` to `hidden` units; the forget-gate bias starts at 1 so that early
    /// training keeps the initial state (a common remedy for vanishing memory).
    pub fn new(d_input: usize, hidden: usize, device: &Device) -> Self {
        let mut input = LinearConfig::new(d_input, 4 * hidden).init(device);
        if let Some(bias) = input.bias.take() {
            let mut b: Vec<f32> =
                bias.val().into_data().convert::<f32>().try_to_vec().expect("f32 values");
            b[hidden..2 * hidden].fill(1.0);
            let t = Tensor::<1>::from_data(TensorData::new(b, [4 * hidden]), device);
            input.bias = Some(burn::module::Param::from_tensor(t));
        }
        let hidden_layer = LinearConfig::new(hidden, 4 * hidden).with_bias(false).init(device);
        Self { input, hidden: hidden_layer }
    }

    /// Hidden size.
    pub fn hidden_size(&self) -> usize {
        self.hidden.weight.dims()[0]
    }

    /// One step: `x` `[B, d_in]`, `h`, `c` `[B, hidden]` -> new `(h, c)`.
    pub fn forward(&self, x: Tensor<2>, h: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let gates = self.input.forward(x) + self.hidden.forward(h); // [B, 4h]
        let mut g = gates.chunk(4, 1).into_iter();
        let (i, f, cell, o) = (
            sigmoid(g.next().expect("4 gates")),
            sigmoid(g.next().expect("4 gates")),
            g.next().expect("4 gates").tanh(),
            sigmoid(g.next().expect("4 gates")),
        );
        let c = f * c + i * cell;
        let h = o * c.clone().tanh();
        (h, c)
    }
}
