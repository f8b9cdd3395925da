//! The Table 2 baselines on a small known problem: Oracle-IQL, MR, IPL and PT must learn a
//! policy that earns clearly more true reward than the behaviour that made the data, and an
//! IQL run resumed from a checkpoint must end where an uninterrupted one does.
#![allow(clippy::unwrap_used)]

mod common;

use mcp_learner::LearnerConfig;
use mcp_learner::appo::{self, Appo};
use mcp_learner::config::Algorithm;
use mcp_learner::data::TrainData;
use mcp_learner::device::{inference_device, training_device};
use mcp_learner::dppo::{self, Dppo};
use mcp_learner::iql::{Iql, objective};
use mcp_learner::progress::Quiet;
use mcp_learner::snapshot::{Actor, make_snapshot};
use mcp_proto::keys::Id;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// burn's initialisers and dropout draw from one process-wide generator, which the PT and
/// DPPO transformers use: tests that fit one hold this lock, so that another test's draws
/// cannot interleave with theirs and each sees the sequence its seed gives.
static BURN_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn burn_rng() -> std::sync::MutexGuard<'static, ()> {
    BURN_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

const D: usize = 4;
const A: usize = 2;
const EP: usize = 40;

/// s' = 0.9·s + 0.1·(a, −a), r(s, a) = w·a: the best action is w's sign pattern at full
/// magnitude, whatever the state (1.4 per step).
const W: [f32; A] = [0.8, -0.6];

fn step(s: &[f32], a: &[f32]) -> Vec<f32> {
    (0..D)
        .map(|i| 0.9 * s[i] + 0.1 * if i < A { a[i] } else { -a[i - A] })
        .collect()
}

fn reward(s: &[f32], a: &[f32]) -> f32 {
    let _ = s;
    a.iter().zip(W).map(|(a, w)| a * w).sum::<f32>()
}

/// Episodes of uniformly random actions (mean reward 0; every state sees every action, so
/// the best action is in the data's support everywhere), with `pairs` preferences labelled
/// by the true reward.
fn synthetic(episodes: usize, pairs: usize, seed: u64) -> TrainData {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut obs, mut act, mut next, mut rew) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..episodes {
        let mut s: Vec<f32> = (0..D).map(|_| rng.random_range(-1.0..1.0)).collect();
        for _ in 0..EP {
            let a: Vec<f32> = (0..A).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let s2 = step(&s, &a);
            rew.push(reward(&s, &a));
            obs.extend_from_slice(&s);
            act.extend_from_slice(&a);
            next.extend_from_slice(&s2);
            s = s2;
        }
    }
    let data = common::dataset(obs, act, next, rew.clone(), D, A, episodes, EP);
    let prefs = common::preferences(&rew, episodes, EP, pairs, &mut rng);
    TrainData::new(&data, &prefs).unwrap()
}

fn config(algorithm: Algorithm, steps: u64) -> LearnerConfig {
    let mut c = LearnerConfig {
        algorithm,
        ..LearnerConfig::default()
    };
    c.iql.steps = steps;
    c.iql.hidden = vec![64, 64];
    c.iql.batch = 128;
    c.ipl.hidden = vec![64, 64];
    c.ipl.subsample = 8;
    c.reward.epochs = 30;
    c.reward.batch = 128;
    c.pt.embed = 32;
    c.pt.heads = 2;
    c.pt.epochs = 15;
    c.dppo.hidden = vec![64, 64];
    // Rewards here are independent from step to step, so a segment shifted by m = 20 steps
    // of a 40-step episode shares nothing with it: the smoothness prior of DPPO's predictor
    // only holds for shifts well inside a 10-step segment.
    c.dppo.smooth_sigma = 2.0;
    c.appo.hidden = vec![64, 64];
    c.appo.batch = 128;
    c
}

fn train(cfg: &LearnerConfig, data: &TrainData) -> Iql {
    let dev = training_device();
    let (obj, _) = objective(cfg, data, &dev, &mut Quiet).unwrap();
    let mut t = Iql::new(cfg.clone(), data.clone(), obj, dev).unwrap();
    while t.step_count() < t.total_steps() {
        let m = t.train_step().unwrap();
        assert!(m.values.values().all(|v| v.is_finite()), "{m:?}");
    }
    t
}

/// Mean true reward per step of the deterministic policy over 30-step rollouts from fixed
/// random starts, through a snapshot as evaluators see it.
fn policy_reward(t: &Iql) -> f32 {
    let snap = make_snapshot(
        t.policy(),
        &t.data().norm,
        Id::new("t").unwrap(),
        0,
        true,
        "iql",
        "x",
    )
    .unwrap();
    policy_reward_of(&Actor::from_snapshot(&snap, &inference_device()).unwrap())
}

/// [`policy_reward`] of an actor rebuilt from a snapshot.
fn policy_reward_of(actor: &Actor) -> f32 {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut total = 0.0;
    let (starts, steps) = (20, 30);
    for _ in 0..starts {
        let mut s: Vec<f32> = (0..D).map(|_| rng.random_range(-1.0..1.0)).collect();
        for _ in 0..steps {
            let a = actor.act(&s, &[0.0; A]);
            total += reward(&s, &a);
            s = step(&s, &a);
        }
    }
    total / (starts * steps) as f32
}

/// Trains `algorithm` on the random-action data; returns what its policy earns per step and
/// what the behaviour earned.
fn learned(algorithm: Algorithm, steps: u64) -> (f32, f32) {
    let data = synthetic(60, 300, 1);
    let behaviour = mean(&data.reward);
    let got = policy_reward(&train(&config(algorithm, steps), &data));
    eprintln!("{algorithm:?}: policy {got:.3} per step, behaviour {behaviour:.3}");
    (got, behaviour)
}

/// The reward of IQL's ideal extracted policy on this data: rewards do not depend on the
/// state, so Q − V = r̃(a) − const, and the advantage-weighted maximum-likelihood fit of the
/// actor N(tanh μ, σ²) has its mean action tanh μ at the exp(β·r̃)-weighted mean of the
/// dataset actions (r̃ min-max normalised). β = 3 on [0, 1] rewards tilts only mildly: about
/// 0.34 of the optimal 1.4.
fn ideal_awr_reward(data: &TrainData, beta: f32) -> f32 {
    let r = mcp_learner::iql::min_max(&data.reward).unwrap();
    let w: Vec<f32> = r.iter().map(|x| (beta * x).exp()).collect();
    let total: f32 = w.iter().sum();
    let a: Vec<f32> = (0..A)
        .map(|j| (0..data.n).map(|i| w[i] * data.act[i * A + j]).sum::<f32>() / total)
        .collect();
    reward(&[0.0; D], &a)
}

/// A preference-based baseline learns when its policy gains at least half of what the ideal
/// advantage-weighted policy gains over the behaviour.
fn half_the_ideal_gain(algorithm: Algorithm) {
    let ideal = ideal_awr_reward(&synthetic(60, 300, 1), 3.0);
    let (got, behaviour) = learned(algorithm, 3000);
    assert!(
        got > behaviour + 0.5 * (ideal - behaviour),
        "{algorithm:?} earns {got:.3}; behaviour {behaviour:.3}, ideal policy {ideal:.3}"
    );
}

#[test]
fn oracle_iql_reaches_its_ideal_advantage_weighted_policy() {
    let data = synthetic(60, 300, 1);
    let ideal = ideal_awr_reward(&data, 3.0);
    let (got, behaviour) = learned(Algorithm::Oracle, 3000);
    assert!(
        got > 0.8 * ideal && got > behaviour + 0.5 * (ideal - behaviour),
        "Oracle-IQL earns {got:.3} per step; its ideal policy {ideal:.3}, behaviour {behaviour:.3}"
    );
}

#[test]
fn mr_learns_from_the_reward_ensemble() {
    half_the_ideal_gain(Algorithm::Mr);
}

#[test]
fn ipl_learns_from_preferences_alone() {
    half_the_ideal_gain(Algorithm::Ipl);
}

#[test]
fn bc_clones_the_behaviour_and_gains_nothing() {
    // Every weight 1: the mean action is the data's mean action, ≈ 0 here, earning about
    // what the behaviour earns — far below the advantage-weighted policies.
    let (got, behaviour) = learned(Algorithm::Bc, 3000);
    let ideal = ideal_awr_reward(&synthetic(60, 300, 1), 3.0);
    assert!(
        (got - behaviour).abs() < 0.25 * (ideal - behaviour),
        "BC earns {got:.3}; behaviour {behaviour:.3}, ideal {ideal:.3}"
    );
}

#[test]
fn pt_predicts_held_out_preferences_and_its_policy_learns() {
    let _rng = burn_rng();
    let data = synthetic(60, 300, 1);
    let cfg = config(Algorithm::Pt, 3000);
    let (_, report) = objective(&cfg, &data, &training_device(), &mut Quiet).unwrap();
    let acc = report
        .as_ref()
        .and_then(|r| r["holdout_accuracy"].as_f64())
        .unwrap();
    assert!(acc > 0.7, "PT holdout accuracy {acc}");
    half_the_ideal_gain(Algorithm::Pt);
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

#[test]
fn a_resumed_iql_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let data = synthetic(20, 50, 2);
    let cfg = config(Algorithm::Oracle, 60);
    let whole = train(&cfg, &data);
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint.bin");
    let dev = training_device();
    let (obj, _) = objective(&cfg, &data, &dev, &mut Quiet).unwrap();
    let mut first = Iql::new(cfg.clone(), data.clone(), obj, dev.clone()).unwrap();
    for _ in 0..25 {
        first.train_step().unwrap();
    }
    first.save_checkpoint(&ckpt).unwrap();
    drop(first);
    let mut resumed = Iql::resume(cfg.clone(), data.clone(), dev, &ckpt).unwrap();
    assert_eq!(resumed.step_count(), 25);
    while resumed.step_count() < 60 {
        resumed.train_step().unwrap();
    }
    let bytes = |t: &Iql| {
        make_snapshot(
            t.policy(),
            &t.data().norm,
            Id::new("t").unwrap(),
            60,
            true,
            "oracle",
            "x",
        )
        .unwrap()
        .weights
    };
    assert_eq!(bytes(&whole), bytes(&resumed));
    // Another config is refused with a clear error.
    let mut other = cfg.clone();
    other.iql.beta = 1.0;
    let e = Iql::resume(other, data, training_device(), &ckpt).unwrap_err();
    assert!(e.to_string().contains("different config"), "{e}");
}

/// Two preference sets of one size over one dataset must not look like the same training
/// data: checkpoints and the shared r̂/P̂ cache are keyed by this fingerprint.
#[test]
fn the_data_fingerprint_covers_the_preference_labels_and_pairs() {
    let (episodes, n) = (4, 4 * EP);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut draw = |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let (obs, act, next, rew) = (draw(n * D), draw(n * A), draw(n * D), draw(n));
    let data = common::dataset(obs, act, next, rew.clone(), D, A, episodes, EP);
    let prefs = common::preferences(&rew, episodes, EP, 20, &mut ChaCha8Rng::seed_from_u64(4));
    let fp = |p: &mcp_dataset::Preferences| TrainData::new(&data, p).unwrap().fingerprint;
    assert_eq!(fp(&prefs), fp(&prefs.clone()));
    let mut flipped = prefs.clone();
    flipped.labels.iter_mut().for_each(|y| *y = 1.0 - *y);
    assert_ne!(flipped.labels, prefs.labels);
    assert_ne!(fp(&prefs), fp(&flipped));
    let mut moved = prefs.clone();
    moved.idx1[0] = (moved.idx1[0] + 1) % (n - 10);
    assert_ne!(fp(&prefs), fp(&moved));
}

fn train_dppo(cfg: &LearnerConfig, data: &TrainData) -> Dppo {
    let dev = training_device();
    let (scored, report) = dppo::prepare(cfg, data, &dev, &mut Quiet).unwrap();
    // 27 strict held-out pairs: 0.6 is clearly above chance.
    assert!(
        report.holdout_accuracy.unwrap() > 0.6,
        "DPPO's predictor: {report:?}"
    );
    let mut t = Dppo::new(cfg.clone(), data.clone(), scored, dev).unwrap();
    while t.step_count() < t.total_steps() {
        let m = t.train_step().unwrap();
        assert!(m.values.values().all(|v| v.is_finite()), "{m:?}");
    }
    t
}

#[test]
fn dppo_learns_from_preferences_without_a_reward_and_acts_deterministically() {
    let _rng = burn_rng();
    let data = synthetic(60, 300, 1);
    let behaviour = mean(&data.reward);
    let ideal = ideal_awr_reward(&data, 3.0);
    let mut cfg = config(Algorithm::Dppo, 1500);
    cfg.pt.epochs = 40;
    let t = train_dppo(&cfg, &data);
    let snap = make_snapshot(
        t.policy(),
        &t.data().norm,
        Id::new("t").unwrap(),
        0,
        true,
        "dppo",
        "x",
    )
    .unwrap();
    assert_eq!(
        snap.arch.head,
        mcp_proto::msg::PolicyHead::TanhDeterministic
    );
    let actor = Actor::from_snapshot(&snap, &inference_device()).unwrap();
    let s = [0.3, -0.2, 0.5, 0.1];
    assert_eq!(
        actor.act(&s, &[0.0; A]),
        actor.act(&s, &[2.0, -3.0]),
        "noise is ignored"
    );
    let got = policy_reward_of(&actor);
    eprintln!("Dppo: policy {got:.3} per step, behaviour {behaviour:.3}, ideal AWR {ideal:.3}");
    // DPPO's fixed point here is a mean action nearer the preferred segments' actions, not
    // a reweighted fit: measured 0.146 per step at 1.5k and 3k steps alike (46 % of the AWR
    // policy's gain over the behaviour; BC gains nothing). A third of it is the bar.
    assert!(
        got > behaviour + 0.3 * (ideal - behaviour),
        "DPPO earns {got:.3}; behaviour {behaviour:.3}, ideal AWR policy {ideal:.3}"
    );
}

#[test]
fn a_resumed_dppo_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let _rng = burn_rng();
    let data = synthetic(20, 50, 2);
    let mut cfg = config(Algorithm::Dppo, 40);
    cfg.pt.epochs = 2;
    let dev = training_device();
    let (scored, _) = dppo::prepare(&cfg, &data, &dev, &mut Quiet).unwrap();
    let run = |steps: u64, from: Option<&std::path::Path>| {
        let mut t = match from {
            Some(p) => Dppo::resume(cfg.clone(), data.clone(), dev.clone(), p).unwrap(),
            None => Dppo::new(cfg.clone(), data.clone(), scored.clone(), dev.clone()).unwrap(),
        };
        while t.step_count() < steps {
            t.train_step().unwrap();
        }
        t
    };
    let whole = run(40, None);
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint.bin");
    run(15, None).save_checkpoint(&ckpt).unwrap();
    let resumed = run(40, Some(&ckpt));
    assert_eq!(resumed.scored(), whole.scored());
    let bytes = |t: &Dppo| {
        make_snapshot(
            t.policy(),
            &t.data().norm,
            Id::new("t").unwrap(),
            40,
            true,
            "dppo",
            "x",
        )
        .unwrap()
        .weights
    };
    assert_eq!(bytes(&whole), bytes(&resumed));
}

#[test]
fn smoothness_pairs_stay_in_their_episode_and_spread_by_m() {
    let data = synthetic(20, 50, 3);
    let l = data.segment_len;
    let labelled = dppo::labelled_starts(&data);
    let all = data.window_starts(l);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let sigma = 3.0;
    let pairs = dppo::smoothness_pairs(&data, &labelled, &all, 4000, sigma, &mut rng);
    let episode = |s: usize| data.episodes.iter().position(|e| e.contains(&s)).unwrap();
    let mut shifts = Vec::new();
    let n_in = labelled.len().min(2000);
    for (k, &(a, b)) in pairs.iter().enumerate() {
        assert_eq!(episode(a), episode(b), "pair {k}: {a} and {b}");
        assert!(
            b + l <= data.episodes[episode(b)].end,
            "pair {k}: {b} runs out of its episode"
        );
        if k < n_in {
            assert!(
                labelled.contains(&a),
                "the first half starts at labelled segments"
            );
        }
        shifts.push(b as f64 - a as f64);
    }
    let sd = (shifts.iter().map(|x| x * x).sum::<f64>() / shifts.len() as f64).sqrt();
    // Clipping at the episode's ends only shrinks the spread.
    assert!(sd > 0.6 * sigma && sd < 1.1 * sigma, "shift spread {sd}");
}

fn appo_run(
    cfg: &LearnerConfig,
    data: &TrainData,
    steps: u64,
    from: Option<&std::path::Path>,
) -> Appo {
    let dev = training_device();
    let mut t = match from {
        Some(p) => Appo::resume(cfg.clone(), data.clone(), dev, p).unwrap(),
        None => {
            let (reward, _) = appo::prepare(cfg, data, &dev, &mut Quiet).unwrap();
            Appo::new(cfg.clone(), data.clone(), reward, dev).unwrap()
        }
    };
    while t.step_count() < steps {
        let m = t.train_step().unwrap();
        assert!(m.values.values().all(|v| v.is_finite()), "{m:?}");
    }
    t
}

fn appo_snapshot(t: &Appo, step: u64) -> mcp_proto::msg::PolicySnapshot {
    make_snapshot(
        t.policy(),
        &t.data().norm,
        Id::new("t").unwrap(),
        step,
        true,
        "appo",
        "x",
    )
    .unwrap()
}

#[test]
fn appo_learns_from_preferences_through_its_adversarial_value() {
    let data = synthetic(60, 300, 1);
    let behaviour = mean(&data.reward);
    let ideal = ideal_awr_reward(&data, 3.0);
    let t = appo_run(&config(Algorithm::Appo, 3000), &data, 3000, None);
    let snap = appo_snapshot(&t, 3000);
    assert_eq!(snap.arch.head, mcp_proto::msg::PolicyHead::TanhGaussian);
    let got = policy_reward_of(&Actor::from_snapshot(&snap, &inference_device()).unwrap());
    eprintln!("Appo: policy {got:.3} per step, behaviour {behaviour:.3}, ideal AWR {ideal:.3}");
    // The bar: three quarters of the way from the behaviour to the ideal AWR policy.
    let bar = behaviour + 0.75 * (ideal - behaviour);
    assert!(
        got > bar,
        "APPO earns {got:.3}, under {bar:.3}; behaviour {behaviour:.3}, ideal AWR policy {ideal:.3}"
    );
}

#[test]
fn a_resumed_appo_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let data = synthetic(20, 50, 2);
    let cfg = config(Algorithm::Appo, 40);
    let whole = appo_run(&cfg, &data, 40, None);
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint.bin");
    appo_run(&cfg, &data, 15, None)
        .save_checkpoint(&ckpt)
        .unwrap();
    let resumed = appo_run(&cfg, &data, 40, Some(&ckpt));
    assert_eq!(
        appo_snapshot(&whole, 40).weights,
        appo_snapshot(&resumed, 40).weights
    );
    let mut other = cfg.clone();
    other.appo.lambda = 2.0;
    let e = Appo::resume(other, data, training_device(), &ckpt).unwrap_err();
    assert!(e.to_string().contains("different config"), "{e}");
}
