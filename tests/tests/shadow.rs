//! Shadow evaluation and promotion end to end: a server judges a candidate repository on what
//! its robots reported, ranks a better and a worse candidate correctly (the worse one is the
//! served perception model with its weights shuffled), and promotes the better one, after which
//! every response carries its version.

use std::path::Path;
use std::time::{Duration, Instant};

use hint_client::{Client, ClientConfig, pb};
use hint_server::service::capture::CaptureConfig;
use hint_server::service::{DeviceChoice, Server, ServerConfig, ShadowConfig};
use hint_sim::closed_loop::{Scenario, run_episode_recorded};
use hint_sim::dataset::Step;

/// The shipped perception model's version.
fn shipped_version(repo: &Path) -> String {
    hint_format::repo::read_manifest(&repo.join("perception")).unwrap().version
}

/// A copy of `base` whose perception weights are permuted within each tensor (a model that
/// predicts nothing useful), as version `<its version>-shuffled`.
fn shuffled_repository(base: &Path, into: &Path) {
    std::fs::create_dir_all(into).unwrap();
    for e in std::fs::read_dir(base).unwrap() {
        let e = e.unwrap();
        if e.file_name() != "perception" {
            std::os::unix::fs::symlink(
                std::fs::canonicalize(e.path()).unwrap(),
                into.join(e.file_name()),
            )
            .unwrap();
        }
    }
    let p = into.join("perception");
    std::fs::create_dir_all(&p).unwrap();
    for f in ["config.json", "manifest.json"] {
        std::fs::copy(base.join("perception").join(f), p.join(f)).unwrap();
    }
    let bytes = std::fs::read(base.join("perception/weights.safetensors")).unwrap();
    let tensors = hint_format::weights::decode(&bytes).unwrap();
    let mut state = 12345u64;
    let shuffled: Vec<_> = tensors
        .into_values()
        .map(|mut t| {
            for i in (1..t.data.len()).rev() {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                t.data.swap(i, (state >> 33) as usize % (i + 1));
            }
            t
        })
        .collect();
    std::fs::write(
        p.join("weights.safetensors"),
        hint_format::weights::encode(&shuffled, Default::default()),
    )
    .unwrap();
    let manifest = p.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    m["version"] = format!("{}-shuffled", shipped_version(base)).into();
    std::fs::write(&manifest, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    hint_format::repo::seal(&p).unwrap();
}

/// A server on `served` capturing every plan, with `candidate` in its shadow; `fleet-admin`
/// may plan and promote.
async fn server(
    served: &Path,
    candidate: &Path,
    capture: &Path,
) -> hint_server::service::LocalServer {
    let tokens = capture.with_extension("tokens.toml");
    let entry =
        hint_server::service::auth::credentials_entry("fleet-admin", &["plan", "admin"], TOKEN);
    std::fs::write(&tokens, entry).unwrap();
    let config = ServerConfig {
        models: served.to_path_buf(),
        device: DeviceChoice::Cpu,
        tokens: Some(tokens),
        capture: Some(CaptureConfig {
            fraction: 1.0,
            ..CaptureConfig::new(capture.to_str().unwrap())
        }),
        shadow: Some(ShadowConfig { repository: candidate.to_path_buf(), plan_fraction: 0.2 }),
        ..ServerConfig::default()
    };
    Server::new(config).unwrap().spawn("127.0.0.1:0".parse().unwrap()).await.unwrap()
}

const TOKEN: &str = "fleet-admin-token";

fn config() -> ClientConfig {
    ClientConfig {
        timeout: Duration::from_secs(30),
        token: Some(TOKEN.into()),
        ..ClientConfig::default()
    }
}

/// Cars drive exploring episodes in rooms and report every step: `episodes` of them, and more
/// (up to four times as many) until one has bumped, so that the collision AUC is defined on any
/// CPU (which episodes bump depends on the evaluator's last bits: AVX-512, AVX2 or neither).
fn drive(url: &str, episodes: usize) {
    let rt =
        tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let cfg = config();
    let client = rt.block_on(Client::connect(url, cfg)).unwrap();
    let mut planner = hint_robot::GrpcPlanner::new(client, rt.handle().clone(), "car", 256);
    let mut reporter = hint_robot::OutcomeReporter::new(&mut planner);
    let scenarios =
        Scenario::fixed(hint_sim::EnvKind::Room, 123, hint_sim::RobotKind::Car, 4 * episodes);
    let mut bumped = false;
    for (i, s) in scenarios.iter().enumerate() {
        if i >= episodes && bumped {
            break;
        }
        let mut rec = |row: Step| reporter.row(&row).map_err(|e| e.to_string());
        let e = run_episode_recorded(s, &mut planner, i as u64, 0.6, Some(&mut rec)).unwrap();
        bumped |= e.collided;
    }
    reporter.finish().unwrap();
}

/// The shadow's report once it has judged every episode the fleet drove (the capture writer
/// joins the last of them at shutdown of the drive's reports).
fn settled(local: &hint_server::service::LocalServer) -> pb::ShadowReport {
    let shadow = local.handle.shadow().unwrap();
    let start = Instant::now();
    let mut last = (u64::MAX, Instant::now());
    loop {
        let r = shadow.report();
        if r.episodes != last.0 {
            last = (r.episodes, Instant::now());
        } else if last.1.elapsed() > Duration::from_secs(12)
            || start.elapsed() > Duration::from_secs(240)
        {
            return r;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn model<'a>(r: &'a pb::ShadowReport, role: &str) -> &'a pb::ShadowModel {
    r.models.iter().find(|m| m.role == role).unwrap_or_else(|| panic!("no {role} in {r:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadow_ranks_a_better_and_a_worse_candidate_and_promotes_the_better() {
    let dir = tempfile::tempdir().unwrap();
    let good = hint_engine::models::default_repository();
    let bad = dir.path().join("shuffled");
    shuffled_repository(&good, &bad);

    // The served model is good, the candidate worse.
    let local = server(&good, &bad, &dir.path().join("c1")).await;
    let url = local.url();
    tokio::task::spawn_blocking(move || drive(&url, 4)).await.unwrap();
    let report = tokio::task::block_in_place(|| settled(&local));
    let (s, c) = (model(&report, "served"), model(&report, "candidate"));
    let version = shipped_version(&good);
    assert_eq!(
        (s.perception_version.clone(), c.perception_version.clone()),
        (version.clone(), format!("{version}-shuffled"))
    );
    assert!(s.windows > 50 && s.windows == c.windows, "{report:?}");
    assert!(s.collisions > 0, "the exploring drives bumped: {report:?}");
    assert!(
        s.auc > c.auc && s.brier < c.brier,
        "served {} / {}, candidate {} / {}",
        s.auc,
        s.brier,
        c.auc,
        c.brier
    );
    assert_eq!(hint_experiments::flywheel::verdict(&report, 50, 1), Ok(false));
    assert!(report.plans_compared > 0);
    local.stop().await.unwrap();

    // Served worse, the candidate better: the rule promotes it, and it answers from then on.
    let local = server(&bad, &good, &dir.path().join("c2")).await;
    let url = local.url();
    let u = url.clone();
    tokio::task::spawn_blocking(move || drive(&u, 4)).await.unwrap();
    let report = tokio::task::block_in_place(|| settled(&local));
    let (s, c) = (model(&report, "served"), model(&report, "candidate"));
    assert!(c.auc > s.auc && c.brier < s.brier, "{report:?}");
    // The shuffled model crashes at once: fewer windows per episode.
    assert_eq!(hint_experiments::flywheel::verdict(&report, 10, 1), Ok(true));
    let mut client = Client::connect(&url, config()).await.unwrap();
    // The Shadow RPC says what the handle says.
    assert_eq!(client.shadow().await.unwrap().episodes, report.episodes);
    let promoted = client.promote().await.unwrap();
    assert_eq!(promoted.perception_version, version);
    let req = pb::PlanRequest {
        robot: "car".into(),
        image: Some(hint_client::image(vec![100; 54 * 96 * 3])),
        goal: Some(pb::Goal { x: 0.0, y: 3.0, radius: 0.5 }),
        mppi: Some(pb::MppiParams { samples: 128, ..Default::default() }),
        ..Default::default()
    };
    assert_eq!(client.plan(req).await.unwrap().perception_version, version);
    let again = client.promote().await.unwrap_err().to_string();
    assert!(again.contains("promoted"), "{again}");
    local.stop().await.unwrap();
}
