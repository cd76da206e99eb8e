//! `hint-bench load`: how large a fleet one server holds. N simulated robots on loopback send
//! Plan requests at a fixed rate each, open loop (a late answer does not delay the next request),
//! each with a deadline of one period, against one server in this process. Reports the achieved
//! rate, latency percentiles, deadline misses, rejections and the mean batch size; `--search`
//! finds the largest N whose p99 stays under a bound, for each sample count and with batching
//! on and off. `--flood F` adds one robot sending F times the rate beside the fleet and measures
//! the fleet with and without it (fairness: the server caps each identity's queue share);
//! long runs (`--duration 600`, a soak) report p99 per window of time, errors by status code,
//! and the process's resident memory and open file descriptors at start and end.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::bail;
use clap::Args;
use hint_client::{Client, ClientConfig, ClientError, image, pb};
use hint_engine::eval::cpu::Precision;
use hint_engine::eval::device::{DeviceChoice, Ensemble};
use hint_experiments::paced;
use hint_server::service::capture::CaptureConfig;
use hint_server::service::{Server, ServerConfig};
use hint_sim::{Camera, EnvKind, RobotKind, RobotSim, World};
use rand::SeedableRng;
use serde_json::{Value, json};
use tokio::sync::Mutex;

use crate::percentile;

/// Arguments of `hint-bench load`.
#[derive(Args, Clone)]
pub struct LoadArgs {
    /// Simulated robots (a mixed fleet: jackal, car, drone-fast, jackal-limited, ...).
    #[arg(long, default_value_t = 32)]
    robots: usize,
    /// Plan requests per second per robot.
    #[arg(long, default_value_t = 5.0)]
    rate: f64,
    /// Samples per plan (MPPI).
    #[arg(long, default_value_t = 1024)]
    samples: u32,
    /// Seconds of load per measurement (after 1 s of warm-up that is not counted).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Largest batch (1 turns batching off).
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// Search the largest N with p99 under --p99-bound-ms for each of --search-samples,
    /// batching on (max batch 16) and off, instead of one measurement.
    #[arg(long)]
    search: bool,
    /// Sample counts the search tries, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1024,4096")]
    search_samples: Vec<u32>,
    /// The p99 bound of the search, milliseconds (failed requests count as over it).
    #[arg(long, default_value_t = 100.0)]
    p99_bound_ms: f64,
    /// Let the search count plans the server degraded (planned with fewer samples than asked,
    /// to meet their deadlines) as held. By default a fleet is held at K only when at most 1 %
    /// of its plans were degraded: an overloaded server answers nearly every request in time at
    /// fewer samples, so counting them would find the fleet the floor holds, not K.
    #[arg(long)]
    search_allow_degraded: bool,
    /// Largest N the search tries.
    #[arg(long, default_value_t = 128)]
    max_robots: usize,
    /// Measure each N the search tries this many times and count it held when more than half
    /// held: on a shared host one slow minute can fail a fleet that holds, and the search then
    /// bisects below it. An N stops being measured once a majority either way is reached; each
    /// repeat costs a whole measurement.
    #[arg(long, default_value_t = 1)]
    search_repeats: usize,
    /// Evaluator of the server: auto, cpu or gpu.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceChoice,
    /// The server's CPU evaluator arithmetic: fp32, bf16 (needs avx512_bf16) or auto (bf16
    /// where it is faster, AMX or AMD's avx512_bf16, as hint-server).
    #[arg(long, value_enum, default_value = "auto")]
    precision: Precision,
    /// The server's test-time ensemble (as hint-server).
    #[arg(long, value_enum, default_value = "tuned")]
    ensemble: Ensemble,
    /// Add one flooding robot sending this many times --rate (its own connection, so its
    /// own identity), and measure the fleet with and without it.
    #[arg(long)]
    flood: Option<f64>,
    /// Most requests one identity may hold in the server's queue (the server's
    /// --max-queued-per-identity).
    #[arg(long, default_value_t = 8)]
    max_queued_per_identity: usize,
    /// The server's --max-rate-per-identity (plans per second; 0: no limit).
    #[arg(long, default_value_t = 0.0)]
    max_rate_per_identity: f64,
    /// Of the --robots, this many drive closed loop instead of sending open-loop requests:
    /// dev-world episodes through the server, one plan per period with that deadline, the
    /// previous plan's next step when an answer is missing. The fleet's success is then
    /// measured twice, calm (the drivers alone) and loaded (beside the others), on the same
    /// episodes; the load runs until the drivers finish (--duration is not used).
    #[arg(long, default_value_t = 0)]
    drive: usize,
    /// Episodes per driving robot (fixed scenarios in its robot's home: the room for cars, the
    /// city for the others).
    #[arg(long, default_value_t = 3)]
    drive_episodes: usize,
    /// First dev world of the drivers (driver i drives world FIRST + i / 4).
    #[arg(long, default_value_t = 0)]
    drive_first_world: u64,
    /// Width of the p99-over-time windows, seconds.
    #[arg(long, default_value_t = 30.0)]
    window_s: f64,
    /// Draw fleet size against p99 from two `--search --json` outputs instead of measuring:
    /// BEFORE and AFTER (dashed and solid), one panel per sample count, into --chart-out.
    #[arg(long, num_args = 2, value_names = ["BEFORE", "AFTER"])]
    chart: Option<Vec<std::path::PathBuf>>,
    /// Where --chart draws (PNG).
    #[arg(long, default_value = "load-search.png")]
    chart_out: std::path::PathBuf,
    /// Capture plans on the server into DIR (`hint-server --capture`), and have every robot
    /// report each answered plan's step (the Report RPC), as a fleet that teaches the server.
    #[arg(long, value_name = "DIR")]
    capture: Option<std::path::PathBuf>,
    /// Share of plans the server captures with --capture.
    #[arg(long, default_value_t = 0.1)]
    capture_fraction: f64,
    /// Measure the fleet with capture off and on, alternating in ABBA order, --pairs times each
    /// (capture into --capture, or a temporary directory), and give the medians and their ratios.
    #[arg(long)]
    capture_compare: bool,
    /// With --capture: the robots do not report their steps (to tell the reports' cost from the
    /// capture's; nothing is joined, so nothing is written).
    #[arg(long)]
    no_reports: bool,
    /// Measurements of each setting for --capture-compare.
    #[arg(long, default_value_t = 2)]
    pairs: usize,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// Fleet size against p99 (every request counted, refused ones as over the bound) of two
/// searches, before (thin) and after (thick), a panel per sample count, batching on and off;
/// hollow markers where more than 1 % of the plans were degraded.
fn chart(before: &Value, after: &Value, bound: f64, path: &std::path::Path) -> anyhow::Result<()> {
    use plotters::prelude::*;
    hint_models::plot::register_font();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("{}: {e}", path.display());
    let root = BitMapBackend::new(path, (1200, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let panels = root.split_evenly((1, 2));
    // (robots, p99, more than 1 % of the plans degraded)
    let measured = |run: &Value, k: u64, batching: bool| -> Vec<(f64, f64, bool)> {
        let mut v: Vec<(f64, f64, bool)> = run["measurements"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|m| {
                m["samples"].as_u64() == Some(k) && m["batching"].as_bool() == Some(batching)
            })
            .map(|m| {
                let p99 = m["p99_all_ms"].as_f64().unwrap_or(10_000.0).min(10_000.0);
                let sent = m["sent"].as_u64().unwrap_or(0);
                let degraded = m["degraded"].as_u64().unwrap_or(0) * 100 > sent;
                (m["robots"].as_f64().unwrap_or(0.0), p99.max(1.0), degraded)
            })
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v
    };
    let points = |run: &Value, k: u64, batching: bool| -> Vec<(f64, f64)> {
        measured(run, k, batching).into_iter().map(|(n, p, _)| (n, p)).collect()
    };
    for (panel, k) in panels.iter().zip([1024u64, 4096]) {
        let all: Vec<(f64, f64)> = [before, after]
            .iter()
            .flat_map(|r| [true, false].map(|b| points(r, k, b)))
            .flatten()
            .collect();
        let max_n = all.iter().map(|p| p.0).fold(8.0, f64::max) * 1.05;
        let mut c = ChartBuilder::on(panel)
            .caption(
                format!("K = {k}: fleet at 5 Hz against p99 (hollow: > 1 % degraded)"),
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..max_n, (1.0..10_000.0).log_scale())
            .map_err(|e| err(&e))?;
        c.configure_mesh().x_desc("robots").y_desc("p99, ms (log)").draw().map_err(|e| err(&e))?;
        let bound_line = [(0.0, bound), (max_n, bound)];
        c.draw_series(LineSeries::new(bound_line, BLACK.mix(0.4)))
            .map_err(|e| err(&e))?
            .label(format!("{bound} ms"))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK.mix(0.4)));
        for (run, name, dashed) in [(before, "before", true), (after, "after", false)] {
            for (batching, colour) in
                [(true, RGBColor(30, 110, 230)), (false, RGBColor(230, 120, 30))]
            {
                let pts = points(run, k, batching);
                let label = format!("{name}, batching {}", if batching { "on" } else { "off" });
                let style = ShapeStyle::from(colour).stroke_width(if dashed { 1 } else { 3 });
                c.draw_series(LineSeries::new(pts.clone(), style))
                    .map_err(|e| err(&e))?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], style));
                // Filled: held at K; hollow: more than 1 % of the plans degraded.
                let marks = measured(run, k, batching).into_iter().map(|(n, p, degraded)| {
                    let style = if degraded { colour.stroke_width(1) } else { colour.filled() };
                    Circle::new((n, p), 3, style)
                });
                c.draw_series(marks).map_err(|e| err(&e))?;
            }
        }
        c.configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

const FLEET: [RobotKind; 4] =
    [RobotKind::Jackal, RobotKind::Car, RobotKind::DroneFast, RobotKind::JackalLimited];

/// The city the mixed fleet's frames are taken in.
pub(crate) fn city() -> World {
    World::generate(EnvKind::Urban, 1)
}

/// The goal every request of the mixed fleet asks for (the benchmarks time plans, not where they
/// lead).
pub(crate) fn fleet_goal() -> pb::Goal {
    pb::Goal { x: 1.0, y: 6.0, radius: 0.0 }
}

/// A camera frame and state of robot `i` of the mixed fleet, from a random free pose in the city.
pub(crate) fn observation(world: &World, i: usize) -> (RobotKind, Vec<u8>, Vec<f32>) {
    let robot = FLEET[i % FLEET.len()];
    let spec = robot.spec();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(i as u64);
    let pose = world.random_free_pose(spec.footprint_radius, spec.collides_above, &mut rng);
    let sim = RobotSim::new(robot, pose);
    let mut img = vec![0u8; hint_sim::IMAGE_BYTES];
    Camera::new(spec.camera).render(world, sim.pose, sim.camera_height(), &mut img);
    (robot, img, sim.state())
}

#[derive(Default)]
struct Tally {
    /// (seconds since the counted start, latency ms or infinity when it failed)
    series: Vec<(f64, f64)>,
    codes: std::collections::BTreeMap<String, usize>,
    latencies_ms: Vec<f64>,
    batches: Vec<f64>,
    sent: usize,
    ok: usize,
    late: usize,
    deadline: usize,
    rejected: usize,
    other: usize,
    /// Answers planned with fewer samples than asked (the server was too loaded).
    degraded: usize,
    /// Samples per round each answer was planned with.
    round_samples: Vec<f64>,
    /// What each answer's server timings say: waiting in the queue (gathering included) and
    /// computing (encodes and rollouts), milliseconds.
    queue_ms: Vec<f64>,
    compute_ms: Vec<f64>,
}

/// One measurement: N robots at `rate` Hz with K samples against a fresh server.
async fn measure(
    args: &LoadArgs,
    robots: usize,
    samples: u32,
    max_batch: usize,
) -> anyhow::Result<Value> {
    measure_with(args, robots, samples, max_batch, None, args.capture.as_deref()).await
}

/// Resident memory (MiB) and open file descriptors of this process (server and clients).
fn process_usage() -> (f64, usize) {
    let rss_kb = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse::<f64>().ok()))
        })
        .unwrap_or(f64::NAN);
    let fds = std::fs::read_dir("/proc/self/fd").map(|d| d.count()).unwrap_or(0);
    (rss_kb / 1024.0, fds)
}

/// Counts, success and latency percentiles of one tally (`robots` divides the rate).
fn summary(t: &Tally, duration: f64, robots: usize) -> Value {
    let mut lat = t.latencies_ms.clone();
    lat.sort_by(f64::total_cmp);
    let mut all = lat.clone();
    all.extend(std::iter::repeat_n(f64::INFINITY, t.sent - t.ok));
    all.sort_by(f64::total_cmp);
    json!({
        "sent": t.sent,
        "answered": t.ok,
        "success_rate": t.ok as f64 / t.sent.max(1) as f64,
        "achieved_hz": t.ok as f64 / duration / robots.max(1) as f64,
        "p50_ms": percentile(&lat, 0.5),
        "p95_ms": percentile(&lat, 0.95),
        "p99_ms": percentile(&lat, 0.99),
        // p99 over every request sent: a failed one counts as infinitely late.
        "p99_all_ms": finite_or_null(percentile(&all, 0.99)),
        "by_code": t.codes,
    })
}

/// p99 (over every request sent in the window, failures as infinite) per window of `w` seconds.
fn windows(series: &[(f64, f64)], w: f64, duration: f64) -> Vec<Value> {
    let n = (duration / w).ceil().max(1.0) as usize;
    (0..n)
        .map(|k| {
            let (a, b) = (k as f64 * w, (k + 1) as f64 * w);
            let mut v: Vec<f64> =
                series.iter().filter(|(t, _)| *t >= a && *t < b).map(|(_, ms)| *ms).collect();
            v.sort_by(f64::total_cmp);
            json!({
                "from_s": a,
                "sent": v.len(),
                "failed": v.iter().filter(|x| !x.is_finite()).count(),
                "p50_ms": finite_or_null(percentile(&v, 0.5)),
                "p99_ms": finite_or_null(percentile(&v, 0.99)),
            })
        })
        .collect()
}

/// One measurement, with a flooding robot at `flood` times the rate when given.
async fn measure_with(
    args: &LoadArgs,
    robots: usize,
    samples: u32,
    max_batch: usize,
    flood: Option<f64>,
    capture: Option<&std::path::Path>,
) -> anyhow::Result<Value> {
    let capture_config = capture.map(|dir| CaptureConfig {
        fraction: args.capture_fraction,
        ..CaptureConfig::new(dir.to_string_lossy())
    });
    let config = ServerConfig {
        device: args.device,
        precision: args.precision,
        ensemble: args.ensemble,
        max_batch,
        max_queue: 4 * robots.max(16),
        max_queued_per_identity: args.max_queued_per_identity,
        max_rate_per_identity: args.max_rate_per_identity,
        capture: capture_config,
        ..ServerConfig::default()
    };
    let server = Server::new(config)?;
    let handle = server.handle();
    let backend = handle.backend();
    let server_capture = handle.capture();
    let local = server.spawn("127.0.0.1:0".parse()?).await?;
    let url = local.url();
    let world = city();
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let tally = Arc::new(Mutex::new(Tally::default()));
    let flood_tally = Arc::new(Mutex::new(Tally::default()));
    let warmup = Duration::from_secs(1);
    let t0 = Instant::now() + warmup;
    let drivers = args.drive.min(robots);
    // With drivers the load lasts until they finish (`stop`), not --duration.
    let end = t0 + Duration::from_secs_f64(if drivers > 0 { 86_400.0 } else { args.duration });
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let driving: Vec<_> = (0..drivers)
        .map(|i| {
            let robot = FLEET[i % FLEET.len()];
            let list = paced::scenarios(
                robot,
                i,
                FLEET.len(),
                args.drive_first_world,
                args.drive_episodes,
            );
            let (url, rate) = (url.clone(), args.rate);
            let (tx, rx) = tokio::sync::oneshot::channel();
            std::thread::spawn(move || {
                std::thread::sleep(t0.saturating_duration_since(Instant::now()));
                let _ = tx.send(paced::drive(&url, robot, &list, rate, samples));
            });
            rx
        })
        .collect();
    // Usage once the fleet is connected and warm, and again as the load ends (still connected).
    // With the lane's busy time, whose growth over the counted time is the share it computed.
    let usage_start = {
        let handle = handle.clone();
        tokio::spawn(async move {
            tokio::time::sleep_until(t0.into()).await;
            (process_usage(), handle.busy(), Instant::now())
        })
    };
    let usage_end = (drivers == 0).then(|| {
        let handle = handle.clone();
        tokio::spawn(async move {
            tokio::time::sleep_until(end.into()).await;
            (process_usage(), handle.busy(), Instant::now())
        })
    });
    let mut tasks = Vec::new();
    let mut reporters = Vec::new();
    for i in drivers..robots + usize::from(flood.is_some()) {
        let flooder = i == robots;
        let stop = stop.clone();
        let (robot, img, state) = observation(&world, i);
        let period = match flood {
            Some(f) if flooder => period.div_f64(f),
            _ => period,
        };
        let tally = if flooder { flood_tally.clone() } else { tally.clone() };
        // One connection per robot, no retries: a refusal is counted, not hidden.
        let config = ClientConfig { timeout: period, attempts: 1, ..ClientConfig::default() };
        let client = Client::connect(&url, config).await?;
        // With capture, each answered plan's step is reported on the robot's report stream.
        let reports = match capture {
            Some(_) if !args.no_reports => {
                let (tx, mut rx) = tokio::sync::mpsc::channel::<pb::StepReport>(256);
                let mut reporter = client.reporter();
                reporters.push(tokio::spawn(async move {
                    while let Some(r) = rx.recv().await {
                        if reporter.send(r).await.is_err() {
                            break;
                        }
                    }
                    reporter.finish().await.ok()
                }));
                Some(tx)
            }
            _ => None,
        };
        tasks.push(tokio::spawn(async move {
            // Robots start spread over one period, as a real fleet's clocks would be.
            let offset = period.mul_f64(i as f64 / robots as f64);
            let mut ticker = tokio::time::interval_at((Instant::now() + offset).into(), period);
            ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
            // Finished requests are reaped every tick: a task's memory lives until its handle
            // is joined, and holding 3,000 handles per robot grew a 10-minute soak by 0.9 GiB.
            let mut inflight = tokio::task::JoinSet::new();
            let mut seed = 0u64;
            loop {
                let tick = ticker.tick().await.into_std();
                if tick >= end || stop.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                let req = pb::PlanRequest {
                    robot: robot.name().into(),
                    image: Some(image(img.clone())),
                    state: state.clone(),
                    goal: Some(fleet_goal()),
                    mppi: Some(pb::MppiParams { samples, ..Default::default() }),
                    seed,
                    ..Default::default()
                };
                seed += 1;
                let (mut c, tally, reports) = (client.clone(), tally.clone(), reports.clone());
                let counted = tick >= t0;
                // Open loop: each request in its own task, the ticker does not wait for it.
                while inflight.try_join_next().is_some() {}
                inflight.spawn(async move {
                    let sent = Instant::now();
                    let r = c.plan(req).await;
                    let ms = sent.elapsed().as_secs_f64() * 1e3;
                    if let (Some(tx), Ok(resp)) = (&reports, &r) {
                        let _ = tx.try_send(pb::StepReport {
                            plan_id: resp.plan_id.clone(),
                            action: resp.first_action.clone(),
                            dy: 0.2,
                            ..Default::default()
                        });
                    }
                    if !counted {
                        return;
                    }
                    let mut t = tally.lock().await;
                    t.sent += 1;
                    let at = sent.duration_since(t0).as_secs_f64();
                    let code = match &r {
                        Ok(_) => "Ok".to_string(),
                        Err(ClientError::Status(s)) => format!("{:?}", s.code()),
                        Err(e) => format!("client: {e}"),
                    };
                    *t.codes.entry(code).or_default() += 1;
                    t.series.push((at, if r.is_ok() { ms } else { f64::INFINITY }));
                    match r {
                        Ok(resp) => {
                            t.ok += 1;
                            t.latencies_ms.push(ms);
                            t.batches.push(resp.batch_size as f64);
                            t.round_samples.push(resp.round_samples as f64);
                            let timings = resp.timings.unwrap_or_default();
                            t.queue_ms.push(timings.queue_us as f64 / 1e3);
                            let compute_us = timings.encode_us + timings.rollout_us;
                            t.compute_ms.push(compute_us as f64 / 1e3);
                            if resp.degraded {
                                t.degraded += 1;
                            }
                            if ms > period.as_secs_f64() * 1e3 {
                                t.late += 1;
                            }
                        }
                        Err(ClientError::Status(s))
                            if s.code() == tonic::Code::DeadlineExceeded =>
                        {
                            t.deadline += 1
                        }
                        Err(ClientError::Status(s))
                            if s.code() == tonic::Code::ResourceExhausted =>
                        {
                            t.rejected += 1
                        }
                        Err(_) => t.other += 1,
                    }
                });
            }
            while inflight.join_next().await.is_some() {}
        }));
    }
    let mut driven = Vec::new();
    for d in driving {
        driven.extend(d.await.map_err(|_| anyhow::anyhow!("a driving robot's thread ended"))??);
    }
    let measured = if drivers > 0 { t0.elapsed().as_secs_f64() } else { args.duration };
    let usage_end_now = (drivers > 0).then(|| (process_usage(), handle.busy(), Instant::now()));
    if drivers > 0 {
        // The drivers are done: so is the load.
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
    for t in tasks {
        t.await?;
    }
    let (usage_start, busy_start, from) = usage_start.await?;
    let (usage_end, busy_end, to) = match usage_end {
        Some(u) => u.await?,
        None => usage_end_now.unwrap_or(((f64::NAN, 0), busy_start, from)),
    };
    let span = to.saturating_duration_since(from).as_secs_f64();
    let busy_share = (busy_end.saturating_sub(busy_start)).as_secs_f64() / span;
    let mut reported = pb::ReportSummary::default();
    for r in reporters {
        if let Some(s) = r.await? {
            reported.accepted += s.accepted;
            reported.uncaptured += s.uncaptured;
            reported.unknown += s.unknown;
            reported.invalid += s.invalid;
        }
    }
    local.stop().await?;
    let capture_out = match &server_capture {
        Some(c) => {
            use std::sync::atomic::Ordering::Relaxed;
            json!({
                "fraction": args.capture_fraction,
                "dropped": c.dropped(),
                "rows_written": c.written.rows.load(Relaxed),
                "shards_written": c.written.shards.load(Relaxed),
                "reports_joined": reported.accepted,
                "reports_not_captured": reported.uncaptured,
                "reports_unknown": reported.unknown,
                "reports_invalid": reported.invalid,
            })
        }
        None => Value::Null,
    };
    let t = tally.lock().await;
    let flooder = match flood {
        Some(f) => {
            let ft = flood_tally.lock().await;
            json!({ "rate_factor": f, "result": summary(&ft, args.duration, 1) })
        }
        None => Value::Null,
    };
    let mean_batch = t.batches.iter().sum::<f64>() / t.batches.len().max(1) as f64;
    let open_loop = robots - drivers;
    let mut out = summary(&t, measured, open_loop.max(1));
    let extra = json!({
        "robots": robots,
        "open_loop_robots": open_loop,
        "driving": (drivers > 0).then(|| paced::summary(&driven)),
        "rate_hz": args.rate,
        "samples": samples,
        "max_batch": max_batch,
        "batching": max_batch > 1,
        "duration_s": measured,
        "backend": backend,
        "achieved_total_hz": t.ok as f64 / measured,
        "deadline_misses": t.deadline + t.late,
        "rejected": t.rejected,
        "errors": t.other,
        "mean_batch": mean_batch,
        "degraded": t.degraded,
        "round_samples_p50": finite_or_null(percentile(&sorted(&t.round_samples), 0.5)),
        "round_samples_min": t.round_samples.iter().cloned().fold(f64::INFINITY, f64::min),
        "server_queue_ms_p50": finite_or_null(percentile(&sorted(&t.queue_ms), 0.5)),
        "server_compute_ms_p50": finite_or_null(percentile(&sorted(&t.compute_ms), 0.5)),
        // The share of the counted time the server's interactive lane spent planning batches:
        // near 1 the server is bound by compute, well below it by something else.
        "server_busy_share": finite_or_null(busy_share),
        "flooder": flooder,
        "capture": capture_out,
        "windows": windows(&t.series, args.window_s, measured),
        "rss_mib_after_warmup_and_at_end": [usage_start.0, usage_end.0],
        "open_fds_after_warmup_and_at_end": [usage_start.1, usage_end.1],
    });
    if let (Some(o), Value::Object(e)) = (out.as_object_mut(), extra) {
        o.extend(e);
    }
    Ok(out)
}

fn sorted(v: &[f64]) -> Vec<f64> {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v
}

fn finite_or_null(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

/// Whether a measurement holds the bound: p99 over all sent requests under it and, unless
/// `allow_degraded`, at most 1 % of them planned with fewer samples than asked.
fn holds(m: &Value, bound: f64, allow_degraded: bool) -> bool {
    let sent = m["sent"].as_u64().unwrap_or(0);
    let degraded = m["degraded"].as_u64().unwrap_or(0);
    m["p99_all_ms"].as_f64().is_some_and(|p| p < bound)
        && sent > 0
        && (allow_degraded || degraded * 100 <= sent)
}

/// Whether more than half of a probe's repeats held.
fn majority(held: &[bool]) -> bool {
    2 * held.iter().filter(|h| **h).count() > held.len()
}

/// Whether the first repeats of `repeats` already hold a majority either way.
fn decided(held: &[bool], repeats: usize) -> bool {
    let yes = held.iter().filter(|h| **h).count();
    2 * yes > repeats || 2 * (held.len() - yes) >= repeats
}

/// The largest N in [1, max] that holds the bound: doubling, then bisection, each N measured
/// `--search-repeats` times and held by the majority ([`majority`]).
async fn search(
    args: &LoadArgs,
    samples: u32,
    max_batch: usize,
    trace: &mut Vec<Value>,
) -> anyhow::Result<Value> {
    let probe = |n: usize| {
        let args = args.clone();
        async move { measure(&args, n, samples, max_batch).await }
    };
    let (mut good, mut bad) = (0usize, args.max_robots + 1);
    let mut best = Value::Null;
    let mut n = 4usize.min(args.max_robots);
    while n < bad {
        // This N's measurements that held, and whether each repeat held. Repeats stop once a
        // majority either way is reached: the rest could not change it.
        let (mut kept, mut held) = (Vec::new(), Vec::new());
        while held.len() < args.search_repeats && !decided(&held, args.search_repeats) {
            let m = probe(n).await?;
            report_line(&m);
            let ok = holds(&m, args.p99_bound_ms, args.search_allow_degraded);
            held.push(ok);
            if ok {
                kept.push(m.clone());
            }
            trace.push(m);
        }
        if majority(&held) {
            good = n;
            // The held measurement with the median p99, as the one reported.
            kept.sort_by(|a, b| {
                let p = |m: &Value| m["p99_all_ms"].as_f64().unwrap_or(f64::INFINITY);
                p(a).total_cmp(&p(b))
            });
            best = kept.swap_remove(kept.len() / 2);
            if bad > args.max_robots {
                n = (2 * n).min(args.max_robots);
                if n == good {
                    break;
                }
                continue;
            }
        } else {
            bad = n;
        }
        if bad - good <= 1 {
            break;
        }
        // Bisect to within 2 robots (each probe costs a whole measurement).
        if bad - good <= 2 {
            n = good + 1;
        } else {
            n = (good + bad) / 2;
        }
    }
    Ok(json!({
        "samples": samples,
        "batching": max_batch > 1,
        "max_batch": max_batch,
        "largest_robots": good,
        "repeats": args.search_repeats,
        "at_largest": best,
    }))
}

/// One measurement as a line on stderr (progress; stdout keeps the JSON clean).
fn report_line(m: &Value) {
    eprintln!(
        "N = {:>3}, K = {:>4}, batching {:>3}: {:>6.2} Hz/robot, p50 {:>7.1} ms, p95 {:>7.1}, p99 {:>7.1}, misses {:>4}, rejected {:>4}, mean batch {:.1}, degraded {} (samples p50 {}, min {}), in the server p50 {:.2} ms queued + {:.2} computing, busy {:.0} % of the time",
        m["robots"],
        m["samples"],
        if m["batching"].as_bool() == Some(true) { "on" } else { "off" },
        m["achieved_hz"].as_f64().unwrap_or(0.0),
        m["p50_ms"].as_f64().unwrap_or(f64::NAN),
        m["p95_ms"].as_f64().unwrap_or(f64::NAN),
        m["p99_ms"].as_f64().unwrap_or(f64::NAN),
        m["deadline_misses"],
        m["rejected"],
        m["mean_batch"].as_f64().unwrap_or(0.0),
        m["degraded"],
        m["round_samples_p50"],
        m["round_samples_min"],
        m["server_queue_ms_p50"].as_f64().unwrap_or(f64::NAN),
        m["server_compute_ms_p50"].as_f64().unwrap_or(f64::NAN),
        100.0 * m["server_busy_share"].as_f64().unwrap_or(f64::NAN),
    );
}

/// Runs the benchmark.
///
/// # Errors
/// Settings out of range, a server that does not start.
pub fn run(args: LoadArgs) -> anyhow::Result<()> {
    if let Some(files) = &args.chart {
        let read = |p: &std::path::PathBuf| -> anyhow::Result<Value> {
            let bytes = std::fs::read(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            serde_json::from_slice(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))
        };
        chart(&read(&files[0])?, &read(&files[1])?, args.p99_bound_ms, &args.chart_out)?;
        println!("drew {}", args.chart_out.display());
        return Ok(());
    }
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if args.robots == 0 || !positive(args.rate) || !positive(args.duration) || args.max_batch == 0 {
        bail!("--robots, --rate, --duration and --max-batch must be positive");
    }
    if args.search_repeats == 0 {
        bail!("--search-repeats must be at least 1 (each N measured once or more)");
    }
    if args.drive > args.robots {
        bail!(
            "--drive {} is more than --robots {}: the drivers are part of the fleet",
            args.drive,
            args.robots
        );
    }
    if args.drive > 0 && (args.search || args.flood.is_some() || args.capture_compare) {
        bail!(
            "--drive measures one fleet calm and loaded: not with --search, --flood or --capture-compare"
        );
    }
    if args.drive > 0 && args.drive_episodes == 0 {
        bail!("--drive-episodes must be at least 1");
    }
    let runtime = tokio::runtime::Runtime::new()?;
    let out = runtime.block_on(async {
        if args.search {
            let mut trace = Vec::new();
            let mut results = Vec::new();
            for &samples in &args.search_samples {
                for max_batch in [16usize, 1] {
                    results.push(search(&args, samples, max_batch, &mut trace).await?);
                }
            }
            anyhow::Ok(json!({
                "search": results,
                "rate_hz": args.rate,
                "p99_bound_ms": args.p99_bound_ms,
                "duration_s": args.duration,
                "criterion": if args.search_allow_degraded {
                    "p99 over every request sent (failed or refused ones count as over the bound)"
                } else {
                    "p99 over every request sent (failed or refused ones count as over the bound), \
                     and at most 1 % of them degraded (planned with fewer samples than asked)"
                },
                "measurements": trace,
                "machine": machine(),
            }))
        } else if let Some(f) = args.flood {
            let calm = measure(&args, args.robots, args.samples, args.max_batch).await?;
            report_line(&calm);
            let flooded = measure_with(&args, args.robots, args.samples, args.max_batch, Some(f), None).await?;
            report_line(&flooded);
            let ratio = |k: &str| {
                flooded[k].as_f64().zip(calm[k].as_f64()).map(|(a, b)| a / b)
            };
            let (p99, ok) = (ratio("p99_ms"), ratio("success_rate"));
            eprintln!(
                "fairness: the {} well-behaved robots' p99 x{:.2} and success x{:.3} beside one robot at {f}x their rate (it was answered {} of {} times: {:?})",
                args.robots,
                p99.unwrap_or(f64::NAN),
                ok.unwrap_or(f64::NAN),
                flooded["flooder"]["result"]["answered"],
                flooded["flooder"]["result"]["sent"],
                flooded["flooder"]["result"]["by_code"],
            );
            anyhow::Ok(json!({
                "without_flooder": calm,
                "with_flooder": flooded,
                "p99_ratio": p99,
                "success_ratio": ok,
                "machine": machine(),
            }))
        } else if args.capture_compare {
            capture_compare(&args).await
        } else if args.drive > 0 && args.robots > args.drive {
            drive_compare(&args).await
        } else {
            let m = measure(&args, args.robots, args.samples, args.max_batch).await?;
            report_line(&m);
            anyhow::Ok(m)
        }
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else if let Some(rows) = out["search"].as_array() {
        for r in rows {
            println!(
                "K = {:>4}, batching {:>3}: largest fleet at {} Hz with p99 < {} ms: {} robots",
                r["samples"],
                if r["batching"].as_bool() == Some(true) { "on" } else { "off" },
                args.rate,
                args.p99_bound_ms,
                r["largest_robots"]
            );
        }
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}

/// The drivers alone (calm), then beside the open-loop rest of --robots (loaded), on the same
/// episodes: the fleet's success and what the load did to its plans, with the paired
/// difference (episodes won and lost).
async fn drive_compare(args: &LoadArgs) -> anyhow::Result<Value> {
    let calm = measure(args, args.drive, args.samples, args.max_batch).await?;
    drive_line("calm", &calm);
    let loaded = measure(args, args.robots, args.samples, args.max_batch).await?;
    report_line(&loaded);
    drive_line("loaded", &loaded);
    let outcomes = |m: &Value| -> Vec<bool> {
        m["driving"]["outcomes"]
            .as_array()
            .map(|a| a.iter().map(|v| v.as_bool() == Some(true)).collect())
            .unwrap_or_default()
    };
    let (c, l) = (outcomes(&calm), outcomes(&loaded));
    let won = c.iter().zip(&l).filter(|(c, l)| !**c && **l).count();
    let lost = c.iter().zip(&l).filter(|(c, l)| **c && !**l).count();
    eprintln!(
        "paired: {won} episodes won and {lost} lost under load (of {})",
        c.len().min(l.len())
    );
    Ok(json!({
        "calm": calm,
        "loaded": loaded,
        "paired": { "won": won, "lost": lost, "episodes": c.len().min(l.len()) },
        "machine": machine(),
    }))
}

fn drive_line(label: &str, m: &Value) {
    let d = &m["driving"];
    let ci = |i: usize| 100.0 * d["success_wilson95"][i].as_f64().unwrap_or(f64::NAN);
    eprintln!(
        "{label}: {} robots ({} driving): success {}/{} (95 % {:.0}-{:.0} %), collisions {}, steps {}, missed {}, degraded {}, samples p50 {}",
        m["robots"],
        args_drivers(m),
        d["success"],
        d["episodes"],
        ci(0),
        ci(1),
        d["collisions"],
        d["steps"],
        d["missed_steps"],
        d["degraded_steps"],
        d["samples_p50"],
    );
}

fn args_drivers(m: &Value) -> u64 {
    m["robots"].as_u64().unwrap_or(0) - m["open_loop_robots"].as_u64().unwrap_or(0)
}

/// The fleet with capture off and on, alternating (off, on, off, on, ...), and the medians'
/// ratios: what capture and reports cost the fleet's latency.
async fn capture_compare(args: &LoadArgs) -> anyhow::Result<Value> {
    if args.pairs == 0 {
        bail!("--pairs must be at least 1");
    }
    let temp = tempfile::tempdir()?;
    let dir = args.capture.clone().unwrap_or_else(|| temp.path().join("capture"));
    let (mut off, mut on) = (Vec::new(), Vec::new());
    // ABBA order (off-on, then on-off, ...), so that neither setting always goes first.
    for pair in 0..args.pairs {
        for capture_on in [pair % 2 == 1, pair % 2 == 0] {
            let capture = capture_on.then_some(dir.as_path());
            let m = measure_with(args, args.robots, args.samples, args.max_batch, None, capture)
                .await?;
            report_line(&m);
            if capture_on { on.push(m) } else { off.push(m) }
        }
    }
    let median = |runs: &[Value], k: &str| {
        let v: Vec<f64> = runs.iter().filter_map(|m| m[k].as_f64()).collect();
        percentile(&sorted(&v), 0.5)
    };
    let ratio = |k: &str| median(&on, k) / median(&off, k);
    let dropped: u64 = on.iter().filter_map(|m| m["capture"]["dropped"].as_u64()).sum();
    eprintln!(
        "capture at {} robots x {} Hz, K = {}: p50 x{:.3}, p99 x{:.3} (medians of {} runs \
         each, alternating); {} plans or reports dropped",
        args.robots,
        args.rate,
        args.samples,
        ratio("p50_ms"),
        ratio("p99_ms"),
        args.pairs,
        dropped
    );
    Ok(json!({
        "robots": args.robots,
        "rate_hz": args.rate,
        "samples": args.samples,
        "capture_fraction": args.capture_fraction,
        "p50_ms_off": finite_or_null(median(&off, "p50_ms")),
        "p50_ms_on": finite_or_null(median(&on, "p50_ms")),
        "p99_ms_off": finite_or_null(median(&off, "p99_ms")),
        "p99_ms_on": finite_or_null(median(&on, "p99_ms")),
        "p50_ratio": finite_or_null(ratio("p50_ms")),
        "p99_ratio": finite_or_null(ratio("p99_ms")),
        "dropped": dropped,
        "off": off,
        "on": on,
        "machine": machine(),
    }))
}

/// The CPU model and core count, for the report.
pub(crate) fn machine() -> Value {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    json!({
        "cpu": cpu,
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
    })
}

#[cfg(test)]
mod tests {
    use super::holds;
    use serde_json::json;

    #[test]
    fn a_repeated_probe_is_held_by_its_majority() {
        use super::majority;
        assert!(majority(&[true]));
        assert!(!majority(&[false]));
        assert!(majority(&[true, false, true]), "one slow minute of three does not fail it");
        assert!(!majority(&[false, true, false]), "one lucky minute of three does not hold it");
        assert!(!majority(&[true, false]), "a tie is not a majority");
        assert!(!majority(&[]));
    }

    #[test]
    fn repeats_stop_once_the_majority_is_reached() {
        use super::decided;
        assert!(!decided(&[], 3));
        assert!(!decided(&[true], 3));
        assert!(decided(&[true, true], 3), "two of three held: the third cannot fail it");
        assert!(decided(&[false, false], 3), "two of three failed: the third cannot hold it");
        assert!(!decided(&[true, false], 3));
        assert!(decided(&[true], 1) && decided(&[false], 1));
        // With an even count a tie fails, so half failing decides it.
        assert!(decided(&[false, false], 4) && !decided(&[true, true], 4));
    }

    #[test]
    fn a_fleet_is_held_at_k_only_when_its_plans_were_planned_at_k() {
        let m = |p99: f64, degraded: u64| json!({ "p99_all_ms": p99, "sent": 1000, "degraded": degraded });
        assert!(holds(&m(80.0, 10), 100.0, false), "1 % degraded is held");
        assert!(!holds(&m(80.0, 11), 100.0, false), "more than 1 % is not, by default");
        assert!(holds(&m(80.0, 1000), 100.0, true), "unless degraded plans count");
        assert!(!holds(&m(120.0, 0), 100.0, true), "p99 over the bound");
        assert!(!holds(&json!({ "p99_all_ms": 1.0, "sent": 0 }), 100.0, true), "nothing sent");
    }
}
