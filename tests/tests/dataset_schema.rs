//! End to end: a dataset written by `hint-sim` is readable by a plain Parquet reader that knows
//! only the documented schema (sim/DATASET.md), as another tool (pandas, a converter for real
//! robot logs) would read it.

use std::fs::File;

use arrow_array::{
    Array, BooleanArray, FixedSizeBinaryArray, Float32Array, ListArray, StringArray,
};
use hint_sim::collect::{CollectConfig, Collector, Policy};
use hint_sim::dataset::{DatasetWriter, WriteOptions};
use hint_sim::{EnvKind, RobotKind};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

#[test]
fn documented_schema_is_what_is_on_disk() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let config = CollectConfig {
        robot: RobotKind::CarLag,
        env: EnvKind::Room,
        steps: 500,
        seed: 1,
        policy: Policy::Uniform,
        worlds: 1,
        exact_odometry: false,
    };
    let mut w = DatasetWriter::create(dir.path(), config.meta(), WriteOptions::default())?;
    for s in Collector::new(config) {
        w.write(&s)?;
    }
    w.finish()?;

    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("manifest.json"))?)?;
    assert_eq!(manifest["schema_version"], 1);
    assert_eq!(manifest["image_shape"], serde_json::json!([54, 96, 3]));
    assert_eq!(
        manifest["state_names"].as_array().unwrap().len(),
        3,
        "car-lag's state holds its last 3 actions"
    );
    let file = manifest["chunks"][0]["file"].as_str().unwrap();

    let reader =
        ParquetRecordBatchReaderBuilder::try_new(File::open(dir.path().join(file))?)?.build()?;
    let mut rows = 0;
    let mut collisions = 0;
    for batch in reader {
        let batch = batch?;
        let col = |n: &str| batch.column_by_name(n).unwrap_or_else(|| panic!("column {n}"));
        let image = col("image").as_any().downcast_ref::<FixedSizeBinaryArray>().unwrap();
        assert_eq!(image.value_length(), 54 * 96 * 3);
        let state = col("state").as_any().downcast_ref::<ListArray>().unwrap();
        assert_eq!(state.value(0).len(), 3);
        let action = col("action").as_any().downcast_ref::<ListArray>().unwrap();
        assert_eq!(action.value(0).len(), 1);
        for name in ["x", "y", "yaw", "dx", "dy", "dyaw"] {
            assert!(col(name).as_any().downcast_ref::<Float32Array>().is_some(), "{name}");
        }
        let collision = col("collision").as_any().downcast_ref::<BooleanArray>().unwrap();
        collisions += collision.true_count();
        assert!(col("done").as_any().downcast_ref::<BooleanArray>().is_some());
        let robot = col("robot").as_any().downcast_ref::<StringArray>().unwrap();
        assert_eq!(robot.value(0), "car-lag");
        rows += batch.num_rows();
    }
    assert_eq!(rows, 500);
    assert_eq!(collisions as u64, manifest["collisions"].as_u64().unwrap());
    Ok(())
}
