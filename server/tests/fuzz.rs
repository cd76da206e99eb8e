//! Fuzzing the request path without a socket: bytes -> protobuf decode -> validation against the
//! shipped models -> the batcher's planning code on the CPU evaluator. Whatever comes in, nothing
//! panics and the answer is OK, INVALID_ARGUMENT or NOT_FOUND.
//!
//! Two generators: random bytes (most do not decode; those that do are odd requests), and
//! structurally valid `PlanRequest`s whose every field is drawn from values near and past its
//! limits (NaN, infinities, huge and negative numbers, wrong sizes, unknown enum values).
//! `cargo test` runs a bounded number of cases; `HINT_FUZZ_CASES=100000 cargo test --release -p
//! hint-server --test fuzz` runs a longer campaign. Failures proptest finds are saved in
//! `tests/fuzz.proptest-regressions` and replayed first on every run; the byte strings of
//! `tests/fuzz-corpus/` are replayed as a regression test.

use std::sync::{Arc, OnceLock};
use std::time::Instant;

use hint_engine::eval::device::{Device, DeviceChoice};
use hint_engine::models::PlanModels;
use hint_engine::planner::PlannerKind;
use hint_proto::v1 as pb;
use hint_server::service::batcher::{Planned, plan_batch};
use hint_server::service::convert::validate;
use hint_server::service::{Served, ServerConfig};
use proptest::prelude::*;
use prost::Message;
use tonic::Code;

fn served() -> &'static (Arc<Served>, ServerConfig) {
    static S: OnceLock<(Arc<Served>, ServerConfig)> = OnceLock::new();
    S.get_or_init(|| {
        let config = ServerConfig {
            device: DeviceChoice::Cpu,
            // Small limits keep each case fast; the checks are the same at any limit.
            max_samples: 512,
            max_iterations: 3,
            ..ServerConfig::default()
        };
        let models = PlanModels::load(&config.models).expect("the shipped models load");
        let device = Device::open(DeviceChoice::Cpu).expect("the CPU evaluator");
        (Arc::new(Served::new(models, &device).expect("the shipped models serve")), config)
    })
}

/// Decodes, validates and plans `bytes`; the status code of the answer.
fn answer(bytes: &[u8]) -> Code {
    match pb::PlanRequest::decode(bytes) {
        Ok(req) => answer_request(req),
        Err(_) => Code::InvalidArgument, // tonic answers undecodable messages this way
    }
}

fn answer_request(req: pb::PlanRequest) -> Code {
    let (served, config) = served();
    match validate(req, served, config) {
        Err(s) => s.code(),
        Ok(v) => {
            let planned = Planned { request: &v, settings: &v.planner, admitted: Instant::now() };
            let replies = plan_batch(&[planned], 1);
            match &replies[0] {
                Ok(r) => {
                    assert!(r.first_action.iter().all(|a| a.is_finite()), "{r:?}");
                    Code::Ok
                }
                Err(s) => s.code(),
            }
        }
    }
}

fn allowed(code: Code) -> bool {
    matches!(code, Code::Ok | Code::InvalidArgument | Code::NotFound)
}

fn cases() -> u32 {
    std::env::var("HINT_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(96)
}

fn odd_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => -10.0f32..10.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(-f32::MAX),
        1 => Just(1e-42f32),
        1 => Just(0.0f32),
        1 => any::<f32>(),
    ]
}

fn odd_u32(typical: u32) -> impl Strategy<Value = u32> {
    prop_oneof![
        3 => 0..=typical.saturating_mul(2),
        1 => Just(0u32),
        1 => Just(u32::MAX),
        1 => any::<u32>(),
    ]
}

fn image() -> impl Strategy<Value = Option<pb::Image>> {
    let dims = prop_oneof![
        4 => Just((54u32, 96u32, 3u32)),
        1 => (odd_u32(100), odd_u32(100), odd_u32(4)),
    ];
    let sized = dims.prop_flat_map(|(h, w, c)| {
        let n = (h as u64 * w as u64 * c as u64).min(54 * 96 * 3 + 10) as usize;
        let len = prop_oneof![4 => Just(n), 1 => 0..n + 2];
        (Just((h, w, c)), len).prop_map(|((h, w, c), len)| pb::Image {
            height: h,
            width: w,
            channels: c,
            data: (0..len).map(|i| (i * 37 % 256) as u8).collect(),
        })
    });
    prop_oneof![8 => sized.prop_map(Some), 1 => Just(None)]
}

fn robot() -> impl Strategy<Value = String> {
    prop_oneof![
        6 => prop::sample::select(vec![
            "car", "car-limited", "car-right-only", "car-lag", "jackal", "jackal-limited",
            "kobuki", "drone-slow", "drone-fast",
        ])
        .prop_map(str::to_string),
        1 => Just(String::new()),
        1 => "[a-z/.\\x00-\\x7f]{0,12}",
        1 => Just("../../etc/passwd".to_string()),
    ]
}

/// A fully random request: every field drawn near and past its limits.
fn wild_request() -> impl Strategy<Value = pb::PlanRequest> {
    let mppi =
        prop::option::of((odd_u32(300), odd_f32(), odd_f32(), odd_f32(), odd_u32(3)).prop_map(
            |(samples, noise, temperature, smoothing, iterations)| pb::MppiParams {
                samples,
                noise,
                temperature,
                smoothing,
                iterations,
            },
        ));
    let cem = prop::option::of(
        (odd_u32(300), odd_u32(300), odd_u32(40), odd_u32(3), odd_f32()).prop_map(
            |(first_samples, samples, elites, rounds, jitter)| pb::CemParams {
                first_samples,
                samples,
                elites,
                rounds,
                jitter,
            },
        ),
    );
    let weights =
        prop::option::of(prop::collection::vec(prop::option::of(odd_f32()), 7).prop_map(|w| {
            pb::RewardWeights {
                collision: w[0],
                heading: w[1],
                angle: w[2],
                progress: w[3],
                action: w[4],
                pose: w[5],
                cost_to_go: w[6],
            }
        }));
    let goal =
        prop::option::of((odd_f32(), odd_f32(), odd_f32()).prop_map(|(x, y, radius)| pb::Goal {
            x,
            y,
            radius,
        }));
    (
        (robot(), image(), prop::option::weighted(0.2, image().prop_filter_map("some", |i| i))),
        prop::collection::vec(odd_f32(), 0..6),
        goal,
        (-1i32..5, mppi, cem, -1i32..4, weights),
        prop_oneof![Just(Vec::new()), prop::collection::vec(odd_f32(), 0..40)],
        (any::<u64>(), prop_oneof![4 => Just(0u32), 1 => Just(10u32), 1 => any::<u32>()]),
    )
        .prop_map(
            |(
                (robot, image, previous_image),
                state,
                goal,
                (planner, mppi, cem, reward, weights),
                warm_start,
                (seed, horizon),
            )| pb::PlanRequest {
                robot,
                image,
                previous_image,
                state,
                goal,
                planner,
                mppi,
                cem,
                reward,
                weights,
                warm_start,
                seed,
                horizon,
                request_id: "fuzz".into(),
                exact_samples: seed % 2 == 0,
            },
        )
}

/// A valid request for a served robot (its state size, a plan-sized warm start or none,
/// settings within the limits), then up to three of its fields replaced by wild values: most
/// cases get past validation into planning, and each check is met one field at a time.
fn near_valid_request() -> impl Strategy<Value = pb::PlanRequest> {
    let (served, _) = served();
    // Each robot's own horizon: the limited Jackal is planned 20 steps ahead.
    let robots: Vec<(String, usize, usize, [usize; 2])> = served
        .models
        .robots
        .values()
        .map(|r| {
            let h = [r.horizon(PlannerKind::HintMppi), r.horizon(PlannerKind::Hierarchy)];
            (r.robot.clone(), r.dynamics.state_dim, r.dynamics.action_dim, h)
        })
        .collect();
    let base = (
        prop::sample::select(robots),
        0i32..4,
        0i32..4,
        (1u32..=512, 0u32..=3, 0.0f32..2.0, 0.1f32..50.0),
        (-8.0f32..8.0, -8.0f32..8.0, 0.0f32..2.0),
        any::<bool>(),
        any::<u64>(),
    )
        .prop_map(
            move |(
                (robot, state_dim, action_dim, horizons),
                planner,
                reward,
                (samples, it, noise, temp),
                (x, y, r),
                warm,
                seed,
            )| {
                let hierarchy = planner == pb::PlannerKind::Hierarchy as i32;
                let horizon = horizons[usize::from(hierarchy)];
                pb::PlanRequest {
                    robot,
                    image: Some(pb::Image {
                        height: 54,
                        width: 96,
                        channels: 3,
                        data: (0..54 * 96 * 3).map(|i| (i * 13 % 256) as u8).collect(),
                    }),
                    state: vec![0.2; state_dim],
                    goal: Some(pb::Goal { x, y, radius: r }),
                    planner,
                    mppi: Some(pb::MppiParams {
                        samples,
                        iterations: it,
                        noise,
                        temperature: temp,
                        ..Default::default()
                    }),
                    cem: Some(pb::CemParams {
                        first_samples: samples,
                        samples: samples / 2 + 1,
                        elites: (samples / 8).max(1),
                        rounds: it,
                        jitter: 0.1,
                    }),
                    reward,
                    warm_start: if warm { vec![0.1; horizon * action_dim] } else { Vec::new() },
                    seed,
                    request_id: "fuzz".into(),
                    ..Default::default()
                }
            },
        );
    let wild = wild_request();
    let fields = prop::collection::vec(0usize..12, 0..=3);
    (base, wild, fields).prop_map(|(mut req, wild, fields)| {
        for f in fields {
            match f {
                0 => req.robot = wild.robot.clone(),
                1 => req.image = wild.image.clone(),
                2 => req.previous_image = wild.previous_image.clone(),
                3 => req.state = wild.state.clone(),
                4 => req.goal = wild.goal,
                5 => req.planner = wild.planner,
                6 => req.mppi = wild.mppi,
                7 => req.cem = wild.cem,
                8 => req.reward = wild.reward,
                9 => req.weights = wild.weights,
                10 => req.warm_start = wild.warm_start.clone(),
                _ => req.horizon = wild.horizon,
            }
        }
        req
    })
}

fn request() -> impl Strategy<Value = pb::PlanRequest> {
    prop_oneof![3 => near_valid_request(), 1 => wild_request()]
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: cases(),
        failure_persistence: Some(Box::new(proptest::test_runner::FileFailurePersistence::Direct(
            concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fuzz.proptest-regressions"),
        ))),
        ..ProptestConfig::default()
    }
}

/// Runs `strategy` through `check`, counting the answers; prints the counts.
fn campaign<S: Strategy>(
    name: &str,
    strategy: S,
    check: impl Fn(S::Value) -> Code,
) -> std::collections::BTreeMap<String, u32>
where
    S::Value: std::fmt::Debug,
{
    let counts = std::sync::Mutex::new(std::collections::BTreeMap::<String, u32>::new());
    let mut runner = proptest::test_runner::TestRunner::new(config());
    let start = Instant::now();
    let result = runner.run(&strategy, |v| {
        let code = check(v);
        *counts.lock().unwrap().entry(format!("{code:?}")).or_default() += 1;
        prop_assert!(allowed(code), "answered {code:?}");
        Ok(())
    });
    let counts = counts.into_inner().unwrap();
    eprintln!(
        "{name}: {} executions in {:.1} s: {counts:?}",
        counts.values().sum::<u32>(),
        start.elapsed().as_secs_f64()
    );
    if let Err(e) = result {
        panic!("{name}: {e}");
    }
    counts
}

#[test]
fn random_bytes_never_panic() {
    campaign("random bytes", prop::collection::vec(any::<u8>(), 0..2048), |b| answer(&b));
}

/// A valid request's encoding with a few bytes overwritten, inserted or cut: mostly still
/// decodes, so these reach validation with field values no generator above would write.
#[test]
fn mutated_encodings_never_panic() {
    let base = pb::PlanRequest {
        robot: "jackal".into(),
        image: Some(pb::Image { height: 54, width: 96, channels: 3, data: vec![7; 54 * 96 * 3] }),
        state: vec![0.1, 0.2],
        goal: Some(pb::Goal { x: 1.0, y: 4.0, radius: 0.5 }),
        mppi: Some(pb::MppiParams { samples: 64, ..Default::default() }),
        warm_start: vec![0.1; 20],
        ..Default::default()
    }
    .encode_to_vec();
    // Edits away from the image bytes, which are most of the message, are the interesting ones.
    let head = base.len() - 54 * 96 * 3;
    let edits = prop::collection::vec((0usize..3, any::<prop::sample::Index>(), any::<u8>()), 1..6);
    campaign("mutated encodings", edits, |edits| {
        let mut b = base.clone();
        for (kind, at, byte) in edits {
            let i = if at.index(4) == 0 {
                at.index(b.len().max(1))
            } else {
                at.index(head.min(b.len()).max(1))
            };
            match kind {
                0 if i < b.len() => b[i] = byte,
                1 => b.insert(i.min(b.len()), byte),
                _ if i < b.len() => {
                    b.remove(i);
                }
                _ => {}
            }
        }
        answer(&b)
    });
}

#[test]
fn structured_requests_are_answered_ok_invalid_or_not_found() {
    let counts = campaign("structured requests", request(), |req| {
        let code = answer_request(req.clone());
        // What decodes from its own encoding is answered the same way.
        assert_eq!(answer(&req.encode_to_vec()), code, "{req:?}");
        code
    });
    // The generator must reach every outcome, planning included, or it tests only the
    // first check.
    for want in ["Ok", "InvalidArgument", "NotFound"] {
        assert!(counts.get(want).copied().unwrap_or(0) > 0, "never answered {want}: {counts:?}");
    }
}

#[test]
fn the_corpus_replays() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("the corpus folder") {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "bin") {
            let code = answer(&std::fs::read(&path).unwrap());
            assert!(allowed(code), "{}: {code:?}", path.display());
            n += 1;
        }
    }
    assert!(n > 0, "no corpus cases in {}", dir.display());
}

/// Header sets through a real server on loopback (raw HTTP/2, so that any value a peer can put
/// on the wire is tried): `grpc-timeout`, `authorization`, `content-type` and `te` drawn from
/// valid, odd and hostile values on a small valid Plan. Every one must be answered (a gRPC
/// status, or an HTTP error status for what is not gRPC at all) and no server thread may
/// panic. `cargo test` runs 200 sets; `HINT_FUZZ_HEADERS=20000` a longer campaign.
mod headers {
    use super::*;
    use bytes::Bytes;
    use hint_server::service::Server;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn header_cases() -> usize {
        std::env::var("HINT_FUZZ_HEADERS").ok().and_then(|v| v.parse().ok()).unwrap_or(200)
    }

    fn timeout() -> impl Strategy<Value = Option<String>> {
        prop_oneof![
            2 => Just(None),
            2 => (0u64..100_000, prop::sample::select(vec!["H", "M", "S", "m", "u", "n"]))
                .prop_map(|(n, u)| Some(format!("{n}{u}"))),
            1 => Just(Some("99999999999999999H".to_string())),
            1 => Just(Some("18446744073709551615n".to_string())),
            1 => "[0-9]{0,30}[HMSmunx]?".prop_map(Some),
            1 => "[ -~]{0,40}".prop_map(Some),
        ]
    }

    fn authorization() -> impl Strategy<Value = Option<String>> {
        prop_oneof![
            3 => Just(None),
            1 => "Bearer [ -~]{0,80}".prop_map(Some),
            1 => "[ -~]{0,200}".prop_map(Some),
            1 => Just(Some(format!("Bearer {}", "x".repeat(8000)))),
        ]
    }

    fn content_type() -> impl Strategy<Value = Option<String>> {
        prop_oneof![
            6 => Just(Some("application/grpc".to_string())),
            1 => Just(Some("application/grpc+proto".to_string())),
            1 => Just(Some("application/grpc+json".to_string())),
            1 => Just(None),
            1 => "[ -~]{0,40}".prop_map(Some),
        ]
    }

    /// HTTP/2 allows `te: trailers` alone (RFC 9113, 8.2.2): gRPC needs it, a peer can only
    /// leave it out.
    fn te() -> impl Strategy<Value = Option<String>> {
        prop_oneof![4 => Just(Some("trailers".to_string())), 1 => Just(None)]
    }

    /// A small valid Plan, framed for gRPC.
    fn body() -> Bytes {
        let req = pb::PlanRequest {
            robot: "car".into(),
            image: Some(pb::Image {
                height: 54,
                width: 96,
                channels: 3,
                data: vec![90; 54 * 96 * 3],
            }),
            goal: Some(pb::Goal { x: 0.0, y: 4.0, radius: 0.5 }),
            mppi: Some(pb::MppiParams { samples: 64, ..Default::default() }),
            ..Default::default()
        };
        let b = req.encode_to_vec();
        let mut out = vec![0u8];
        out.extend_from_slice(&(b.len() as u32).to_be_bytes());
        out.extend_from_slice(&b);
        Bytes::from(out)
    }

    #[test]
    fn odd_headers_are_answered_and_panic_nothing() {
        let panics: &'static AtomicUsize = Box::leak(Box::new(AtomicUsize::new(0)));
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let name = std::thread::current().name().unwrap_or("").to_string();
            if name.starts_with("tokio-runtime-worker") || name.starts_with("hint-") {
                panics.fetch_add(1, Ordering::SeqCst);
            }
            previous(info);
        }));
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let sets: Vec<_> = {
            use proptest::strategy::ValueTree;
            let mut runner = proptest::test_runner::TestRunner::deterministic();
            let strategy = (timeout(), authorization(), content_type(), te());
            (0..header_cases())
                .map(|_| strategy.new_tree(&mut runner).expect("a case").current())
                .collect()
        };
        let answered = rt.block_on(async {
            let config = ServerConfig { device: DeviceChoice::Cpu, ..ServerConfig::default() };
            let server =
                Server::new(config).unwrap().spawn("127.0.0.1:0".parse().unwrap()).await.unwrap();
            let tcp = tokio::net::TcpStream::connect(server.addr).await.unwrap();
            let (send, conn) = h2::client::handshake(tcp).await.unwrap();
            tokio::spawn(async move {
                let _ = conn.await;
            });
            let body = body();
            let (mut answered, mut skipped) = (0usize, 0usize);
            for (timeout, authorization, content_type, te) in &sets {
                let mut b = http::Request::post(format!(
                    "http://{}/hint.planner.v1.Planner/Plan",
                    server.addr
                ));
                for (k, v) in [
                    ("grpc-timeout", timeout),
                    ("authorization", authorization),
                    ("content-type", content_type),
                    ("te", te),
                ] {
                    if let Some(v) = v.as_deref().filter(|v| http::HeaderValue::from_str(v).is_ok())
                    {
                        b = b.header(k, v);
                    }
                }
                let req = b.body(()).unwrap();
                let mut s = send.clone().ready().await.expect("the connection stays up");
                // What HTTP/2 itself forbids (a `te` other than `trailers`) no peer can send.
                let (response, mut stream) = match s.send_request(req, false) {
                    Ok(x) => x,
                    Err(e) if !e.is_remote() && !e.is_io() && !e.is_go_away() => {
                        skipped += 1;
                        continue;
                    }
                    Err(e) => panic!("sending: {e}"),
                };
                // The server may answer (and close the stream) before the body: that is an answer.
                let _ = stream.send_data(body.clone(), true);
                let response = tokio::time::timeout(std::time::Duration::from_secs(10), response)
                    .await
                    .expect("answered within 10 s")
                    .expect("a response, not a reset");
                let status = response.status();
                let grpc = response.headers().get("grpc-status").is_some();
                let mut body = response.into_body();
                while let Some(chunk) = body.data().await {
                    let chunk = chunk.expect("the body arrives");
                    let _ = body.flow_control().release_capacity(chunk.len());
                }
                let trailers = body.trailers().await.expect("trailers arrive");
                assert!(
                    grpc || trailers.is_some_and(|t| t.contains_key("grpc-status"))
                        || !status.is_success(),
                    "no status for {timeout:?} {content_type:?} {te:?}"
                );
                answered += 1;
            }
            server.stop().await.unwrap();
            (answered, skipped)
        });
        let (answered, skipped) = answered;
        assert_eq!(answered + skipped, sets.len());
        assert!(answered * 10 >= sets.len() * 9, "{skipped} of {} not sendable", sets.len());
        assert_eq!(panics.load(Ordering::SeqCst), 0, "a server thread panicked");
        eprintln!(
            "header sets: {answered} answered, {skipped} not sendable over HTTP/2; server panics: 0"
        );
    }
}
