//! Each robot's served default reward: the paper's preset for its kind plus the weights tuned on
//! dev worlds. The service plans with it when a request leaves the reward kind unspecified, and
//! the benchmarks use it so that they measure what the service does.

use crate::eval::views::Views;
use crate::plan::PlannerKind;
use crate::reward::RewardKind;

/// The reward preset the paper uses for a robot: goal heading for the cars, angle to the goal
/// (with action magnitude) for the others.
pub fn default_reward(robot: &str) -> RewardKind {
    if robot.starts_with("car") { RewardKind::GoalHeading } else { RewardKind::GoalAngle }
}

/// Weight of the collision term the server plans with by default (a request that leaves the
/// reward kind unspecified), in place of the paper's 1.0, for every robot but the fast drone
/// ([`FAST_DRONE_COLLISION_WEIGHT`]). Chosen on dev worlds with `hint-bench navigate --weight
/// collision=W` (docs/RESULTS.md): 3 raised success on every cell over 1; 8 made the cars too
/// timid to arrive in time. Rechecked with perception version 3: 5 lost episodes to timeouts on
/// the other seven cells.
pub const DEFAULT_COLLISION_WEIGHT: f32 = 3.0;

/// Weight of the progress term for robots that choose their own speed (the differential
/// drives), in place of the preset's 1.0: with 1 the Jackals often stalled until the step limit.
/// At collision weight 1, 2 and 3 did equally well on dev worlds; at the served collision weight
/// 3, 3 beat 2 on both dev halves for both Jackals (jackal 80 / 86 -> 84 / 94 %, jackal-limited
/// 74 / 84 -> 84 / 88 %, 400 paired episodes; 4 collided more) and lifted the Kobuki (25 -> 36 %).
/// The drones fly at a set speed and did no better with 2 (the fast drone does better with less:
/// [`FAST_DRONE_PROGRESS_WEIGHT`]).
pub const DEFAULT_PROGRESS_WEIGHT: f32 = 3.0;

/// Weight of the progress term for the fast drone, in place of the preset's 1.0. Chosen on five
/// dev halves of 50 episodes (`hint-bench navigate --cells drone-fast:urban --weight
/// progress=W`, docs/RESULTS.md): 0.25 against 1 was 68 / 68 / 80 / 78 / 68 % against 70 / 60 /
/// 74 / 78 / 66 % (12 episodes won, 5 lost of 250; collisions 76 -> 69). The slow drone keeps
/// the preset.
pub const FAST_DRONE_PROGRESS_WEIGHT: f32 = 0.25;

/// Weight of the collision term for the fast drone, in place of [`DEFAULT_COLLISION_WEIGHT`].
/// Chosen with perception version 3 on five dev halves of 50 episodes (`hint-bench navigate
/// --cells drone-fast:urban --weight collision=W`, bf16, docs/RESULTS.md section 2): 8 against
/// 3 was 82 / 74 / 88 / 92 / 90 % against 76 / 68 / 82 / 86 / 84 % (6 points up on every half;
/// collisions 52 -> 35), 5 half as much on the first three, 12 no better than 8 and with more
/// timeouts. With version 2 the weight had not mattered (section 2): what version 3 sees it
/// now ranks well enough for a heavier penalty to steer by. The other robots keep 3.
pub const FAST_DRONE_COLLISION_WEIGHT: f32 = 8.0;

/// Weight of the cost-to-go term ([`crate::reward::cost_to_go`]) for the right-only car, whose
/// heading term is switched off in its place: the turning-aware distance to the goal tells it
/// which right turns lead into the loop a goal on its left needs, where the heading error
/// rewards pointing at the goal it cannot turn towards. Chosen on dev worlds (docs/RESULTS.md
/// section 2, "A turning-aware cost-to-go"): with the heading term kept every weight lost;
/// without it 0.1 / 0.2 / 0.3 / 0.45 gave 54 / 62 / 64 / 34 % against 54 % on the first half,
/// and 0.2 on five halves of 50 episodes 62 / 68 / 70 / 54 / 66 % against 54 / 70 / 62 / 52 /
/// 50 % (45 episodes won, 29 lost; collisions 84 -> 59). The other cars neither gained nor lost
/// with it and keep the preset.
pub const RIGHT_ONLY_COST_TO_GO_WEIGHT: f32 = 0.2;

/// The weights a robot's default reward sets beyond its preset ([`default_reward`]): what the
/// server plans with when a request leaves the reward kind unspecified. A request that names a
/// kind gets the paper's preset; its `RewardWeights` override either.
pub fn default_weights(robot: &str) -> Vec<(String, f32)> {
    let collision =
        if robot == "drone-fast" { FAST_DRONE_COLLISION_WEIGHT } else { DEFAULT_COLLISION_WEIGHT };
    let mut w = vec![("collision".to_string(), collision)];
    if matches!(robot, "jackal" | "jackal-limited" | "kobuki") {
        w.push(("progress".to_string(), DEFAULT_PROGRESS_WEIGHT));
    }
    if robot == "drone-fast" {
        w.push(("progress".to_string(), FAST_DRONE_PROGRESS_WEIGHT));
    }
    if robot == "car-right-only" {
        w.push(("heading".to_string(), 0.0));
        w.push(("cost_to_go".to_string(), RIGHT_ONLY_COST_TO_GO_WEIGHT));
    }
    w
}

/// The robots whose plans the zoomed views judge ([`crate::eval::views`]) when the server runs
/// `--ensemble tuned` (its default): none since perception version 4. Version 3 was served with
/// the mirror for every robot and the zoomed views as well for the lagged car (chosen on dev
/// worlds, docs/RESULTS.md); version 4 is a student distilled from that ensemble (it learned
/// the larger of version 3's probabilities on the image and its mirror, `hint-train perception
/// --teacher`), and judged in the image as taken alone it matched the ensemble on three dev
/// halves (mean 87.33 -> 87.24 %, the lagged car 120 -> 119 of 150) at half the head's work for
/// every robot and a quarter for the lagged car (docs/decisions/).
pub const ZOOMED_ROBOTS: &[&str] = &[];

/// The robots the service plans over several horizons of their dynamics model
/// ([`crate::eval::blocks`]) when the repository has a long perception model
/// (`perception-long/`, the shipped one 20 steps: two blocks). Chosen on three dev halves of 50
/// episodes per cell, plain against two blocks judged by the 20-step fine-tune (docs/RESULTS.md,
/// section 2, "A 20-step horizon with every step planned"): the limited Jackal gained on two
/// halves and held on the third (78 -> 84, 92 -> 92, 90 -> 98 %; 9 episodes won, 2 lost;
/// timeouts 18 -> 9); the plain Jackal, the cars and the drones did not gain (the lagged car
/// lost 20 and 16 points), and a plan takes twice as long. HInt's planners only: the
/// conventional hierarchy, whose 20-step pose plan the limited Jackal then cannot track, fell
/// from 76 to 2 % on the same dev half (38 timeouts), so it keeps one horizon
/// ([`plans_long_horizon`]).
pub const LONG_HORIZON_ROBOTS: &[&str] = &["jackal-limited"];

/// Whether `robot`'s plans by `planner` are made in blocks when the repository has a long
/// perception model: [`LONG_HORIZON_ROBOTS`] under HInt's planners.
pub fn plans_long_horizon(robot: &str, planner: PlannerKind) -> bool {
    planner != PlannerKind::Hierarchy && LONG_HORIZON_ROBOTS.contains(&robot)
}

/// The views that judge `robot`'s plans under `--ensemble tuned`: the image as taken (the
/// served student judges alone what the mirror ensemble judged, [`ZOOMED_ROBOTS`]), and the
/// zoomed views for [`ZOOMED_ROBOTS`].
pub fn default_views(robot: &str) -> Views {
    Views { mirror: false, zoom: ZOOMED_ROBOTS.contains(&robot) }
}

/// Every view some robot's tuned views use: what a `--ensemble tuned` evaluator encodes.
pub fn tuned_views() -> Views {
    Views { mirror: false, zoom: !ZOOMED_ROBOTS.is_empty() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::Reward;

    #[test]
    fn default_weights_are_the_tuned_ones_and_apply_to_the_preset() {
        let mut r = Reward::preset(default_reward("jackal"), [0.0, 5.0]);
        for (name, v) in default_weights("jackal") {
            r.set_weight(&name, v).unwrap();
        }
        assert_eq!((r.collision, r.progress, r.angle), (3.0, 3.0, 0.3));
        let slow: Vec<String> = default_weights("drone-slow").into_iter().map(|w| w.0).collect();
        assert_eq!(slow, ["collision"], "the slow drone keeps the preset's progress weight");
        let mut fast = Reward::preset(default_reward("drone-fast"), [0.0, 5.0]);
        for (name, v) in default_weights("drone-fast") {
            fast.set_weight(&name, v).unwrap();
        }
        assert_eq!((fast.collision, fast.progress, fast.angle), (8.0, 0.25, 0.3));
        assert_eq!(default_reward("car-lag"), RewardKind::GoalHeading);
        let mut right = Reward::preset(default_reward("car-right-only"), [0.0, 5.0]);
        for (name, v) in default_weights("car-right-only") {
            right.set_weight(&name, v).unwrap();
        }
        assert_eq!((right.heading, right.cost_to_go), (0.0, RIGHT_ONLY_COST_TO_GO_WEIGHT));
        let car: Vec<String> = default_weights("car").into_iter().map(|w| w.0).collect();
        assert_eq!(car, ["collision"], "the plain car keeps the preset's heading term");
        assert_eq!(default_views("car-lag"), Views::ONE, "the distilled student judges alone");
        assert_eq!(default_views("car"), Views::ONE);
        assert_eq!(tuned_views(), Views::ONE, "nothing is encoded that no robot uses");
        assert!(plans_long_horizon("jackal-limited", PlannerKind::HintMppi));
        assert!(plans_long_horizon("jackal-limited", PlannerKind::HintCem));
        assert!(!plans_long_horizon("jackal-limited", PlannerKind::Hierarchy));
        assert!(!plans_long_horizon("jackal", PlannerKind::HintMppi));
    }
}
