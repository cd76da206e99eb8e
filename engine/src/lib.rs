//! `hint-engine`: HInt's planning engine, everything a plan needs and nothing of the network.
//!
//! - [`plan`]: the shared vocabulary (plan requests, plans, planner settings);
//! - [`eval`]: the [`eval::Evaluator`] trait, the fused [`eval::cpu::CpuEvaluator`] and the
//!   WGSL [`eval::gpu::GpuEvaluator`], reading models in the packed layout of [`eval::packed`];
//! - [`planner`]: [`planner::Mppi`], [`planner::Cem`] and the conventional
//!   [`planner::HierarchyBaseline`], all stateless (warm start in, plan out);
//! - [`reward`]: the paper's task rewards, with arrival in a goal region;
//! - [`models`]: a model repository read with `hint-format` and packed for planning, with each
//!   robot's serving profile (its reward, views, horizon and planner defaults: data, not code);
//! - [`rng`]: counter-based random numbers shared with the shaders.
//!
//! `hint-server` wraps it in gRPC; the benchmarks and the closed-loop tools call it directly.

pub mod eval;
pub mod models;
pub mod plan;
pub mod planner;
pub mod reward;
pub mod rng;
