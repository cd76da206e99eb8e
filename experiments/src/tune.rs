//! `hint-bench tune`: the dev-world tuner, as a command. For one robot in one environment it
//! compares candidate serving profiles against a baseline (the robot's own profile, or the
//! generic one) on **paired** dev episodes (the same worlds, start poses and seeds for every
//! candidate), with the protocol every served setting was chosen by:
//!
//! 1. **screen**: the baseline and every candidate on the first dev half;
//! 2. **confirm**: the best `--confirm` candidates (by their gain on the first half) and the
//!    baseline on the further halves;
//! 3. **adopt** by a rule given before the run: the candidate's mean success over every half it
//!    ran is at least the baseline's plus `--min-gain` points, and on no half is it more than
//!    `--max-half-loss` points below; of those that pass, the best mean. Otherwise the baseline
//!    stays, and the command says it could not improve on it.
//!
//! Nothing is read from test worlds. Candidates vary one factor at a time around the baseline
//! (`--try collision=2,3,5 --try samples=512,1024`), or every combination with `--grid`.
//! The output folder gets `serving.toml` (the adopted profile, the baseline's if none), `tune.json`
//! (every candidate's episodes and figures, the rule and the outcome) and `tune.png` (success per
//! candidate and half with 95 % Wilson intervals); `--write` also puts the profile into the
//! repository, where a Reload serves it.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use hint_engine::eval::Evaluator;
use hint_engine::eval::blocks::{BlockEvaluator, BlockRobot, ranking_perception};
use hint_engine::eval::cpu::{CpuEvaluator, Precision};
use hint_engine::eval::views::Views;
use hint_engine::models::{PlanModels, RobotModel, default_repository, mppi_config, reward_kind};
use hint_engine::planner::{self, PlannerSettings};
use hint_format::profile::{PROFILE, RewardPreset, ServingProfile, WEIGHT_NAMES};
use hint_sim::closed_loop::{Scenario, run_episode};
use hint_sim::{EnvKind, RobotKind, WorldSplit};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{Value, json};

use crate::local::{LocalPlanner, profile_weights};
use crate::navigate::wilson95;

/// Arguments of `hint-bench tune`.
#[derive(Args)]
pub struct TuneArgs {
    /// The robot, as the repository names it (`dynamics/<robot>/`).
    #[arg(long)]
    robot: String,
    /// The simulated robot that stands in for it on dev worlds (default: the robot's name, when
    /// the simulator has one of that name; a team's own robot names the platform it is built on).
    #[arg(long)]
    sim_robot: Option<String>,
    /// Environment: room, office, urban, industrial.
    #[arg(long)]
    env: String,
    /// A factor to vary and its values, NAME=V1,V2,... (repeatable): a reward weight
    /// (collision, heading, angle, progress, action, pose, cost_to_go), samples, iterations,
    /// temperature, noise, views (none, mirror, zoom, mirror-zoom), blocks (with the
    /// repository's perception-long/).
    #[arg(long = "try", value_name = "NAME=V1,V2,...", required = true)]
    tries: Vec<String>,
    /// Every combination of the factors' values instead of one factor at a time.
    #[arg(long)]
    grid: bool,
    /// Start from the generic profile (a robot without serving.toml) instead of the robot's own.
    #[arg(long)]
    from_generic: bool,
    /// Dev halves in all (the first screens, the others confirm).
    #[arg(long, default_value_t = 3)]
    halves: u64,
    /// Worlds per half (5 start poses each).
    #[arg(long, default_value_t = 10)]
    worlds: u64,
    /// Start poses per world.
    #[arg(long, default_value_t = 5)]
    starts: usize,
    /// Index of the first dev world.
    #[arg(long, default_value_t = 5)]
    first_world: u64,
    /// Candidates taken from the screen to the confirming halves.
    #[arg(long, default_value_t = 2)]
    confirm: usize,
    /// The rule: the least gain in mean success over every half run, points (negative: a
    /// candidate may be adopted a little worse, e.g. for its lower cost).
    #[arg(long, default_value_t = 2.0, allow_negative_numbers = true)]
    min_gain: f64,
    /// The rule: the most a candidate may lose to the baseline on any one half, points.
    #[arg(long, default_value_t = 4.0)]
    max_half_loss: f64,
    /// The CPU evaluator's arithmetic (as navigate).
    #[arg(long, value_enum, default_value = "auto")]
    precision: Precision,
    /// Model repository (default: the shipped one).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Also write the adopted profile into the repository's `dynamics/<robot>/serving.toml`.
    #[arg(long)]
    write: bool,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// One factor value applied to a profile.
fn apply(p: &mut ServingProfile, name: &str, value: &str) -> anyhow::Result<()> {
    let num = || -> anyhow::Result<f64> {
        value.parse::<f64>().with_context(|| format!("--try {name}={value}: not a number"))
    };
    match name {
        w if WEIGHT_NAMES.contains(&w) => {
            p.reward.set(w, num()? as f32);
        }
        "samples" => p.planner.samples = Some(num()? as usize),
        "iterations" => p.planner.iterations = Some(num()? as usize),
        "temperature" => p.planner.temperature = Some(num()? as f32),
        "noise" => p.planner.noise = Some(num()? as f32),
        "views" => {
            let (mirror, zoom) = match value {
                "none" => (false, false),
                "mirror" => (true, false),
                "zoom" => (false, true),
                "mirror-zoom" => (true, true),
                v => bail!("--try views={v}: one of none, mirror, zoom, mirror-zoom"),
            };
            p.views.mirror = mirror;
            p.views.zoom = zoom;
        }
        "blocks" => {
            let b = num()? as usize;
            p.horizon.blocks = b;
            p.horizon.perception = (b > 1).then(|| "perception-long".to_string());
        }
        "preset" => {
            p.reward.preset = match value {
                "goal-heading" => RewardPreset::GoalHeading,
                "goal-angle" => RewardPreset::GoalAngle,
                "no-goal" => RewardPreset::NoGoal,
                v => bail!("--try preset={v}: one of goal-heading, goal-angle, no-goal"),
            }
        }
        other => bail!(
            "--try {other}: not a factor ({}, samples, iterations, temperature, noise, views, \
             blocks, preset)",
            WEIGHT_NAMES.join(", ")
        ),
    }
    p.check().map_err(|e| anyhow::anyhow!("--try {name}={value}: {e}"))
}

/// The candidates: `(label, profile)`, one factor at a time around `base` or every combination.
fn candidates(
    base: &ServingProfile,
    tries: &[(String, Vec<String>)],
    grid: bool,
) -> anyhow::Result<Vec<(String, ServingProfile)>> {
    let mut out = Vec::new();
    if grid {
        let mut combos: Vec<Vec<(String, String)>> = vec![vec![]];
        for (name, values) in tries {
            combos = combos
                .into_iter()
                .flat_map(|c| {
                    values.iter().map(move |v| {
                        let mut c = c.clone();
                        c.push((name.clone(), v.clone()));
                        c
                    })
                })
                .collect();
        }
        for combo in combos {
            let mut p = base.clone();
            for (n, v) in &combo {
                apply(&mut p, n, v)?;
            }
            let label = combo.iter().map(|(n, v)| format!("{n}={v}")).collect::<Vec<_>>().join(" ");
            out.push((label, p));
        }
    } else {
        for (name, values) in tries {
            for v in values {
                let mut p = base.clone();
                apply(&mut p, name, v)?;
                out.push((format!("{name}={v}"), p));
            }
        }
    }
    // A candidate equal to the baseline is the baseline.
    out.retain(|(_, p)| p != base);
    out.dedup_by(|a, b| a.1 == b.1);
    Ok(out)
}

/// What runs a profile's episodes: the evaluators of the repository.
struct Bench {
    models: PlanModels,
    robot: Arc<RobotModel>,
    sim: RobotKind,
    env: EnvKind,
    precision: Precision,
    starts: usize,
}

/// One candidate's episodes on one half: (successes, collisions, timeouts, per-episode success).
struct HalfResult {
    successes: usize,
    collisions: usize,
    timeouts: usize,
    episodes: Vec<bool>,
}

impl Bench {
    fn run_half(
        &self,
        p: &ServingProfile,
        worlds: &[u64],
        bar: &ProgressBar,
    ) -> anyhow::Result<HalfResult> {
        let views = Views { mirror: p.views.mirror, zoom: p.views.zoom };
        let cpu = |perception| -> anyhow::Result<Arc<dyn Evaluator>> {
            Ok(Arc::new(
                CpuEvaluator::with_precision(perception, self.precision)
                    .map_err(anyhow::Error::msg)?
                    .with_views(views),
            ))
        };
        let short = cpu(self.models.perception.clone())?;
        let r = &self.robot;
        let (evaluator, dynamics) = match (p.horizon.blocks, &self.models.long_perception) {
            (1, _) => (short, r.dynamics.clone()),
            (b, Some((_, long))) => {
                let block = BlockRobot::new(
                    r.dynamics.clone(),
                    b,
                    &r.manifest.state_names,
                    r.manifest.dt.unwrap_or(0.25),
                )
                .and_then(|b| b.following(&p.horizon))
                .map_err(anyhow::Error::msg)?;
                let planned = block.planned.clone();
                let first = ranking_perception(long, std::slice::from_ref(&block))
                    .map(|f| cpu(Arc::new(f)))
                    .transpose()?;
                let e: Arc<dyn Evaluator> = Arc::new(
                    BlockEvaluator::new(short, cpu(long.clone())?, first, vec![block])
                        .map_err(anyhow::Error::msg)?,
                );
                (e, planned)
            }
            (_, None) => bail!("blocks > 1: the repository has no perception-long/"),
        };
        // The candidate's own planner settings over BADGR's, as the server reads a profile.
        let mppi = mppi_config(&p.planner);
        // A fresh planner per episode, as navigate builds one: its episodes pair with tune's.
        let local = || LocalPlanner {
            evaluator: evaluator.clone(),
            dynamics: dynamics.clone(),
            planner: planner::build(&PlannerSettings::Mppi(mppi.clone())),
            reward: reward_kind(p.reward.preset),
            weights: profile_weights(&p.reward),
            views,
            warm_start: true,
        };
        let mut res = HalfResult { successes: 0, collisions: 0, timeouts: 0, episodes: Vec::new() };
        for &w in worlds {
            for (start, s) in Scenario::fixed(self.env, w, self.sim, self.starts).iter().enumerate()
            {
                // The seeds navigate uses: tune's episodes pair with its runs.
                let seed = w.wrapping_mul(1000).wrapping_add((start * 10) as u64);
                let e = run_episode(s, &mut local(), seed).map_err(anyhow::Error::msg)?;
                res.successes += e.success as usize;
                res.collisions += e.collided as usize;
                res.timeouts += (!e.success && !e.collided) as usize;
                res.episodes.push(e.success);
                bar.inc(1);
            }
        }
        Ok(res)
    }
}

fn parse_tries(tries: &[String]) -> anyhow::Result<Vec<(String, Vec<String>)>> {
    tries
        .iter()
        .map(|t| {
            let (n, vs) =
                t.split_once('=').ok_or_else(|| anyhow::anyhow!("--try {t}: NAME=V1,V2,..."))?;
            let values: Vec<String> =
                vs.split(',').map(str::trim).filter(|v| !v.is_empty()).map(String::from).collect();
            if values.is_empty() {
                bail!("--try {t}: no values");
            }
            Ok((n.trim().to_string(), values))
        })
        .collect()
}

/// Runs the tuner.
///
/// # Errors
/// Bad arguments, unreadable models, a failing episode, an output that cannot be written.
pub fn run(args: TuneArgs) -> anyhow::Result<()> {
    let env: EnvKind = args.env.parse().map_err(|e| anyhow::anyhow!("--env: {e}"))?;
    let sim_name = args.sim_robot.clone().unwrap_or_else(|| args.robot.clone());
    let sim: RobotKind = sim_name.parse().map_err(|e| {
        anyhow::anyhow!(
            "--sim-robot: {e} (a robot of your own names the simulated platform it stands for)"
        )
    })?;
    if args.halves == 0 || args.worlds == 0 || args.starts == 0 || args.confirm == 0 {
        bail!("--halves, --worlds, --starts and --confirm must be at least 1");
    }
    WorldSplit::Dev
        .check_indices(args.first_world, args.halves * args.worlds)
        .map_err(anyhow::Error::msg)?;
    let dir = args.models.clone().unwrap_or_else(default_repository);
    let models =
        PlanModels::load(&dir).with_context(|| format!("loading models from {}", dir.display()))?;
    let robot = models.robot(&args.robot).map_err(anyhow::Error::msg)?.clone();
    let base = if args.from_generic {
        ServingProfile { turning: robot.profile.turning.clone(), ..ServingProfile::default() }
    } else {
        robot.profile.clone()
    };
    let tries = parse_tries(&args.tries)?;
    let cands = candidates(&base, &tries, args.grid)?;
    if cands.is_empty() {
        bail!("every candidate equals the baseline: nothing to try");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let half = |h: u64| -> Vec<u64> {
        (0..args.worlds)
            .map(|i| WorldSplit::Dev.seed(args.first_world + h * args.worlds + i))
            .collect()
    };
    let per_half = args.worlds * args.starts as u64;
    let confirm = args.confirm.min(cands.len());
    let total =
        per_half * (1 + cands.len() as u64) + per_half * (args.halves - 1) * (1 + confirm as u64);
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{msg:40} [{bar:30}] {pos}/{len} episodes, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let bench = Bench { models, robot, sim, env, precision: args.precision, starts: args.starts };
    let t0 = Instant::now();
    // results[c][h]: candidate c (0 the baseline) on half h.
    let mut results: Vec<Vec<Option<HalfResult>>> = (0..=cands.len()).map(|_| Vec::new()).collect();
    let profile_of = |c: usize| if c == 0 { &base } else { &cands[c - 1].1 };
    let label_of = |c: usize| if c == 0 { "baseline".to_string() } else { cands[c - 1].0.clone() };
    for (c, runs) in results.iter_mut().enumerate() {
        bar.set_message(format!("screen: {}", label_of(c)));
        runs.push(Some(bench.run_half(profile_of(c), &half(0), &bar)?));
    }
    let rate = |r: &HalfResult| 100.0 * r.successes as f64 / r.episodes.len().max(1) as f64;
    let base_first = rate(results[0][0].as_ref().expect("screened"));
    let mut order: Vec<usize> = (1..=cands.len()).collect();
    order.sort_by(|&a, &b| {
        let (ra, rb) =
            (rate(results[a][0].as_ref().unwrap()), rate(results[b][0].as_ref().unwrap()));
        rb.total_cmp(&ra)
    });
    let confirmed: Vec<usize> = order.iter().copied().take(confirm).collect();
    for h in 1..args.halves {
        for &c in std::iter::once(&0).chain(&confirmed) {
            bar.set_message(format!("half {}: {}", h + 1, label_of(c)));
            let r = bench.run_half(profile_of(c), &half(h), &bar)?;
            results[c].push(Some(r));
        }
    }
    bar.finish_and_clear();
    // The rule over every half a candidate ran, against the baseline on the same halves.
    let mut verdicts = Vec::new();
    for c in 1..=cands.len() {
        let halves_run = results[c].len();
        let mine: Vec<f64> = results[c].iter().flatten().map(rate).collect();
        let theirs: Vec<f64> = results[0].iter().take(halves_run).flatten().map(rate).collect();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let gain = mean(&mine) - mean(&theirs);
        let worst = mine.iter().zip(&theirs).map(|(a, b)| a - b).fold(f64::INFINITY, f64::min);
        let (mut won, mut lost) = (0, 0);
        for (a, b) in results[c].iter().flatten().zip(results[0].iter().flatten()) {
            for (x, y) in a.episodes.iter().zip(&b.episodes) {
                won += (*x && !*y) as usize;
                lost += (!*x && *y) as usize;
            }
        }
        let passes = halves_run == args.halves as usize
            && gain >= args.min_gain
            && worst >= -args.max_half_loss;
        verdicts.push((c, gain, worst, won, lost, passes, mean(&mine)));
    }
    let adopted = verdicts.iter().filter(|v| v.5).max_by(|a, b| a.6.total_cmp(&b.6)).map(|v| v.0);
    let chosen = adopted.map_or(&base, |c| &cands[c - 1].1);
    let mut written = chosen.clone();
    written.turning = bench.robot.profile.turning.clone();
    let toml = format!(
        "# Written by hint-bench tune ({}): {} on {} dev episodes per half; see tune.json.\n{}",
        bench.robot.robot,
        adopted.map_or("no candidate met the rule: the baseline".to_string(), |c| format!(
            "adopted '{}'",
            label_of(c)
        )),
        per_half,
        written.to_toml()
    );
    std::fs::write(args.out.join(PROFILE), &toml)?;
    if args.write {
        let path = dir.join("dynamics").join(&bench.robot.robot).join(PROFILE);
        ServingProfile::parse(&toml, &path).map_err(anyhow::Error::from)?;
        std::fs::write(&path, &toml).with_context(|| format!("writing {}", path.display()))?;
    }
    let cand_json: Vec<Value> = (0..=cands.len())
        .map(|c| {
            let halves: Vec<Value> = results[c]
                .iter()
                .flatten()
                .map(|r| {
                    let n = r.episodes.len();
                    json!({"episodes": n, "successes": r.successes, "collisions": r.collisions,
                           "timeouts": r.timeouts, "success_rate": r.successes as f64 / n.max(1) as f64,
                           "wilson95": wilson95(r.successes, n), "per_episode": r.episodes})
                })
                .collect();
            let v = verdicts.iter().find(|v| v.0 == c);
            json!({"label": label_of(c), "profile": profile_of(c), "halves": halves,
                   "gain_points": v.map(|v| v.1), "worst_half_points": v.map(|v| v.2),
                   "paired_won": v.map(|v| v.3), "paired_lost": v.map(|v| v.4), "passes_rule": v.map(|v| v.5)})
        })
        .collect();
    let out = json!({
        "robot": bench.robot.robot, "sim_robot": sim.name(), "env": env.name(), "split": "dev",
        "first_world": args.first_world, "worlds_per_half": args.worlds, "starts": args.starts,
        "halves": args.halves, "grid": args.grid, "from_generic": args.from_generic,
        "rule": {"min_gain_points": args.min_gain, "max_half_loss_points": args.max_half_loss,
                 "text": "adopt the best mean of the candidates that ran every half, gained at least min_gain over the baseline on their mean and lost no more than max_half_loss on any half"},
        "screen_baseline_percent": base_first,
        "confirmed": confirmed.iter().map(|&c| label_of(c)).collect::<Vec<_>>(),
        "adopted": adopted.map(label_of),
        "candidates": cand_json,
        "seconds": t0.elapsed().as_secs_f64(),
        "precision": args.precision.name(),
        "models": dir,
    });
    std::fs::write(args.out.join("tune.json"), serde_json::to_string_pretty(&out)?)?;
    plot(&out, &args.out.join("tune.png"))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!("{:<34} success per half (paired won/lost, gain, rule)", "candidate");
    for c in &out["candidates"].as_array().cloned().unwrap_or_default() {
        let rates: Vec<String> = c["halves"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|h| format!("{:.0}%", 100.0 * h["success_rate"].as_f64().unwrap_or(0.0)))
            .collect();
        println!(
            "{:<34} {:<24} {}",
            c["label"].as_str().unwrap_or(""),
            rates.join(" / "),
            match c["gain_points"].as_f64() {
                Some(g) => format!(
                    "+{}/-{}, {g:+.1} pts, {}",
                    c["paired_won"],
                    c["paired_lost"],
                    if c["passes_rule"].as_bool() == Some(true) { "passes" } else { "fails" }
                ),
                None => String::new(),
            }
        );
    }
    match adopted {
        Some(c) => {
            println!("adopted: {} (profile in {})", label_of(c), args.out.join(PROFILE).display())
        }
        None => println!(
            "no candidate met the rule (+{} points, no half below -{}): the baseline stays",
            args.min_gain, args.max_half_loss
        ),
    }
    println!(
        "{:.0} s of compute; evidence in {}",
        t0.elapsed().as_secs_f64(),
        args.out.join("tune.json").display()
    );
    Ok(())
}

/// Success per candidate and half with 95 % Wilson intervals.
fn plot(out: &Value, path: &std::path::Path) -> anyhow::Result<()> {
    use plotters::prelude::*;
    hint_models::plot::register_font();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("{}: {e}", path.display());
    let cands = out["candidates"].as_array().cloned().unwrap_or_default();
    let root = BitMapBackend::new(path, (1000, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let n = cands.len() as f64;
    // The axis from a tenth below the lowest interval, so that a few points' difference shows.
    let lowest = cands
        .iter()
        .flat_map(|c| c["halves"].as_array().into_iter().flatten())
        .filter_map(|h| h["wilson95"][0].as_f64())
        .fold(1.0f64, f64::min);
    let floor = ((lowest - 0.05) * 10.0).floor().clamp(0.0, 9.0) / 10.0;
    let mut c = ChartBuilder::on(&root)
        .caption(
            format!(
                "tune: {} in {} (dev worlds), success per candidate",
                out["robot"].as_str().unwrap_or(""),
                out["env"].as_str().unwrap_or("")
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(110)
        .y_label_area_size(50)
        .build_cartesian_2d(-0.5..n - 0.5, floor..1.0)
        .map_err(|e| err(&e))?;
    let labels: Vec<String> =
        cands.iter().map(|c| c["label"].as_str().unwrap_or("").to_string()).collect();
    c.configure_mesh()
        .x_labels(cands.len().max(1))
        .x_label_formatter(&|x| labels.get(x.round() as usize).cloned().unwrap_or_default())
        .x_label_style(("sans-serif", 12).into_font().transform(FontTransform::Rotate90))
        .y_desc("success")
        .draw()
        .map_err(|e| err(&e))?;
    let colours = [
        RGBColor(30, 110, 230),
        RGBColor(230, 120, 30),
        RGBColor(40, 160, 70),
        RGBColor(150, 60, 170),
    ];
    let (first, per) =
        (out["first_world"].as_u64().unwrap_or(0), out["worlds_per_half"].as_u64().unwrap_or(0));
    let mut labelled = Vec::new();
    for (i, cand) in cands.iter().enumerate() {
        for (h, half) in cand["halves"].as_array().into_iter().flatten().enumerate() {
            let x = i as f64 + (h as f64 - 1.0) * 0.15;
            let rate = half["success_rate"].as_f64().unwrap_or(0.0);
            let lo = half["wilson95"][0].as_f64().unwrap_or(rate);
            let hi = half["wilson95"][1].as_f64().unwrap_or(rate);
            let colour = colours[h % colours.len()];
            c.draw_series(std::iter::once(PathElement::new([(x, lo), (x, hi)], colour)))
                .map_err(|e| err(&e))?;
            let dot = c
                .draw_series(std::iter::once(Circle::new((x, rate), 4, colour.filled())))
                .map_err(|e| err(&e))?;
            if !labelled.contains(&h) {
                labelled.push(h);
                let from = first + h as u64 * per;
                let role = if h == 0 { "screen" } else { "confirm" };
                dot.label(format!(
                    "half {} ({role}): dev worlds {from}-{}",
                    h + 1,
                    from + per.max(1) - 1
                ))
                .legend(move |(x, y)| Circle::new((x, y), 4, colour.filled()));
            }
        }
    }
    c.configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidates_vary_one_factor_at_a_time_or_every_combination() {
        let base = ServingProfile::default();
        let tries = parse_tries(&["collision=2,3,5".into(), "samples=512,1024".into()]).unwrap();
        let one = candidates(&base, &tries, false).unwrap();
        // collision=3 and samples=1024 are the generic profile's own values: the baseline.
        let labels: Vec<&str> = one.iter().map(|c| c.0.as_str()).collect();
        assert_eq!(labels, ["collision=2", "collision=5", "samples=512"]);
        let grid = candidates(&base, &tries, true).unwrap();
        assert_eq!(grid.len(), 5, "3 x 2 combinations less the baseline");
        assert!(apply(&mut base.clone(), "collision", "-1").is_err(), "ranges are checked");
        assert!(apply(&mut base.clone(), "fisheye", "1").is_err());
        assert!(parse_tries(&["collision".into()]).is_err());
    }

    #[test]
    fn the_plot_is_drawn_with_a_legend_of_halves() {
        let half = |rate: f64| json!({"success_rate": rate, "wilson95": [rate - 0.1, rate + 0.05]});
        let out = json!({
            "robot": "drone-fast", "env": "urban", "first_world": 5, "worlds_per_half": 10,
            "candidates": [
                {"label": "baseline", "halves": [half(0.8), half(0.78), half(0.94)]},
                {"label": "collision=5", "halves": [half(0.84)]},
            ],
        });
        let dir = std::env::temp_dir().join(format!("hint-tune-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tune.png");
        plot(&out, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"), "a PNG");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
