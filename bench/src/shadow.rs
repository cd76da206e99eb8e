//! `hint-bench shadow`: what a server's shadow evaluation says (the Shadow RPC): per model
//! version, how its collision predictions for the sequences robots executed compare with what
//! they then experienced (AUC, Brier score, calibration), and how often the candidate would
//! have chosen a different first action. With `--promote-if-better` it applies the promotion
//! rule (fixed here, before any run) and promotes the candidate when the rule says so.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use hint_client::{Client, ClientConfig, TlsOptions, pb, read_token};
use serde_json::{Value, json};

/// Arguments of `hint-bench shadow`.
#[derive(Args, Clone)]
pub struct ShadowArgs {
    /// The server (started with --capture and --shadow).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// CA of the server's certificate (https:// URLs).
    #[arg(long)]
    ca: Option<PathBuf>,
    /// A token with the `admin` scope.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Promote the candidate when the rule says it is better: over at least --min-windows
    /// judged windows and --min-collisions collided steps each, its AUC is higher than the
    /// served model's and its Brier score no higher.
    #[arg(long)]
    promote_if_better: bool,
    /// Judged windows each model needs before the rule decides.
    #[arg(long, default_value_t = 200)]
    min_windows: u64,
    /// Collided (prediction, outcome) steps each model needs before the rule decides.
    #[arg(long, default_value_t = 20)]
    min_collisions: u64,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

fn model_json(m: &pb::ShadowModel) -> Value {
    json!({
        "role": m.role,
        "perception_version": m.perception_version,
        "windows": m.windows,
        "steps": m.steps,
        "collisions": m.collisions,
        "auc": if m.auc.is_finite() { json!(m.auc) } else { Value::Null },
        "brier": m.brier,
        "calibration": m.calibration.iter().map(|b| json!({
            "low": b.low, "high": b.high, "count": b.count,
            "mean_predicted": b.mean_predicted, "observed": b.observed,
        })).collect::<Vec<_>>(),
    })
}

/// Runs `hint-bench shadow`.
///
/// # Errors
/// Connection, credentials, or a server without a shadow candidate.
pub fn run(a: ShadowArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new()?;
    let config = ClientConfig {
        timeout: Duration::from_secs(30),
        tls: a.ca.clone().map(|ca| TlsOptions { ca, identity: None, domain: None }),
        token: a.token_file.as_deref().map(read_token).transpose()?,
        ..ClientConfig::default()
    };
    let mut client = runtime
        .block_on(Client::connect(&a.server, config))
        .with_context(|| format!("connecting to {}", a.server))?;
    let report = runtime.block_on(client.shadow())?;
    let decision = hint_experiments::flywheel::verdict(&report, a.min_windows, a.min_collisions);
    let mut promoted = Value::Null;
    if a.promote_if_better && decision == Ok(true) {
        let p = runtime.block_on(client.promote())?;
        promoted =
            json!({ "perception_version": p.perception_version, "repository": p.repository });
    }
    let rule = format!(
        "{}, over at least {} windows and {} collided steps each",
        hint_experiments::flywheel::RULE,
        a.min_windows,
        a.min_collisions
    );
    if a.json {
        let out = json!({
            "models": report.models.iter().map(model_json).collect::<Vec<_>>(),
            "episodes": report.episodes,
            "plans_compared": report.plans_compared,
            "first_action_differs": report.first_action_differs,
            "candidate_repository": report.candidate_repository,
            "candidate_loaded": report.candidate_loaded,
            "dropped": report.dropped,
            "rule": rule,
            "better": decision.as_ref().ok(),
            "undecided": decision.as_ref().err(),
            "promoted": promoted,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    if report.models.is_empty() {
        bail!("nothing judged yet: no captured episode has been reported in full");
    }
    println!(
        "{:<10} {:<14} {:>8} {:>8} {:>10} {:>7} {:>7}",
        "role", "perception", "windows", "steps", "collisions", "AUC", "Brier"
    );
    for m in &report.models {
        println!(
            "{:<10} {:<14} {:>8} {:>8} {:>10} {:>7.3} {:>7.4}",
            m.role, m.perception_version, m.windows, m.steps, m.collisions, m.auc, m.brier
        );
    }
    for m in &report.models {
        println!(
            "calibration of {} {} (predicted -> observed, count):",
            m.role, m.perception_version
        );
        for b in m.calibration.iter().filter(|b| b.count > 0) {
            println!(
                "  [{:.1}, {:.1}): {:.3} -> {:.3}  ({})",
                b.low, b.high, b.mean_predicted, b.observed, b.count
            );
        }
    }
    if report.plans_compared > 0 {
        println!(
            "the candidate's first action differs in {} of {} captured requests planned by both ({:.1} %)",
            report.first_action_differs,
            report.plans_compared,
            100.0 * report.first_action_differs as f64 / report.plans_compared as f64
        );
    }
    println!("{} episodes judged, {} dropped; rule: {rule}", report.episodes, report.dropped);
    match decision {
        Ok(true) => println!("verdict: the candidate is better"),
        Ok(false) => println!("verdict: the candidate is not better"),
        Err(why) => println!("verdict: undecided ({why})"),
    }
    if !promoted.is_null() {
        println!(
            "promoted: perception {} from {}",
            promoted["perception_version"], promoted["repository"]
        );
    }
    Ok(())
}
