//! `hint-bench` as a library: what the end-to-end tests share with the benchmarks.
//! - [`local`]: [`local::LocalPlanner`], in-process plans for the simulator's closed loop.

pub mod local;
