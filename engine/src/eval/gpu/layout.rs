//! The structs the host shares with the shaders, `#[repr(C)]` + [`bytemuck::Pod`] so they upload
//! as bytes. Keep in sync with `shaders/layout.wgsl` (and `EncodePass` in `shaders/encode.wgsl`):
//! the test at the bottom parses those files with naga and checks every size and field offset.
//! The fields are documented once, in the WGSL.
#![allow(missing_docs)]

use bytemuck::{Pod, Zeroable};

use crate::eval::packed::{DenseRef, PackedDynamics, PackedPerception};

/// Most values per sampled sequence the shaders hold (`MAX_SEQ` in rollout.wgsl).
pub const MAX_SEQ: usize = 64;
/// Widest dynamics layer or input (`MAX_WIDTH`).
pub const MAX_WIDTH: usize = 256;
/// Largest LSTM hidden size (each invocation holds three such arrays).
pub const MAX_HIDDEN: usize = 256;
/// Widest pose embedding.
pub const MAX_EMBED: usize = 64;
/// Longest horizon.
pub const MAX_H: usize = 64;
/// Most MPPI iterations or CEM rounds in one device plan (`seeds` holds two words per round).
pub const MAX_ROUNDS: usize = 16;

/// `Pass.mode` values, named as in `shaders/layout.wgsl` (checked by a test).
/// Sequences given in `samples`.
pub const MODE_EVALUATE: u32 = 0;
/// Draw smoothed Gaussian noise around the MPPI mean.
pub const MODE_MPPI: u32 = 1;
/// CEM's first round: uniform over the bounds (warm start as sample 0).
pub const MODE_CEM_UNIFORM: u32 = 2;
/// CEM's later rounds: mean + L z.
pub const MODE_CEM_GAUSSIAN: u32 = 3;
/// Evaluate the MPPI mean into the result slot.
pub const MODE_PLAN_MEAN: u32 = 4;
/// Evaluate the CEM best sequence into the result slot.
pub const MODE_PLAN_BEST: u32 = 5;
/// `EncodePass.kind`: a convolution layer.
pub const ENCODE_CONV: u32 = 0;
/// `EncodePass.kind`: a dense layer.
pub const ENCODE_DENSE: u32 = 1;
/// Most dynamics layers.
pub const MAX_DYN_LAYERS: usize = 4;
/// Samples per rollout workgroup (`S` in rollout.wgsl).
pub const SAMPLES_PER_WORKGROUP: usize = 16;
/// Floats of workgroup memory the rollout shader may use: the 16 KiB every WebGPU device has.
pub const MAX_WORKGROUP_FLOATS: usize = 4096;

/// Floats of workgroup memory `rollout.wgsl` declares for `p`: `xh`, `partial` and `attention`.
pub fn workgroup_floats(p: &PackedPerception) -> usize {
    SAMPLES_PER_WORKGROUP * (p.embed + p.hidden) + 64 + SAMPLES_PER_WORKGROUP * p.cells().max(1)
}

/// Twin of WGSL `Dense`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct Dense {
    pub input: u32,
    pub output: u32,
    pub weight: u32,
    pub bias: u32,
}

impl From<&DenseRef> for Dense {
    fn from(d: &DenseRef) -> Self {
        Self {
            input: d.input as u32,
            output: d.output as u32,
            weight: d.weight as u32,
            bias: d.bias as u32,
        }
    }
}

/// Twin of WGSL `Conv`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct Conv {
    pub kernel: u32,
    pub in_c: u32,
    pub in_h: u32,
    pub in_w: u32,
    pub out_h: u32,
    pub out_w: u32,
    pub out_c: u32,
    pub weight: u32,
    pub bias: u32,
    pub pad: [u32; 3],
}

/// Twin of WGSL `Perception`: where the layers of the packed perception buffer are.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct PerceptionLayout {
    pub horizon: u32,
    pub in_channels: u32,
    pub hidden: u32,
    pub embed: u32,
    pub n_dense: u32,
    pub n_pose: u32,
    pub pad0: [u32; 2],
    pub conv: [Conv; 3],
    pub dense: [Dense; 8],
    pub pose: [Dense; 4],
    pub lstm: Dense,
    pub out1: Dense,
    pub out2: Dense,
    pub attend: Dense,
}

impl PerceptionLayout {
    /// The layout of `p`.
    ///
    /// # Errors
    /// A message naming the size that exceeds what the shaders hold.
    pub fn of(p: &PackedPerception) -> Result<Self, String> {
        let over = |what: &str, have: usize, most: usize| {
            Err(format!("the GPU evaluator holds at most {most} {what}; this model has {have}"))
        };
        if p.horizon > MAX_H {
            return over("horizon steps", p.horizon, MAX_H);
        }
        if p.hidden > MAX_HIDDEN {
            return over("LSTM units", p.hidden, MAX_HIDDEN);
        }
        if !p.hidden.is_multiple_of(4) {
            return Err(format!(
                "the GPU evaluator splits the LSTM over 4 invocations per sample; its {} units are not a multiple of 4",
                p.hidden
            ));
        }
        if p.pose_embed > MAX_EMBED {
            return over("pose-embedding values", p.pose_embed, MAX_EMBED);
        }
        let workgroup = workgroup_floats(p);
        if workgroup > MAX_WORKGROUP_FLOATS {
            return Err(format!(
                "the rollout shader keeps [embedding | h] (and the attention weights) of {SAMPLES_PER_WORKGROUP} samples in workgroup memory, at most {MAX_WORKGROUP_FLOATS} floats; this model needs {workgroup}"
            ));
        }
        if p.dense.len() > 8 || p.pose.len() > 4 || p.conv.len() != 3 {
            return Err(format!(
                "the GPU evaluator takes 3 convolutions, at most 8 dense and 4 pose layers; this model has {}, {} and {}",
                p.conv.len(),
                p.dense.len(),
                p.pose.len()
            ));
        }
        if let Some(l) = p.pose.iter().find(|l| l.output > MAX_WIDTH) {
            return over("pose-layer units", l.output, MAX_WIDTH);
        }
        let mut layout = Self {
            horizon: p.horizon as u32,
            in_channels: p.in_channels as u32,
            hidden: p.hidden as u32,
            embed: p.embed as u32,
            n_dense: p.dense.len() as u32,
            n_pose: p.pose.len() as u32,
            lstm: (&p.lstm).into(),
            out1: (&p.out1).into(),
            out2: (&p.out2).into(),
            attend: p.attend.as_ref().map(Dense::from).unwrap_or_default(),
            ..Self::default()
        };
        for (dst, c) in layout.conv.iter_mut().zip(&p.conv) {
            *dst = Conv {
                kernel: c.kernel as u32,
                in_c: c.in_channels as u32,
                in_h: c.in_hw[0] as u32,
                in_w: c.in_hw[1] as u32,
                out_h: c.out_hw[0] as u32,
                out_w: c.out_hw[1] as u32,
                out_c: c.dense.output as u32,
                weight: c.dense.weight as u32,
                bias: c.dense.bias as u32,
                pad: [0; 3],
            };
        }
        for (dst, d) in layout.dense.iter_mut().zip(&p.dense) {
            *dst = d.into();
        }
        for (dst, d) in layout.pose.iter_mut().zip(&p.pose) {
            *dst = d.into();
        }
        Ok(layout)
    }
}

/// Checks that a dynamics model fits the shaders.
///
/// # Errors
/// A message naming the size over the limit.
pub fn check_dynamics(d: &PackedDynamics) -> Result<(), String> {
    if d.layers.len() > MAX_DYN_LAYERS {
        return Err(format!(
            "the GPU evaluator takes dynamics models of at most {MAX_DYN_LAYERS} layers; this one has {}",
            d.layers.len()
        ));
    }
    if let Some(l) = d.layers.iter().find(|l| l.input > MAX_WIDTH || l.output > MAX_WIDTH) {
        return Err(format!(
            "the GPU evaluator takes dynamics layers of at most {MAX_WIDTH} inputs and outputs; this one has {} -> {}",
            l.input, l.output
        ));
    }
    if d.horizon * d.action_dim > MAX_SEQ {
        return Err(format!(
            "the GPU evaluator takes sequences of at most {MAX_SEQ} values; this robot's are {}",
            d.horizon * d.action_dim
        ));
    }
    Ok(())
}

/// Twin of WGSL `Request`: one request of a batch (see the field comments there).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct RequestInfo {
    pub k: u32,
    pub first: u32,
    pub sample_off: u32,
    pub len: u32,
    pub action_dim: u32,
    pub state_dim: u32,
    pub kind: u32,
    pub n_dyn: u32,
    pub dyn_base: u32,
    pub state_off: u32,
    pub embed_off: u32,
    pub target_off: u32,
    pub bounds_off: u32,
    pub plan_off: u32,
    pub needs_perception: u32,
    pub has_warm: u32,
    pub elites: u32,
    /// The views the request names ([`crate::eval::EvalRequest::views`]): bit 0 mirrored,
    /// bit 1 zoomed.
    pub views: u32,
    pub pad_u: [u32; 2],
    pub dyn_layers: [Dense; MAX_DYN_LAYERS],
    pub w_collision: f32,
    pub goal_x: f32,
    pub goal_y: f32,
    pub w_heading: f32,
    pub w_angle: f32,
    pub w_progress: f32,
    pub w_action: f32,
    pub w_pose: f32,
    pub w_track: f32,
    pub noise: f32,
    pub temperature: f32,
    pub smoothing: f32,
    pub jitter: f32,
    pub goal_radius: f32,
    pub w_cost_to_go: f32,
    pub turn_right: f32,
    pub turn_left: f32,
    pub pad_f: [f32; 3],
    pub seeds: [u32; 2 * MAX_ROUNDS],
}

/// Twin of WGSL `Pass`: what one plan dispatch does.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct Pass {
    pub mode: u32,
    pub round: u32,
    pub total: u32,
    pub horizon: u32,
    /// Samples per request in this pass (0: each request's `k`).
    pub count: u32,
    pub pad0: u32,
    pub pad1: u32,
    pub pad2: u32,
}

/// Twin of WGSL `EncodePass` (encode.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct EncodePass {
    pub kind: u32,
    pub layer: u32,
    pub src: u32,
    pub dst: u32,
    pub stride: u32,
    pub relu: u32,
    pub pad0: u32,
    pub pad1: u32,
}

/// Values of the plan slot of a request with sequences of `len` values over `horizon` steps:
/// mean, best, (best reward, elite count), covariance, Cholesky factor, result.
pub fn plan_slot_len(len: usize, horizon: usize) -> usize {
    2 * len + 2 + 2 * len * len + len + 4 * horizon + 1
}

/// Offset of the result within a plan slot.
pub fn plan_result_offset(len: usize) -> usize {
    2 * len + 2 + 2 * len * len
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{offset_of, size_of};

    /// (size, [(member, offset)]) of a WGSL struct, from naga's IR.
    fn wgsl_struct(module: &naga::Module, name: &str) -> (u32, Vec<(String, u32)>) {
        let ty = module
            .types
            .iter()
            .find(|(_, t)| t.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("struct {name} not in the WGSL"))
            .1;
        match &ty.inner {
            naga::TypeInner::Struct { members, span } => (
                *span,
                members.iter().map(|m| (m.name.clone().unwrap_or_default(), m.offset)).collect(),
            ),
            other => panic!("{name} is not a struct: {other:?}"),
        }
    }

    #[test]
    fn attention_fits_the_workgroup_and_a_wider_model_is_refused_by_name() {
        let pack = |pc: hint_format::config::PerceptionConfig| {
            let t = hint_format::testkit::tensors_of(&pc.tensor_shapes())
                .into_iter()
                .map(|t| (t.name.clone(), t))
                .collect();
            PackedPerception::pack("p", &pc, &t).unwrap()
        };
        let pc = hint_format::config::PerceptionConfig::new().with_attention(true);
        let p = pack(pc.clone());
        assert_eq!(workgroup_floats(&p), 16 * (80 + 64) + 64 + 16 * 50);
        let layout = PerceptionLayout::of(&p).unwrap();
        assert_eq!((layout.attend.input, layout.attend.output), (16, 50));
        let wide = pack(pc.with_dense(vec![256, 128, 128, 256], 128));
        let e = PerceptionLayout::of(&wide).unwrap_err();
        assert!(e.contains("workgroup memory") && e.contains("4096"), "{e}");
    }

    fn parse(files: &[&str]) -> naga::Module {
        let src: String = files.concat();
        naga::front::wgsl::parse_str(&src).expect("the WGSL parses")
    }

    macro_rules! check {
        ($module:expr, $wgsl:literal, $rust:ty, [$($field:ident),* $(,)?]) => {{
            let (size, members) = wgsl_struct(&$module, $wgsl);
            assert_eq!(size as usize, size_of::<$rust>(), "size of {}", $wgsl);
            let rust: Vec<(&str, usize)> = vec![$((stringify!($field), offset_of!($rust, $field))),*];
            for (name, offset) in rust {
                let (_, wgsl_offset) = members
                    .iter()
                    .find(|(m, _)| m == name)
                    .unwrap_or_else(|| panic!("{}.{name} not in the WGSL struct", $wgsl));
                assert_eq!(*wgsl_offset as usize, offset, "offset of {}.{name}", $wgsl);
            }
        }};
    }

    #[test]
    fn structs_match_the_wgsl_byte_for_byte() {
        let layout = include_str!("../../../shaders/layout.wgsl");
        let m = parse(&[layout]);
        check!(m, "Dense", Dense, [input, output, weight, bias]);
        check!(m, "Conv", Conv, [kernel, in_c, in_h, in_w, out_h, out_w, out_c, weight, bias]);
        check!(
            m,
            "Perception",
            PerceptionLayout,
            [
                horizon,
                in_channels,
                hidden,
                embed,
                n_dense,
                n_pose,
                conv,
                dense,
                pose,
                lstm,
                out1,
                out2
            ]
        );
        check!(
            m,
            "Request",
            RequestInfo,
            [
                k,
                first,
                sample_off,
                len,
                action_dim,
                state_dim,
                kind,
                n_dyn,
                dyn_base,
                state_off,
                embed_off,
                target_off,
                bounds_off,
                plan_off,
                needs_perception,
                has_warm,
                elites,
                views,
                dyn_layers,
                w_collision,
                goal_x,
                goal_y,
                w_heading,
                w_angle,
                w_progress,
                w_action,
                w_pose,
                w_track,
                noise,
                temperature,
                smoothing,
                jitter,
                goal_radius,
                w_cost_to_go,
                turn_right,
                turn_left,
                seeds
            ]
        );
        check!(m, "Pass", Pass, [mode, round, total, horizon, count]);
        let enc = parse(&[layout, include_str!("../../../shaders/encode.wgsl")]);
        check!(enc, "EncodePass", EncodePass, [kind, layer, src, dst, stride, relu]);
    }

    #[test]
    fn every_pipeline_validates_for_the_shipped_model() {
        let m = crate::planner::tests::shipped();
        use crate::eval::views::Views;
        let sources = [(false, false), (true, false), (false, true), (true, true)]
            .into_iter()
            .flat_map(|(mirror, zoom)| {
                crate::eval::gpu::plan_sources(&m.perception, Views { mirror, zoom })
            });
        for (name, source, entry) in sources {
            let module = naga::front::wgsl::parse_str(&source)
                .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&source)));
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::default(),
            )
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&source)));
            assert!(module.entry_points.iter().any(|e| e.name == entry), "{name} lacks {entry}");
        }
    }

    #[test]
    fn shader_limits_match_the_host() {
        let rollout = include_str!("../../../shaders/rollout.wgsl");
        for (name, value) in [("MAX_SEQ", MAX_SEQ), ("MAX_WIDTH", MAX_WIDTH)] {
            let decl = format!("const {name}: u32 = {value}u;");
            assert!(rollout.contains(&decl), "rollout.wgsl lacks `{decl}`");
        }
        let per_group = crate::eval::gpu::SAMPLES_PER_WORKGROUP;
        assert!(rollout.contains(&format!("const S: u32 = {per_group}u;")));
        assert!(rollout.contains("const U: u32 = 4u;") && 64 / 4 == per_group);
        let layout = include_str!("../../../shaders/layout.wgsl");
        assert!(layout.contains(&format!("seeds: array<u32, {}>", 2 * MAX_ROUNDS)));
        assert!(layout.contains(&format!("dyn_layers: array<Dense, {MAX_DYN_LAYERS}>")));
        for (name, value) in [
            ("MODE_EVALUATE", MODE_EVALUATE),
            ("MODE_MPPI", MODE_MPPI),
            ("MODE_CEM_UNIFORM", MODE_CEM_UNIFORM),
            ("MODE_CEM_GAUSSIAN", MODE_CEM_GAUSSIAN),
            ("MODE_PLAN_MEAN", MODE_PLAN_MEAN),
            ("MODE_PLAN_BEST", MODE_PLAN_BEST),
            ("ENCODE_CONV", ENCODE_CONV),
            ("ENCODE_DENSE", ENCODE_DENSE),
        ] {
            let decl = format!("const {name}: u32 = {value}u;");
            assert!(layout.contains(&decl), "layout.wgsl lacks `{decl}`");
        }
    }
}
