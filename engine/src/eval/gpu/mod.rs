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
//!
//! Every GPU failure (validation error, lost device, failed mapping) becomes
//! [`EvalError::Backend`]; nothing panics. [`super::fallback::FallbackEvaluator`] turns that into
//! a switch to the CPU evaluator.

pub mod layout;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use bytemuck::Zeroable;
use wgpu::util::DeviceExt;

use super::{
    EvalError, EvalOutput, EvalRequest, Evaluator, ImageInput, PackedPerception, Samples,
    check_request,
};
use crate::plan::{ActionSpace, DevicePlanner, Plan, PlanRequest};
use crate::rng;
use layout::{
    EncodePass, MAX_ROUNDS, Pass, PerceptionLayout, RequestInfo, check_dynamics,
    plan_result_offset, plan_slot_len,
};

const LAYOUT_WGSL: &str = include_str!("../../../../shaders/layout.wgsl");
const BINDINGS_WGSL: &str = include_str!("../../../../shaders/bindings.wgsl");
const RNG_WGSL: &str = include_str!("../../../../shaders/rng.wgsl");
const ROLLOUT_WGSL: &str = include_str!("../../../../shaders/rollout.wgsl");
const MPPI_WGSL: &str = include_str!("../../../../shaders/mppi_update.wgsl");
const CEM_WGSL: &str = include_str!("../../../../shaders/cem_update.wgsl");
const ENCODE_WGSL: &str = include_str!("../../../../shaders/encode.wgsl");

/// Workgroup size of the encode shader.
const ROLLOUT_WG: u32 = 64;
/// Samples per rollout workgroup (`S` in rollout.wgsl: 64 invocations, `U` = 4 per sample).
pub const SAMPLES_PER_WORKGROUP: u32 = 16;

/// Which adapters may serve.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterPolicy {
    /// Hardware GPUs only (`--device auto`).
    Hardware,
    /// A software adapter (llvmpipe) too, if it is all there is (`--device gpu`, tests).
    AllowSoftware,
}

/// A wgpu device and queue, shared by the evaluators of successive model reloads.
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    lost: Arc<AtomicBool>,
    errors: Arc<Mutex<Vec<String>>>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext").field("adapter", &self.name()).finish()
    }
}

fn adapter_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

impl GpuContext {
    /// Opens the best adapter `policy` allows: a discrete GPU before an integrated or virtual
    /// one, a software adapter only under [`AdapterPolicy::AllowSoftware`].
    ///
    /// # Errors
    /// Why none could be opened, listing the adapters wgpu found.
    pub fn open(policy: AdapterPolicy) -> Result<Arc<Self>, String> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let found: Vec<String> = adapters
            .iter()
            .map(|a| {
                let i = a.get_info();
                format!("{} ({:?}, {:?})", i.name, i.device_type, i.backend)
            })
            .collect();
        let adapter = adapters
            .into_iter()
            .filter(|a| {
                policy == AdapterPolicy::AllowSoftware
                    || a.get_info().device_type != wgpu::DeviceType::Cpu
            })
            .filter(|a| {
                a.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
            })
            // GL last among equals: its compute support is the narrowest.
            .min_by_key(|a| {
                let i = a.get_info();
                (adapter_rank(i.device_type), i.backend == wgpu::Backend::Gl)
            })
            .ok_or_else(|| {
                let kind = match policy {
                    AdapterPolicy::Hardware => "hardware GPU",
                    AdapterPolicy::AllowSoftware => "GPU (hardware or software)",
                };
                if found.is_empty() {
                    format!("no {kind} adapter: wgpu found none (is a Vulkan driver installed?)")
                } else {
                    format!(
                        "no {kind} adapter with compute shaders; wgpu found: {}",
                        found.join(", ")
                    )
                }
            })?;
        let limits = adapter.limits();
        if limits.max_storage_buffers_per_shader_stage < 8 {
            return Err(format!(
                "adapter {} allows {} storage buffers per shader stage; the evaluator needs 8",
                adapter.get_info().name,
                limits.max_storage_buffers_per_shader_stage
            ));
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("hint evaluator"),
            required_features: wgpu::Features::empty(),
            required_limits: limits,
            experimental_features: wgpu::ExperimentalFeatures::default(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| format!("opening {}: {e}", adapter.get_info().name))?;
        let lost = Arc::new(AtomicBool::new(false));
        let errors = Arc::new(Mutex::new(Vec::new()));
        {
            let errors = errors.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                if let Ok(mut v) = errors.lock() {
                    v.push(e.to_string());
                }
            }));
            let lost = lost.clone();
            device.set_device_lost_callback(move |reason, message| {
                tracing::error!(?reason, %message, "GPU device lost");
                lost.store(true, Ordering::SeqCst);
            });
        }
        Ok(Arc::new(Self { device, queue, info: adapter.get_info(), lost, errors }))
    }

    /// The adapter, e.g. `NVIDIA H100 (DiscreteGpu, Vulkan)`.
    pub fn name(&self) -> String {
        format!("{} ({:?}, {:?})", self.info.name, self.info.device_type, self.info.backend)
    }

    /// Whether this is a software adapter (llvmpipe and the like).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Whether the device has been lost.
    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }

    /// Destroys the device, as a driver reset would (tests of the CPU fallback).
    pub fn lose(&self) {
        self.device.destroy();
        self.lost.store(true, Ordering::SeqCst);
    }

    fn check(&self) -> Result<(), EvalError> {
        if self.is_lost() {
            return Err(EvalError::Backend(format!("GPU {} was lost", self.info.name)));
        }
        let errors: Vec<String> =
            self.errors.lock().map(|mut v| v.drain(..).collect()).unwrap_or_default();
        if errors.is_empty() {
            Ok(())
        } else {
            Err(EvalError::Backend(format!("GPU {}: {}", self.info.name, errors.join("; "))))
        }
    }

    fn storage(&self, label: &str, data: &[u8]) -> wgpu::Buffer {
        // Bindings must not be empty: pad to 16 bytes.
        let mut bytes = data.to_vec();
        bytes.resize(data.len().max(16).next_multiple_of(4), 0);
        self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: &bytes,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
        })
    }

    fn readback_buffer(&self, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Submits `commands` and reads back `buffer` (its first `floats` values) through a new
    /// staging buffer.
    fn submit_and_read(
        &self,
        commands: wgpu::CommandEncoder,
        buffer: &wgpu::Buffer,
        floats: usize,
    ) -> Result<Vec<f32>, EvalError> {
        let staging = self.readback_buffer((floats.max(4) * 4) as u64);
        self.submit_and_read_via(commands, buffer, floats, &staging)
    }

    /// Submits `commands` and reads back `buffer`'s first `floats` values through `staging`.
    fn submit_and_read_via(
        &self,
        mut commands: wgpu::CommandEncoder,
        buffer: &wgpu::Buffer,
        floats: usize,
        staging: &wgpu::Buffer,
    ) -> Result<Vec<f32>, EvalError> {
        let bytes = (floats.max(4) * 4) as u64;
        commands.copy_buffer_to_buffer(buffer, 0, staging, 0, bytes);
        self.check()?;
        self.queue.submit([commands.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| EvalError::Backend(format!("GPU {}: {e}", self.info.name)))?;
        self.check()?;
        match rx.try_recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                return Err(EvalError::Backend(format!(
                    "GPU {}: reading back: {e}",
                    self.info.name
                )));
            }
            Err(_) => {
                return Err(EvalError::Backend(format!(
                    "GPU {}: the readback never completed",
                    self.info.name
                )));
            }
        }
        let out = {
            let view = staging
                .get_mapped_range(..bytes)
                .map_err(|e| EvalError::Backend(format!("GPU {}: {e}", self.info.name)))?;
            bytemuck::cast_slice::<u8, f32>(&view)[..floats].to_vec()
        };
        staging.unmap();
        Ok(out)
    }
}

/// The plan pipelines' buffers, kept from call to call and grown (to the next power of two)
/// when a batch needs more, so that a plan allocates nothing on the device.
#[derive(Default)]
struct Pool {
    /// Pass settings, requests, dynamics, inputs, samples, outputs, plan (bindings 0, 1, 4-8).
    buffers: [Option<(wgpu::Buffer, u64)>; 7],
    readback: Option<(wgpu::Buffer, u64)>,
    group: Option<wgpu::BindGroup>,
}

impl Pool {
    /// Buffer `i` of at least `bytes`; a new one (and a new bind group) when it is too small.
    fn ensure(&mut self, dev: &wgpu::Device, i: usize, bytes: u64, uniform: bool) -> &wgpu::Buffer {
        let bytes = bytes.max(256);
        if self.buffers[i].as_ref().is_none_or(|(_, size)| *size < bytes) {
            let size = bytes.next_power_of_two();
            let usage = if uniform {
                wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST
            } else {
                wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_DST
                    | wgpu::BufferUsages::COPY_SRC
            };
            let buffer = dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some(POOL_LABELS[i]),
                size,
                usage,
                mapped_at_creation: false,
            });
            self.buffers[i] = Some((buffer, size));
            self.group = None;
        }
        &self.buffers[i].as_ref().expect("just made").0
    }

    fn buffer(&self, i: usize) -> &wgpu::Buffer {
        &self.buffers[i].as_ref().expect("ensured before use").0
    }
}

const POOL_LABELS: [&str; 7] =
    ["passes", "requests", "dynamics", "inputs", "samples", "outputs", "plan"];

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
    /// One job at a time (errors are collected per device, not per call), and its buffers.
    busy: Mutex<Pool>,
}

impl std::fmt::Debug for GpuEvaluator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuEvaluator").field("adapter", &self.ctx.name()).finish()
    }
}

fn bgl_entry(
    binding: u32,
    ty: wgpu::BufferBindingType,
    dynamic: bool,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: dynamic, min_binding_size: None },
        count: None,
    }
}

const READ: wgpu::BufferBindingType = wgpu::BufferBindingType::Storage { read_only: true };
const WRITE: wgpu::BufferBindingType = wgpu::BufferBindingType::Storage { read_only: false };
const UNIFORM: wgpu::BufferBindingType = wgpu::BufferBindingType::Uniform;

/// The plan pipelines' bindings, in the order of `shaders/bindings.wgsl`: pass, requests,
/// perception layout, perception weights, dynamics weights, inputs, samples, outputs, plan.
const PLAN_BINDINGS: [wgpu::BufferBindingType; 9] =
    [UNIFORM, READ, READ, READ, READ, READ, WRITE, WRITE, WRITE];

/// The perception model's sizes as WGSL constants, put in front of rollout.wgsl: the per-step
/// loops get fixed trip counts and the per-invocation arrays their exact sizes.
pub fn model_constants(p: &PackedPerception) -> String {
    format!(
        "const H: u32 = {}u;\nconst HIDDEN: u32 = {}u;\nconst EMBED: u32 = {}u;\nconst XH: u32 = {}u;\n",
        p.horizon,
        p.hidden,
        p.embed,
        p.embed + p.hidden
    )
}

/// The full source of each plan pipeline for `p`: (file name, source, entry point).
pub fn plan_sources(p: &PackedPerception) -> Vec<(&'static str, String, &'static str)> {
    let common = [LAYOUT_WGSL, BINDINGS_WGSL, RNG_WGSL].concat();
    vec![
        ("rollout.wgsl", [common.as_str(), &model_constants(p), ROLLOUT_WGSL].concat(), "rollout"),
        ("mppi_update.wgsl", [common.as_str(), MPPI_WGSL].concat(), "mppi_update"),
        ("cem_update.wgsl", [common.as_str(), CEM_WGSL].concat(), "cem_update"),
        ("encode.wgsl", [LAYOUT_WGSL, ENCODE_WGSL].concat(), "encode"),
    ]
}

/// Host-side contents of one plan-pipeline job.
#[derive(Default)]
struct Job {
    requests: Vec<RequestInfo>,
    dynamics: Vec<f32>,
    dyn_offsets: Vec<(*const super::PackedDynamics, u32)>,
    inputs: Vec<f32>,
    samples: usize,
    sample_data: Vec<f32>,
    plan: Vec<f32>,
    total: usize,
    max_k: usize,
}

fn offset(v: usize, what: &str) -> Result<u32, EvalError> {
    u32::try_from(v)
        .map_err(|_| EvalError::Invalid(format!("{what} too large for the GPU evaluator")))
}

impl Job {
    fn push_inputs(&mut self, values: &[f32]) -> Result<u32, EvalError> {
        let at = offset(self.inputs.len(), "inputs")?;
        self.inputs.extend_from_slice(values);
        Ok(at)
    }

    /// Adds a request with `k` samples (`len` values each); returns its index.
    fn add(
        &mut self,
        r: &EvalRequest<'_>,
        k: usize,
        len: usize,
        horizon: usize,
    ) -> Result<RequestInfo, EvalError> {
        let d = r.dynamics;
        let kind = matches!(r.samples, Samples::PoseChanges(_)) as u32;
        let mut info = RequestInfo::zeroed();
        if kind == 0 {
            check_dynamics(d).map_err(EvalError::Invalid)?;
            let key = d as *const _;
            let base = match self.dyn_offsets.iter().find(|(p, _)| *p == key) {
                Some(&(_, b)) => b,
                None => {
                    let b = offset(self.dynamics.len(), "dynamics models")?;
                    self.dynamics.extend_from_slice(&d.buffer);
                    self.dyn_offsets.push((key, b));
                    b
                }
            };
            info.dyn_base = base;
            info.n_dyn = d.layers.len() as u32;
            for (dst, l) in info.dyn_layers.iter_mut().zip(&d.layers) {
                *dst = l.into();
            }
        }
        let dim = if kind == 0 { d.action_dim } else { 3 };
        info.k = offset(k, "samples")?;
        info.first = offset(self.total, "samples")?;
        info.sample_off = offset(self.samples, "samples")?;
        info.len = len as u32;
        info.action_dim = dim as u32;
        info.state_dim = if kind == 0 { d.state_dim as u32 } else { 0 };
        info.kind = kind;
        info.state_off = self.push_inputs(if kind == 0 { r.state } else { &[] })?;
        info.embed_off =
            self.push_inputs(if r.reward.needs_perception() { r.embedding } else { &[] })?;
        info.target_off = self.push_inputs(&r.reward.target)?;
        if kind == 0 {
            info.bounds_off = self.push_inputs(&d.action_low)?;
            self.push_inputs(&d.action_high)?;
        }
        info.needs_perception = r.reward.needs_perception() as u32;
        let rw = r.reward;
        info.w_collision = rw.collision;
        info.goal_x = rw.goal[0];
        info.goal_y = rw.goal[1];
        info.goal_radius = rw.goal_radius;
        info.w_heading = rw.heading;
        info.w_angle = rw.angle;
        info.w_progress = rw.progress;
        info.w_action = rw.action;
        info.w_pose = rw.pose;
        info.w_track = rw.track;
        info.plan_off = offset(self.plan.len(), "plan state")?;
        self.plan.resize(self.plan.len() + plan_slot_len(len, horizon), 0.0);
        self.total += k;
        self.samples += k * len;
        self.max_k = self.max_k.max(k);
        Ok(info)
    }
}

impl GpuEvaluator {
    /// Uploads `perception` to the context's device and builds the pipelines.
    ///
    /// # Errors
    /// [`EvalError::Invalid`] when the model exceeds the shaders' sizes, [`EvalError::Backend`]
    /// when the device refuses a shader or buffer.
    pub fn new(ctx: Arc<GpuContext>, perception: Arc<PackedPerception>) -> Result<Self, EvalError> {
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
        let sources = plan_sources(&perception);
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
            busy: Mutex::new(Pool::default()),
        })
    }

    /// The device this evaluator runs on.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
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

    /// Records `passes` (pipeline, pass settings, workgroups) over `job`'s buffers and reads back
    /// either the outputs or the plan slots.
    fn run(
        &self,
        pool: &mut Pool,
        job: &Job,
        passes: &[(&wgpu::ComputePipeline, Pass, [u32; 3])],
        read_plan: bool,
    ) -> Result<Vec<f32>, EvalError> {
        let ctx = &*self.ctx;
        ctx.check()?;
        let (dev, queue) = (&ctx.device, &ctx.queue);
        let h = self.perception.horizon;
        let align = dev.limits().min_uniform_buffer_offset_alignment.max(256) as usize;
        let mut uniforms = vec![0u8; passes.len().max(1) * align];
        for (i, (_, pass, _)) in passes.iter().enumerate() {
            uniforms[i * align..i * align + size_of::<Pass>()]
                .copy_from_slice(bytemuck::bytes_of(pass));
        }
        let out_floats = job.total * h * 5;
        let contents: [(&[u8], u64); 7] = [
            (&uniforms, uniforms.len() as u64),
            (bytemuck::cast_slice(&job.requests), size_of_val(job.requests.as_slice()) as u64),
            (bytemuck::cast_slice(&job.dynamics), (job.dynamics.len() * 4) as u64),
            (bytemuck::cast_slice(&job.inputs), (job.inputs.len() * 4) as u64),
            (bytemuck::cast_slice(&job.sample_data), (job.samples * 4) as u64),
            (&[], (out_floats * 4) as u64),
            (bytemuck::cast_slice(&job.plan), (job.plan.len() * 4) as u64),
        ];
        for (i, (data, bytes)) in contents.iter().enumerate() {
            let buffer = pool.ensure(dev, i, *bytes, i == 0);
            if !data.is_empty() {
                queue.write_buffer(buffer, 0, data);
            }
        }
        if pool.group.is_none() {
            let pool_ref = &*pool;
            let b = |i: usize| pool_ref.buffer(i);
            let order = [b(0), b(1), &self.layout_buf, &self.weights, b(2), b(3), b(4), b(5), b(6)];
            let entries: Vec<wgpu::BindGroupEntry> = order
                .iter()
                .enumerate()
                .map(|(i, buf)| wgpu::BindGroupEntry {
                    binding: i as u32,
                    resource: if i == 0 {
                        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: buf,
                            offset: 0,
                            size: wgpu::BufferSize::new(size_of::<Pass>() as u64),
                        })
                    } else {
                        buf.as_entire_binding()
                    },
                })
                .collect();
            let group = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("plan"),
                layout: &self.plan_bgl,
                entries: &entries,
            });
            drop(entries);
            pool.group = Some(group);
        }
        let group = pool.group.as_ref().expect("made above");
        let mut commands =
            dev.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("plan") });
        {
            let mut cpass = commands.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("plan"),
                timestamp_writes: None,
            });
            for (i, (pipeline, _, groups)) in passes.iter().enumerate() {
                cpass.set_pipeline(pipeline);
                cpass.set_bind_group(0, group, &[(i * align) as u32]);
                cpass.dispatch_workgroups(groups[0], groups[1], groups[2]);
            }
        }
        let (src, floats) = if read_plan { (6, job.plan.len()) } else { (5, out_floats) };
        let bytes = (floats.max(4) * 4) as u64;
        if pool.readback.as_ref().is_none_or(|(_, size)| *size < bytes) {
            let size = bytes.next_power_of_two();
            pool.readback = Some((ctx.readback_buffer(size), size));
        }
        let staging = &pool.readback.as_ref().expect("made above").0;
        ctx.submit_and_read_via(commands, pool.buffer(src), floats, staging)
    }

    fn rollout_groups(&self, job: &Job, count: usize) -> [u32; 3] {
        let k = if count == 0 { job.max_k } else { count };
        [(k as u32).div_ceil(SAMPLES_PER_WORKGROUP).max(1), job.requests.len() as u32, 1]
    }

    fn plan_device(
        &self,
        pool: &mut Pool,
        planner: DevicePlanner<'_>,
        requests: &[PlanRequest<'_>],
    ) -> Result<Vec<Plan>, EvalError> {
        let p = &*self.perception;
        let h = p.horizon;
        let mut job = Job::default();
        let (k, rounds) = match planner {
            DevicePlanner::Mppi(c) => (c.samples, c.iterations),
            DevicePlanner::Cem(c) => (c.first_samples.max(c.samples), c.rounds),
        };
        if rounds > MAX_ROUNDS {
            return Err(EvalError::Invalid(format!(
                "the GPU evaluator runs at most {MAX_ROUNDS} iterations or rounds per plan, {rounds} asked"
            )));
        }
        for (i, r) in requests.iter().enumerate() {
            let space = ActionSpace::of(r.dynamics);
            let len = space.len();
            let check = r.eval_request(Samples::Actions(&[]), r.reward);
            let probe: Vec<f32> = space.middle();
            check_request(p, &EvalRequest { samples: Samples::Actions(&probe), ..check }).map_err(
                |e| match e {
                    EvalError::Invalid(m) => EvalError::Invalid(format!("request {i}: {m}")),
                    other => other,
                },
            )?;
            let mut info = job.add(&check, k, len, h)?;
            for round in 0..rounds {
                let s = rng::substream(r.seed, round as u32);
                info.seeds[2 * round] = s as u32;
                info.seeds[2 * round + 1] = (s >> 32) as u32;
            }
            let slot = info.plan_off as usize;
            let start = space.warm_start(r.warm_start);
            job.plan[slot..slot + len].copy_from_slice(&start);
            match planner {
                DevicePlanner::Mppi(c) => {
                    info.noise = c.noise;
                    info.temperature = c.temperature;
                    info.smoothing = c.smoothing;
                }
                DevicePlanner::Cem(c) => {
                    info.has_warm = r.warm_start.is_some() as u32;
                    info.elites = c.elites as u32;
                    info.jitter = c.jitter;
                    job.plan[slot + len..slot + 2 * len].copy_from_slice(&space.middle());
                    job.plan[slot + 2 * len] = -f32::MAX;
                }
            }
            job.requests.push(info);
        }
        let n = job.requests.len() as u32;
        let total = job.total as u32;
        let pass = |mode: u32, round: usize, count: usize| Pass {
            mode,
            round: round as u32,
            total,
            horizon: h as u32,
            count: count as u32,
            ..Pass::default()
        };
        let mut passes = Vec::new();
        let mut evaluated = 0;
        match planner {
            DevicePlanner::Mppi(c) => {
                for it in 0..c.iterations {
                    passes.push((&self.rollout, pass(1, it, 0), self.rollout_groups(&job, 0)));
                    passes.push((&self.mppi_update, pass(1, it, 0), [n, 1, 1]));
                    evaluated += c.samples;
                }
                passes.push((&self.rollout, pass(4, 0, 1), [1, n, 1]));
            }
            DevicePlanner::Cem(c) => {
                for round in 0..c.rounds {
                    let count = if round == 0 { c.first_samples } else { c.samples };
                    let mode = if round == 0 { 2 } else { 3 };
                    passes.push((
                        &self.rollout,
                        pass(mode, round, count),
                        self.rollout_groups(&job, count),
                    ));
                    passes.push((&self.cem_update, pass(mode, round, count), [n, 1, 1]));
                    evaluated += count;
                }
                passes.push((&self.rollout, pass(5, 0, 1), [1, n, 1]));
            }
        }
        let slots = self.run(pool, &job, &passes, true)?;
        Ok(requests
            .iter()
            .zip(&job.requests)
            .map(|(r, info)| {
                let len = info.len as usize;
                let res = info.plan_off as usize + plan_result_offset(len);
                let actions = slots[res..res + len].to_vec();
                let pose = res + len;
                Plan {
                    first_action: actions[..r.dynamics.action_dim].to_vec(),
                    actions,
                    pose_changes: slots[pose..pose + 3 * h].to_vec(),
                    collision: slots[pose + 3 * h..pose + 4 * h].to_vec(),
                    score: slots[pose + 4 * h],
                    samples: evaluated + 1,
                }
            })
            .collect())
    }
}

impl Evaluator for GpuEvaluator {
    fn backend(&self) -> String {
        format!("gpu: {}", self.ctx.info.name)
    }

    fn perception(&self) -> &PackedPerception {
        &self.perception
    }

    fn encode(&self, images: &[ImageInput<'_>]) -> Result<Vec<Vec<f32>>, EvalError> {
        let p = &*self.perception;
        super::check_images(p, images)?;
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let _one =
            self.busy.lock().map_err(|_| EvalError::Backend("GPU evaluator poisoned".into()))?;
        let ctx = &*self.ctx;
        ctx.check()?;
        // Each image gets two regions of the largest activation (the image itself included).
        let image = p.image_floats();
        let widest = p
            .conv
            .iter()
            .map(|c| c.out_hw[0] * c.out_hw[1] * c.dense.output)
            .chain(p.dense.iter().map(|d| d.output))
            .chain([image])
            .max()
            .unwrap_or(image);
        let stride = 2 * widest;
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
                kind: 0,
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
        let n = p.dense.len();
        for (i, d) in p.dense.iter().enumerate() {
            let dst = if src == 0 { widest as u32 } else { 0 };
            let relu = (i % 2 == 0 && i + 1 < n) as u32;
            passes.push(EncodePass {
                kind: 1,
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
                cpass.dispatch_workgroups(outputs.div_ceil(ROLLOUT_WG), images.len() as u32, 1);
            }
        }
        let all = ctx.submit_and_read(commands, &act_buf, act.len())?;
        let e = p.embedding_len();
        Ok((0..images.len())
            .map(|i| all[i * stride + src as usize..i * stride + src as usize + e].to_vec())
            .collect())
    }

    fn evaluate(&self, batch: &[EvalRequest<'_>], out: &mut [EvalOutput]) -> Result<(), EvalError> {
        let p = &*self.perception;
        super::check_outputs(batch, out)?;
        if batch.is_empty() {
            return Ok(());
        }
        let h = p.horizon;
        let mut job = Job::default();
        let mut ks = Vec::new();
        for (i, r) in batch.iter().enumerate() {
            let k = check_request(p, r).map_err(|e| match e {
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
            mode: 0,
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
