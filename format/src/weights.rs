//! The weight layout shared by training, `weights.safetensors`, PyTorch and the plan-time
//! evaluators. All tensors are float32, little-endian, in PyTorch's layouts:
//!
//! | tensor | shape | meaning |
//! |---|---|---|
//! | `encoder.conv{1,2,3}.weight` | `[out, in, k, k]` | convolutions (stride 2, valid) |
//! | `encoder.conv{1,2,3}.bias` | `[out]` | |
//! | `encoder.dense.{i}.weight` | `[out, in]` | dense layer i (`y = W x + b`); input of `dense.0` is the conv output flattened in `[C][H][W]` order |
//! | `encoder.dense.{i}.bias` | `[out]` | |
//! | `head.pose.{i}.weight`, `.bias` | `[out, in]`, `[out]` | pose-change branch |
//! | `head.lstm.weight_ih` | `[4h, in]` | LSTM input weights, gate order i, f, g, o (as `torch.nn.LSTMCell`) |
//! | `head.lstm.weight_hh` | `[4h, h]` | LSTM recurrent weights |
//! | `head.lstm.bias` | `[4h]` | LSTM bias (`bias_ih`; PyTorch's `bias_hh` is zero) |
//! | `head.out1.weight`, `.bias` | `[32, h]`, `[32]` | output MLP hidden layer |
//! | `head.out2.weight`, `.bias` | `[1, 32]`, `[1]` | collision logit |
//! | `dynamics.layers.{i}.weight`, `.bias` | `[out, in]`, `[out]` | dynamics MLP; input `[s / state_scale, (a - mid) / half ...]`, output `* output_scale` |
//! | `dynamics.lstm.*`, `dynamics.init.*` | as above | LSTM dynamics only |
//!
//! Activations: ReLU after every convolution, after encoder dense layers 0 and 2 (BADGR's
//! `256 ReLU, 128, 128 ReLU, 128`), after every pose-branch layer but the last, after `out1`,
//! and between dynamics MLP layers. The encoder's last dense output is `h0 ++ c0`.

use std::collections::{BTreeMap, HashMap};

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

/// A tensor with its name, as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedTensor {
    /// Name in the table above.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// Tensors by name.
pub type TensorMap = BTreeMap<String, NamedTensor>;

/// Serializes tensors to safetensors bytes. Subnormal values (below 1.2e-38: weight decay leaves
/// many, and every product with one takes the CPU's slow path in any framework that reads the
/// file) are written as zero of the same sign.
pub fn encode(tensors: &[NamedTensor], info: HashMap<String, String>) -> Vec<u8> {
    let flush = |v: f32| if v.is_subnormal() { 0.0f32.copysign(v) } else { v };
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|t| {
            let data = t.data.iter().flat_map(|&v| flush(v).to_le_bytes()).collect();
            (t.name.clone(), t.shape.clone(), data)
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(n, s, b)| {
            (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).expect("sizes match"))
        })
        .collect();
    safetensors::serialize(views, Some(info)).expect("tensors serialize")
}

/// Parses safetensors bytes; every tensor must be finite float32.
///
/// # Errors
/// A message naming the tensor that is wrong.
pub fn decode(bytes: &[u8]) -> Result<TensorMap, String> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| format!("not a readable safetensors file: {e}"))?;
    let mut out = TensorMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(format!("tensor '{name}' is {:?}, expected F32", view.dtype()));
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(format!("tensor '{name}' has a non-finite value at index {i}"));
        }
        out.insert(name.clone(), NamedTensor { name, shape: view.shape().to_vec(), data });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_round_trip_and_non_finite_values_are_named() {
        let t = NamedTensor { name: "a.weight".into(), shape: vec![2, 3], data: vec![0.5; 6] };
        let bytes = encode(std::slice::from_ref(&t), HashMap::new());
        assert_eq!(decode(&bytes).unwrap()["a.weight"], t);
        let bad = NamedTensor { data: vec![0.0, f32::INFINITY, 0.0, 0.0, 0.0, 0.0], ..t };
        let e = decode(&encode(&[bad], HashMap::new())).unwrap_err();
        assert!(e.contains("a.weight") && e.contains("non-finite"), "{e}");
        assert!(decode(&bytes[..bytes.len() - 3]).is_err());
    }

    #[test]
    fn subnormal_weights_are_written_as_zero() {
        let tiny = f32::MIN_POSITIVE / 4.0;
        let t = NamedTensor {
            name: "w".into(),
            shape: vec![4],
            data: vec![tiny, -tiny, f32::MIN_POSITIVE, 0.25],
        };
        let back = &decode(&encode(&[t], HashMap::new())).unwrap()["w"].data;
        assert_eq!(back, &[0.0, -0.0, f32::MIN_POSITIVE, 0.25]);
        assert!(back[1].is_sign_negative(), "the sign is kept");
    }
}
