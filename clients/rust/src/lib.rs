//! `hint-client`: the thin client robots link. It connects to one `hint-server` or to several
//! replicas, over TLS (mutual TLS with a client certificate) with a bearer token when given,
//! sends plan requests with a deadline, and opens a plan stream for high-rate control. It
//! depends on the generated wire types only: no burn, no wgpu.
//!
//! **Replicas.** With several URLs, requests go round-robin over the replicas that are healthy:
//! each replica's gRPC health is watched (`grpc.health.v1.Health/Watch` on the planner service)
//! on its own connection, so a replica that stops or dies drops out within moments and comes back
//! when it serves again. A plan that fails with UNAVAILABLE (server stopping, connection lost, or the connection dropping under the request) is
//! retried at once on the next replica, and with exponential backoff once every replica has
//! failed, until the call's deadline. Plans are pure functions of the request, so retrying one
//! is always safe. (tonic's `balance_channel` balances too, but it cannot say which replica
//! failed a request, which retrying elsewhere needs.)
//!
//! **TLS.** An `https://` URL needs [`TlsOptions`] (the CA to trust); TLS options with an
//! `http://` URL are refused, because tonic would quietly connect in plaintext.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Code, Request, Status, Streaming};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

use hint_proto::PlannerClient;
pub use hint_proto::v1 as pb;

/// The service name replicas report health for.
const SERVICE: &str = "hint.planner.v1.Planner";

/// What went wrong talking to the server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The address is not a valid URL, or does not fit the TLS settings.
    #[error("bad server address '{0}': {1}")]
    Address(String, String),
    /// A TLS or token setting is unusable (names the file).
    #[error("{0}")]
    Config(String),
    /// Could not connect.
    #[error("cannot connect to {0}: {1}")]
    Connect(String, tonic::transport::Error),
    /// The server answered with an error status.
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] Status),
}

/// TLS settings: the CA that signed the server's certificate, and for mutual TLS the client's
/// own certificate and key (PEM files).
#[derive(Clone, Debug, Default)]
pub struct TlsOptions {
    /// CA certificate to trust.
    pub ca: PathBuf,
    /// Client certificate and key for mutual TLS.
    pub identity: Option<(PathBuf, PathBuf)>,
    /// Name to check the server's certificate against (default: the URL's host).
    pub domain: Option<String>,
}

/// Retry, deadline and security settings.
#[derive(Clone, Debug)]
pub struct ClientConfig {
    /// Deadline of a call, retries included (each attempt is sent the time left as
    /// `grpc-timeout`).
    pub timeout: Duration,
    /// Attempts in all for a request that fails with UNAVAILABLE (at least one per replica
    /// and one more).
    pub attempts: u32,
    /// Wait before retrying once every replica has failed; doubled each time.
    pub backoff: Duration,
    /// TLS (required for `https://` URLs).
    pub tls: Option<TlsOptions>,
    /// Bearer token sent as `authorization` metadata.
    pub token: Option<String>,
    /// Resolve each URL's host name now and make every address it resolves to a replica (a
    /// Kubernetes headless Service names all its pods this way); TLS still checks the
    /// certificate against the name. Resolved once, at connect.
    pub resolve_all: bool,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(1),
            attempts: 4,
            backoff: Duration::from_millis(50),
            tls: None,
            token: None,
            resolve_all: false,
        }
    }
}

struct Replica {
    url: String,
    planner: PlannerClient<Channel>,
    healthy: Arc<AtomicBool>,
    /// Wakes the replica's health watch to subscribe again after a plan failed there: a
    /// watch only reports changes, so without this a replica marked down by a failed plan
    /// while its watch still said SERVING would stay down.
    recheck: Arc<tokio::sync::Notify>,
}

/// Aborts the health watches when the last clone of a client goes.
struct Watches(Vec<tokio::task::JoinHandle<()>>);

impl Drop for Watches {
    fn drop(&mut self) {
        for w in &self.0 {
            w.abort();
        }
    }
}

/// A connection to one `hint-server` or to several replicas.
#[derive(Clone)]
pub struct Client {
    replicas: Arc<Vec<Replica>>,
    next: Arc<AtomicUsize>,
    /// Which replica issued the plan ids of each server process (the part of a plan id before
    /// its `-`): a report goes where its plan was made, since only that process knows it.
    origins: Arc<std::sync::Mutex<std::collections::HashMap<String, usize>>>,
    token: Option<MetadataValue<tonic::metadata::Ascii>>,
    config: ClientConfig,
    _watches: Arc<Watches>,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let urls: Vec<&str> = self.replicas.iter().map(|r| r.url.as_str()).collect();
        f.debug_struct("Client").field("replicas", &urls).finish_non_exhaustive()
    }
}

fn read(what: &str, path: &std::path::Path) -> Result<Vec<u8>, ClientError> {
    std::fs::read(path).map_err(|e| ClientError::Config(format!("{what} {}: {e}", path.display())))
}

/// `urls` with every host name replaced by each address it resolves to, paired with the name
/// (for TLS); names that resolve to one address stay as they are.
async fn resolve(urls: &[String]) -> Result<Vec<(String, Option<String>)>, ClientError> {
    let mut out = Vec::new();
    for url in urls {
        let uri: tonic::codegen::http::Uri =
            url.parse().map_err(|e| ClientError::Address(url.clone(), format!("{e}")))?;
        let (Some(scheme), Some(host)) = (uri.scheme_str(), uri.host()) else {
            return Err(ClientError::Address(url.clone(), "no scheme or host".into()));
        };
        let port = uri.port_u16().unwrap_or(if scheme == "https" { 443 } else { 80 });
        let mut addrs: Vec<std::net::SocketAddr> = tokio::net::lookup_host((host, port))
            .await
            .map_err(|e| ClientError::Address(url.clone(), format!("resolving {host}: {e}")))?
            .collect();
        addrs.sort();
        addrs.dedup();
        if addrs.len() <= 1 {
            out.push((url.clone(), None));
        } else {
            for a in addrs {
                out.push((format!("{scheme}://{a}"), Some(host.to_string())));
            }
        }
    }
    Ok(out)
}

fn endpoint(url: &str, config: &ClientConfig, name: Option<&str>) -> Result<Endpoint, ClientError> {
    let bad = |m: &str| ClientError::Address(url.into(), m.into());
    let https = url.starts_with("https://");
    if !https && !url.starts_with("http://") {
        return Err(bad("use http://HOST:PORT or https://HOST:PORT"));
    }
    let mut e = Endpoint::from_shared(url.to_string()).map_err(|e| bad(&e.to_string()))?;
    match (&config.tls, https) {
        (Some(_), false) => {
            return Err(bad(
                "TLS settings were given but the URL is http://, which would connect in \
                 plaintext; use https://",
            ));
        }
        (None, true) => {
            return Err(bad("an https:// URL needs the CA to trust (--ca)"));
        }
        (Some(t), true) => {
            let mut tls =
                ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read("--ca", &t.ca)?));
            if let Some((cert, key)) = &t.identity {
                tls = tls.identity(Identity::from_pem(read("--cert", cert)?, read("--key", key)?));
            }
            if let Some(d) = t.domain.as_deref().or(name) {
                tls = tls.domain_name(d.to_string());
            }
            e = e
                .tls_config(tls)
                .map_err(|e| ClientError::Config(format!("TLS for {url}: {e}")))?;
        }
        (None, false) => {}
    }
    Ok(e.connect_timeout(Duration::from_secs(5)).tcp_nodelay(true))
}

/// Watches one replica's health on its channel until aborted; `healthy` follows it. A watch
/// sends the current status first, then changes; `recheck` makes it subscribe again (and so
/// hear the current status) at once.
async fn watch(channel: Channel, healthy: Arc<AtomicBool>, recheck: Arc<tokio::sync::Notify>) {
    loop {
        let mut health = HealthClient::new(channel.clone());
        let req = HealthCheckRequest { service: SERVICE.into() };
        if let Ok(stream) = health.watch(req).await {
            let mut stream = stream.into_inner();
            loop {
                tokio::select! {
                    m = stream.message() => match m {
                        Ok(Some(m)) => healthy
                            .store(m.status == ServingStatus::Serving as i32, Ordering::Relaxed),
                        _ => break,
                    },
                    () = recheck.notified() => break,
                }
            }
        }
        if healthy.load(Ordering::Relaxed) && channel_ready(&channel).await {
            tokio::time::sleep(Duration::from_millis(50)).await;
        } else {
            healthy.store(false, Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}

/// Whether a health check on `channel` answers SERVING now.
async fn channel_ready(channel: &Channel) -> bool {
    let mut health = HealthClient::new(channel.clone());
    let mut req = Request::new(HealthCheckRequest { service: SERVICE.into() });
    req.set_timeout(Duration::from_secs(1));
    matches!(health.check(req).await, Ok(r) if r.get_ref().status == ServingStatus::Serving as i32)
}

/// UNAVAILABLE, or the connection failing under a request already sent (tonic reports that
/// as UNKNOWN "transport error", or as CANCELLED "operation was canceled" when the connection
/// went away before the request left its queue, or the server's stream was reset with CANCEL
/// as its process died): the replica went away, so another may answer. A caller's own
/// cancellation never comes back as a status (its future is dropped), so CANCELLED here is
/// always the replica's.
fn retryable(s: &Status) -> bool {
    matches!(s.code(), Code::Unavailable | Code::Cancelled)
        || (s.code() == Code::Unknown && s.message().starts_with("transport error"))
}

impl Client {
    /// Connects to `url` (e.g. `https://robots.example:50051`, or `http://127.0.0.1:50051`
    /// for a plaintext server).
    ///
    /// # Errors
    /// [`ClientError::Address`], [`ClientError::Config`] or [`ClientError::Connect`].
    pub async fn connect(url: &str, config: ClientConfig) -> Result<Self, ClientError> {
        Self::connect_many(&[url.to_string()], config).await
    }

    /// Connects to every replica of `urls`. One URL: the connection must succeed now. Several:
    /// at least one must; the others join when they come up.
    ///
    /// # Errors
    /// As [`Client::connect`]; [`ClientError::Connect`] of the first URL when none connects.
    pub async fn connect_many(urls: &[String], config: ClientConfig) -> Result<Self, ClientError> {
        if urls.is_empty() {
            return Err(ClientError::Address(String::new(), "no server URL given".into()));
        }
        let token = match &config.token {
            Some(t) => Some(format!("Bearer {}", t.trim()).parse().map_err(|_| {
                ClientError::Config("the token holds characters a header cannot carry".into())
            })?),
            None => None,
        };
        let targets: Vec<(String, Option<String>)> = if config.resolve_all {
            resolve(urls).await?
        } else {
            urls.iter().map(|u| (u.clone(), None)).collect()
        };
        let urls: Vec<String> = targets.iter().map(|(u, _)| u.clone()).collect();
        let mut replicas = Vec::new();
        let mut watches = Vec::new();
        let mut first_error = None;
        for (url, name) in &targets {
            let e = endpoint(url, &config, name.as_deref())?;
            let (channel, up) = match e.connect().await {
                Ok(c) => (c, true),
                Err(err) if urls.len() == 1 => return Err(ClientError::Connect(url.clone(), err)),
                Err(err) => {
                    first_error.get_or_insert(ClientError::Connect(url.clone(), err));
                    (e.connect_lazy(), false)
                }
            };
            let healthy = Arc::new(AtomicBool::new(up));
            let recheck = Arc::new(tokio::sync::Notify::new());
            if urls.len() > 1 {
                watches.push(tokio::spawn(watch(
                    channel.clone(),
                    healthy.clone(),
                    recheck.clone(),
                )));
            }
            let planner = PlannerClient::new(channel).max_decoding_message_size(16 << 20);
            replicas.push(Replica { url: url.clone(), planner, healthy, recheck });
        }
        if !replicas.iter().any(|r| r.healthy.load(Ordering::Relaxed))
            && let Some(e) = first_error
        {
            return Err(e);
        }
        Ok(Self {
            replicas: Arc::new(replicas),
            next: Arc::new(AtomicUsize::new(0)),
            origins: Arc::default(),
            token,
            config,
            _watches: Arc::new(Watches(watches)),
        })
    }

    /// The settings.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// How many replicas are healthy now (as their health watches last said).
    pub fn healthy_replicas(&self) -> usize {
        self.replicas.iter().filter(|r| r.healthy.load(Ordering::Relaxed)).count()
    }

    /// The next replica to try: round-robin over the healthy ones, over all when none is.
    fn pick(&self) -> usize {
        let n = self.replicas.len();
        let start = self.next.fetch_add(1, Ordering::Relaxed);
        (0..n)
            .map(|k| (start + k) % n)
            .find(|&i| self.replicas[i].healthy.load(Ordering::Relaxed))
            .unwrap_or(start % n)
    }

    fn request<T>(&self, msg: T, timeout: Duration) -> Request<T> {
        let mut req = Request::new(msg);
        req.set_timeout(timeout);
        if let Some(t) = &self.token {
            req.metadata_mut().insert("authorization", t.clone());
        }
        req
    }

    /// One plan within the configured deadline, retried on UNAVAILABLE (on another replica
    /// first).
    ///
    /// # Errors
    /// [`ClientError::Status`] with the server's status (the last one for UNAVAILABLE).
    pub async fn plan(
        &mut self,
        request: pb::PlanRequest,
    ) -> Result<pb::PlanResponse, ClientError> {
        let start = Instant::now();
        let n = self.replicas.len();
        let attempts = self.config.attempts.max(n as u32 + 1);
        let mut wait = self.config.backoff;
        let mut failed_in_row = 0;
        let mut attempt = 1;
        loop {
            let left = self.config.timeout.saturating_sub(start.elapsed());
            let i = self.pick();
            let replica = &self.replicas[i];
            let reply = replica.planner.clone().plan(self.request(request.clone(), left)).await;
            match reply {
                Ok(r) => {
                    let r = r.into_inner();
                    if n > 1
                        && let Some((process, _)) = r.plan_id.split_once('-')
                    {
                        let mut o = self.origins.lock().unwrap_or_else(|e| e.into_inner());
                        if o.len() < 1024 && !o.contains_key(process) {
                            o.insert(process.to_string(), i);
                        }
                    }
                    return Ok(r);
                }
                Err(s) if retryable(&s) && attempt < attempts => {
                    if n > 1 {
                        replica.healthy.store(false, Ordering::Relaxed);
                        replica.recheck.notify_one();
                    }
                    failed_in_row += 1;
                    if failed_in_row >= n {
                        // Every replica failed in turn: back off before the next round.
                        if start.elapsed() + wait >= self.config.timeout {
                            return Err(s.into());
                        }
                        tokio::time::sleep(wait).await;
                        wait *= 2;
                        failed_in_row = 0;
                    } else if start.elapsed() >= self.config.timeout {
                        return Err(s.into());
                    }
                    attempt += 1;
                }
                Err(s) => return Err(s.into()),
            }
        }
    }

    /// Which robots and perception model the server serves, and its limits.
    ///
    /// # Errors
    /// The server's status.
    pub async fn list_robots(&mut self) -> Result<pb::ListRobotsResponse, ClientError> {
        let i = self.pick();
        let req = self.request(pb::ListRobotsRequest {}, self.config.timeout);
        Ok(self.replicas[i].planner.clone().list_robots(req).await?.into_inner())
    }

    /// Asks the server (the first replica) to reload its model repository and credentials;
    /// needs a token with the `admin` scope.
    ///
    /// # Errors
    /// FAILED_PRECONDITION with the reason when the new repository is broken; UNAUTHENTICATED
    /// or PERMISSION_DENIED without an admin token.
    pub async fn reload(&mut self) -> Result<pb::ReloadResponse, ClientError> {
        let req =
            self.request(pb::ReloadRequest {}, self.config.timeout.max(Duration::from_secs(60)));
        Ok(self.replicas[0].planner.clone().reload(req).await?.into_inner())
    }

    /// The shadow evaluation's figures (the server's `--shadow` candidate against its served
    /// models, on the outcomes robots reported); needs an `admin` token. Asks the first replica.
    ///
    /// # Errors
    /// FAILED_PRECONDITION from a server without a shadow candidate.
    pub async fn shadow(&mut self) -> Result<pb::ShadowReport, ClientError> {
        let req = self.request(pb::ShadowRequest {}, self.config.timeout);
        Ok(self.replicas[0].planner.clone().shadow(req).await?.into_inner())
    }

    /// Promotes the shadow candidate (the first replica): it is loaded again, plans once per
    /// robot and is swapped in; needs an `admin` token.
    ///
    /// # Errors
    /// FAILED_PRECONDITION with the reason (no candidate, or it does not load or plan; the
    /// served models keep serving).
    pub async fn promote(&mut self) -> Result<pb::PromoteResponse, ClientError> {
        let req =
            self.request(pb::PromoteRequest {}, self.config.timeout.max(Duration::from_secs(60)));
        Ok(self.replicas[0].planner.clone().promote(req).await?.into_inner())
    }

    /// Opens a plan stream on one replica: send requests on the returned sender, read one
    /// response per request, in order, from the returned stream. A request that fails (invalid,
    /// refused under load, past its deadline) is answered in the stream with `error` set
    /// (`PlanError.code` is the gRPC status code) and the stream goes on; an error of the stream
    /// itself (credentials revoked, the server shutting down) ends it with that status.
    ///
    /// # Errors
    /// The server's status when the stream cannot be opened.
    pub async fn stream(
        &mut self,
    ) -> Result<(mpsc::Sender<pb::PlanRequest>, Streaming<pb::PlanResponse>), ClientError> {
        let (tx, rx) = mpsc::channel(4);
        let mut req = Request::new(ReceiverStream::new(rx));
        if let Some(t) = &self.token {
            req.metadata_mut().insert("authorization", t.clone());
        }
        let i = self.pick();
        let responses = self.replicas[i].planner.clone().plan_stream(req).await?.into_inner();
        Ok((tx, responses))
    }
}

impl Client {
    /// Opens outcome reporting: send each executed step with [`Reporter::send`] (it does not
    /// wait for the server), then [`Reporter::finish`] for the server's tally. Each report goes
    /// to the replica that made its plan, on a stream of its own opened at the first report.
    pub fn reporter(&self) -> Reporter {
        Reporter { client: self.clone(), streams: Vec::new() }
    }
}

/// A robot's outcome reports in flight ([`Client::reporter`]).
pub struct Reporter {
    client: Client,
    streams: Vec<ReportStream>,
}

/// One replica's report stream: the replica, where reports go, and the call's answer.
type ReportStream = (
    usize,
    mpsc::Sender<pb::StepReport>,
    tokio::task::JoinHandle<Result<pb::ReportSummary, Status>>,
);

impl Reporter {
    /// Queues one step's report: `plan_id` of the plan whose first action it executed, the
    /// action, the odometry pose change `[dx, dy, dyaw]` and whether it bumped.
    ///
    /// # Errors
    /// The stream's status when the server ended it (PERMISSION_DENIED for another robot's plan,
    /// FAILED_PRECONDITION from a server that does not capture).
    pub async fn send(&mut self, report: pb::StepReport) -> Result<(), ClientError> {
        let c = &self.client;
        let replica = match report.plan_id.split_once('-') {
            Some((process, _)) if c.replicas.len() > 1 => {
                let o = c.origins.lock().unwrap_or_else(|e| e.into_inner());
                o.get(process).copied().unwrap_or(0)
            }
            _ => 0,
        };
        let k = match self.streams.iter().position(|s| s.0 == replica) {
            Some(k) => k,
            None => {
                let (tx, rx) = mpsc::channel(256);
                let mut req = Request::new(ReceiverStream::new(rx));
                if let Some(t) = &c.token {
                    req.metadata_mut().insert("authorization", t.clone());
                }
                let mut planner = c.replicas[replica].planner.clone();
                let task = tokio::spawn(async move {
                    planner.report(req).await.map(tonic::Response::into_inner)
                });
                self.streams.push((replica, tx, task));
                self.streams.len() - 1
            }
        };
        if self.streams[k].1.send(report).await.is_err() {
            // The stream has ended: its status says why.
            let (_, _, task) = self.streams.swap_remove(k);
            return Err(match task.await {
                Ok(Err(s)) => s.into(),
                Ok(Ok(_)) => Status::aborted("the report stream ended early").into(),
                Err(e) => Status::internal(format!("report task: {e}")).into(),
            });
        }
        Ok(())
    }

    /// Closes the streams and adds up what the servers made of the reports.
    ///
    /// # Errors
    /// The first stream's error status.
    pub async fn finish(self) -> Result<pb::ReportSummary, ClientError> {
        let mut total = pb::ReportSummary::default();
        for (_, tx, task) in self.streams {
            drop(tx);
            let s = task.await.map_err(|e| Status::internal(format!("report task: {e}")))??;
            total.accepted += s.accepted;
            total.uncaptured += s.uncaptured;
            total.unknown += s.unknown;
            total.invalid += s.invalid;
        }
        Ok(total)
    }
}

/// Reads a token file (one line; surrounding white space ignored).
///
/// # Errors
/// [`ClientError::Config`] naming the file.
pub fn read_token(path: &std::path::Path) -> Result<String, ClientError> {
    let t = std::fs::read_to_string(path)
        .map_err(|e| ClientError::Config(format!("--token-file {}: {e}", path.display())))?;
    let t = t.trim().to_string();
    if t.is_empty() {
        return Err(ClientError::Config(format!("--token-file {}: empty", path.display())));
    }
    Ok(t)
}

/// An image message for `data` (`[54][96][3]` bytes).
pub fn image(data: Vec<u8>) -> pb::Image {
    pb::Image { height: 54, width: 96, channels: 3, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replica_going_away_is_retried_and_an_answer_is_not() {
        assert!(retryable(&Status::unavailable("connection refused")));
        assert!(retryable(&Status::unknown("transport error")));
        assert!(retryable(&Status::cancelled("operation was canceled")));
        assert!(!retryable(&Status::unknown("something else")));
        assert!(!retryable(&Status::invalid_argument("weights.collision")));
        assert!(!retryable(&Status::deadline_exceeded("the deadline cannot be met")));
        assert!(!retryable(&Status::resource_exhausted("max-request-cost")));
    }
}
