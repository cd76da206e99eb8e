//! [`GpuEvaluator`]: the integrated model in WGSL compute shaders (`shaders/`) on wgpu.
//!
//! - **Encode** (`encode.wgsl`): one dispatch per encoder layer for all images of a batch.
//! - **Evaluate** (`rollout.wgsl`, mode `MODE_EVALUATE`): given sequences -> dynamics MLP ->
//!   perception head -> reward, one invocation per sample, every request of a batch (each with
//!   its own robot's dynamics model, state and embedding) in one dispatch; pose changes, collision
//!   probabilities and rewards read back. The hierarchy baseline runs through this.
//! - **Plan on the device** ([`Evaluator::plan_on_device`]): a whole HInt MPPI or CEM plan in one
//!   submission — the samples are drawn in the rollout shader from the counter-based generator
//!   (same numbers as the CPU's `rng`), `mppi_update.wgsl` / `cem_update.wgsl` update the
//!   request's mean (CEM: elites, covariance, Cholesky factor, best so far) in device memory, the
//!   next iteration samples from it, and a last rollout pass evaluates the chosen sequence.
//!   One readback per batch: the chosen sequence, its pose changes, collisions and reward.
//! - **Views** ([`crate::eval::views`], `--ensemble`): the host makes each view's image (mirror,
//!   zoom) and the encoder embeds them all in one batch; the rollout shader runs `head` once per
//!   view the request names (`Request.views`) on that view's embedding with the pose changes
//!   transformed as the CPU twin does, and keeps each step's largest probability.
//!
//! Every GPU failure (validation error, lost device, failed mapping) becomes
//! [`EvalError::Backend`]; nothing panics. [`super::fallback::FallbackEvaluator`] turns that into
//! a switch to the CPU evaluator.

mod buffers;
mod context;
mod encode;
pub mod layout;
mod plan;
mod upload;

use std::sync::{Arc, Mutex};

pub use context::{AdapterPolicy, GpuContext};

use super::views::Views;
use super::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, Samples,
    check_request,
};
use crate::plan::{DevicePlanner, Plan, PlanRequest};
use buffers::{PLAN_BINDINGS, Pool, READ, UNIFORM, WRITE, bgl_entry};
use layout::{MODE_EVALUATE, Pass, PerceptionLayout};
use upload::Upload;
use wgpu::util::DeviceExt;

const LAYOUT_WGSL: &str = include_str!("../../../shaders/layout.wgsl");
const BINDINGS_WGSL: &str = include_str!("../../../shaders/bindings.wgsl");
const RNG_WGSL: &str = include_str!("../../../shaders/rng.wgsl");
const ROLLOUT_WGSL: &str = include_str!("../../../shaders/rollout.wgsl");
const MPPI_WGSL: &str = include_str!("../../../shaders/mppi_update.wgsl");
const CEM_WGSL: &str = include_str!("../../../shaders/cem_update.wgsl");
const ENCODE_WGSL: &str = include_str!("../../../shaders/encode.wgsl");

/// Workgroup size of the encode shader.
const ENCODE_WG: u32 = 64;
/// Samples per rollout workgroup (`S` in rollout.wgsl: 64 invocations, `U` = 4 per sample).
pub const SAMPLES_PER_WORKGROUP: u32 = 16;

/// The evaluator on the GPU (see the module docs).
pub struct GpuEvaluator {
    ctx: Arc<GpuContext>,
    perception: Arc<PackedPerception>,
    weights: wgpu::Buffer,
    layout_buf: wgpu::Buffer,
    plan_bgl: wgpu::BindGroupLayout,
    rollout: wgpu::ComputePipeline,
    mppi_update: wgpu::ComputePipeline,
    cem_update: wgpu::ComputePipeline,
    encode_bgl: wgpu::BindGroupLayout,
    encode: wgpu::ComputePipeline,
    /// The views judged (module docs).
    views: Views,
    /// One job at a time (errors are collected per device, not per call), and its buffers.
    busy: Mutex<Pool>,
}

impl std::fmt::Debug for GpuEvaluator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuEvaluator").field("adapter", &self.ctx.name()).finish()
    }
}

/// The perception model's sizes as WGSL constants, put in front of rollout.wgsl: the per-step
/// loops get fixed trip counts and the per-invocation arrays their exact sizes. `EMBED` is the
/// LSTM's input besides `h` (`POSE_EMBED` pose-embedding values, then `FEATURES` attended ones),
/// `CELLS` the attention's cells (0 without attention; `ATT_CELLS`, at least 1, sizes its
/// array), `EMBEDDING` one view's image embedding ([`PackedPerception::embedding_len`]). `VIEWS` is how
/// many views are judged ([`Views::count`]), `MIRRORS` 2 where the mirrored ones are among them,
/// `ZOOM` and `ZOOM_FROM` the zoomed views' magnification and first judged step
/// ([`crate::eval::views`]).
pub fn model_constants(p: &PackedPerception, views: Views) -> String {
    format!(
        "const H: u32 = {}u;\nconst HIDDEN: u32 = {}u;\nconst EMBED: u32 = {}u;\nconst XH: u32 = {}u;\nconst POSE_EMBED: u32 = {}u;\nconst CELLS: u32 = {}u;\nconst ATT_CELLS: u32 = {}u;\nconst FEATURES: u32 = {}u;\nconst EMBEDDING: u32 = {}u;\nconst VIEWS: u32 = {}u;\nconst MIRRORS: u32 = {}u;\nconst ZOOM: f32 = {:?};\nconst ZOOM_FROM: u32 = {}u;\n",
        p.horizon,
        p.hidden,
        p.embed,
        p.embed + p.hidden,
        p.pose_embed,
        p.cells(),
        p.cells().max(1),
        p.features,
        p.embedding_len(),
        views.count(),
        if views.mirror { 2 } else { 1 },
        crate::eval::views::ZOOM,
        crate::eval::views::ZOOM_FROM,
    )
}

/// The full source of each plan pipeline for `p` judging `views`: (file name, source, entry
/// point).
pub fn plan_sources(
    p: &PackedPerception,
    views: Views,
) -> Vec<(&'static str, String, &'static str)> {
    let common = [LAYOUT_WGSL, BINDINGS_WGSL, RNG_WGSL].concat();
    let constants = model_constants(p, views);
    vec![
        ("rollout.wgsl", [common.as_str(), &constants, ROLLOUT_WGSL].concat(), "rollout"),
        ("mppi_update.wgsl", [common.as_str(), MPPI_WGSL].concat(), "mppi_update"),
        ("cem_update.wgsl", [common.as_str(), CEM_WGSL].concat(), "cem_update"),
        ("encode.wgsl", [LAYOUT_WGSL, ENCODE_WGSL].concat(), "encode"),
    ]
}

impl GpuEvaluator {
    /// Uploads `perception` to the context's device and builds the pipelines (no ensemble).
    ///
    /// # Errors
    /// [`EvalError::Invalid`] when the model exceeds the shaders' sizes, [`EvalError::Backend`]
    /// when the device refuses a shader or buffer.
    pub fn new(ctx: Arc<GpuContext>, perception: Arc<PackedPerception>) -> Result<Self, EvalError> {
        Self::build(ctx, perception, Views::ONE)
    }

    /// As [`GpuEvaluator::new`], judging `views` (module docs).
    ///
    /// # Errors
    /// As [`GpuEvaluator::new`].
    pub fn build(
        ctx: Arc<GpuContext>,
        perception: Arc<PackedPerception>,
        views: Views,
    ) -> Result<Self, EvalError> {
        let layout = PerceptionLayout::of(&perception).map_err(EvalError::Invalid)?;
        let dev = &ctx.device;
        let weights = ctx.storage("perception weights", bytemuck::cast_slice(&perception.buffer));
        let layout_buf = ctx.storage("perception layout", bytemuck::bytes_of(&layout));
        let entries: Vec<wgpu::BindGroupLayoutEntry> = PLAN_BINDINGS
            .iter()
            .enumerate()
            .map(|(i, &ty)| bgl_entry(i as u32, ty, i == 0))
            .collect();
        let plan_bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("plan bindings"),
            entries: &entries,
        });
        let encode_bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("encode bindings"),
            entries: &[
                bgl_entry(0, UNIFORM, true),
                bgl_entry(1, READ, false),
                bgl_entry(2, READ, false),
                bgl_entry(3, WRITE, false),
            ],
        });
        let pipeline = |bgl: &wgpu::BindGroupLayout,
                        (label, source, entry): &(&str, String, &str)| {
            let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(source.as_str().into()),
            });
            let pl = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(label),
                bind_group_layouts: &[Some(bgl)],
                immediate_size: 0,
            });
            dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(label),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        let sources = plan_sources(&perception, views);
        let rollout = pipeline(&plan_bgl, &sources[0]);
        let mppi_update = pipeline(&plan_bgl, &sources[1]);
        let cem_update = pipeline(&plan_bgl, &sources[2]);
        let encode = pipeline(&encode_bgl, &sources[3]);
        ctx.check()?;
        Ok(Self {
            ctx,
            perception,
            weights,
            layout_buf,
            plan_bgl,
            rollout,
            mppi_update,
            cem_update,
            encode_bgl,
            encode,
            views,
            busy: Mutex::new(Pool::default()),
        })
    }

    /// The device this evaluator runs on.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// The views it judges.
    pub fn views(&self) -> Views {
        self.views
    }

    fn uniform_slots<T: bytemuck::Pod>(&self, passes: &[T]) -> (wgpu::Buffer, u32) {
        let align = self.ctx.device.limits().min_uniform_buffer_offset_alignment.max(256);
        let mut bytes = vec![0u8; passes.len().max(1) * align as usize];
        for (i, p) in passes.iter().enumerate() {
            let b = bytemuck::bytes_of(p);
            bytes[i * align as usize..i * align as usize + b.len()].copy_from_slice(b);
        }
        let buf = self.ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("passes"),
            contents: &bytes,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        (buf, align)
    }
}

impl Evaluator for GpuEvaluator {
    fn backend(&self) -> String {
        format!("gpu{}: {}", self.views.suffix(), self.ctx.info.name)
    }

    fn perception(&self) -> &PackedPerception {
        &self.perception
    }

    fn embedding_len(&self) -> usize {
        self.perception.embedding_len() * self.views.count()
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        self.encode_images(images)
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        let p = &*self.perception;
        super::check_outputs(batch, out)?;
        if batch.is_empty() {
            return Ok(());
        }
        let h = p.horizon;
        let mut job = Upload::default();
        let mut ks = Vec::new();
        for (i, r) in batch.iter().enumerate() {
            let k = check_request(p, self.embedding_len(), r).map_err(|e| match e {
                EvalError::Invalid(m) => EvalError::Invalid(format!("request {i}: {m}")),
                other => other,
            })?;
            let data = match r.samples {
                Samples::Actions(a) | Samples::PoseChanges(a) => a,
            };
            let info = job.add(r, k, data.len() / k, h)?;
            job.sample_data.extend_from_slice(data);
            job.requests.push(info);
            ks.push(k);
        }
        let mut pool =
            self.busy.lock().map_err(|_| EvalError::Backend("GPU evaluator poisoned".into()))?;
        let pass = Pass {
            mode: MODE_EVALUATE,
            round: 0,
            total: job.total as u32,
            horizon: h as u32,
            count: 0,
            ..Pass::default()
        };
        let groups = self.rollout_groups(&job, 0);
        let all = self.run(&mut pool, &job, &[(&self.rollout, pass, groups)], false)?;
        let total = job.total;
        let (poses, rest) = all.split_at(total * h * 3);
        let (coll, rewards) = rest.split_at(total * h);
        let mut first = 0;
        for (o, &k) in out.iter_mut().zip(&ks) {
            o.resize(k, h);
            o.pose_changes.copy_from_slice(&poses[first * h * 3..(first + k) * h * 3]);
            o.collision.copy_from_slice(&coll[first * h..(first + k) * h]);
            o.reward.copy_from_slice(&rewards[first..first + k]);
            first += k;
        }
        Ok(())
    }

    fn plan_on_device(
        &self,
        planner: DevicePlanner<'_>,
        requests: &[PlanRequest<'_>],
    ) -> Option<Result<Vec<Plan>, EvalError>> {
        if requests.is_empty() {
            return Some(Ok(Vec::new()));
        }
        let mut pool = match self.busy.lock() {
            Ok(g) => g,
            Err(_) => return Some(Err(EvalError::Backend("GPU evaluator poisoned".into()))),
        };
        Some(self.plan_device(&mut pool, planner, requests))
    }
}

#[cfg(test)]
mod tests;
