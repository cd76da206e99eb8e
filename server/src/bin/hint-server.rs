//! `hint-server`: serves plans for a fleet of robots over gRPC (`hint.planner.v1.Planner`), with
//! gRPC health and reflection, Prometheus metrics on `--metrics`, TLS and bearer tokens;
//! `hint-server certs` and `hint-server token` make the files a secure deployment needs.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use hint_server::service::auth::credentials_entry;
use hint_server::service::capture::CaptureConfig;
use hint_server::service::{
    DeviceChoice, Ensemble, Listeners, Precision, Server, ServerConfig, ShadowConfig, TlsFiles,
};
use tokio::net::TcpListener;

/// The HInt planning server: one stateless process holding the shared perception model and every
/// robot's dynamics model. SIGHUP reloads the credentials file and the model repository (each on
/// its own: a broken repository does not keep a revoked token alive); SIGTERM or ctrl-c stops
/// accepting, ends open streams, answers admitted requests and exits within --drain-timeout.
///
/// It serves TLS (`--tls-cert`, `--tls-key`; mutual TLS with `--client-ca`) or, only when asked
/// with `--insecure`, plaintext. `--tokens` turns on bearer-token credentials with the scopes
/// `plan` and `admin`.
#[derive(Parser)]
#[command(
    version,
    args_conflicts_with_subcommands = true,
    after_help = "A secure start on one machine:\n  \
      hint-server certs --out certs\n  \
      hint-server token --name robot-1 --tokens tokens.toml --token-out robot-1.token\n  \
      hint-server --tls-cert certs/server.pem --tls-key certs/server-key.pem --tokens tokens.toml\n  \
      hint-robot --server https://localhost:50051 --ca certs/ca.pem --token-file robot-1.token"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: Args,
}

#[derive(Subcommand)]
enum Command {
    /// Make a private CA, a server certificate and client certificates for local use (PEM files
    /// in OUT: ca.pem, server.pem, server-key.pem, client-NAME.pem, client-NAME-key.pem).
    Certs {
        /// Folder to write into.
        #[arg(long)]
        out: PathBuf,
        /// Names and addresses the server certificate is valid for.
        #[arg(long = "host", default_values = ["localhost", "127.0.0.1", "::1"])]
        hosts: Vec<String>,
        /// A client certificate for mutual TLS per name (repeatable).
        #[arg(long = "client")]
        clients: Vec<String>,
        /// Replace certificates already in OUT.
        #[arg(long)]
        force: bool,
    },
    /// Make a new random bearer token for an identity and add its hashed entry to a credentials
    /// file (created if missing); prints the token once (store it on the robot, e.g. in a file
    /// given to `hint-robot --token-file`).
    Token {
        /// Identity the token stands for (shown in logs and metrics; fairness counts by it).
        #[arg(long)]
        name: String,
        /// Scopes: plan (Plan, PlanStream, ListRobots), admin (Reload).
        #[arg(long, value_delimiter = ',', default_value = "plan")]
        scopes: Vec<String>,
        /// Credentials file to add the entry to.
        #[arg(long)]
        tokens: PathBuf,
        /// Also write the token itself to this file (mode 600).
        #[arg(long)]
        token_out: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct Args {
    /// Model repository (perception/, dynamics/<robot>/ and optionally perception-long/ for the
    /// robots planned two horizons ahead); default: the shipped one.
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
    /// Arithmetic of the CPU evaluator's matrix products (also the GPU's fallback): fp32 (the
    /// reference), bf16 (bf16 weights and activations, float32 sums, on AMX or avx512_bf16; the
    /// server refuses to start without them), or auto (bf16 where it was measured faster: AMX,
    /// about 2x, and AMD's avx512_bf16, about 1.2x; else fp32).
    /// Reported in every response's `backend` (`cpu-bf16`) and in /metrics
    /// (hint_evaluator_info).
    #[arg(long, value_enum, default_value = "auto")]
    precision: Precision,
    /// Test-time ensemble of the perception model: which views of each image judge every
    /// sampled path (the path transformed with the image), a step's collision probability being
    /// the largest of the views' (more goals reached on unseen worlds; the perception head's
    /// work once per view). `tuned`: the views chosen for each robot on dev worlds (the mirror
    /// for every robot, the zoomed views too for car-lag). Reported in every response's
    /// `backend` (`cpu+mirror`, `gpu+mirror+zoom: ...`).
    #[arg(long, value_enum, default_value = "tuned")]
    ensemble: Ensemble,
    /// Most requests evaluated together in one pass (1 turns batching off).
    #[arg(long, default_value_t = 16)]
    max_batch: usize,
    /// Longest a request waits for others to join its batch, milliseconds.
    #[arg(long, default_value_t = 2.0)]
    max_queue_delay_ms: f64,
    /// A batch stops gathering once no request arrived for this long, microseconds. A request
    /// that comes after the lane sat idle for longer than this is planned at once, with
    /// whatever is queued (a lone robot does not wait the gap for nobody).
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
    /// Most requests one identity (token, or connection without tokens) may hold in the queue;
    /// beyond that its requests get RESOURCE_EXHAUSTED while other robots go on.
    #[arg(long, default_value_t = 8)]
    max_queued_per_identity: usize,
    /// Most plans per second one identity may ask for on average (bursts of one second's
    /// worth); the excess gets RESOURCE_EXHAUSTED before it costs compute. 0: no limit.
    #[arg(long, default_value_t = 0.0)]
    max_rate_per_identity: f64,
    /// Server certificate chain (PEM) for TLS.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// Server private key (PEM) for TLS.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// CA (PEM) whose client certificates are required: mutual TLS.
    #[arg(long, requires = "tls_cert")]
    client_ca: Option<PathBuf>,
    /// Serve plaintext (no TLS): only on a network you trust; logged as a warning.
    #[arg(long, conflicts_with = "tls_cert")]
    insecure: bool,
    /// Credentials file (TOML; `hint-server token` writes entries): turns on bearer tokens with
    /// scopes. Without it planning is open to anyone and Reload over gRPC is refused.
    #[arg(long)]
    tokens: Option<PathBuf>,
    /// Plaintext port serving gRPC health only (Kubernetes' gRPC probe cannot do TLS).
    #[arg(long)]
    health_listen: Option<SocketAddr>,
    /// Most cost one request may have, in reference plans (one 4,096-sample, 10-step plan
    /// judged by one view; a request at the served 1,024 samples costs about a quarter of one):
    /// more is refused,
    /// RESOURCE_EXHAUSTED naming this flag. The default admits 16,384 samples x 2 iterations
    /// judged in two views.
    #[arg(long, default_value_t = 17.0)]
    max_request_cost: f64,
    /// Most cost one identity may hold in the queue, reference plans (beside
    /// --max-queued-per-identity's count).
    #[arg(long, default_value_t = 16.0)]
    max_queued_cost_per_identity: f64,
    /// Most cost waiting in the queues, reference plans (beside --max-queue's count).
    #[arg(long, default_value_t = 256.0)]
    max_queue_cost: f64,
    /// Requests costing more than this many reference plans are planned in the bulk lane at
    /// the lowest OS priority, so that they never hold up ordinary plans.
    #[arg(long, default_value_t = 4.0)]
    bulk_cost: f64,
    /// When the server is too loaded to plan a request's samples by its deadline it plans it
    /// with fewer, down to this many per round (the response says `degraded`; a request with
    /// `exact_samples` is answered DEADLINE_EXCEEDED instead).
    #[arg(long, default_value_t = 256)]
    min_samples: usize,
    /// After SIGTERM: seconds open streams and connections have to finish (streams end with
    /// UNAVAILABLE after their current message, admitted plans are answered) before the server
    /// cuts whatever is left and exits.
    #[arg(long, default_value_t = 10.0)]
    drain_timeout: f64,
    /// Seconds a new connection has to open its first stream (TLS handshake and HTTP/2 preface
    /// included) before it is closed.
    #[arg(long, default_value_t = 10.0)]
    handshake_timeout: f64,
    /// Seconds a connection may stay open without a stream before it is closed (clients
    /// reconnect on their next call).
    #[arg(long, default_value_t = 300.0)]
    idle_timeout: f64,
    /// Most connections open at once; more are closed as they are accepted.
    #[arg(long, default_value_t = 1024)]
    max_connections: usize,
    /// Most concurrent streams per connection (HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS).
    #[arg(long, default_value_t = 64)]
    max_concurrent_streams: u32,
    /// Seconds between HTTP/2 keepalive PINGs on a connection; a PING unanswered for
    /// --keepalive-timeout seconds closes it.
    #[arg(long, default_value_t = 30.0)]
    keepalive_interval: f64,
    /// See --keepalive-interval.
    #[arg(long, default_value_t = 10.0)]
    keepalive_timeout: f64,
    /// Capture a share of the plans as training data, joined to the outcomes robots report
    /// (the Report RPC): Parquet shards in the dataset schema, one folder per robot, that
    /// `hint-train perception --data DIR` reads. A local directory, file:///path, or
    /// s3://bucket/prefix (replicas may share one; credentials, region and AWS_ENDPOINT from
    /// the environment, as the AWS tools take them). Written off the request path: when
    /// the writer falls behind, captures are dropped and counted (hint_capture_dropped_total),
    /// never waited for.
    #[arg(long, value_name = "DIR")]
    capture: Option<String>,
    /// Share of plans captured (0 to 1), in runs of --capture-segment consecutive plans of a
    /// robot.
    #[arg(long, default_value_t = 0.1, requires = "capture")]
    capture_fraction: f64,
    /// Size cap of the capture in GB: beyond it the oldest shards are deleted.
    #[arg(long, default_value_t = 10.0, requires = "capture")]
    capture_max_gb: f64,
    /// Consecutive plans of a robot captured once it is sampled (one training episode).
    #[arg(long, default_value_t = 32, requires = "capture")]
    capture_segment: usize,
    /// Seconds a shard collects rows at most before it is written (also written at 512 rows,
    /// and at shutdown).
    #[arg(long, default_value_t = 60.0, requires = "capture")]
    capture_shard_seconds: f64,
    /// A candidate model repository judged beside the served one on what the fleet then
    /// experienced (needs --capture): both predict collision for the action sequences robots
    /// executed from each captured plan, at the lowest priority, never delaying a plan. The
    /// Shadow RPC (`hint-bench shadow`) and /metrics give each version's AUC, Brier score and
    /// calibration; the Promote RPC swaps the candidate in.
    #[arg(long, value_name = "REPO", requires = "capture")]
    shadow: Option<PathBuf>,
    /// Share of judged steps whose captured request both models also plan, to count how often
    /// the candidate's first action would differ.
    #[arg(long, default_value_t = 0.25, requires = "shadow")]
    shadow_plan_fraction: f64,
}

/// `v` seconds of flag `name` as a duration, refusing what is not a positive finite number.
fn seconds(name: &str, v: f64) -> anyhow::Result<Duration> {
    if !(v.is_finite() && v > 0.0 && v < 1e7) {
        anyhow::bail!("--{name} must be a positive number of seconds, got {v}");
    }
    Ok(Duration::from_secs_f64(v))
}

fn random_token() -> anyhow::Result<String> {
    use std::io::Read;
    let mut bytes = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .context("reading /dev/urandom")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

fn add_token(
    name: &str,
    scopes: &[String],
    tokens: &std::path::Path,
    token_out: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    for s in scopes {
        if s != "plan" && s != "admin" {
            anyhow::bail!("--scopes: unknown scope '{s}' (valid: plan, admin)");
        }
    }
    if name.is_empty() || name.contains(['"', '\\', '\n']) {
        anyhow::bail!("--name must be non-empty, without quotes, backslashes or newlines");
    }
    let token = random_token()?;
    let mut text = match std::fs::read_to_string(tokens) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            "# hint-server credentials: one [[identity]] per robot or operator (hashed tokens).\n"
                .to_string()
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", tokens.display())),
    };
    if !text.ends_with('\n') {
        text.push('\n');
    }
    let scopes: Vec<&str> = scopes.iter().map(String::as_str).collect();
    text.push('\n');
    text.push_str(&credentials_entry(name, &scopes, &token));
    // Written beside and renamed, so a crash never leaves half a file; and checked before.
    let tmp = tokens.with_extension("toml.tmp");
    std::fs::write(&tmp, &text).with_context(|| format!("writing {}", tmp.display()))?;
    if let Err(e) = hint_server::service::auth::Credentials::load(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        anyhow::bail!("the credentials file would not load after adding the entry: {e}");
    }
    std::fs::rename(&tmp, tokens).with_context(|| format!("writing {}", tokens.display()))?;
    if let Some(out) = token_out {
        use std::os::unix::fs::PermissionsExt;
        std::fs::write(out, format!("{token}\n"))
            .with_context(|| format!("writing {}", out.display()))?;
        std::fs::set_permissions(out, std::fs::Permissions::from_mode(0o600))?;
    }
    eprintln!("added identity '{name}' ({}) to {}", scopes.join(", "), tokens.display());
    println!("{token}");
    Ok(())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Certs { out, hosts, clients, force }) => {
            let f = hint_server::certs::make(&out, &hosts, &clients, force)
                .map_err(anyhow::Error::msg)?;
            println!("CA (give to clients): {}", f.ca.display());
            println!(
                "server: --tls-cert {} --tls-key {} (valid for {})",
                f.server_cert.display(),
                f.server_key.display(),
                hosts.join(", ")
            );
            for (name, c, k) in &f.clients {
                println!("client {name}: --cert {} --key {}", c.display(), k.display());
            }
            if !f.clients.is_empty() {
                println!("mutual TLS: add --client-ca {} to the server", f.ca.display());
            }
            return Ok(());
        }
        Some(Command::Token { name, scopes, tokens, token_out }) => {
            return add_token(&name, &scopes, &tokens, token_out.as_deref());
        }
        None => {}
    }
    let a = cli.serve;
    if a.tls_cert.is_none() && !a.insecure {
        anyhow::bail!(
            "no TLS: give --tls-cert and --tls-key (`hint-server certs --out DIR` makes a set for \
             local use), or --insecure to serve plaintext on a network you trust"
        );
    }
    if !(a.max_queue_delay_ms.is_finite() && a.max_queue_delay_ms >= 0.0) {
        anyhow::bail!("--max-queue-delay-ms must be a non-negative number");
    }
    let config = ServerConfig {
        models: a.models.unwrap_or_else(hint_engine::models::default_repository),
        device: a.device,
        precision: a.precision,
        ensemble: a.ensemble,
        max_batch: a.max_batch,
        max_queue_delay: Duration::from_secs_f64(a.max_queue_delay_ms / 1e3),
        batch_gap: Duration::from_micros(a.batch_gap_us),
        max_queue: a.max_queue,
        max_samples: a.max_samples,
        max_message_bytes: a.max_message_bytes,
        max_queued_per_identity: a.max_queued_per_identity,
        max_rate_per_identity: a.max_rate_per_identity,
        tls: a.tls_cert.zip(a.tls_key).map(|(cert, key)| TlsFiles {
            cert,
            key,
            client_ca: a.client_ca,
        }),
        tokens: a.tokens,
        max_request_cost: a.max_request_cost,
        max_queued_cost_per_identity: a.max_queued_cost_per_identity,
        max_queue_cost: a.max_queue_cost,
        bulk_cost: a.bulk_cost,
        min_samples: a.min_samples,
        drain_timeout: seconds("drain-timeout", a.drain_timeout)?,
        connections: hint_server::service::conn::Limits {
            handshake_timeout: seconds("handshake-timeout", a.handshake_timeout)?,
            idle_timeout: seconds("idle-timeout", a.idle_timeout)?,
            max_connections: a.max_connections,
        },
        max_concurrent_streams: a.max_concurrent_streams,
        keepalive_interval: seconds("keepalive-interval", a.keepalive_interval)?,
        keepalive_timeout: seconds("keepalive-timeout", a.keepalive_timeout)?,
        capture: match a.capture {
            Some(dir) => {
                if !(a.capture_max_gb.is_finite() && a.capture_max_gb > 0.0) {
                    anyhow::bail!("--capture-max-gb must be a positive number of GB");
                }
                Some(CaptureConfig {
                    fraction: a.capture_fraction,
                    max_bytes: (a.capture_max_gb * 1e9) as u64,
                    segment: a.capture_segment,
                    shard_age: seconds("capture-shard-seconds", a.capture_shard_seconds)?,
                    ..CaptureConfig::new(dir)
                })
            }
            None => None,
        },
        shadow: match a.shadow {
            Some(repository) => {
                if !(a.shadow_plan_fraction.is_finite()
                    && (0.0..=1.0).contains(&a.shadow_plan_fraction))
                {
                    anyhow::bail!("--shadow-plan-fraction must be in 0..1");
                }
                Some(ShadowConfig { repository, plan_fraction: a.shadow_plan_fraction })
            }
            None => None,
        },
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
    let health = match a.health_listen {
        Some(addr) => Some(
            TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding --health-listen {addr}"))?,
        ),
        None => None,
    };
    // SIGTERM is taken from here on: a supervisor that stops the server as soon as it says it
    // listens gets the graceful shutdown, not the default action.
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    println!(
        "hint-server listening on {} ({}, models {})",
        listener.local_addr()?,
        match (&config.tls, &config.tokens) {
            (Some(t), Some(_)) if t.client_ca.is_some() => "mutual TLS, tokens",
            (Some(t), None) if t.client_ca.is_some() => "mutual TLS",
            (Some(_), Some(_)) => "TLS, tokens",
            (Some(_), None) => "TLS",
            (None, Some(_)) => "PLAINTEXT, tokens",
            (None, None) => "PLAINTEXT",
        },
        config.models.display()
    );
    if let Some(h) = &health {
        println!("health (plaintext, health only) on {}", h.local_addr()?);
    }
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
    let shutdown = async move {
        let Some(mut term) = term else { return std::future::pending().await };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {},
            _ = term.recv() => {},
        }
    };
    server.run_with(Listeners { grpc: listener, metrics, health }, shutdown).await?;
    println!("hint-server stopped");
    Ok(())
}
