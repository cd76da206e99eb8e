//! `hint-format`: the model format that training writes and the planning engine reads, with
//! every check a model directory must pass, and nothing of burn.
//!
//! - [`config`]: the network sizes of a perception or dynamics model (`config.json`) and the
//!   tensors, with their shapes, that a model of those sizes has;
//! - [`error`]: what goes wrong reading them, naming the file;
//! - [`weights`]: float32 tensors in PyTorch's layouts in `weights.safetensors`;
//! - [`repo`]: a model directory (`manifest.json`, `config.json`, `weights.safetensors`) and a
//!   repository (`perception/`, `dynamics/<robot>/`): validating readers and the writer;
//! - [`image`]: the camera image a perception model takes (shape, frame stacking);
//! - [`profile`]: a robot's serving profile (`dynamics/<robot>/serving.toml`): its reward,
//!   views, horizon, planner defaults and measured turning;
//! - [`testkit`]: small valid models for other crates' tests.
//!
//! `hint-models` (training, burn) builds its modules from these types; `hint-engine` packs the
//! same tensors for the plan-time evaluators. Both therefore refuse the same broken files with
//! the same messages.

pub mod config;
pub mod error;
pub mod image;
pub mod profile;
pub mod repo;
pub mod testkit;
pub mod weights;
