//! The manifest and the column layout of a dataset chunk (schema version 1).
//!
//! One Parquet row is one control step `t`:
//!
//! | column | type | meaning |
//! |---|---|---|
//! | `episode` | uint32 | episode index; an episode ends at a collision or at the end of the data |
//! | `step` | uint32 | index of the step inside its episode |
//! | `image` | fixed_size_binary(H*W*C) | camera image at `t`, RGB bytes, row-major `[H][W][C]` |
//! | `state` | `list<float32>` | robot state `s_t` (layout `state_names`, may be empty) |
//! | `action` | `list<float32>` | action `a_t` executed from `t` to `t+1` (zeros where `done`) |
//! | `x`, `y`, `yaw` | float32 | pose at `t` in the world (odometry) frame, metres / radians |
//! | `dx`, `dy`, `dyaw` | float32 | pose at `t+1` in the robot frame at `t` (zeros where `done`) |
//! | `collision` | bool | the robot is in collision at `t` (reward `r_t = -1`) |
//! | `done` | bool | last row of its episode: no action was executed from it |
//! | `robot`, `env` | utf8 | data source, repeated per row so that mixed files stay self-describing |
//!
//! Frames: `dy` is forward, `dx` is to the robot's left, `dyaw` positive is a right turn (the
//! frame of [`crate::geometry`]). The same metadata as the manifest's is stored as JSON under
//! the Parquet key `hint.meta` of every chunk.

use std::path::Path;
use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema};
use serde::{Deserialize, Serialize};

use super::DatasetError;
use crate::geometry::Pose;

/// Version of this layout; readers refuse other versions.
pub const SCHEMA_VERSION: u32 = 1;
/// File name of the manifest inside a dataset directory.
pub const MANIFEST: &str = "manifest.json";
/// Parquet key-value metadata key holding [`DatasetMeta`] as JSON.
pub const META_KEY: &str = "hint.meta";

/// What a dataset is: the source and its layouts. Stored in the manifest and in every chunk.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    /// Layout version, [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Data source (robot kind, or any name for a real robot's log).
    pub robot: String,
    /// Environment the data was recorded in.
    pub env: String,
    /// Control period, seconds.
    pub dt: f32,
    /// `[rows, columns, channels]` of `image`.
    pub image_shape: [usize; 3],
    /// Names of the action components.
    pub action_names: Vec<String>,
    /// Lower action bounds.
    pub action_low: Vec<f32>,
    /// Upper action bounds.
    pub action_high: Vec<f32>,
    /// Names of the state components.
    pub state_names: Vec<String>,
    /// Collection policy (`correlated`, `uniform`, or free text for logs).
    pub policy: String,
    /// Seed of a simulated collection (its first world's seed).
    pub seed: Option<u64>,
    /// Worlds of a simulated collection: seeds `seed, seed + 1, ..`, an equal share of the
    /// steps in each (absent in datasets written before multi-world collection: one world).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worlds: Option<u64>,
    /// Program that wrote it.
    pub created_by: String,
}

impl DatasetMeta {
    /// The metadata of data a simulated robot of `robot` recorded in `env` under `policy`, in
    /// the worlds `seed .. seed + worlds` (`(seed, worlds)`), written by `created_by`.
    pub fn simulated(
        robot: crate::RobotKind,
        env: crate::EnvKind,
        policy: &str,
        (seed, worlds): (u64, u64),
        created_by: &str,
    ) -> Self {
        let spec = robot.spec();
        let names = |n: &[&str]| n.iter().map(|s| s.to_string()).collect();
        Self {
            schema_version: SCHEMA_VERSION,
            robot: robot.name().to_string(),
            env: env.name().to_string(),
            dt: spec.dt,
            image_shape: [crate::IMAGE_HEIGHT, crate::IMAGE_WIDTH, crate::IMAGE_CHANNELS],
            action_names: names(spec.action_names),
            action_low: spec.action_low.clone(),
            action_high: spec.action_high.clone(),
            state_names: names(spec.state_names),
            policy: policy.to_string(),
            seed: Some(seed),
            worlds: (worlds > 1).then_some(worlds),
            created_by: created_by.to_string(),
        }
    }

    /// Bytes of one image.
    pub fn image_bytes(&self) -> usize {
        self.image_shape.iter().product()
    }

    /// Checks internal consistency, naming the field that is off.
    ///
    /// # Errors
    /// [`DatasetError::Invalid`] naming the field.
    pub fn validate(&self, path: &Path) -> Result<(), DatasetError> {
        let bad = |m: String| Err(DatasetError::invalid(path, m));
        if self.schema_version != SCHEMA_VERSION {
            return bad(format!(
                "schema_version {} is not supported (this build reads version {SCHEMA_VERSION})",
                self.schema_version
            ));
        }
        if self.image_shape.contains(&0) {
            return bad(format!("image_shape {:?} has a zero dimension", self.image_shape));
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return bad(format!("dt {} must be a positive number of seconds", self.dt));
        }
        let n = self.action_names.len();
        if n == 0 {
            return bad("action_names is empty".into());
        }
        if self.action_low.len() != n || self.action_high.len() != n {
            return bad(format!(
                "action_low ({}) and action_high ({}) must have one bound per action ({n})",
                self.action_low.len(),
                self.action_high.len()
            ));
        }
        for i in 0..n {
            let (lo, hi) = (self.action_low[i], self.action_high[i]);
            if lo.is_nan() || hi.is_nan() || lo > hi {
                return bad(format!(
                    "action bound {i}: low {} > high {}",
                    self.action_low[i], self.action_high[i]
                ));
            }
        }
        Ok(())
    }
}

/// A chunk file and its row count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChunkInfo {
    /// File name inside the dataset directory.
    pub file: String,
    /// Rows (steps) in it.
    pub rows: u64,
}

/// `manifest.json`: the metadata, the totals and the chunk list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Source and layouts.
    #[serde(flatten)]
    pub meta: DatasetMeta,
    /// Total rows.
    pub steps: u64,
    /// Number of episodes.
    pub episodes: u64,
    /// Rows with `collision` set.
    pub collisions: u64,
    /// Chunk files in order.
    pub chunks: Vec<ChunkInfo>,
}

/// One recorded step, as written and read.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Step {
    /// Episode index.
    pub episode: u32,
    /// Index inside the episode.
    pub step: u32,
    /// Image bytes, `image_shape` row-major.
    pub image: Vec<u8>,
    /// State `s_t`.
    pub state: Vec<f32>,
    /// Action `a_t` (zeros where `done`).
    pub action: Vec<f32>,
    /// Pose at `t` (odometry frame).
    pub pose: Pose,
    /// Pose at `t+1` relative to the pose at `t` (zeros where `done`).
    pub pose_change: Pose,
    /// In collision at `t`.
    pub collision: bool,
    /// Last row of the episode.
    pub done: bool,
}

/// The Arrow schema of a chunk for images of `image_bytes` bytes.
pub fn arrow_schema(image_bytes: usize) -> Arc<Schema> {
    let list = || DataType::List(Arc::new(Field::new("item", DataType::Float32, false)));
    let f32c = |n: &str| Field::new(n, DataType::Float32, false);
    Arc::new(Schema::new(vec![
        Field::new("episode", DataType::UInt32, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("image", DataType::FixedSizeBinary(image_bytes as i32), false),
        Field::new("state", list(), false),
        Field::new("action", list(), false),
        f32c("x"),
        f32c("y"),
        f32c("yaw"),
        f32c("dx"),
        f32c("dy"),
        f32c("dyaw"),
        Field::new("collision", DataType::Boolean, false),
        Field::new("done", DataType::Boolean, false),
        Field::new("robot", DataType::Utf8, false),
        Field::new("env", DataType::Utf8, false),
    ]))
}
