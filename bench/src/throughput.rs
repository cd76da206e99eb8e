//! `hint-bench throughput`: plans per second through a real server (in this process, on a
//! loopback port) with C clients sending back to back, batching on and off in the same run. The
//! clients are the mixed fleet of `hint-bench load` (the same robots, frames and states), so this
//! closed-loop throughput and that open-loop search measure the same plans.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use clap::Args;
use hint_client::{Client, ClientConfig, image, pb};
use hint_server::service::{Server, ServerConfig};
use hint_sim::RobotKind;
use serde_json::json;

use crate::load::{city, fleet_goal, observation};
use crate::percentile;

/// Arguments of `hint-bench throughput`.
#[derive(Args)]
pub struct ThroughputArgs {
    /// Concurrent clients (robots), each sending its next request when the last is answered.
    #[arg(long, default_value_t = 8)]
    clients: usize,
    /// Samples per plan.
    #[arg(long, default_value_t = 1024)]
    samples: u32,
    /// Seconds per configuration.
    #[arg(long, default_value_t = 5.0)]
    duration: f64,
    /// Largest batch with batching on.
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// What a client sends: its robot, camera frame and state.
type Observation = (RobotKind, Vec<u8>, Vec<f32>);

async fn measure(
    args: &ThroughputArgs,
    fleet: &[Observation],
    max_batch: usize,
) -> anyhow::Result<serde_json::Value> {
    // Every client shares one connection, so one identity: its share of the queue must hold
    // all of them, or the server's per-identity limits (sized for one robot per identity)
    // refuse the clients past the eighth instead of measuring them.
    let d = ServerConfig::default();
    let clients = args.clients as f64;
    let server = Server::new(ServerConfig {
        max_batch,
        max_queue: args.clients.max(256),
        max_queued_per_identity: args.clients.max(d.max_queued_per_identity),
        max_queued_cost_per_identity: (clients * d.max_request_cost)
            .max(d.max_queued_cost_per_identity),
        max_queue_cost: (clients * d.max_request_cost).max(d.max_queue_cost),
        ..d
    })?;
    let running = server.spawn("127.0.0.1:0".parse()?).await?;
    let url = running.url();
    let client = Client::connect(
        &url,
        ClientConfig { timeout: Duration::from_secs(30), ..ClientConfig::default() },
    )
    .await?;
    let stop = Arc::new(AtomicBool::new(false));
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for (robot, img, state) in fleet.iter().cloned() {
        let (mut c, stop, samples) = (client.clone(), stop.clone(), args.samples);
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut batches = Vec::new();
            let mut seed = 0u64;
            while !stop.load(Ordering::Relaxed) {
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
                let t = Instant::now();
                let r = c.plan(req).await?;
                lat.push(t.elapsed().as_secs_f64() * 1e3);
                batches.push(r.batch_size as f64);
            }
            anyhow::Ok((lat, batches))
        }));
    }
    tokio::time::sleep(Duration::from_secs_f64(args.duration)).await;
    stop.store(true, Ordering::Relaxed);
    let (mut lat, mut batches) = (Vec::new(), Vec::new());
    for t in tasks {
        let (l, b) = t.await??;
        lat.extend(l);
        batches.extend(b);
    }
    let elapsed = t0.elapsed().as_secs_f64();
    running.stop().await?;
    lat.sort_by(f64::total_cmp);
    Ok(json!({
        "max_batch": max_batch,
        "plans": lat.len(),
        "plans_per_s": lat.len() as f64 / elapsed,
        "mean_batch": batches.iter().sum::<f64>() / batches.len().max(1) as f64,
        "p50_ms": percentile(&lat, 0.5),
        "p99_ms": percentile(&lat, 0.99),
    }))
}

/// Runs both configurations and prints them with their ratio.
///
/// # Errors
/// Server or client failures.
pub fn run(args: ThroughputArgs) -> anyhow::Result<()> {
    if args.clients == 0 || args.duration <= 0.0 {
        anyhow::bail!("--clients and --duration must be positive");
    }
    // The fleet `hint-bench load` measures, each client one of its robots with a camera frame and
    // state from the same city, so the two benchmarks' plans cost alike; taken once for both
    // configurations.
    let world = city();
    let fleet: Vec<Observation> = (0..args.clients).map(|i| observation(&world, i)).collect();
    let rt = tokio::runtime::Runtime::new()?;
    let off = rt.block_on(measure(&args, &fleet, 1))?;
    let on = rt.block_on(measure(&args, &fleet, args.max_batch))?;
    let gain =
        on["plans_per_s"].as_f64().unwrap_or(0.0) / off["plans_per_s"].as_f64().unwrap_or(f64::NAN);
    let out = json!({ "clients": args.clients, "samples": args.samples, "batching_off": off, "batching_on": on, "throughput_gain": gain });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        for (name, v) in
            [("batching off", &out["batching_off"]), ("batching on ", &out["batching_on"])]
        {
            println!(
                "{name}: {:.1} plans/s, mean batch {:.2}, p50 {:.1} ms, p99 {:.1} ms",
                v["plans_per_s"].as_f64().unwrap_or(0.0),
                v["mean_batch"].as_f64().unwrap_or(0.0),
                v["p50_ms"].as_f64().unwrap_or(0.0),
                v["p99_ms"].as_f64().unwrap_or(0.0)
            );
        }
        println!(
            "throughput gain from batching: {gain:.2}x ({} clients, K = {})",
            args.clients, args.samples
        );
    }
    Ok(())
}
