//! `hint-train`: train and evaluate HInt's perception and dynamics models on hint datasets.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use burn::prelude::Device;
use hint_models::data::{Source, expand_captures, pose_change_std};
use hint_models::device::TrainDevice;
use hint_models::dynamics::{DynamicsArch, DynamicsConfig};
use hint_models::perception::{PerceptionConfig, PerceptionModel};
use hint_models::repo::{self, DatasetRef, LoadedModel, ModelKind, ModelManifest, TrainingSummary};
use hint_models::train::{self, TrainOptions};
use hint_models::{plot, weights};

#[derive(Parser)]
#[command(
    name = "hint-train",
    version,
    about = "Train and evaluate HInt's perception and dynamics models",
    long_about = "Train and evaluate HInt's perception and dynamics models.\n\n\
        `perception` trains the shared collision model on any mix of datasets from any robots \
        (collision windows rebalanced 50:50, sources rebalanced by --env-ratio); `dynamics` trains \
        one robot's dynamics model on its own data; `eval` reports held-out-style metrics of a \
        saved model on any datasets. Models are written as model directories (manifest.json, \
        config.json, weights.safetensors) that the model repository and the planners load."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct Common {
    /// Output model directory; must be empty or absent unless --force.
    #[arg(long)]
    out: PathBuf,
    /// Where to train: cpu (burn flex) or gpu (burn wgpu).
    #[arg(long, value_enum, default_value = "cpu")]
    device: TrainDevice,
    /// Optimiser steps [default: perception 20000, dynamics 4000].
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of initialisation and batch sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Windows per batch [default: perception 32, dynamics 256].
    #[arg(long)]
    batch_size: Option<usize>,
    /// Horizon H (steps).
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// Adam learning rate [default: perception 1e-4 (the paper's), dynamics 1e-3].
    #[arg(long)]
    lr: Option<f64>,
    /// L2 weight decay, added to the gradient as PyTorch Adam's weight_decay [default:
    /// perception 1e-4, dynamics 0].
    #[arg(long)]
    weight_decay: Option<f64>,
    /// Gradient-norm clip (0 disables).
    #[arg(long, default_value_t = 10.0)]
    grad_clip: f64,
    /// Validate every N steps (0: only at the end).
    #[arg(long, default_value_t = 500)]
    val_every: usize,
    /// Model name in the manifest (default: from the data).
    #[arg(long)]
    name: Option<String>,
    /// Model version in the manifest.
    #[arg(long, default_value = "1")]
    model_version: String,
    /// Replace a model already in --out.
    #[arg(long)]
    force: bool,
    /// Continue training from this saved model (its config, normalisation included, is kept;
    /// the optimiser state starts afresh). --out may be a new directory.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Print the final metrics as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum Command {
    /// Train the shared perception model on datasets from any robots and environments.
    Perception {
        /// Dataset directories (hint-sim collect or converted logs). A capture directory
        /// (`hint-server --capture`) counts as one dataset per robot in it.
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        /// Sampling ratio per dataset, in --data order (default: equal).
        #[arg(long, num_args = 1..)]
        env_ratio: Option<Vec<f32>>,
        /// Fraction of each batch drawn from windows that hold a collision.
        #[arg(long, default_value_t = 0.5)]
        collision_fraction: f32,
        /// Stack the previous frame with the current one (6 channels). With --init of a
        /// single-frame model, that model is widened: the previous frame's first-layer weights
        /// start at zero, so training starts from what it computed.
        #[arg(long)]
        stack_previous: bool,
        /// Spatial attention in the head: at every step the head reads the features of the
        /// image cells that step's pose is in (see hint_models::perception). With --init of a
        /// model without it, that model is widened: the attended features' weights start at
        /// zero, so training starts from what it computed.
        #[arg(long)]
        attention: bool,
        /// Measure the pose-change units (`pose_scale`, the spread each input is divided by)
        /// on this dataset alone instead of on all of --data: a mix then sees the deployed
        /// platform's paths in the units a model of that platform alone would. For fresh
        /// models only (--init and --teacher keep theirs).
        #[arg(long, value_name = "DATASET")]
        pose_scale_from: Option<PathBuf>,
        /// An input that says which platform: each window's dataset, one-hot, beside its pose
        /// changes at the pose branch's first layer (learned as one offset of that layer per
        /// dataset). The model is saved for the platform of dataset N of --data (counted from
        /// 0): its offset folded into the layer's bias, so the saved model is served as any
        /// other, and its held-out figures judge every dataset's windows as that platform's.
        /// Needs two datasets or more; not with --teacher.
        #[arg(long, value_name = "N")]
        platform_input: Option<usize>,
        #[command(flatten)]
        augment: Augment,
        #[command(flatten)]
        distill: Distill,
        #[command(flatten)]
        common: Common,
    },
    /// Train one robot's dynamics model on its own data.
    Dynamics {
        /// Dataset directories, all of that one robot (e.g. a uniform and a correlated walk, or
        /// its folder of a capture directory, `CAPTURE/<robot>`).
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        /// Network: mlp (what the planners run) or lstm.
        #[arg(long, default_value = "mlp")]
        arch: DynamicsArch,
        #[command(flatten)]
        common: Common,
    },
    /// Load a whole model repository (checking every model) and measure it on fresh data from
    /// worlds it never saw: perception AUC per training source, dynamics RMSE per robot.
    Check {
        /// Repository directory (perception/, dynamics/ROBOT/).
        #[arg(long, default_value = "assets/models/default")]
        repo: PathBuf,
        /// Steps collected per source and per robot.
        #[arg(long, default_value_t = 3000)]
        steps: u64,
        /// Seed of the fresh worlds (the shipped models were trained on seeds below 200).
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Record the sha256 of model directories' files (config.json, weights.safetensors) in
    /// their manifests, so that loading refuses a file changed without a new manifest (hint-train
    /// writes them for every model it trains; this is for models made before, or a change made
    /// on purpose). Each model is loaded again after sealing, to check it.
    Seal {
        /// Model directories (or repositories: every model under perception/,
        /// perception-long/ and dynamics/*/).
        #[arg(long, num_args = 1.., required = true)]
        model: Vec<PathBuf>,
    },
    /// Evaluate a saved model on datasets (all their windows).
    Eval {
        /// Model directory.
        #[arg(long)]
        model: PathBuf,
        /// Dataset directories.
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        /// Only the held-out split (every 10th episode) instead of all windows.
        #[arg(long)]
        holdout: bool,
        /// Cap on windows per dataset.
        #[arg(long, default_value_t = 20_000)]
        max_windows: usize,
        /// Perception: judge each window's path from the image taken K steps before the path
        /// starts (offset windows, what perception memory asks of an older image; only the
        /// windows whose episode goes on K steps). 0: the windows as driven.
        #[arg(long, default_value_t = 0, value_name = "K")]
        offset: usize,
        /// Perception: unroll the recurrent head over this many steps instead of the horizon
        /// the model was trained for (windows of that length; how far it extrapolates).
        #[arg(long, value_name = "STEPS")]
        horizon: Option<usize>,
        /// cpu or gpu.
        #[arg(long, value_enum, default_value = "cpu")]
        device: TrainDevice,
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
        Command::Perception {
            data,
            env_ratio,
            collision_fraction,
            stack_previous,
            attention,
            pose_scale_from,
            platform_input,
            augment,
            distill,
            common,
        } => perception(
            (&data, pose_scale_from.as_deref(), platform_input),
            env_ratio,
            collision_fraction,
            augment,
            distill,
            (stack_previous, attention),
            &common,
        ),
        Command::Dynamics { data, arch, common } => dynamics(&data, arch, &common),
        Command::Check { repo, steps, seed, json } => check(&repo, steps, seed, json),
        Command::Seal { model } => seal(&model),
        Command::Eval { model, data, holdout, max_windows, offset, horizon, device, json } => {
            eval(&model, &data, (holdout, max_windows, offset, horizon), device, json)
        }
    }
}

fn seal(dirs: &[PathBuf]) -> Result<()> {
    let mut models = Vec::new();
    for d in dirs {
        if d.join("manifest.json").exists() {
            models.push(d.clone());
            continue;
        }
        // A repository: its models.
        for sub in ["perception", "perception-long"] {
            if d.join(sub).join("manifest.json").exists() {
                models.push(d.join(sub));
            }
        }
        if let Ok(entries) = std::fs::read_dir(d.join("dynamics")) {
            let mut robots: Vec<PathBuf> =
                entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
            robots.sort();
            models.extend(robots);
        }
        if models.is_empty() {
            bail!("{}: neither a model directory (manifest.json) nor a repository", d.display());
        }
    }
    for m in models {
        let manifest = hint_format::repo::seal(&m)?;
        // What was sealed must load.
        hint_format::repo::read_model(&m)
            .with_context(|| format!("{} after sealing", m.display()))?;
        eprintln!("sealed {} ({} {})", m.display(), manifest.name, manifest.version);
    }
    Ok(())
}

fn prepare_out(out: &Path, force: bool) -> Result<()> {
    if out.exists() {
        let mut entries =
            std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))?;
        if entries.next().is_some() && !force {
            bail!(
                "{}: directory is not empty (pass --force to replace the model in it)",
                out.display()
            );
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

fn bar(what: &str) -> ProgressBar {
    let pb = ProgressBar::new(0);
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

fn git_commit() -> Option<String> {
    let out = std::process::Command::new("git").args(["rev-parse", "HEAD"]).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn now_unix() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

fn dataset_ref(dir: &Path, s: &Source) -> DatasetRef {
    let m = &s.data.manifest;
    DatasetRef {
        dir: dir.display().to_string(),
        robot: m.meta.robot.clone(),
        env: m.meta.env.clone(),
        steps: m.steps,
        seed: m.meta.seed,
    }
}

fn options(c: &Common, steps: usize, batch: usize, lr: f64, wd: f64) -> TrainOptions {
    TrainOptions {
        steps: c.steps.unwrap_or(steps),
        batch_size: c.batch_size.unwrap_or(batch),
        learning_rate: c.lr.unwrap_or(lr),
        weight_decay: c.weight_decay.unwrap_or(wd),
        grad_clip: c.grad_clip,
        seed: c.seed,
        val_every: c.val_every,
        val_windows: 1500,
        final_val_windows: 20_000,
        env_ratios: None,
        collision_fraction: 0.5,
        time_stretch: 1,
        stretch_fraction: 0.0,
        far_weight: 0.0,
        max_offset: 0,
        offset_fraction: 0.0,
        mirror_fraction: 0.0,
        max_shift: 0,
        shift_fraction: 0.0,
        init: None,
        teacher: None,
        distill_paths: 0,
        distill_weight: 0.0,
        platform_input: None,
    }
}

fn summary(o: &TrainOptions, c: &Common, seconds: f64, samples_per_s: f64) -> TrainingSummary {
    TrainingSummary {
        steps: o.steps,
        batch_size: o.batch_size,
        learning_rate: o.learning_rate,
        weight_decay: o.weight_decay,
        grad_clip: o.grad_clip,
        seed: o.seed,
        seconds,
        samples_per_s,
        device: c.device.describe(),
        env_ratios: o.env_ratios.clone().unwrap_or_default(),
        collision_fraction: o.collision_fraction,
        time_stretch: o.time_stretch,
        stretch_fraction: o.stretch_fraction,
        far_weight: o.far_weight,
        max_offset: o.max_offset,
        offset_fraction: o.offset_fraction,
        mirror_fraction: o.mirror_fraction,
        max_shift: o.max_shift,
        shift_fraction: o.shift_fraction,
        teacher: None,
        distill_paths: o.distill_paths,
        distill_weight: o.distill_weight,
        platform_input: o.platform_input,
    }
}

/// Distillation of `hint-train perception`: a student learns a teacher's judgement.
#[derive(Args, Debug)]
struct Distill {
    /// Teacher perception model (a model directory): the model learns its per-step collision
    /// probabilities, judged as --teacher-views says, on each window's own path and on
    /// --distill-paths paths borrowed from the batch's other windows. Without --init the
    /// student starts fresh with the teacher's sizes (or --lstm-hidden), camera and pose
    /// scale.
    #[arg(long, value_name = "DIR")]
    teacher: Option<PathBuf>,
    /// How the teacher judges: mirror (the larger of its probabilities on the image and on
    /// the image and path mirrored, as the served mirror ensemble does with two heads) or
    /// none (the image as taken).
    #[arg(long, default_value = "mirror", value_parser = ["mirror", "none"])]
    teacher_views: String,
    /// Paths borrowed per window (half of them mirrored), labelled by the teacher alone.
    #[arg(long, default_value_t = 3, value_name = "P")]
    distill_paths: usize,
    /// Weight of the teacher's probabilities against the robot's own labels on each window's
    /// own path: 1 learns the teacher alone.
    #[arg(long, default_value_t = 0.8, value_name = "W")]
    distill_weight: f32,
    /// LSTM units of a fresh student (default: the teacher's, or BADGR's 64 without one): a
    /// smaller head costs less per sampled path at plan time.
    #[arg(long, value_name = "N")]
    lstm_hidden: Option<usize>,
    /// With --lstm-hidden below the teacher's: the student's LSTM starts as the teacher's,
    /// narrowed to its N units with the largest outgoing weights (their gates, recurrent and
    /// output weights and initial state), instead of fresh.
    #[arg(long)]
    narrow: bool,
}

/// `--max-shift` stays below half the image's width.
const IMAGE_COLUMNS_LIMIT: usize = hint_sim::IMAGE_WIDTH / 2;

/// Training-window augmentations of `hint-train perception`.
#[derive(Args, Debug)]
struct Augment {
    /// Time-stretch augmentation: resample a fraction of the windows' paths at a stride of
    /// up to S steps (the same path driven up to S times as fast, with the collisions the
    /// robot had on it), so the model learns collisions farther along the horizon than
    /// the data's robots drive in H steps. 1: off.
    #[arg(long, default_value_t = 1, value_name = "S")]
    time_stretch: usize,
    /// Fraction of the windows resampled when --time-stretch is above 1.
    #[arg(long, default_value_t = 0.5)]
    stretch_fraction: f32,
    /// Extra loss weight of far horizon steps: step h of H weighs 1 + W h / (H - 1), so
    /// the last step counts 1 + W times the first (far collisions are what the model
    /// predicts worst; `hint-train eval` prints the AUC per step). 0: every step alike.
    #[arg(long, default_value_t = 0.0, value_name = "W")]
    far_weight: f32,
    /// Offset windows, for perception memory: a fraction of the windows' paths start up to
    /// K steps after their image was taken (the path the robot drove from t + k, in the
    /// frame at t, with that path's collisions), so the model learns to judge, on an older
    /// image, the paths planned now (`hint-bench navigate --memory`). 0: off.
    #[arg(long, default_value_t = 0, value_name = "K")]
    max_offset: usize,
    /// Fraction of the windows offset when --max-offset is above 0.
    #[arg(long, default_value_t = 0.5)]
    offset_fraction: f32,
    /// Mirror augmentation: a fraction of the windows mirrored left-right, image flipped
    /// and the path's lateral offsets and headings negated, labels kept (a mirrored static
    /// world is as plausible a world; the served mirror view asks the model the same
    /// question). 0: off.
    #[arg(long, default_value_t = 0.0, value_name = "F")]
    mirror_fraction: f32,
    /// Yaw augmentation: a fraction of the windows with the image shifted sideways by up to
    /// PX columns and the path turned to match (the camera turned by that angle, the robot
    /// setting off beside the optical axis): the data's one path per image always runs
    /// along the axis, and these bind what a column shows to paths in its direction
    /// (`hint-bench rank` measures that ranking). 0: off.
    #[arg(long, default_value_t = 0, value_name = "PX")]
    max_shift: usize,
    /// Fraction of the windows shifted when --max-shift is above 0.
    #[arg(long, default_value_t = 0.5)]
    shift_fraction: f32,
}

/// Whether two paths name the same directory (compared resolved, so `./d` and `d` agree).
fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

fn perception(
    (data, pose_scale_from, platform_input): (&[PathBuf], Option<&Path>, Option<usize>),
    env_ratio: Option<Vec<f32>>,
    collision_fraction: f32,
    a: Augment,
    distill: Distill,
    (stack, attention): (bool, bool),
    c: &Common,
) -> Result<()> {
    if c.steps == Some(0) || c.batch_size == Some(0) {
        bail!("--steps and --batch-size must be at least 1");
    }
    if !(0.0..=1.0).contains(&collision_fraction) {
        bail!("--collision-fraction must be in [0, 1], got {collision_fraction}");
    }
    let Augment {
        time_stretch,
        stretch_fraction,
        far_weight,
        max_offset,
        offset_fraction,
        mirror_fraction,
        max_shift,
        shift_fraction,
    } = a;
    if time_stretch == 0 {
        bail!("--time-stretch must be at least 1 (1: off)");
    }
    if !(0.0..=1.0).contains(&stretch_fraction) {
        bail!("--stretch-fraction must be in [0, 1], got {stretch_fraction}");
    }
    if !(far_weight.is_finite() && far_weight >= 0.0) {
        bail!("--far-weight must be a finite number >= 0, got {far_weight}");
    }
    if !(0.0..=1.0).contains(&offset_fraction) {
        bail!("--offset-fraction must be in [0, 1], got {offset_fraction}");
    }
    if !(0.0..=1.0).contains(&mirror_fraction) {
        bail!("--mirror-fraction must be in [0, 1], got {mirror_fraction}");
    }
    if !(0.0..=1.0).contains(&shift_fraction) {
        bail!("--shift-fraction must be in [0, 1], got {shift_fraction}");
    }
    if max_shift >= IMAGE_COLUMNS_LIMIT {
        bail!("--max-shift must be below {IMAGE_COLUMNS_LIMIT} columns, got {max_shift}");
    }
    if !(0.0..=1.0).contains(&distill.distill_weight) {
        bail!("--distill-weight must be in [0, 1], got {}", distill.distill_weight);
    }
    if distill.lstm_hidden == Some(0) {
        bail!("--lstm-hidden must be at least 1");
    }
    if pose_scale_from.is_some() && (c.init.is_some() || distill.teacher.is_some()) {
        bail!(
            "--pose-scale-from sets a fresh model's units; --init and --teacher keep the units \
             of the model they start from"
        );
    }
    if distill.narrow && (distill.teacher.is_none() || distill.lstm_hidden.is_none()) {
        bail!("--narrow cuts a student from its --teacher to --lstm-hidden units; give both");
    }
    if distill.lstm_hidden.is_some() && c.init.is_some() {
        bail!(
            "--lstm-hidden sizes a fresh model; --init keeps the sizes of the model it continues"
        );
    }
    let mut teacher_ref = distill.teacher.as_ref().map(|d| d.display().to_string());
    // The teacher's raw tensors, where a fresh student starts from them.
    let mut teacher_tensors = None;
    let teacher = match &distill.teacher {
        Some(dir) => {
            let t = repo::load_perception(dir, &c.device.device())
                .with_context(|| format!("--teacher {}", dir.display()))?;
            if t.config.horizon != c.horizon {
                bail!(
                    "--teacher {}: trained for {} steps, --horizon is {}",
                    dir.display(),
                    t.config.horizon,
                    c.horizon
                );
            }
            if t.config.stack_previous != stack {
                bail!(
                    "--teacher {}: its stack_previous differs from --stack-previous",
                    dir.display()
                );
            }
            let teacher_ref = teacher_ref.as_mut().expect("set with the teacher");
            *teacher_ref = format!(
                "{teacher_ref} ({} {}, {})",
                t.manifest.name, t.manifest.version, distill.teacher_views
            );
            if let (true, Some(n)) = (distill.narrow, distill.lstm_hidden) {
                teacher_ref
                    .push_str(&format!("; the student's LSTM narrowed from it to {n} units"));
            }
            teacher_tensors = Some(t.tensors);
            Some(train::Teacher {
                model: t.model,
                config: t.config,
                mirror: distill.teacher_views == "mirror",
            })
        }
        None => None,
    };
    prepare_out(&c.out, c.force)?;
    let data = &expand_captures(data)?;
    let sources: Vec<Source> =
        data.iter().map(|d| Source::load(d, c.horizon)).collect::<Result<_>>()?;
    for s in &sources {
        eprintln!(
            "{}: {} training windows ({} with a collision), {} held out",
            s.name,
            s.train_len(),
            s.train_collision.len(),
            s.val.len()
        );
    }
    let mut o = options(c, 20_000, 32, 1e-4, 1e-4);
    // Every dataset's camera must be the same: the model's input size comes from them.
    let shape = sources[0].data.meta().image_shape;
    if let Some(s) = sources.iter().find(|s| s.data.meta().image_shape != shape) {
        bail!(
            "dataset {} has images of {:?} but {} has {shape:?}; a perception model takes one \
             image size",
            s.name,
            s.data.meta().image_shape,
            sources[0].name
        );
    }
    if shape[2] != 3 {
        bail!("dataset {} has {} channels per image, expected RGB (3)", sources[0].name, shape[2]);
    }
    let image_hw = [shape[0], shape[1]];
    let config = match &c.init {
        Some(dir) => {
            let mut init = repo::load_perception(dir, &Device::flex())?;
            if stack && !init.config.stack_previous {
                // Widening a single-frame model to two frames: the previous frame's input
                // weights start at zero, so training starts from the same function.
                weights::widen_to_stacked(&mut init.tensors)
                    .with_context(|| format!("--init {}: widening to two frames", dir.display()))?;
                init.config.stack_previous = true;
                eprintln!(
                    "--init {}: a single-frame model, widened to two frames (the previous frame's weights start at zero)",
                    dir.display()
                );
            }
            if init.config.stack_previous != stack {
                bail!(
                    "--init {}: its stack_previous {} differs from --stack-previous {stack}",
                    dir.display(),
                    init.config.stack_previous,
                );
            }
            if attention && !init.config.attention {
                let wide = init.config.clone().with_attention(true);
                let device = Device::flex();
                Device::seed(&device, c.seed);
                let fresh: weights::TensorMap =
                    weights::perception_tensors(&PerceptionModel::init(&wide, &device))
                        .into_iter()
                        .map(|t| (t.name.clone(), t))
                        .collect();
                weights::widen_to_attention(&mut init.tensors, &wide, &fresh)
                    .with_context(|| format!("--init {}: adding attention", dir.display()))?;
                init.config = wide;
                eprintln!(
                    "--init {}: a model without attention, widened (the attended features' LSTM weights start at zero)",
                    dir.display()
                );
            }
            if init.config.attention != attention {
                bail!(
                    "--init {}: its attention {} differs from --attention {attention}",
                    dir.display(),
                    init.config.attention,
                );
            }
            if init.config.horizon != c.horizon {
                // The head is recurrent over the steps: no weight depends on the horizon, so
                // the model trains on longer (or shorter) windows from the same function.
                eprintln!(
                    "--init {}: trained for {} steps, now unrolled over --horizon {}",
                    dir.display(),
                    init.config.horizon,
                    c.horizon
                );
                init.config.horizon = c.horizon;
            }
            if init.config.image_hw != image_hw {
                bail!(
                    "--init {}: it takes images of {:?}, the datasets have {image_hw:?}",
                    dir.display(),
                    init.config.image_hw
                );
            }
            o.init = Some(init.tensors);
            init.config
        }
        None => {
            let mut config = match &teacher {
                // A fresh student of the teacher: its camera, sizes and pose units.
                Some(t) => t.config.clone().with_attention(attention),
                None => PerceptionConfig::new()
                    .with_horizon(c.horizon)
                    .with_stack_previous(stack)
                    .with_attention(attention)
                    .with_image_hw(image_hw),
            };
            if let Some(hidden) = distill.lstm_hidden {
                // The encoder's last layer gives the LSTM's (h0, c0).
                config.lstm_hidden = hidden;
                if let Some(last) = config.dense.last_mut() {
                    *last = 2 * hidden;
                }
            }
            config.check().map_err(anyhow::Error::msg)?;
            if let (Some(dir), Some(teacher), Some(mut from)) =
                (&distill.teacher, &teacher, teacher_tensors.take())
            {
                // A fresh student starts from its teacher wherever the two agree in name and
                // shape (the convolutions, the first dense layers, the pose branch, the
                // attention logits, and with --narrow the teacher's narrowed LSTM, output layer
                // and encoder's last layer); the rest (without it the LSTM, the output layers, the
                // encoder's last layer when the LSTM is smaller) starts fresh.
                let device = Device::flex();
                Device::seed(&device, c.seed);
                let mut tensors: weights::TensorMap =
                    weights::perception_tensors(&PerceptionModel::init(&config, &device))
                        .into_iter()
                        .map(|t| (t.name.clone(), t))
                        .collect();
                if distill.narrow {
                    let units =
                        weights::narrow_lstm(&mut from, &teacher.config, config.lstm_hidden)
                            .with_context(|| format!("--narrow: --teacher {}", dir.display()))?;
                    eprintln!(
                        "--narrow: the student's LSTM is the teacher's units {units:?} of {}",
                        teacher.config.lstm_hidden
                    );
                }
                let mut kept = Vec::new();
                for (name, t) in tensors.iter_mut() {
                    if let Some(src) = from.remove(name).filter(|s| s.shape == t.shape) {
                        *t = src;
                        kept.push(name.as_str());
                    }
                }
                eprintln!(
                    "--teacher {}: the student starts from its {}",
                    dir.display(),
                    kept.join(", ")
                );
                o.init = Some(tensors);
            } else {
                config.pose_scale = match pose_scale_from {
                    // Usually one of --data, already loaded: measured on that source alone.
                    Some(dir) => match data.iter().position(|d| same_dir(d, dir)) {
                        Some(i) => pose_change_std(&sources[i..=i], c.horizon, 2000),
                        None => {
                            let one = Source::load(dir, c.horizon)
                                .with_context(|| format!("--pose-scale-from {}", dir.display()))?;
                            pose_change_std(std::slice::from_ref(&one), c.horizon, 2000)
                        }
                    },
                    None => pose_change_std(&sources, c.horizon, 2000),
                };
            }
            config
        }
    };
    if let Some(t) = &teacher
        && t.config.image_hw != config.image_hw
    {
        bail!("--teacher takes images of {:?}, the model {:?}", t.config.image_hw, config.image_hw);
    }
    o.env_ratios = env_ratio;
    o.platform_input = platform_input;
    o.collision_fraction = collision_fraction;
    o.time_stretch = time_stretch;
    o.stretch_fraction = if time_stretch > 1 { stretch_fraction } else { 0.0 };
    o.far_weight = far_weight;
    o.max_offset = max_offset;
    o.offset_fraction = if max_offset > 0 { offset_fraction } else { 0.0 };
    o.mirror_fraction = mirror_fraction;
    o.max_shift = max_shift;
    o.shift_fraction = if max_shift > 0 { shift_fraction } else { 0.0 };
    o.distill_paths = if teacher.is_some() { distill.distill_paths } else { 0 };
    o.distill_weight = if teacher.is_some() { distill.distill_weight } else { 0.0 };
    o.teacher = teacher;
    let device = c.device.device();
    let pb = bar("perception");
    let (model, report) = train::train_perception(&config, &sources, &o, &device, &pb)?;
    pb.finish_and_clear();
    let metrics = json!({
        "overall": report.overall,
        "per_dataset": report.per_source,
    });
    let name = c.name.clone().unwrap_or_else(|| {
        format!(
            "perception-{}",
            sources.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join("+")
        )
    });
    let manifest = ModelManifest {
        image_shape: Some([image_hw[0], image_hw[1], 3]),
        stack_previous: Some(stack),
        ..new_manifest(
            c,
            ModelKind::Perception,
            name,
            data,
            &sources,
            TrainingSummary {
                teacher: teacher_ref.clone(),
                ..summary(&o, c, report.seconds, report.samples_per_s)
            },
            metrics.clone(),
        )
    };
    repo::save_model(&c.out, manifest, &config, &weights::perception_tensors(&model))?;
    finish(c, "perception", &metrics, report.seconds, report.samples_per_s, &report.curve)?;
    eprintln!(
        "held-out collision AUC {:.3}, accuracy {:.3}; {:.0} s at {:.0} windows/s; saved to {}",
        report.overall.collision_auc.unwrap_or(f64::NAN),
        report.overall.collision_accuracy,
        report.seconds,
        report.samples_per_s,
        c.out.display()
    );
    for (name, m) in &report.per_source {
        eprintln!(
            "  {name:<24} auc {:.3} accuracy {:.3} ({} steps)",
            m.collision_auc.unwrap_or(f64::NAN),
            m.collision_accuracy,
            m.steps
        );
    }
    Ok(())
}

/// A manifest with the fields every model has; callers fill in the kind-specific ones.
fn new_manifest(
    c: &Common,
    kind: ModelKind,
    name: String,
    data: &[PathBuf],
    sources: &[Source],
    training: TrainingSummary,
    metrics: serde_json::Value,
) -> ModelManifest {
    ModelManifest {
        datasets: data.iter().zip(sources).map(|(d, s)| dataset_ref(d, s)).collect(),
        commit: git_commit(),
        created_unix: now_unix(),
        training,
        metrics,
        ..ModelManifest::new(name, c.model_version.clone(), kind, c.horizon)
    }
}

/// Writes `training.json` and `training-curve.png` beside the model and prints the metrics
/// with `--json`.
fn finish(
    c: &Common,
    what: &str,
    metrics: &serde_json::Value,
    seconds: f64,
    samples_per_s: f64,
    curve: &[train::CurvePoint],
) -> Result<()> {
    let report = json!({
        "metrics": metrics,
        "training": { "seconds": seconds, "samples_per_s": samples_per_s },
        "curve": curve,
    });
    std::fs::write(c.out.join("training.json"), serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("writing {}", c.out.join("training.json").display()))?;
    plot::training_curve(
        &c.out.join("training-curve.png"),
        &format!("{what}: {}", c.out.display()),
        curve,
    )?;
    if c.json {
        println!("{}", report["metrics"]);
    }
    Ok(())
}

fn dynamics(data: &[PathBuf], arch: DynamicsArch, c: &Common) -> Result<()> {
    if c.steps == Some(0) || c.batch_size == Some(0) {
        bail!("--steps and --batch-size must be at least 1");
    }
    prepare_out(&c.out, c.force)?;
    let data = &expand_captures(data)?;
    let sources: Vec<Source> =
        data.iter().map(|d| Source::load(d, c.horizon)).collect::<Result<_>>()?;
    let meta = sources[0].data.meta().clone();
    for (d, s) in data.iter().zip(&sources) {
        let m = s.data.meta();
        if m.robot != meta.robot
            || m.action_names != meta.action_names
            || m.state_names != meta.state_names
        {
            bail!(
                "{} holds {} data; a dynamics model trains on one robot's data only ({})",
                d.display(),
                m.robot,
                meta.robot
            );
        }
    }
    let state_scale = state_std(&sources[0]);
    let fresh = DynamicsConfig::new(
        c.horizon,
        meta.state_names.len(),
        meta.action_names.len(),
        meta.action_low.clone(),
        meta.action_high.clone(),
    )
    .with_arch(arch)
    .with_hidden(if arch == DynamicsArch::Mlp { vec![128, 128] } else { vec![64] })
    .with_state_scale(state_scale)
    .with_output_scale(pose_change_std(&sources, c.horizon, 4000));
    let mut o = options(c, 4000, 256, 1e-3, 0.0);
    let config = match &c.init {
        Some(dir) => {
            let init = repo::load_dynamics(dir, &Device::flex())?;
            if init.config.horizon != fresh.horizon
                || init.config.action_dim != fresh.action_dim
                || init.config.state_dim != fresh.state_dim
                || init.config.arch != arch
            {
                bail!(
                    "--init {}: its horizon, layout or architecture differ from this run's",
                    dir.display()
                );
            }
            o.init = Some(init.tensors);
            init.config
        }
        None => fresh,
    };
    let device = c.device.device();
    let pb = bar(&format!("dynamics {}", meta.robot));
    let (model, report) = train::train_dynamics(&config, &sources, &o, &device, &pb)?;
    pb.finish_and_clear();
    let metrics = json!({ "validation": report.validation });
    let name = c.name.clone().unwrap_or_else(|| format!("dynamics-{}", meta.robot));
    let manifest = ModelManifest {
        robot: Some(meta.robot.clone()),
        dt: Some(meta.dt),
        action_names: meta.action_names.clone(),
        action_low: meta.action_low.clone(),
        action_high: meta.action_high.clone(),
        state_names: meta.state_names.clone(),
        ..new_manifest(
            c,
            ModelKind::Dynamics,
            name,
            data,
            &sources,
            summary(&o, c, report.seconds, report.samples_per_s),
            metrics.clone(),
        )
    };
    repo::save_model(&c.out, manifest, &config, &weights::dynamics_tensors(&model))?;
    finish(c, "dynamics", &metrics, report.seconds, report.samples_per_s, &report.curve)?;
    let v = &report.validation;
    eprintln!(
        "held-out pose RMSE at step 1 {:.3} m, at step {} {:.3} m (yaw {:.3} rad); {:.0} s; saved to {}",
        v.pose_rmse.first().copied().unwrap_or(0.0),
        c.horizon,
        v.pose_rmse.last().copied().unwrap_or(0.0),
        v.yaw_rmse.last().copied().unwrap_or(0.0),
        report.seconds,
        c.out.display()
    );
    Ok(())
}

fn state_std(src: &Source) -> Vec<f32> {
    let d = src.data.meta().state_names.len();
    let n = src.data.len().max(1);
    (0..d)
        .map(|k| {
            let vals: Vec<f32> = (0..src.data.len()).map(|t| src.data.state(t)[k]).collect();
            let mean = vals.iter().sum::<f32>() / n as f32;
            let var = vals.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n as f32;
            var.sqrt().max(0.05)
        })
        .collect()
}

fn eval(
    model: &Path,
    data: &[PathBuf],
    (holdout, max_windows, offset, unroll): (bool, usize, usize, Option<usize>),
    device: TrainDevice,
    json_out: bool,
) -> Result<()> {
    let device = device.device();
    let mut loaded = repo::load_model(model, &device)?;
    match (&mut loaded, unroll) {
        (_, Some(0)) => bail!("--horizon: at least 1 step"),
        (LoadedModel::Perception(p), Some(n)) => p.config.horizon = n,
        (LoadedModel::Dynamics(_), Some(_)) => bail!(
            "--horizon is for perception models (a dynamics model's horizon is its output \
             width); {} is a dynamics model",
            model.display()
        ),
        (_, None) => {}
    }
    let horizon = match &loaded {
        LoadedModel::Perception(p) => p.config.horizon,
        LoadedModel::Dynamics(d) => d.config.horizon,
    };
    let sources: Vec<Source> =
        data.iter().map(|d| Source::load(d, horizon)).collect::<Result<_>>()?;
    let out = match &loaded {
        LoadedModel::Perception(p) => {
            let (per, overall) = train::evaluate_perception_offset(
                &p.model,
                &p.config,
                &sources,
                max_windows,
                holdout,
                offset,
                &device,
            );
            let per_json: serde_json::Map<String, serde_json::Value> = per
                .iter()
                .map(|(k, m)| (k.clone(), json!({ "collision_accuracy": m.collision_accuracy, "collision_auc": m.collision_auc, "steps": m.steps, "positives": m.positives, "auc_by_step": m.auc_by_step })))
                .collect();
            json!({
                "kind": "perception",
                "model": p.manifest.name,
                "offset": offset,
                "horizon": p.config.horizon,
                "collision_accuracy": overall.collision_accuracy,
                "collision_auc": overall.collision_auc,
                "auc_by_step": overall.auc_by_step,
                "steps": overall.steps,
                "per_dataset": per_json,
            })
        }
        LoadedModel::Dynamics(_) if offset > 0 => {
            bail!("--offset is for perception models; {} is a dynamics model", model.display())
        }
        LoadedModel::Dynamics(d) => {
            let robot = d.manifest.robot.clone().unwrap_or_default();
            let mut per = serde_json::Map::new();
            for s in &sources {
                if s.data.meta().robot != robot {
                    bail!(
                        "{} holds {} data, but the model is the dynamics of {robot}",
                        s.data.dir.display(),
                        s.data.meta().robot
                    );
                }
                let starts = if holdout { s.val.clone() } else { s.data.window_starts() };
                let starts: Vec<usize> = starts.into_iter().take(max_windows).collect();
                let m = train::evaluate_dynamics(&d.model, &d.config, s, &starts, &device);
                per.insert(s.name.clone(), serde_json::to_value(&m)?);
            }
            let first = per.values().next().cloned().unwrap_or_default();
            json!({
                "kind": "dynamics",
                "model": d.manifest.name,
                "pose_rmse": first["pose_rmse"],
                "yaw_rmse": first["yaw_rmse"],
                "per_dataset": per,
            })
        }
    };
    if json_out {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}

/// Collects `steps` of `robot` in `env` into a fresh temporary dataset and loads it.
fn fresh_source(
    robot: &str,
    env: &str,
    steps: u64,
    seed: u64,
    policy: hint_sim::Policy,
    horizon: usize,
) -> Result<(tempfile::TempDir, Source)> {
    use hint_sim::dataset::{DatasetWriter, WriteOptions};
    let config = hint_sim::CollectConfig {
        robot: robot.parse()?,
        env: env.parse()?,
        steps,
        seed,
        policy,
        worlds: 1,
        exact_odometry: false,
    };
    let dir = tempfile::tempdir()?;
    let mut w = DatasetWriter::create(dir.path(), config.meta(), WriteOptions::default())?;
    for s in hint_sim::Collector::new(config) {
        w.write(&s)?;
    }
    w.finish()?;
    let src = Source::load(dir.path(), horizon)?;
    Ok((dir, src))
}

fn check(repo_dir: &Path, steps: u64, seed: u64, json_out: bool) -> Result<()> {
    let device = Device::flex();
    let repo = repo::ModelRepository::load(repo_dir, &device)?;
    let p = &repo.perception;
    eprintln!(
        "{}: perception {} v{} (H {}), dynamics for {}",
        repo_dir.display(),
        p.manifest.name,
        p.manifest.version,
        p.config.horizon,
        repo.dynamics.keys().cloned().collect::<Vec<_>>().join(", ")
    );
    let pb = bar("check");
    pb.set_length((p.manifest.datasets.len() + repo.dynamics.len()) as u64);
    let mut perception = serde_json::Map::new();
    for (i, d) in p.manifest.datasets.iter().enumerate() {
        let (_dir, src) = fresh_source(
            &d.robot,
            &d.env,
            steps,
            seed + i as u64,
            hint_sim::Policy::Correlated,
            p.config.horizon,
        )?;
        let (per, _) = train::evaluate_perception(
            &p.model,
            &p.config,
            std::slice::from_ref(&src),
            usize::MAX,
            false,
            &device,
        );
        let m = per.into_values().next().unwrap_or_default();
        perception.insert(
            src.name.clone(),
            json!({ "collision_auc": m.collision_auc, "collision_accuracy": m.collision_accuracy, "steps": m.steps }),
        );
        pb.inc(1);
    }
    let mut dynamics = serde_json::Map::new();
    for (i, (robot, d)) in repo.dynamics.iter().enumerate() {
        let (_dir, src) = fresh_source(
            robot,
            "urban",
            steps,
            seed + 100 + i as u64,
            hint_sim::Policy::Correlated,
            d.config.horizon,
        )?;
        let m =
            train::evaluate_dynamics(&d.model, &d.config, &src, &src.data.window_starts(), &device);
        dynamics.insert(
            robot.clone(),
            json!({ "pose_rmse": m.pose_rmse, "yaw_rmse": m.yaw_rmse, "windows": m.windows }),
        );
        pb.inc(1);
    }
    pb.finish_and_clear();
    if json_out {
        println!("{}", json!({ "repo": repo_dir, "perception": perception, "dynamics": dynamics }));
        return Ok(());
    }
    println!("perception on fresh worlds ({steps} steps each):");
    println!("  {:<24} {:>6} {:>9}", "source", "AUC", "accuracy");
    for (k, v) in &perception {
        println!(
            "  {k:<24} {:>6.3} {:>9.3}",
            v["collision_auc"].as_f64().unwrap_or(f64::NAN),
            v["collision_accuracy"].as_f64().unwrap_or(f64::NAN)
        );
    }
    println!("dynamics on fresh urban data (position RMSE, m):");
    println!("  {:<16} {:>8} {:>8} {:>8}", "robot", "step 1", "step 5", "step H");
    for (k, v) in &dynamics {
        let r: Vec<f64> = v["pose_rmse"]
            .as_array()
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        let at = |i: usize| r.get(i).copied().unwrap_or(f64::NAN);
        println!(
            "  {k:<16} {:>8.3} {:>8.3} {:>8.3}",
            at(0),
            at(4),
            r.last().copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
