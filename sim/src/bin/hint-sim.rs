//! `hint-sim`: collect, inspect, render and benchmark simulated robot data.
//!
//! Every subcommand that other tools script has `--json`, printing one JSON object on stdout;
//! progress and human-readable summaries go to stderr.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use serde_json::json;

use hint_sim::WorldSplit;
use hint_sim::camera::{Camera, IMAGE_BYTES};
use hint_sim::collect::{CollectConfig, Collector, Policy};
use hint_sim::dataset::reader::read_manifest;
use hint_sim::dataset::{DatasetWriter, Step, StepReader, WriteOptions};
use hint_sim::robot::RobotKind;
use hint_sim::viz;
use hint_sim::world::{EnvKind, World};

#[derive(Parser)]
#[command(
    name = "hint-sim",
    version,
    about = "Simulated robots and heterogeneous datasets for hint",
    long_about = "Simulated robots and heterogeneous datasets for hint.\n\n\
        Generates worlds of four visually distinct families (room, office, urban, industrial), \
        renders 54x96 first-person RGB images by ray casting, drives ten kinds of robot \
        (car, car-limited, car-right-only, car-lag, jackal, jackal-limited, kobuki, drone-slow, \
        drone-fast, person) with random-walk policies, and writes chunked Parquet datasets \
        (schema: sim/DATASET.md)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Collect a dataset: a robot wanders a generated world under a random walk.
    Collect {
        /// Robot kind (see `hint-sim list`).
        #[arg(long)]
        robot: RobotKind,
        /// Environment family: room, office, urban or industrial.
        #[arg(long)]
        env: EnvKind,
        /// Number of steps (rows) to record.
        #[arg(long)]
        steps: u64,
        /// Seed of the (first) world and the collection; the same seed gives the same dataset.
        /// Must be a training world (below 1,000,000; dev and test worlds are never collected in).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Spread the steps over this many worlds (seeds SEED .. SEED+WORLDS), an equal share
        /// each; a perception model trained on one world has seen one room.
        #[arg(long, default_value_t = 1)]
        worlds: u64,
        /// Output directory; must be empty or absent unless --force.
        #[arg(long)]
        out: PathBuf,
        /// `correlated` (smooth random walk, for perception data) or `uniform` (independent
        /// actions, for dynamics data); `fan` (diagnosis only, never a product recipe: 8
        /// short paths from each start pose, the robot put back after each).
        #[arg(long, default_value = "correlated")]
        policy: Policy,
        /// Replace a dataset already in --out.
        #[arg(long)]
        force: bool,
        /// Steps per Parquet chunk file.
        #[arg(long, default_value_t = 10_000)]
        chunk_rows: u64,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
        /// Diagnosis only, never a product recipe: record the person's true poses instead of
        /// its drifting IMU-like estimate (its noise is still drawn, so actions, images and
        /// collisions are those of the noisy collection). Other robots record the truth anyway.
        #[arg(long)]
        exact_odometry: bool,
    },
    /// Validate a dataset (every chunk is read) and print its summary.
    Inspect {
        /// Dataset directory.
        dir: PathBuf,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Render the camera view and a top-down map: PREFIX-fpv.png and PREFIX-map.png.
    Render {
        /// Robot kind (its camera mount and footprint are used).
        #[arg(long)]
        robot: RobotKind,
        /// Environment family.
        #[arg(long)]
        env: EnvKind,
        /// Seed of the world and of the robot's random free pose.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output prefix, e.g. `out/room`.
        #[arg(long)]
        out: PathBuf,
        /// Upscaling factor of the camera image.
        #[arg(long, default_value_t = 4)]
        scale: usize,
    },
    /// Measure camera frames/s and collection steps/s on one core.
    Bench {
        /// Frames rendered per environment family.
        #[arg(long, default_value_t = 5000)]
        frames: usize,
        /// Steps collected (car in room, Parquet writing included).
        #[arg(long, default_value_t = 5000)]
        steps: u64,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// List robots and environments with their layouts.
    List {
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// The demo: collect a small dataset per source, render every environment, and summarise.
    Demo {
        /// Output directory (replaced on every run).
        #[arg(long, default_value = "hint-demo")]
        out: PathBuf,
        /// Steps per dataset.
        #[arg(long, default_value_t = 2000)]
        steps: u64,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Collect {
            robot,
            env,
            steps,
            seed,
            worlds,
            out,
            policy,
            force,
            chunk_rows,
            json,
            exact_odometry,
        } => {
            WorldSplit::check_training(seed, worlds).map_err(anyhow::Error::msg)?;
            let config = CollectConfig { robot, env, steps, seed, policy, worlds, exact_odometry };
            let options = WriteOptions { force, chunk_rows, ..WriteOptions::default() };
            let summary = collect(config, &out, options, true)?;
            if json {
                println!("{summary}");
            }
        }
        Command::Inspect { dir, json } => {
            let summary = inspect(&dir)?;
            if json {
                println!("{summary}");
            } else {
                for (k, v) in summary.as_object().expect("object") {
                    println!("{k:>16}: {v}");
                }
            }
        }
        Command::Render { robot, env, seed, out, scale } => {
            let (fpv, map) = render(robot, env, seed, &out, scale)?;
            eprintln!("wrote {} and {}", fpv.display(), map.display());
        }
        Command::Bench { frames, steps, json } => {
            if frames == 0 || steps == 0 {
                bail!("--frames and --steps must be at least 1");
            }
            let r = hint_sim::bench::run(frames, steps)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("frames/s (one core): {:.0}", r.frames_per_s);
                for (env, fps) in &r.frames_per_s_by_env {
                    println!("  {env:>10}: {fps:.0}");
                }
                println!(
                    "collect steps/s (one core, Parquet included): {:.0}",
                    r.collect_steps_per_s
                );
                println!("dataset size: {:.1} MB per 10k steps", r.dataset_mb_per_10k_steps);
            }
        }
        Command::List { json } => list(json),
        Command::Demo { out, steps, json } => demo(&out, steps, json)?,
    }
    Ok(())
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn collect(
    config: CollectConfig,
    out: &Path,
    options: WriteOptions,
    progress: bool,
) -> Result<serde_json::Value> {
    if config.steps == 0 {
        bail!("--steps must be at least 1");
    }
    if config.worlds > config.steps {
        bail!(
            "--worlds {} is more than --steps {}: each world needs a step",
            config.worlds,
            config.steps
        );
    }
    let start = Instant::now();
    let mut writer = DatasetWriter::create(out, config.meta(), options)?;
    let pb = if progress {
        bar(config.steps, &format!("collect {} in {}", config.robot, config.env))
    } else {
        ProgressBar::hidden()
    };
    let mut collector = Collector::new(config.clone());
    let mut step = Step { image: Vec::with_capacity(IMAGE_BYTES), ..Step::default() };
    while collector.next_into(&mut step) {
        writer.write(&step)?;
        pb.inc(1);
    }
    let manifest = writer.finish()?;
    pb.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let bytes = dir_bytes(out)?;
    eprintln!(
        "wrote {} steps ({} episodes, {} collisions) of {} in {} to {} in {:.1} s ({:.0} steps/s, {:.1} MB)",
        manifest.steps,
        manifest.episodes,
        manifest.collisions,
        config.robot,
        config.env,
        out.display(),
        secs,
        manifest.steps as f64 / secs,
        bytes as f64 / 1e6
    );
    Ok(json!({
        "out": out,
        "steps": manifest.steps,
        "episodes": manifest.episodes,
        "collisions": manifest.collisions,
        "robot": manifest.meta.robot,
        "env": manifest.meta.env,
        "seconds": secs,
        "bytes": bytes,
    }))
}

fn dir_bytes(dir: &Path) -> Result<u64> {
    let mut total = 0;
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        total += e?.metadata()?.len();
    }
    Ok(total)
}

fn inspect(dir: &Path) -> Result<serde_json::Value> {
    let manifest = read_manifest(dir)?;
    let pb = bar(manifest.steps, "inspect");
    let (mut steps, mut collisions, mut episodes) = (0u64, 0u64, 0u64);
    let mut last_episode = None;
    for s in StepReader::open(dir)? {
        let s = s?;
        steps += 1;
        collisions += u64::from(s.collision);
        if last_episode != Some(s.episode) {
            episodes += 1;
            last_episode = Some(s.episode);
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    if (steps, episodes, collisions) != (manifest.steps, manifest.episodes, manifest.collisions) {
        bail!(
            "{}: the chunks hold {steps} steps, {episodes} episodes and {collisions} collisions, \
             but manifest.json says {}, {} and {}",
            dir.display(),
            manifest.steps,
            manifest.episodes,
            manifest.collisions
        );
    }
    let m = &manifest.meta;
    Ok(json!({
        "steps": steps,
        "episodes": episodes,
        "collisions": collisions,
        "robot": m.robot,
        "env": m.env,
        "image_shape": m.image_shape,
        "schema_version": m.schema_version,
        "dt": m.dt,
        "policy": m.policy,
        "seed": m.seed,
        "action_names": m.action_names,
        "state_names": m.state_names,
        "chunks": manifest.chunks.len(),
        "bytes": dir_bytes(dir)?,
    }))
}

fn render(
    robot: RobotKind,
    env: EnvKind,
    seed: u64,
    out: &Path,
    scale: usize,
) -> Result<(PathBuf, PathBuf)> {
    if scale == 0 || scale > 32 {
        bail!("--scale must be between 1 and 32");
    }
    let world = World::generate(env, seed);
    let spec = robot.spec();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let pose = world.random_free_pose(spec.footprint_radius, spec.collides_above, &mut rng);
    let mut image = vec![0u8; IMAGE_BYTES];
    Camera::new(spec.camera).render(&world, pose, spec.camera.height, &mut image);
    let with_suffix = |suffix: &str| {
        let mut name = out.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        name.push(suffix);
        out.with_file_name(name)
    };
    let (fpv, map) = (with_suffix("-fpv.png"), with_suffix("-map.png"));
    if let Some(parent) = fpv.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    viz::upscale(&image, scale).save_png(&fpv)?;
    let (mut canvas, proj) = viz::draw_world(&world, 800);
    viz::draw_robot(&mut canvas, &proj, &spec, pose, [255, 60, 60]);
    canvas.save_png(&map)?;
    Ok((fpv, map))
}

fn list(json: bool) {
    let robots: Vec<_> = RobotKind::ALL
        .iter()
        .map(|k| {
            let s = k.spec();
            json!({
                "robot": k.name(), "dt": s.dt, "actions": s.action_names,
                "action_low": s.action_low, "action_high": s.action_high, "state": s.state_names,
                "footprint_radius": s.footprint_radius, "camera": s.camera, "deployable": s.deployable,
            })
        })
        .collect();
    let envs: Vec<_> = EnvKind::ALL.iter().map(|e| e.name()).collect();
    if json {
        println!("{}", json!({ "robots": robots, "envs": envs }));
        return;
    }
    println!("robots:");
    for k in RobotKind::ALL {
        let s = k.spec();
        let bounds: Vec<String> = (0..s.action_dim())
            .map(|i| {
                format!(
                    "{} in [{:.2}, {:.2}]",
                    s.action_names[i], s.action_low[i], s.action_high[i]
                )
            })
            .collect();
        println!(
            "  {:<15} dt {:.2} s  {}  state [{}]",
            k.name(),
            s.dt,
            bounds.join(", "),
            s.state_names.join(", ")
        );
    }
    println!("environments: {}", envs.join(", "));
}

fn demo(out: &Path, steps: u64, json: bool) -> Result<()> {
    let sources = [
        (RobotKind::Car, EnvKind::Room),
        (RobotKind::Kobuki, EnvKind::Office),
        (RobotKind::Jackal, EnvKind::Urban),
        (RobotKind::Person, EnvKind::Industrial),
        (RobotKind::DroneFast, EnvKind::Urban),
    ];
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut rows = Vec::new();
    for (i, (robot, env)) in sources.into_iter().enumerate() {
        let name = format!("{robot}-{env}");
        let data = out.join("data").join(&name);
        let config = CollectConfig {
            robot,
            env,
            steps,
            seed: i as u64,
            policy: Policy::Correlated,
            worlds: 1,
            exact_odometry: false,
        };
        let options = WriteOptions { force: true, ..WriteOptions::default() };
        collect(config, &data, options, true)?;
        let summary = inspect(&data)?;
        let (fpv, map) = render(robot, env, i as u64, &out.join(&name), 4)?;
        rows.push(json!({
            "robot": robot.name(), "env": env.name(), "dataset": data,
            "steps": summary["steps"], "episodes": summary["episodes"],
            "collisions": summary["collisions"], "bytes": summary["bytes"],
            "fpv_png": fpv, "map_png": map,
        }));
    }
    if json {
        println!("{}", json!({ "datasets": rows }));
        return Ok(());
    }
    println!("{:<26} {:>7} {:>9} {:>11} {:>9}", "source", "steps", "episodes", "collisions", "MB");
    for r in &rows {
        println!(
            "{:<26} {:>7} {:>9} {:>11} {:>9.1}",
            format!("{} in {}", r["robot"].as_str().unwrap_or(""), r["env"].as_str().unwrap_or("")),
            r["steps"].as_u64().unwrap_or(0),
            r["episodes"].as_u64().unwrap_or(0),
            r["collisions"].as_u64().unwrap_or(0),
            r["bytes"].as_f64().unwrap_or(0.0) / 1e6
        );
    }
    println!(
        "datasets under {}/data, pictures (*-fpv.png, *-map.png) in {}",
        out.display(),
        out.display()
    );
    Ok(())
}
