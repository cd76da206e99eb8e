// The image encoder on the device: one dispatch per layer, one invocation per output value of
// one image (dispatch (ceil(outputs / 64), images, 1)). Convolutions are stride 2, valid,
// channel-last with weights [(ky, kx, c)][out_c]; dense layers [in][out]. Activations ping-pong
// between two regions of each image's slice of `act`; the host writes the image (scaled to
// [-1, 1]) into region 0 and reads the embedding `h0 ++ c0` back from the last layer's region
// (with attention also the last convolution's map, from a region the dense layers leave alone).
// Twin: `encode_image` in engine/src/eval/cpu/encode.rs (im2col + gemm there, same sums).
// Needs layout.wgsl in front.

struct EncodePass {
    // 0: convolution `layer`; 1: dense `layer`
    kind: u32,
    layer: u32,
    src: u32,
    dst: u32,
    // floats per image in `act`
    stride: u32,
    relu: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> enc: EncodePass;
@group(0) @binding(1) var<storage, read> perception_layout: Perception;
@group(0) @binding(2) var<storage, read> perception: array<f32>;
@group(0) @binding(3) var<storage, read_write> act: array<f32>;

@compute @workgroup_size(64)
fn encode(@builtin(global_invocation_id) gid: vec3<u32>) {
    let base = gid.y * enc.stride;
    let o = gid.x;
    var acc = 0.0;
    if (enc.kind == ENCODE_CONV) {
        let cv = perception_layout.conv[enc.layer];
        if (o >= cv.out_h * cv.out_w * cv.out_c) {
            return;
        }
        let co = o % cv.out_c;
        let px = (o / cv.out_c) % cv.out_w;
        let py = o / (cv.out_c * cv.out_w);
        acc = perception[cv.bias + co];
        for (var ky = 0u; ky < cv.kernel; ky++) {
            for (var kx = 0u; kx < cv.kernel; kx++) {
                let src = base + enc.src + ((2u * py + ky) * cv.in_w + 2u * px + kx) * cv.in_c;
                let row = (ky * cv.kernel + kx) * cv.in_c;
                for (var ci = 0u; ci < cv.in_c; ci++) {
                    acc += act[src + ci] * perception[cv.weight + (row + ci) * cv.out_c + co];
                }
            }
        }
    } else {
        let d = perception_layout.dense[enc.layer];
        if (o >= d.output) {
            return;
        }
        acc = perception[d.bias + o];
        for (var i = 0u; i < d.input; i++) {
            acc += act[base + enc.src + i] * perception[d.weight + i * d.output + o];
        }
    }
    if (enc.relu == 1u) {
        acc = max(acc, 0.0);
    }
    act[base + enc.dst + o] = acc;
}
