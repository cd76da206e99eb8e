//! `hint-bench paper`: the paper's three experiments through the product itself. For each table
//! a real `hint-server` is started (in this process, on a loopback port, with the model
//! repository the table needs) and the `hint-robot` binary drives every cell of the table as one
//! mixed fleet through it, from fixed start poses with fixed seeds (5 test worlds x 5 start poses by
//! default). The JSON holds per table a map from method or data mix to robot or environment ->
//! success rate, the trial count, the paper's numbers beside ours, and where the top-down plot of
//! each cell's median episode is.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use hint_engine::eval::cpu::Precision;
use hint_engine::eval::device::{DeviceChoice, Ensemble};
use hint_engine::models::default_repository;
use hint_server::service::{Server, ServerConfig};
use hint_sim::report::FleetReport;
use serde_json::{Value, json};

/// Arguments of `hint-bench paper`.
#[derive(Args)]
pub struct PaperArgs {
    /// Tables to run: dynamics-variants, new-platforms, data-sources (comma-separated).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "dynamics-variants,new-platforms,data-sources"
    )]
    tables: Vec<String>,
    /// Start poses per world and cell (fixed by the world seed).
    #[arg(long, default_value_t = 5)]
    starts: usize,
    /// Trials per start pose (each with other plan seeds and actuation noise).
    #[arg(long, default_value_t = 1)]
    trials: usize,
    /// Seed of the first world (default: the first test world, hint_sim::split; results are
    /// reported on test worlds, which no dataset and no tuning decision came from).
    #[arg(long, default_value_t = 2_000_000)]
    world_seed: u64,
    /// Worlds per cell (seeds WORLD_SEED, WORLD_SEED+1, ...).
    #[arg(long, default_value_t = 5)]
    worlds: u64,
    /// Samples per plan (0: each robot's served default, its serving profile's; 1,024 shipped).
    #[arg(long, default_value_t = 0)]
    samples: u32,
    /// Where paper.json, tables.md and the median-episode PNGs go.
    #[arg(long, default_value = "docs/results")]
    out: PathBuf,
    /// Model repository of the first two tables (default: the shipped one).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Folder of the data-source perception models (default: assets/models/sources).
    #[arg(long)]
    sources: Option<PathBuf>,
    /// The hint-robot binary (default: beside this one).
    #[arg(long)]
    robot_bin: Option<PathBuf>,
    /// Evaluator of the server: auto, cpu or gpu.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceChoice,
    /// The server's CPU evaluator arithmetic: fp32, bf16 or auto (bf16 where it is faster: AMX or AMD's avx512_bf16,
    /// as hint-server).
    #[arg(long, value_enum, default_value = "auto")]
    precision: Precision,
    /// The server's test-time ensemble (as hint-server).
    #[arg(long, value_enum, default_value = "tuned")]
    ensemble: Ensemble,
    /// Only redraw tables.md and the charts from the paper.json already in --out.
    #[arg(long)]
    replot: bool,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// One table cell: who is driven where, by which planner, and under which row and column.
struct Cell {
    row: &'static str,
    column: &'static str,
    robot: &'static str,
    env: &'static str,
    planner: &'static str,
}

/// One server run: a repository and the cells driven through it as one fleet.
struct Run {
    label: String,
    repository: PathBuf,
    cells: Vec<Cell>,
    png_dir: PathBuf,
}

fn cell(
    row: &'static str,
    column: &'static str,
    robot: &'static str,
    env: &'static str,
    planner: &'static str,
) -> Cell {
    Cell { row, column, robot, env, planner }
}

/// The paper's numbers (docs/ARCHITECTURE.md section 1, from the paper's tables), in the JSON's shape.
fn paper_numbers() -> Value {
    json!({
        "dynamics_variants": {
            "hierarchy": {"car": 0.96, "car-limited": 0.68, "car-right-only": 0.0, "car-lag": 0.0},
            "hint": {"car": 0.96, "car-limited": 0.84, "car-right-only": 0.56, "car-lag": 0.40},
            "trials": 25
        },
        "new_platforms": {
            "hierarchy": {"jackal": 0.8, "jackal-limited": 0.0, "drone-slow": 1.0, "drone-fast": 0.2},
            "hint": {"jackal": 0.8, "jackal-limited": 1.0, "drone-slow": 1.0, "drone-fast": 1.0},
            "trials": 5
        },
        "data_sources": {
            "kobuki": {"urban": 0.0, "industrial": 0.0},
            "jackal": {"urban": 0.13},
            "person": {"industrial": 0.0},
            "kobuki+jackal": {"urban": 1.0, "industrial": 0.33},
            "kobuki+jackal+person": {"industrial": 0.87},
            "trials": 15
        }
    })
}

/// A repository with `perception` from `perception` and the jackal's dynamics model of `base`
/// (symbolic links in a temporary folder).
fn source_repository(base: &Path, perception: &Path, into: &Path) -> anyhow::Result<PathBuf> {
    if !perception.join("manifest.json").exists() {
        bail!(
            "{} is missing: train the data-source models with `scripts/train-default-models.sh --only sources`",
            perception.display()
        );
    }
    let dir = into.join(perception.file_name().unwrap_or_default());
    std::fs::create_dir_all(dir.join("dynamics"))?;
    let abs = |p: &Path| std::fs::canonicalize(p).with_context(|| format!("{}", p.display()));
    let link = |from: &Path, to: &Path| -> anyhow::Result<()> {
        if !to.exists() {
            std::os::unix::fs::symlink(abs(from)?, to)?;
        }
        Ok(())
    };
    link(perception, &dir.join("perception"))?;
    link(&base.join("dynamics/jackal"), &dir.join("dynamics/jackal"))?;
    Ok(dir)
}

/// Starts a server on `run.repository`, drives the fleet through it with hint-robot, returns
/// hint-robot's JSON.
fn drive(args: &PaperArgs, bin: &Path, run: &Run) -> anyhow::Result<FleetReport> {
    let runtime = tokio::runtime::Runtime::new()?;
    let config = ServerConfig {
        models: run.repository.clone(),
        device: args.device,
        precision: args.precision,
        ensemble: args.ensemble,
        max_queue: 256,
        ..ServerConfig::default()
    };
    let server = Server::new(config)
        .with_context(|| format!("starting a server on {}", run.repository.display()))?;
    let local = runtime.block_on(server.spawn("127.0.0.1:0".parse()?))?;
    std::fs::create_dir_all(&run.png_dir)?;
    let fleet: Vec<String> =
        run.cells.iter().map(|c| format!("{}:{}:{}", c.robot, c.env, c.planner)).collect();
    let output = Command::new(bin)
        .args(["--server", &local.url(), "--fleet", &fleet.join(",")])
        .args(["--episodes", &args.starts.to_string(), "--trials", &args.trials.to_string()])
        .args(["--world-seed", &args.world_seed.to_string()])
        .args(["--worlds", &args.worlds.to_string()])
        .args(["--samples", &args.samples.to_string(), "--timeout-ms", "30000"])
        .arg("--png")
        .arg(&run.png_dir)
        .args(["--png-median", "--json"])
        .output()
        .with_context(|| format!("running {}", bin.display()))?;
    runtime.block_on(local.stop())?;
    if !output.status.success() {
        bail!("hint-robot failed for {}: {}", run.label, String::from_utf8_lossy(&output.stderr));
    }
    serde_json::from_slice(&output.stdout).context("hint-robot's JSON")
}

/// Runs the experiments.
///
/// # Errors
/// A missing binary or model, a server that does not start, a failed fleet run.
pub fn run(args: PaperArgs) -> anyhow::Result<()> {
    if args.starts == 0 || args.trials == 0 || args.worlds == 0 {
        bail!("--starts, --trials and --worlds must be at least 1");
    }
    if args.replot {
        let path = args.out.join("paper.json");
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let out: Value = serde_json::from_slice(&bytes)
            .with_context(|| format!("{} is not paper.json", path.display()))?;
        let md = markdown(&out);
        std::fs::write(args.out.join("tables.md"), &md)?;
        charts(&out, &args.out)?;
        print!("{md}");
        return Ok(());
    }
    let bin = crate::sibling_binary(
        args.robot_bin.as_deref(),
        "hint-robot",
        "hint-robot",
        "--robot-bin",
    )?;
    let base = args.models.clone().unwrap_or_else(default_repository);
    let sources = args.sources.clone().unwrap_or_else(|| base.join("../sources"));
    let scratch = tempfile::tempdir()?;
    let mut runs: Vec<(String, Run)> = Vec::new();
    for table in &args.tables {
        match table.as_str() {
            "dynamics-variants" => {
                let mut cells = Vec::new();
                for (row, planner) in [("hint", "hint-mppi"), ("hierarchy", "hierarchy")] {
                    for robot in ["car", "car-limited", "car-right-only", "car-lag"] {
                        cells.push(cell(row, robot, robot, "room", planner));
                    }
                }
                let png_dir = args.out.join("dynamics_variants");
                let repository = base.clone();
                let label = "dynamics_variants".into();
                runs.push(("dynamics_variants".into(), Run { label, repository, cells, png_dir }));
            }
            "new-platforms" => {
                let mut cells = Vec::new();
                for (row, planner) in [("hint", "hint-mppi"), ("hierarchy", "hierarchy")] {
                    for robot in ["jackal", "jackal-limited", "drone-slow", "drone-fast"] {
                        cells.push(cell(row, robot, robot, "urban", planner));
                    }
                }
                let png_dir = args.out.join("new_platforms");
                let repository = base.clone();
                let label = "new_platforms".into();
                runs.push(("new_platforms".into(), Run { label, repository, cells, png_dir }));
            }
            "data-sources" => {
                // The rows of the paper's table (single sources only where it has them), plus
                // jackal-only in industrial: the environment the jackal never drove in, against
                // which the mixes are judged (not a cell of the paper's table).
                let mixes: [(&'static str, &[&'static str]); 5] = [
                    ("kobuki", &["urban", "industrial"]),
                    ("jackal", &["urban", "industrial"]),
                    ("person", &["industrial"]),
                    ("kobuki+jackal", &["urban", "industrial"]),
                    ("kobuki+jackal+person", &["industrial"]),
                ];
                for (mix, envs) in mixes {
                    let repository = source_repository(&base, &sources.join(mix), scratch.path())?;
                    let cells = envs
                        .iter()
                        .map(|&env| cell(mix, env, "jackal", env, "hint-mppi"))
                        .collect();
                    let png_dir = args.out.join("data_sources").join(mix);
                    let label = format!("data_sources/{mix}");
                    runs.push(("data_sources".into(), Run { label, repository, cells, png_dir }));
                }
            }
            other => bail!(
                "--tables: unknown table '{other}'; valid: dynamics-variants, new-platforms, data-sources"
            ),
        }
    }
    let mut tables: BTreeMap<String, BTreeMap<String, BTreeMap<String, Value>>> = BTreeMap::new();
    let mut details: Vec<Value> = Vec::new();
    for (table, run) in &runs {
        let t0 = Instant::now();
        eprintln!(
            "{}: {} cell(s) x {} episodes through one server ...",
            run.label,
            run.cells.len(),
            args.worlds as usize * args.starts * args.trials
        );
        let result = drive(&args, &bin, run)?;
        eprintln!("{}: done in {:.0} s", run.label, t0.elapsed().as_secs_f64());
        if result.robots.len() != run.cells.len() {
            bail!(
                "hint-robot reported {} robots for {} cells of {}",
                result.robots.len(),
                run.cells.len(),
                run.label
            );
        }
        for (c, r) in run.cells.iter().zip(&result.robots) {
            let rate = r.success_rate;
            tables
                .entry(table.clone())
                .or_default()
                .entry(c.row.into())
                .or_default()
                .insert(c.column.into(), json!(rate));
            let png = run.png_dir.join(format!("{}-{}-{}-median.png", c.robot, c.env, c.planner));
            details.push(json!({
                "table": table,
                "row": c.row,
                "column": c.column,
                "robot": c.robot,
                "env": c.env,
                "planner": c.planner,
                "success_rate": rate,
                "successes": r.successes,
                "collisions": r.collisions,
                "episodes": r.episodes,
                "p50_ms": r.p50_ms,
                "p99_ms": r.p99_ms,
                "median_png": png,
                "runs": r.runs,
            }));
        }
    }
    let trials = args.worlds as usize * args.starts * args.trials;
    // Tables not run this time are kept from an earlier paper.json in --out.
    let earlier: Option<Value> = std::fs::read(args.out.join("paper.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let mut tables_json = serde_json::Map::new();
    // A run of some tables over an earlier paper.json says so in `reruns` (kept from before).
    let mut reruns: Vec<Value> = Vec::new();
    if let Some(e) = &earlier {
        if let Some(t) = e["tables"].as_object() {
            for (k, v) in t {
                if !tables.contains_key(k) {
                    tables_json.insert(k.clone(), v.clone());
                }
            }
        }
        if !tables_json.is_empty() {
            reruns = e["reruns"].as_array().cloned().unwrap_or_default();
            let unix = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            let names: Vec<&String> = tables.keys().collect();
            reruns.push(json!({ "tables": names, "unix": unix }));
        }
        if let Some(c) = e["cells"].as_array() {
            let kept =
                c.iter().filter(|c| c["table"].as_str().is_some_and(|t| !tables.contains_key(t)));
            details.splice(0..0, kept.cloned());
        }
    }
    for (name, rows) in &tables {
        let mut t = serde_json::to_value(rows)?;
        t["trials"] = json!(trials);
        tables_json.insert(name.clone(), t);
    }
    let mut out = json!({
        "tables": tables_json,
        "paper": paper_numbers(),
        "trials": trials,
        "starts": args.starts,
        "trials_per_start": args.trials,
        "world_seed": args.world_seed,
        "worlds": args.worlds,
        "planner_hint": "hint-mppi",
        "cells": details,
        "ensemble": args.ensemble.name(),
        "command": format!(
            "hint-bench paper --starts {} --trials {} --world-seed {} --worlds {} --device {} \
             --precision {} --ensemble {} --out {}",
            args.starts,
            args.trials,
            args.world_seed,
            args.worlds,
            format!("{:?}", args.device).to_lowercase(),
            args.precision.name(),
            args.ensemble.name(),
            args.out.display()
        ),
    });
    if !reruns.is_empty() {
        out["reruns"] = json!(reruns);
    }
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("paper.json"), serde_json::to_string_pretty(&out)?)?;
    let md = markdown(&out);
    std::fs::write(args.out.join("tables.md"), &md)?;
    charts(&out, &args.out)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print!("{md}");
        println!("written: {}", args.out.join("paper.json").display());
    }
    Ok(())
}

/// The tables as markdown, ours beside the paper's: `ours (paper)` per cell.
fn markdown(out: &Value) -> String {
    let layout: [(&str, &str, &[&str], &[&str]); 3] = [
        (
            "dynamics_variants",
            "Dynamics variants (room, perception shared)",
            &["hierarchy", "hint"],
            &["car", "car-limited", "car-right-only", "car-lag"],
        ),
        (
            "new_platforms",
            "New platforms (urban, perception shared)",
            &["hierarchy", "hint"],
            &["jackal", "jackal-limited", "drone-slow", "drone-fast"],
        ),
        (
            "data_sources",
            "Data sources (jackal deployed, HInt)",
            &["kobuki", "jackal", "person", "kobuki+jackal", "kobuki+jackal+person"],
            &["urban", "industrial"],
        ),
    ];
    let pct = |v: &Value| v.as_f64().map(|x| format!("{:.0}%", 100.0 * x));
    let mut s = String::new();
    for (key, title, rows, cols) in layout {
        let Some(ours) = out["tables"].get(key) else { continue };
        let paper = &out["paper"][key];
        s.push_str(&format!(
            "### {title}\n\nsuccess rate, ours over {} episodes (paper's in brackets, over {} trials)\n\n| | {} |\n|---|{}\n",
            out["trials"],
            paper["trials"],
            cols.join(" | "),
            "---|".repeat(cols.len())
        ));
        for row in rows {
            let cells: Vec<String> = cols
                .iter()
                .map(|c| match (pct(&ours[row][c]), pct(&paper[row][c])) {
                    (Some(o), Some(p)) => format!("{o} ({p})"),
                    (Some(o), None) => format!("{o} (—)"),
                    (None, _) => "—".into(),
                })
                .collect();
            s.push_str(&format!("| {row} | {} |\n", cells.join(" | ")));
        }
        s.push('\n');
    }
    s
}

/// One bar chart per table, ours beside the paper's: `<table>.png` in `dir`.
fn charts(out: &Value, dir: &Path) -> anyhow::Result<()> {
    use hint_models::plot::{BarSeries, grouped_bars};
    use plotters::style::RGBColor;
    let rate = |v: &Value| v.as_f64();
    let (hint, hier) = (RGBColor(30, 110, 230), RGBColor(230, 120, 30));
    let light = |c: RGBColor| RGBColor(c.0 / 2 + 128, c.1 / 2 + 128, c.2 / 2 + 128);
    for (key, title, cols) in [
        (
            "dynamics_variants",
            "Dynamics variants (room)",
            &["car", "car-limited", "car-right-only", "car-lag"],
        ),
        (
            "new_platforms",
            "New platforms (urban)",
            &["jackal", "jackal-limited", "drone-slow", "drone-fast"],
        ),
    ] {
        let Some(ours) = out["tables"].get(key) else { continue };
        let paper = &out["paper"][key];
        let groups: Vec<String> = cols.iter().map(|c| c.to_string()).collect();
        let series = |row: &str, src: &Value, name: String, colour| BarSeries {
            name,
            colour,
            values: cols.iter().map(|c| rate(&src[row][c])).collect(),
        };
        let bars = [
            series("hint", ours, "HInt (ours)".into(), hint),
            series("hint", paper, "HInt (paper)".into(), light(hint)),
            series("hierarchy", ours, "hierarchy (ours)".into(), hier),
            series("hierarchy", paper, "hierarchy (paper)".into(), light(hier)),
        ];
        grouped_bars(&dir.join(format!("{key}.png")), title, &groups, &bars)?;
    }
    if let Some(ours) = out["tables"].get("data_sources") {
        let paper = &out["paper"]["data_sources"];
        let cells = [
            ("kobuki", "urban"),
            ("jackal", "urban"),
            ("kobuki+jackal", "urban"),
            ("kobuki", "industrial"),
            ("jackal", "industrial"),
            ("person", "industrial"),
            ("kobuki+jackal", "industrial"),
            ("kobuki+jackal+person", "industrial"),
        ];
        // Initials keep the labels apart: K kobuki, J jackal, P person.
        let initials =
            |m: &str| m.split('+').map(|s| s[..1].to_uppercase()).collect::<Vec<_>>().join("+");
        let groups: Vec<String> =
            cells.iter().map(|(m, e)| format!("{} / {e}", initials(m))).collect();
        let bars = [
            BarSeries {
                name: "ours".into(),
                colour: hint,
                values: cells.iter().map(|(m, e)| rate(&ours[m][e])).collect(),
            },
            BarSeries {
                name: "paper".into(),
                colour: light(hint),
                values: cells.iter().map(|(m, e)| rate(&paper[m][e])).collect(),
            },
        ];
        grouped_bars(
            &dir.join("data_sources.png"),
            "Data sources (jackal, HInt; K kobuki, J jackal, P person)",
            &groups,
            &bars,
        )?;
    }
    Ok(())
}
