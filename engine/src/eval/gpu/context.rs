//! The GPU a [`super::GpuEvaluator`] runs on: adapter choice, the device and its queue, error
//! and device-loss tracking (every failure becomes [`EvalError::Backend`]), buffer creation and
//! the submit-and-read-back helpers.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use crate::eval::EvalError;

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
    pub(super) device: wgpu::Device,
    pub(super) queue: wgpu::Queue,
    pub(super) info: wgpu::AdapterInfo,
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
        // wgpu's GL backend is refused: its device is one GL context that every thread must
        // lock, and the evaluator's concurrent use of it deadlocks ("Could not lock adapter
        // context", wgpu-hal gles/device.rs) or fails; a machine with Mesa's OpenGL but no
        // Vulkan driver offers llvmpipe only through it.
        let refused: Vec<String> = adapters
            .iter()
            .filter(|a| a.get_info().backend == wgpu::Backend::Gl)
            .map(|a| a.get_info().name)
            .collect();
        let adapter = adapters
            .into_iter()
            .filter(|a| a.get_info().backend != wgpu::Backend::Gl)
            .filter(|a| {
                policy == AdapterPolicy::AllowSoftware
                    || a.get_info().device_type != wgpu::DeviceType::Cpu
            })
            .filter(|a| {
                a.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
            })
            .min_by_key(|a| adapter_rank(a.get_info().device_type))
            .ok_or_else(|| {
                let kind = match policy {
                    AdapterPolicy::Hardware => "hardware GPU",
                    AdapterPolicy::AllowSoftware => "GPU (hardware or software)",
                };
                let gl = if refused.is_empty() {
                    String::new()
                } else {
                    format!(
                        "; refused (OpenGL backend, not safe for the evaluator): {}",
                        refused.join(", ")
                    )
                };
                if found.is_empty() {
                    format!("no {kind} adapter: wgpu found none (is a Vulkan driver installed?)")
                } else {
                    format!(
                        "no {kind} adapter with compute shaders on Vulkan, Metal or DX12; wgpu \
                         found: {}{gl} (a Vulkan driver, e.g. mesa-vulkan-drivers, gives one)",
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

    pub(super) fn check(&self) -> Result<(), EvalError> {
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

    pub(super) fn storage(&self, label: &str, data: &[u8]) -> wgpu::Buffer {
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

    pub(super) fn readback_buffer(&self, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Submits `commands` and reads back `buffer` (its first `floats` values) through a new
    /// staging buffer.
    pub(super) fn submit_and_read(
        &self,
        commands: wgpu::CommandEncoder,
        buffer: &wgpu::Buffer,
        floats: usize,
    ) -> Result<Vec<f32>, EvalError> {
        let staging = self.readback_buffer((floats.max(4) * 4) as u64);
        self.submit_and_read_via(commands, buffer, floats, &staging)
    }

    /// Submits `commands` and reads back `buffer`'s first `floats` values through `staging`.
    pub(super) fn submit_and_read_via(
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
        // The map callback runs in whichever thread's poll sees the work done: when another
        // thread polls the same device, it can still be on its way as our poll returns.
        match rx.recv_timeout(std::time::Duration::from_secs(30)) {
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
