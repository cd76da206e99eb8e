//! Trust end to end: TLS and mutual TLS, tokens and scopes, the health-only port, both
//! reflection versions, per-identity queue shares, and a fleet that keeps driving while one of
//! three replicas dies and comes back.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use hint_client::{Client, ClientConfig, ClientError, TlsOptions, image, pb};
use hint_server::certs::{CertFiles, make};
use hint_server::service::auth::credentials_entry;
use hint_server::service::{DeviceChoice, Listeners, LocalServer, Server, ServerConfig, TlsFiles};
use tonic::Code;

static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const PLAN_TOKEN: &str = "robot-1-secret";
const ADMIN_TOKEN: &str = "ops-secret";
const FLOOD_TOKEN: &str = "flooder-secret";

/// Certificates (with a client certificate `robot-1`) and a credentials file.
fn secrets(dir: &Path) -> (CertFiles, PathBuf) {
    let hosts = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    let certs = make(&dir.join("certs"), &hosts, &["robot-1".into()], false).unwrap();
    let tokens = dir.join("tokens.toml");
    std::fs::write(
        &tokens,
        credentials_entry("robot-1", &["plan"], PLAN_TOKEN)
            + &credentials_entry("ops", &["plan", "admin"], ADMIN_TOKEN)
            + &credentials_entry("flooder", &["plan"], FLOOD_TOKEN),
    )
    .unwrap();
    (certs, tokens)
}

fn secure(certs: &CertFiles, tokens: &Path, mutual: bool) -> ServerConfig {
    ServerConfig {
        device: DeviceChoice::Cpu,
        tls: Some(TlsFiles {
            cert: certs.server_cert.clone(),
            key: certs.server_key.clone(),
            client_ca: mutual.then(|| certs.ca.clone()),
        }),
        tokens: Some(tokens.to_path_buf()),
        ..ServerConfig::default()
    }
}

async fn start(config: ServerConfig) -> LocalServer {
    Server::new(config).expect("server starts").spawn("127.0.0.1:0".parse().unwrap()).await.unwrap()
}

fn config(certs: Option<&CertFiles>, token: Option<&str>) -> ClientConfig {
    ClientConfig {
        timeout: Duration::from_secs(20),
        attempts: 1,
        tls: certs.map(|c| TlsOptions { ca: c.ca.clone(), ..TlsOptions::default() }),
        token: token.map(str::to_string),
        ..ClientConfig::default()
    }
}

fn request(seed: u64, samples: u32) -> pb::PlanRequest {
    pb::PlanRequest {
        robot: "car".into(),
        image: Some(image((0..54 * 96 * 3).map(|i| (i % 251) as u8).collect())),
        goal: Some(pb::Goal { x: -1.0, y: 5.0, radius: 0.0 }),
        mppi: Some(pb::MppiParams { samples, ..Default::default() }),
        seed,
        ..Default::default()
    }
}

fn status(r: Result<impl std::fmt::Debug, ClientError>) -> (Code, String) {
    match r {
        Err(ClientError::Status(s)) => (s.code(), s.message().to_string()),
        other => panic!("expected a status, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_tokens_fence_every_method() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (certs, tokens) = secrets(dir.path());
    let s = start(secure(&certs, &tokens, false)).await;
    let url = s.url();
    assert!(url.starts_with("https://"), "{url}");

    // A robot with its token plans and lists robots, but may not reload.
    let mut robot = Client::connect(&url, config(Some(&certs), Some(PLAN_TOKEN))).await.unwrap();
    assert!(!robot.plan(request(1, 256)).await.unwrap().first_action.is_empty());
    assert!(!robot.list_robots().await.unwrap().robots.is_empty());
    let (code, msg) = status(robot.reload().await);
    assert_eq!(code, Code::PermissionDenied, "{msg}");
    assert!(msg.contains("robot-1") && msg.contains("admin"), "{msg}");
    // The operator's token may.
    let mut ops = Client::connect(&url, config(Some(&certs), Some(ADMIN_TOKEN))).await.unwrap();
    ops.reload().await.expect("admin reloads");

    // No token, a wrong token: UNAUTHENTICATED on every method, the stream included.
    for token in [None, Some("robot-1-secreT")] {
        let mut c = Client::connect(&url, config(Some(&certs), token)).await.unwrap();
        assert_eq!(status(c.plan(request(1, 256)).await).0, Code::Unauthenticated);
        assert_eq!(status(c.list_robots().await).0, Code::Unauthenticated);
        assert_eq!(status(c.reload().await).0, Code::Unauthenticated);
        assert_eq!(status(c.stream().await.map(|_| ())).0, Code::Unauthenticated);
    }

    // TLS options with an http:// URL are refused instead of quietly going plaintext; an
    // https:// URL without a CA too.
    let http = url.replace("https://localhost", "http://127.0.0.1");
    let e = Client::connect(&http, config(Some(&certs), Some(PLAN_TOKEN))).await.unwrap_err();
    assert!(matches!(e, ClientError::Address(..)) && e.to_string().contains("plaintext"), "{e}");
    let e = Client::connect(&url, config(None, Some(PLAN_TOKEN))).await.unwrap_err();
    assert!(e.to_string().contains("--ca"), "{e}");

    // A plaintext client gets no answer from the TLS server.
    let plain = tonic::transport::Endpoint::from_shared(http.clone())
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .timeout(Duration::from_secs(2));
    let answered = match plain.connect().await {
        Ok(ch) => {
            hint_proto::PlannerClient::new(ch).list_robots(pb::ListRobotsRequest {}).await.is_ok()
        }
        Err(_) => false,
    };
    assert!(!answered, "a plaintext client must not be answered by a TLS server");

    // A client that trusts another CA refuses the server.
    let other = make(&dir.path().join("other"), &["localhost".into()], &[], false).unwrap();
    assert!(Client::connect(&url, config(Some(&other), Some(PLAN_TOKEN))).await.is_err());
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_needs_a_client_certificate_signed_by_the_ca() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (certs, tokens) = secrets(dir.path());
    let s = start(secure(&certs, &tokens, true)).await;
    let without = Client::connect(&s.url(), config(Some(&certs), Some(PLAN_TOKEN))).await;
    let refused = match without {
        Err(_) => true,
        Ok(mut c) => c.plan(request(1, 256)).await.is_err(),
    };
    assert!(refused, "no client certificate: no plans");
    let mut cfg = config(Some(&certs), Some(PLAN_TOKEN));
    let (_, cert, key) = certs.clients[0].clone();
    cfg.tls.as_mut().unwrap().identity = Some((cert, key));
    let mut c = Client::connect(&s.url(), cfg).await.unwrap();
    assert!(c.plan(request(1, 256)).await.is_ok());
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn credentials_reload_with_the_models_and_a_broken_file_keeps_the_old_ones() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (certs, tokens) = secrets(dir.path());
    let s = start(secure(&certs, &tokens, false)).await;
    let mut c = Client::connect(&s.url(), config(Some(&certs), Some("new-robot"))).await.unwrap();
    assert_eq!(status(c.plan(request(1, 256)).await).0, Code::Unauthenticated);
    let mut text = std::fs::read_to_string(&tokens).unwrap();
    text += &credentials_entry("new", &["plan"], "new-robot");
    std::fs::write(&tokens, &text).unwrap();
    s.handle.reload().await.expect("reload (what SIGHUP does)");
    assert!(c.plan(request(1, 256)).await.is_ok(), "the new token works after a reload");
    std::fs::write(&tokens, "[[identity]]\nname = 3\n").unwrap();
    let e = s.handle.reload().await.unwrap_err().to_string();
    assert!(e.contains("tokens.toml"), "{e}");
    assert!(c.plan(request(2, 256)).await.is_ok(), "the old credentials still hold");
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_port_serves_health_alone_and_reflection_speaks_v1alpha() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (certs, tokens) = secrets(dir.path());
    let server = Server::new(secure(&certs, &tokens, false)).unwrap();
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let health = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (grpc_port, health_addr) =
        (grpc.local_addr().unwrap().port(), health.local_addr().unwrap());
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(server.run_with(
        Listeners { grpc, metrics: None, health: Some(health) },
        async {
            let _ = stop_rx.await;
        },
    ));
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{health_addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    use tonic_health::pb::health_client::HealthClient;
    let h = HealthClient::new(channel.clone())
        .check(tonic_health::pb::HealthCheckRequest { service: "hint.planner.v1.Planner".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(h.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    let e = hint_proto::PlannerClient::new(channel).plan(request(1, 256)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented, "the health port plans for nobody: {e:?}");

    // v1alpha reflection over TLS.
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1alpha::{
        ServerReflectionRequest, server_reflection_request::MessageRequest,
        server_reflection_response::MessageResponse,
    };
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(std::fs::read(&certs.ca).unwrap()));
    let channel = tonic::transport::Endpoint::from_shared(format!("https://localhost:{grpc_port}"))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = ServerReflectionClient::new(channel)
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let msg = resp.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("{msg:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"hint.planner.v1.Planner".to_string()), "{names:?}");
    let _ = stop_tx.send(());
    task.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flooding_identity_is_capped_and_the_others_are_served() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (certs, tokens) = secrets(dir.path());
    let s = start(ServerConfig {
        max_queued_per_identity: 2,
        max_batch: 1,
        ..secure(&certs, &tokens, false)
    })
    .await;
    let flooder = Client::connect(&s.url(), config(Some(&certs), Some(FLOOD_TOKEN))).await.unwrap();
    // Twelve requests at once from one identity, each slow enough that they queue up.
    let floods: Vec<_> = (0..12)
        .map(|k| {
            let mut c = flooder.clone();
            tokio::spawn(async move { c.plan(request(k, 4096)).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let mut robot =
        Client::connect(&s.url(), config(Some(&certs), Some(PLAN_TOKEN))).await.unwrap();
    let mine = robot.plan(request(99, 256)).await;
    assert!(mine.is_ok(), "the well-behaved robot is served: {mine:?}");
    let mut exhausted = 0;
    let mut served = 0;
    for f in floods {
        match f.await.unwrap() {
            Ok(_) => served += 1,
            Err(ClientError::Status(st)) if st.code() == Code::ResourceExhausted => {
                assert!(st.message().contains("flooder"), "{}", st.message());
                exhausted += 1;
            }
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(served >= 2 && exhausted >= 1, "served {served}, refused {exhausted}");
    s.stop().await.unwrap();
}

/// A replica in its own runtime, so that killing it drops every task and connection at once,
/// as a dead process would.
struct Replica {
    port: u16,
    kill: Option<std::sync::mpsc::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Replica {
    fn start(port: u16) -> Self {
        let (kill, killed) = std::sync::mpsc::channel::<()>();
        let (ready_tx, ready) = std::sync::mpsc::channel::<u16>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .unwrap();
            rt.spawn(async move {
                let server = Server::new(ServerConfig {
                    device: DeviceChoice::Cpu,
                    ..ServerConfig::default()
                })
                .unwrap();
                // A restart binds the port its predecessor held; give the kernel a moment.
                let mut tries = 0;
                let l = loop {
                    match tokio::net::TcpListener::bind(("127.0.0.1", port)).await {
                        Ok(l) => break l,
                        Err(e) if tries < 50 => {
                            tries += 1;
                            tokio::time::sleep(Duration::from_millis(100)).await;
                            let _ = e;
                        }
                        Err(e) => panic!("binding 127.0.0.1:{port}: {e}"),
                    }
                };
                ready_tx.send(l.local_addr().unwrap().port()).unwrap();
                let _ = server.run(l, None, std::future::pending()).await;
            });
            let _ = killed.recv();
            rt.shutdown_background();
        });
        let port = ready.recv_timeout(Duration::from_secs(60)).expect("replica starts");
        Self { port, kill: Some(kill), thread: Some(thread) }
    }

    fn kill(&mut self) {
        if let Some(k) = self.kill.take() {
            let _ = k.send(());
        }
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        self.kill();
    }
}

/// How far a fleet run is.
struct Progress {
    plans: Arc<AtomicUsize>,
    robots_done: AtomicUsize,
    healthy_at_end: AtomicUsize,
}

impl Default for Progress {
    fn default() -> Self {
        Self {
            plans: Arc::default(),
            robots_done: AtomicUsize::new(0),
            healthy_at_end: AtomicUsize::new(usize::MAX),
        }
    }
}

impl Progress {
    /// Waits until `n` plans were answered; false if the fleet finished first.
    fn wait_plans(&self, n: usize, robots: usize) -> bool {
        while self.plans.load(Ordering::SeqCst) < n {
            if self.robots_done.load(Ordering::SeqCst) == robots {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        true
    }
}

const ROBOTS: usize = 4;

/// An episode's success and steps, or the plan error that ended it.
type EpisodeResult = Result<(bool, usize), String>;

/// Four cars drive two episodes each through the replicas; `during` runs beside them. Returns
/// the episodes and the fewest healthy replicas a robot's client saw at the end.
fn drive(urls: &[String], during: impl FnOnce(&Progress)) -> (Vec<EpisodeResult>, usize) {
    use hint_sim::closed_loop::{Scenario, run_episode};
    let scenarios =
        Scenario::fixed(hint_sim::EnvKind::Room, 2_000_000, hint_sim::RobotKind::Car, ROBOTS);
    let progress = Progress::default();
    std::thread::scope(|scope| {
        let robots: Vec<_> = scenarios
            .iter()
            .map(|s| {
                let (urls, progress) = (urls.to_vec(), &progress);
                scope.spawn(move || {
                    // One worker of its own, so that the planner's blocking calls from this
                    // thread are driven (a current-thread runtime's Handle cannot drive I/O).
                    let runtime = tokio::runtime::Builder::new_multi_thread()
                        .worker_threads(1)
                        .enable_all()
                        .build()
                        .unwrap();
                    let cfg = ClientConfig {
                        timeout: Duration::from_secs(10),
                        ..ClientConfig::default()
                    };
                    let client = runtime.block_on(Client::connect_many(&urls, cfg)).unwrap();
                    // The planner hint-robot drives its fleet with.
                    let mut planner = hint_robot::GrpcPlanner {
                        plans: progress.plans.clone(),
                        ..hint_robot::GrpcPlanner::new(client, runtime.handle().clone(), "car", 512)
                    };
                    let out: Vec<_> = (0..2)
                        .map(|e| run_episode(s, &mut planner, e).map(|ep| (ep.success, ep.steps)))
                        .collect();
                    progress.robots_done.fetch_add(1, Ordering::SeqCst);
                    // A replica that came back joins again: every health watch sees it.
                    let until = std::time::Instant::now() + Duration::from_secs(5);
                    // (The health watches are tasks of this thread's runtime: drive it.)
                    while planner.client.healthy_replicas() < urls.len()
                        && std::time::Instant::now() < until
                    {
                        runtime.block_on(async {
                            tokio::time::sleep(Duration::from_millis(20)).await
                        });
                    }
                    progress
                        .healthy_at_end
                        .fetch_min(planner.client.healthy_replicas(), Ordering::SeqCst);
                    out
                })
            })
            .collect();
        during(&progress);
        let episodes = robots.into_iter().flat_map(|r| r.join().unwrap()).collect();
        (episodes, progress.healthy_at_end.load(Ordering::SeqCst))
    })
}

#[test]
fn a_fleet_drives_on_while_a_replica_dies_and_returns() {
    let _serial = SERIAL.blocking_lock();
    let mut replicas: Vec<Replica> = (0..3).map(|_| Replica::start(0)).collect();
    let urls: Vec<String> =
        replicas.iter().map(|r| format!("http://127.0.0.1:{}", r.port)).collect();
    let (calm, _) = drive(&urls, |_| {});
    assert!(calm.iter().all(Result::is_ok), "{calm:?}");
    let total: usize = calm.iter().map(|r| r.as_ref().map_or(0, |(_, steps)| *steps)).sum();
    let port = replicas[1].port;
    let mut victim = Some(replicas.remove(1));
    let (mut killed_at, mut revived_at) = (None, None);
    let (stormy, healthy) = drive(&urls, |p| {
        if p.wait_plans(total / 5, ROBOTS) {
            victim.take().unwrap().kill();
            killed_at = Some(p.plans.load(Ordering::SeqCst));
        }
        if p.wait_plans(total / 2, ROBOTS) {
            replicas.push(Replica::start(port));
            revived_at = Some(p.plans.load(Ordering::SeqCst));
        }
    });
    eprintln!("{total} plans; replica killed after {killed_at:?}, back after {revived_at:?}");
    assert!(killed_at.is_some() && revived_at.is_some(), "the fleet finished before the storm");
    assert!(stormy.iter().all(Result::is_ok), "no episode lost a plan: {stormy:?}");
    assert_eq!(calm, stormy, "every episode drove exactly as without the failure");
    assert_eq!(healthy, 3, "the restarted replica is back in every robot's rotation");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rate_limit_refuses_the_excess_of_one_identity_only() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (certs, tokens) = secrets(dir.path());
    let s =
        start(ServerConfig { max_rate_per_identity: 3.0, ..secure(&certs, &tokens, false) }).await;
    let mut flooder =
        Client::connect(&s.url(), config(Some(&certs), Some(FLOOD_TOKEN))).await.unwrap();
    let mut refused = 0;
    for k in 0..8 {
        match flooder.plan(request(k, 64)).await {
            Ok(_) => {}
            Err(ClientError::Status(st)) if st.code() == Code::ResourceExhausted => {
                assert!(st.message().contains("flooder") && st.message().contains("per second"));
                refused += 1;
            }
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(refused >= 4, "a burst of 3 then refusals: {refused} of 8 refused");
    let mut robot =
        Client::connect(&s.url(), config(Some(&certs), Some(PLAN_TOKEN))).await.unwrap();
    assert!(robot.plan(request(1, 64)).await.is_ok(), "another identity is served");
    s.stop().await.unwrap();
}
