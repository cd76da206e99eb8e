//! The hostile-client suite: each finding of the outside test of the TLS + tokens server is one
//! case here, on loopback, bounded to a few seconds, against a server in this process (so that
//! the cases that need control of it, shutdown, revocation and reload, can be made). The
//! attacks themselves are `hint_bench::abuse`'s, which `hint-bench abuse` runs against a
//! deployment. No case may see a panic on a server thread (a hook counts them).

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use hint_bench::abuse::{self, Target};
use hint_client::{Client, ClientConfig, ClientError, image, pb};
use hint_server::service::conn::Limits;
use hint_server::service::{DeviceChoice, LocalServer, Precision, Server, ServerConfig, TlsFiles};
use tokio_stream::StreamExt;
use tonic::Code;

/// Panics on server threads (tokio workers, the batchers), counted from the first case on.
fn server_panics() -> &'static AtomicUsize {
    static PANICS: OnceLock<&'static AtomicUsize> = OnceLock::new();
    PANICS.get_or_init(|| {
        let count: &'static AtomicUsize = Box::leak(Box::new(AtomicUsize::new(0)));
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let name = std::thread::current().name().unwrap_or("").to_string();
            if name.starts_with("tokio-runtime-worker") || name.starts_with("hint-") {
                count.fetch_add(1, Ordering::SeqCst);
            }
            previous(info);
        }));
        count
    })
}

/// One case at a time: each starts its own server, and several at once would share the cores.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn config() -> ServerConfig {
    ServerConfig {
        device: DeviceChoice::Cpu,
        precision: Precision::Fp32,
        drain_timeout: Duration::from_secs(2),
        connections: Limits {
            handshake_timeout: Duration::from_secs(2),
            ..ServerConfig::default().connections
        },
        ..ServerConfig::default()
    }
}

async fn start(config: ServerConfig) -> LocalServer {
    server_panics();
    Server::new(config)
        .expect("the server loads")
        .spawn("127.0.0.1:0".parse().unwrap())
        .await
        .unwrap()
}

fn target(s: &LocalServer, token: Option<&str>) -> Target {
    Target {
        url: s.url(),
        ca: None,
        token: token.map(String::from),
        other_token: None,
        robot: "jackal".into(),
        handshake_timeout_s: 2.0,
    }
}

fn plan(samples: u32) -> pb::PlanRequest {
    pb::PlanRequest {
        robot: "jackal".into(),
        image: Some(image((0..54 * 96 * 3).map(|i| (i * 7 % 251) as u8).collect())),
        state: vec![0.0, 0.0],
        goal: Some(pb::Goal { x: 1.0, y: 5.0, radius: 1.0 }),
        mppi: Some(pb::MppiParams { samples, ..Default::default() }),
        ..Default::default()
    }
}

async fn client(url: &str, token: Option<&str>, timeout: Duration) -> Client {
    let config = ClientConfig {
        timeout,
        attempts: 1,
        token: token.map(String::from),
        ..ClientConfig::default()
    };
    Client::connect(url, config).await.expect("connects")
}

fn code<T>(r: Result<T, ClientError>) -> (Code, String) {
    match r {
        Ok(_) => (Code::Ok, String::new()),
        Err(ClientError::Status(s)) => (s.code(), s.message().to_string()),
        Err(e) => (Code::Unknown, e.to_string()),
    }
}

fn no_server_panic() {
    assert_eq!(server_panics().load(Ordering::SeqCst), 0, "a server thread panicked");
}

/// Stops `s` and returns how long it took, bounded (a server that never stops fails the case).
async fn stop_within(s: LocalServer, bound: Duration) -> Duration {
    let t0 = Instant::now();
    tokio::time::timeout(bound + Duration::from_secs(5), s.stop())
        .await
        .expect("the server stops")
        .expect("cleanly");
    t0.elapsed()
}

/// Finding 1: SIGTERM never finished while an idle connection, a half-open one, a PlanStream, a
/// health Watch or a reflection stream was open. Now the streams end with UNAVAILABLE at once
/// and the rest is cut at the drain deadline: the server is gone within it plus a second.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_every_stream_and_connection_within_the_drain_timeout() {
    let _serial = SERIAL.lock().await;
    // A long handshake timeout: the half-open connection must be cut by the drain, not by it.
    let drain = Duration::from_secs(2);
    let s = start(ServerConfig {
        connections: Limits { handshake_timeout: Duration::from_secs(60), ..config().connections },
        drain_timeout: drain,
        ..config()
    })
    .await;
    let t = target(&s, None);
    let _half_open = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    let _idle = abuse::h2_client(&t).await.unwrap();
    let mut c = client(&s.url(), None, Duration::from_secs(20)).await;
    let (tx, mut plans) = c.stream().await.unwrap();
    tx.send(plan(256)).await.unwrap();
    assert!(plans.message().await.unwrap().is_some());
    let channel =
        tonic::transport::Endpoint::from_shared(s.url()).unwrap().connect().await.unwrap();
    let mut watch = tonic_health::pb::health_client::HealthClient::new(channel.clone())
        .watch(tonic_health::pb::HealthCheckRequest { service: String::new() })
        .await
        .unwrap()
        .into_inner();
    assert!(watch.message().await.unwrap().is_some(), "the watch says SERVING first");
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    let (rtx, rrx) = tokio::sync::mpsc::channel(1);
    let mut reflection = ServerReflectionClient::new(channel)
        .server_reflection_info(tokio_stream::wrappers::ReceiverStream::new(rrx))
        .await
        .unwrap()
        .into_inner();
    // The reflection stream is open and idle (its request stream is kept open by `rtx`).
    let took = stop_within(s, drain).await;
    assert!(took <= drain + Duration::from_secs(1), "stopped in {took:?}, drain timeout {drain:?}");
    // The streams were ended, not left hanging.
    let ended = |r: Result<Option<_>, tonic::Status>| match r {
        Err(s) => s.code() == Code::Unavailable || s.code() == Code::Unknown,
        Ok(None) => true,
        Ok(Some(_)) => false,
    };
    let next_plan = plans.message().await;
    assert!(ended(next_plan.map(|m| m.map(|_| ()))), "the PlanStream ended");
    let mut watch_ended = false;
    while let Some(m) = watch.next().await {
        if m.is_err() {
            watch_ended = true;
            break;
        }
    }
    assert!(watch_ended || watch.message().await.is_err(), "the Watch ended");
    assert!(
        ended(reflection.message().await.map(|m| m.map(|_| ()))),
        "the reflection stream ended"
    );
    drop(rtx);
    no_server_panic();
}

/// Finding 1 on a TLS + tokens server: an unauthenticated reflection stream, and a TLS
/// connection that completes its handshake and sends nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_server_stops_despite_a_silent_handshake_and_an_anonymous_reflection_stream() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let certs = hint_server::certs::make(dir.path(), &["localhost".into()], &[], false).unwrap();
    let tokens = dir.path().join("tokens.toml");
    std::fs::write(
        &tokens,
        hint_server::service::auth::credentials_entry("robot", &["plan"], "t0k3n"),
    )
    .unwrap();
    let drain = Duration::from_secs(2);
    let s = start(ServerConfig {
        tls: Some(TlsFiles {
            cert: certs.server_cert.clone(),
            key: certs.server_key.clone(),
            client_ca: None,
        }),
        tokens: Some(tokens),
        connections: Limits { handshake_timeout: Duration::from_secs(60), ..config().connections },
        drain_timeout: drain,
        ..config()
    })
    .await;
    let t = Target { ca: Some(certs.ca.clone()), ..target(&s, None) };
    // TLS done, then nothing: not even HTTP/2's preface.
    let _silent = abuse::connect(&t).await.expect("the TLS handshake completes");
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(std::fs::read(&certs.ca).unwrap()));
    let channel = tonic::transport::Endpoint::from_shared(s.url())
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    let (_rtx, rrx) = tokio::sync::mpsc::channel(1);
    let _reflection = ServerReflectionClient::new(channel)
        .server_reflection_info(tokio_stream::wrappers::ReceiverStream::new(rrx))
        .await
        .unwrap();
    let took = stop_within(s, drain).await;
    assert!(took <= drain + Duration::from_secs(1), "stopped in {took:?}");
    no_server_panic();
}

/// Finding 2: cancelled requests were still computed. Now a request whose caller has gone is
/// dropped before it is planned.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelled_requests_cost_no_plan() {
    let _serial = SERIAL.lock().await;
    // One request per batch and one lane, so the long plan holds the planner while the others
    // wait and are cancelled.
    let s = start(ServerConfig {
        max_batch: 1,
        bulk_cost: 1000.0,
        max_request_cost: 1000.0,
        max_queued_cost_per_identity: 1000.0,
        max_samples: 65_536,
        ..config()
    })
    .await;
    let mut long = client(&s.url(), None, Duration::from_secs(30)).await;
    let mut slow = plan(16_384);
    // Long enough (about a second here alone: 65,536 samples x 8 iterations) that the quitters
    // below have all given up before it ends, even on a loaded machine.
    slow.mppi = Some(pb::MppiParams { samples: 65_536, iterations: 8, ..Default::default() });
    let running = tokio::spawn(async move { long.plan(slow).await });
    let waited = Instant::now();
    while s.handle.admitted() == 0 {
        assert!(waited.elapsed() < Duration::from_secs(20));
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    // Another connection (another identity without tokens) sends 8 requests and gives each up
    // after 30 ms, while the long plan runs.
    let quitter = client(&s.url(), None, Duration::from_millis(30)).await;
    let mut gone = Vec::new();
    for _ in 0..8 {
        let mut c = quitter.clone();
        gone.push(tokio::spawn(async move { c.plan(plan(16_384)).await }));
    }
    for g in gone {
        assert!(g.await.unwrap().is_err(), "the quitter gave up");
    }
    assert!(!running.is_finished(), "the long plan outlasts the quitters");
    let long_plan = running.await.unwrap().expect("the long plan is answered");
    // A quitter whose request the server had not yet taken in when it gave up was never admitted.
    let admitted_quitters = s.handle.admitted() - 1;
    // One more plan, so the batcher has passed the cancelled ones.
    client(&s.url(), None, Duration::from_secs(10)).await.plan(plan(256)).await.unwrap();
    assert_eq!(s.handle.planned(), 2, "only the long plan and the last were planned");
    assert_eq!(
        s.handle.cancelled(),
        admitted_quitters,
        "every quitter admitted was dropped unplanned"
    );
    assert!(admitted_quitters >= 1, "the case was exercised");
    // The lane's busy time holds at least the long plan's compute (what load reports as the
    // server's busy share).
    let t = long_plan.timings.expect("timings");
    let computed = Duration::from_micros(t.encode_us + t.rollout_us);
    assert!(s.handle.busy() >= computed, "busy {:?} < {computed:?}", s.handle.busy());
    let metrics = hint_server::service::metrics::handle().render();
    assert!(
        metrics
            .lines()
            .any(|l| l.starts_with("hint_lane_busy_microseconds_total{lane=\"interactive\"}")),
        "{metrics}"
    );
    s.stop().await.unwrap();
    no_server_panic();
}

/// Finding 3: admission counted requests, not cost; eight heavy requests of one identity held a
/// light robot's plan for seconds, and one heavy batch made the shared deadline estimate refuse
/// a normal deadline. Now heavy requests wait in the bulk lane, and the estimate is per unit of
/// cost.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_light_robot_is_neither_held_up_nor_refused_beside_a_heavy_identity() {
    let _serial = SERIAL.lock().await;
    let s = start(ServerConfig { max_queued_cost_per_identity: 1000.0, ..config() }).await;
    let heavy = client(&s.url(), None, Duration::from_secs(60)).await;
    let mut max = plan(16_384);
    // The largest request the defaults admit (16,384 samples x 2 iterations, two views: 16
    // reference plans).
    max.mppi = Some(pb::MppiParams { samples: 16_384, iterations: 2, ..Default::default() });
    let mut once = heavy.clone();
    once.plan(max.clone()).await.expect("one maximal request is admitted and planned");
    // A normal 200 ms deadline right after it is not refused by its cost.
    let mut light = client(&s.url(), None, Duration::from_millis(200)).await;
    light.plan(plan(1024)).await.expect("a normal deadline after a heavy batch");
    let finished = Arc::new(AtomicUsize::new(0));
    let mut heavies = Vec::new();
    for _ in 0..8 {
        let (mut c, req, finished) = (heavy.clone(), max.clone(), finished.clone());
        heavies.push(tokio::spawn(async move {
            let r = c.plan(req).await;
            finished.fetch_add(1, Ordering::SeqCst);
            r
        }));
    }
    tokio::time::sleep(Duration::from_millis(30)).await;
    for i in 0..5 {
        let r = light.plan(plan(1024)).await;
        assert!(r.is_ok(), "light plan {i} beside the heavy ones: {:?}", r.err());
    }
    assert!(
        finished.load(Ordering::SeqCst) < 8,
        "the light plans were answered before the heavy identity's backlog was done"
    );
    for h in heavies {
        h.await.unwrap().expect("the heavy requests are answered too");
    }
    // One over the per-request cost cap is refused, naming the cap.
    let mut over = max.clone();
    over.mppi = Some(pb::MppiParams { samples: 16_384, iterations: 8, ..Default::default() });
    let (got, msg) = code(light.plan(over).await);
    assert_eq!(got, Code::ResourceExhausted, "{msg}");
    assert!(msg.contains("--max-request-cost"), "{msg}");
    s.stop().await.unwrap();
    no_server_panic();
}

/// Finding 4: a revoked token kept planning on a PlanStream opened before the revocation, and a
/// broken repository kept a revoked token alive. Now credentials reload on their own and each
/// message is checked.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_token_is_refused_on_its_open_stream_with_the_repository_broken() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let repo = common::copy_repository(dir.path());
    let tokens = dir.path().join("tokens.toml");
    let entry = hint_server::service::auth::credentials_entry;
    let both = format!(
        "{}\n{}",
        entry("robot", &["plan"], "robot-token"),
        entry("ops", &["plan", "admin"], "ops-token")
    );
    std::fs::write(&tokens, &both).unwrap();
    let s = start(ServerConfig { models: repo.clone(), tokens: Some(tokens.clone()), ..config() })
        .await;
    let mut robot = client(&s.url(), Some("robot-token"), Duration::from_secs(20)).await;
    let (tx, mut plans) = robot.stream().await.unwrap();
    tx.send(plan(256)).await.unwrap();
    assert!(plans.message().await.unwrap().unwrap().error.is_none(), "planned before");
    // Revoke the robot's token and break the repository, then reload.
    std::fs::write(&tokens, entry("ops", &["plan", "admin"], "ops-token")).unwrap();
    let w = repo.join("dynamics/jackal/weights.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let refused = s.handle.reload().await.expect_err("the broken repository is refused");
    assert!(refused.to_string().contains("weights.safetensors"), "{refused}");
    // The open stream's next message is refused, and the stream ends.
    tx.send(plan(256)).await.unwrap();
    let (got, _) = match plans.message().await {
        Err(s) => (s.code(), s.message().to_string()),
        Ok(m) => panic!("the revoked stream went on: {m:?}"),
    };
    assert_eq!(got, Code::Unauthenticated);
    assert!(plans.message().await.map_or(true, |m| m.is_none()), "the stream ended");
    assert_eq!(code(robot.plan(plan(256)).await).0, Code::Unauthenticated, "and new calls");
    let mut ops = client(&s.url(), Some("ops-token"), Duration::from_secs(20)).await;
    ops.plan(plan(256)).await.expect("the kept identity plans on the old models");
    s.stop().await.unwrap();
    no_server_panic();
}

/// Finding 6: a model file of all-zero (finite) weights loaded and reported the old version.
/// Now the manifest's sha256 refuses it, naming the file, and the old models serve on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_weights_file_changed_without_its_manifest_is_refused_on_reload() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let repo = common::copy_repository(dir.path());
    let s = start(ServerConfig { models: repo.clone(), ..config() }).await;
    let path = repo.join("dynamics/jackal/weights.safetensors");
    let mut tensors = hint_format::weights::decode(&std::fs::read(&path).unwrap()).unwrap();
    tensors.values_mut().for_each(|t| t.data.fill(0.0));
    let zeros: Vec<_> = tensors.into_values().collect();
    std::fs::write(&path, hint_format::weights::encode(&zeros, Default::default())).unwrap();
    let e = s.handle.reload().await.expect_err("refused").to_string();
    assert!(e.contains("dynamics/jackal/weights.safetensors") && e.contains("sha256"), "{e}");
    let mut c = client(&s.url(), None, Duration::from_secs(20)).await;
    c.plan(plan(256)).await.expect("the old models serve on");
    s.stop().await.unwrap();
    no_server_panic();
}

/// Finding 5: a raw `grpc-timeout: 99999999999999999H` panicked the handler. Now durations are
/// clamped; this and other odd headers get a gRPC status, never a reset.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn odd_headers_get_a_status_and_no_panic() {
    let _serial = SERIAL.lock().await;
    let s = start(config()).await;
    let t = target(&s, None);
    let huge = abuse::huge_grpc_timeout(&t).await;
    assert!(huge.held, "{}", huge.figure);
    let mut send = abuse::h2_client(&t).await.unwrap();
    let body = abuse::grpc_frame(&plan(256));
    for headers in [
        vec![("grpc-timeout", "18446744073709551615n")],
        vec![("grpc-timeout", "1é")],
        vec![("grpc-timeout", "")],
        vec![("authorization", "Bearer \u{1}")],
        vec![("authorization", "Basic x")],
    ] {
        let headers: Vec<(&str, &str)> =
            headers.into_iter().filter(|(_, v)| http_value(v)).collect();
        let req = abuse::grpc_request(&t, "/hint.planner.v1.Planner/Plan", &headers);
        let status = abuse::unary_status(&mut send, req, body.clone()).await;
        assert!(status.is_ok(), "{headers:?}: {status:?}");
    }
    s.stop().await.unwrap();
    no_server_panic();
}

/// Whether `v` can be an HTTP header value at all (the client refuses the others itself).
fn http_value(v: &str) -> bool {
    http::HeaderValue::from_str(v).is_ok()
}

/// Finding 6: half-open connections stayed open, bounded only by the open-file limit; no
/// MAX_CONCURRENT_STREAMS was advertised. Now connections are closed after the handshake
/// timeout, capped in number, and the limit is advertised.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_connections_are_closed_and_capped_and_streams_limited() {
    let _serial = SERIAL.lock().await;
    let s = start(ServerConfig {
        connections: Limits { max_connections: 30, ..config().connections },
        ..config()
    })
    .await;
    let t = target(&s, None);
    let o = abuse::half_open(&t, 20).await;
    assert!(o.held, "{}", o.figure);
    let o = abuse::silent_after_handshake(&t).await;
    assert!(o.held, "{}", o.figure);
    let o = abuse::max_concurrent_streams(&t).await;
    assert!(o.held && o.figure == "64", "{}", o.figure);
    // The cap: 30 are held, the 31st is closed at once.
    let mut held = Vec::new();
    for _ in 0..30 {
        held.push(tokio::net::TcpStream::connect(s.addr).await.unwrap());
    }
    let waited = Instant::now();
    while s.handle.connections() < 30 {
        assert!(waited.elapsed() < Duration::from_secs(2), "30 accepted");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut extra = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    let mut buf = [0u8; 16];
    use tokio::io::AsyncReadExt;
    let n = tokio::time::timeout(Duration::from_secs(1), extra.read(&mut buf)).await;
    assert!(matches!(n, Ok(Ok(0)) | Ok(Err(_))), "the connection over the cap is closed: {n:?}");
    drop(held);
    s.stop().await.unwrap();
    no_server_panic();
}

/// Finding 6, the small ones: RESOURCE_EXHAUSTED for an oversized message, weights of -3.4e38
/// refused, a 100 KB name not echoed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_extreme_weights_and_long_names_are_refused_plainly() {
    let _serial = SERIAL.lock().await;
    let s = start(config()).await;
    let t = target(&s, None);
    for o in [
        abuse::oversized_message(&t).await,
        abuse::extreme_weights(&t).await,
        abuse::long_name(&t).await,
    ] {
        assert!(o.held, "{}: {}", o.attack, o.figure);
    }
    s.stop().await.unwrap();
    no_server_panic();
}

/// Finding 6: a PlanStream ended at its first error, even a transient rate-limit refusal. Now a
/// request's error is answered in the stream and the stream goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_goes_on_after_a_rate_limit_refusal() {
    let _serial = SERIAL.lock().await;
    let s = start(ServerConfig { max_rate_per_identity: 2.0, ..config() }).await;
    let mut c = client(&s.url(), None, Duration::from_secs(20)).await;
    let (tx, mut plans) = c.stream().await.unwrap();
    let mut refused = 0;
    for _ in 0..6 {
        tx.send(plan(256)).await.unwrap();
        let r = plans.message().await.unwrap().expect("an answer per request");
        if let Some(e) = r.error {
            assert_eq!(e.code, Code::ResourceExhausted as u32, "{}", e.message);
            refused += 1;
        }
    }
    assert!(refused > 0, "the burst was over the rate");
    tokio::time::sleep(Duration::from_millis(1100)).await;
    tx.send(plan(256)).await.unwrap();
    let r = plans.message().await.unwrap().expect("the stream went on");
    assert!(r.error.is_none() && !r.actions.is_empty());
    s.stop().await.unwrap();
    no_server_panic();
}

/// Finding 6: `/metrics` carries identity names and `deploy/` exposed it through the public
/// Service. Now the public Service carries gRPC alone.
#[test]
fn the_public_service_does_not_expose_metrics() {
    let yaml =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/kubernetes.yaml"))
            .unwrap();
    let public = yaml
        .split("\n---")
        .find(|doc| doc.contains("kind: Service") && doc.contains("name: hint-server\n"))
        .expect("the public Service");
    assert!(!public.contains("9100") && !public.contains("metrics"), "{public}");
}
