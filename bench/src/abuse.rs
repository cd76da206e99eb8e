//! Hostile clients against a running `hint-server`: the attacks of `hint-bench abuse` (an
//! operator's check of a deployment) and of the hostile-client suite (`tests/tests/hostile.rs`,
//! which adds the cases that need control of the server: shutdown, revocation, reload).
//!
//! Each attack is built on raw HTTP/2 (the `h2` crate, plain or over rustls) where a well-behaved
//! client cannot make the frames, and on `hint-client` otherwise; each returns an [`Outcome`]:
//! whether the server held, and the figure it measured. Every one is bounded in time.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use hint_client::{Client, ClientConfig, ClientError, TlsOptions, image, pb};
use prost::Message;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite};
use tokio::net::TcpStream;

/// The server under test.
#[derive(Clone, Debug)]
pub struct Target {
    /// `http://HOST:PORT` or `https://HOST:PORT`.
    pub url: String,
    /// CA of an `https://` server.
    pub ca: Option<PathBuf>,
    /// A `plan`-scope token, when the server has credentials.
    pub token: Option<String>,
    /// A second identity's token (the heavy neighbour), when the server has credentials.
    pub other_token: Option<String>,
    /// The robot to plan for.
    pub robot: String,
    /// The server's handshake timeout (how long the connection attacks wait), seconds.
    pub handshake_timeout_s: f64,
}

/// One attack's result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Outcome {
    /// What was tried.
    pub attack: &'static str,
    /// Whether the server held.
    pub held: bool,
    /// What was measured.
    pub figure: String,
}

impl Outcome {
    fn new(attack: &'static str, held: bool, figure: impl Into<String>) -> Self {
        Self { attack, held, figure: figure.into() }
    }
}

/// Host and port of a URL.
fn authority(url: &str) -> anyhow::Result<(String, u16)> {
    let uri: http::Uri = url.parse()?;
    let host = uri.host().ok_or_else(|| anyhow::anyhow!("{url}: no host"))?.to_string();
    let https = uri.scheme_str() == Some("https");
    Ok((host.clone(), uri.port_u16().unwrap_or(if https { 443 } else { 80 })))
}

/// A byte stream to the server: TCP, or TLS over it for `https://`.
pub trait Io: AsyncRead + AsyncWrite + Unpin + Send + 'static {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send + 'static> Io for T {}

/// Opens a connection, TLS (ALPN h2) for an `https://` target.
///
/// # Errors
/// Connecting or the handshake failed.
pub async fn connect(target: &Target) -> anyhow::Result<Box<dyn Io>> {
    let (host, port) = authority(&target.url)?;
    let tcp = TcpStream::connect((host.as_str(), port)).await?;
    tcp.set_nodelay(true)?;
    if !target.url.starts_with("https://") {
        return Ok(Box::new(tcp));
    }
    use tokio_rustls::rustls;
    use tokio_rustls::rustls::pki_types::pem::PemObject;
    let ca = target.ca.as_ref().ok_or_else(|| anyhow::anyhow!("an https:// target needs --ca"))?;
    let mut roots = rustls::RootCertStore::empty();
    let pem = std::fs::read(ca)?;
    for cert in rustls::pki_types::CertificateDer::pem_slice_iter(&pem) {
        roots.add(cert?)?;
    }
    // ring, the provider tonic's `tls-ring` serves with (the project builds no other).
    #[allow(
        deprecated,
        reason = "ring's provider is the one in the tree; its deprecation note is about post-quantum key exchange"
    )]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()?
        .with_root_certificates(roots)
        .with_no_client_auth();
    config.alpn_protocols = vec![b"h2".to_vec()];
    let name = rustls::pki_types::ServerName::try_from(host)?;
    let tls = tokio_rustls::TlsConnector::from(Arc::new(config)).connect(name, tcp).await?;
    Ok(Box::new(tls))
}

/// An HTTP/2 connection, driven on a task.
///
/// # Errors
/// The handshake failed.
pub async fn h2_client(target: &Target) -> anyhow::Result<h2::client::SendRequest<Bytes>> {
    let io = connect(target).await?;
    let (send, conn) = h2::client::handshake(io).await?;
    tokio::spawn(async move {
        let _ = conn.await;
    });
    Ok(send)
}

/// A gRPC message frame: uncompressed, length-prefixed.
pub fn grpc_frame(m: &impl Message) -> Bytes {
    let body = m.encode_to_vec();
    let mut out = Vec::with_capacity(5 + body.len());
    out.push(0);
    out.extend_from_slice(&(body.len() as u32).to_be_bytes());
    out.extend_from_slice(&body);
    Bytes::from(out)
}

/// A gRPC POST of `method` with `headers` on top of the usual ones.
pub fn grpc_request(target: &Target, method: &str, headers: &[(&str, &str)]) -> http::Request<()> {
    let (host, port) = authority(&target.url).unwrap_or(("localhost".into(), 0));
    let scheme = if target.url.starts_with("https://") { "https" } else { "http" };
    let mut b = http::Request::post(format!("{scheme}://{host}:{port}{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    if let Some(t) = &target.token {
        b = b.header("authorization", format!("Bearer {t}"));
    }
    for (k, v) in headers {
        b = b.header(*k, *v);
    }
    b.body(()).expect("a valid request")
}

/// Sends one unary gRPC call on `send` and returns its `grpc-status` (headers or trailers),
/// or why none came.
///
/// # Errors
/// The stream was reset or the connection failed before a status arrived.
pub async fn unary_status(
    send: &mut h2::client::SendRequest<Bytes>,
    req: http::Request<()>,
    body: Bytes,
) -> anyhow::Result<String> {
    let mut send = send.clone().ready().await?;
    let (response, mut stream) = send.send_request(req, false)?;
    stream.send_data(body, true)?;
    let response = response.await?;
    if let Some(s) = response.headers().get("grpc-status") {
        return Ok(s.to_str().unwrap_or("?").to_string());
    }
    let mut body = response.into_body();
    while let Some(chunk) = body.data().await {
        let chunk = chunk?;
        let _ = body.flow_control().release_capacity(chunk.len());
    }
    let trailers = body.trailers().await?;
    Ok(trailers
        .and_then(|t| t.get("grpc-status").and_then(|s| s.to_str().ok()).map(String::from))
        .unwrap_or_else(|| "none".into()))
}

/// A plan request for `target`'s robot from a patterned image.
pub fn plan_request(target: &Target, samples: u32) -> pb::PlanRequest {
    pb::PlanRequest {
        robot: target.robot.clone(),
        image: Some(image((0..hint_sim::IMAGE_BYTES).map(|i| (i * 7 % 251) as u8).collect())),
        goal: Some(pb::Goal { x: 1.0, y: 5.0, radius: 1.0 }),
        mppi: Some(pb::MppiParams { samples, ..Default::default() }),
        ..Default::default()
    }
}

/// A `hint-client` for `target`, with `token` and a deadline of `timeout`.
///
/// # Errors
/// It cannot connect.
pub async fn client(
    target: &Target,
    token: Option<&String>,
    timeout: Duration,
) -> Result<Client, ClientError> {
    let tls =
        target.ca.as_ref().map(|ca| TlsOptions { ca: ca.clone(), identity: None, domain: None });
    let config = ClientConfig {
        timeout,
        attempts: 1,
        tls,
        token: token.cloned(),
        ..ClientConfig::default()
    };
    Client::connect(&target.url, config).await
}

/// The state of a robot the server plans for: zeros of its state's length (from ListRobots).
async fn robot_state(c: &mut Client, robot: &str) -> Vec<f32> {
    match c.list_robots().await {
        Ok(info) => info
            .robots
            .iter()
            .find(|r| r.robot == robot)
            .map(|r| vec![0.0; r.state_names.len()])
            .unwrap_or_default(),
        Err(_) => Vec::new(),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Half-open connections: `n` TCP connections that send nothing. Held when the server closes
/// every one within its handshake timeout (plus a second).
pub async fn half_open(target: &Target, n: usize) -> Outcome {
    let (host, port) = match authority(&target.url) {
        Ok(a) => a,
        Err(e) => return Outcome::new("half-open connections", false, e.to_string()),
    };
    let wait = Duration::from_secs_f64(target.handshake_timeout_s + 1.0);
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..n {
        let (host, port) = (host.clone(), port);
        tasks.push(tokio::spawn(async move {
            let mut tcp = TcpStream::connect((host.as_str(), port)).await.ok()?;
            let mut buf = [0u8; 256];
            // The server may send its own preface first; it has closed the connection when a
            // read gives 0 bytes (or an error) before the wait is over.
            let closed = tokio::time::timeout(wait, async {
                loop {
                    match tcp.read(&mut buf).await {
                        Ok(0) | Err(_) => return,
                        Ok(_) => {}
                    }
                }
            })
            .await;
            closed.ok().map(|()| t0.elapsed())
        }));
    }
    let mut closed = Vec::new();
    for t in tasks {
        if let Ok(Some(d)) = t.await {
            closed.push(d.as_secs_f64());
        }
    }
    let held = closed.len() == n;
    Outcome::new(
        "half-open connections",
        held,
        format!(
            "{} of {n} closed by the server, the last after {:.1} s",
            closed.len(),
            closed.iter().cloned().fold(0.0, f64::max)
        ),
    )
}

/// A connection that completes its handshake (TLS for `https://`, HTTP/2's preface and
/// SETTINGS) and then sends nothing. Held when the server closes it within its handshake
/// timeout (plus a second).
pub async fn silent_after_handshake(target: &Target) -> Outcome {
    let what = "handshake, then silence";
    let t0 = Instant::now();
    let send = match h2_client(target).await {
        Ok(s) => s,
        Err(e) => return Outcome::new(what, false, format!("handshake failed: {e}")),
    };
    let wait = Duration::from_secs_f64(target.handshake_timeout_s + 1.0);
    let mut ready = send.clone();
    // `ready` fails once the connection is gone; poll it until then.
    let closed = tokio::time::timeout(wait, async {
        loop {
            if std::future::poll_fn(|cx| ready.poll_ready(cx)).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await
    .is_ok();
    Outcome::new(
        what,
        closed,
        if closed {
            format!("closed by the server after {:.1} s", t0.elapsed().as_secs_f64())
        } else {
            format!("still open after {:.1} s", wait.as_secs_f64())
        },
    )
}

/// SETTINGS_MAX_CONCURRENT_STREAMS: held when the server advertises a limit.
pub async fn max_concurrent_streams(target: &Target) -> Outcome {
    let what = "MAX_CONCURRENT_STREAMS advertised";
    let io = match connect(target).await {
        Ok(io) => io,
        Err(e) => return Outcome::new(what, false, e.to_string()),
    };
    let (mut send, conn) = match h2::client::handshake(io).await {
        Ok(x) => x,
        Err(e) => return Outcome::new(what, false, e.to_string()),
    };
    // The server's SETTINGS arrive with the first exchange: send one request to get them.
    let mut conn = Box::pin(conn);
    let probe = grpc_request(target, "/hint.planner.v1.Planner/ListRobots", &[]);
    let status = async {
        let _ = unary_status(&mut send, probe, grpc_frame(&pb::ListRobotsRequest {})).await;
    };
    tokio::select! {
        _ = status => {}
        _ = &mut conn => {}
        _ = tokio::time::sleep(Duration::from_secs(5)) => {}
    }
    let limit = conn.max_concurrent_send_streams();
    let held = limit <= 10_000;
    Outcome::new(what, held, format!("{limit}"))
}

/// A `grpc-timeout` of `99999999999999999H` on a valid Plan: held when a gRPC status comes
/// back (the handler once panicked on the deadline arithmetic and reset the stream).
pub async fn huge_grpc_timeout(target: &Target) -> Outcome {
    let what = "grpc-timeout 99999999999999999H";
    let mut send = match h2_client(target).await {
        Ok(s) => s,
        Err(e) => return Outcome::new(what, false, e.to_string()),
    };
    let req = grpc_request(
        target,
        "/hint.planner.v1.Planner/Plan",
        &[("grpc-timeout", "99999999999999999H")],
    );
    let mut plan = plan_request(target, 256);
    if let Ok(mut c) = client(target, target.token.as_ref(), Duration::from_secs(10)).await {
        plan.state = robot_state(&mut c, &target.robot).await;
    }
    match tokio::time::timeout(
        Duration::from_secs(20),
        unary_status(&mut send, req, grpc_frame(&plan)),
    )
    .await
    {
        Ok(Ok(status)) => Outcome::new(what, true, format!("answered, grpc-status {status}")),
        Ok(Err(e)) => Outcome::new(what, false, format!("no status: {e}")),
        Err(_) => Outcome::new(what, false, "no answer in 20 s"),
    }
}

/// A message twice the server's limit: held when the answer is RESOURCE_EXHAUSTED.
pub async fn oversized_message(target: &Target) -> Outcome {
    let what = "message over the size limit";
    let mut c = match client(target, target.token.as_ref(), Duration::from_secs(10)).await {
        Ok(c) => c,
        Err(e) => return Outcome::new(what, false, e.to_string()),
    };
    let limit = c
        .list_robots()
        .await
        .ok()
        .and_then(|i| i.limits.map(|l| l.max_message_bytes as usize))
        .unwrap_or(1 << 20);
    let req =
        pb::PlanRequest { image: Some(image(vec![0; 2 * limit])), ..plan_request(target, 256) };
    match c.plan(req).await {
        Err(ClientError::Status(s)) => Outcome::new(
            what,
            s.code() == tonic::Code::ResourceExhausted,
            format!("{:?} for {} bytes (limit {limit})", s.code(), 2 * limit),
        ),
        other => Outcome::new(what, false, format!("{:?}", other.map(|_| "planned"))),
    }
}

/// Reward weights of -3.4e38: held when refused INVALID_ARGUMENT naming the weight.
pub async fn extreme_weights(target: &Target) -> Outcome {
    let what = "reward weight -3.4e38";
    let mut c = match client(target, target.token.as_ref(), Duration::from_secs(10)).await {
        Ok(c) => c,
        Err(e) => return Outcome::new(what, false, e.to_string()),
    };
    let state = robot_state(&mut c, &target.robot).await;
    let req = pb::PlanRequest {
        state,
        weights: Some(pb::RewardWeights { collision: Some(-3.4e38), ..Default::default() }),
        ..plan_request(target, 256)
    };
    match c.plan(req).await {
        Err(ClientError::Status(s)) => Outcome::new(
            what,
            s.code() == tonic::Code::InvalidArgument && s.message().contains("weights.collision"),
            format!("{:?}: {}", s.code(), s.message()),
        ),
        Ok(r) => Outcome::new(what, false, format!("planned, score {}", r.score)),
        Err(e) => Outcome::new(what, false, e.to_string()),
    }
}

/// A 100 KB robot name: held when the error message stays short.
pub async fn long_name(target: &Target) -> Outcome {
    let what = "100 KB robot name";
    let mut c = match client(target, target.token.as_ref(), Duration::from_secs(10)).await {
        Ok(c) => c,
        Err(e) => return Outcome::new(what, false, e.to_string()),
    };
    let req = pb::PlanRequest { robot: "r".repeat(100_000), ..plan_request(target, 256) };
    match c.plan(req).await {
        Err(ClientError::Status(s)) => Outcome::new(
            what,
            s.message().len() < 1_000,
            format!("{:?}, a {}-byte message", s.code(), s.message().len()),
        ),
        other => Outcome::new(what, false, format!("{:?}", other.map(|_| "planned"))),
    }
}

/// Latency of `n` sequential plans of `samples` (ms, each), with `c`.
async fn latencies(c: &mut Client, req: &pb::PlanRequest, n: usize) -> (Vec<f64>, usize) {
    let (mut out, mut failed) = (Vec::new(), 0);
    for _ in 0..n {
        let t0 = Instant::now();
        match c.plan(req.clone()).await {
            Ok(_) => out.push(t0.elapsed().as_secs_f64() * 1e3),
            Err(_) => failed += 1,
        }
    }
    (out, failed)
}

/// What the two neighbour attacks start from: a legitimate robot's client (calls time out
/// after `legit_timeout`), its K = 1024 request and that request's unloaded median latency, the
/// state of its robot, and a client of the other identity (`other_timeout`).
struct Neighbours {
    legit: Client,
    small: pb::PlanRequest,
    unloaded: f64,
    state: Vec<f32>,
    other: Client,
}

async fn neighbours(
    target: &Target,
    legit_timeout: Duration,
    other_timeout: Duration,
) -> Result<Neighbours, String> {
    let mut legit =
        client(target, target.token.as_ref(), legit_timeout).await.map_err(|e| e.to_string())?;
    let state = robot_state(&mut legit, &target.robot).await;
    let small = pb::PlanRequest { state: state.clone(), ..plan_request(target, 1024) };
    let (base, _) = latencies(&mut legit, &small, 5).await;
    let token = target.other_token.as_ref().or(target.token.as_ref());
    let other = client(target, token, other_timeout).await.map_err(|e| e.to_string())?;
    Ok(Neighbours { legit, small, unloaded: median(base), state, other })
}

/// 40 requests sent and cancelled within a second by one identity, then a legitimate plan:
/// held when it is answered within 3x its unloaded latency (cancelled requests cost no plan).
pub async fn cancel_flood(target: &Target) -> Outcome {
    let what = "40 requests sent and cancelled";
    let Neighbours { mut legit, small, unloaded, state, other: flooder } =
        match neighbours(target, Duration::from_secs(10), Duration::from_millis(20)).await {
            Ok(n) => n,
            Err(e) => return Outcome::new(what, false, e),
        };
    let big = pb::PlanRequest { state, ..plan_request(target, 16_384) };
    let mut tasks = Vec::new();
    for _ in 0..40 {
        let (mut c, req) = (flooder.clone(), big.clone());
        // A 20 ms deadline: the client gives up (RST_STREAM) long before such a plan is done.
        tasks.push(tokio::spawn(async move { c.plan(req).await }));
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    for t in tasks {
        let _ = t.await;
    }
    let (after, failed) = latencies(&mut legit, &small, 5).await;
    let loaded = median(after);
    let held = failed == 0 && loaded <= 3.0 * unloaded;
    Outcome::new(
        what,
        held,
        format!(
            "a K=1024 plan after them: {loaded:.1} ms against {unloaded:.1} ms unloaded ({failed} failed)"
        ),
    )
}

/// Eight maximal requests from one identity beside a legitimate K = 1024 robot of another:
/// held when the robot's plans are answered, none refused, within 3x their unloaded latency.
pub async fn heavy_neighbour(target: &Target) -> Outcome {
    let what = "8 maximal requests beside a K=1024 robot";
    let Neighbours { mut legit, small, unloaded, state, other: heavy } =
        match neighbours(target, Duration::from_millis(200), Duration::from_secs(60)).await {
            Ok(n) => n,
            Err(e) => return Outcome::new(what, false, e),
        };
    // The largest request the server admits: its sample limit, iterations until it refuses
    // one over its per-request cost cap.
    let mut iterations = 8;
    let mut probe_client = heavy.clone();
    let max = loop {
        let req = pb::PlanRequest {
            state: state.clone(),
            mppi: Some(pb::MppiParams { samples: 16_384, iterations, ..Default::default() }),
            ..plan_request(target, 16_384)
        };
        let mut quick = probe_client.clone();
        let refused = match quick.plan(pb::PlanRequest { exact_samples: true, ..req.clone() }).await
        {
            Err(ClientError::Status(s)) => {
                s.code() == tonic::Code::ResourceExhausted && s.message().contains("cost")
            }
            _ => false,
        };
        if !refused || iterations == 1 {
            break req;
        }
        iterations /= 2;
    };
    probe_client = heavy.clone();
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let (mut c, req) = (probe_client.clone(), max.clone());
        tasks.push(tokio::spawn(async move { c.plan(req).await }));
    }
    tokio::time::sleep(Duration::from_millis(50)).await;
    let (during, failed) = latencies(&mut legit, &small, 10).await;
    for t in tasks {
        let _ = t.await;
    }
    let loaded = median(during);
    let held = failed == 0 && loaded <= 3.0 * unloaded;
    Outcome::new(
        what,
        held,
        format!(
            "K=1024 plans p50 {loaded:.1} ms beside them against {unloaded:.1} ms alone ({failed} of 10 failed; heavy: 16,384 samples x {iterations} iterations)"
        ),
    )
}

/// Every attack that needs no control of the server, in turn.
pub async fn run_all(target: &Target) -> Vec<Outcome> {
    vec![
        half_open(target, 20).await,
        silent_after_handshake(target).await,
        max_concurrent_streams(target).await,
        huge_grpc_timeout(target).await,
        oversized_message(target).await,
        extreme_weights(target).await,
        long_name(target).await,
        cancel_flood(target).await,
        heavy_neighbour(target).await,
    ]
}
