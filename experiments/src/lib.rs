//! HInt's experiments, as a library that `hint-bench` runs as subcommands: what is judged by
//! where robots end up rather than by how fast a plan is.
//! - [`navigate`]: the navigation benchmark on dev or test worlds (Wilson intervals, SPL, the
//!   oracle decomposition of [`oracle`]), and the experiments it tries through the research
//!   wrappers: [`memory`], [`margin`], [`riskmap`], [`reshape`] (collision terms over the engine's
//!   one rescoring wrapper) and [`stride`];
//! - [`paper`]: the paper's tables through a real server and `hint-robot` clients;
//! - [`tune`]: the dev-world tuner of a robot's serving profile; [`turning`]: its turning radii;
//! - [`rank`]: how well the perception model ranks the paths of one image;
//! - [`closed_loop`]: closed-loop episodes in-process, over [`local::LocalPlanner`];
//! - [`flywheel`]: the fleet teaches the server (capture, training, shadow, promotion) end to end;
//! - [`paced`]: robots that drive through a server at a control rate, inside a loaded fleet.

pub mod closed_loop;
pub mod flywheel;
pub mod local;
pub mod margin;
pub mod memory;
pub mod navigate;
pub mod oracle;
pub mod paced;
pub mod paper;
pub mod rank;
pub mod reshape;
pub mod riskmap;
pub mod stride;
#[cfg(test)]
mod testkit;
pub mod tune;
pub mod turning;

pub(crate) use hint_sim::report::percentile;

/// The program `name` of package `package`: `given` (its `--FLAG` value) or the one built beside
/// this one.
///
/// # Errors
/// When it does not exist, saying how to build it.
pub(crate) fn sibling_binary(
    given: Option<&std::path::Path>,
    name: &str,
    package: &str,
    flag: &str,
) -> anyhow::Result<std::path::PathBuf> {
    let bin = match given {
        Some(b) => b.to_path_buf(),
        None => std::env::current_exe()?.with_file_name(name),
    };
    if !bin.exists() {
        anyhow::bail!(
            "{} not found: build it with `cargo build --release -p {package}` (or pass {flag})",
            bin.display()
        );
    }
    Ok(bin)
}
