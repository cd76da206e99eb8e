//! The image encoder on the CPU: three stride-2 convolutions as patch-matrix products
//! (im2col + gemm), then the dense layers; channel-last throughout, as the packed layout stores
//! the weights. Runs once per plan request, so it is kept simple rather than fused.

use super::gemm::{Mat, matmul};
use crate::eval::packed::{DenseRef, PackedPerception};

/// Buffers reused across images on one thread.
#[derive(Default)]
pub struct EncodeScratch {
    input: Vec<f32>,
    patches: Vec<f32>,
    output: Vec<f32>,
    map: Vec<f32>,
}

/// `out = bias + x W` for `rows` rows, then ReLU if asked.
fn dense_rows(
    buffer: &[f32],
    layer: &DenseRef,
    x: &[f32],
    rows: usize,
    relu: bool,
    out: &mut Vec<f32>,
) {
    let (i, o) = (layer.input, layer.output);
    out.clear();
    for _ in 0..rows {
        out.extend_from_slice(layer.bias(buffer));
    }
    matmul(out, o, Mat::dense(x, rows, i), Mat::dense(layer.weight(buffer), i, o), true);
    if relu {
        out.iter_mut().for_each(|v| *v = v.max(0.0));
    }
}

/// Encodes one image (`[54][96][C]` bytes, already stacked if the model takes two frames) into
/// `out` (`h0 ++ c0`, with attention followed by the last convolution's map, channel-last).
pub fn encode_image(p: &PackedPerception, image: &[u8], s: &mut EncodeScratch, out: &mut Vec<f32>) {
    let buf = &p.buffer;
    s.input.clear();
    s.input.extend(image.iter().map(|&b| b as f32 * (2.0 / 255.0) - 1.0));
    for conv in &p.conv {
        let [ih, iw] = conv.in_hw;
        let [oh, ow] = conv.out_hw;
        let (k, c) = (conv.kernel, conv.in_channels);
        // Patch rows in (ky, kx, c) order: each (ky) contributes k * c contiguous input values.
        s.patches.clear();
        s.patches.reserve(oh * ow * k * k * c);
        for y in 0..oh {
            for x in 0..ow {
                for ky in 0..k {
                    let row = (2 * y + ky) * iw + 2 * x;
                    s.patches.extend_from_slice(&s.input[row * c..(row + k) * c]);
                }
            }
        }
        debug_assert!(ih >= 2 * (oh - 1) + k);
        dense_rows(buf, &conv.dense, &s.patches, oh * ow, true, &mut s.output);
        std::mem::swap(&mut s.input, &mut s.output);
    }
    let mut map = std::mem::take(&mut s.map);
    map.clear();
    if p.attend.is_some() {
        map.extend_from_slice(&s.input);
    }
    let n = p.dense.len();
    for (i, layer) in p.dense.iter().enumerate() {
        dense_rows(buf, layer, &s.input, 1, i % 2 == 0 && i + 1 < n, &mut s.output);
        std::mem::swap(&mut s.input, &mut s.output);
    }
    out.clear();
    out.extend_from_slice(&s.input);
    out.extend_from_slice(&map);
    s.map = map;
}
