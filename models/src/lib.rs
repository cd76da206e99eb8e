//! `hint-models`: HInt's learned halves, defined and trained with burn.
//!
//! - [`perception`]: the shared perception model (BADGR's network), split into the image
//!   encoder that runs once per plan and the per-sample head the planners evaluate K times.
//! - [`dynamics`]: a robot's dynamics model (state + actions -> pose changes).
//! - [`data`], [`train`], [`metrics`]: rebalanced batches from `hint-sim` datasets, training
//!   loops, held-out accuracy/AUC/RMSE.
//! - [`weights`], [`repo`]: the documented tensor layout in safetensors and the model repository
//!   (`perception/`, `dynamics/<robot>/`) with validating loaders.
//!
//! Devices: `cpu` is burn's flex backend; `gpu` is burn-wgpu on the best adapter.

pub mod data;
pub mod device;
pub mod dynamics;
pub mod lstm;
pub mod metrics;
pub mod perception;
pub mod plot;
pub mod repo;
pub mod train;
pub mod weights;

#[cfg(test)]
pub(crate) mod testutil;
