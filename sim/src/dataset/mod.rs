//! The dataset format: chunked Apache Parquet files plus a JSON manifest, one directory per
//! dataset. It is not specific to the simulator: a real robot's log converted to this schema
//! trains the same way (see `sim/DATASET.md` for the schema, written for other tools).
//!
//! - [`schema`]: the manifest, the column layout and the version.
//! - [`writer`]: [`DatasetWriter`], a streaming writer that rolls over to a new chunk file every
//!   `chunk_rows` steps and writes the manifest last, so an interrupted collection is detected.
//! - [`reader`]: [`StepReader`] streams steps chunk by chunk; [`Dataset`] loads a whole
//!   dataset into memory for training; both validate every chunk against the manifest.
//! - [`capture`]: the shards `hint-server --capture` writes (a dataset per robot without a
//!   manifest, with the plans' own columns beside the schema's).
//! - [`window`]: [`Window`], the training windows `(o_t, s_t, a_{t:t+H}, dp_{t:t+H}, r_{t:t+H},
//!   mask)` with pose changes relative to the pose at `t`.

pub mod capture;
pub mod reader;
pub mod schema;
pub mod window;
pub mod writer;

pub use reader::{Dataset, StepReader};
pub use schema::{DatasetMeta, Manifest, SCHEMA_VERSION, Step};
pub use window::{Path, Window};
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collect::{CollectConfig, Collector, Policy};
    use crate::geometry::Pose;
    use crate::robot::RobotKind;
    use crate::world::EnvKind;

    fn collect(dir: &std::path::Path, steps: u64, chunk_rows: u64) -> Vec<Step> {
        let config = CollectConfig {
            worlds: 1,
            robot: RobotKind::Car,
            env: EnvKind::Room,
            steps,
            seed: 9,
            policy: Policy::Correlated,
            exact_odometry: false,
        };
        let mut w = DatasetWriter::create(
            dir,
            config.meta(),
            WriteOptions { chunk_rows, ..Default::default() },
        )
        .unwrap();
        let steps: Vec<Step> = Collector::new(config).collect();
        for s in &steps {
            w.write(s).unwrap();
        }
        let m = w.finish().unwrap();
        assert_eq!(m.steps as usize, steps.len());
        steps
    }

    fn synthetic_meta() -> DatasetMeta {
        DatasetMeta {
            schema_version: SCHEMA_VERSION,
            robot: "my-real-robot".into(),
            env: "lab".into(),
            dt: 0.5,
            image_shape: [2, 3, 3],
            action_names: vec!["v".into()],
            action_low: vec![0.0],
            action_high: vec![1.0],
            state_names: vec!["s".into()],
            policy: "teleop".into(),
            seed: None,
            worlds: None,
            created_by: "test".into(),
        }
    }

    /// Two episodes: 0 = rows 0..3 ending in a collision, 1 = rows 3..7 ending with the data.
    /// The robot drives 1 m forward per step and turns 0.1 rad right.
    fn synthetic(dir: &std::path::Path) -> Vec<Step> {
        let mut w = DatasetWriter::create(
            dir,
            synthetic_meta(),
            WriteOptions { chunk_rows: 2, ..Default::default() },
        )
        .unwrap();
        let mut out = Vec::new();
        let mut pose = Pose::new(5.0, 5.0, 1.0);
        for (i, (episode, done, collision)) in [
            (0, false, false),
            (0, false, false),
            (0, true, true),
            (1, false, false),
            (1, false, false),
            (1, false, false),
            (1, true, false),
        ]
        .into_iter()
        .enumerate()
        {
            let change = if done { Pose::default() } else { Pose::new(0.0, 1.0, 0.1) };
            let s = Step {
                episode,
                step: if episode == 0 { i as u32 } else { i as u32 - 3 },
                image: vec![i as u8; 18],
                state: vec![i as f32],
                action: vec![if done { 0.0 } else { 0.5 }],
                pose,
                pose_change: change,
                collision,
                done,
            };
            w.write(&s).unwrap();
            out.push(s);
            pose = if done { Pose::new(-3.0, 0.0, 0.0) } else { pose.compose(change) };
        }
        w.finish().unwrap();
        out
    }

    #[test]
    fn round_trip_across_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let written = collect(dir.path(), 2500, 1000);
        let m = reader::read_manifest(dir.path()).unwrap();
        assert_eq!(m.chunks.len(), 3);
        assert_eq!(m.collisions, written.iter().filter(|s| s.collision).count() as u64);
        let read: Vec<Step> = StepReader::open(dir.path()).unwrap().map(Result::unwrap).collect();
        assert_eq!(read, written);
        let d = Dataset::load(dir.path()).unwrap();
        assert_eq!(d.len(), 2500);
        assert_eq!(d.image(1234), &written[1234].image[..]);
    }

    #[test]
    fn windows_have_masks_cumulative_labels_and_relative_poses() {
        let dir = tempfile::tempdir().unwrap();
        let steps = synthetic(dir.path());
        let d = Dataset::load(dir.path()).unwrap();
        assert_eq!(d.meta().robot, "my-real-robot");
        assert_eq!(d.window_starts(), vec![0, 1, 3, 4, 5]);

        let w = d.window(0, 4);
        assert_eq!(w.mask, vec![1.0, 1.0, 0.0, 0.0]);
        assert_eq!(w.collisions, vec![0.0, 1.0, 1.0, 1.0]);
        assert!(w.has_collision() && d.window_has_collision(0, 4));
        assert_eq!(w.actions, vec![0.5, 0.5, 0.0, 0.0]);
        assert_eq!(w.image, &steps[0].image[..]);
        assert_eq!(w.prev_image, &steps[0].image[..], "first step of an episode repeats o_t");
        assert_eq!(w.state, &[0.0]);
        // dp_1 = pose at t+2 in the frame at t: two 1 m steps with a 0.1 rad right turn between.
        let expect =
            Pose::default().compose(Pose::new(0.0, 1.0, 0.1)).compose(Pose::new(0.0, 1.0, 0.1));
        assert!((w.pose_changes[3] - expect.x).abs() < 1e-5);
        assert!((w.pose_changes[4] - expect.y).abs() < 1e-5);
        assert!((w.pose_changes[5] - 0.2).abs() < 1e-5);
        assert!(expect.x < 0.0, "a right turn moves the robot to its right (-x)");

        let w = d.window(4, 4);
        assert_eq!(w.mask, vec![1.0, 1.0, 0.0, 0.0]);
        assert_eq!(w.collisions, vec![0.0; 4]);
        assert!(!w.has_collision() && !d.window_has_collision(4, 4));
        assert_eq!(w.prev_image, &steps[3].image[..]);
        // Frames further back stay inside the episode (episode 1 starts at step 3).
        assert_eq!(d.image_before(4, 1), &steps[3].image[..]);
        assert_eq!(d.image_before(4, 3), &steps[3].image[..]);
        assert_eq!(d.image_before(5, 2), &steps[3].image[..]);
        assert_eq!(d.image_before(5, 0), &steps[5].image[..]);
    }

    #[test]
    fn strided_paths_are_the_same_path_driven_faster() {
        let dir = tempfile::tempdir().unwrap();
        synthetic(dir.path());
        let d = Dataset::load(dir.path()).unwrap();
        // Episode 0 collides at its second step: the first block of two ends there.
        let p = d.path(0, 3, 2);
        assert_eq!(p.mask, vec![1.0, 0.0, 0.0]);
        assert_eq!(p.collisions, vec![1.0, 1.0, 1.0]);
        assert_eq!(p.pose_changes[..3], d.window(0, 2).pose_changes[3..6]);
        // Episode 1 ends without a collision after three steps: the cut block is masked.
        let p = d.path(3, 3, 2);
        assert_eq!(p.mask, vec![1.0, 0.0, 0.0]);
        assert_eq!(p.collisions, vec![0.0; 3]);

        let dir = tempfile::tempdir().unwrap();
        collect(dir.path(), 600, 10_000);
        let d = Dataset::load(dir.path()).unwrap();
        for t in d.window_starts() {
            let w = d.window(t, 12);
            let one = d.path(t, 12, 1);
            assert_eq!(
                (&one.pose_changes, &one.collisions, &one.mask),
                (&w.pose_changes, &w.collisions, &w.mask)
            );
            let three = d.path(t, 4, 3);
            for h in 0..4 {
                let k = 3 * h + 2;
                if w.mask[k] > 0.0 {
                    assert_eq!(three.mask[h], 1.0);
                    assert_eq!(
                        three.pose_changes[h * 3..h * 3 + 3],
                        w.pose_changes[k * 3..k * 3 + 3]
                    );
                    assert_eq!(three.collisions[h], w.collisions[k]);
                } else if three.mask[h] > 0.0 {
                    // Only a collision inside the block keeps a cut block.
                    assert_eq!(three.collisions[h], 1.0);
                    assert!(w.has_collision());
                }
            }
        }
    }

    #[test]
    fn offset_paths_are_the_later_path_seen_from_the_earlier_frame() {
        let dir = tempfile::tempdir().unwrap();
        synthetic(dir.path());
        let d = Dataset::load(dir.path()).unwrap();
        // Episode 0 collides at step 2, so no window starts there; episode 1 ends at step 6.
        assert!(d.can_offset(0, 1) && !d.can_offset(0, 2) && !d.can_offset(1, 2));
        assert!(d.can_offset(3, 2) && !d.can_offset(3, 3) && d.can_offset(4, 0));
        let p = d.path_from(0, 1, 2, 1);
        // The collision step (2) is the first of the offset path, as window 1's first.
        assert_eq!((p.mask, p.collisions), (vec![1.0, 0.0], vec![1.0, 1.0]));
        // Window 0's second pose (step 2 in the frame of step 0).
        assert_eq!(p.pose_changes[..3], d.window(0, 2).pose_changes[3..6]);

        let dir = tempfile::tempdir().unwrap();
        collect(dir.path(), 600, 10_000);
        let d = Dataset::load(dir.path()).unwrap();
        let mut checked = 0;
        for t in d.window_starts() {
            assert_eq!(d.path_from(t, 0, 8, 2), d.path(t, 8, 2));
            // Offset 3 from the frame at t is the tail of the 13-step window from t.
            if !d.can_offset(t, 3) {
                continue;
            }
            let (w, p) = (d.window(t, 13), d.path_from(t, 3, 10, 1));
            assert_eq!(p.mask, w.mask[3..]);
            assert_eq!(p.collisions, w.collisions[3..]);
            for (a, b) in p.pose_changes.iter().zip(&w.pose_changes[9..]) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
            // And its labels are the ones of the window starting 3 steps later.
            assert_eq!(p.collisions, d.window(t + 3, 10).collisions);
            checked += 1;
        }
        assert!(checked > 100);
    }

    #[test]
    fn collected_windows_match_recorded_pose_changes() {
        let dir = tempfile::tempdir().unwrap();
        let steps = collect(dir.path(), 600, 10_000);
        let d = Dataset::load(dir.path()).unwrap();
        let h = 6;
        for t in d.window_starts() {
            let w = d.window(t, h);
            let mut p = Pose::default();
            let mut yaw = 0.0f32;
            for k in 0..h {
                if w.mask[k] == 0.0 {
                    assert!(w.mask[k..].iter().all(|&m| m == 0.0), "mask never comes back");
                    break;
                }
                p = p.compose(steps[t + k].pose_change);
                yaw += steps[t + k].pose_change.yaw;
                assert!(
                    (w.pose_changes[k * 3] - p.x).abs() < 1e-4
                        && (w.pose_changes[k * 3 + 1] - p.y).abs() < 1e-4
                );
                assert!((w.pose_changes[k * 3 + 2] - yaw).abs() < 1e-4, "dyaw is unwrapped");
                assert_eq!(w.collisions[k] > 0.0, (1..=k + 1).any(|j| steps[t + j].collision));
            }
        }
    }

    #[test]
    fn refuses_non_empty_dir_unless_forced() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("notes.txt"), "mine").unwrap();
        let meta = synthetic_meta();
        let e =
            DatasetWriter::create(dir.path(), meta.clone(), WriteOptions::default()).err().unwrap();
        assert!(matches!(e, DatasetError::NotEmpty(_)), "{e}");
        synthetic(&dir.path().join("sub"));
        let forced = WriteOptions { force: true, ..Default::default() };
        DatasetWriter::create(&dir.path().join("sub"), meta, forced).unwrap().finish().unwrap();
        assert_eq!(reader::read_manifest(&dir.path().join("sub")).unwrap().steps, 0);
        assert_eq!(std::fs::read_to_string(dir.path().join("notes.txt")).unwrap(), "mine");
    }

    #[test]
    fn bad_steps_are_refused_naming_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let mut w =
            DatasetWriter::create(dir.path(), synthetic_meta(), WriteOptions::default()).unwrap();
        let good = Step {
            episode: 0,
            step: 0,
            image: vec![0; 18],
            state: vec![0.0],
            action: vec![0.0],
            pose: Pose::default(),
            pose_change: Pose::default(),
            collision: false,
            done: false,
        };
        for (bad, field) in [
            (Step { image: vec![0; 17], ..good.clone() }, "image"),
            (Step { state: vec![], ..good.clone() }, "state"),
            (Step { action: vec![f32::NAN], ..good.clone() }, "finite"),
        ] {
            let e = w.write(&bad).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        w.write(&Step { episode: 3, ..good.clone() }).unwrap();
        assert!(w.write(&good).unwrap_err().to_string().contains("episode"));
    }

    #[test]
    fn corrupt_truncated_and_missing_files_give_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        collect(dir.path(), 1500, 1000);
        let chunk = dir.path().join("chunk-00001.parquet");
        let bytes = std::fs::read(&chunk).unwrap();

        // Truncated: the footer is gone.
        std::fs::write(&chunk, &bytes[..bytes.len() / 2]).unwrap();
        let e = Dataset::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("chunk-00001.parquet"), "{e}");

        // Corrupted in the middle: page data no longer decodes or decompresses.
        let mut flipped = bytes.clone();
        for b in &mut flipped[1000..bytes.len() / 2] {
            *b ^= 0x5a;
        }
        std::fs::write(&chunk, &flipped).unwrap();
        let e = Dataset::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("chunk-00001.parquet"), "{e}");

        // Missing chunk.
        std::fs::remove_file(&chunk).unwrap();
        let e = Dataset::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("chunk-00001.parquet"), "{e}");

        // A chunk from another dataset.
        let other = tempfile::tempdir().unwrap();
        synthetic(other.path());
        std::fs::copy(other.path().join("chunk-00000.parquet"), &chunk).unwrap();
        let e = Dataset::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("chunk-00001.parquet") && e.contains("differs"), "{e}");

        // Manifest problems.
        let manifest = dir.path().join(schema::MANIFEST);
        let text = std::fs::read_to_string(&manifest).unwrap();
        std::fs::write(&manifest, text.replace("\"schema_version\": 1", "\"schema_version\": 99"))
            .unwrap();
        let e = Dataset::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("schema_version 99"), "{e}");
        std::fs::write(&manifest, "{ not json").unwrap();
        assert!(Dataset::load(dir.path()).unwrap_err().to_string().contains("manifest.json"));
        std::fs::remove_file(&manifest).unwrap();
        assert!(matches!(Dataset::load(dir.path()).unwrap_err(), DatasetError::NoManifest(_)));
    }
}
