//! Captured fleet data: what `hint-server --capture` writes, in the dataset schema.
//!
//! A capture directory holds [`MARKER`] and one folder per robot id, each a dataset without a
//! manifest: a set of shard files (`*.parquet`), each a complete chunk of the dataset schema
//! ([`super::schema`]) with the metadata under the usual Parquet key, plus these columns:
//!
//! | column | type | meaning |
//! |---|---|---|
//! | `plan_id` | utf8 | the plan whose first action the row's `action` executed |
//! | `goal_x`, `goal_y`, `goal_radius` | float32 | the request's goal in the robot frame |
//! | `planned_actions` | `list<float32>` | the chosen sequence, `[horizon][action_dim]` |
//! | `predicted_collision` | `list<float32>` | its collision probabilities, `[horizon]` |
//! | `perception_version`, `dynamics_version` | utf8 | the models that planned it |
//! | `reported` | bool | `action`, `dx..dyaw` and the next row's `collision` are the robot's report |
//!
//! Readers of the plain schema ignore them. Rows of an episode are consecutive plans of one
//! robot, joined to the steps the robot reported executing from them: the executed action,
//! its odometry pose change and whether it bumped (poses are integrated from the odometry, so
//! `x, y, yaw` start at zero in each episode). An episode ends at a bump (its last row has
//! `collision`, as the simulator's do) or where the reports stop.
//!
//! Shards are written whole under a `.partial` name and renamed, so a reader never sees a half
//! file; [`super::reader::read_manifest`] lists a folder's shards as its chunks, in name order,
//! and the reader numbers episodes apart across shards.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, BooleanArray, Float32Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;

use super::DatasetError;
use super::schema::{DatasetMeta, Step};
use super::writer::{Columns, batch, check_step, float_lists, properties};

/// The file that marks a directory as a capture directory (its folders are datasets).
pub const MARKER: &str = "capture.json";
/// Suffix of a shard file.
pub const SHARD_SUFFIX: &str = ".parquet";
/// Suffix of a shard being written; renamed to its final name when complete.
pub const PARTIAL_SUFFIX: &str = ".parquet.partial";

/// One captured row: a dataset step and what the plan behind it was.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CapturedStep {
    /// The step in the dataset schema.
    pub step: Step,
    /// The plan whose first action was executed from this row.
    pub plan_id: String,
    /// Goal `[x, y, radius]` in the robot frame.
    pub goal: [f32; 3],
    /// The chosen action sequence.
    pub planned_actions: Vec<f32>,
    /// Its predicted collision probabilities.
    pub predicted_collision: Vec<f32>,
    /// Perception model version that planned it.
    pub perception_version: String,
    /// Dynamics model version that planned it.
    pub dynamics_version: String,
    /// Whether the row's outcome is a robot's report (false on an episode's last row).
    pub reported: bool,
}

fn extra_fields() -> Vec<Field> {
    let list = || DataType::List(Arc::new(Field::new("item", DataType::Float32, false)));
    vec![
        Field::new("plan_id", DataType::Utf8, false),
        Field::new("goal_x", DataType::Float32, false),
        Field::new("goal_y", DataType::Float32, false),
        Field::new("goal_radius", DataType::Float32, false),
        Field::new("planned_actions", list(), false),
        Field::new("predicted_collision", list(), false),
        Field::new("perception_version", DataType::Utf8, false),
        Field::new("dynamics_version", DataType::Utf8, false),
        Field::new("reported", DataType::Boolean, false),
    ]
}

/// Encodes `rows` as one shard of `meta`'s dataset (zstd at `level`), in memory.
///
/// # Errors
/// [`DatasetError::BadStep`] naming the row and field that do not fit `meta`'s layout, or
/// episodes out of order; Arrow and Parquet errors (named `shard`).
pub fn encode_shard(
    meta: &DatasetMeta,
    rows: &[CapturedStep],
    level: i32,
) -> Result<Vec<u8>, DatasetError> {
    let path = Path::new("shard");
    meta.validate(path)?;
    let mut columns = Columns::default();
    let mut last = None;
    for (i, r) in rows.iter().enumerate() {
        check_step(meta, &r.step, i as u64)?;
        if last.is_some_and(|e| r.step.episode < e) {
            let message = format!("episode {} after a later one", r.step.episode);
            return Err(DatasetError::BadStep { index: i as u64, message });
        }
        last = Some(r.step.episode);
        let extra = r.goal.iter().chain(&r.planned_actions).chain(&r.predicted_collision);
        if !extra.clone().all(|v| v.is_finite()) {
            let message = "goal, planned actions and predicted collisions must be finite".into();
            return Err(DatasetError::BadStep { index: i as u64, message });
        }
        columns.push(&r.step);
    }
    let base = batch(meta, columns, path)?;
    let fields = extra_fields();
    let item = |i: usize| match fields[i].data_type() {
        DataType::List(item) => item.clone(),
        _ => unreachable!("field {i} is a list"),
    };
    let lists = |f: fn(&CapturedStep) -> &Vec<f32>| {
        let mut values = Vec::new();
        let mut ends = Vec::with_capacity(rows.len());
        for r in rows {
            values.extend_from_slice(f(r));
            ends.push(values.len() as i32);
        }
        (values, ends)
    };
    let text = |f: fn(&CapturedStep) -> &str| {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f))) as ArrayRef
    };
    let goal = |k: usize| {
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.goal[k]))) as ArrayRef
    };
    let extra: Vec<ArrayRef> = vec![
        text(|r| &r.plan_id),
        goal(0),
        goal(1),
        goal(2),
        float_lists(&item(4), lists(|r| &r.planned_actions), path)?,
        float_lists(&item(5), lists(|r| &r.predicted_collision), path)?,
        text(|r| &r.perception_version),
        text(|r| &r.dynamics_version),
        Arc::new(BooleanArray::from_iter(rows.iter().map(|r| Some(r.reported)))),
    ];
    let mut all_fields: Vec<Field> =
        base.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
    all_fields.extend(fields);
    let mut all_columns = base.columns().to_vec();
    all_columns.extend(extra);
    let schema = Arc::new(Schema::new(all_fields));
    let arrow = |e| DatasetError::Arrow { path: path.to_path_buf(), source: e };
    let batch = RecordBatch::try_new(schema.clone(), all_columns).map_err(arrow)?;
    let parquet = |e| DatasetError::Parquet { path: path.to_path_buf(), source: e };
    let mut out = Vec::new();
    let mut w = ArrowWriter::try_new(&mut out, schema, Some(properties(meta, level, path)?))
        .map_err(parquet)?;
    w.write(&batch).map_err(parquet)?;
    w.close().map_err(parquet)?;
    Ok(out)
}

/// The robot folders of capture directory `dir` that hold shards, in name order; `None` when
/// `dir` is not a capture directory (no [`MARKER`]).
///
/// # Errors
/// The directory cannot be listed.
pub fn robot_datasets(dir: &Path) -> Result<Option<Vec<std::path::PathBuf>>, DatasetError> {
    if !dir.join(MARKER).is_file() {
        return Ok(None);
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let e = e.map_err(|e| DatasetError::io(dir, e))?;
        let p = e.path();
        if p.is_dir() && !shard_files(&p)?.is_empty() {
            out.push(p);
        }
    }
    out.sort();
    Ok(Some(out))
}

/// The complete shard files in `dir` (`*.parquet`, not `.partial`), by name.
///
/// # Errors
/// The directory cannot be listed.
pub fn shard_files(dir: &Path) -> Result<Vec<String>, DatasetError> {
    let mut names = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let e = e.map_err(|e| DatasetError::io(dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.ends_with(SHARD_SUFFIX) && !name.starts_with('.') && e.path().is_file() {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Dataset, DatasetError, StepReader};
    use crate::geometry::Pose;

    fn meta() -> DatasetMeta {
        let mut m = DatasetMeta::simulated(
            crate::RobotKind::Jackal,
            crate::EnvKind::Urban,
            "capture",
            (1, 1),
            "test",
        );
        m.image_shape = [2, 3, 3];
        m
    }

    fn rows(episodes: u32, len: u32, collide: bool) -> Vec<CapturedStep> {
        let m = meta();
        let mut out = Vec::new();
        for e in 0..episodes {
            for t in 0..=len {
                let done = t == len;
                out.push(CapturedStep {
                    step: Step {
                        episode: e,
                        step: t,
                        image: vec![(t * 10 + e) as u8; m.image_bytes()],
                        state: vec![0.5; m.state_names.len()],
                        action: if done { vec![0.0; 2] } else { vec![0.1, 0.2] },
                        pose: Pose::new(0.0, 0.1 * t as f32, 0.0),
                        pose_change: if done { Pose::default() } else { Pose::new(0.0, 0.1, 0.0) },
                        collision: done && collide,
                        done,
                    },
                    plan_id: format!("p{e}-{t}"),
                    goal: [1.0, 2.0, 0.5],
                    planned_actions: vec![0.1; 8],
                    predicted_collision: vec![0.25; 4],
                    perception_version: "4".into(),
                    dynamics_version: "1".into(),
                    reported: !done,
                });
            }
        }
        out
    }

    /// A capture directory with a robot folder; the folder.
    fn capture_dir(root: &Path) -> std::path::PathBuf {
        std::fs::write(root.join(MARKER), "{}").unwrap();
        let robot = root.join("jackal");
        std::fs::create_dir_all(&robot).unwrap();
        robot
    }

    #[test]
    fn shards_read_back_as_one_dataset_with_episodes_apart() {
        let root = tempfile::tempdir().unwrap();
        let dir = capture_dir(root.path());
        let dir = &dir;
        let m = meta();
        // Two shards that both number their episodes from 0.
        for (i, collide) in [(0, true), (1, false)] {
            let bytes = encode_shard(&m, &rows(3, 4, collide), 1).unwrap();
            std::fs::write(dir.join(format!("{i:03}{SHARD_SUFFIX}")), bytes).unwrap();
        }
        // A shard cut off mid-write never counts.
        std::fs::write(dir.join(format!("002{PARTIAL_SUFFIX}")), b"PAR1 half").unwrap();
        let d = Dataset::load(dir).unwrap();
        assert_eq!(d.len(), 30);
        assert_eq!(d.manifest.chunks.len(), 2);
        assert_eq!(d.manifest.episodes, 6);
        assert_eq!(d.manifest.collisions, 3);
        let mut episodes = d.episodes.clone();
        episodes.dedup();
        assert_eq!(episodes, vec![0, 1, 2, 3, 4, 5]);
        // Windows start at every executed step and never cross an episode.
        assert_eq!(d.window_starts().len(), 24);
        let w = d.window(0, 4);
        assert_eq!(w.mask, vec![1.0; 4]);
        assert_eq!(w.collisions, vec![0.0, 0.0, 0.0, 1.0]);
        let steps: Vec<Step> = StepReader::open(dir).unwrap().collect::<Result<_, _>>().unwrap();
        assert_eq!(steps[5].step, 0);
        assert_eq!(steps[5].image, rows(3, 4, true)[5].step.image);
    }

    #[test]
    fn a_row_that_does_not_fit_is_named() {
        let m = meta();
        let mut r = rows(1, 2, false);
        r[1].step.action = vec![0.0; 3];
        let e = encode_shard(&m, &r, 1).unwrap_err().to_string();
        assert!(e.contains("step 1") && e.contains("action has 3 values"), "{e}");
        let mut r = rows(1, 2, false);
        r[2].predicted_collision[0] = f32::NAN;
        let e = encode_shard(&m, &r, 1).unwrap_err().to_string();
        assert!(e.contains("step 2") && e.contains("finite"), "{e}");
    }

    #[test]
    fn shards_of_other_datasets_are_refused_naming_the_file() {
        let root = tempfile::tempdir().unwrap();
        let dir = capture_dir(root.path());
        let m = meta();
        std::fs::write(dir.join("a.parquet"), encode_shard(&m, &rows(1, 2, false), 1).unwrap())
            .unwrap();
        let mut other = m.clone();
        other.robot = "kobuki".into();
        std::fs::write(dir.join("b.parquet"), encode_shard(&other, &rows(1, 2, false), 1).unwrap())
            .unwrap();
        let e = Dataset::load(&dir).unwrap_err().to_string();
        assert!(e.contains("b.parquet") && e.contains("differs"), "{e}");
        // Outside a capture directory a folder without a manifest is an unfinished collection.
        std::fs::remove_file(root.path().join(MARKER)).unwrap();
        assert!(matches!(Dataset::load(&dir).unwrap_err(), DatasetError::NoManifest(_)));
    }
}
