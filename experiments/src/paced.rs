//! Robots that drive closed loop through a server at a fixed control rate, as real ones do:
//! each control step waits for its tick, asks for a plan with a deadline of one period, and
//! when the answer does not come in time (DEADLINE_EXCEEDED, refused, or late) executes the next
//! step of its previous plan instead, as a robot's controller holds its last plan. `hint-bench
//! load --drive` puts such robots into a loaded fleet, so that what overload costs is measured
//! where it matters: in goals reached, beside the calm fleet's on the same dev-world scenarios.

use std::time::{Duration, Instant};

use anyhow::Context;
use hint_client::{Client, ClientConfig};
use hint_robot::GrpcPlanner;
use hint_sim::closed_loop::{Observation, PlanReply, PlanSource, Scenario, run_episode};
use hint_sim::{EnvKind, RobotKind, WorldSplit};
use serde_json::{Value, json};

use crate::navigate::wilson95;

/// The environment a fleet robot drives in: the room for the cars, the city for the others (the
/// paper's dynamics-variant and new-platform cells).
pub fn home(robot: RobotKind) -> EnvKind {
    match robot {
        RobotKind::Car | RobotKind::CarLimited | RobotKind::CarRightOnly | RobotKind::CarLag => {
            EnvKind::Room
        }
        _ => EnvKind::Urban,
    }
}

/// Driver `i`'s scenarios: `episodes` fixed ones in dev world `first_world + i / fleet` of its
/// robot's home, so that a calm run and a loaded one with the same arguments drive the same
/// episodes (paired).
pub fn scenarios(
    robot: RobotKind,
    i: usize,
    fleet: usize,
    first_world: u64,
    episodes: usize,
) -> Vec<Scenario> {
    let world = WorldSplit::Dev.seed(first_world + (i / fleet.max(1)) as u64);
    Scenario::fixed(home(robot), world, robot, episodes)
}

/// What one paced episode did.
#[derive(Clone, Debug)]
pub struct PacedEpisode {
    /// Reached its goal without collision.
    pub success: bool,
    /// Hit something.
    pub collided: bool,
    /// Control steps.
    pub steps: usize,
    /// Steps whose plan did not come in time (the previous plan's next step was executed).
    pub missed: usize,
    /// Plans answered with fewer samples than asked.
    pub degraded: usize,
    /// The samples each answered plan was made with.
    pub samples_used: Vec<u32>,
}

/// A [`GrpcPlanner`] on a clock: one plan per tick, a period's deadline, the previous plan's
/// next step when the answer is missing.
struct Paced {
    inner: GrpcPlanner,
    period: Duration,
    next: Instant,
    action_dim: usize,
    previous: Vec<f32>,
    missed: usize,
}

impl PlanSource for Paced {
    fn plan(&mut self, obs: &Observation<'_>) -> Result<PlanReply, String> {
        let now = Instant::now();
        if self.next > now {
            std::thread::sleep(self.next - now);
        }
        // A late answer does not shift the clock: the next tick is a period after this one (or
        // now, when a plan took longer than a period).
        self.next = (self.next + self.period).max(Instant::now());
        match self.inner.plan(obs) {
            Ok(reply) => {
                self.previous.clone_from(&reply.plan);
                Ok(reply)
            }
            Err(_) => {
                self.missed += 1;
                Ok(hold(&mut self.previous, self.action_dim))
            }
        }
    }
}

/// What a robot executes when a plan does not come: the previous plan's next step, with the
/// previous plan shifted by that step (its last action repeated) as the warm start, which the
/// server shifts once more for the step that passes meanwhile. Without a plan of two steps or
/// more, it stands still. `previous` becomes the shifted plan.
fn hold(previous: &mut Vec<f32>, action_dim: usize) -> PlanReply {
    let a = action_dim;
    if a == 0 || previous.len() < 2 * a {
        previous.clear();
        return PlanReply { first_action: vec![0.0; a], plan: Vec::new() };
    }
    let mut shifted = previous[a..].to_vec();
    shifted.extend_from_slice(&previous[previous.len() - a..]);
    previous.clone_from(&shifted);
    PlanReply { first_action: shifted[..a].to_vec(), plan: shifted }
}

/// Drives `scenarios` with `robot` through the server at `url`, one plan per `1 / rate` seconds
/// with that deadline, `samples` per plan. Runs on the calling thread (it has its own runtime).
///
/// # Errors
/// A server that cannot be reached, or an episode that fails for a reason other than a plan.
pub fn drive(
    url: &str,
    robot: RobotKind,
    scenarios: &[Scenario],
    rate: f64,
    samples: u32,
) -> anyhow::Result<Vec<PacedEpisode>> {
    // Multi-threaded: the planner drives its calls with `Handle::block_on`, which does not run
    // a current-thread runtime's IO (the connection would never make progress).
    let runtime =
        tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let period = Duration::from_secs_f64(1.0 / rate);
    let config = ClientConfig { timeout: period, attempts: 1, ..ClientConfig::default() };
    let client = runtime
        .block_on(Client::connect(url, config))
        .with_context(|| format!("connecting to {url}"))?;
    let mut paced = Paced {
        inner: GrpcPlanner::new(client, runtime.handle().clone(), robot.name(), samples),
        period,
        next: Instant::now(),
        action_dim: robot.spec().action_dim(),
        previous: Vec::new(),
        missed: 0,
    };
    let mut out = Vec::with_capacity(scenarios.len());
    for (i, s) in scenarios.iter().enumerate() {
        paced.previous.clear();
        let (missed, degraded, used) =
            (paced.missed, paced.inner.degraded, paced.inner.samples_used.len());
        let e = run_episode(s, &mut paced, i as u64).map_err(anyhow::Error::msg)?;
        out.push(PacedEpisode {
            success: e.success,
            collided: e.collided,
            steps: e.steps,
            missed: paced.missed - missed,
            degraded: paced.inner.degraded - degraded,
            samples_used: paced.inner.samples_used[used..].to_vec(),
        });
    }
    Ok(out)
}

/// The drivers' episodes as JSON: success with its 95 % interval, collisions, missed and
/// degraded steps, and the samples the answered plans used.
pub fn summary(episodes: &[PacedEpisode]) -> Value {
    let n = episodes.len();
    let won = episodes.iter().filter(|e| e.success).count();
    let steps: usize = episodes.iter().map(|e| e.steps).sum();
    let mut used: Vec<f64> =
        episodes.iter().flat_map(|e| e.samples_used.iter().map(|&s| f64::from(s))).collect();
    used.sort_by(f64::total_cmp);
    json!({
        "episodes": n,
        "success": won,
        "success_rate": if n > 0 { won as f64 / n as f64 } else { f64::NAN },
        "success_wilson95": wilson95(won, n),
        "collisions": episodes.iter().filter(|e| e.collided).count(),
        "steps": steps,
        "missed_steps": episodes.iter().map(|e| e.missed).sum::<usize>(),
        "degraded_steps": episodes.iter().map(|e| e.degraded).sum::<usize>(),
        "samples_p50": if used.is_empty() { Value::Null } else { json!(crate::percentile(&used, 0.5)) },
        "outcomes": episodes.iter().map(|e| e.success).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_plan_executes_the_previous_plans_next_step() {
        // Three steps of two actions.
        let mut previous = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let r = hold(&mut previous, 2);
        assert_eq!(r.first_action, [3.0, 4.0]);
        assert_eq!(r.plan, [3.0, 4.0, 5.0, 6.0, 5.0, 6.0]);
        let r = hold(&mut previous, 2);
        assert_eq!(r.first_action, [5.0, 6.0], "a second miss goes one step further");
        let mut none = Vec::new();
        let r = hold(&mut none, 2);
        assert_eq!(r.first_action, [0.0, 0.0], "no plan yet: stand still");
        assert!(r.plan.is_empty());
    }

    #[test]
    fn cars_drive_in_the_room_and_the_others_in_the_city() {
        assert_eq!(home(RobotKind::CarLag), EnvKind::Room);
        assert_eq!(home(RobotKind::DroneFast), EnvKind::Urban);
        let a = scenarios(RobotKind::Jackal, 1, 4, 0, 2);
        let b = scenarios(RobotKind::Jackal, 1, 4, 0, 2);
        assert_eq!(a.len(), 2);
        assert_eq!((a[0].start, a[0].goal), (b[0].start, b[0].goal), "the same episodes twice");
    }
}
