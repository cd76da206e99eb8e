//! The planning service end to end: a real server on port 0, real gRPC clients.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use hint_client::{Client, ClientConfig, image, pb};
use hint_server::service::{DeviceChoice, Ensemble, LocalServer, Precision, Server, ServerConfig};
use tonic::Code;

/// The tests of this file run one at a time: several time plans or load the machine, and
/// deadline decisions must not depend on what a neighbouring test is doing.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The settings every test but the GPU one starts from: the float32 CPU evaluator, whatever
/// adapters the machine has (`--device auto` would pick a real GPU where there is one, `auto`
/// precision bf16 where the CPU has it, and the timings and exact plan comparisons below are
/// about the float32 CPU evaluator).
fn cpu() -> ServerConfig {
    ServerConfig {
        device: DeviceChoice::Cpu,
        precision: Precision::Fp32,
        ..ServerConfig::default()
    }
}

async fn futures_results<T>(tasks: Vec<tokio::task::JoinHandle<T>>) -> Vec<T> {
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.unwrap());
    }
    out
}

async fn start(config: ServerConfig) -> LocalServer {
    let server = Server::new(config).expect("server loads the shipped models");
    server.spawn("127.0.0.1:0".parse().unwrap()).await.expect("binds a free port")
}

async fn client(url: &str) -> Client {
    Client::connect(
        url,
        ClientConfig { timeout: Duration::from_secs(20), ..ClientConfig::default() },
    )
    .await
    .expect("connects")
}

/// The server's gRPC health status for the planner service.
async fn health(url: &str) -> i32 {
    use tonic_health::pb::health_client::HealthClient;
    let channel =
        tonic::transport::Endpoint::from_shared(url.to_string()).unwrap().connect().await.unwrap();
    HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest { service: "hint.planner.v1.Planner".into() })
        .await
        .unwrap()
        .into_inner()
        .status
}

const SERVING: i32 = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;

fn frame(seed: u8) -> Vec<u8> {
    (0..54 * 96 * 3).map(|i| ((i * 31 + seed as usize * 7) % 256) as u8).collect()
}

/// A valid request for `robot` with few samples (fast tests).
fn request(robot: &str, state_dim: usize) -> pb::PlanRequest {
    pb::PlanRequest {
        robot: robot.into(),
        image: Some(image(frame(1))),
        state: vec![0.1; state_dim],
        goal: Some(pb::Goal { x: -1.0, y: 5.0, radius: 0.0 }),
        mppi: Some(pb::MppiParams { samples: 256, ..Default::default() }),
        seed: 3,
        request_id: format!("req-{robot}"),
        ..Default::default()
    }
}

fn code(r: Result<pb::PlanResponse, hint_client::ClientError>) -> (Code, String) {
    match r {
        Err(hint_client::ClientError::Status(s)) => (s.code(), s.message().to_string()),
        other => panic!("expected an error status, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_and_stream_round_trips() {
    let _serial = SERIAL.lock().await;
    let s = start(cpu()).await;
    let mut c = client(&s.url()).await;
    let info = c.list_robots().await.unwrap();
    assert!(info.robots.iter().any(|r| r.robot == "jackal-limited" && r.action_names.len() == 2));
    assert_eq!(info.perception.as_ref().unwrap().horizon, 10);
    let r = c.plan(request("jackal", 2)).await.unwrap();
    assert_eq!(
        (
            r.actions.len(),
            r.first_action.len(),
            r.pose_changes.len(),
            r.collision_probabilities.len()
        ),
        (20, 2, 30, 10)
    );
    assert_eq!(r.request_id, "req-jackal");
    // The served default, the tuned views, judge the jackal in the image as taken (perception
    // version 4, a distilled student), on whichever evaluator serves.
    assert!(r.backend == "cpu" || r.backend.starts_with("gpu: "), "{}", r.backend);
    assert!(!r.perception_version.is_empty() && !r.dynamics_version.is_empty());
    let t = r.timings.unwrap();
    assert!(t.total_us >= t.rollout_us && t.rollout_us > 0);

    // The limited Jackal is planned two horizons ahead (its serving profile's [horizon] blocks = 2), judged
    // by the repository's long perception model: 20 steps, said in its info and responses.
    let limited = info.robots.iter().find(|r| r.robot == "jackal-limited").unwrap();
    assert_eq!(limited.horizon, 20);
    assert!(limited.backend.ends_with(", 2 x 10 steps"), "{}", limited.backend);
    let jackal = info.robots.iter().find(|r| r.robot == "jackal").unwrap();
    assert_eq!((jackal.horizon, jackal.backend.contains("steps")), (10, false));
    // How tightly each robot turns, measured at load: the right-only car turns right only.
    let right_only = info.robots.iter().find(|r| r.robot == "car-right-only").unwrap();
    let [right, left] = right_only.turning[..] else { panic!("{:?}", right_only.turning) };
    assert!(right > 0.3 && left < 0.25 * right, "{:?}", right_only.turning);
    assert_eq!(jackal.turning.len(), 2);
    let long = c.plan(request("jackal-limited", 2)).await.unwrap();
    assert_eq!(
        (
            long.horizon,
            long.actions.len(),
            long.pose_changes.len(),
            long.collision_probabilities.len()
        ),
        (20, 40, 60, 20)
    );
    assert!(long.backend.ends_with(", 2 x 10 steps"), "{}", long.backend);
    let warm = c
        .plan(pb::PlanRequest { warm_start: long.actions.clone(), ..request("jackal-limited", 2) })
        .await
        .unwrap();
    assert_eq!(warm.actions.len(), 40);
    let (code_, msg) = code(
        c.plan(pb::PlanRequest { warm_start: r.actions.clone(), ..request("jackal-limited", 2) })
            .await,
    );
    assert_eq!(code_, Code::InvalidArgument);
    assert!(msg.contains("warm_start has 20 values") && msg.contains("= 40"), "{msg}");
    let (code_, msg) =
        code(c.plan(pb::PlanRequest { horizon: 10, ..request("jackal-limited", 2) }).await);
    assert_eq!(code_, Code::InvalidArgument);
    assert!(msg.contains("'jackal-limited' is planned 20 steps ahead by hint-mppi"), "{msg}");
    // The conventional hierarchy plans it one horizon ahead (RobotModel::in_blocks).
    let hierarchy = pb::PlanRequest {
        planner: pb::PlannerKind::Hierarchy as i32,
        ..request("jackal-limited", 2)
    };
    let h = c.plan(hierarchy).await.unwrap();
    assert_eq!((h.horizon, h.actions.len()), (10, 20));
    assert!(!h.backend.contains("steps"), "{}", h.backend);

    let (tx, mut responses) = c.stream().await.unwrap();
    let mut warm = r.actions.clone();
    for i in 0..3 {
        let mut req = request("jackal", 2);
        req.warm_start = warm.clone();
        req.request_id = format!("stream-{i}");
        tx.send(req).await.unwrap();
        let resp = responses.message().await.unwrap().expect("one response per request");
        assert_eq!(resp.request_id, format!("stream-{i}"));
        assert!(resp.error.is_none());
        warm = resp.actions;
    }
    // A request's own error comes back in the stream, and the stream goes on.
    let bad =
        pb::PlanRequest { robot: "tank".into(), request_id: "bad".into(), ..request("jackal", 2) };
    tx.send(bad).await.unwrap();
    let resp = responses.message().await.unwrap().expect("an answer to the bad request");
    let err = resp.error.expect("the request's error");
    assert_eq!((resp.request_id.as_str(), err.code), ("bad", Code::NotFound as u32));
    assert!(err.message.contains("tank"), "{}", err.message);
    tx.send(request("jackal", 2)).await.unwrap();
    let after = responses.message().await.unwrap().expect("the stream goes on");
    assert!(after.error.is_none() && !after.actions.is_empty());
    drop(tx);
    assert!(
        responses.message().await.unwrap().is_none(),
        "the stream ends when the robot stops sending"
    );
    s.stop().await.expect("server stops cleanly");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_answered_with_the_field_named() {
    let _serial = SERIAL.lock().await;
    let s = start(ServerConfig { max_message_bytes: 200_000, ..cpu() }).await;
    let mut c = client(&s.url()).await;
    let ok = request("jackal", 2);
    let cases: Vec<(pb::PlanRequest, Code, &str)> = vec![
        (
            pb::PlanRequest { image: Some(image(vec![0; 100])), ..ok.clone() },
            Code::InvalidArgument,
            "image.data has 100 bytes",
        ),
        (
            pb::PlanRequest {
                image: Some(pb::Image { height: 96, width: 54, channels: 3, data: frame(0) }),
                ..ok.clone()
            },
            Code::InvalidArgument,
            "image has shape 96x54x3",
        ),
        (pb::PlanRequest { image: None, ..ok.clone() }, Code::InvalidArgument, "image is missing"),
        (
            pb::PlanRequest { state: vec![f32::NAN, 0.0], ..ok.clone() },
            Code::InvalidArgument,
            "state[0] is not finite",
        ),
        (
            pb::PlanRequest { state: vec![0.0], ..ok.clone() },
            Code::InvalidArgument,
            "state has 1 values",
        ),
        (
            pb::PlanRequest {
                goal: Some(pb::Goal { x: f32::INFINITY, y: 0.0, radius: 0.0 }),
                ..ok.clone()
            },
            Code::InvalidArgument,
            "goal[0] is not finite",
        ),
        (pb::PlanRequest { goal: None, ..ok.clone() }, Code::InvalidArgument, "goal is missing"),
        (
            pb::PlanRequest { robot: String::new(), ..ok.clone() },
            Code::InvalidArgument,
            "robot is missing",
        ),
        (
            pb::PlanRequest { robot: "tank".into(), ..ok.clone() },
            Code::NotFound,
            "robot 'tank' is not served here",
        ),
        (
            pb::PlanRequest {
                mppi: Some(pb::MppiParams { samples: 100_000, ..Default::default() }),
                ..ok.clone()
            },
            Code::InvalidArgument,
            "mppi.samples 100000 is above the server's limit",
        ),
        (
            pb::PlanRequest {
                mppi: Some(pb::MppiParams {
                    samples: 64,
                    temperature: f32::NAN,
                    ..Default::default()
                }),
                ..ok.clone()
            },
            Code::InvalidArgument,
            "mppi.temperature",
        ),
        (
            pb::PlanRequest { horizon: 20, ..ok.clone() },
            Code::InvalidArgument,
            "horizon 20 is not served",
        ),
        (
            pb::PlanRequest { warm_start: vec![0.0; 7], ..ok.clone() },
            Code::InvalidArgument,
            "warm_start has 7 values",
        ),
        (pb::PlanRequest { planner: 42, ..ok.clone() }, Code::InvalidArgument, "planner 42"),
        (
            pb::PlanRequest {
                cem: Some(pb::CemParams { elites: 1, ..Default::default() }),
                planner: pb::PlannerKind::HintCem as i32,
                ..ok.clone()
            },
            Code::InvalidArgument,
            "cem.elites",
        ),
    ];
    for (req, want_code, want_msg) in cases {
        let (got, msg) = code(c.plan(req).await);
        assert_eq!(got, want_code, "{msg}");
        assert!(msg.contains(want_msg), "'{msg}' should say '{want_msg}'");
    }
    // Oversized: two 100 kB images' worth in one message.
    let big = pb::PlanRequest { image: Some(image(vec![0; 300_000])), ..ok.clone() };
    let (got, msg) = code(c.plan(big).await);
    assert!(matches!(got, Code::ResourceExhausted | Code::OutOfRange), "{got:?}: {msg}");
    // After all of that the server still plans.
    assert!(c.plan(ok).await.is_ok());
    s.stop().await.expect("server stops cleanly");
}

/// A request whose deadline is shorter than its samples take is planned in time with fewer
/// samples (degraded, and said so), or, when it asked for exactly its samples, refused at once
/// without running.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deadline_too_short_for_its_samples_degrades_the_plan_or_refuses_exact_samples() {
    let _serial = SERIAL.lock().await;
    let s = start(cpu()).await;
    let mut c = client(&s.url()).await;
    // A plan large enough to take at least 20 ms on this machine (doubling the samples until it
    // does); a deadline of a third of what it took is far below its cost and far above a
    // loopback round trip, so the server's refusal arrives before the client's own timer fires.
    let mut full = request("car", 0);
    let mut samples = 4096;
    let took = loop {
        full.mppi = Some(pb::MppiParams { samples, ..Default::default() });
        let t = c.plan(full.clone()).await.unwrap().timings.unwrap();
        let took = Duration::from_micros(t.encode_us + t.rollout_us);
        if took >= Duration::from_millis(20) || samples >= 16_384 {
            break took;
        }
        samples *= 2;
    };
    // The server's running mean of the compute per unit of cost settles on this plan's.
    for _ in 0..3 {
        c.plan(full.clone()).await.unwrap();
    }
    let mut hurried = Client::connect(
        &s.url(),
        ClientConfig { timeout: took / 3, attempts: 1, ..ClientConfig::default() },
    )
    .await
    .unwrap();
    let exact = pb::PlanRequest { exact_samples: true, ..full.clone() };
    let (got, msg) = code(hurried.plan(exact).await);
    assert_eq!(got, Code::DeadlineExceeded, "{msg}");
    assert!(
        msg.contains("shorter than this request takes") && msg.contains("exact_samples"),
        "refused by the server without running: {msg}"
    );
    // Answered at all means answered before the client's own deadline (it gives up at it).
    let r = hurried.plan(full).await.expect("planned in time with fewer samples");
    assert!(r.degraded, "the response says the plan was degraded");
    assert_eq!(r.requested_samples, samples);
    assert!((256..samples).contains(&r.round_samples), "{} of {samples}", r.round_samples);
    s.stop().await.expect("server stops cleanly");
}

/// A request queued behind a long plan, whose deadline would pass while its own batch runs, is
/// refused without running when it asked for exactly its samples (an overloaded server does not
/// spend its time on late answers), and planned with fewer samples in time otherwise.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_queued_request_that_would_finish_too_late_is_degraded_or_not_run() {
    let _serial = SERIAL.lock().await;
    // One lane and one request a batch; room for the long plans in every cost limit.
    let config = ServerConfig {
        max_batch: 1,
        max_request_cost: 100.0,
        bulk_cost: 100.0,
        max_queued_cost_per_identity: 1000.0,
        ..cpu()
    };
    let s = start(config).await;
    let mut c = client(&s.url()).await;
    let mut slow = request("car", 0);
    slow.mppi = Some(pb::MppiParams { samples: 16_384, iterations: 4, ..Default::default() });
    // The server learns what such a plan costs (its running mean of a batch's compute); the
    // test takes the same figure from the server (a response's own timings can be well below
    // the mean after a slow first plan, and the hurried request was then refused at admission).
    for _ in 0..3 {
        c.plan(slow.clone()).await.unwrap();
    }
    let plan = s.handle.typical_batch();
    assert!(plan > Duration::ZERO, "the server has timed its batches");
    for exact in [true, false] {
        let mut hurried = Client::connect(
            &s.url(),
            ClientConfig { timeout: plan.mul_f64(1.6), attempts: 1, ..ClientConfig::default() },
        )
        .await
        .unwrap();
        // One plan occupies the worker; the next, queued just after it with a deadline of 1.6
        // plans, has about 0.6 plans left when its turn comes: less than its samples take, and
        // still before its deadline.
        let mut first = c.clone();
        let before = s.handle.admitted();
        let running = tokio::spawn({
            let req = slow.clone();
            async move { first.plan(req).await }
        });
        // The hurried request goes in only once the first is admitted (on a loaded machine the
        // spawned task may take a while to send it; a fixed sleep let the hurried one go first).
        let waited = std::time::Instant::now();
        while s.handle.admitted() == before {
            assert!(waited.elapsed() < Duration::from_secs(60), "the first request is admitted");
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let reply = hurried.plan(pb::PlanRequest { exact_samples: exact, ..slow.clone() }).await;
        if exact {
            let (got, msg) = code(reply);
            assert_eq!(got, Code::DeadlineExceeded, "{msg}");
            assert!(msg.contains("cannot be met"), "refused by the batcher without running: {msg}");
        } else {
            let r = reply.expect("planned in time with fewer samples");
            assert!(r.degraded && r.round_samples < 16_384, "{} samples", r.round_samples);
        }
        running.await.unwrap().expect("the plan ahead of it is answered");
    }
    s.stop().await.expect("server stops cleanly");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_refused_at_once_and_admitted_requests_finish() {
    let _serial = SERIAL.lock().await;
    let s = start(ServerConfig { max_queue: 2, max_batch: 1, ..cpu() }).await;
    let c = client(&s.url()).await;
    let mut tasks = Vec::new();
    for i in 0..24 {
        let mut c = c.clone();
        tasks.push(tokio::spawn(async move {
            let mut req = request("car", 0);
            req.mppi = Some(pb::MppiParams { samples: 2048, ..Default::default() });
            req.seed = i;
            c.plan(req).await
        }));
    }
    let (mut ok, mut exhausted) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            Ok(_) => ok += 1,
            Err(hint_client::ClientError::Status(st)) if st.code() == Code::ResourceExhausted => {
                exhausted += 1
            }
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(exhausted > 0, "some of 24 simultaneous requests are refused with a queue of 2");
    assert!(ok >= 2, "admitted requests are answered ({ok} ok, {exhausted} refused)");
    s.stop().await.expect("server stops cleanly");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_reflection_are_served() {
    let _serial = SERIAL.lock().await;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_request::MessageRequest,
        server_reflection_response::MessageResponse,
    };
    let s = start(cpu()).await;
    assert_eq!(health(&s.url()).await, SERVING);
    let channel =
        tonic::transport::Endpoint::from_shared(s.url()).unwrap().connect().await.unwrap();
    let mut refl = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp =
        refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
    let msg = resp.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("{msg:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"hint.planner.v1.Planner".to_string()), "{names:?}");
    s.stop().await.expect("server stops cleanly");
}

/// A copy of the shipped repository in a temporary directory.
fn repo_copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let src = hint_engine::models::default_repository();
    for sub in ["perception", "dynamics/car", "dynamics/jackal"] {
        let (from, to) = (src.join(sub), dir.path().join(sub));
        std::fs::create_dir_all(&to).unwrap();
        for f in ["manifest.json", "config.json", "weights.safetensors"] {
            std::fs::copy(from.join(f), to.join(f)).unwrap();
        }
    }
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reload_under_load_fails_no_request_and_a_broken_repository_is_refused() {
    let _serial = SERIAL.lock().await;
    let repo = repo_copy();
    // Reload over gRPC needs the admin scope: a credentials file with one operator.
    let tokens = repo.path().join("tokens.toml");
    std::fs::write(
        &tokens,
        hint_server::service::auth::credentials_entry("ops", &["plan", "admin"], "ops-token"),
    )
    .unwrap();
    let s =
        start(ServerConfig { models: repo.path().to_path_buf(), tokens: Some(tokens), ..cpu() })
            .await;
    let c = Client::connect(
        &s.url(),
        ClientConfig {
            timeout: Duration::from_secs(20),
            token: Some("ops-token".into()),
            ..ClientConfig::default()
        },
    )
    .await
    .expect("connects");
    let failures = Arc::new(AtomicUsize::new(0));
    let done = Arc::new(AtomicUsize::new(0));
    let mut load = Vec::new();
    for i in 0..3 {
        let (mut c, failures, done) = (c.clone(), failures.clone(), done.clone());
        load.push(tokio::spawn(async move {
            for k in 0..12 {
                let mut req = request(
                    if i % 2 == 0 { "car" } else { "jackal" },
                    if i % 2 == 0 { 0 } else { 2 },
                );
                req.seed = k;
                if c.plan(req).await.is_err() {
                    failures.fetch_add(1, Ordering::SeqCst);
                }
                done.fetch_add(1, Ordering::SeqCst);
            }
        }));
    }
    for _ in 0..3 {
        s.handle.reload().await.expect("reload of a good repository");
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    // Break the repository: a truncated weights file. Reload is refused, the old models serve on.
    let w = repo.path().join("dynamics/jackal/weights.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let mut rc = c.clone();
    let err = rc.reload().await.unwrap_err().to_string();
    assert!(err.contains("FailedPrecondition") || err.contains("reload refused"), "{err}");
    assert!(err.contains("weights.safetensors"), "names the broken file: {err}");
    for t in load {
        t.await.unwrap();
    }
    assert_eq!(done.load(Ordering::SeqCst), 36);
    assert_eq!(failures.load(Ordering::SeqCst), 0, "no request failed across reloads");
    assert!(rc.plan(request("jackal", 2)).await.is_ok(), "the old models still serve");
    s.stop().await.expect("server stops cleanly");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_admitted_requests() {
    let _serial = SERIAL.lock().await;
    // Six long plans from one identity: room for them in its share of the queue's cost.
    let s = start(ServerConfig { max_queued_cost_per_identity: 100.0, ..cpu() }).await;
    let c = Client::connect(
        &s.url(),
        ClientConfig { attempts: 1, timeout: Duration::from_secs(20), ..ClientConfig::default() },
    )
    .await
    .unwrap();
    let mut tasks = Vec::new();
    for i in 0..6 {
        let mut c = c.clone();
        tasks.push(tokio::spawn(async move {
            let mut req = request("car", 0);
            req.mppi = Some(pb::MppiParams { samples: 16_384, ..Default::default() });
            req.seed = i;
            c.plan(req).await
        }));
    }
    // Long plans (16384 samples each): shutdown begins once all six are admitted, while they run.
    let waited = std::time::Instant::now();
    while s.handle.admitted() < 6 {
        assert!(waited.elapsed() < Duration::from_secs(60), "six requests are admitted");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    let addr = s.addr;
    s.stop().await.expect("server stops cleanly");
    let results: Vec<_> = futures_results(tasks).await;
    for r in results {
        assert!(r.is_ok(), "a request admitted before shutdown is answered: {r:?}");
    }
    assert!(tokio::net::TcpStream::connect(addr).await.is_err(), "the server no longer listens");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mixed_fleet_gets_plans_from_its_own_dynamics_models() {
    let _serial = SERIAL.lock().await;
    use hint_engine::eval::blocks::{BlockEvaluator, ranking_perception};
    use hint_engine::eval::cpu::CpuEvaluator;
    use hint_engine::eval::{Evaluator, ImageInput};
    use hint_engine::models::PlanModels;
    use hint_engine::planner::{Mppi, MppiConfig, PlanRequest, Planner};
    use hint_engine::reward::{Reward, RewardKind};
    let s = start(ServerConfig {
        max_queue_delay: Duration::from_millis(50),
        batch_gap: Duration::from_millis(50),
        ..cpu()
    })
    .await;
    let c = client(&s.url()).await;
    let fleet = [
        ("car-right-only", 0usize, RewardKind::GoalHeading),
        ("jackal-limited", 2, RewardKind::GoalAngle),
        ("drone-fast", 1, RewardKind::GoalAngle),
        ("car-lag", 3, RewardKind::GoalHeading),
    ];
    let mut tasks = Vec::new();
    for (robot, sd, _) in fleet {
        let mut c = c.clone();
        tasks.push(tokio::spawn(async move { c.plan(request(robot, sd)).await.unwrap() }));
    }
    let replies: Vec<pb::PlanResponse> = futures_join(tasks).await;
    assert!(
        replies.iter().any(|r| r.batch_size > 1),
        "concurrent robots were batched: {:?}",
        replies.iter().map(|r| r.batch_size).collect::<Vec<_>>()
    );
    // The same plans in-process, robot by robot.
    let models = PlanModels::load(&hint_engine::models::default_repository()).unwrap();
    let views = Ensemble::default().views(models.tuned_views());
    let plain: Arc<dyn Evaluator> =
        Arc::new(CpuEvaluator::new(models.perception.clone()).with_views(views));
    // The limited Jackal is planned in blocks, judged by the long perception model: every
    // sample's first steps by it over those steps, the share its profile continues over both.
    let (_, long) = models.long_perception.clone().expect("the shipped perception-long/");
    let first = Arc::new(ranking_perception(&long, &models.block_robots()).expect("a share"));
    let blocks: Arc<dyn Evaluator> = Arc::new(
        BlockEvaluator::new(
            plain.clone(),
            Arc::new(CpuEvaluator::new(long).with_views(views)),
            Some(Arc::new(CpuEvaluator::new(first).with_views(views))),
            models.block_robots(),
        )
        .unwrap(),
    );
    let img = frame(1);
    for ((robot, sd, kind), reply) in fleet.iter().zip(&replies) {
        let rm = models.robot(robot).unwrap();
        let eval = if rm.blocks.is_some() { &blocks } else { &plain };
        assert_eq!(rm.blocks.is_some(), *robot == "jackal-limited");
        let emb = eval.encode(&[ImageInput { current: &img, previous: None }]).unwrap().remove(0);
        assert_eq!(reply.dynamics_version, rm.manifest.version);
        assert_eq!(reply.action_dim as usize, rm.dynamics.action_dim);
        // The request leaves the reward kind unspecified: the robot's profile's weights apply.
        let mut reward = Reward::preset(*kind, [-1.0, 5.0]);
        assert_eq!(rm.reward_kind(), *kind);
        for (name, v) in rm.profile.reward.weights() {
            reward.set_weight(name, v).unwrap();
        }
        let state = vec![0.1; *sd];
        let req = PlanRequest {
            views: Ensemble::default().views_for(rm.views()),
            embedding: &emb,
            dynamics: rm.planned(rm.blocks.is_some()),
            state: &state,
            reward: &reward,
            warm_start: None,
            seed: 3,
        };
        let local = Mppi::new(MppiConfig { samples: 256, ..MppiConfig::default() })
            .plan(&**eval, &[req])
            .unwrap()
            .remove(0);
        assert_eq!(
            reply.actions, local.actions,
            "{robot}: the server's plan is the one its own dynamics model gives"
        );
    }
    s.stop().await.expect("server stops cleanly");
}

/// `precision: bf16` where the CPU has a bf16 kernel: responses say `cpu-bf16`, /metrics says
/// which evaluator serves, and the plan stays near the float32 server's. Where the CPU has no
/// bf16 kernel the server refuses to start, naming the missing instructions.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bf16_server_says_so_and_plans_near_the_fp32_one() {
    let _serial = SERIAL.lock().await;
    let bf16 = ServerConfig { precision: Precision::Bf16, ..cpu() };
    if !hint_engine::eval::cpu::bf16::available() {
        let e = Server::new(bf16).err().expect("bf16 refused without avx512_bf16").to_string();
        assert!(e.contains("avx512_bf16"), "{e}");
        return;
    }
    let (half, full) = (start(bf16).await, start(cpu()).await);
    let a = client(&half.url()).await.plan(request("jackal", 2)).await.unwrap();
    let b = client(&full.url()).await.plan(request("jackal", 2)).await.unwrap();
    assert_eq!((a.backend.as_str(), b.backend.as_str()), ("cpu-bf16", "cpu"));
    // Same seed, same samples: the first actions agree to a few percent of the range
    // (jackal: 1.2 m/s and 3.2 rad/s wide).
    let range = [1.2f32, 3.2];
    for ((x, y), r) in a.first_action.iter().zip(&b.first_action).zip(range) {
        assert!(
            (x - y).abs() < 0.05 * r,
            "first actions {:?} vs {:?}",
            a.first_action,
            b.first_action
        );
    }
    let metrics = hint_server::service::metrics::handle().render();
    assert!(
        metrics.lines().any(|l| l.starts_with("hint_evaluator_info{")
            && l.contains("precision=\"bf16\"")
            && l.contains("cpu-bf16")),
        "{metrics}"
    );
    half.stop().await.expect("server stops cleanly");
    full.stop().await.expect("server stops cleanly");
}

/// Each `ensemble` serves its views: the response's backend names them (`cpu`, `cpu+mirror`,
/// `cpu+mirror+zoom`), and the plans differ (same seed, same samples, other collision models);
/// the tuned ensemble serves each robot the views of its own.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_judges_the_views_its_ensemble_names() {
    let _serial = SERIAL.lock().await;
    let mut replies = Vec::new();
    for ensemble in [Ensemble::None, Ensemble::Mirror, Ensemble::MirrorZoom] {
        let server = start(ServerConfig { ensemble, ..cpu() }).await;
        replies.push(client(&server.url()).await.plan(request("car", 0)).await.unwrap());
        server.stop().await.expect("server stops cleanly");
    }
    let backends: Vec<&str> = replies.iter().map(|r| r.backend.as_str()).collect();
    assert_eq!(backends, ["cpu", "cpu+mirror", "cpu+mirror+zoom"]);
    for (a, b) in [(0, 1), (1, 2)] {
        assert_eq!(replies[a].actions.len(), replies[b].actions.len());
        assert_ne!(replies[a].collision_probabilities, replies[b].collision_probabilities);
    }
    // The tuned ensemble (the default) judges each robot in its own views: with perception
    // version 5 the car in the image as taken and the lagged car in its mirror too (decision
    // 039), to the value as the `none` and `mirror` ensembles do.
    let lag = request("car-lag", 3);
    let mut by = Vec::new();
    for ensemble in [Ensemble::None, Ensemble::Mirror, Ensemble::MirrorZoom, Ensemble::Tuned] {
        let server = start(ServerConfig { ensemble, ..cpu() }).await;
        let mut c = client(&server.url()).await;
        by.push((c.plan(request("car", 0)).await.unwrap(), c.plan(lag.clone()).await.unwrap()));
        if ensemble == Ensemble::Tuned {
            // ListRobots says beforehand what each robot's responses will say.
            let info = c.list_robots().await.unwrap();
            let of = |robot: &str| {
                info.robots.iter().find(|r| r.robot == robot).map(|r| r.backend.clone())
            };
            assert_eq!(info.backend, "cpu+mirror", "the views some robot uses, no more");
            assert_eq!(of("car").as_deref(), Some("cpu"));
            assert_eq!(of("car-lag").as_deref(), Some("cpu+mirror"));
        }
        server.stop().await.expect("server stops cleanly");
    }
    let (tuned_car, tuned_lag) = &by[3];
    assert_eq!(ServerConfig::default().ensemble, Ensemble::Tuned);
    assert_eq!((tuned_car.backend.as_str(), tuned_lag.backend.as_str()), ("cpu", "cpu+mirror"));
    let same = |a: &pb::PlanResponse, b: &pb::PlanResponse| {
        a.actions == b.actions && a.collision_probabilities == b.collision_probabilities
    };
    assert!(same(tuned_car, &by[0].0), "the car as under no ensemble");
    assert!(same(tuned_lag, &by[1].1), "the lagged car as under the mirror ensemble");
    assert!(!same(&by[0].1, &by[1].1), "the mirror changes the lagged car's plan");
    assert!(!same(&by[1].1, &by[2].1), "the zoomed views change it again");
}

async fn futures_join<T>(tasks: Vec<tokio::task::JoinHandle<T>>) -> Vec<T> {
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.unwrap());
    }
    out
}

/// `--device gpu` (lavapipe in CI): plans come from the GPU evaluator; when the GPU is lost the
/// server serves the next plans on the CPU, counts the fallback and stays SERVING.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_gpu_falls_back_to_the_cpu_and_the_server_stays_serving() {
    let _serial = SERIAL.lock().await;
    let config = ServerConfig {
        device: DeviceChoice::Gpu,
        precision: Precision::Fp32,
        ..ServerConfig::default()
    };
    let server = match Server::new(config) {
        Ok(s) => s,
        Err(e) => {
            assert!(
                std::env::var("HINT_REQUIRE_GPU").map_or(true, |v| v != "1"),
                "HINT_REQUIRE_GPU=1 but the GPU server did not start: {e}"
            );
            eprintln!("SKIPPED: GPU service test, no adapter ({e})");
            return;
        }
    };
    let s = server.spawn("127.0.0.1:0".parse().unwrap()).await.unwrap();
    // The first plan on a software adapter compiles the shaders: it gets minutes, not seconds.
    let mut c = Client::connect(
        &s.url(),
        ClientConfig { timeout: Duration::from_secs(300), attempts: 1, ..ClientConfig::default() },
    )
    .await
    .expect("connects");
    let before = c.plan(request("jackal", 2)).await.unwrap();
    assert!(before.backend.starts_with("gpu: "), "{}", before.backend);
    s.handle.gpu().expect("a GPU serves").lose();
    let after = c.plan(request("jackal", 2)).await.expect("plans go on after the GPU is lost");
    // The CPU behind the GPU judges the same view.
    assert_eq!(after.backend, "cpu");
    assert_eq!(after.actions.len(), before.actions.len());
    let metrics = hint_server::service::metrics::handle().render();
    assert!(metrics.contains("hint_gpu_fallbacks_total"), "{metrics}");
    assert_eq!(health(&s.url()).await, SERVING);
    s.stop().await.expect("server stops cleanly");
}

/// A repository whose perception model takes another camera size serves that size without any
/// code change: ListRobots reports it, plans take it, and the simulator's size is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repository_of_another_camera_size_serves_that_size() {
    let _serial = SERIAL.lock().await;
    use hint_format::config::PerceptionConfig;
    use hint_format::repo::{ModelManifest, save_model};
    use hint_format::testkit::{perception_manifest, tensors_of};
    let dir = tempfile::tempdir().unwrap();
    let config = PerceptionConfig::new().with_image_hw([40, 64]);
    let manifest = ModelManifest { version: "7".into(), ..perception_manifest(&config) };
    save_model(
        &dir.path().join("perception"),
        manifest,
        &config,
        &tensors_of(&config.tensor_shapes()),
    )
    .unwrap();
    let (from, to) = (
        hint_engine::models::default_repository().join("dynamics/jackal"),
        dir.path().join("dynamics/jackal"),
    );
    std::fs::create_dir_all(&to).unwrap();
    for f in ["manifest.json", "config.json", "weights.safetensors"] {
        std::fs::copy(from.join(f), to.join(f)).unwrap();
    }
    let s = start(ServerConfig { models: dir.path().to_path_buf(), ..cpu() }).await;
    let mut c = client(&s.url()).await;
    let p = c.list_robots().await.unwrap().perception.unwrap();
    assert_eq!((p.image_height, p.image_width, p.version.as_str()), (40, 64, "7"));
    let mut req = request("jackal", 2);
    req.image = Some(pb::Image { height: 40, width: 64, channels: 3, data: vec![90; 40 * 64 * 3] });
    let reply = c.plan(req).await.expect("plans with the model's own image size");
    assert_eq!(reply.perception_version, "7");
    assert_eq!(reply.first_action.len(), 2);
    let (got, msg) = code(c.plan(request("jackal", 2)).await);
    assert_eq!(got, Code::InvalidArgument, "{msg}");
    assert!(msg.contains("40x64x3"), "names the size the model takes: {msg}");
    s.stop().await.expect("server stops cleanly");
}
