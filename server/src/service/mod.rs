//! The gRPC planning service (`hint.planner.v1.Planner`), with standard health and reflection,
//! Prometheus metrics, dynamic batching, deadlines, bounded admission, model reload and graceful
//! shutdown. [`Server::run`] is what the `hint-server` binary calls; [`Server::spawn`] runs the
//! same server on a task (tests on port 0, the throughput benchmark).
//!
//! Request path: the handler checks the caller's credentials against the method's scope
//! ([`auth`]: UNAUTHENTICATED / PERMISSION_DENIED), validates the request against the current
//! models ([`convert::validate`]), refuses it at once when the queue is full, when its identity
//! is over its rate or already holds its share of the queue (RESOURCE_EXHAUSTED), or when its
//! `grpc-timeout` is shorter than a batch takes (DEADLINE_EXCEEDED), and otherwise queues it for
//! the [`batcher`], which fills batches round-robin over identities and answers through a
//! oneshot channel. The transport is TLS (mutual TLS with a client CA) when configured.

pub mod auth;
pub mod batcher;
pub mod config;
pub mod convert;
pub mod metrics;

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use arc_swap::ArcSwap;
use hint_proto::v1 as pb;
use hint_proto::{PlannerRpc, PlannerServer};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status, Streaming};

pub use config::{DeviceChoice, Ensemble, Precision, ServerConfig, TlsFiles};

use auth::{Credentials, Identity, QueueShares, RateLimits, Scope};

use batcher::{BatchStats, Job};
use hint_engine::eval::Evaluator;
use hint_engine::eval::blocks::BlockEvaluator;
use hint_engine::eval::device::Device;
use hint_engine::eval::gpu::GpuContext;
use hint_engine::models::{LoadError, PlanModels};
use hint_engine::planner::PlannerKind;

/// Models and the evaluators that serve them; swapped whole on reload.
pub struct Served {
    /// The repository, packed.
    pub models: PlanModels,
    /// The evaluator for its perception model.
    pub evaluator: Arc<dyn Evaluator>,
    /// The evaluator of the robots planned in blocks ([`hint_engine::eval::blocks`]): their
    /// dynamics on `evaluator`, their paths judged by the repository's long perception model.
    /// `None` when the repository plans no robot so.
    pub blocks: Option<Arc<dyn Evaluator>>,
    /// Its views, and which of them judge each robot ([`Ensemble::views_for`]).
    pub ensemble: Ensemble,
}

impl Served {
    /// The evaluator's backend name as `robot`'s plans read it: with the views that judge them
    /// (`cpu+mirror`; `cpu+mirror+zoom` for the lagged car under `tuned`), and for plans made
    /// `in_blocks` how many (`cpu+mirror, 2 x 10 steps`).
    pub fn backend_for(&self, robot: &str, in_blocks: bool) -> String {
        let views = self
            .ensemble
            .views()
            .backend_judging(&self.evaluator.backend(), self.ensemble.views_for(robot));
        match self.models.robots.get(robot).and_then(|r| r.blocks.as_ref()) {
            Some(b) if in_blocks && self.blocks.is_some() => {
                format!("{views}, {} x {} steps", b.rollout.blocks(), b.trained.horizon)
            }
            _ => views,
        }
    }

    /// The evaluators of `models` on `device`.
    ///
    /// # Errors
    /// A robot planned in blocks that do not span the long perception model's horizon.
    pub fn new(models: PlanModels, device: &Device) -> Result<Self, String> {
        let evaluator = device.evaluator(models.perception.clone());
        let robots = models.block_robots();
        let blocks = match &models.long_perception {
            Some((_, long)) if !robots.is_empty() => {
                let long = device.evaluator(long.clone());
                let b = BlockEvaluator::new(evaluator.clone(), long, robots)?;
                Some(Arc::new(b) as Arc<dyn Evaluator>)
            }
            _ => None,
        };
        Ok(Self { models, evaluator, blocks, ensemble: device.ensemble })
    }

    /// The evaluator of plans made in blocks or not.
    pub fn evaluator_for(&self, in_blocks: bool) -> &Arc<dyn Evaluator> {
        match &self.blocks {
            Some(b) if in_blocks => b,
            _ => &self.evaluator,
        }
    }

    /// The version of the perception model that judges plans made in blocks or not.
    pub fn perception_version_for(&self, in_blocks: bool) -> &str {
        match &self.models.long_perception {
            Some((m, _)) if in_blocks => &m.version,
            _ => &self.models.perception_manifest.version,
        }
    }
}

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

fn read_pem(what: &str, path: &std::path::Path) -> Result<Vec<u8>, ServerError> {
    let pem = std::fs::read(path)
        .map_err(|e| ServerError::Config(format!("{what} {}: {e}", path.display())))?;
    if !pem.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(ServerError::Config(format!("{what} {}: not a PEM file", path.display())));
    }
    Ok(pem)
}

fn server_tls(
    config: &ServerConfig,
) -> Result<Option<tonic::transport::ServerTlsConfig>, ServerError> {
    use tonic::transport::{Certificate, Identity as TlsIdentity, ServerTlsConfig};
    let Some(files) = &config.tls else { return Ok(None) };
    let cert = read_pem("--tls-cert", &files.cert)?;
    let key = read_pem("--tls-key", &files.key)?;
    let mut tls = ServerTlsConfig::new().identity(TlsIdentity::from_pem(cert, key));
    if let Some(ca) = &files.client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read_pem("--client-ca", ca)?));
    }
    // Building it once here turns a certificate that does not match its key into a start-up
    // error naming the files, not a failure on the first connection.
    tonic::transport::Server::builder().tls_config(tls.clone()).map_err(|e| {
        ServerError::Config(format!(
            "TLS with --tls-cert {} and --tls-key {}: {e}",
            files.cert.display(),
            files.key.display()
        ))
    })?;
    Ok(Some(tls))
}

fn load(config: &ServerConfig, device: &Device) -> Result<Served, ServerError> {
    let models = PlanModels::load(&config.models)?;
    let served = Served::new(models, device)
        .map_err(|e| ServerError::Config(format!("{}: {e}", config.models.display())))?;
    metrics::evaluator(&served.evaluator.backend(), device.precision.name());
    Ok(served)
}

/// A loaded server, ready to [`Server::run`].
pub struct Server {
    config: ServerConfig,
    shared: Arc<Shared>,
    tls: Option<tonic::transport::ServerTlsConfig>,
    rx: Mutex<Option<std::sync::mpsc::Receiver<Job>>>,
}

/// State the handlers share.
struct Shared {
    config: ServerConfig,
    device: Device,
    served: Arc<ArcSwap<Served>>,
    credentials: ArcSwap<Credentials>,
    shares: Arc<QueueShares>,
    rates: RateLimits,
    queue: Mutex<Option<SyncSender<Job>>>,
    stats: Arc<BatchStats>,
    reload_lock: tokio::sync::Mutex<()>,
}

/// Reloads the models of a running server (SIGHUP does the same).
#[derive(Clone)]
pub struct ServerHandle {
    shared: Arc<Shared>,
}

impl ServerHandle {
    /// Loads the repository again and swaps it in; in-flight requests finish on the models they
    /// started with.
    ///
    /// # Errors
    /// The load error; the old models keep serving.
    pub async fn reload(&self) -> Result<pb::ReloadResponse, ServerError> {
        self.shared.reload().await
    }

    /// The GPU serving plans, if one does (tests lose it on purpose).
    pub fn gpu(&self) -> Option<Arc<GpuContext>> {
        self.shared.device.gpu.clone()
    }

    /// Requests admitted to the planning queue since the server started (refused ones do not
    /// count).
    pub fn admitted(&self) -> u64 {
        self.shared.stats.admitted.load(Ordering::Relaxed)
    }

    /// What the server expects a batch to take (its running mean of batch compute), the time
    /// deadlines are checked against; zero before the first batch.
    pub fn typical_batch(&self) -> Duration {
        Duration::from_micros(self.shared.stats.compute_us.load(Ordering::Relaxed))
    }

    /// The backend serving plans now (`cpu`, or `gpu: <adapter>`).
    pub fn backend(&self) -> String {
        self.shared.served.load().evaluator.backend()
    }
}

impl Shared {
    async fn reload(&self) -> Result<pb::ReloadResponse, ServerError> {
        let _one_at_a_time = self.reload_lock.lock().await;
        let config = self.config.clone();
        let device = self.device.clone();
        let served = tokio::task::spawn_blocking(move || {
            let credentials = load_credentials(&config)?;
            Ok::<_, ServerError>((load(&config, &device)?, credentials))
        })
        .await
        .map_err(|e| ServerError::Config(format!("reload task failed: {e}")))?;
        match served {
            Ok((s, credentials)) => {
                self.credentials.store(Arc::new(credentials));
                let reply = pb::ReloadResponse {
                    perception_version: s.models.perception_manifest.version.clone(),
                    robots: s.models.robots.keys().cloned().collect(),
                };
                self.served.store(Arc::new(s));
                tracing::info!(perception = %reply.perception_version, robots = ?reply.robots, "models reloaded");
                Ok(reply)
            }
            Err(e) => {
                tracing::warn!("reload refused, the old models keep serving: {e}");
                Err(e)
            }
        }
    }

    /// Checks a request's credentials against `scope`.
    fn authorize<T>(&self, request: &Request<T>, scope: Scope) -> Result<Identity, Status> {
        self.credentials
            .load()
            .authorize(request.metadata(), scope, request.remote_addr())
            .inspect_err(|s| {
                metrics::rejected(if s.code() == tonic::Code::Unauthenticated {
                    "unauthenticated"
                } else {
                    "permission_denied"
                });
            })
    }

    /// Validates, admits and waits for one request of `identity`.
    async fn plan(
        &self,
        identity: &Identity,
        req: pb::PlanRequest,
        timeout: Option<Duration>,
    ) -> Result<pb::PlanResponse, Status> {
        let reply = self.plan_inner(identity, req, timeout).await;
        metrics::request(
            &identity.name,
            reply.as_ref().map_or_else(Status::code, |_| tonic::Code::Ok),
        );
        reply
    }

    async fn plan_inner(
        &self,
        identity: &Identity,
        req: pb::PlanRequest,
        timeout: Option<Duration>,
    ) -> Result<pb::PlanResponse, Status> {
        let admitted = Instant::now();
        let served = self.served.load_full();
        let request = convert::validate(req, &served, &self.config).inspect_err(|s| {
            metrics::rejected(if s.code() == tonic::Code::NotFound {
                "not_found"
            } else {
                "invalid"
            });
        })?;
        let span = tracing::info_span!("plan", robot = %request.robot.robot, request_id = %request.request_id);
        let _enter = span.enter();
        // A deadline that cannot be met is refused without running (a margin before the
        // transport's own timeout fires).
        let deadline = timeout.map(|t| admitted + t.saturating_sub(Duration::from_micros(500)));
        if let Some(t) = timeout {
            let typical = Duration::from_micros(self.stats.compute_us.load(Ordering::Relaxed));
            if t < typical {
                metrics::rejected("deadline");
                return Err(Status::deadline_exceeded(format!(
                    "the deadline ({} µs) is shorter than a plan takes here (~{} µs)",
                    t.as_micros(),
                    typical.as_micros()
                )));
            }
        }
        let rate = self.config.max_rate_per_identity;
        if rate > 0.0 && !self.rates.try_take(&identity.key, rate) {
            metrics::rejected("identity_rate");
            return Err(Status::resource_exhausted(format!(
                "'{}' asks for more than {rate} plans per second (--max-rate-per-identity)",
                identity.name
            )));
        }
        // This identity's share of the queue, held until the answer (or the caller) is gone.
        let max_own = self.config.max_queued_per_identity;
        let Some(_share) = self.shares.try_take(&identity.key, max_own) else {
            metrics::rejected("identity_overload");
            return Err(Status::resource_exhausted(format!(
                "'{}' already has {max_own} requests waiting (--max-queued-per-identity); \
                 wait for their answers",
                identity.name
            )));
        };
        let (tx, rx) = oneshot::channel();
        let job = Job { request, deadline, admitted, owner: identity.key.clone(), reply: tx };
        {
            let queue = self.queue.lock().map_err(|_| Status::internal("queue lock poisoned"))?;
            let Some(queue) = queue.as_ref() else {
                return Err(Status::unavailable("the server is shutting down"));
            };
            // The batcher drains the channel into its fair queue, so the channel alone does not
            // bound what waits: count it.
            let waiting = self.stats.waiting.fetch_add(1, Ordering::Relaxed);
            let sent = if waiting >= self.config.max_queue {
                Err(TrySendError::Full(job))
            } else {
                queue.try_send(job)
            };
            if sent.is_err() {
                self.stats.waiting.fetch_sub(1, Ordering::Relaxed);
            }
            match sent {
                Ok(()) => {
                    self.stats.admitted.fetch_add(1, Ordering::Relaxed);
                }
                Err(TrySendError::Full(_)) => {
                    metrics::rejected("overload");
                    return Err(Status::resource_exhausted(format!(
                        "the planning queue is full ({} requests); try again shortly",
                        self.config.max_queue
                    )));
                }
                Err(TrySendError::Disconnected(_)) => {
                    return Err(Status::unavailable("the planner is not running"));
                }
            }
        }
        drop(_enter);
        match rx.await {
            Ok(r) => r,
            Err(_) => Err(Status::internal("the planner dropped the request")),
        }
    }
}

impl Server {
    /// Loads the models and checks the settings.
    ///
    /// # Errors
    /// [`ServerError`] naming the model file or setting that is wrong.
    pub fn new(config: ServerConfig) -> Result<Self, ServerError> {
        if !(config.max_rate_per_identity.is_finite() && config.max_rate_per_identity >= 0.0) {
            return Err(ServerError::Config("max_rate_per_identity must be 0 or more".into()));
        }
        if config.max_batch == 0
            || config.max_queue == 0
            || config.max_queued_per_identity == 0
            || config.max_samples == 0
            || config.max_iterations == 0
        {
            return Err(ServerError::Config(
                "max_batch, max_queue, max_queued_per_identity, max_samples and max_iterations \
                 must be at least 1"
                    .into(),
            ));
        }
        let device = Device::open_with(config.device, config.precision)
            .map_err(ServerError::Config)?
            .with_ensemble(config.ensemble);
        tracing::info!(evaluator = %device.reason, "device chosen");
        let served = load(&config, &device)?;
        let credentials = load_credentials(&config)?;
        let tls = server_tls(&config)?;
        metrics::handle();
        let (tx, rx) = sync_channel(config.max_queue);
        let shared = Arc::new(Shared {
            config: config.clone(),
            device,
            served: Arc::new(ArcSwap::from_pointee(served)),
            credentials: ArcSwap::from_pointee(credentials),
            shares: Arc::new(QueueShares::default()),
            rates: RateLimits::default(),
            queue: Mutex::new(Some(tx)),
            stats: Arc::new(BatchStats::default()),
            reload_lock: tokio::sync::Mutex::new(()),
        });
        Ok(Self { config, shared, tls, rx: Mutex::new(Some(rx)) })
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

    /// Serves on `listener` (and `GET /metrics` on `metrics`, if given) until `shutdown`
    /// completes; then stops accepting, finishes every admitted request and returns.
    ///
    /// # Errors
    /// [`ServerError`] if serving fails.
    pub async fn run(
        self,
        listener: TcpListener,
        metrics_listener: Option<TcpListener>,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServerError> {
        self.run_with(
            Listeners { grpc: listener, metrics: metrics_listener, health: None },
            shutdown,
        )
        .await
    }

    /// [`Server::run`] with every listener: the service (TLS when configured), metrics, and a
    /// plaintext port serving gRPC health alone (for orchestrators' probes, which cannot do
    /// TLS; it answers nothing else).
    ///
    /// # Errors
    /// [`ServerError`] if serving fails.
    pub async fn run_with(
        self,
        listeners: Listeners,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServerError> {
        let rx = self
            .rx
            .lock()
            .ok()
            .and_then(|mut r| r.take())
            .ok_or_else(|| ServerError::Config("server already ran".into()))?;
        let shared = self.shared.clone();
        let batcher = {
            let stats = shared.stats.clone();
            let (max_batch, delay, gap) =
                (self.config.max_batch, self.config.max_queue_delay, self.config.batch_gap);
            std::thread::Builder::new()
                .name("hint-batcher".into())
                .spawn(move || batcher::run(rx, max_batch, delay, gap, stats))?
        };
        let (health_reporter, health) = tonic_health::server::health_reporter();
        health_reporter.set_serving::<PlannerServer<PlannerService>>().await;
        // Both reflection versions: grpcurl speaks v1, grpcio-reflection, grpcui and older
        // grpcurl v1alpha.
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(hint_proto::FILE_DESCRIPTOR_SET)
            .build_v1()?;
        let reflection_alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(hint_proto::FILE_DESCRIPTOR_SET)
            .build_v1alpha()?;
        let limit = self.config.max_message_bytes;
        let planner = PlannerServer::new(PlannerService { shared: shared.clone() })
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit);
        let metrics_task = match listeners.metrics {
            Some(l) => {
                let app = axum::Router::new()
                    .route("/metrics", axum::routing::get(|| async { metrics::handle().render() }));
                Some(tokio::spawn(async move { axum::serve(l, app).await }))
            }
            None => None,
        };
        let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            shutdown.await;
            let _ = stop_tx.send(true);
        });
        let health_task = listeners.health.map(|l| {
            let health = health.clone();
            let mut stop = stop_rx.clone();
            tokio::spawn(async move {
                tonic::transport::Server::builder()
                    .add_service(health)
                    .serve_with_incoming_shutdown(TcpIncoming::from(l), async move {
                        let _ = stop.wait_for(|s| *s).await;
                    })
                    .await
            })
        });
        let mut builder = tonic::transport::Server::builder();
        match &self.tls {
            Some(tls) => builder = builder.tls_config(tls.clone())?,
            None => tracing::warn!(
                "serving plaintext: anyone on the network can read and forge plans; give \
                 --tls-cert and --tls-key"
            ),
        }
        if shared.credentials.load().is_empty() {
            tracing::warn!(
                "no credentials file (--tokens): anyone who reaches the port may plan; Reload \
                 over gRPC is refused (SIGHUP reloads)"
            );
        }
        let result = builder
            .add_service(health)
            .add_service(reflection)
            .add_service(reflection_alpha)
            .add_service(planner)
            .serve_with_incoming_shutdown(
                TcpIncoming::from(listeners.grpc).with_nodelay(Some(true)),
                async {
                    let _ = stop_rx.wait_for(|s| *s).await;
                    health_reporter.set_not_serving::<PlannerServer<PlannerService>>().await;
                    tracing::info!(
                        "shutting down: no new connections; finishing admitted requests"
                    );
                },
            )
            .await;
        // Every handler has returned: close the queue; the batcher answers what is left and ends.
        if let Ok(mut q) = shared.queue.lock() {
            q.take();
        }
        let _ = tokio::task::spawn_blocking(move || batcher.join()).await;
        if let Some(t) = metrics_task {
            t.abort();
        }
        if let Some(t) = health_task {
            let _ = t.await;
        }
        result?;
        Ok(())
    }
}

/// The sockets [`Server::run_with`] serves.
pub struct Listeners {
    /// The planning service (and health, reflection).
    pub grpc: TcpListener,
    /// `GET /metrics`.
    pub metrics: Option<TcpListener>,
    /// Plaintext gRPC health only.
    pub health: Option<TcpListener>,
}

/// The `hint.planner.v1.Planner` implementation.
struct PlannerService {
    shared: Arc<Shared>,
}

fn timeout_of<T>(req: &Request<T>) -> Option<Duration> {
    req.metadata()
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(convert::parse_grpc_timeout)
}

type PlanStreamOut = Pin<Box<dyn Stream<Item = Result<pb::PlanResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PlannerRpc for PlannerService {
    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResponse>, Status> {
        let identity = self.shared.authorize(&request, Scope::Plan)?;
        let timeout = timeout_of(&request);
        self.shared.plan(&identity, request.into_inner(), timeout).await.map(Response::new)
    }

    type PlanStreamStream = PlanStreamOut;

    async fn plan_stream(
        &self,
        request: Request<Streaming<pb::PlanRequest>>,
    ) -> Result<Response<Self::PlanStreamStream>, Status> {
        let identity = self.shared.authorize(&request, Scope::Plan)?;
        let mut incoming = request.into_inner();
        let (tx, rx) = mpsc::channel(4);
        let shared = self.shared.clone();
        tokio::spawn(async move {
            while let Some(next) = incoming.next().await {
                let reply = match next {
                    Ok(req) => shared.plan(&identity, req, None).await,
                    Err(status) => Err(status),
                };
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn list_robots(
        &self,
        request: Request<pb::ListRobotsRequest>,
    ) -> Result<Response<pb::ListRobotsResponse>, Status> {
        self.shared.authorize(&request, Scope::Plan)?;
        let s = self.shared.served.load();
        let m = &s.models;
        let p = &m.perception_manifest;
        let c = &self.shared.config;
        Ok(Response::new(pb::ListRobotsResponse {
            perception: Some(pb::PerceptionInfo {
                name: p.name.clone(),
                version: p.version.clone(),
                horizon: m.perception.horizon as u32,
                image_height: m.perception.image_hw[0] as u32,
                image_width: m.perception.image_hw[1] as u32,
                image_channels: 3,
                stack_previous: m.perception.in_channels == 6,
            }),
            robots: m
                .robots
                .values()
                .map(|r| pb::RobotInfo {
                    robot: r.robot.clone(),
                    version: r.manifest.version.clone(),
                    horizon: r.horizon(PlannerKind::HintMppi) as u32,
                    dt: r.manifest.dt.unwrap_or(0.0),
                    action_names: r.manifest.action_names.clone(),
                    action_low: r.dynamics.action_low.clone(),
                    action_high: r.dynamics.action_high.clone(),
                    state_names: r.manifest.state_names.clone(),
                    backend: s.backend_for(&r.robot, r.in_blocks(PlannerKind::HintMppi)),
                    turning: r.dynamics.turning.to_vec(),
                })
                .collect(),
            limits: Some(pb::Limits {
                max_samples: c.max_samples as u32,
                max_iterations: c.max_iterations as u32,
                max_batch: c.max_batch as u32,
                max_message_bytes: c.max_message_bytes as u32,
            }),
            backend: s.evaluator.backend(),
        }))
    }

    async fn reload(
        &self,
        request: Request<pb::ReloadRequest>,
    ) -> Result<Response<pb::ReloadResponse>, Status> {
        let who = self.shared.authorize(&request, Scope::Admin)?;
        tracing::info!(identity = %who.name, "reload requested over gRPC");
        self.shared.reload().await.map(Response::new).map_err(|e| {
            Status::failed_precondition(format!("reload refused, the old models keep serving: {e}"))
        })
    }
}

/// A server running on a task of the current runtime (tests, benchmarks, embedding programs).
pub struct LocalServer {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Reloads it.
    pub handle: ServerHandle,
    tls: bool,
    stop: oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), ServerError>>,
}

impl LocalServer {
    /// `http://ADDR`, or `https://localhost:PORT` when it serves TLS (certificates name
    /// hosts, not loopback addresses), for clients.
    pub fn url(&self) -> String {
        if self.tls {
            format!("https://localhost:{}", self.addr.port())
        } else {
            format!("http://{}", self.addr)
        }
    }

    /// Shuts it down gracefully (admitted requests finish) and waits until it has stopped.
    ///
    /// # Errors
    /// What [`Server::run`] returned.
    pub async fn stop(self) -> Result<(), ServerError> {
        let _ = self.stop.send(());
        self.task.await.map_err(|e| ServerError::Config(format!("server task failed: {e}")))?
    }
}

impl Server {
    /// Binds `addr` (port 0 picks a free port) and runs the server on a task until
    /// [`LocalServer::stop`].
    ///
    /// # Errors
    /// The bind error.
    pub async fn spawn(self, addr: SocketAddr) -> Result<LocalServer, ServerError> {
        let listener = TcpListener::bind(addr).await?;
        let addr = listener.local_addr()?;
        let handle = self.handle();
        let tls = self.tls.is_some();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(self.run(listener, None, async {
            let _ = stopped.await;
        }));
        Ok(LocalServer { addr, handle, tls, stop, task })
    }
}
