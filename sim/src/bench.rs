//! Throughput measurements behind `hint-sim bench`: camera frames per second and full
//! collection steps per second (simulate, render, encode, write Parquet), on one core.

use std::time::Instant;

use rand::SeedableRng;
use serde::Serialize;

use crate::camera::{Camera, IMAGE_BYTES};
use crate::collect::{CollectConfig, Collector, Policy};
use crate::dataset::{DatasetWriter, Step, WriteOptions};
use crate::geometry::Pose;
use crate::robot::RobotKind;
use crate::world::{EnvKind, World};

/// Results of [`run`].
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// Camera frames rendered per second on one core, over all environment families.
    pub frames_per_s: f64,
    /// Frames per second per environment family.
    pub frames_per_s_by_env: Vec<(String, f64)>,
    /// Collection steps per second on one core, Parquet writing included.
    pub collect_steps_per_s: f64,
    /// On-disk size of 10,000 collected steps, megabytes (10^6 bytes).
    pub dataset_mb_per_10k_steps: f64,
    /// Frames rendered per environment.
    pub frames: usize,
    /// Steps collected.
    pub collect_steps: u64,
}

/// Renders `frames` frames in each environment and collects `steps` steps (car in the room).
///
/// # Errors
/// When the temporary dataset cannot be written.
pub fn run(frames: usize, steps: u64) -> anyhow::Result<BenchReport> {
    let mut image = vec![0u8; IMAGE_BYTES];
    let mut by_env = Vec::new();
    let (mut total_frames, mut total_s) = (0usize, 0.0f64);
    for env in EnvKind::ALL {
        let world = World::generate(env, 1);
        let spec = RobotKind::Jackal.spec();
        let camera = Camera::new(spec.camera);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        let poses: Vec<Pose> = (0..frames)
            .map(|_| world.random_free_pose(spec.footprint_radius, 0.0, &mut rng))
            .collect();
        let start = Instant::now();
        let mut checksum = 0u64;
        for p in &poses {
            camera.render(&world, *p, spec.camera.height, &mut image);
            checksum = checksum.wrapping_add(u64::from(image[IMAGE_BYTES / 2]));
        }
        let s = start.elapsed().as_secs_f64();
        std::hint::black_box(checksum);
        by_env.push((env.name().to_string(), frames as f64 / s));
        total_frames += frames;
        total_s += s;
    }

    let dir = tempfile::tempdir()?;
    let config = CollectConfig {
        robot: RobotKind::Car,
        env: EnvKind::Room,
        steps,
        seed: 3,
        policy: Policy::Correlated,
        worlds: 1,
        exact_odometry: false,
    };
    let start = Instant::now();
    let mut writer = DatasetWriter::create(dir.path(), config.meta(), WriteOptions::default())?;
    let mut collector = Collector::new(config);
    let mut step = Step::default();
    while collector.next_into(&mut step) {
        writer.write(&step)?;
    }
    writer.finish()?;
    let collect_s = start.elapsed().as_secs_f64();
    let bytes: u64 = std::fs::read_dir(dir.path())?
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .sum();
    Ok(BenchReport {
        frames_per_s: total_frames as f64 / total_s,
        frames_per_s_by_env: by_env,
        collect_steps_per_s: steps as f64 / collect_s,
        dataset_mb_per_10k_steps: bytes as f64 / steps as f64 * 10_000.0 / 1e6,
        frames,
        collect_steps: steps,
    })
}
