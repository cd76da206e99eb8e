//! A model directory and a model repository, read and checked without building any network.
//!
//! A model directory holds
//! - `manifest.json` ([`ModelManifest`]): name, version, kind, horizon, action and state layout,
//!   bounds, dt, image shape, the datasets and commit it was trained from, validation metrics,
//!   and the name and shape of every tensor;
//! - `config.json`: the network sizes ([`PerceptionConfig`] or [`DynamicsConfig`]);
//! - `weights.safetensors`: float32 tensors in PyTorch's layouts ([`crate::weights`]), so
//!   `safetensors.torch.load_file` reads them, burn builds its modules from them and the
//!   plan-time evaluators pack them.
//!
//! Reading checks everything: format version, kind, config against manifest, every tensor's
//! presence, dtype, shape (against what the config's sizes imply) and finiteness, no unexpected
//! tensors; the error names the file and what is wrong. A repository is `perception/` plus
//! `dynamics/<robot>/`, each robot's directory named as its manifest says, and optionally
//! `perception-long/`, a perception model over several of `perception/`'s horizons.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::config::{DynamicsConfig, PerceptionConfig};
use crate::weights::{self, NamedTensor, TensorMap};

/// `format` field of every manifest.
pub const FORMAT: &str = "hint-model";
/// Version of the model directory layout this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// File names inside a model directory.
pub const MANIFEST: &str = "manifest.json";
/// The network sizes ([`PerceptionConfig`] or [`DynamicsConfig`]).
pub const CONFIG: &str = "config.json";
/// The weights.
pub const WEIGHTS: &str = "weights.safetensors";

/// What a model is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// Shared perception model.
    Perception,
    /// One robot's dynamics model.
    Dynamics,
}

/// A dataset a model was trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetRef {
    /// Directory as given on the command line.
    pub dir: String,
    /// Its source robot.
    pub robot: String,
    /// Its environment.
    pub env: String,
    /// Its steps.
    pub steps: u64,
    /// Its collection seed.
    pub seed: Option<u64>,
}

/// How a model was trained.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    /// Optimiser steps.
    pub steps: usize,
    /// Windows per batch.
    pub batch_size: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Adam (L2) weight decay.
    pub weight_decay: f64,
    /// Gradient-norm clip.
    pub grad_clip: f64,
    /// Seed.
    pub seed: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Training windows per second.
    pub samples_per_s: f64,
    /// `cpu (flex)` or the wgpu adapter.
    pub device: String,
    /// Source sampling ratios (perception).
    pub env_ratios: Vec<f32>,
    /// Fraction of each batch drawn from windows that hold a collision (perception).
    pub collision_fraction: f32,
    /// Largest time-stretch stride (perception; 1 or absent: none).
    #[serde(default = "one")]
    pub time_stretch: usize,
    /// Fraction of windows time-stretched (perception).
    #[serde(default)]
    pub stretch_fraction: f32,
    /// Extra loss weight of the last horizon step (perception; 0 or absent: every step alike).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub far_weight: f32,
    /// Largest offset of a window's path from its image, in steps (perception memory; 0 or
    /// absent: none).
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub max_offset: usize,
    /// Fraction of windows offset (perception).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub offset_fraction: f32,
    /// Fraction of windows mirrored left-right, image and path (perception).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub mirror_fraction: f32,
    /// Largest sideways image shift of the yaw augmentation, columns (perception; 0: off).
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub max_shift: usize,
    /// Fraction of windows shifted (perception).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub shift_fraction: f32,
    /// The teacher a distilled model learnt from (perception): its directory, name, version
    /// and how it judged (`mirror` or `none`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<String>,
    /// Paths borrowed per window for distillation.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub distill_paths: usize,
    /// Weight of the teacher's probabilities on the windows' own paths.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub distill_weight: f32,
    /// With an input that says which platform (perception, `hint-train perception
    /// --platform-input`): the dataset, counted from 0 in the datasets' order, whose platform the
    /// model was folded for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub platform_input: Option<usize>,
}

fn is_zero_usize(v: &usize) -> bool {
    *v == 0
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

fn one() -> usize {
    1
}

/// `manifest.json` of a model directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelManifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// Layout version, [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Model name (e.g. `perception-shared`, `dynamics-car`).
    pub name: String,
    /// Model version; planners report it with every plan.
    pub version: String,
    /// Perception or dynamics.
    pub kind: ModelKind,
    /// Horizon H.
    pub horizon: usize,
    /// The robot (dynamics models).
    pub robot: Option<String>,
    /// Control period of the robot, seconds (dynamics models).
    pub dt: Option<f32>,
    /// Action layout (dynamics models).
    pub action_names: Vec<String>,
    /// Lower action bounds (dynamics models).
    pub action_low: Vec<f32>,
    /// Upper action bounds (dynamics models).
    pub action_high: Vec<f32>,
    /// State layout (dynamics models).
    pub state_names: Vec<String>,
    /// Pose-change layout, `dx, dy, dyaw` (robot frame at t; dx left, dyaw positive right).
    pub pose_names: Vec<String>,
    /// Image shape `[rows, cols, channels per frame]` (perception models).
    pub image_shape: Option<[usize; 3]>,
    /// Whether the previous frame is stacked (perception models).
    pub stack_previous: Option<bool>,
    /// Training data.
    pub datasets: Vec<DatasetRef>,
    /// Git commit of the code that trained it.
    pub commit: Option<String>,
    /// Unix time of training.
    pub created_unix: u64,
    /// Training settings and speed.
    pub training: TrainingSummary,
    /// Held-out metrics at the end of training.
    pub metrics: serde_json::Value,
    /// Tensor name -> shape.
    pub tensors: BTreeMap<String, Vec<usize>>,
    /// File name -> `sha256:<hex>` of the directory's other files (`config.json`,
    /// `weights.safetensors`), checked whenever the model is read: a file changed without a new
    /// manifest is refused, naming it. Written by [`save_model`] and [`seal`]; a manifest
    /// without it (a model made before) loads unchecked ([`ModelManifest::is_sealed`]).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub files: BTreeMap<String, String>,
}

impl ModelManifest {
    /// A manifest of this build's format with empty layouts, data and metrics; callers fill in
    /// what their kind of model has.
    pub fn new(name: String, version: String, kind: ModelKind, horizon: usize) -> Self {
        Self {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            name,
            version,
            kind,
            horizon,
            robot: None,
            dt: None,
            action_names: vec![],
            action_low: vec![],
            action_high: vec![],
            state_names: vec![],
            pose_names: vec!["dx".into(), "dy".into(), "dyaw".into()],
            image_shape: None,
            stack_previous: None,
            datasets: vec![],
            commit: None,
            created_unix: 0,
            training: TrainingSummary::default(),
            metrics: serde_json::Value::Null,
            tensors: BTreeMap::new(),
            files: BTreeMap::new(),
        }
    }

    /// Whether the manifest records its files' hashes (so that loading checks them).
    pub fn is_sealed(&self) -> bool {
        !self.files.is_empty()
    }
}

/// `sha256:<hex>` of `bytes`, as [`ModelManifest::files`] records it.
pub fn file_hash(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    let hex: String = Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256:{hex}")
}

/// Checks `bytes` of `file` in `dir` against the manifest's hash for it, when it has one.
fn check_hash(
    dir: &Path,
    file: &str,
    bytes: &[u8],
    manifest: &ModelManifest,
) -> Result<(), ModelError> {
    match manifest.files.get(file) {
        None if manifest.is_sealed() => {
            Err(ModelError::invalid(&dir.join(MANIFEST), format!("files has no sha256 for {file}")))
        }
        Some(want) if *want != file_hash(bytes) => Err(ModelError::invalid(
            &dir.join(file),
            format!(
                "its sha256 is not the one manifest.json records ({want}): the file changed \
                 without a new manifest (retrain, or `hint-train seal --model {}` if the change \
                 is meant)",
                dir.display()
            ),
        )),
        _ => Ok(()),
    }
}

/// Records the sha256 of `dir`'s config and weights in its manifest (rewritten whole): for a
/// model made before manifests carried them, or after a deliberate change of its files.
///
/// # Errors
/// A file that cannot be read or written, or a manifest that does not parse.
pub fn seal(dir: &Path) -> Result<ModelManifest, ModelError> {
    let mut manifest = read_manifest(dir)?;
    manifest.files.clear();
    for file in [CONFIG, WEIGHTS] {
        manifest.files.insert(file.to_string(), file_hash(&read(&dir.join(file))?));
    }
    let json = serde_json::to_vec_pretty(&manifest).expect("manifest serializes");
    write(&dir.join(MANIFEST), &json)?;
    Ok(manifest)
}

pub use crate::error::ModelError;

fn read(path: &Path) -> Result<Vec<u8>, ModelError> {
    std::fs::read(path).map_err(|e| ModelError::Io { path: path.to_path_buf(), source: e })
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).map_err(|e| ModelError::Io { path: tmp.clone(), source: e })?;
    std::fs::rename(&tmp, path).map_err(|e| ModelError::Io { path: path.to_path_buf(), source: e })
}

/// Reads and checks `DIR/manifest.json`.
///
/// # Errors
/// [`ModelError`] naming the file and field.
pub fn read_manifest(dir: &Path) -> Result<ModelManifest, ModelError> {
    let path = dir.join(MANIFEST);
    let bytes = read(&path)?;
    let m: ModelManifest = serde_json::from_slice(&bytes).map_err(|e| {
        ModelError::invalid(&path, format!("does not parse as a model manifest: {e}"))
    })?;
    if m.format != FORMAT {
        return Err(ModelError::invalid(
            &path,
            format!("format is '{}', expected '{FORMAT}'", m.format),
        ));
    }
    if m.format_version != FORMAT_VERSION {
        return Err(ModelError::invalid(
            &path,
            format!(
                "format_version {} is not supported (this build reads {FORMAT_VERSION})",
                m.format_version
            ),
        ));
    }
    if m.pose_names != ["dx", "dy", "dyaw"] {
        return Err(ModelError::invalid(
            &path,
            format!("pose_names {:?} must be [dx, dy, dyaw]", m.pose_names),
        ));
    }
    if m.kind == ModelKind::Dynamics {
        let n = m.action_names.len();
        if m.robot.is_none()
            || m.dt.is_none()
            || n == 0
            || m.action_low.len() != n
            || m.action_high.len() != n
        {
            return Err(ModelError::invalid(
                &path,
                "a dynamics manifest needs robot, dt, and one bound per action",
            ));
        }
    }
    Ok(m)
}

fn read_config<C: DeserializeOwned>(dir: &Path, manifest: &ModelManifest) -> Result<C, ModelError> {
    let path = dir.join(CONFIG);
    let bytes = read(&path)?;
    check_hash(dir, CONFIG, &bytes, manifest)?;
    serde_json::from_slice(&bytes)
        .map_err(|e| ModelError::invalid(&path, format!("does not parse: {e}")))
}

/// Reads `weights.safetensors` and checks it holds exactly `expected` (from the config's
/// sizes) and what the manifest lists.
fn read_weights(
    dir: &Path,
    manifest: &ModelManifest,
    expected: &BTreeMap<String, Vec<usize>>,
) -> Result<TensorMap, ModelError> {
    let path = dir.join(WEIGHTS);
    let bytes = read(&path)?;
    check_hash(dir, WEIGHTS, &bytes, manifest)?;
    let tensors = weights::decode(&bytes).map_err(|m| ModelError::invalid(&path, m))?;
    let shapes: BTreeMap<String, Vec<usize>> =
        tensors.iter().map(|(k, t)| (k.clone(), t.shape.clone())).collect();
    if shapes != manifest.tensors {
        return Err(ModelError::invalid(
            &path,
            "tensor names or shapes differ from manifest.json's tensors",
        ));
    }
    for (name, shape) in expected {
        match shapes.get(name) {
            None => return Err(ModelError::invalid(&path, format!("tensor '{name}' is missing"))),
            Some(s) if s != shape => {
                return Err(ModelError::invalid(
                    &path,
                    format!("tensor '{name}' has shape {s:?}, expected {shape:?} (config.json)"),
                ));
            }
            Some(_) => {}
        }
    }
    let extra: Vec<&String> = shapes.keys().filter(|k| !expected.contains_key(*k)).collect();
    if !extra.is_empty() {
        return Err(ModelError::invalid(
            &path,
            format!("unexpected tensors {extra:?} (config.json does not have them)"),
        ));
    }
    Ok(tensors)
}

/// A perception model directory, read and checked.
#[derive(Clone, Debug)]
pub struct PerceptionFiles {
    /// The directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: ModelManifest,
    /// Its sizes.
    pub config: PerceptionConfig,
    /// Its tensors, each of the shape the config implies.
    pub tensors: TensorMap,
}

/// A dynamics model directory, read and checked.
#[derive(Clone, Debug)]
pub struct DynamicsFiles {
    /// The directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: ModelManifest,
    /// Its sizes and normalisation.
    pub config: DynamicsConfig,
    /// Its tensors.
    pub tensors: TensorMap,
}

/// Either kind of model directory.
#[derive(Clone, Debug)]
pub enum ModelFiles {
    /// A perception model.
    Perception(Box<PerceptionFiles>),
    /// A dynamics model.
    Dynamics(Box<DynamicsFiles>),
}

/// Reads whichever kind of model `dir` holds.
///
/// # Errors
/// [`ModelError`] naming the file and what is wrong.
pub fn read_model(dir: &Path) -> Result<ModelFiles, ModelError> {
    Ok(match read_manifest(dir)?.kind {
        ModelKind::Perception => ModelFiles::Perception(Box::new(read_perception(dir)?)),
        ModelKind::Dynamics => ModelFiles::Dynamics(Box::new(read_dynamics(dir)?)),
    })
}

/// The manifest (of kind `kind`) and the checked config of the model in `dir`.
fn read_parts<C: DeserializeOwned>(
    dir: &Path,
    kind: ModelKind,
    kind_name: &str,
    check: impl Fn(&C) -> Result<(), String>,
) -> Result<(ModelManifest, C), ModelError> {
    let manifest = read_manifest(dir)?;
    if manifest.kind != kind {
        return Err(ModelError::invalid(
            &dir.join(MANIFEST),
            format!("kind is {:?}, expected {kind_name}", manifest.kind),
        ));
    }
    let config: C = read_config(dir, &manifest)?;
    check(&config).map_err(|m| ModelError::invalid(&dir.join(CONFIG), m))?;
    Ok((manifest, config))
}

/// Reads a perception model directory.
///
/// # Errors
/// [`ModelError`] naming the file and what is wrong.
pub fn read_perception(dir: &Path) -> Result<PerceptionFiles, ModelError> {
    let (manifest, config) =
        read_parts(dir, ModelKind::Perception, "perception", PerceptionConfig::check)?;
    let mpath = dir.join(MANIFEST);
    if config.horizon != manifest.horizon || Some(config.stack_previous) != manifest.stack_previous
    {
        return Err(ModelError::invalid(
            &mpath,
            "horizon or stack_previous differs from config.json",
        ));
    }
    let [rows, cols] = config.image_hw;
    if manifest.image_shape != Some([rows, cols, 3]) {
        return Err(ModelError::invalid(
            &mpath,
            format!(
                "image_shape {:?} differs from config.json's image_hw [{rows}, {cols}] x 3 channels",
                manifest.image_shape
            ),
        ));
    }
    let tensors = read_weights(dir, &manifest, &config.tensor_shapes())?;
    Ok(PerceptionFiles { dir: dir.to_path_buf(), manifest, config, tensors })
}

/// Reads a dynamics model directory.
///
/// # Errors
/// [`ModelError`] naming the file and what is wrong.
pub fn read_dynamics(dir: &Path) -> Result<DynamicsFiles, ModelError> {
    let (manifest, config) =
        read_parts(dir, ModelKind::Dynamics, "dynamics", DynamicsConfig::check)?;
    let mpath = dir.join(MANIFEST);
    if config.horizon != manifest.horizon
        || config.action_dim != manifest.action_names.len()
        || config.state_dim != manifest.state_names.len()
        || config.action_low != manifest.action_low
        || config.action_high != manifest.action_high
    {
        return Err(ModelError::invalid(
            &mpath,
            "horizon, action or state layout differs from config.json",
        ));
    }
    let tensors = read_weights(dir, &manifest, &config.tensor_shapes())?;
    Ok(DynamicsFiles { dir: dir.to_path_buf(), manifest, config, tensors })
}

/// Writes a model directory (manifest, config, weights), each file replaced whole (written
/// beside it, then renamed). The manifest's `tensors` field is filled from `tensors`.
///
/// # Errors
/// I/O errors naming the file.
pub fn save_model<C: Serialize>(
    dir: &Path,
    mut manifest: ModelManifest,
    config: &C,
    tensors: &[NamedTensor],
) -> Result<ModelManifest, ModelError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| ModelError::Io { path: dir.to_path_buf(), source: e })?;
    manifest.tensors = tensors.iter().map(|t| (t.name.clone(), t.shape.clone())).collect();
    let mut info = std::collections::HashMap::new();
    info.insert("format".to_string(), FORMAT.to_string());
    info.insert("kind".to_string(), format!("{:?}", manifest.kind).to_lowercase());
    let weights_bytes = weights::encode(tensors, info);
    let config_bytes = serde_json::to_vec_pretty(config).expect("config serializes");
    manifest.files = [(WEIGHTS, &weights_bytes), (CONFIG, &config_bytes)]
        .into_iter()
        .map(|(f, b)| (f.to_string(), file_hash(b)))
        .collect();
    write(&dir.join(WEIGHTS), &weights_bytes)?;
    write(&dir.join(CONFIG), &config_bytes)?;
    let json = serde_json::to_vec_pretty(&manifest).expect("manifest serializes");
    write(&dir.join(MANIFEST), &json)?;
    Ok(manifest)
}

/// A repository read and checked: the shared perception model and every robot's dynamics model.
#[derive(Clone, Debug)]
pub struct RepositoryFiles {
    /// Where it was read from.
    pub dir: PathBuf,
    /// `perception/`.
    pub perception: PerceptionFiles,
    /// `perception-long/`, when the repository has one: the perception model that judges the
    /// paths of robots planned over several horizons of their dynamics model (a whole multiple,
    /// at least 2, of `perception/`'s horizon, with its image shape and frame stacking).
    pub long_perception: Option<PerceptionFiles>,
    /// `dynamics/<robot>/`, by robot name.
    pub dynamics: BTreeMap<String, DynamicsFiles>,
    /// Each robot's serving profile (`dynamics/<robot>/serving.toml`, or the default), by
    /// robot name; every perception model one names is in the repository.
    pub profiles: crate::profile::Profiles,
}

/// The optional directory of [`RepositoryFiles::long_perception`].
pub const LONG_PERCEPTION_DIR: &str = "perception-long";

/// Checks a `perception-long/` model against `perception/`.
fn check_long_perception(long: &PerceptionFiles, base: &PerceptionFiles) -> Result<(), ModelError> {
    let (h, base_h) = (long.config.horizon, base.config.horizon);
    let path = long.dir.join(MANIFEST);
    if h < 2 * base_h || !h.is_multiple_of(base_h) {
        return Err(ModelError::invalid(
            &path,
            format!(
                "horizon {h} is not a whole multiple (2 or more) of perception/'s horizon {base_h}"
            ),
        ));
    }
    if long.config.image_hw != base.config.image_hw
        || long.config.stack_previous != base.config.stack_previous
    {
        return Err(ModelError::invalid(
            &path,
            format!(
                "it takes {:?} images (stack_previous {}), perception/ takes {:?} (stack_previous \
                 {}): both judge the same camera frames",
                long.config.image_hw,
                long.config.stack_previous,
                base.config.image_hw,
                base.config.stack_previous
            ),
        ));
    }
    Ok(())
}

impl RepositoryFiles {
    /// Reads and checks every model of the repository in `dir`.
    ///
    /// # Errors
    /// [`ModelError`] naming the first file that is wrong; nothing is partially read.
    pub fn read(dir: &Path) -> Result<Self, ModelError> {
        let perception = read_perception(&dir.join("perception"))?;
        let ldir = dir.join(LONG_PERCEPTION_DIR);
        let long_perception = if ldir.exists() {
            let long = read_perception(&ldir)?;
            check_long_perception(&long, &perception)?;
            Some(long)
        } else {
            None
        };
        let ddir = dir.join("dynamics");
        let entries = std::fs::read_dir(&ddir)
            .map_err(|e| ModelError::Io { path: ddir.clone(), source: e })?;
        let mut dynamics = BTreeMap::new();
        let mut profiles = BTreeMap::new();
        let mut names: Vec<PathBuf> =
            entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
        names.sort();
        for path in names {
            let robot =
                path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let m = read_dynamics(&path)?;
            if m.manifest.robot.as_deref() != Some(robot.as_str()) {
                return Err(ModelError::invalid(
                    &path.join(MANIFEST),
                    format!(
                        "robot is {:?} but the directory is dynamics/{robot}",
                        m.manifest.robot
                    ),
                ));
            }
            if m.manifest.horizon != perception.manifest.horizon {
                return Err(ModelError::invalid(
                    &path.join(MANIFEST),
                    format!(
                        "horizon {} differs from the perception model's {}",
                        m.manifest.horizon, perception.manifest.horizon
                    ),
                ));
            }
            let profile = crate::profile::ServingProfile::read(&path)?;
            if let Some(judge) = profile.block_perception() {
                let ppath = path.join(crate::profile::PROFILE);
                let long = match (judge, &long_perception) {
                    (LONG_PERCEPTION_DIR, Some(long)) => long,
                    _ => {
                        return Err(ModelError::invalid(
                            &ppath,
                            format!(
                                "horizon.perception is '{judge}', which the repository does not \
                                 hold (it may name {LONG_PERCEPTION_DIR}/, when there is one)"
                            ),
                        ));
                    }
                };
                let want = profile.horizon.blocks * m.manifest.horizon;
                if long.manifest.horizon != want {
                    return Err(ModelError::invalid(
                        &ppath,
                        format!(
                            "horizon.blocks is {} of {} steps ({want} in all), but {judge}/ \
                             judges {} steps",
                            profile.horizon.blocks, m.manifest.horizon, long.manifest.horizon
                        ),
                    ));
                }
            }
            profiles.insert(robot.clone(), profile);
            dynamics.insert(robot, m);
        }
        if dynamics.is_empty() {
            return Err(ModelError::invalid(&ddir, "holds no dynamics model"));
        }
        Ok(Self { dir: dir.to_path_buf(), perception, long_perception, dynamics, profiles })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::{dynamics_parts, perception_manifest, tensors_of};

    #[test]
    fn a_perception_model_of_another_camera_size_reads_and_its_manifest_must_agree() {
        let dir = tempfile::tempdir().unwrap();
        let config = PerceptionConfig::new().with_horizon(4).with_image_hw([40, 64]);
        let path = dir.path().join("p");
        save_model(
            &path,
            perception_manifest(&config),
            &config,
            &tensors_of(&config.tensor_shapes()),
        )
        .unwrap();
        let read = read_perception(&path).unwrap();
        assert_eq!(read.config.image_hw, [40, 64]);
        assert_eq!(read.tensors["encoder.dense.0.weight"].shape, [256, 64 * 3 * 6]);
        let wrong =
            ModelManifest { image_shape: Some([54, 96, 3]), ..perception_manifest(&config) };
        save_model(&path, wrong, &config, &tensors_of(&config.tensor_shapes())).unwrap();
        let e = read_perception(&path).unwrap_err().to_string();
        assert!(e.contains("image_shape") && e.contains("manifest.json"), "{e}");
    }

    #[test]
    fn broken_or_mismatched_models_are_refused_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let (config, manifest) = dynamics_parts();
        let good = dir.path().join("good");
        save_model(&good, manifest.clone(), &config, &tensors_of(&config.tensor_shapes())).unwrap();
        let copy = |name: &str| {
            let d = dir.path().join(name);
            std::fs::create_dir_all(&d).unwrap();
            for f in [MANIFEST, CONFIG, WEIGHTS] {
                std::fs::copy(good.join(f), d.join(f)).unwrap();
            }
            d
        };
        let err = |d: &Path| read_dynamics(d).unwrap_err().to_string();

        // Truncated weights.
        let d = copy("truncated");
        let bytes = std::fs::read(d.join(WEIGHTS)).unwrap();
        std::fs::write(d.join(WEIGHTS), &bytes[..bytes.len() - 10]).unwrap();
        assert!(err(&d).contains("weights.safetensors"), "{}", err(&d));

        // A weight with the wrong shape (another model's file with other sizes).
        let d = copy("shape");
        let other = config.clone().with_hidden(vec![32, 128]);
        let mut tensors = tensors_of(&other.tensor_shapes());
        save_model(&d.join("x"), manifest.clone(), &other, &tensors).unwrap();
        std::fs::copy(d.join("x").join(WEIGHTS), d.join(WEIGHTS)).unwrap();
        let e = err(&d);
        assert!(e.contains("weights.safetensors") && e.contains("sha256"), "{e}");
        // ... and with the manifest agreeing (an older one, without file hashes), the loader
        // names the tensor.
        let mut unsealed = read_manifest(&d.join("x")).unwrap();
        unsealed.files.clear();
        std::fs::write(d.join(MANIFEST), serde_json::to_vec(&unsealed).unwrap()).unwrap();
        let e = err(&d);
        assert!(e.contains("dynamics.layers.0.") && e.contains("shape"), "{e}");

        // A non-finite value.
        let d = copy("nan");
        tensors = tensors_of(&config.tensor_shapes());
        tensors[0].data[3] = f32::NAN;
        save_model(&d, manifest.clone(), &config, &tensors).unwrap();
        assert!(err(&d).contains("non-finite"), "{}", err(&d));

        // A missing tensor.
        let d = copy("missing");
        tensors = tensors_of(&config.tensor_shapes());
        tensors.pop();
        save_model(&d, manifest.clone(), &config, &tensors).unwrap();
        assert!(err(&d).contains("missing"), "{}", err(&d));

        // Wrong kind, unsupported version, bad JSON, missing file.
        let d = copy("kind");
        assert!(read_perception(&d).unwrap_err().to_string().contains("expected perception"));
        let text = std::fs::read_to_string(d.join(MANIFEST)).unwrap();
        std::fs::write(
            d.join(MANIFEST),
            text.replace("\"format_version\": 1", "\"format_version\": 7"),
        )
        .unwrap();
        assert!(err(&d).contains("format_version 7"), "{}", err(&d));
        std::fs::write(d.join(MANIFEST), "[").unwrap();
        assert!(err(&d).contains("manifest.json"));
        std::fs::remove_file(d.join(CONFIG)).unwrap();
        let d2 = copy("noconfig");
        std::fs::remove_file(d2.join(CONFIG)).unwrap();
        assert!(err(&d2).contains("config.json"), "{}", err(&d2));

        // The repository refuses a dynamics model filed under another robot's name.
        let repo = dir.path().join("repo");
        let pconfig = PerceptionConfig::new().with_horizon(4);
        save_model(
            &repo.join("perception"),
            perception_manifest(&pconfig),
            &pconfig,
            &tensors_of(&pconfig.tensor_shapes()),
        )
        .unwrap();
        save_model(
            &repo.join("dynamics").join("kobuki"),
            manifest,
            &config,
            &tensors_of(&config.tensor_shapes()),
        )
        .unwrap();
        let e = RepositoryFiles::read(&repo).unwrap_err().to_string();
        assert!(e.contains("dynamics/kobuki"), "{e}");
    }

    #[test]
    fn a_file_changed_without_a_new_manifest_is_refused_until_sealed() {
        let dir = tempfile::tempdir().unwrap();
        let (config, manifest) = dynamics_parts();
        let d = dir.path().join("m");
        save_model(&d, manifest, &config, &tensors_of(&config.tensor_shapes())).unwrap();
        let m = read_dynamics(&d).unwrap().manifest;
        assert!(m.is_sealed() && m.files[WEIGHTS].starts_with("sha256:"));
        // Every weight zeroed: finite, the right shapes, and not the model the manifest names.
        let mut zeros = tensors_of(&config.tensor_shapes());
        zeros.iter_mut().for_each(|t| t.data.fill(0.0));
        std::fs::write(d.join(WEIGHTS), weights::encode(&zeros, Default::default())).unwrap();
        let e = read_dynamics(&d).unwrap_err().to_string();
        assert!(e.contains("weights.safetensors") && e.contains("without a new manifest"), "{e}");
        // The config too.
        let d2 = dir.path().join("c");
        save_model(&d2, m.clone(), &config, &tensors_of(&config.tensor_shapes())).unwrap();
        let text = std::fs::read_to_string(d2.join(CONFIG)).unwrap();
        std::fs::write(d2.join(CONFIG), format!("{text}\n")).unwrap();
        let e = read_dynamics(&d2).unwrap_err().to_string();
        assert!(e.contains("config.json") && e.contains("sha256"), "{e}");
        // Sealing again accepts the change deliberately; an unsealed manifest loads unchecked.
        seal(&d).unwrap();
        assert!(
            read_dynamics(&d).unwrap().tensors.values().all(|t| t.data.iter().all(|&v| v == 0.0))
        );
        let mut old = read_manifest(&d2).unwrap();
        old.files.clear();
        std::fs::write(d2.join(MANIFEST), serde_json::to_vec(&old).unwrap()).unwrap();
        assert!(!read_dynamics(&d2).unwrap().manifest.is_sealed());
    }

    #[test]
    fn a_long_perception_model_must_span_whole_horizons_of_the_same_camera() {
        let dir = tempfile::tempdir().unwrap();
        let repo = dir.path();
        let save_perception = |sub: &str, config: &PerceptionConfig| {
            save_model(
                &repo.join(sub),
                perception_manifest(config),
                config,
                &tensors_of(&config.tensor_shapes()),
            )
            .unwrap();
        };
        save_perception("perception", &PerceptionConfig::new().with_horizon(4));
        let (config, manifest) = dynamics_parts();
        let jackal = repo.join("dynamics").join("jackal");
        save_model(&jackal, manifest, &config, &tensors_of(&config.tensor_shapes())).unwrap();
        assert!(RepositoryFiles::read(repo).unwrap().long_perception.is_none(), "optional");

        save_perception(LONG_PERCEPTION_DIR, &PerceptionConfig::new().with_horizon(8));
        let read = RepositoryFiles::read(repo).unwrap();
        assert_eq!(read.long_perception.map(|p| p.config.horizon), Some(8));

        save_perception(LONG_PERCEPTION_DIR, &PerceptionConfig::new().with_horizon(6));
        let e = RepositoryFiles::read(repo).unwrap_err().to_string();
        assert!(e.contains("perception-long") && e.contains("horizon 6"), "{e}");
        save_perception(LONG_PERCEPTION_DIR, &PerceptionConfig::new().with_horizon(4));
        let e = RepositoryFiles::read(repo).unwrap_err().to_string();
        assert!(e.contains("horizon 4 is not a whole multiple (2 or more)"), "{e}");
        let other_camera = PerceptionConfig::new().with_horizon(8).with_image_hw([40, 64]);
        save_perception(LONG_PERCEPTION_DIR, &other_camera);
        let e = RepositoryFiles::read(repo).unwrap_err().to_string();
        assert!(e.contains("the same camera frames"), "{e}");
    }
}
