// Bindings of the plan pipelines (rollout, mppi_update, cem_update); layout.wgsl goes first.
// Keep in sync with `PLAN_BINDINGS` in `engine/src/eval/gpu/buffers.rs`.

@group(0) @binding(0) var<uniform> pass_: Pass;
@group(0) @binding(1) var<storage, read> requests: array<Request>;
@group(0) @binding(2) var<storage, read> perception_layout: Perception;
@group(0) @binding(3) var<storage, read> perception: array<f32>;
@group(0) @binding(4) var<storage, read> dynamics: array<f32>;
@group(0) @binding(5) var<storage, read> inputs: array<f32>;
@group(0) @binding(6) var<storage, read_write> samples: array<f32>;
@group(0) @binding(7) var<storage, read_write> outputs: array<f32>;
@group(0) @binding(8) var<storage, read_write> plan: array<f32>;
