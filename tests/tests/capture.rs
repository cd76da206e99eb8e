//! Plan-time capture and outcome reports end to end: simulated robots drive through a server
//! started with capture, report every step as hint-robot does, and what the server wrote reads
//! back as a training dataset whose rows are the robot's own drive. Reports are bound to the
//! identity that planned; the server process is stopped with SIGTERM (every shard complete) and
//! killed with SIGKILL (no half file under a final name, and the next start clears it). The
//! same capture goes to an S3 bucket: a local S3 server (moto, from `$HINT_PYTHON`; where that
//! has none the test says so and passes, unless `HINT_REQUIRE_S3=1`, as CI sets it).

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use hint_client::{Client, ClientConfig, pb};
use hint_server::service::auth::credentials_entry;
use hint_server::service::capture::CaptureConfig;
use hint_server::service::{DeviceChoice, Server, ServerConfig};
use hint_sim::closed_loop::{Scenario, run_episode_recorded};
use hint_sim::dataset::capture::{PARTIAL_SUFFIX, SHARD_SUFFIX};
use hint_sim::dataset::{Dataset, Step};

mod common;

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap()
}

fn client(rt: &tokio::runtime::Runtime, url: &str, token: &str) -> Client {
    let cfg = ClientConfig {
        timeout: Duration::from_secs(20),
        token: Some(token.into()),
        ..ClientConfig::default()
    };
    rt.block_on(Client::connect(url, cfg)).unwrap()
}

/// Drives `episodes` car episodes in a room, reporting every step; returns the recorded rows
/// (the robot's own log) and the server's tally.
fn drive(url: &str, token: &str, episodes: usize) -> (Vec<Vec<Step>>, pb::ReportSummary) {
    let rt = runtime();
    let client = client(&rt, url, token);
    let mut planner = hint_robot::GrpcPlanner::new(client, rt.handle().clone(), "car", 256);
    let mut reporter = hint_robot::OutcomeReporter::new(&mut planner);
    let scenarios =
        Scenario::fixed(hint_sim::EnvKind::Room, 2_000_000, hint_sim::RobotKind::Car, episodes);
    let mut logs = Vec::new();
    for (i, s) in scenarios.iter().enumerate() {
        let mut rows = Vec::new();
        let mut rec = |row: Step| -> Result<(), String> {
            reporter.row(&row).map_err(|e| e.to_string())?;
            rows.push(row);
            Ok(())
        };
        run_episode_recorded(s, &mut planner, i as u64, 0.0, Some(&mut rec)).unwrap();
        logs.push(rows);
    }
    (logs, reporter.finish().unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn captured_plans_join_reports_into_the_robots_own_training_data() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens.toml");
    let entries = [
        credentials_entry("robot-a", &["plan"], "token-a"),
        credentials_entry("robot-b", &["plan"], "token-b"),
    ];
    std::fs::write(&tokens, entries.concat()).unwrap();
    let capture_dir = dir.path().join("capture");
    let config = ServerConfig {
        device: DeviceChoice::Cpu,
        tokens: Some(tokens),
        capture: Some(CaptureConfig {
            fraction: 1.0,
            segment: 4,
            ..CaptureConfig::new(capture_dir.to_str().unwrap())
        }),
        ..ServerConfig::default()
    };
    let server = Server::new(config).unwrap().spawn("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let url = server.url();

    let u = url.clone();
    let (logs, summary) =
        tokio::task::spawn_blocking(move || drive(&u, "token-a", 2)).await.unwrap();
    let steps: usize = logs.iter().map(|l| l.len() - 1).sum();
    assert_eq!(summary.accepted as usize, steps, "{summary:?}");
    assert_eq!((summary.unknown, summary.invalid, summary.uncaptured), (0, 0, 0));

    // Another identity reporting on robot-a's plan is refused; an unknown id is only counted.
    let u = url.clone();
    let (unknown, denied) = tokio::task::spawn_blocking(move || {
        let rt = runtime();
        let mut a = client(&rt, &u, "token-a");
        let b = client(&rt, &u, "token-b");
        let req = pb::PlanRequest {
            robot: "car".into(),
            image: Some(hint_client::image(vec![90; 54 * 96 * 3])),
            goal: Some(pb::Goal { x: 0.0, y: 4.0, radius: 0.5 }),
            mppi: Some(pb::MppiParams { samples: 256, ..Default::default() }),
            ..Default::default()
        };
        let plan = rt.block_on(a.plan(req)).unwrap();
        let report = |id: &str| pb::StepReport {
            plan_id: id.into(),
            action: vec![0.0],
            dy: 0.3,
            ..Default::default()
        };
        let mut r = b.reporter();
        rt.block_on(r.send(report("0-never-issued"))).unwrap();
        let unknown = rt.block_on(r.finish()).unwrap();
        let mut r = b.reporter();
        let _ = rt.block_on(r.send(report(&plan.plan_id)));
        let denied = rt.block_on(r.finish()).unwrap_err();
        (unknown, denied)
    })
    .await
    .unwrap();
    assert_eq!(unknown.unknown, 1, "{unknown:?}");
    match denied {
        hint_client::ClientError::Status(s) => {
            assert_eq!(s.code(), tonic::Code::PermissionDenied, "{s:?}");
            assert!(s.message().contains("robot-b"), "{}", s.message());
        }
        e => panic!("expected PERMISSION_DENIED, got {e}"),
    }
    server.stop().await.unwrap();

    // What the server wrote: the robot's drive, step for step, in the dataset schema.
    let d = Dataset::load(&capture_dir.join("car")).unwrap();
    let log: Vec<&Step> = logs.iter().flatten().collect();
    let executed: Vec<&Step> = log.iter().copied().filter(|s| !s.done).collect();
    let rows: Vec<usize> = (0..d.len()).filter(|&t| !d.done[t]).collect();
    assert_eq!(rows.len(), executed.len(), "every reported step is a row");
    for (&t, s) in rows.iter().zip(&executed) {
        assert_eq!(d.image(t), &s.image[..], "row {t}: the image the plan saw");
        assert_eq!(d.action(t), &s.action[..], "row {t}: the executed action");
        assert_eq!(d.state(t), &s.state[..], "row {t}");
    }
    // Episodes are segments of 4 captured plans, cut at each drive's end (and at a bump); poses
    // integrate the reported odometry.
    let segments: usize = logs.iter().map(|l| (l.len() - 1).div_ceil(4)).sum();
    assert!(d.manifest.episodes as usize >= segments, "{} < {segments}", d.manifest.episodes);
    let t = rows[0];
    let w = d.window(t, 1);
    assert!((w.pose_changes[1] - executed[0].pose_change.y).abs() < 1e-5);
    // The same directory is a capture directory for training (one dataset per robot).
    let sources = hint_models::data::expand_captures(std::slice::from_ref(&capture_dir)).unwrap();
    assert_eq!(sources, vec![capture_dir.join("car")]);
    let s = hint_models::data::Source::load(&sources[0], 4).unwrap();
    assert!(s.train_len() > 0);
    // A robot's dynamics model trains from its reports (hint-train, as a team would run it).
    let train =
        std::env::current_exe().unwrap().parent().unwrap().parent().unwrap().join("hint-train");
    assert!(train.exists(), "{} missing: run the workspace's tests", train.display());
    let out = Command::new(train)
        .args(["dynamics", "--data"])
        .arg(capture_dir.join("car"))
        .arg("--out")
        .arg(dir.path().join("dynamics-car"))
        .args(["--steps", "20", "--force"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(dir.path().join("dynamics-car/manifest.json").exists());
}

/// A `hint-server` process (the binary) capturing into `dir`, and its address.
fn start_server(dir: &Path) -> (Child, String) {
    start_server_with(dir.as_os_str(), &[])
}

/// A `hint-server` process capturing into `dir` (a path or URL), with `env` set.
fn start_server_with(dir: &std::ffi::OsStr, env: &[(&str, String)]) -> (Child, String) {
    let exe = std::env::current_exe().unwrap();
    let bin: PathBuf = exe.parent().unwrap().parent().unwrap().join("hint-server");
    assert!(bin.exists(), "{} missing: run the workspace's tests", bin.display());
    let mut child = Command::new(bin)
        .envs(env.iter().map(|(k, v)| (k, v)))
        .args(["--insecure", "--listen", "127.0.0.1:0", "--device", "cpu", "--capture"])
        .arg(dir)
        .args(["--capture-fraction", "1", "--capture-segment", "4", "--capture-shard-seconds", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut lines = std::io::BufReader::new(stdout).lines();
    let addr = loop {
        let line = lines.next().expect("the server printed its address").unwrap();
        if let Some(rest) = line.strip_prefix("hint-server listening on ") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    std::thread::spawn(move || for _ in lines {});
    (child, format!("http://{addr}"))
}

/// Plans and reports one step at a time for `how_long`.
fn plan_and_report(url: &str, how_long: Duration) -> usize {
    let rt = runtime();
    let mut c = rt
        .block_on(Client::connect(
            url,
            ClientConfig { timeout: Duration::from_secs(20), ..ClientConfig::default() },
        ))
        .unwrap();
    let mut r = c.reporter();
    let start = Instant::now();
    let mut n = 0;
    while start.elapsed() < how_long {
        let req = pb::PlanRequest {
            robot: "car".into(),
            image: Some(hint_client::image(vec![(n % 200) as u8; 54 * 96 * 3])),
            goal: Some(pb::Goal { x: 0.0, y: 4.0, radius: 0.5 }),
            mppi: Some(pb::MppiParams { samples: 128, ..Default::default() }),
            ..Default::default()
        };
        let Ok(plan) = rt.block_on(c.plan(req)) else { break };
        let report = pb::StepReport {
            plan_id: plan.plan_id,
            action: plan.first_action,
            dy: 0.2,
            ..Default::default()
        };
        if rt.block_on(r.send(report)).is_err() {
            break;
        }
        n += 1;
    }
    let _ = rt.block_on(r.finish());
    n
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill").args([sig, &child.id().to_string()]).status().unwrap();
    assert!(ok.success());
}

fn files(dir: &Path, suffix: &str) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    entries.map(|e| e.unwrap().path()).filter(|p| p.to_string_lossy().ends_with(suffix)).collect()
}

#[test]
fn sigterm_writes_every_shard_whole_and_sigkill_leaves_no_half_file_under_a_final_name() {
    let dir = tempfile::tempdir().unwrap();
    // SIGTERM: the server answers what it admitted, joins what was reported and writes it all.
    let term = dir.path().join("term");
    let (mut server, url) = start_server(&term);
    let n = plan_and_report(&url, Duration::from_secs(3));
    assert!(n >= 8, "{n} plans");
    signal(&server, "-TERM");
    assert!(server.wait().unwrap().success());
    assert!(files(&term.join("car"), PARTIAL_SUFFIX).is_empty());
    let d = Dataset::load(&term.join("car")).unwrap();
    let reported = (0..d.len()).filter(|&t| !d.done[t]).count();
    // Every plan was reported: all of them are rows (a last unreported one at most is not).
    assert!(reported + 1 >= n && reported <= n, "{reported} rows of {n} plans");

    // SIGKILL mid-drive: shards under their final names are whole; at most the open one is lost.
    let kill = dir.path().join("kill");
    let (mut server, url) = start_server(&kill);
    let u = url.clone();
    let driving = std::thread::spawn(move || plan_and_report(&u, Duration::from_secs(30)));
    std::thread::sleep(Duration::from_millis(3500));
    signal(&server, "-KILL");
    let _ = server.wait();
    let n = driving.join().unwrap();
    let shards = files(&kill.join("car"), SHARD_SUFFIX);
    assert!(!shards.is_empty(), "shards are written every second");
    let d = Dataset::load(&kill.join("car")).unwrap();
    let kept = (0..d.len()).filter(|&t| !d.done[t]).count();
    assert!(kept > 0 && kept <= n, "{kept} of {n}");
    // A restart clears any half-written shard the kill left.
    let (mut server, url) = start_server(&kill);
    assert!(files(&kill.join("car"), PARTIAL_SUFFIX).is_empty());
    // Serving (its signal handlers are in place) before it is stopped.
    assert!(plan_and_report(&url, Duration::from_millis(500)) > 0);
    signal(&server, "-TERM");
    assert!(server.wait().unwrap().success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_that_fails_mid_run_stops_capture_and_planning_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let capture_dir = dir.path().join("capture");
    let config = ServerConfig {
        device: DeviceChoice::Cpu,
        capture: Some(CaptureConfig {
            fraction: 1.0,
            segment: 2,
            shard_age: Duration::from_millis(300),
            ..CaptureConfig::new(capture_dir.to_str().unwrap())
        }),
        ..ServerConfig::default()
    };
    let server = Server::new(config).unwrap().spawn("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let capture = server.handle.capture().unwrap();
    let url = server.url();
    // A first shard is written; then the robot's folder becomes a file, as a full disk or a
    // vanished mount makes every later write fail.
    let u = url.clone();
    tokio::task::spawn_blocking(move || plan_and_report(&u, Duration::from_secs(2))).await.unwrap();
    let start = Instant::now();
    while capture.written.shards.load(std::sync::atomic::Ordering::Relaxed) == 0 {
        assert!(start.elapsed() < Duration::from_secs(20), "no shard written");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    std::fs::remove_dir_all(capture_dir.join("car")).unwrap();
    std::fs::write(capture_dir.join("car"), b"not a directory").unwrap();
    let u = url.clone();
    let n = tokio::task::spawn_blocking(move || plan_and_report(&u, Duration::from_secs(3)))
        .await
        .unwrap();
    assert!(n >= 8, "planning went on: {n} plans");
    let u = url.clone();
    let n = tokio::task::spawn_blocking(move || plan_and_report(&u, Duration::from_secs(1)))
        .await
        .unwrap();
    assert!(n >= 2, "and goes on after capture stopped: {n} plans");
    assert!(capture.dropped() > 0, "later captures are counted as dropped");
    server.stop().await.unwrap();
}

/// A local S3 server (moto's), killed when dropped.
struct S3Server {
    child: Child,
    endpoint: String,
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts moto's S3 server from `$HINT_PYTHON` (default `python3`) and creates `bucket` in it;
/// `None` where that Python has no moto (a failure instead under `HINT_REQUIRE_S3`,
/// [`common::python_with`]).
fn s3_server(bucket: &str) -> Option<S3Server> {
    let python = common::python_with(
        "moto.server",
        "HINT_REQUIRE_S3",
        "capture_goes_to_an_s3_bucket_whole",
        "pip install -r tests/requirements-s3.txt",
    )?;
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let child = Command::new(&python)
        .args(["-m", "moto.server", "-H", "127.0.0.1", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let server = S3Server { child, endpoint: format!("http://127.0.0.1:{port}") };
    // Create the bucket once the server listens (moto takes no credentials for it).
    let start = Instant::now();
    loop {
        use std::io::{Read, Write};
        if let Ok(mut c) = std::net::TcpStream::connect(("127.0.0.1", port)) {
            let req = format!(
                "PUT /{bucket} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\n\
                 Connection: close\r\n\r\n"
            );
            let mut answer = String::new();
            if c.write_all(req.as_bytes()).is_ok() && c.read_to_string(&mut answer).is_ok() {
                assert!(answer.starts_with("HTTP/1.1 200"), "creating the bucket: {answer}");
                return Some(server);
            }
        }
        assert!(start.elapsed() < Duration::from_secs(30), "moto did not start on port {port}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn capture_goes_to_an_s3_bucket_whole() {
    let Some(s3) = s3_server("hint-capture") else { return };
    let env = [
        ("AWS_ENDPOINT", s3.endpoint.clone()),
        ("AWS_ALLOW_HTTP", "true".to_string()),
        ("AWS_ACCESS_KEY_ID", "test".to_string()),
        ("AWS_SECRET_ACCESS_KEY", "test".to_string()),
        ("AWS_REGION", "us-east-1".to_string()),
    ];
    let (mut server, url) = start_server_with("s3://hint-capture/fleet/a".as_ref(), &env);
    let n = plan_and_report(&url, Duration::from_secs(3));
    assert!(n >= 8, "{n} plans");
    signal(&server, "-TERM");
    assert!(server.wait().unwrap().success());

    // What the bucket holds under the prefix, copied down as `aws s3 sync` would.
    #[allow(deprecated)] // ring: the provider the server uses (decision 035)
    let _ = rustls::crypto::ring::default_provider().install_default();
    let store = object_store::aws::AmazonS3Builder::new()
        .with_endpoint(&s3.endpoint)
        .with_allow_http(true)
        .with_bucket_name("hint-capture")
        .with_access_key_id("test")
        .with_secret_access_key("test")
        .with_region("us-east-1")
        .build()
        .unwrap();
    let local = tempfile::tempdir().unwrap();
    let rt = runtime();
    let names = rt.block_on(async {
        use object_store::{ObjectStore, ObjectStoreExt};
        use tokio_stream::StreamExt;
        let prefix = object_store::path::Path::from("fleet/a");
        let mut listed = store.list(Some(&prefix));
        let mut names = Vec::new();
        while let Some(m) = listed.next().await {
            let m = m.unwrap();
            let key = m.location.as_ref().strip_prefix("fleet/a/").unwrap().to_string();
            let bytes = store.get(&m.location).await.unwrap().bytes().await.unwrap();
            let path = local.path().join(&key);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, bytes).unwrap();
            names.push(key);
        }
        names
    });
    assert!(names.iter().any(|k| k == "capture.json"), "{names:?}");
    assert!(names.iter().all(|k| !k.ends_with(PARTIAL_SUFFIX)), "{names:?}");
    assert!(names.iter().any(|k| k.starts_with("car/") && k.ends_with(SHARD_SUFFIX)), "{names:?}");
    let d = Dataset::load(&local.path().join("car")).unwrap();
    let reported = (0..d.len()).filter(|&t| !d.done[t]).count();
    assert!(reported + 1 >= n && reported <= n, "{reported} rows of {n} plans");
}
