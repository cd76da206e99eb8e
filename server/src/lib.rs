//! `hint-server`: HInt's planning service. This crate holds everything a plan needs:
//! - [`eval`]: the [`eval::Evaluator`] trait and the fused [`eval::cpu::CpuEvaluator`], reading
//!   models in the packed layout of [`eval::packed`];
//! - [`planner`]: [`planner::Mppi`], [`planner::Cem`] and the conventional
//!   [`planner::HierarchyBaseline`], all stateless (warm start in, plan out);
//! - [`reward`]: the paper's task rewards;
//! - [`models`]: a model repository loaded for planning;
//! - [`closed_loop`]: in-process planning for the simulator's closed loop;
//! - [`service`]: the gRPC service (`hint-server`), batching, deadlines, metrics, reload.

pub mod closed_loop;
pub mod eval;
pub mod models;
pub mod planner;
pub mod reward;
pub mod rng;
pub mod service;
