//! The image encoder on the device (`shaders/encode.wgsl`): the frames of a batch as
//! activations in `[-1, 1]`, then one dispatch per convolution and dense layer for all images.
//! With an ensemble each image is encoded once per view (as taken, mirrored, zoomed:
//! [`crate::eval::views`]), and its embedding is theirs concatenated in embedding order.

use super::layout::{ENCODE_CONV, ENCODE_DENSE, EncodePass};
use super::{ENCODE_WG, GpuEvaluator};
use crate::eval::views::View;
use crate::eval::{EvalError, ImageInput, check_images};

impl GpuEvaluator {
    /// Encodes a batch of images: one dispatch per encoder layer for all of them.
    pub(super) fn encode_images(
        &self,
        images: &[ImageInput<'_>],
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        let p = &*self.perception;
        check_images(p, images)?;
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let list = self.views.list();
        if list.len() == 1 {
            return self.encode_views(images);
        }
        let [rows, cols] = p.image_hw;
        let view_of = |view: View, f: &[u8]| {
            let mut out = Vec::new();
            view.frame(f, rows, cols, &mut out);
            out
        };
        // Every view of every image, in embedding order, image by image.
        let frames: Vec<(Vec<u8>, Option<Vec<u8>>)> = images
            .iter()
            .flat_map(|im| {
                list.iter()
                    .map(move |&v| (view_of(v, im.current), im.previous.map(|f| view_of(v, f))))
            })
            .collect();
        let views: Vec<ImageInput<'_>> = frames
            .iter()
            .map(|(cur, prev)| ImageInput { current: cur, previous: prev.as_deref() })
            .collect();
        let each = self.encode_views(&views)?;
        Ok(each.chunks(list.len()).map(|group| group.concat()).collect())
    }

    /// One embedding (`h0 ++ c0`, with attention followed by the last convolution's map) per
    /// image of `images`, checked already.
    fn encode_views(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        let p = &*self.perception;
        let _one =
            self.busy.lock().map_err(|_| EvalError::Backend("GPU evaluator poisoned".into()))?;
        let ctx = &*self.ctx;
        ctx.check()?;
        // Each image gets two regions of the largest activation (the image itself included), and
        // with attention a third, so that the dense layers leave the last convolution's map.
        let image = p.image_floats();
        let widest = p
            .conv
            .iter()
            .map(|c| c.out_hw[0] * c.out_hw[1] * c.dense.output)
            .chain(p.dense.iter().map(|d| d.output))
            .chain([image])
            .max()
            .unwrap_or(image);
        let attention = p.attend.is_some();
        let stride = if attention { 3 } else { 2 } * widest;
        let frame = p.frame_bytes();
        let mut act = vec![0.0f32; stride * images.len()];
        let mut stacked = Vec::new();
        for (i, im) in images.iter().enumerate() {
            let bytes: &[u8] = match (p.in_channels == 6, im.previous) {
                (true, Some(prev)) => {
                    stacked.resize(2 * frame, 0);
                    hint_format::image::stack_frames(im.current, prev, &mut stacked);
                    &stacked
                }
                _ => im.current,
            };
            for (dst, &b) in act[i * stride..i * stride + bytes.len()].iter_mut().zip(bytes) {
                *dst = b as f32 * (2.0 / 255.0) - 1.0;
            }
        }
        let act_buf = ctx.storage("activations", bytemuck::cast_slice(&act));
        let mut passes = Vec::new();
        let mut src = 0u32;
        let mut groups = Vec::new();
        for (i, c) in p.conv.iter().enumerate() {
            let dst = if src == 0 { widest as u32 } else { 0 };
            passes.push(EncodePass {
                kind: ENCODE_CONV,
                layer: i as u32,
                src,
                dst,
                stride: stride as u32,
                relu: 1,
                ..EncodePass::default()
            });
            groups.push((c.out_hw[0] * c.out_hw[1] * c.dense.output) as u32);
            src = dst;
        }
        let map = src;
        // The dense layers ping-pong between two regions: with attention the two the map is not
        // in.
        let free: Vec<u32> = if attention {
            (0..3).map(|r| r * widest as u32).filter(|&r| r != map).collect()
        } else {
            vec![0, widest as u32]
        };
        let n = p.dense.len();
        for (i, d) in p.dense.iter().enumerate() {
            let dst = if src == free[0] { free[1] } else { free[0] };
            let relu = (i % 2 == 0 && i + 1 < n) as u32;
            passes.push(EncodePass {
                kind: ENCODE_DENSE,
                layer: i as u32,
                src,
                dst,
                stride: stride as u32,
                relu,
                ..EncodePass::default()
            });
            groups.push(d.output as u32);
            src = dst;
        }
        let (uniforms, align) = self.uniform_slots(&passes);
        let group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("encode"),
            layout: &self.encode_bgl,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &uniforms,
                        offset: 0,
                        size: wgpu::BufferSize::new(size_of::<EncodePass>() as u64),
                    }),
                },
                wgpu::BindGroupEntry { binding: 1, resource: self.layout_buf.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 2, resource: self.weights.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 3, resource: act_buf.as_entire_binding() },
            ],
        });
        let mut commands = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("encode") });
        {
            let mut cpass = commands.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("encode"),
                timestamp_writes: None,
            });
            cpass.set_pipeline(&self.encode);
            for (i, outputs) in groups.iter().enumerate() {
                cpass.set_bind_group(0, &group, &[i as u32 * align]);
                cpass.dispatch_workgroups(outputs.div_ceil(ENCODE_WG), images.len() as u32, 1);
            }
        }
        let all = ctx.submit_and_read(commands, &act_buf, act.len())?;
        let state = 2 * p.hidden;
        let cells = p.embedding_len() - state;
        Ok((0..images.len())
            .map(|i| {
                let (at, map) = (i * stride + src as usize, i * stride + map as usize);
                let mut e = all[at..at + state].to_vec();
                e.extend_from_slice(&all[map..map + cells]);
                e
            })
            .collect())
    }
}
