//! `hint-bench turning`: measures how tightly each robot of a repository turns each way (the
//! curvature the reward's cost-to-go assumes, [`hint_engine::models::measure_turning`]) and, with
//! `--write`, caches it in the `[turning]` table of each robot's serving profile with the dynamics
//! model's version, so that the server loads it instead of measuring (it measures again when the
//! version differs). The rest of each profile, comments included, is kept as it is.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use hint_engine::models::{PlanModels, default_repository, measure_turning};
use hint_format::profile::{PROFILE, ServingProfile};

/// Arguments of `hint-bench turning`.
#[derive(Args)]
pub struct TurningArgs {
    /// Model repository (default: the shipped one).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Write each measurement into the robot's `serving.toml` (created if it has none).
    #[arg(long)]
    write: bool,
    /// Print JSON only.
    #[arg(long)]
    json: bool,
}

/// `text` with its `[turning]` table (if any) replaced by `table`.
fn with_turning(text: &str, table: &str) -> String {
    let mut out = String::new();
    let mut skipping = false;
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with('[') {
            skipping = t.starts_with("[turning]");
        }
        if !skipping {
            out.push_str(line);
            out.push('\n');
        }
    }
    while out.ends_with("\n\n") {
        out.pop();
    }
    if !out.is_empty() {
        out.push('\n');
    }
    out.push_str(table);
    out
}

fn write_profile(dir: &Path, right: f32, left: f32, version: &str) -> anyhow::Result<()> {
    let path = dir.join(PROFILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    // Written exactly (f32 as shortest round-trip text), so loading it plans bit for bit as
    // measuring would.
    let table = format!(
        "[turning]  # measured by hint-bench turning; re-measured at load for another model version\nright = {right:?}\nleft = {left:?}\ndynamics_version = \"{version}\"\n"
    );
    let new = with_turning(&text, &table);
    ServingProfile::parse(&new, &path).map_err(anyhow::Error::from)?;
    let tmp = path.with_extension("toml.tmp");
    std::fs::write(&tmp, &new).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Runs the measurement.
///
/// # Errors
/// Unreadable models, a profile that cannot be written.
pub fn run(args: TurningArgs) -> anyhow::Result<()> {
    let dir = args.models.clone().unwrap_or_else(default_repository);
    let models =
        PlanModels::load(&dir).with_context(|| format!("loading models from {}", dir.display()))?;
    let mut rows = Vec::new();
    for (name, r) in &models.robots {
        let [right, left] = measure_turning(&r.dynamics, &models.perception)
            .map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        if args.write {
            write_profile(&dir.join("dynamics").join(name), right, left, &r.manifest.version)?;
        }
        rows.push(serde_json::json!({"robot": name, "right": right, "left": left, "version": r.manifest.version}));
        if !args.json {
            println!(
                "{name:<16} right {right:.3} 1/m, left {left:.3} 1/m (dynamics version {})",
                r.manifest.version
            );
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else if args.write {
        println!("cached in each robot's {PROFILE}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::with_turning;

    #[test]
    fn the_turning_table_is_replaced_and_the_rest_kept() {
        let text = "# mine\n[reward]\ncollision = 3.0\n\n[turning]\nright = 1.0\nleft = 1.0\ndynamics_version = \"0\"\n\n[views]\nmirror = false\n";
        let t = "[turning]\nright = 2.0\nleft = 0.5\ndynamics_version = \"1\"\n";
        let out = with_turning(text, t);
        assert!(out.starts_with("# mine\n[reward]\ncollision = 3.0\n"), "{out}");
        assert!(out.contains("[views]\nmirror = false") && out.ends_with(t), "{out}");
        assert_eq!(out.matches("[turning]").count(), 1);
        assert_eq!(with_turning("", t), t);
    }
}
