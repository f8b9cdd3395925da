//! The paper's §5 structured dynamics (MCP-KNR, MCP-Factored) on synthetic worlds whose
//! answers are known: KNR recovers a known W from its features, the factored model finds a
//! known sparse dependency and cannot read a non-parent, and MCP runs, caches and resumes
//! bit-identically with either.
#![allow(clippy::unwrap_used)]

mod common;

use burn::module::Module;
use burn::tensor::Tensor;
use mcp_learner::checkpoint::{load_cached, save_cached};
use mcp_learner::config::{DynamicsKind, E2Kind};
use mcp_learner::data::{TrainData, normals};
use mcp_learner::device::{inference_device, training_device};
use mcp_learner::dynamics_model::{
    Dynamics, KnrDynamics, KnrParts, factor_parents, ridge_solve, rows3,
};
use mcp_learner::io::module_bytes;
use mcp_learner::nets::{tensor2, to_vec};
use mcp_learner::progress::Quiet;
use mcp_learner::snapshot::make_snapshot;
use mcp_learner::{LearnerConfig, Mcp, pretrain};
use mcp_proto::keys::Id;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const D: usize = 5;
const A: usize = 1;
const EP: usize = 20;

/// A world with a known sparse structure (Δ of each dim, before noise):
/// Δs0 = 0.3·s1, Δs1 = −0.3·s0, Δs2 = 0.3·s4, Δs3 = −0.3·s3 + 0.2·a, Δs4 = pure noise.
/// Only s3 integrates the action and only s2 integrates s4, so no other pair of dims is
/// correlated: pa(0) = {0, 1} (a dim is its own parent by the rule's convention),
/// pa(1) = {0, 1}, pa(2) = {2, 4}, pa(3) = {3}, pa(4) = {4}.
fn step(s: &[f32], a: f32) -> [f32; D] {
    [
        s[0] + 0.3 * s[1],
        s[1] - 0.3 * s[0],
        s[2] + 0.3 * s[4],
        s[3] - 0.3 * s[3] + 0.2 * a,
        s[4],
    ]
}

const EXPECTED_PARENTS: [&[usize]; D] = [&[0, 1], &[0, 1], &[2, 4], &[3], &[4]];

fn sparse_world(episodes: usize, seed: u64) -> TrainData {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut obs, mut act, mut next, mut rew) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..episodes {
        let mut s: Vec<f32> = (0..D).map(|_| rng.random_range(-1.0..1.0)).collect();
        for _ in 0..EP {
            let a: f32 = rng.random_range(-1.0..1.0);
            let mut s2 = step(&s, a).to_vec();
            s2[4] += 0.1 * rng.random_range(-1.0f32..1.0);
            for x in &mut s2[..4] {
                *x += 0.002 * rng.random_range(-1.0f32..1.0);
            }
            rew.push((s[0] - s[2]).tanh());
            obs.extend_from_slice(&s);
            act.push(a);
            next.extend_from_slice(&s2);
            s = s2;
        }
    }
    let data = common::dataset(obs, act, next, rew.clone(), D, A, episodes, EP);
    let prefs = common::preferences(&rew, episodes, EP, 300, &mut rng);
    TrainData::new(&data, &prefs).unwrap()
}

fn small_config(kind: DynamicsKind) -> LearnerConfig {
    let mut c = LearnerConfig::default();
    c.reward.epochs = 10;
    c.reward.batch = 128;
    c.dynamics.kind = kind;
    c.dynamics.max_epochs = 6;
    c.dynamics.holdout_max = 500;
    c.mcp.segment_len = 10;
    c.mcp.batch = 64;
    c.mcp.e1_batch = 32;
    c.mcp.model_update_period = 5;
    c.mcp.steps = 30;
    c.mcp.policy_hidden = vec![32, 32];
    if kind == DynamicsKind::Knr {
        c.dynamics.knr.features = 128;
        c.mcp.e2 = E2Kind::LoglikGap;
    }
    if kind == DynamicsKind::Factored {
        c.dynamics.factored.hidden = vec![32, 32];
    }
    c
}

#[test]
fn knr_recovers_a_known_w_from_its_features() {
    let (n, i, m, k) = (4000, 4, 64, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let parts = KnrParts::random_features(i, m, k, 1.5, &mut rng);
    let dev = inference_device();
    let map = KnrDynamics::from_parts(parts, &mut rng, &dev);
    let x = normals(n * i, &mut rng);
    let phi_t = map.features(rows3(x, n, i, &dev)).squeeze_dim::<2>(0);
    let phi_t = Tensor::cat(vec![phi_t, Tensor::ones([n, 1], &dev)], 1);
    let phi: Vec<f64> = to_vec(phi_t.clone()).into_iter().map(f64::from).collect();
    let w_true: Vec<f64> = normals((m + 1) * k, &mut rng)
        .into_iter()
        .map(f64::from)
        .collect();
    let noise = normals(n * k, &mut rng);
    let y: Vec<f32> = (0..n)
        .flat_map(|r| {
            let (phi, w) = (&phi, &w_true);
            let noise = &noise;
            (0..k).map(move |j| {
                let clean: f64 = (0..=m).map(|a| phi[r * (m + 1) + a] * w[a * k + j]).sum();
                (clean + 0.01 * f64::from(noise[r * k + j])) as f32
            })
        })
        .collect();
    let y_t = tensor2(y, n, k, &dev);
    let w = ridge_solve([(phi_t.clone(), y_t.clone())], 1e-9).unwrap();
    let err: f64 = w.iter().zip(&w_true).map(|(a, b)| (a - b).powi(2)).sum();
    let norm: f64 = w_true.iter().map(|b| b * b).sum();
    let rel = (err / norm).sqrt();
    // Tolerance: 2 % of ‖W‖_F (noise 0.01 on targets of scale ~1, 4000 rows, 65 features).
    assert!(rel < 0.02, "relative error of Ŵ = {rel}");
    // A heavy ridge shrinks Ŵ: the penalty is really there.
    let shrunk = ridge_solve([(phi_t, y_t)], 10.0).unwrap();
    let shrunk_norm: f64 = shrunk[..m * k].iter().map(|v| v * v).sum();
    let fit_norm: f64 = w[..m * k].iter().map(|v| v * v).sum();
    assert!(shrunk_norm < 0.1 * fit_norm, "{shrunk_norm} vs {fit_norm}");
}

#[test]
fn knr_fit_models_a_smooth_world_and_its_noise() {
    let data = sparse_world(300, 2);
    let mut cfg = small_config(DynamicsKind::Knr).dynamics;
    cfg.knr.features = 256;
    let (model, report) = common::fit_dynamics(&cfg, &data, 4);
    assert_eq!(model.kind(), DynamicsKind::Knr);
    assert_eq!(model.members(), 1);
    // The MSE is relative to each dim's variance, averaged over dims: dim 4 is pure noise
    // (≈ 1, i.e. 0.2 of the mean), the four deterministic dims are near 0.
    assert!(
        report.elite_mse < 0.25,
        "KNR holdout MSE {} ({report:?})",
        report.elite_mse
    );
    // ζ² is the residual variance: all of Δs4's variance, little of the others'.
    let Dynamics::Knr(knr) = &model else {
        unreachable!()
    };
    let ratio: Vec<f32> = to_vec(knr.logvar.val())
        .iter()
        .zip(&data.delta_var)
        .map(|(lv, var)| lv.exp() / var)
        .collect();
    assert!(ratio[4] > 0.8 && ratio[4] < 1.2, "ζ²/var = {ratio:?}");
    assert!(ratio[..4].iter().all(|&z| z < 0.05), "ζ²/var = {ratio:?}");
}

#[test]
fn the_factored_model_finds_a_known_sparse_dependency_and_cannot_read_non_parents() {
    let data = sparse_world(300, 3);
    let mut cfg = small_config(DynamicsKind::Factored).dynamics;
    // The data rule finds the world's parents.
    let parents = factor_parents(&cfg, &data).unwrap();
    let expected: Vec<Vec<usize>> = EXPECTED_PARENTS.iter().map(|p| p.to_vec()).collect();
    assert_eq!(parents, expected);
    // Declared parents are taken as given, and a bad declaration is refused by name.
    cfg.factored.parents = vec![vec![1], vec![0], vec![3], vec![3], vec![]];
    assert_eq!(factor_parents(&cfg, &data).unwrap()[0], vec![1]);
    cfg.factored.parents = vec![vec![9]; D];
    let err = factor_parents(&cfg, &data).unwrap_err().to_string();
    assert!(err.contains("parents[0]") && err.contains('9'), "{err}");
    cfg.factored.parents.clear();

    cfg.max_epochs = 25;
    cfg.patience = 25;
    let (model, report) = common::fit_dynamics(&cfg, &data, 5);
    assert_eq!(report.parents.as_ref(), Some(&expected));
    // The four deterministic dims are learned; dim 4 is noise (its MSE stays near 1, 0.2 of
    // the mean over dims).
    assert!(
        report.elite_mse < 0.35,
        "factored holdout MSE {} ({report:?})",
        report.elite_mse
    );
    let model = model.valid();
    let dev = inference_device();
    let base: Vec<f32> = vec![0.3, -0.2, 0.5, 0.1, -0.4, 0.25];
    let mean_of = |row: &[f32]| {
        let (mean, _) = model.forward(rows3(row.to_vec(), 1, D + A, &dev));
        to_vec(mean)
    };
    let y0 = mean_of(&base);
    let members = model.members();
    for (input, reads) in [
        (2usize, [false, false, true, false, false]),
        (4, [false, false, true, false, true]),
        (1, [true, true, false, false, false]),
    ] {
        let mut row = base.clone();
        row[input] += 1.0;
        let y1 = mean_of(&row);
        for f in 0..D {
            let moved = (0..members).any(|e| y1[e * D + f] != y0[e * D + f]);
            if !reads[f] {
                assert!(!moved, "factor {f} moved when non-parent s{input} changed");
            } else if input != f {
                assert!(moved, "factor {f} ignored its parent s{input}");
            }
        }
    }
}

#[test]
fn mcp_with_either_structured_model_trains_caches_and_resumes_bit_identically() {
    for kind in [DynamicsKind::Knr, DynamicsKind::Factored] {
        let data = sparse_world(60, 6);
        let cfg = small_config(kind);
        let hat = pretrain(&cfg, &data, &training_device(), &mut Quiet).unwrap();
        assert_eq!(hat.dynamics_hat.kind(), kind);

        // The shared cache gives back the same P̂.
        let dir = tempfile::tempdir().unwrap();
        save_cached(dir.path(), &cfg, &data, &hat).unwrap();
        let cached = load_cached(dir.path(), &cfg, &data).unwrap();
        let (p, _) = cached.dynamics.expect("the cache holds P̂");
        assert!(module_bytes(&p).unwrap() == module_bytes(&hat.dynamics_hat).unwrap());

        // E2 starts at zero, and the adversary moves P away from P̂.
        let mut probe =
            Mcp::new(cfg.clone(), data.clone(), hat.clone(), training_device()).unwrap();
        let t0 = probe.conservative_model_update().unwrap();
        assert!(t0["e2"].abs() < 1e-4, "{kind:?}: E2 at init = {}", t0["e2"]);
        for _ in 0..4 {
            probe.conservative_model_update().unwrap();
        }
        let t5 = probe.conservative_model_update().unwrap();
        assert!(t5["e2"] != 0.0, "{kind:?}: P never moved ({t5:?})");

        let mut full = Mcp::new(cfg.clone(), data.clone(), hat.clone(), training_device()).unwrap();
        for _ in 0..20 {
            full.train_step().unwrap();
        }
        let ckpt = dir.path().join("checkpoint.bin");
        let mut first =
            Mcp::new(cfg.clone(), data.clone(), hat.clone(), training_device()).unwrap();
        for _ in 0..8 {
            first.train_step().unwrap();
        }
        first.save_checkpoint(&ckpt).unwrap();
        drop(first);
        let mut resumed = Mcp::resume(
            cfg.clone(),
            data.clone(),
            hat.clone(),
            training_device(),
            &ckpt,
        )
        .unwrap();
        while resumed.step_count() < 20 {
            resumed.train_step().unwrap();
        }
        let id = Id::new("t").unwrap();
        let snap = |m: &Mcp| {
            make_snapshot(m.policy(), &data.norm, id.clone(), 20, true, "mcp", "x")
                .unwrap()
                .weights
        };
        assert!(snap(&full) == snap(&resumed), "{kind:?}: resume diverged");
    }
}

#[test]
fn knr_adversary_moves_only_w() {
    let data = sparse_world(60, 7);
    let cfg = small_config(DynamicsKind::Knr);
    let hat = pretrain(&cfg, &data, &training_device(), &mut Quiet).unwrap();
    let mut mcp = Mcp::new(cfg, data, hat.clone(), training_device()).unwrap();
    for _ in 0..6 {
        mcp.conservative_model_update().unwrap();
    }
    let (Dynamics::Knr(before), Dynamics::Knr(after)) =
        (&hat.dynamics_hat, &mcp.trained_models().dynamics.valid())
    else {
        unreachable!()
    };
    let same = |a: Tensor<3>, b: Tensor<3>| to_vec(a) == to_vec(b);
    assert!(same(before.omega.val(), after.omega.val()), "Ω moved");
    assert!(same(before.phase.val(), after.phase.val()), "b moved");
    assert!(same(before.logvar.val(), after.logvar.val()), "ζ² moved");
    assert!(
        !same(before.w.weight.val(), after.w.weight.val()),
        "W did not move"
    );
}

#[test]
fn structure_settings_without_their_kind_are_refused() {
    let err = LearnerConfig::resolve("x", Some("mcp"), None, &["dynamics.knr.features=64".into()])
        .unwrap_err()
        .to_string();
    assert!(err.contains("dynamics.knr") && err.contains("knr"), "{err}");
    let cfg = LearnerConfig::resolve(
        "x",
        Some("mcp-knr"),
        None,
        &["dynamics.knr.features=64".into()],
    )
    .unwrap();
    assert_eq!(cfg.dynamics.kind, DynamicsKind::Knr);
    assert_eq!(cfg.mcp.e2, E2Kind::LoglikGap);
    let cfg = LearnerConfig::resolve("x", Some("mcp-factored"), None, &[]).unwrap();
    assert_eq!(cfg.dynamics.kind, DynamicsKind::Factored);
}
