//! Server settings: where the models are, how requests are batched and what a request may ask.

use std::path::PathBuf;
use std::time::Duration;

pub use hint_engine::eval::cpu::Precision;
pub use hint_engine::eval::device::{DeviceChoice, Ensemble};

/// Settings of one server.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Model repository (`perception/`, `dynamics/<robot>/`, optionally `perception-long/`).
    pub models: PathBuf,
    /// Evaluator.
    pub device: DeviceChoice,
    /// The CPU evaluator's arithmetic (also the GPU's fallback).
    pub precision: Precision,
    /// Test-time ensemble of the perception model (default: each robot's tuned views).
    pub ensemble: Ensemble,
    /// Most requests evaluated in one pass (1 turns batching off).
    pub max_batch: usize,
    /// Longest a request waits for others to join its batch.
    pub max_queue_delay: Duration,
    /// A batch stops gathering once no request has arrived for this long, so that fewer robots
    /// than `max_batch` do not pay the whole `max_queue_delay`.
    pub batch_gap: Duration,
    /// Admitted requests waiting for a batch; more are refused with RESOURCE_EXHAUSTED.
    pub max_queue: usize,
    /// Most sampled sequences per round a request may ask for.
    pub max_samples: usize,
    /// Most MPPI iterations or CEM rounds a request may ask for.
    pub max_iterations: usize,
    /// Largest request or response message, bytes.
    pub max_message_bytes: usize,
    /// Serve TLS with these files; `None` serves plaintext (the binary asks for `--insecure`).
    pub tls: Option<TlsFiles>,
    /// Credentials file ([`crate::service::auth`]); `None`: planning open to anyone, Reload
    /// over gRPC refused. Re-read on every reload.
    pub tokens: Option<PathBuf>,
    /// Most requests one identity may hold in the queue (admitted, not yet answered); more
    /// are refused with RESOURCE_EXHAUSTED while other identities go on.
    pub max_queued_per_identity: usize,
    /// Most plans per second one identity may ask for on average (bursts of one second's
    /// worth); beyond that RESOURCE_EXHAUSTED before any compute. 0: no limit.
    pub max_rate_per_identity: f64,
    /// Most cost one request may have, in reference plans ([`super::admission`]); more is
    /// refused with RESOURCE_EXHAUSTED naming this limit.
    pub max_request_cost: f64,
    /// Most cost one identity may hold in the queue, reference plans (a single request may
    /// pass it, up to `max_request_cost`).
    pub max_queued_cost_per_identity: f64,
    /// Most cost waiting in the queues, reference plans.
    pub max_queue_cost: f64,
    /// Requests costing more than this many reference plans are planned in the bulk lane, at
    /// the lowest OS priority, so that they never delay ordinary plans.
    pub bulk_cost: f64,
    /// Fewest samples per round a request is planned with when the server is too loaded to
    /// plan its own by its deadline (degraded, and said so in the response); below it the
    /// request is answered DEADLINE_EXCEEDED.
    pub min_samples: usize,
    /// After SIGTERM, how long open streams and connections have to finish before the server
    /// cuts them and exits.
    pub drain_timeout: Duration,
    /// Connection limits ([`super::conn`]).
    pub connections: super::conn::Limits,
    /// Most concurrent streams per HTTP/2 connection (advertised in SETTINGS).
    pub max_concurrent_streams: u32,
    /// HTTP/2 keepalive: a PING this often on a connection, which must be answered within
    /// `keepalive_timeout` or the connection is closed (a peer that vanished).
    pub keepalive_interval: Duration,
    /// See `keepalive_interval`.
    pub keepalive_timeout: Duration,
    /// Plan-time capture (`--capture`): `None` keeps no record of plans.
    pub capture: Option<super::capture::CaptureConfig>,
    /// A candidate repository judged on the captured outcomes (`--shadow`; needs capture).
    pub shadow: Option<ShadowConfig>,
}

/// The shadow candidate (`--shadow REPO`).
#[derive(Clone, Debug)]
pub struct ShadowConfig {
    /// The candidate's model repository.
    pub repository: PathBuf,
    /// Share of judged steps whose captured request both models also plan, to compare first
    /// actions (each such step costs two plans at the lowest priority).
    pub plan_fraction: f64,
}

/// PEM files of the server's TLS identity.
#[derive(Clone, Debug)]
pub struct TlsFiles {
    /// Certificate chain.
    pub cert: PathBuf,
    /// Private key.
    pub key: PathBuf,
    /// CA whose certificates clients must present (mutual TLS); `None`: no client
    /// certificates asked for.
    pub client_ca: Option<PathBuf>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            models: hint_engine::models::default_repository(),
            device: DeviceChoice::Auto,
            precision: Precision::Auto,
            ensemble: Ensemble::Tuned,
            max_batch: 16,
            max_queue_delay: Duration::from_millis(2),
            batch_gap: Duration::from_micros(300),
            max_queue: 64,
            max_samples: 16_384,
            max_iterations: 8,
            max_message_bytes: 1 << 20,
            tls: None,
            tokens: None,
            max_queued_per_identity: 8,
            max_rate_per_identity: 0.0,
            max_request_cost: 17.0,
            max_queued_cost_per_identity: 16.0,
            max_queue_cost: 256.0,
            bulk_cost: 4.0,
            min_samples: 256,
            drain_timeout: Duration::from_secs(10),
            connections: super::conn::Limits {
                handshake_timeout: Duration::from_secs(10),
                idle_timeout: Duration::from_secs(300),
                max_connections: 1024,
            },
            max_concurrent_streams: 64,
            keepalive_interval: Duration::from_secs(30),
            keepalive_timeout: Duration::from_secs(10),
            capture: None,
            shadow: None,
        }
    }
}
