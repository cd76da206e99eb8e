//! Streaming dataset writer: buffers steps into Arrow columns, writes Parquet row groups of
//! [`ROW_GROUP`] rows, rolls to a new chunk every `chunk_rows` steps, and writes the manifest
//! only when [`DatasetWriter::finish`] succeeds. Chunks are written under a `.partial` name and
//! renamed when complete, so a crash never leaves a file that looks finished.

use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeBinaryArray, Float32Array, ListArray, RecordBatch,
    StringArray, UInt32Array,
};
use arrow_buffer::{OffsetBuffer, ScalarBuffer};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;

use super::DatasetError;
use super::schema::{ChunkInfo, DatasetMeta, MANIFEST, META_KEY, Manifest, Step, arrow_schema};

/// Rows per Parquet row group (about 16 MB of raw images).
pub const ROW_GROUP: usize = 1024;

/// How to write.
#[derive(Clone, Copy, Debug)]
pub struct WriteOptions {
    /// Replace a dataset already in the directory instead of refusing.
    pub force: bool,
    /// Steps per chunk file.
    pub chunk_rows: u64,
    /// zstd level for all columns (1 is fast; images dominate the size).
    pub zstd_level: i32,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self { force: false, chunk_rows: 10_000, zstd_level: 1 }
    }
}

/// Column buffers of the row group being filled.
#[derive(Default)]
pub(super) struct Columns {
    episode: Vec<u32>,
    step: Vec<u32>,
    image: Vec<u8>,
    /// Flattened list values and their end offsets (the start offset 0 is implied).
    state: (Vec<f32>, Vec<i32>),
    action: (Vec<f32>, Vec<i32>),
    pose: [Vec<f32>; 6],
    collision: Vec<bool>,
    done: Vec<bool>,
}

/// Writes one dataset directory.
pub struct DatasetWriter {
    dir: PathBuf,
    meta: DatasetMeta,
    options: WriteOptions,
    props: WriterProperties,
    current: Option<(ArrowWriter<File>, PathBuf, String, u64)>,
    columns: Columns,
    chunks: Vec<ChunkInfo>,
    steps: u64,
    episodes: u64,
    collisions: u64,
    last_episode: Option<u32>,
}

impl DatasetWriter {
    /// Opens `dir` for a new dataset described by `meta`, creating it if needed.
    ///
    /// # Errors
    /// [`DatasetError::NotEmpty`] when `dir` has files and `options.force` is false;
    /// [`DatasetError::Invalid`] when `meta` is inconsistent; I/O errors naming the path.
    pub fn create(
        dir: &Path,
        meta: DatasetMeta,
        options: WriteOptions,
    ) -> Result<Self, DatasetError> {
        meta.validate(&dir.join(MANIFEST))?;
        if options.chunk_rows == 0 {
            return Err(DatasetError::invalid(dir, "chunk_rows must be at least 1"));
        }
        if dir.exists() {
            let entries: Vec<_> = fs::read_dir(dir)
                .map_err(|e| DatasetError::io(dir, e))?
                .collect::<Result<_, _>>()
                .map_err(|e| DatasetError::io(dir, e))?;
            if !entries.is_empty() {
                if !options.force {
                    return Err(DatasetError::NotEmpty(dir.to_path_buf()));
                }
                // Remove only what a dataset consists of; other files are the user's.
                for e in entries {
                    let name = e.file_name().to_string_lossy().into_owned();
                    if name == MANIFEST || (name.starts_with("chunk-") && name.contains(".parquet"))
                    {
                        fs::remove_file(e.path()).map_err(|err| DatasetError::io(e.path(), err))?;
                    }
                }
            }
        } else {
            fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
        }
        let props = properties(&meta, options.zstd_level, dir)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            meta,
            options,
            props,
            current: None,
            columns: Columns::default(),
            chunks: Vec::new(),
            steps: 0,
            episodes: 0,
            collisions: 0,
            last_episode: None,
        })
    }

    /// The metadata this writer stamps on every chunk.
    pub fn meta(&self) -> &DatasetMeta {
        &self.meta
    }

    /// Steps written so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Appends one step.
    ///
    /// # Errors
    /// [`DatasetError::BadStep`] naming the field that does not fit the layout (image size,
    /// state or action length, non-finite numbers, episodes out of order); I/O and Parquet
    /// errors naming the chunk.
    pub fn write(&mut self, s: &Step) -> Result<(), DatasetError> {
        check_step(&self.meta, s, self.steps)?;
        match self.last_episode {
            Some(e) if s.episode < e => {
                let message = format!("episode {} after episode {e}", s.episode);
                return Err(DatasetError::BadStep { index: self.steps, message });
            }
            Some(e) if s.episode == e => {}
            _ => self.episodes += 1,
        }
        self.last_episode = Some(s.episode);
        self.columns.push(s);
        self.steps += 1;
        self.collisions += u64::from(s.collision);
        let c = &self.columns;
        let in_chunk = self.current.as_ref().map_or(0, |c| c.3) + c.episode.len() as u64;
        if c.episode.len() >= ROW_GROUP || in_chunk >= self.options.chunk_rows {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes buffered rows to the current chunk (opening one if needed) and closes the chunk
    /// when it is full.
    fn flush(&mut self) -> Result<(), DatasetError> {
        let rows = self.columns.episode.len();
        if rows == 0 {
            return Ok(());
        }
        if self.current.is_none() {
            let name = format!("chunk-{:05}.parquet", self.chunks.len());
            let partial = self.dir.join(format!("{name}.partial"));
            let file = File::create(&partial).map_err(|e| DatasetError::io(&partial, e))?;
            let w = ArrowWriter::try_new(
                file,
                arrow_schema(self.meta.image_bytes()),
                Some(self.props.clone()),
            )
            .map_err(|e| DatasetError::Parquet { path: partial.clone(), source: e })?;
            self.current = Some((w, partial, name, 0));
        }
        let batch = self.take_batch()?;
        let (w, partial, _, n) = self.current.as_mut().expect("opened above");
        w.write(&batch).map_err(|e| DatasetError::Parquet { path: partial.clone(), source: e })?;
        *n += rows as u64;
        if *n >= self.options.chunk_rows {
            self.close_chunk()?;
        }
        Ok(())
    }

    fn take_batch(&mut self) -> Result<RecordBatch, DatasetError> {
        batch(&self.meta, std::mem::take(&mut self.columns), &self.dir)
    }

    fn close_chunk(&mut self) -> Result<(), DatasetError> {
        if let Some((w, partial, name, rows)) = self.current.take() {
            w.close().map_err(|e| DatasetError::Parquet { path: partial.clone(), source: e })?;
            let done = self.dir.join(&name);
            fs::rename(&partial, &done).map_err(|e| DatasetError::io(&done, e))?;
            self.chunks.push(ChunkInfo { file: name, rows });
        }
        Ok(())
    }

    /// Flushes everything, closes the last chunk and writes `manifest.json`.
    ///
    /// # Errors
    /// I/O and Parquet errors naming the file.
    pub fn finish(mut self) -> Result<Manifest, DatasetError> {
        self.flush()?;
        self.close_chunk()?;
        let manifest = Manifest {
            meta: self.meta.clone(),
            steps: self.steps,
            episodes: self.episodes,
            collisions: self.collisions,
            chunks: std::mem::take(&mut self.chunks),
        };
        let path = self.dir.join(MANIFEST);
        let tmp = self.dir.join(format!("{MANIFEST}.partial"));
        let json = serde_json::to_string_pretty(&manifest).expect("manifest serializes");
        fs::write(&tmp, json).map_err(|e| DatasetError::io(&tmp, e))?;
        fs::rename(&tmp, &path).map_err(|e| DatasetError::io(&path, e))?;
        Ok(manifest)
    }
}

/// The Parquet settings of a chunk of `meta`'s dataset: zstd at `level`, no dictionary for the
/// images, row groups of [`ROW_GROUP`], the metadata under [`META_KEY`].
pub(super) fn properties(
    meta: &DatasetMeta,
    level: i32,
    path: &Path,
) -> Result<WriterProperties, DatasetError> {
    let level = ZstdLevel::try_new(level)
        .map_err(|e| DatasetError::invalid(path, format!("zstd_level: {e}")))?;
    let meta_json = serde_json::to_string(meta).expect("metadata serializes");
    Ok(WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_column_dictionary_enabled(ColumnPath::from("image"), false)
        .set_max_row_group_row_count(Some(ROW_GROUP))
        .set_key_value_metadata(Some(vec![KeyValue::new(META_KEY.to_string(), meta_json)]))
        .build())
}

/// Checks that step `index` fits `meta`'s layout, naming the field that does not.
pub(super) fn check_step(meta: &DatasetMeta, s: &Step, index: u64) -> Result<(), DatasetError> {
    let bad = |m: String| Err(DatasetError::BadStep { index, message: m });
    if s.image.len() != meta.image_bytes() {
        return bad(format!("image has {} bytes, expected {}", s.image.len(), meta.image_bytes()));
    }
    if s.state.len() != meta.state_names.len() {
        return bad(format!(
            "state has {} values, expected {}",
            s.state.len(),
            meta.state_names.len()
        ));
    }
    if s.action.len() != meta.action_names.len() {
        return bad(format!(
            "action has {} values, expected {}",
            s.action.len(),
            meta.action_names.len()
        ));
    }
    let p = [s.pose.x, s.pose.y, s.pose.yaw, s.pose_change.x, s.pose_change.y, s.pose_change.yaw];
    if !(p.iter().chain(&s.state).chain(&s.action).all(|v| v.is_finite())) {
        return bad("pose, pose change, state and action must be finite".into());
    }
    Ok(())
}

impl Columns {
    /// Appends one (checked) step.
    pub(super) fn push(&mut self, s: &Step) {
        self.episode.push(s.episode);
        self.step.push(s.step);
        self.image.extend_from_slice(&s.image);
        for (col, v) in [(&mut self.state, &s.state), (&mut self.action, &s.action)] {
            col.0.extend_from_slice(v);
            col.1.push(col.0.len() as i32);
        }
        let p =
            [s.pose.x, s.pose.y, s.pose.yaw, s.pose_change.x, s.pose_change.y, s.pose_change.yaw];
        for (col, v) in self.pose.iter_mut().zip(p) {
            col.push(v);
        }
        self.collision.push(s.collision);
        self.done.push(s.done);
    }
}

/// A `list<float32>` column from flattened values and their end offsets.
pub(super) fn float_lists(
    item: &Arc<arrow_schema::Field>,
    (values, ends): (Vec<f32>, Vec<i32>),
    path: &Path,
) -> Result<ArrayRef, DatasetError> {
    let offsets = OffsetBuffer::new(ScalarBuffer::from_iter(std::iter::once(0).chain(ends)));
    ListArray::try_new(item.clone(), offsets, Arc::new(Float32Array::from(values)), None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| DatasetError::Arrow { path: path.to_path_buf(), source: e })
}

/// The record batch of buffered columns `c` of `meta`'s dataset (errors name `path`).
pub(super) fn batch(
    meta: &DatasetMeta,
    c: Columns,
    path: &Path,
) -> Result<RecordBatch, DatasetError> {
    let rows = c.episode.len();
    let arrow = |e| DatasetError::Arrow { path: path.to_path_buf(), source: e };
    let image = FixedSizeBinaryArray::try_from_iter(c.image.chunks_exact(meta.image_bytes()))
        .map_err(arrow)?;
    let text = |s: &str| Arc::new(StringArray::from(vec![s; rows])) as ArrayRef;
    let [x, y, yaw, dx, dy, dyaw] = c.pose.map(|v| Arc::new(Float32Array::from(v)) as ArrayRef);
    let schema = arrow_schema(meta.image_bytes());
    let item = |i: usize| match schema.field(i).data_type() {
        arrow_schema::DataType::List(item) => item.clone(),
        _ => unreachable!("column {i} of the schema is a list"),
    };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from(c.episode)),
        Arc::new(UInt32Array::from(c.step)),
        Arc::new(image),
        float_lists(&item(3), c.state, path)?,
        float_lists(&item(4), c.action, path)?,
        x,
        y,
        yaw,
        dx,
        dy,
        dyaw,
        Arc::new(BooleanArray::from(c.collision)),
        Arc::new(BooleanArray::from(c.done)),
        text(&meta.robot),
        text(&meta.env),
    ];
    RecordBatch::try_new(schema, columns).map_err(arrow)
}
