//! The GPU evaluator against the CPU evaluator on seeded batches: embeddings, rollouts and
//! rewards of a mixed batch, and whole MPPI and CEM plans. On any adapter wgpu finds, lavapipe
//! included (CI installs it); without one each test says so and passes, unless
//! `HINT_REQUIRE_GPU=1` (set by `.ci/run`) makes a missing adapter a failure.

use std::sync::{Arc, OnceLock};

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64;

use super::{AdapterPolicy, GpuContext, GpuEvaluator};
use crate::eval::cpu::CpuEvaluator;
use crate::eval::fallback::FallbackEvaluator;
use crate::eval::views::Views;
use crate::eval::{EvalOutput, EvalRequest, Evaluator, ImageInput, Samples};
use crate::planner::tests::shipped;
use crate::planner::{Cem, CemConfig, Mppi, MppiConfig, Plan, PlanRequest, Planner};
use crate::reward::{Reward, RewardKind};

/// Tolerances: the shaders use the hardware's `tanh`, `exp`, `log`, `cos` and `atan2` and sum
/// in another order; the CPU uses rational approximations (< 2e-6) and gemm's order.
const TOL_EMBEDDING: f32 = 1e-3;
const TOL_ROLLOUT: f32 = 1e-3;

fn context() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Result<Arc<GpuContext>, String>> = OnceLock::new();
    match CTX.get_or_init(|| GpuContext::open(AdapterPolicy::AllowSoftware)) {
        Ok(c) => Some(c.clone()),
        Err(e) => {
            if std::env::var("HINT_REQUIRE_GPU").is_ok_and(|v| v == "1") {
                panic!("HINT_REQUIRE_GPU=1 but no adapter: {e}");
            }
            eprintln!(
                "SKIPPED: GPU evaluator test, no adapter ({e}); apt-get install mesa-vulkan-drivers for lavapipe"
            );
            None
        }
    }
}

fn evaluators() -> Option<(GpuEvaluator, CpuEvaluator)> {
    let ctx = context()?;
    let p = shipped().perception.clone();
    let gpu = GpuEvaluator::new(ctx, p.clone()).expect("the shaders build");
    Some((gpu, CpuEvaluator::new(p)))
}

fn image(seed: u64) -> Vec<u8> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..shipped().perception.frame_bytes()).map(|_| rng.random_range(0..=255u8)).collect()
}

/// `k` action sequences of `d`'s horizon, uniform within its bounds.
fn random_actions(d: &crate::eval::PackedDynamics, k: usize, seed: u64) -> Vec<f32> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..k * d.horizon * d.action_dim)
        .map(|i| {
            let j = i % d.action_dim;
            rng.random_range(d.action_low[j]..d.action_high[j])
        })
        .collect()
}

/// Largest |a - b| / max(1, |b|); on failure both vectors go to a file named in the panic.
fn compare(what: &str, gpu: &[f32], cpu: &[f32], tol: f32) {
    assert_eq!(gpu.len(), cpu.len(), "{what}: lengths");
    let (worst, at) = gpu
        .iter()
        .zip(cpu)
        .enumerate()
        .map(|(i, (g, c))| ((g - c).abs() / c.abs().max(1.0), i))
        .fold((0.0f32, 0), |a, b| if b.0 > a.0 || b.0.is_nan() { b } else { a });
    if worst.is_nan() || worst > tol {
        let path =
            std::env::temp_dir().join(format!("hint-gpu-vs-cpu-{}.json", what.replace(' ', "-")));
        let body = format!("{{\"gpu\": {gpu:?}, \"cpu\": {cpu:?}}}").replace("NaN", "null");
        let _ = std::fs::write(&path, body);
        panic!(
            "{what}: GPU and CPU differ by {worst} at {at} (gpu {}, cpu {}), tolerance {tol}; both written to {}",
            gpu[at],
            cpu[at],
            path.display()
        );
    }
}

#[test]
fn embeddings_agree() {
    let Some((gpu, cpu)) = evaluators() else { return };
    let images = [image(1), image(2)];
    let inputs: Vec<ImageInput<'_>> =
        images.iter().map(|i| ImageInput { current: i, previous: None }).collect();
    let g = gpu.encode(&inputs).expect("gpu encodes");
    let c = cpu.encode(&inputs).expect("cpu encodes");
    for (i, (g, c)) in g.iter().zip(&c).enumerate() {
        compare(&format!("embedding {i}"), g, c, TOL_EMBEDDING);
    }
    let short = [0u8; 10];
    let err = gpu.encode(&[ImageInput { current: &short, previous: None }]).unwrap_err();
    assert!(err.to_string().contains("image 0 has 10 bytes"), "{err}");
}

#[test]
fn rollouts_and_rewards_agree_on_a_mixed_batch() {
    let Some((gpu, cpu)) = evaluators() else { return };
    let m = shipped();
    let img = image(3);
    let emb = cpu.encode(&[ImageInput { current: &img, previous: None }]).unwrap().remove(0);
    let mut rng = Pcg64::seed_from_u64(4);
    let robots = ["jackal", "car-lag", "drone-fast", "car-right-only"];
    let rewards = [
        // Goal regions that some samples reach and others do not (the arrival branch).
        Reward::preset(RewardKind::GoalAngle, [-2.0, 5.0]).with_goal_radius(3.0),
        Reward::preset(RewardKind::GoalHeading, [3.0, 4.0]).with_goal_radius(1.5),
        Reward::preset(RewardKind::NoGoal, [0.0, 0.0]),
        // The cost-to-go of a car that turns right only, to a goal on its left.
        Reward {
            heading: 0.0,
            cost_to_go: 0.2,
            ..Reward::preset(RewardKind::GoalHeading, [4.0, 3.0]).with_goal_radius(1.0)
        },
    ];
    let turning = m.robot("car-right-only").unwrap().dynamics.turning;
    assert!(turning[0] > 0.3, "the right-only car turns right: {turning:?}");
    let h = m.perception.horizon;
    let k = [300usize, 130, 65, 90];
    let mut states = Vec::new();
    let mut samples = Vec::new();
    for (r, &n) in robots.iter().zip(&k) {
        let d = &m.robot(r).unwrap().dynamics;
        states.push((0..d.state_dim).map(|_| rng.random_range(-0.5..0.5f32)).collect::<Vec<_>>());
        samples.push(
            (0..n * h * d.action_dim)
                .map(|i| {
                    let j = i % d.action_dim;
                    rng.random_range(d.action_low[j]..d.action_high[j])
                })
                .collect::<Vec<_>>(),
        );
    }
    // Pose changes scored by perception alone with a tracking term (the hierarchy's stages).
    let poses: Vec<f32> = (0..40 * h * 3).map(|_| rng.random_range(-0.6..0.6f32)).collect();
    let target: Vec<f32> = (0..h * 3).map(|i| 0.05 * i as f32).collect();
    let track = Reward { collision: 1.0, track: 0.5, target, ..Reward::default() };
    let mut batch: Vec<EvalRequest<'_>> = robots
        .iter()
        .enumerate()
        .map(|(i, r)| EvalRequest {
            views: Views::ALL,
            embedding: &emb,
            dynamics: &m.robot(r).unwrap().dynamics,
            state: &states[i],
            samples: Samples::Actions(&samples[i]),
            reward: &rewards[i],
        })
        .collect();
    batch.push(EvalRequest {
        views: Views::ALL,
        embedding: &emb,
        dynamics: &m.robot("jackal").unwrap().dynamics,
        state: &states[0],
        samples: Samples::PoseChanges(&poses),
        reward: &track,
    });
    let mut g = vec![EvalOutput::default(); batch.len()];
    let mut c = vec![EvalOutput::default(); batch.len()];
    gpu.evaluate(&batch, &mut g).expect("gpu evaluates");
    cpu.evaluate(&batch, &mut c).expect("cpu evaluates");
    for (i, (g, c)) in g.iter().zip(&c).enumerate() {
        compare(
            &format!("request {i} pose changes"),
            &g.pose_changes,
            &c.pose_changes,
            TOL_ROLLOUT,
        );
        compare(&format!("request {i} collision"), &g.collision, &c.collision, TOL_ROLLOUT);
        compare(&format!("request {i} reward"), &g.reward, &c.reward, TOL_ROLLOUT);
    }
    assert!(c[0].collision.iter().any(|&p| p > 0.01), "the comparison sees non-trivial collisions");
    // A smaller batch next: the evaluator reuses its (larger) buffers from the first call.
    let mut again = vec![EvalOutput::default(); 1];
    gpu.evaluate(&batch[1..2], &mut again).expect("gpu evaluates again");
    compare("request 1 again, reused buffers", &again[0].reward, &c[1].reward, TOL_ROLLOUT);
    compare(
        "request 1 again, pose changes",
        &again[0].pose_changes,
        &c[1].pose_changes,
        TOL_ROLLOUT,
    );
}

fn plan_requests<'a>(
    emb: &'a [f32],
    states: &'a [Vec<f32>],
    reward: &'a Reward,
    warm: &'a [Vec<f32>],
) -> Vec<PlanRequest<'a>> {
    let m = shipped();
    ["jackal", "car-right-only"]
        .iter()
        .enumerate()
        .map(|(i, r)| PlanRequest {
            // The second robot is judged by the image and its mirror alone, as the tuned
            // ensemble judges every robot but the lagged car (no matter to a plain evaluator).
            views: if i == 0 { Views::ALL } else { Views { mirror: true, zoom: false } },
            embedding: emb,
            dynamics: &m.robot(r).unwrap().dynamics,
            state: &states[i],
            reward,
            warm_start: (i == 1).then(|| warm[i].as_slice()),
            seed: 11 + i as u64,
        })
        .collect()
}

/// An embedding of image `seed`, the two planning robots' states (all `state`) and warm starts
/// (`warm(dynamics)`).
fn fixture(
    cpu: &CpuEvaluator,
    seed: u64,
    state: f32,
    warm: impl Fn(&crate::eval::PackedDynamics) -> Vec<f32>,
) -> (Vec<f32>, Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let m = shipped();
    let img = image(seed);
    let emb = cpu.encode(&[ImageInput { current: &img, previous: None }]).unwrap().remove(0);
    let robots = ["jackal", "car-right-only"].map(|r| &m.robot(r).unwrap().dynamics);
    let states = robots.iter().map(|d| vec![state; d.state_dim]).collect();
    let warms = robots.iter().map(|d| warm(d)).collect();
    (emb, states, warms)
}

fn check_plans(what: &str, g: &[Plan], c: &[Plan], tol_actions: f32) {
    for (i, (g, c)) in g.iter().zip(c).enumerate() {
        compare(&format!("{what} {i} actions"), &g.actions, &c.actions, tol_actions);
        compare(
            &format!("{what} {i} plan pose changes"),
            &g.pose_changes,
            &c.pose_changes,
            20.0 * tol_actions,
        );
        compare(
            &format!("{what} {i} plan collision"),
            &g.collision,
            &c.collision,
            20.0 * tol_actions,
        );
        compare(&format!("{what} {i} score"), &[g.score], &[c.score], 20.0 * tol_actions);
        assert_eq!(g.samples, c.samples, "{what} {i}: samples counted alike");
        assert_eq!(g.first_action, g.actions[..g.first_action.len()]);
    }
}

#[test]
fn mppi_plans_agree() {
    let Some((gpu, cpu)) = evaluators() else { return };
    let (emb, states, warm) = fixture(&cpu, 5, 0.1, |d| {
        (0..d.horizon * d.action_dim).map(|i| d.action_high[i % d.action_dim] * 0.5).collect()
    });
    let reward = Reward::preset(RewardKind::GoalAngle, [-3.0, 5.0]);
    let reqs = plan_requests(&emb, &states, &reward, &warm);
    // Two iterations, so the second samples around a mean the device computed.
    let mppi = Mppi::new(MppiConfig { samples: 512, iterations: 2, ..MppiConfig::default() });
    let g = mppi.plan(&gpu, &reqs).expect("gpu plans");
    let c = mppi.plan(&cpu, &reqs).expect("cpu plans");
    check_plans("mppi", &g, &c, 2e-3);
}

#[test]
fn cem_plans_agree() {
    let Some((gpu, cpu)) = evaluators() else { return };
    let (emb, states, warm) =
        fixture(&cpu, 6, 0.0, |d| vec![d.action_high[0]; d.horizon * d.action_dim]);
    let reward = Reward::preset(RewardKind::GoalHeading, [2.0, 5.0]);
    let reqs = plan_requests(&emb, &states, &reward, &warm);
    // One round: the best of the same uniform samples (same bits on both sides).
    let one = Cem::new(CemConfig {
        first_samples: 512,
        samples: 256,
        elites: 32,
        rounds: 1,
        ..CemConfig::default()
    });
    check_plans(
        "cem 1 round",
        &one.plan(&gpu, &reqs).unwrap(),
        &one.plan(&cpu, &reqs).unwrap(),
        1e-5,
    );
    // Three rounds: elites, covariance and Cholesky factor on the device. The elite sets can
    // differ where two rewards tie within float error, so compare the outcome, not the bits.
    let three = Cem::new(CemConfig {
        first_samples: 512,
        samples: 256,
        elites: 32,
        rounds: 3,
        ..CemConfig::default()
    });
    let g = three.plan(&gpu, &reqs).unwrap();
    let c = three.plan(&cpu, &reqs).unwrap();
    for (i, (g, c)) in g.iter().zip(&c).enumerate() {
        let d = &reqs[i].dynamics;
        for (j, a) in g.actions.iter().enumerate() {
            let b = j % d.action_dim;
            assert!(*a >= d.action_low[b] && *a <= d.action_high[b], "cem {i}: {a} out of bounds");
        }
        let gap = (g.score - c.score).abs() / c.score.abs().max(1.0);
        assert!(gap < 0.05, "cem {i}: GPU score {} vs CPU {}", g.score, c.score);
        assert_eq!(g.samples, c.samples);
    }
}

#[test]
fn a_lost_gpu_falls_back_to_the_cpu() {
    // A context of its own: losing it must not break the other tests.
    let ctx = match GpuContext::open(AdapterPolicy::AllowSoftware) {
        Ok(c) => c,
        Err(e) => {
            assert!(
                std::env::var("HINT_REQUIRE_GPU").map_or(true, |v| v != "1"),
                "no adapter: {e}"
            );
            eprintln!("SKIPPED: fallback test, no adapter ({e})");
            return;
        }
    };
    let m = shipped();
    let p = m.perception.clone();
    let eval = FallbackEvaluator::new(GpuEvaluator::new(ctx.clone(), p.clone()).unwrap(), p);
    assert!(eval.backend().starts_with("gpu: "), "{}", eval.backend());
    let img = image(7);
    let emb = eval.encode(&[ImageInput { current: &img, previous: None }]).unwrap().remove(0);
    let d = &m.robot("jackal").unwrap().dynamics;
    let state = vec![0.0; d.state_dim];
    let reward = Reward::preset(RewardKind::GoalAngle, [0.0, 5.0]);
    let req = PlanRequest {
        views: Views::ALL,
        embedding: &emb,
        dynamics: d,
        state: &state,
        reward: &reward,
        warm_start: None,
        seed: 1,
    };
    let mppi = Mppi::new(MppiConfig { samples: 128, ..MppiConfig::default() });
    let before = mppi.plan(&eval, &[req]).expect("plans on the GPU").remove(0);
    ctx.lose();
    let after = mppi.plan(&eval, &[req]).expect("plans on the CPU after the loss").remove(0);
    assert!(eval.fell_back());
    assert_eq!(eval.backend(), "cpu");
    compare("plan before and after the fallback", &after.actions, &before.actions, 2e-3);
    eval.encode(&[ImageInput { current: &img, previous: None }]).expect("encodes on the CPU");
}

/// The mirror ensemble on the device against its CPU twin: embeddings (two views each), a
/// rollout's collision probabilities (the step-wise max of two heads) and a whole MPPI plan.
#[test]
fn the_mirror_ensemble_agrees_with_the_cpu() {
    ensemble_agrees_with_the_cpu(Views { mirror: true, zoom: false }, shipped().perception.clone());
}

/// The same for the four views of the mirror and zoom ensemble (squeezed paths in the shader).
#[test]
fn the_mirror_zoom_ensemble_agrees_with_the_cpu() {
    ensemble_agrees_with_the_cpu(Views { mirror: true, zoom: true }, shipped().perception.clone());
}

/// A perception model with spatial attention (a fresh one, its attention logits redrawn far
/// from uniform) in all four views: the map read back from the encoder, the shared softmax and
/// attended features of `attend` in the shader.
#[test]
fn attention_agrees_with_the_cpu() {
    use hint_models::perception::PerceptionConfig;
    let pc = PerceptionConfig::new().with_attention(true).with_pose_scale([0.8, 0.85, 1.2]);
    let (_, tensors) = crate::eval::cpu::tests::attention_model(&pc, 21);
    let p = crate::eval::PackedPerception::pack("attention", &pc, &tensors).expect("packs");
    assert_eq!(p.cells(), 50);
    ensemble_agrees_with_the_cpu(Views::ALL, Arc::new(p));
}

fn ensemble_agrees_with_the_cpu(views: Views, p: Arc<crate::eval::PackedPerception>) {
    let Some(ctx) = context() else { return };
    let m = shipped();
    let gpu = GpuEvaluator::build(ctx, p.clone(), views).expect("the shaders build");
    let cpu = CpuEvaluator::new(p.clone()).with_views(views);
    let prefix = format!("gpu{}: ", views.suffix());
    assert!(gpu.backend().starts_with(&prefix), "{}", gpu.backend());
    let n = views.count();
    assert_eq!(gpu.embedding_len(), n * p.embedding_len());
    // The CPU ensemble's embedding (both views) of image 7, states 0.1, half-speed warm starts.
    let (emb, states, warm) =
        fixture(&cpu, 7, 0.1, |d| vec![d.action_high[0] * 0.5; d.horizon * d.action_dim]);
    let img = image(7);
    let g_emb =
        gpu.encode(&[ImageInput { current: &img, previous: None }]).expect("gpu encodes").remove(0);
    compare("ensemble embedding", &g_emb, &emb, TOL_EMBEDDING);
    let (first, others) = emb.split_at(p.embedding_len());
    for other in others.chunks(p.embedding_len()) {
        assert!(first.iter().zip(other).any(|(a, b)| (a - b).abs() > 1e-3), "the views differ");
    }

    let d = &m.robot("jackal").unwrap().dynamics;
    let actions = random_actions(d, 200, 8);
    let reward = Reward::preset(RewardKind::GoalAngle, [-2.0, 5.0]).with_goal_radius(2.0);
    let state = vec![0.1; d.state_dim];
    let req = EvalRequest {
        views: Views::ALL,
        embedding: &emb,
        dynamics: d,
        state: &state,
        samples: Samples::Actions(&actions),
        reward: &reward,
    };
    let (mut g, mut c) = (vec![EvalOutput::default()], vec![EvalOutput::default()]);
    gpu.evaluate(&[req], &mut g).expect("gpu evaluates");
    cpu.evaluate(&[req], &mut c).expect("cpu evaluates");
    compare("ensemble collision", &g[0].collision, &c[0].collision, TOL_ROLLOUT);
    compare("ensemble reward", &g[0].reward, &c[0].reward, TOL_ROLLOUT);
    // Not the single view's: the ensemble changes what is predicted.
    let plain = CpuEvaluator::new(p);
    let mut one = vec![EvalOutput::default()];
    plain.evaluate(&[EvalRequest { embedding: first, ..req }], &mut one).unwrap();
    assert!(
        c[0].collision.iter().zip(&one[0].collision).all(|(e, s)| e >= s)
            && c[0].collision.iter().zip(&one[0].collision).any(|(e, s)| e - s > 1e-3),
        "the ensemble's probabilities are at least the single view's, and somewhere above"
    );
    // One batch of requests that name other views: each is judged by its own on the device
    // as on the CPU (whose views the CPU tests check one by one).
    let named = [
        Views::ONE,
        Views { mirror: true, zoom: false },
        Views { mirror: false, zoom: true },
        Views::ALL,
    ];
    let batch: Vec<EvalRequest<'_>> =
        named.iter().map(|&v| EvalRequest { views: v, ..req }).collect();
    let (mut gb, mut cb) = (vec![EvalOutput::default(); 4], vec![EvalOutput::default(); 4]);
    gpu.evaluate(&batch, &mut gb).expect("gpu evaluates");
    cpu.evaluate(&batch, &mut cb).expect("cpu evaluates");
    for (i, (gi, ci)) in gb.iter().zip(&cb).enumerate() {
        let v = named[i];
        compare(&format!("{v:?} collision"), &gi.collision, &ci.collision, TOL_ROLLOUT);
        compare(&format!("{v:?} reward"), &gi.reward, &ci.reward, TOL_ROLLOUT);
    }
    compare("the image alone, in the ensemble", &cb[0].collision, &one[0].collision, 1e-6);
    assert_ne!(cb[0].collision, cb[3].collision, "fewer views, other probabilities");
    // A single view's embedding does not fit the device ensemble either.
    let e =
        gpu.evaluate(&[EvalRequest { embedding: first, ..req }], &mut g).unwrap_err().to_string();
    assert!(e.contains(&format!("expected {}", n * first.len())), "{e}");

    let reqs = plan_requests(&emb, &states, &reward, &warm);
    let mppi = Mppi::new(MppiConfig { samples: 512, iterations: 2, ..MppiConfig::default() });
    let g = mppi.plan(&gpu, &reqs).expect("gpu plans");
    let c = mppi.plan(&cpu, &reqs).expect("cpu plans");
    check_plans("ensemble mppi", &g, &c, 2e-3);
}

/// The limited Jackal planned in blocks ([`crate::eval::blocks`]) with both of its evaluators
/// on the device — the dynamics block by block, each sample from its own state after the
/// first, the long perception model over the 20 steps — agrees with the same on the CPU.
#[test]
fn blocks_agree_with_the_cpu() {
    use crate::eval::blocks::BlockEvaluator;
    let Some(ctx) = context() else { return };
    let m = shipped();
    let (_, long) = m.long_perception.clone().expect("the shipped perception-long/");
    let views = Views { mirror: true, zoom: false };
    let on_gpu = |p| -> Arc<dyn Evaluator> {
        Arc::new(GpuEvaluator::build(ctx.clone(), p, views).expect("the shaders build"))
    };
    let on_cpu = |p| -> Arc<dyn Evaluator> { Arc::new(CpuEvaluator::new(p).with_views(views)) };
    // Every sample judged whole first; then a quarter of them past the first block.
    let robots: Vec<_> = m.block_robots().into_iter().map(|r| r.continuing(1.0).unwrap()).collect();
    assert_eq!(robots.len(), 1, "the limited Jackal alone");
    // Both evaluators of a block plan on one side (`on`), and the one of the steps the robots
    // rank on (the shipped profile's) if asked.
    let side = |on: &dyn Fn(Arc<crate::eval::PackedPerception>) -> Arc<dyn Evaluator>,
                first: bool,
                robots: Vec<crate::eval::blocks::BlockRobot>| {
        let steps = robots[0].first_steps;
        let first = first.then(|| on(crate::eval::blocks::long_perception(&long, steps).into()));
        BlockEvaluator::new(on(m.perception.clone()), on(long.clone()), first, robots).unwrap()
    };
    let (gpu, cpu) = (side(&on_gpu, false, robots.clone()), side(&on_cpu, false, robots.clone()));
    let img = image(9);
    let input = [ImageInput { current: &img, previous: None }];
    let emb = cpu.encode(&input).unwrap().remove(0);
    compare("blocks embedding", &gpu.encode(&input).unwrap().remove(0), &emb, TOL_EMBEDDING);
    let d = &robots[0].planned;
    assert_eq!(d.horizon, 20);
    let k = 64;
    let actions = random_actions(d, k, 10);
    let reward = Reward::preset(RewardKind::GoalAngle, [-2.0, 5.0]).with_goal_radius(2.0);
    let req = EvalRequest {
        views,
        embedding: &emb,
        dynamics: d,
        state: &[0.3, 0.1],
        samples: Samples::Actions(&actions),
        reward: &reward,
    };
    let (mut g, mut c) = (vec![EvalOutput::default()], vec![EvalOutput::default()]);
    gpu.evaluate(&[req], &mut g).expect("gpu evaluates");
    cpu.evaluate(&[req], &mut c).expect("cpu evaluates");
    compare("blocks pose changes", &g[0].pose_changes, &c[0].pose_changes, TOL_ROLLOUT);
    compare("blocks collision", &g[0].collision, &c[0].collision, TOL_ROLLOUT);
    compare("blocks reward", &g[0].reward, &c[0].reward, TOL_ROLLOUT);
    assert_eq!(c[0].collision.len(), k * 20);
    let quarter: Vec<_> = robots.iter().map(|r| r.clone().continuing(0.25).unwrap()).collect();
    let (gpu, cpu) = (side(&on_gpu, true, quarter.clone()), side(&on_cpu, true, quarter));
    let (mut g, mut c) = (vec![EvalOutput::default()], vec![EvalOutput::default()]);
    gpu.evaluate(&[req], &mut g).expect("gpu evaluates");
    cpu.evaluate(&[req], &mut c).expect("cpu evaluates");
    // The same samples judged whole (a finite reward), with the same probabilities and rewards.
    let finite = |o: &EvalOutput| o.reward.iter().map(|r| r.is_finite()).collect::<Vec<_>>();
    assert_eq!(finite(&g[0]), finite(&c[0]), "the same samples continued");
    assert_eq!(finite(&c[0]).iter().filter(|f| **f).count(), k / 4);
    let shown = |o: &EvalOutput| o.reward.iter().map(|r| r.max(-1e6)).collect::<Vec<_>>();
    compare("blocks collision, a quarter continued", &g[0].collision, &c[0].collision, TOL_ROLLOUT);
    compare("blocks reward, a quarter continued", &shown(&g[0]), &shown(&c[0]), TOL_ROLLOUT);
}

#[test]
fn the_adapter_passes_the_self_check_the_server_runs_at_open() {
    let Some((gpu, cpu)) = evaluators() else { return };
    let probe = &shipped().robot("car-lag").unwrap().dynamics;
    assert_eq!(crate::eval::fallback::self_check(&gpu, &cpu, probe), Ok(()));
}
