//! HInt's experiments, as a library that `hint-bench` runs as subcommands: what is judged by
//! where robots end up rather than by how fast a plan is.
//! - [`navigate`]: the navigation benchmark on dev or test worlds (Wilson intervals, SPL, the
//!   oracle decomposition of [`oracle`]), and the experiments it tries through the research
//!   wrappers: [`memory`], [`margin`], [`riskmap`], [`reshape`] (collision terms over the engine's
//!   one rescoring wrapper) and [`stride`];
//! - [`paper`]: the paper's tables through a real server and `hint-robot` clients;
//! - [`tune`]: the dev-world tuner of a robot's serving profile; [`turning`]: its turning radii;
//! - [`rank`]: how well the perception model ranks the paths of one image;
//! - [`closed_loop`]: closed-loop episodes in-process, over [`local::LocalPlanner`];
//! - [`flywheel`]: the fleet teaches the server (capture, training, shadow, promotion) end to end.

pub mod closed_loop;
pub mod flywheel;
pub mod local;
pub mod margin;
pub mod memory;
pub mod navigate;
pub mod oracle;
pub mod paper;
pub mod rank;
pub mod reshape;
pub mod riskmap;
pub mod stride;
#[cfg(test)]
mod testkit;
pub mod tune;
pub mod turning;

pub(crate) use hint_sim::report::percentile;
