//! `hint-server`: serves plans for a fleet of robots over gRPC (`hint.planner.v1.Planner`), with
//! gRPC health and reflection, and Prometheus metrics on `--metrics`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use hint_server::service::{DeviceChoice, Server, ServerConfig};
use tokio::net::TcpListener;

/// The HInt planning server: one stateless process holding the shared perception model and every
/// robot's dynamics model. SIGHUP reloads the model repository; SIGTERM or ctrl-c stops accepting,
/// finishes admitted requests and exits.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Model repository (perception/ and dynamics/<robot>/); default: the shipped one.
    #[arg(long)]
    models: Option<PathBuf>,
    /// gRPC address (port 0 picks a free port and prints it).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Prometheus metrics address (`GET /metrics`); off unless given.
    #[arg(long)]
    metrics: Option<SocketAddr>,
    /// Evaluator: auto (a hardware GPU adapter if there is one, else the CPU evaluator), cpu, or
    /// gpu (the GPU evaluator on the best adapter, a software one such as llvmpipe included).
    /// With a GPU, a lost device switches the server to the CPU evaluator (logged, counted in
    /// hint_gpu_fallbacks_total); requests go on.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceChoice,
    /// Most requests evaluated together in one pass (1 turns batching off).
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// Longest a request waits for others to join its batch, milliseconds.
    #[arg(long, default_value_t = 2.0)]
    max_queue_delay_ms: f64,
    /// A batch stops gathering once no request arrived for this long, microseconds.
    #[arg(long, default_value_t = 300)]
    batch_gap_us: u64,
    /// Admitted requests waiting at most; beyond that RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = 64)]
    max_queue: usize,
    /// Most samples per round a request may ask for.
    #[arg(long, default_value_t = 16_384)]
    max_samples: usize,
    /// Largest message, bytes.
    #[arg(long, default_value_t = 1 << 20)]
    max_message_bytes: usize,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let a = Args::parse();
    if !(a.max_queue_delay_ms.is_finite() && a.max_queue_delay_ms >= 0.0) {
        anyhow::bail!("--max-queue-delay-ms must be a non-negative number");
    }
    let config = ServerConfig {
        models: a.models.unwrap_or_else(hint_engine::models::default_repository),
        device: a.device,
        max_batch: a.max_batch,
        max_queue_delay: Duration::from_secs_f64(a.max_queue_delay_ms / 1e3),
        batch_gap: Duration::from_micros(a.batch_gap_us),
        max_queue: a.max_queue,
        max_samples: a.max_samples,
        max_message_bytes: a.max_message_bytes,
        ..ServerConfig::default()
    };
    let server = Server::new(config.clone())?;
    let listener =
        TcpListener::bind(a.listen).await.with_context(|| format!("binding {}", a.listen))?;
    let metrics = match a.metrics {
        Some(addr) => Some(
            TcpListener::bind(addr).await.with_context(|| format!("binding --metrics {addr}"))?,
        ),
        None => None,
    };
    println!(
        "hint-server listening on {} (models {})",
        listener.local_addr()?,
        config.models.display()
    );
    if let Some(m) = &metrics {
        println!("metrics on http://{}/metrics", m.local_addr()?);
    }
    print!("{}", server.describe());
    let handle = server.handle();
    let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?;
    tokio::spawn(async move {
        while hup.recv().await.is_some() {
            if let Err(e) = handle.reload().await {
                tracing::warn!("SIGHUP reload failed: {e}");
            }
        }
    });
    let shutdown = async {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(t) => t,
                Err(_) => return std::future::pending().await,
            };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {},
            _ = term.recv() => {},
        }
    };
    server.run(listener, metrics, shutdown).await?;
    println!("hint-server stopped");
    Ok(())
}
