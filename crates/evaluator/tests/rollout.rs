//! The evaluation protocol on real Meta-World workers: deterministic for a seed, independent
//! of how many environments run it, and unchanged by a Python worker that crashes mid-way.
#![allow(clippy::unwrap_used)]

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use mcp_evaluator::rollout::{EvalOutcome, EvalSpec, evaluate, evaluate_resilient};
use mcp_learner::device::inference_device;
use mcp_learner::nets::{Activation, Policy};
use mcp_learner::snapshot::{Actor, make_snapshot};
use mcp_proto::keys::Id;
use mcp_proto::msg::{EvalProtocol, NormStats};
use mcp_sim_bridge::{BridgeConfig, EnvPool};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn actor() -> Actor {
    let device = inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let policy = Policy::new(
        39,
        4,
        &[64, 64],
        Activation::Relu,
        (-5.0, 2.0),
        &mut rng,
        &device,
    );
    let norm = NormStats {
        mean: vec![0.0; 39],
        std: vec![1.0; 39],
    };
    let snap = make_snapshot(
        &policy,
        &norm,
        Id::new("t").unwrap(),
        0,
        true,
        "mcp",
        "drawer-open",
    )
    .unwrap();
    Actor::from_snapshot(&snap, &device).unwrap()
}

fn spec(protocol: EvalProtocol, episodes: u32, seed: u64, step: u64) -> EvalSpec {
    EvalSpec {
        protocol,
        episodes,
        seed,
        step,
    }
}

fn same_episodes(a: &EvalOutcome, b: &EvalOutcome) {
    assert_eq!(a.episode_lengths, b.episode_lengths);
    assert_eq!(a.episode_success, b.episode_success);
    assert_eq!(a.success_rate, b.success_rate);
    assert!((a.mean_return - b.mean_return).abs() < 1e-6 * a.mean_return.abs().max(1.0));
}

#[test]
fn lire_protocol_is_deterministic_and_runs_full_episodes() {
    let cfg = BridgeConfig::discover().unwrap();
    let actor = actor();
    let never = AtomicBool::new(false);
    let mut pool = EnvPool::spawn(&cfg, "drawer-open", 1, 3).unwrap();
    let a = evaluate(
        &mut pool,
        &actor,
        spec(EvalProtocol::Lire, 4, 11, 0),
        &never,
    )
    .unwrap();
    // LiRE: deterministic actions, every episode runs to the 500-step horizon.
    assert_eq!(a.episode_lengths, vec![500; 4]);
    // The same episodes on a differently shaped pool (deterministic actions: same result).
    let mut other = EnvPool::spawn(&cfg, "drawer-open", 2, 1).unwrap();
    let b = evaluate(
        &mut other,
        &actor,
        spec(EvalProtocol::Lire, 4, 11, 0),
        &never,
    )
    .unwrap();
    same_episodes(&a, &b);
    // Aborting stops an evaluation with an error rather than a partial result.
    let abort = AtomicBool::new(true);
    assert!(
        evaluate(
            &mut pool,
            &actor,
            spec(EvalProtocol::Lire, 4, 11, 0),
            &abort
        )
        .is_err()
    );
}

#[test]
fn crashed_worker_is_restarted_and_its_episodes_rerun() {
    let cfg = BridgeConfig::discover().unwrap();
    let actor = actor();
    let never = AtomicBool::new(false);
    let mut pool = EnvPool::spawn(&cfg, "drawer-open", 1, 2).unwrap();
    let undisturbed = evaluate(
        &mut pool,
        &actor,
        spec(EvalProtocol::Authors, 8, 3, 100),
        &never,
    )
    .unwrap();
    assert_eq!(undisturbed.worker_restarts, 0);

    let pid = pool.worker_mut(0).pid().unwrap();
    let killer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        let ok = std::process::Command::new("kill")
            .args(["-KILL", &pid.to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -KILL {pid}");
    });
    let out = evaluate_resilient(
        &mut pool,
        &actor,
        spec(EvalProtocol::Authors, 8, 3, 100),
        3,
        &never,
    )
    .unwrap();
    killer.join().unwrap();
    assert_eq!(
        out.worker_restarts, 1,
        "the killed worker was restarted once"
    );
    assert_ne!(pool.worker_mut(0).pid(), Some(pid));
    // The episodes were re-run: the result is the undisturbed one.
    same_episodes(&out, &undisturbed);
}
