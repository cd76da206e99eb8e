//! `hint-bench abuse`: the hostile-client attacks of [`hint_bench::abuse`] against a running
//! server (an operator's check of a deployment), or against a server started in this process
//! with the shipped models when no `--server` is given; prints a table of attack, held, figure.

use std::path::PathBuf;

use clap::Args;
use hint_bench::abuse::{self, Target};
use hint_server::service::{Server, ServerConfig};

/// Arguments of `hint-bench abuse`.
#[derive(Args)]
pub struct AbuseArgs {
    /// The server: `http://HOST:PORT` or `https://HOST:PORT` (default: one started here on
    /// loopback with the shipped models and the default limits).
    #[arg(long)]
    server: Option<String>,
    /// CA of an `https://` server.
    #[arg(long)]
    ca: Option<PathBuf>,
    /// File holding a `plan`-scope token, when the server has credentials.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// File holding a second identity's token (the heavy and flooding neighbour; default: the
    /// same identity, which the server then treats as one).
    #[arg(long)]
    other_token_file: Option<PathBuf>,
    /// Robot to plan for.
    #[arg(long, default_value = "jackal")]
    robot: String,
    /// The server's --handshake-timeout, seconds (how long the connection attacks wait for it
    /// to close them).
    #[arg(long, default_value_t = 10.0)]
    handshake_timeout_s: f64,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// Runs the attacks.
///
/// # Errors
/// A token file that cannot be read, a server that cannot be started.
pub fn run(args: AbuseArgs) -> anyhow::Result<()> {
    let read = |p: &Option<PathBuf>| -> anyhow::Result<Option<String>> {
        p.as_ref().map(|p| hint_client::read_token(p).map_err(anyhow::Error::from)).transpose()
    };
    let (token, other_token) = (read(&args.token_file)?, read(&args.other_token_file)?);
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async {
        let (local, url, handshake) = match &args.server {
            Some(url) => (None, url.clone(), args.handshake_timeout_s),
            None => {
                let config = ServerConfig {
                    connections: hint_server::service::conn::Limits {
                        handshake_timeout: std::time::Duration::from_secs(2),
                        ..ServerConfig::default().connections
                    },
                    ..ServerConfig::default()
                };
                let local = Server::new(config)?.spawn("127.0.0.1:0".parse()?).await?;
                let url = local.url();
                (Some(local), url, 2.0)
            }
        };
        let target = Target {
            url: url.clone(),
            ca: args.ca.clone(),
            token,
            other_token,
            robot: args.robot.clone(),
            handshake_timeout_s: handshake,
        };
        if !args.json {
            eprintln!("attacking {url} (robot {})", args.robot);
        }
        let outcomes = abuse::run_all(&target).await;
        if let Some(l) = local {
            l.stop().await?;
        }
        if args.json {
            println!(
                "{}",
                serde_json::to_string_pretty(
                    &serde_json::json!({ "server": url, "attacks": outcomes })
                )?
            );
        } else {
            println!("{:<42} {:<5} figure", "attack", "held");
            for o in &outcomes {
                println!("{:<42} {:<5} {}", o.attack, if o.held { "yes" } else { "NO" }, o.figure);
            }
            let held = outcomes.iter().filter(|o| o.held).count();
            println!("{held} of {} held", outcomes.len());
        }
        Ok::<_, anyhow::Error>(())
    })
}
