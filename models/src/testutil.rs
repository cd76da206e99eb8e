//! Helpers shared by the unit tests: small generated datasets.

use std::path::Path;

use hint_sim::collect::{CollectConfig, Collector, Policy};
use hint_sim::dataset::{DatasetWriter, WriteOptions};
use hint_sim::{EnvKind, RobotKind};

/// Collects `steps` steps of `robot` in `env` into `dir`.
pub fn collect(dir: &Path, robot: RobotKind, env: EnvKind, steps: u64, policy: Policy) {
    let config =
        CollectConfig { robot, env, steps, seed: 5, policy, worlds: 1, exact_odometry: false };
    let mut w = DatasetWriter::create(dir, config.meta(), WriteOptions::default()).expect("writer");
    for s in Collector::new(config) {
        w.write(&s).expect("write");
    }
    w.finish().expect("finish");
}
