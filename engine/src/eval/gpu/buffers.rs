//! Device buffers of the plan pipelines: the [`Pool`] kept from call to call (grown, never
//! shrunk, so a plan allocates nothing on the device) and the bind-group layout entries in the
//! order of `shaders/bindings.wgsl`.

/// The plan pipelines' buffers, kept from call to call and grown (to the next power of two)
/// when a batch needs more, so that a plan allocates nothing on the device.
#[derive(Default)]
pub(super) struct Pool {
    /// Pass settings, requests, dynamics, inputs, samples, outputs, plan (bindings 0, 1, 4-8).
    pub(super) buffers: [Option<(wgpu::Buffer, u64)>; 7],
    pub(super) readback: Option<(wgpu::Buffer, u64)>,
    pub(super) group: Option<wgpu::BindGroup>,
}

impl Pool {
    /// Buffer `i` of at least `bytes`; a new one (and a new bind group) when it is too small.
    pub(super) fn ensure(
        &mut self,
        dev: &wgpu::Device,
        i: usize,
        bytes: u64,
        uniform: bool,
    ) -> &wgpu::Buffer {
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

    pub(super) fn buffer(&self, i: usize) -> &wgpu::Buffer {
        &self.buffers[i].as_ref().expect("ensured before use").0
    }
}

const POOL_LABELS: [&str; 7] =
    ["passes", "requests", "dynamics", "inputs", "samples", "outputs", "plan"];

pub(super) fn bgl_entry(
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

pub(super) const READ: wgpu::BufferBindingType =
    wgpu::BufferBindingType::Storage { read_only: true };
pub(super) const WRITE: wgpu::BufferBindingType =
    wgpu::BufferBindingType::Storage { read_only: false };
pub(super) const UNIFORM: wgpu::BufferBindingType = wgpu::BufferBindingType::Uniform;

/// The plan pipelines' bindings, in the order of `shaders/bindings.wgsl`: pass, requests,
/// perception layout, perception weights, dynamics weights, inputs, samples, outputs, plan.
pub(super) const PLAN_BINDINGS: [wgpu::BufferBindingType; 9] =
    [UNIFORM, READ, READ, READ, READ, READ, WRITE, WRITE, WRITE];
