//! The evaluation protocol on real Meta-World workers: both modes on the same episodes,
//! deterministic for a seed, independent of the pool's shape (workers × environments), and
//! unchanged by a Python worker that crashes mid-way.
#![allow(clippy::unwrap_used)]

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use mcp_evaluator::rollout::{
    EvalOutcome, EvalSpec, SnapshotPolicy, evaluate, evaluate_resilient, evaluate_snapshot,
    mixture_pick,
};
use mcp_learner::device::inference_device;
use mcp_learner::nets::{Activation, Policy, PolicyHead};
use mcp_learner::snapshot::{Actor, make_snapshot};
use mcp_proto::keys::Id;
use mcp_proto::msg::{EvalProtocol, NormStats};
use mcp_sim_bridge::{BridgeConfig, EnvPool};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn actor() -> Actor {
    actor_with(PolicyHead::TanhGaussian)
}

fn actor_with(head: PolicyHead) -> Actor {
    seeded_actor(head, 5)
}

fn seeded_actor(head: PolicyHead, seed: u64) -> Actor {
    let device = inference_device();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let policy = Policy::new(
        39,
        4,
        &[64, 64],
        Activation::Relu,
        (-5.0, 2.0),
        head,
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

/// Both modes of `a` and `b` played the same episodes with the same actions.
fn same_episodes(a: &EvalOutcome, b: &EvalOutcome) {
    for (x, y) in [
        (&a.deterministic, &b.deterministic),
        (&a.stochastic, &b.stochastic),
    ] {
        assert_eq!(x.episode_lengths, y.episode_lengths);
        assert_eq!(x.episode_success, y.episode_success);
        assert_eq!(x.episode_returns, y.episode_returns);
        assert_eq!(x.success_rate, y.success_rate);
    }
}

#[test]
fn a_deterministic_policy_plays_each_episode_once_and_reports_it_as_both_modes() {
    let cfg = BridgeConfig::discover().unwrap();
    let actor = actor_with(PolicyHead::TanhDeterministic);
    let never = AtomicBool::new(false);
    let mut pool = EnvPool::spawn(&cfg, "drawer-open", 1, 2).unwrap();
    let a = evaluate(
        &mut pool,
        &actor,
        spec(EvalProtocol::Lire, 3, 11, 0),
        &never,
    )
    .unwrap();
    assert_eq!(a.deterministic.episode_lengths, vec![500; 3]);
    assert_eq!(a.stochastic, a.deterministic);
    // The same on another pool shape.
    let mut other = EnvPool::spawn(&cfg, "drawer-open", 1, 3).unwrap();
    let b = evaluate(
        &mut other,
        &actor,
        spec(EvalProtocol::Lire, 3, 11, 0),
        &never,
    )
    .unwrap();
    same_episodes(&a, &b);
}

#[test]
fn both_modes_run_full_episodes_and_do_not_depend_on_the_pool_shape() {
    let cfg = BridgeConfig::discover().unwrap();
    let actor = actor();
    let never = AtomicBool::new(false);
    let mut pool = EnvPool::spawn(&cfg, "drawer-open", 1, 5).unwrap();
    let a = evaluate(
        &mut pool,
        &actor,
        spec(EvalProtocol::Lire, 4, 11, 2500),
        &never,
    )
    .unwrap();
    // LiRE: every episode of both modes runs to the 500-step horizon.
    assert_eq!(a.deterministic.episode_lengths, vec![500; 4]);
    assert_eq!(a.stochastic.episode_lengths, vec![500; 4]);
    // Sampled actions really are other actions than the mean: the returns differ.
    assert_ne!(
        a.deterministic.episode_returns,
        a.stochastic.episode_returns
    );
    // The same evaluation on a 2 × 3 pool: every episode of both modes identical, though
    // the environments now step in other groups (SPEC §5: noise per episode).
    let mut other = EnvPool::spawn(&cfg, "drawer-open", 2, 3).unwrap();
    let b = evaluate(
        &mut other,
        &actor,
        spec(EvalProtocol::Lire, 4, 11, 2500),
        &never,
    )
    .unwrap();
    same_episodes(&a, &b);
    // Another snapshot step draws other noise (same resets: the mean-action play is equal).
    let c = evaluate(
        &mut other,
        &actor,
        spec(EvalProtocol::Lire, 4, 11, 5000),
        &never,
    )
    .unwrap();
    assert_eq!(c.deterministic, a.deterministic);
    assert_ne!(c.stochastic.episode_returns, a.stochastic.episode_returns);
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

#[test]
fn mixture_draws_are_uniform_over_members() {
    let (k, n) = (4usize, 20_000u32);
    let mut picks = vec![0u32; k];
    for i in 0..n {
        picks[mixture_pick(3, 1000, i, k)] += 1;
    }
    // Binomial(20 000, 1/4): std ≈ 61; allow 5 std.
    for (m, &c) in picks.iter().enumerate() {
        assert!(
            c.abs_diff(n / 4) < 310,
            "member {m} drawn {c} times of {n}: {picks:?}"
        );
    }
    // Another step draws other members for the same episodes.
    let a: Vec<usize> = (0..64).map(|i| mixture_pick(3, 1000, i, k)).collect();
    let b: Vec<usize> = (0..64).map(|i| mixture_pick(3, 2000, i, k)).collect();
    assert_ne!(a, b);
}

#[test]
fn a_mixture_plays_each_episode_exactly_as_its_drawn_member_would() {
    let cfg = BridgeConfig::discover().unwrap();
    let never = AtomicBool::new(false);
    let mut pool = EnvPool::spawn(&cfg, "drawer-open", 1, 3).unwrap();
    let members = [
        seeded_actor(PolicyHead::TanhGaussian, 5),
        seeded_actor(PolicyHead::TanhGaussian, 6),
    ];
    let s = spec(EvalProtocol::Lire, 6, 11, 40);
    let alone: Vec<EvalOutcome> = members
        .iter()
        .map(|m| evaluate(&mut pool, m, s, &never).unwrap())
        .collect();
    assert_ne!(
        alone[0].deterministic.episode_returns,
        alone[1].deterministic.episode_returns
    );
    let policy = SnapshotPolicy {
        last: seeded_actor(PolicyHead::TanhGaussian, 6),
        mixture: members.into(),
        mixture_is_last: false,
    };
    let out = evaluate_snapshot(&mut pool, &policy, s, 0, &never).unwrap();
    // The last iterate is evaluated as always.
    same_episodes(&out, &alone[1]);
    let m = out.mixture.clone().expect("the snapshot has a mixture");
    assert_eq!(m.picks.iter().sum::<u32>(), 6);
    assert_eq!(m.picks.len(), 2);
    for (i, &k) in m.members_played.iter().enumerate() {
        assert_eq!(k, mixture_pick(11, 40, i as u32, 2));
        for (mix, own) in [
            (&m.deterministic, &alone[k].deterministic),
            (&m.stochastic, &alone[k].stochastic),
        ] {
            assert_eq!(
                mix.episode_returns[i], own.episode_returns[i],
                "episode {i}"
            );
            assert_eq!(mix.episode_lengths[i], own.episode_lengths[i]);
        }
    }
    // The wire result carries both, and validates.
    let r = out.result(
        &Id::new("t").unwrap(),
        EvalProtocol::Lire,
        &Id::new("e").unwrap(),
        11,
    );
    let back: mcp_proto::msg::EvalResult =
        mcp_proto::codec::decode(&mcp_proto::codec::encode(&r).unwrap()).unwrap();
    assert_eq!(back.mixture.unwrap().picks, m.picks);

    // A mixture that is the last iterate alone is not replayed: its result is the last
    // iterate's, which is what a replay gives (member 0 of 1 plays every episode).
    let alone_policy = SnapshotPolicy {
        last: seeded_actor(PolicyHead::TanhGaussian, 6),
        mixture: vec![seeded_actor(PolicyHead::TanhGaussian, 6)],
        mixture_is_last: false,
    };
    let replayed = evaluate_snapshot(&mut pool, &alone_policy, s, 0, &never).unwrap();
    let copied = evaluate_snapshot(
        &mut pool,
        &SnapshotPolicy {
            mixture_is_last: true,
            ..alone_policy
        },
        s,
        0,
        &never,
    )
    .unwrap();
    let (r, c) = (replayed.mixture.unwrap(), copied.mixture.unwrap());
    assert_eq!(r.deterministic, c.deterministic);
    assert_eq!(r.stochastic, c.stochastic);
    assert_eq!(r.picks, c.picks);
}
