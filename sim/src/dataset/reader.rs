//! Reading datasets: [`read_manifest`], the streaming [`StepReader`] and the in-memory
//! [`Dataset`] that training samples windows from. Every chunk is checked against the
//! manifest (metadata, column types, row counts) before its rows are trusted, and every error
//! names the file it is about.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, BooleanArray, FixedSizeBinaryArray, Float32Array, ListArray, RecordBatch, UInt32Array,
};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};

use super::DatasetError;
use super::schema::{DatasetMeta, MANIFEST, META_KEY, Manifest, Step, arrow_schema};
use crate::geometry::Pose;

/// Reads and validates `DIR/manifest.json`; for a robot's folder of a capture directory (its
/// parent holds [`super::capture::MARKER`]; [`super::capture`]), the manifest its shards'
/// metadata makes (episode and collision counts zero: [`Dataset::load`] counts them). A dataset
/// folder elsewhere without a manifest is one whose collection did not finish.
///
/// # Errors
/// [`DatasetError::NoManifest`] when it is missing and there are no shards;
/// [`DatasetError::Invalid`] when it does not parse or is inconsistent (naming the field).
pub fn read_manifest(dir: &Path) -> Result<Manifest, DatasetError> {
    let path = dir.join(MANIFEST);
    if !dir.is_dir() {
        return Err(DatasetError::invalid(dir, "not a directory"));
    }
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let captured = dir.parent().is_some_and(|p| p.join(super::capture::MARKER).is_file());
            let shards = if captured { shard_manifest(dir)? } else { None };
            return shards.ok_or_else(|| DatasetError::NoManifest(dir.to_path_buf()));
        }
        Err(e) => return Err(DatasetError::io(&path, e)),
    };
    let m: Manifest = serde_json::from_str(&text)
        .map_err(|e| DatasetError::invalid(&path, format!("manifest does not parse: {e}")))?;
    m.meta.validate(&path)?;
    let rows: u64 = m.chunks.iter().map(|c| c.rows).sum();
    if rows != m.steps {
        return Err(DatasetError::invalid(
            &path,
            format!("steps is {} but the chunks hold {rows} rows", m.steps),
        ));
    }
    for c in &m.chunks {
        if c.file.contains('/') || c.file.contains('\\') || c.file.starts_with('.') {
            return Err(DatasetError::invalid(
                &path,
                format!("chunk file name '{}' must be a plain file name", c.file),
            ));
        }
    }
    Ok(m)
}

/// The manifest of a folder of captured shards: the first shard's metadata, every shard as a
/// chunk with its row count. `None` when there are no shards.
fn shard_manifest(dir: &Path) -> Result<Option<Manifest>, DatasetError> {
    let names = super::capture::shard_files(dir)?;
    let mut meta = None;
    let mut chunks = Vec::with_capacity(names.len());
    for name in names {
        let path = dir.join(&name);
        let file = File::open(&path).map_err(|e| DatasetError::io(&path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| DatasetError::Parquet { path: path.clone(), source: e })?;
        let stored = stored_meta(&path, builder.metadata().file_metadata())?;
        stored.validate(&path)?;
        let rows = builder.metadata().file_metadata().num_rows() as u64;
        match &meta {
            None => meta = Some(stored),
            Some(m) if *m != stored => {
                return Err(DatasetError::invalid(
                    &path,
                    "shard metadata differs from the first shard's (mixed datasets?)",
                ));
            }
            Some(_) => {}
        }
        chunks.push(super::schema::ChunkInfo { file: name, rows });
    }
    Ok(meta.map(|meta| Manifest {
        meta,
        steps: chunks.iter().map(|c| c.rows).sum(),
        episodes: 0,
        collisions: 0,
        chunks,
    }))
}

fn stored_meta(
    path: &Path,
    file_meta: &parquet::file::metadata::FileMetaData,
) -> Result<DatasetMeta, DatasetError> {
    let stored = file_meta
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|k| k.key == META_KEY))
        .and_then(|k| k.value.clone())
        .ok_or_else(|| {
            DatasetError::invalid(path, format!("Parquet metadata key '{META_KEY}' is missing"))
        })?;
    serde_json::from_str(&stored)
        .map_err(|e| DatasetError::invalid(path, format!("'{META_KEY}' does not parse: {e}")))
}

/// Streams the steps of a dataset in order, one chunk at a time.
pub struct StepReader {
    /// Shards without a manifest number their episodes each from 0: the reader numbers them
    /// apart (each shard's after the last one's).
    renumber: bool,
    /// Added to the episodes of the current chunk (when renumbering).
    episode_base: u32,
    /// One past the largest episode number handed out so far.
    episode_end: u32,
    dir: PathBuf,
    manifest: Manifest,
    next_chunk: usize,
    current: Option<(ParquetRecordBatchReader, PathBuf, u64, u64)>,
    pending: std::vec::IntoIter<Step>,
    last_episode: Option<u32>,
    failed: bool,
}

impl StepReader {
    /// Opens the dataset in `dir`.
    ///
    /// # Errors
    /// As [`read_manifest`].
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        let manifest = read_manifest(dir)?;
        Ok(Self {
            renumber: !dir.join(MANIFEST).is_file(),
            episode_base: 0,
            episode_end: 0,
            dir: dir.to_path_buf(),
            manifest,
            next_chunk: 0,
            current: None,
            pending: Vec::new().into_iter(),
            last_episode: None,
            failed: false,
        })
    }

    /// The validated manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    fn open_chunk(&mut self) -> Result<bool, DatasetError> {
        let Some(info) = self.manifest.chunks.get(self.next_chunk) else { return Ok(false) };
        self.next_chunk += 1;
        let path = self.dir.join(&info.file);
        let file = File::open(&path).map_err(|e| DatasetError::io(&path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| DatasetError::Parquet { path: path.clone(), source: e })?;
        let file_meta = builder.metadata().file_metadata();
        let stored = stored_meta(&path, file_meta)?;
        self.episode_base = self.episode_end;
        if stored != self.manifest.meta {
            return Err(DatasetError::invalid(
                &path,
                "chunk metadata differs from manifest.json (mixed datasets?)",
            ));
        }
        if file_meta.num_rows() as u64 != info.rows {
            return Err(DatasetError::invalid(
                &path,
                format!("holds {} rows but manifest.json says {}", file_meta.num_rows(), info.rows),
            ));
        }
        check_columns(&path, builder.schema(), self.manifest.meta.image_bytes())?;
        let reader = builder
            .with_batch_size(1024)
            .build()
            .map_err(|e| DatasetError::Parquet { path: path.clone(), source: e })?;
        self.current = Some((reader, path, info.rows, 0));
        Ok(true)
    }

    fn fill(&mut self) -> Result<bool, DatasetError> {
        loop {
            if self.current.is_none() && !self.open_chunk()? {
                return Ok(false);
            }
            let (reader, path, rows, seen) = self.current.as_mut().expect("opened");
            match reader.next() {
                Some(Ok(batch)) => {
                    *seen += batch.num_rows() as u64;
                    let mut steps = decode(&batch, path, &self.manifest.meta)?;
                    if self.renumber {
                        for s in &mut steps {
                            s.episode =
                                s.episode.checked_add(self.episode_base).ok_or_else(|| {
                                    DatasetError::invalid(&*path, "more than 2^32 episodes")
                                })?;
                            self.episode_end = self.episode_end.max(s.episode.saturating_add(1));
                        }
                    }
                    for s in &steps {
                        if self.last_episode.is_some_and(|e| s.episode < e) {
                            return Err(DatasetError::invalid(
                                &*path,
                                format!("episode {} appears after a later one", s.episode),
                            ));
                        }
                        self.last_episode = Some(s.episode);
                    }
                    self.pending = steps.into_iter();
                    return Ok(true);
                }
                Some(Err(e)) => {
                    let p = path.clone();
                    return Err(DatasetError::Arrow { path: p, source: e });
                }
                None => {
                    if *seen != *rows {
                        return Err(DatasetError::invalid(
                            &*path,
                            format!("ended after {seen} of {rows} rows (truncated?)"),
                        ));
                    }
                    self.current = None;
                }
            }
        }
    }
}

impl Iterator for StepReader {
    type Item = Result<Step, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        if let Some(s) = self.pending.next() {
            return Some(Ok(s));
        }
        match self.fill() {
            Ok(true) => self.pending.next().map(Ok),
            Ok(false) => None,
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

/// Checks that every column the schema needs is there with a compatible type.
fn check_columns(
    path: &Path,
    schema: &arrow_schema::Schema,
    image_bytes: usize,
) -> Result<(), DatasetError> {
    for want in arrow_schema(image_bytes).fields() {
        let got = schema.field_with_name(want.name()).map_err(|_| {
            DatasetError::invalid(path, format!("column '{}' is missing", want.name()))
        })?;
        let ok = match (want.data_type(), got.data_type()) {
            (DataType::List(_), DataType::List(item)) => item.data_type() == &DataType::Float32,
            (w, g) => w == g,
        };
        if !ok {
            return Err(DatasetError::invalid(
                path,
                format!(
                    "column '{}' has type {}, expected {}",
                    want.name(),
                    got.data_type(),
                    want.data_type()
                ),
            ));
        }
    }
    Ok(())
}

fn column<'a, T: 'static>(
    batch: &'a RecordBatch,
    path: &Path,
    name: &str,
) -> Result<&'a T, DatasetError> {
    let c = batch
        .column_by_name(name)
        .ok_or_else(|| DatasetError::invalid(path, format!("column '{name}' is missing")))?;
    if c.null_count() > 0 {
        return Err(DatasetError::invalid(path, format!("column '{name}' has null values")));
    }
    c.as_any().downcast_ref::<T>().ok_or_else(|| {
        DatasetError::invalid(path, format!("column '{name}' has type {}", c.data_type()))
    })
}

fn lists(
    batch: &RecordBatch,
    path: &Path,
    name: &str,
    dim: usize,
) -> Result<Vec<Vec<f32>>, DatasetError> {
    let l: &ListArray = column(batch, path, name)?;
    let values = l.values().as_any().downcast_ref::<Float32Array>().ok_or_else(|| {
        DatasetError::invalid(path, format!("column '{name}' items are not float32"))
    })?;
    if values.null_count() > 0 {
        return Err(DatasetError::invalid(path, format!("column '{name}' has null items")));
    }
    let offsets = l.value_offsets();
    (0..l.len())
        .map(|i| {
            let (a, b) = (offsets[i] as usize, offsets[i + 1] as usize);
            if b - a != dim {
                return Err(DatasetError::invalid(
                    path,
                    format!("column '{name}' row {i} has {} values, expected {dim}", b - a),
                ));
            }
            Ok(values.values()[a..b].to_vec())
        })
        .collect()
}

fn decode(batch: &RecordBatch, path: &Path, meta: &DatasetMeta) -> Result<Vec<Step>, DatasetError> {
    let episode: &UInt32Array = column(batch, path, "episode")?;
    let step: &UInt32Array = column(batch, path, "step")?;
    let image: &FixedSizeBinaryArray = column(batch, path, "image")?;
    let f = |n| column::<Float32Array>(batch, path, n);
    let (x, y, yaw, dx, dy, dyaw) = (f("x")?, f("y")?, f("yaw")?, f("dx")?, f("dy")?, f("dyaw")?);
    let collision: &BooleanArray = column(batch, path, "collision")?;
    let done: &BooleanArray = column(batch, path, "done")?;
    let state = lists(batch, path, "state", meta.state_names.len())?;
    let action = lists(batch, path, "action", meta.action_names.len())?;
    let mut out = Vec::with_capacity(batch.num_rows());
    for (i, (state, action)) in state.into_iter().zip(action).enumerate() {
        let pose = Pose::new(x.value(i), y.value(i), yaw.value(i));
        let pose_change = Pose::new(dx.value(i), dy.value(i), dyaw.value(i));
        let finite = [pose.x, pose.y, pose.yaw, pose_change.x, pose_change.y, pose_change.yaw]
            .iter()
            .chain(&state)
            .chain(&action)
            .all(|v| v.is_finite());
        if !finite {
            return Err(DatasetError::invalid(
                path,
                format!("row {i} has a non-finite pose, state or action"),
            ));
        }
        out.push(Step {
            episode: episode.value(i),
            step: step.value(i),
            image: image.value(i).to_vec(),
            state,
            action,
            pose,
            pose_change,
            collision: collision.value(i),
            done: done.value(i),
        });
    }
    Ok(out)
}

/// A whole dataset in memory, column by column, for random access by the window sampler.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// Where it was loaded from.
    pub dir: PathBuf,
    /// The validated manifest.
    pub manifest: Manifest,
    /// All images back to back.
    pub images: Vec<u8>,
    /// All states back to back (`state_dim` each).
    pub states: Vec<f32>,
    /// All actions back to back (`action_dim` each).
    pub actions: Vec<f32>,
    /// Pose at each step.
    pub poses: Vec<Pose>,
    /// Episode index of each step.
    pub episodes: Vec<u32>,
    /// In collision at each step.
    pub collisions: Vec<bool>,
    /// Last row of its episode.
    pub done: Vec<bool>,
}

impl Dataset {
    /// Loads and validates the dataset in `dir`.
    ///
    /// # Errors
    /// Any [`DatasetError`] from the manifest or a chunk, naming the file.
    pub fn load(dir: &Path) -> Result<Self, DatasetError> {
        let reader = StepReader::open(dir)?;
        let manifest = reader.manifest().clone();
        let n = manifest.steps as usize;
        let meta = &manifest.meta;
        let mut d = Dataset {
            dir: dir.to_path_buf(),
            images: Vec::with_capacity(n * meta.image_bytes()),
            states: Vec::with_capacity(n * meta.state_names.len()),
            actions: Vec::with_capacity(n * meta.action_names.len()),
            poses: Vec::with_capacity(n),
            episodes: Vec::with_capacity(n),
            collisions: Vec::with_capacity(n),
            done: Vec::with_capacity(n),
            manifest: manifest.clone(),
        };
        for s in reader {
            let s = s?;
            d.images.extend_from_slice(&s.image);
            d.states.extend_from_slice(&s.state);
            d.actions.extend_from_slice(&s.action);
            d.poses.push(s.pose);
            d.episodes.push(s.episode);
            d.collisions.push(s.collision);
            d.done.push(s.done);
        }
        if d.manifest.episodes == 0 && !d.is_empty() {
            // Shards without a manifest: count what was read.
            d.manifest.episodes = 1 + d.episodes.windows(2).filter(|w| w[0] != w[1]).count() as u64;
            d.manifest.collisions = d.collisions.iter().filter(|&&c| c).count() as u64;
        }
        Ok(d)
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether it holds no steps.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Layout and source.
    pub fn meta(&self) -> &DatasetMeta {
        &self.manifest.meta
    }

    /// Image of step `t`.
    pub fn image(&self, t: usize) -> &[u8] {
        let n = self.meta().image_bytes();
        &self.images[t * n..(t + 1) * n]
    }

    /// State of step `t`.
    pub fn state(&self, t: usize) -> &[f32] {
        let n = self.meta().state_names.len();
        &self.states[t * n..(t + 1) * n]
    }

    /// Action of step `t`.
    pub fn action(&self, t: usize) -> &[f32] {
        let n = self.meta().action_names.len();
        &self.actions[t * n..(t + 1) * n]
    }
}
