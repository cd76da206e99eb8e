//! The dataset format: chunked Apache Parquet files plus a JSON manifest, one directory per
//! dataset. It is not specific to the simulator: a real robot's log converted to this schema
//! trains the same way (see `sim/DATASET.md` for the schema, written for other tools).
//!
//! - [`schema`]: the manifest, the column layout and the version.
//! - [`writer`]: [`DatasetWriter`], a streaming writer that rolls over to a new chunk file every
//!   `chunk_rows` steps and writes the manifest last, so an interrupted collection is detected.
//! - [`reader`]: [`StepReader`] streams steps chunk by chunk; [`Dataset`] loads a whole
//!   dataset into memory for training; both validate every chunk against the manifest.
//! - [`window`]: [`Window`], the training windows `(o_t, s_t, a_{t:t+H}, dp_{t:t+H}, r_{t:t+H},
//!   mask)` with pose changes relative to the pose at `t`.

pub mod reader;
pub mod schema;
pub mod window;
pub mod writer;

pub use reader::{Dataset, StepReader};
pub use schema::{DatasetMeta, Manifest, SCHEMA_VERSION, Step};
pub use window::Window;
pub use writer::{DatasetWriter, WriteOptions};

use std::path::PathBuf;

/// Everything that can go wrong reading or writing a dataset; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// Filesystem error on a named path.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The output directory already holds files and `force` was not given.
    #[error("{0}: directory is not empty (pass --force to overwrite the dataset in it)")]
    NotEmpty(PathBuf),
    /// No manifest: not a dataset, or a collection that did not finish.
    #[error(
        "{0}: no manifest.json; this is not a hint dataset, or the collection writing it did not finish"
    )]
    NoManifest(PathBuf),
    /// The manifest or a chunk is malformed; the message says which field.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the field or column.
        message: String,
    },
    /// A chunk could not be decoded as Parquet (corrupt or truncated).
    #[error("{path}: not a readable Parquet chunk (corrupt or truncated?): {source}")]
    Parquet {
        /// The chunk file.
        path: PathBuf,
        /// The decoder's error.
        source: parquet::errors::ParquetError,
    },
    /// Arrow-level error while building or decoding a batch.
    #[error("{path}: {source}")]
    Arrow {
        /// The chunk file.
        path: PathBuf,
        /// The underlying error.
        source: arrow_schema::ArrowError,
    },
    /// A step handed to the writer does not fit the dataset's layout.
    #[error("step {index}: {message}")]
    BadStep {
        /// Index of the step in the dataset.
        index: u64,
        /// Which field is wrong.
        message: String,
    },
}

impl DatasetError {
    pub(crate) fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Invalid { path: path.into(), message: message.into() }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
}
