//! The gRPC planning service (`hint.planner.v1.Planner`), with standard health and reflection,
//! Prometheus metrics, dynamic batching, deadlines, cost-aware admission, model reload and a
//! shutdown with a deadline. [`Server::run`] is what the `hint-server` binary calls;
//! [`Server::spawn`] runs the same server on a task (tests on port 0, the benchmarks).
//!
//! Request path: the connection is accepted under its limits ([`conn`]); the handler
//! (`handlers`) checks the caller's credentials against the method's scope ([`auth`]:
//! UNAUTHENTICATED / PERMISSION_DENIED), validates the request against the current models
//! ([`convert::validate`]), and [`admission`] prices it in reference plans and refuses it at
//! once when it costs too much, when its deadline is shorter than it can be planned in, when its
//! identity is over its rate or its share of the queue, or when the queue is full; otherwise it
//! waits in its lane for the [`batcher`], which drops it if its caller has gone, fits the batch
//! to its deadlines (fewer samples rather than a missed deadline) and answers through a oneshot
//! channel. The transport is TLS (mutual TLS with a client CA) when configured.
//!
//! The modules by concern: `served` the model snapshot, `tls` the TLS identity,
//! `lifecycle` serving and the drain, `local` a server on a task.

pub mod admission;
pub mod auth;
pub mod batcher;
pub mod capture;
pub mod config;
pub mod conn;
pub mod convert;
pub mod cost;
mod handlers;
mod lifecycle;
mod local;
pub mod metrics;
pub mod served;
pub mod shadow;
mod threads;
mod tls;

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use arc_swap::ArcSwap;
use hint_engine::eval::device::Device;
use hint_engine::eval::gpu::GpuContext;
use hint_engine::models::{LoadError, PlanModels};
use hint_engine::planner::PlannerKind;
use hint_proto::v1 as pb;

pub use config::{DeviceChoice, Ensemble, Precision, ServerConfig, ShadowConfig, TlsFiles};
pub use lifecycle::Listeners;
pub use local::LocalServer;
pub use served::Served;

use admission::Queues;
use auth::{Credentials, QueueShares, RateLimits};
use batcher::Job;
use cost::LaneStats;

/// Starting the server failed.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The model repository could not be loaded.
    /// (Not a `#[source]`: the message already holds the cause, so it is printed once.)
    #[error("loading the model repository: {0}")]
    Models(LoadError),
    /// A setting is unusable.
    #[error("{0}")]
    Config(String),
    /// The transport failed.
    #[error("serving: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Reflection could not be set up.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// Binding or serving the metrics listener failed.
    #[error("metrics listener: {0}")]
    Io(#[from] std::io::Error),
}

impl From<LoadError> for ServerError {
    fn from(e: LoadError) -> Self {
        Self::Models(e)
    }
}

fn load_credentials(config: &ServerConfig) -> Result<Credentials, ServerError> {
    match &config.tokens {
        Some(p) => Credentials::load(p).map_err(ServerError::Config),
        None => Ok(Credentials::open()),
    }
}

fn load(config: &ServerConfig, device: &Device) -> Result<Served, ServerError> {
    load_from(&config.models, device)
}

/// Loads the repository at `path` for `device`, warning about unsealed manifests.
fn load_from(path: &std::path::Path, device: &Device) -> Result<Served, ServerError> {
    let models = PlanModels::load(path)?;
    let mut unsealed: Vec<&str> = Vec::new();
    if !models.perception_manifest.is_sealed() {
        unsealed.push("perception");
    }
    if models.long_perception.as_ref().is_some_and(|(m, _)| !m.is_sealed()) {
        unsealed.push("perception-long");
    }
    unsealed.extend(
        models.robots.values().filter(|r| !r.manifest.is_sealed()).map(|r| r.robot.as_str()),
    );
    if !unsealed.is_empty() {
        tracing::warn!(
            models = ?unsealed,
            "manifests without file hashes: a changed weights file would load unnoticed; run \
             `hint-train seal --model {}`",
            path.display()
        );
    }
    let served = Served::new(models, device)
        .map_err(|e| ServerError::Config(format!("{}: {e}", path.display())))?;
    metrics::evaluator(&served.evaluator.backend(), device.precision.name());
    Ok(served)
}

/// A loaded server, ready to [`Server::run`].
pub struct Server {
    config: ServerConfig,
    shared: Arc<Shared>,
    tls: Option<tonic::transport::ServerTlsConfig>,
    receivers: Mutex<Option<(std::sync::mpsc::Receiver<Job>, std::sync::mpsc::Receiver<Job>)>>,
}

/// State the handlers share.
struct Shared {
    config: ServerConfig,
    device: Device,
    served: Arc<ArcSwap<Served>>,
    credentials: ArcSwap<Credentials>,
    shares: Arc<QueueShares>,
    rates: RateLimits,
    queues: Mutex<Queues>,
    interactive: Arc<LaneStats>,
    bulk: Arc<LaneStats>,
    reload_lock: tokio::sync::Mutex<()>,
    connections: Arc<conn::Connections>,
    /// Set when the server stops accepting: streams end after their current message.
    draining: tokio::sync::watch::Sender<bool>,
    /// Plan-time capture and outcome reports (`--capture`).
    capture: Option<Arc<capture::Capture>>,
    /// The candidate judged on the captured outcomes (`--shadow`).
    shadow: Option<Arc<shadow::Shadow>>,
    /// The repository served now: `config.models`, or the candidate's once promoted (what a
    /// reload loads).
    repository: ArcSwap<std::path::PathBuf>,
}

/// Reloads the models of a running server (SIGHUP does the same).
#[derive(Clone)]
pub struct ServerHandle {
    shared: Arc<Shared>,
}

impl ServerHandle {
    /// Loads the credentials and the repository again and swaps them in; in-flight requests
    /// finish on the models they started with.
    ///
    /// # Errors
    /// The load error; the old models keep serving (new credentials that loaded are in force
    /// even so: a broken repository must not keep a revoked token alive).
    pub async fn reload(&self) -> Result<pb::ReloadResponse, ServerError> {
        self.shared.reload().await
    }

    /// Promotes the shadow candidate, as the Promote RPC does (for a program that embeds the
    /// server).
    ///
    /// # Errors
    /// FAILED_PRECONDITION with the reason; the served models keep serving.
    pub async fn promote(&self) -> Result<pb::PromoteResponse, tonic::Status> {
        self.shared.promote().await
    }

    /// The GPU serving plans, if one does (tests lose it on purpose).
    pub fn gpu(&self) -> Option<Arc<GpuContext>> {
        self.shared.device.gpu.clone()
    }

    /// Requests admitted to the planning queues since the server started (refused ones do
    /// not count).
    pub fn admitted(&self) -> u64 {
        let s = &self.shared;
        s.interactive.admitted.load(Ordering::Relaxed) + s.bulk.admitted.load(Ordering::Relaxed)
    }

    /// The interactive lane's running mean of a batch's compute; zero before the first batch.
    pub fn typical_batch(&self) -> Duration {
        Duration::from_nanos(self.shared.interactive.batch_ns.load(Ordering::Relaxed))
    }

    /// What the server expects `cost` reference plans to take in the interactive lane (its
    /// running mean of compute per unit of cost, [`admission`]), the time deadlines are checked
    /// against; zero before the first batch.
    pub fn estimate(&self, cost: f64) -> Duration {
        self.shared.interactive.estimate(cost)
    }

    /// The backend serving plans now (`cpu`, or `gpu: <adapter>`).
    pub fn backend(&self) -> String {
        self.shared.served.load().evaluator.backend()
    }

    /// Time the interactive lane has spent planning batches since the server started: sampled
    /// twice, the difference over the wall time between is the share of it the lane computed.
    pub fn busy(&self) -> Duration {
        Duration::from_nanos(self.shared.interactive.busy_ns.load(Ordering::Relaxed))
    }

    /// Requests planned since the server started (both lanes).
    pub fn planned(&self) -> u64 {
        let s = &self.shared;
        s.interactive.planned.load(Ordering::Relaxed) + s.bulk.planned.load(Ordering::Relaxed)
    }

    /// Requests dropped unplanned because their caller had gone (both lanes).
    pub fn cancelled(&self) -> u64 {
        let s = &self.shared;
        s.interactive.cancelled.load(Ordering::Relaxed) + s.bulk.cancelled.load(Ordering::Relaxed)
    }

    /// Connections open now.
    pub fn connections(&self) -> usize {
        self.shared.connections.len()
    }

    /// The shadow evaluation, when the server was started with a candidate.
    pub fn shadow(&self) -> Option<Arc<shadow::Shadow>> {
        self.shared.shadow.clone()
    }

    /// The capture side, when the server was started with one.
    pub fn capture(&self) -> Option<Arc<capture::Capture>> {
        self.shared.capture.clone()
    }
}

impl Shared {
    async fn reload(&self) -> Result<pb::ReloadResponse, ServerError> {
        let _one_at_a_time = self.reload_lock.lock().await;
        let device = self.device.clone();
        // Credentials first and on their own: a broken repository must not keep a revoked
        // token alive, nor a broken credentials file the old models from being replaced.
        let credentials_refused = match load_credentials(&self.config) {
            Ok(c) => {
                tracing::info!(identities = c.len(), "credentials reloaded");
                self.credentials.store(Arc::new(c));
                None
            }
            Err(e) => {
                tracing::warn!("credentials reload refused, the old ones stay: {e}");
                Some(e)
            }
        };
        let path = self.repository.load_full();
        let served = tokio::task::spawn_blocking(move || load_from(&path, &device))
            .await
            .map_err(|e| ServerError::Config(format!("reload task failed: {e}")))?;
        let result = match served {
            Ok(s) => {
                let reply = pb::ReloadResponse {
                    perception_version: s.models.perception_manifest.version.clone(),
                    robots: s.models.robots.keys().cloned().collect(),
                };
                self.served.store(Arc::new(s));
                tracing::info!(perception = %reply.perception_version, robots = ?reply.robots, "models reloaded");
                Ok(reply)
            }
            Err(e) => {
                tracing::warn!("model reload refused, the old models keep serving: {e}");
                Err(e)
            }
        };
        match (credentials_refused, result) {
            (Some(e), Ok(_)) => Err(e),
            (_, r) => r,
        }
    }
}

/// Plans once for every robot of `s` (a gray image, state zero, a goal ahead): a repository
/// whose models load but cannot plan is refused before it serves.
fn warm_up(s: &Arc<Served>, config: &ServerConfig) -> Result<(), ServerError> {
    let [h, w] = s.models.perception.image_hw;
    for (name, r) in &s.models.robots {
        let image = pb::Image {
            height: h as u32,
            width: w as u32,
            channels: 3,
            data: vec![128; h * w * 3],
        };
        let req = pb::PlanRequest {
            robot: name.clone(),
            previous_image: (s.models.perception.in_channels == 6).then(|| image.clone()),
            image: Some(image),
            state: vec![0.0; r.dynamics.state_dim],
            goal: Some(pb::Goal { x: 0.0, y: 3.0, radius: 0.5 }),
            mppi: Some(pb::MppiParams {
                samples: config.min_samples.min(256) as u32,
                ..Default::default()
            }),
            ..Default::default()
        };
        let v = convert::validate(req, s, config).map_err(|e| {
            ServerError::Config(format!("warm-up plan for {name}: {}", e.message()))
        })?;
        let planned = batcher::Planned {
            request: &v,
            settings: &v.planner,
            admitted: std::time::Instant::now(),
        };
        match batcher::plan_batch(&[planned], 1).pop() {
            Some(Ok(_)) => {}
            Some(Err(e)) => {
                return Err(ServerError::Config(format!(
                    "warm-up plan for {name}: {}",
                    e.message()
                )));
            }
            None => return Err(ServerError::Config(format!("warm-up plan for {name}: no answer"))),
        }
    }
    Ok(())
}

impl Shared {
    /// Swaps the shadow candidate in: loaded again from its repository, one warm-up plan per
    /// robot, then stored; the old models serve until then, and a failure leaves them serving.
    async fn promote(&self) -> Result<pb::PromoteResponse, tonic::Status> {
        use tonic::Status;
        let Some(shadow) = self.shadow.clone() else {
            return Err(Status::failed_precondition(
                "no candidate to promote: start the server with --shadow REPO (or Reload to a \
                 new repository)",
            ));
        };
        let _one_at_a_time = self.reload_lock.lock().await;
        if shadow.candidate().is_none() {
            return Err(Status::failed_precondition(format!(
                "the candidate {} is served already (promoted)",
                shadow.repository.display()
            )));
        }
        let path = shadow.repository.clone();
        let (device, config) = (self.device.clone(), self.config.clone());
        let loaded = tokio::task::spawn_blocking(move || -> Result<Arc<Served>, ServerError> {
            let s = Arc::new(load_from(&path, &device)?);
            warm_up(&s, &config)?;
            Ok(s)
        })
        .await
        .map_err(|e| Status::internal(format!("promotion task failed: {e}")))?
        .map_err(|e| {
            Status::failed_precondition(format!(
                "promotion refused, the served models keep serving: {e}"
            ))
        })?;
        let reply = pb::PromoteResponse {
            perception_version: loaded.models.perception_manifest.version.clone(),
            robots: loaded.models.robots.keys().cloned().collect(),
            repository: shadow.repository.display().to_string(),
        };
        self.served.store(loaded);
        self.repository.store(Arc::new(shadow.repository.clone()));
        shadow.clear();
        metrics::evaluator(&self.served.load().evaluator.backend(), self.device.precision.name());
        tracing::info!(perception = %reply.perception_version, repository = %reply.repository, "candidate promoted");
        Ok(reply)
    }
}

impl Server {
    /// Loads the models and checks the settings.
    ///
    /// # Errors
    /// [`ServerError`] naming the model file or setting that is wrong.
    pub fn new(config: ServerConfig) -> Result<Self, ServerError> {
        check(&config)?;
        let device = Device::open_with(config.device, config.precision)
            .map_err(ServerError::Config)?
            .with_ensemble(config.ensemble);
        tracing::info!(evaluator = %device.reason, "device chosen");
        let served = load(&config, &device)?;
        let credentials = load_credentials(&config)?;
        let tls = tls::server_tls(&config)?;
        metrics::handle();
        let served = Arc::new(ArcSwap::from_pointee(served));
        let shadow = match &config.shadow {
            Some(s) => {
                if config.capture.is_none() {
                    return Err(ServerError::Config(
                        "--shadow needs --capture: the candidate is judged on the outcomes robots \
                         report for captured plans"
                            .into(),
                    ));
                }
                let candidate = load_from(&s.repository, &device).map_err(|e| {
                    ServerError::Config(format!("--shadow {}: {e}", s.repository.display()))
                })?;
                tracing::info!(
                    repository = %s.repository.display(),
                    perception = %candidate.models.perception_manifest.version,
                    "shadow candidate loaded"
                );
                let shadow = shadow::Shadow::start(
                    s.repository.clone(),
                    candidate,
                    served.clone(),
                    config.clone(),
                    s.plan_fraction,
                )?;
                Some(shadow)
            }
            None => None,
        };
        let capture = match &config.capture {
            Some(c) => {
                let hook = shadow
                    .clone()
                    .map(|s| Box::new(move |j: shadow::Joined| s.send(j)) as capture::OnJoin);
                Some(Arc::new(
                    capture::Capture::start(c.clone(), hook).map_err(ServerError::Config)?,
                ))
            }
            None => None,
        };
        let (interactive_tx, interactive_rx) = std::sync::mpsc::sync_channel(config.max_queue);
        let (bulk_tx, bulk_rx) = std::sync::mpsc::sync_channel(config.max_queue);
        let shared = Arc::new(Shared {
            config: config.clone(),
            device,
            served,
            credentials: ArcSwap::from_pointee(credentials),
            shares: Arc::new(QueueShares::default()),
            rates: RateLimits::default(),
            queues: Mutex::new(Queues { interactive: Some(interactive_tx), bulk: Some(bulk_tx) }),
            interactive: Arc::new(LaneStats::default()),
            bulk: Arc::new(LaneStats::default()),
            reload_lock: tokio::sync::Mutex::new(()),
            connections: Arc::new(conn::Connections::default()),
            draining: tokio::sync::watch::channel(false).0,
            capture,
            shadow,
            repository: ArcSwap::from_pointee(config.models.clone()),
        });
        Ok(Self { config, shared, tls, receivers: Mutex::new(Some((interactive_rx, bulk_rx))) })
    }

    /// A handle for reloading while it runs.
    pub fn handle(&self) -> ServerHandle {
        ServerHandle { shared: self.shared.clone() }
    }

    /// What is served, one line per model (for the start-up message).
    pub fn describe(&self) -> String {
        let s = self.shared.served.load();
        let p = &s.models.perception_manifest;
        let mut out = format!(
            "perception {} {} (horizon {}), evaluator {}\n{}\n",
            p.name,
            p.version,
            s.models.perception.horizon,
            s.evaluator.backend(),
            self.shared.device.reason
        );
        if let Some((m, long)) = &s.models.long_perception {
            out.push_str(&format!(
                "long perception {} {} (horizon {}) for the robots planned in blocks\n",
                m.name, m.version, long.horizon
            ));
        }
        for (name, r) in &s.models.robots {
            out.push_str(&format!(
                "  robot {name}: dynamics {} {}, actions {:?} in {:?}..{:?}, planned {} steps \
                 ahead{}\n",
                r.manifest.name,
                r.manifest.version,
                r.manifest.action_names,
                r.manifest.action_low,
                r.manifest.action_high,
                r.horizon(PlannerKind::HintMppi),
                if r.blocks.is_some() { " by HInt (in blocks)" } else { "" }
            ));
        }
        out
    }
}

/// Refuses settings no server can run with, naming them.
fn check(c: &ServerConfig) -> Result<(), ServerError> {
    let bad = |m: &str| Err(ServerError::Config(m.into()));
    if !(c.max_rate_per_identity.is_finite() && c.max_rate_per_identity >= 0.0) {
        return bad("max_rate_per_identity must be 0 or more");
    }
    if c.max_batch == 0
        || c.max_queue == 0
        || c.max_queued_per_identity == 0
        || c.max_samples == 0
        || c.max_iterations == 0
        || c.min_samples == 0
        || c.max_concurrent_streams == 0
        || c.connections.max_connections == 0
    {
        return bad("max_batch, max_queue, max_queued_per_identity, max_samples, max_iterations, \
             min_samples, max_concurrent_streams and max_connections must be at least 1");
    }
    let costs = [
        ("max_request_cost", c.max_request_cost),
        ("max_queued_cost_per_identity", c.max_queued_cost_per_identity),
        ("max_queue_cost", c.max_queue_cost),
        ("bulk_cost", c.bulk_cost),
    ];
    if let Some((name, v)) = costs.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        return Err(ServerError::Config(format!("{name} must be a positive number, got {v}")));
    }
    let durations = [
        ("drain_timeout", c.drain_timeout),
        ("handshake_timeout", c.connections.handshake_timeout),
        ("idle_timeout", c.connections.idle_timeout),
        ("keepalive_interval", c.keepalive_interval),
        ("keepalive_timeout", c.keepalive_timeout),
    ];
    if let Some((name, _)) = durations.iter().find(|(_, d)| d.is_zero()) {
        return Err(ServerError::Config(format!("{name} must be longer than zero")));
    }
    Ok(())
}
