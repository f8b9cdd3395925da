//! Behaviour of each step of Algorithm 2 on small synthetic problems with known answers.
#![allow(clippy::unwrap_used)]

mod common;

use burn::module::Module;
use mcp_learner::checkpoint::{load_cached, load_pretrained, save_cached, save_pretrained};
use mcp_learner::data::TrainData;
use mcp_learner::device::{inference_device, training_device};
use mcp_learner::dynamics_mle::dynamics_mle;
use mcp_learner::io::module_bytes;
use mcp_learner::progress::Quiet;
use mcp_learner::reward_mle::reward_mle;
use mcp_learner::snapshot::{Actor, make_snapshot};
use mcp_learner::streams::{self, stream};
use mcp_learner::{LearnerConfig, LearnerError, Mcp, pretrain, pretrain_from};
use mcp_proto::keys::Id;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const D: usize = 6;
const A: usize = 2;
const EP: usize = 60;

/// A known world: s' = s + 0.1·(M s) + 0.2·B a (linear), true reward r*(s, a) = tanh(w·[s, a]).
struct World {
    m: [[f32; D]; D],
    b: [[f32; A]; D],
    w: [f32; D + A],
}

impl World {
    fn new(rng: &mut ChaCha8Rng) -> Self {
        let mut g = || rng.random_range(-1.0f32..1.0);
        Self {
            m: std::array::from_fn(|_| std::array::from_fn(|_| 0.3 * g())),
            b: std::array::from_fn(|_| std::array::from_fn(|_| g())),
            w: std::array::from_fn(|_| g()),
        }
    }
    fn next(&self, s: &[f32], a: &[f32]) -> Vec<f32> {
        (0..D)
            .map(|i| {
                s[i] + 0.1 * (0..D).map(|j| self.m[i][j] * s[j]).sum::<f32>()
                    + 0.2 * (0..A).map(|j| self.b[i][j] * a[j]).sum::<f32>()
            })
            .collect()
    }
    fn reward(&self, s: &[f32], a: &[f32]) -> f32 {
        (s.iter()
            .chain(a)
            .zip(&self.w)
            .map(|(x, w)| x * w)
            .sum::<f32>())
        .tanh()
    }
}

/// `episodes` episodes of random-walk behaviour in the world, and `pairs` preferences labelled
/// by the true reward (segments of 10, ties below 0.5).
fn synthetic(episodes: usize, pairs: usize, seed: u64) -> (TrainData, World) {
    let (data, prefs, world) = synthetic_files(episodes, pairs, seed);
    (TrainData::new(&data, &prefs).unwrap(), world)
}

/// [`synthetic`]'s dataset and preference set, before they are joined for training.
fn synthetic_files(
    episodes: usize,
    pairs: usize,
    seed: u64,
) -> (mcp_dataset::Dataset, mcp_dataset::Preferences, World) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let world = World::new(&mut rng);
    let (mut obs, mut act, mut next, mut rew) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..episodes {
        let mut s: Vec<f32> = (0..D).map(|_| rng.random_range(-1.0..1.0)).collect();
        let bias: Vec<f32> = (0..A).map(|_| rng.random_range(-0.7..0.7)).collect();
        for _ in 0..EP {
            let a: Vec<f32> = bias
                .iter()
                .map(|b| (b + rng.random_range(-0.3f32..0.3)).clamp(-1.0, 1.0))
                .collect();
            let s2 = world.next(&s, &a);
            rew.push(world.reward(&s, &a));
            obs.extend_from_slice(&s);
            act.extend_from_slice(&a);
            next.extend_from_slice(&s2);
            s = s2;
        }
    }
    let data = common::dataset(obs, act, next, rew.clone(), D, A, episodes, EP);
    let prefs = common::preferences(&rew, episodes, EP, pairs, &mut rng);
    (data, prefs, world)
}

/// Paper architectures, budgets cut to fit a test.
fn small_config() -> LearnerConfig {
    let mut c = LearnerConfig::default();
    c.reward.epochs = 40;
    c.reward.batch = 128;
    c.dynamics.max_epochs = 8;
    c.dynamics.holdout_max = 300;
    c.mcp.segment_len = 10;
    c.mcp.batch = 64;
    c.mcp.e1_batch = 32;
    c.mcp.model_update_period = 5;
    c.mcp.steps = 100;
    c.mcp.policy_hidden = vec![64, 64];
    c
}

fn trained(seed: u64) -> (LearnerConfig, TrainData, mcp_learner::Pretrained) {
    let (data, _) = synthetic(40, 400, seed);
    let cfg = small_config();
    let hat = pretrain(&cfg, &data, &training_device(), &mut Quiet).unwrap();
    (cfg, data, hat)
}

#[test]
fn pretraining_side_by_side_gives_the_models_of_one_fit_after_the_other() {
    let (cfg, data, hat) = trained(5);
    let dev = training_device();
    let (reward, _) = reward_mle(
        &cfg.reward,
        &data,
        &mut stream(cfg.seed, streams::REWARD_MLE),
        &dev,
        &mut Quiet,
    )
    .unwrap();
    let (dynamics, _) = dynamics_mle(
        &cfg.dynamics,
        &data,
        &mut stream(cfg.seed, streams::DYNAMICS_MLE),
        &dev,
        &mut Quiet,
    )
    .unwrap();
    for (what, side_by_side, alone) in [
        (
            "r̂",
            module_bytes(&hat.reward_hat),
            module_bytes(&reward.valid()),
        ),
        (
            "P̂",
            module_bytes(&hat.dynamics_hat),
            module_bytes(&dynamics.valid()),
        ),
    ] {
        assert!(
            side_by_side.unwrap() == alone.unwrap(),
            "{what} differs from a fit on its own"
        );
    }
}

/// The shared cache keeps r̂ and P̂ apart: a run whose preferences differ (another N, flipped
/// labels) reuses P̂ and fits only r̂, and gets the models a full fit would have given it.
#[test]
fn the_shared_cache_reuses_p_hat_across_preference_sets_and_fits_only_r_hat() {
    let (files, prefs, _) = synthetic_files(40, 400, 12);
    let data = TrainData::new(&files, &prefs).unwrap();
    let cfg = small_config();
    let dev = training_device();
    let hat = pretrain(&cfg, &data, &dev, &mut Quiet).unwrap();
    let dir = tempfile::tempdir().unwrap();
    save_cached(dir.path(), &cfg, &data, &hat).unwrap();
    let same = load_cached(dir.path(), &cfg, &data).unwrap();
    let (r, d) = (same.reward.unwrap(), same.dynamics.unwrap());
    assert!(module_bytes(&r.0).unwrap() == module_bytes(&hat.reward_hat).unwrap());
    assert!(module_bytes(&d.0).unwrap() == module_bytes(&hat.dynamics_hat).unwrap());

    let mut flipped = prefs.clone();
    flipped.labels.iter_mut().for_each(|y| *y = 1.0 - *y);
    let data2 = TrainData::new(&files, &flipped).unwrap();
    assert_eq!(data2.transitions_fingerprint, data.transitions_fingerprint);
    let have = load_cached(dir.path(), &cfg, &data2).unwrap();
    assert!(have.reward.is_none(), "r̂ depends on the labels");
    assert!(have.dynamics.is_some(), "P̂ does not");
    let partly = pretrain_from(&cfg, &data2, &dev, &mut Quiet, have).unwrap();
    let whole = pretrain(&cfg, &data2, &dev, &mut Quiet).unwrap();
    assert!(
        module_bytes(&partly.reward_hat).unwrap() == module_bytes(&whole.reward_hat).unwrap(),
        "r̂ fitted beside a cached P̂ differs from a full fit"
    );
    assert!(
        module_bytes(&partly.dynamics_hat).unwrap() == module_bytes(&whole.dynamics_hat).unwrap(),
        "P̂ from the cache differs from a full fit"
    );

    let mut other = cfg.clone();
    other.seed += 1;
    let none = load_cached(dir.path(), &other, &data).unwrap();
    assert!(
        none.reward.is_none() && none.dynamics.is_none(),
        "another seed"
    );
}

#[test]
fn reward_ensemble_recovers_preferences_of_a_known_reward() {
    let (data, _) = synthetic(40, 1000, 1);
    let mut cfg = small_config().reward;
    cfg.epochs = 60;
    let (_, report) = reward_mle(
        &cfg,
        &data,
        &mut ChaCha8Rng::seed_from_u64(3),
        &training_device(),
        &mut Quiet,
    )
    .unwrap();
    let acc = report.holdout_accuracy.unwrap();
    assert!(report.holdout_pairs >= 90, "{report:?}");
    assert!(
        acc > 0.9,
        "held-out preference accuracy {acc:.3} ≤ 0.9: {report:?}"
    );
}

#[test]
fn dynamics_ensemble_recovers_a_known_linear_system() {
    let (data, _) = synthetic(100, 10, 2);
    let mut cfg = small_config().dynamics;
    cfg.max_epochs = 30;
    cfg.patience = 30;
    cfg.holdout_max = 600;
    let (model, report) = common::fit_dynamics(&cfg, &data, 4);
    assert_eq!(report.elites.len(), 5);
    assert_eq!(model.members(), 5);
    // Standardised Δs targets have unit variance: an MSE of 0.02 explains 98 % of it.
    assert!(
        report.elite_mse < 0.02,
        "elite holdout MSE {} (report {report:?})",
        report.elite_mse
    );
}

#[test]
fn model_deviation_terms_are_zero_at_initialisation_and_a_conservative_step_lowers_the_gap() {
    let (cfg, data, hat) = trained(5);
    let mut mcp = Mcp::new(cfg, data, hat, training_device()).unwrap();
    let gap0 = mcp.conservative_gap(11).unwrap();
    let terms = mcp.conservative_model_update().unwrap();
    assert!(terms["e1"].abs() < 1e-5, "E1 at init = {}", terms["e1"]);
    assert!(terms["e2"].abs() < 1e-4, "E2 at init = {}", terms["e2"]);
    // Later steps: E1, E2 grow from zero as r, P move away from r̂, P̂.
    let mut gaps = vec![gap0];
    for _ in 0..5 {
        mcp.conservative_model_update().unwrap();
        gaps.push(mcp.conservative_gap(11).unwrap());
    }
    assert!(
        gaps[1] < gaps[0],
        "one conservative step did not lower R_eval − R_sub: {gaps:?}"
    );
    assert!(
        gaps[5] < gaps[0] - 1e-3,
        "six steps lowered the gap only from {} to {}",
        gaps[0],
        gaps[5]
    );
    let later = mcp.conservative_model_update().unwrap();
    assert!(later["e1"] > 0.0 && later["e2"] > 0.0, "{later:?}");
}

/// At the first update r = r̂, so E1 sits at its kink: whatever the matrix kernels' rounding
/// between r̂'s table and r's forward (here a shift of the table by ±1e-7 relative), it must
/// not move r there (λ1 = 1 and λ1 = 0 give the same first step).
#[test]
fn e1_does_not_act_on_the_first_conservative_update() {
    let (cfg, data, hat) = trained(5);
    let after_one = |lambda1: f64| {
        let mut c = cfg.clone();
        c.mcp.lambda1 = lambda1;
        let mut mcp = Mcp::new(c, data.clone(), hat.clone(), training_device()).unwrap();
        for (i, v) in mcp.reward_hat_table_mut().iter_mut().enumerate() {
            let sign = if i % 3 == 0 { 1.0 } else { -1.0 };
            *v += sign * 1e-7 * (1.0 + v.abs());
        }
        mcp.conservative_model_update().unwrap();
        mcp.conservative_model_update().unwrap()
    };
    let (with, without) = (after_one(1.0), after_one(0.0));
    for term in ["e1", "e2", "r_eval", "r_sub"] {
        assert!(
            (with[term] - without[term]).abs() < 1e-6,
            "{term} after one update: {} with E1, {} without",
            with[term],
            without[term]
        );
    }
}

#[test]
fn policy_update_raises_the_model_return_and_lambda_b_keeps_actions_near_the_data() {
    let (cfg, data, hat) = trained(6);
    let run = |lambda_b: f64| {
        let mut c = cfg.clone();
        c.mcp.lambda_b = lambda_b;
        c.mcp.model_update_period = 1_000_000; // isolate step (b): models stay r̂, P̂ after step 0
        c.mcp.policy_lr = 1e-3;
        let mut mcp = Mcp::new(c, data.clone(), hat.clone(), training_device()).unwrap();
        let before = mcp.probe_policy(9);
        for _ in 0..150 {
            mcp.train_step().unwrap();
        }
        (before, mcp.probe_policy(9))
    };
    let ((q0, _), (q_free, bc_free)) = run(0.0);
    let (_, (q_bc, bc_bc)) = run(10.0);
    assert!(
        q_free > q0 + 0.05,
        "model return did not rise: {q0} → {q_free}"
    );
    assert!(
        q_bc > q0,
        "with λb the model return still rises: {q0} → {q_bc}"
    );
    assert!(
        bc_bc < 0.5 * bc_free,
        "λb = 10 keeps actions nearer the data: {bc_bc} vs {bc_free}"
    );
}

#[test]
fn snapshot_decoded_elsewhere_acts_identically_and_runs_are_deterministic() {
    let (cfg, data, hat) = trained(7);
    let mut a = Mcp::new(cfg.clone(), data.clone(), hat.clone(), training_device()).unwrap();
    let mut b = Mcp::new(cfg, data.clone(), hat, training_device()).unwrap();
    for _ in 0..12 {
        a.train_step().unwrap();
        b.train_step().unwrap();
    }
    let id = Id::new("t").unwrap();
    let sa = make_snapshot(
        a.policy(),
        &data.norm,
        id.clone(),
        12,
        true,
        "mcp",
        "synthetic",
    )
    .unwrap();
    let sb = make_snapshot(b.policy(), &data.norm, id, 12, true, "mcp", "synthetic").unwrap();
    assert!(
        sa.weights == sb.weights,
        "same seed, data and backend must give identical snapshots"
    );

    let wire = mcp_proto::codec::encode(&sa).unwrap();
    let back: mcp_proto::msg::PolicySnapshot = mcp_proto::codec::decode(&wire).unwrap();
    let here = Actor::from_snapshot(&sa, &inference_device()).unwrap();
    let there = Actor::from_snapshot(&back, &inference_device()).unwrap();
    let raw: Vec<f32> = (0..5 * D)
        .map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0)
        .collect();
    let zeros = vec![0.0; 5 * A];
    let noise: Vec<f32> = (0..5 * A).map(|i| (i as f32 * 0.37).sin()).collect();
    assert_eq!(here.act(&raw, &zeros), there.act(&raw, &zeros));
    assert_eq!(here.act(&raw, &noise), there.act(&raw, &noise));
    assert_ne!(here.act(&raw, &zeros), here.act(&raw, &noise));
    let acts = there.act(&raw, &zeros);
    assert_eq!(acts.len(), 5 * A);
    assert!(acts.iter().all(|x| x.abs() < 1.0));
    // A snapshot with a foreign format is refused with a clear error.
    let mut bad = back;
    bad.weights_format = "pickle".into();
    let err = Actor::from_snapshot(&bad, &inference_device())
        .unwrap_err()
        .to_string();
    assert!(err.contains("pickle"), "{err}");
}

#[test]
fn resume_from_a_checkpoint_ends_with_the_weights_of_an_uninterrupted_run() {
    let (mut cfg, data, hat) = trained(8);
    cfg.mcp.steps = 30;
    let dir = tempfile::tempdir().unwrap();
    let pre = dir.path().join("pretrained.bin");
    save_pretrained(&pre, &cfg, &data, &hat).unwrap();
    let mut full = Mcp::new(cfg.clone(), data.clone(), hat.clone(), training_device()).unwrap();
    for _ in 0..30 {
        full.train_step().unwrap();
    }
    let ckpt = dir.path().join("checkpoint.bin");
    let mut first = Mcp::new(cfg.clone(), data.clone(), hat, training_device()).unwrap();
    for _ in 0..13 {
        first.train_step().unwrap();
    }
    first.save_checkpoint(&ckpt).unwrap();
    drop(first);
    let hat2 = load_pretrained(&pre, &cfg, &data).unwrap().unwrap();
    let mut resumed =
        Mcp::resume(cfg.clone(), data.clone(), hat2, training_device(), &ckpt).unwrap();
    assert_eq!(resumed.step_count(), 13);
    while resumed.step_count() < 30 {
        resumed.train_step().unwrap();
    }
    let id = Id::new("t").unwrap();
    let w_full = make_snapshot(full.policy(), &data.norm, id.clone(), 30, true, "mcp", "x")
        .unwrap()
        .weights;
    let w_res = make_snapshot(resumed.policy(), &data.norm, id, 30, true, "mcp", "x")
        .unwrap()
        .weights;
    assert!(
        w_full == w_res,
        "resumed run diverged from the uninterrupted one"
    );

    // A different config is refused rather than silently mixed.
    let mut other = cfg.clone();
    other.mcp.lambda1 = 7.0;
    let hat3 = load_pretrained(&pre, &cfg, &data).unwrap().unwrap();
    let err = Mcp::resume(other, data, hat3, training_device(), &ckpt).unwrap_err();
    assert!(err.to_string().contains("different config"), "{err}");
}

#[test]
fn a_diverging_run_stops_with_the_loss_named_and_the_checkpoint_intact() {
    let (mut cfg, data, hat) = trained(9);
    cfg.mcp.lambda_b = 1e39; // λb·‖a' − a‖² overflows f32 to +inf
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint.bin");
    let mut mcp = Mcp::new(cfg, data, hat, training_device()).unwrap();
    mcp.save_checkpoint(&ckpt).unwrap();
    let before = std::fs::read(&ckpt).unwrap();
    let err = mcp.train_step().unwrap_err();
    match &err {
        LearnerError::NonFinite { loss, .. } => assert_eq!(*loss, "policy_loss"),
        other => panic!("expected NonFinite, got {other}"),
    }
    assert!(err.to_string().contains("policy_loss"), "{err}");
    assert_eq!(std::fs::read(&ckpt).unwrap(), before);
}

#[test]
fn config_defaults_task_table_and_overrides() {
    let (c, known) = LearnerConfig::for_task("lever-pull-v2");
    assert!(known);
    // Table 7's λ1, λ2; λb = 3 instead of the table's 0.01 (docs/RESULTS.md, issue 14).
    assert_eq!(
        (c.mcp.lambda1, c.mcp.lambda2, c.mcp.lambda_b),
        (1.0, 1e-2, 3.0)
    );
    let d = LearnerConfig::default();
    assert_eq!(
        (
            d.mcp.lambda1,
            d.mcp.lambda2,
            d.mcp.lambda_b,
            d.mcp.rollout_len,
            d.mcp.sub_len
        ),
        (1.0, 0.01, 1.0, 3, 5)
    );
    assert_eq!(
        (d.reward.members, d.dynamics.members, d.dynamics.elites),
        (3, 7, 5)
    );
    let o = d
        .clone()
        .apply(
            Some("[mcp]\nlambda1 = 3.0\n"),
            &[
                "mcp.e2=abs_loglik".into(),
                "mcp.lambda2=1".into(),
                "seed=4".into(),
            ],
        )
        .unwrap();
    assert_eq!(o.mcp.lambda1, 3.0);
    assert_eq!(o.mcp.lambda2, 1.0);
    assert_eq!(o.seed, 4);
    assert_eq!(o.mcp.e2, mcp_learner::config::E2Kind::AbsLoglik);
    let round: LearnerConfig = LearnerConfig::default()
        .apply(Some(&o.to_toml()), &[])
        .unwrap();
    assert_eq!(round, o);
    for (bad, needle) in [
        ("mcp.lambdaa=1", "unknown field `lambdaa`"),
        ("mcp.lambda1=-1", "lambda1"),
        ("dynamics.elites=9", "elites"),
        ("mcp.e2=foo", "e2"),
    ] {
        let err = d
            .clone()
            .apply(None, &[bad.into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains(needle), "`{bad}` gave `{err}`");
    }
    let err = d
        .apply(Some("[mcp]\nnope = 1\n"), &[])
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope"), "{err}");
}

#[test]
fn every_option_of_spec_section_2_trains_with_finite_terms() {
    let (cfg, data, hat) = trained(10);
    let variants: [(&str, &[&str]); 6] = [
        (
            "reinforce",
            &["mcp.policy_grad=\"reinforce\"", "mcp.rollout_len=2"],
        ),
        ("value planner", &["mcp.planner=\"value\""]),
        ("labelled E1 pairs", &["mcp.e1_pairs=\"labelled\""]),
        ("abs-loglik E2", &["mcp.e2=\"abs_loglik\""]),
        (
            "no relative term, period 1",
            &["mcp.relative=false", "mcp.model_update_period=1"],
        ),
        (
            "ablations λ1 = λ2 = 0, constant KL",
            &[
                "mcp.lambda1=0",
                "mcp.lambda2=0",
                "mcp.kl_decay=\"constant\"",
            ],
        ),
    ];
    for (name, sets) in variants {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let c = cfg.clone().apply(None, &sets).unwrap();
        let mut mcp = Mcp::new(c.clone(), data.clone(), hat.clone(), training_device()).unwrap();
        let (q0, _) = mcp.probe_policy(3);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..12 {
            let m = mcp.train_step().unwrap();
            for (k, v) in &m.values {
                assert!(v.is_finite(), "{name}: {k} = {v}");
                seen.insert(k.clone());
            }
        }
        for key in [
            "policy_loss",
            "bc",
            "kl",
            "model_loss",
            "e1",
            "e2",
            "r_eval",
            "r_sub",
        ] {
            assert!(seen.contains(key), "{name}: no `{key}` in {seen:?}");
        }
        if c.mcp.planner == mcp_learner::config::Planner::Value {
            assert!(seen.contains("critic_loss"), "{name}: critic not trained");
        }
        let (q1, _) = mcp.probe_policy(3);
        assert!(q1.is_finite() && q0.is_finite(), "{name}");
    }
}
