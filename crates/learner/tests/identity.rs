//! The same seed gives byte-identical snapshots, run after run and across refactors: every
//! algorithm trains 30 steps on a fixed synthetic problem, and the FNV-1a digest of its
//! snapshot's weights is compared with the digests committed in `golden/digests.json`.
//!
//! Those digests were first computed by the code before the learner-node restructuring
//! (commit 21227c6, this file added to it) and re-checked after it. They were recorded anew
//! when the CPU build switched on gemm's AVX-512 kernels (`x86-v4`) and burn-flex's SIMD and
//! threads, which round differently, and REINFORCE took log π of the pass it samples from
//! (the same gradient, summed in another order). Float results depend on the matrix kernels
//! `gemm` picks at run time, so digests are recorded per CPU class (`x86-v4`: AVX-512;
//! `x86-v3`: AVX2 + FMA; `other`). On a class with no entry the run-to-run check still holds;
//! an algorithm with no entry in its class (APPO's on `x86-v4`, since its practical algorithm
//! replaced the first reading on an `x86-v3` machine) is left unchecked against a recording.
//! The test says how to record one: `MCP_BLESS=1 cargo test --release -p mcp-learner --test
//! identity` — only from code whose numerics are known to be right.
#![allow(clippy::unwrap_used)]

mod common;

use mcp_learner::LearnerConfig;
use mcp_learner::data::TrainData;
use mcp_learner::device::training_device;
use mcp_learner::progress::Quiet;
use mcp_learner::snapshot::make_snapshot;
use mcp_learner::threads::in_pool_of;
use mcp_learner::{Mcp, Trainer, pretrain};
use mcp_proto::keys::Id;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

const D: usize = 5;
const A: usize = 2;
const EP: usize = 40;
const STEPS: u64 = 30;
const ALGORITHMS: [&str; 9] = [
    "mcp",
    "mcp-value",
    "oracle",
    "mr",
    "ipl",
    "pt",
    "dppo",
    "appo",
    "bc",
];

/// Random-walk episodes in a linear world with a tanh reward, and preferences by that reward.
fn data() -> TrainData {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (mut obs, mut act, mut next, mut rew) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..30 {
        let mut s: Vec<f32> = (0..D).map(|_| rng.random_range(-1.0..1.0)).collect();
        for _ in 0..EP {
            let a: Vec<f32> = (0..A).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let s2: Vec<f32> = (0..D)
                .map(|i| 0.9 * s[i] + 0.2 * a[i % A] - 0.05 * s[(i + 1) % D])
                .collect();
            rew.push((s[0] + a[0] - 0.5 * a[1]).tanh());
            obs.extend_from_slice(&s);
            act.extend_from_slice(&a);
            next.extend_from_slice(&s2);
            s = s2;
        }
    }
    let data = common::dataset(obs, act, next, rew.clone(), D, A, 30, EP);
    let prefs = common::preferences(&rew, 30, EP, 200, &mut rng);
    TrainData::new(&data, &prefs).unwrap()
}

/// Every algorithm at a test's size, resolved as a run resolves its config, then `extra`.
fn config(algorithm: &str, extra: &[&str]) -> LearnerConfig {
    let mut sets: Vec<String> = [
        "seed=7",
        "mcp.steps=30",
        "iql.steps=30",
        "reward.epochs=3",
        "reward.batch=64",
        "dynamics.max_epochs=1",
        "dynamics.holdout_max=200",
        "mcp.segment_len=10",
        "mcp.batch=32",
        "mcp.e1_batch=16",
        "mcp.model_update_period=5",
        "mcp.policy_hidden=[32, 32]",
        "iql.hidden=[32, 32]",
        "iql.batch=32",
        "ipl.hidden=[32, 32]",
        "ipl.subsample=8",
        "pt.embed=16",
        "pt.heads=2",
        "pt.epochs=1",
        "dppo.hidden=[32, 32]",
        "appo.hidden=[32, 32]",
        "appo.batch=32",
    ]
    .map(String::from)
    .to_vec();
    sets.extend(extra.iter().map(|s| s.to_string()));
    LearnerConfig::resolve("drawer-open", Some(algorithm), None, &sets).unwrap()
}

fn fnv(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h = (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// The digest of the weights of `algorithm`'s snapshot after [`STEPS`] steps.
fn digest(algorithm: &str, data: &TrainData) -> String {
    digest_with(algorithm, data, &[])
}

fn digest_with(algorithm: &str, data: &TrainData, extra: &[&str]) -> String {
    let cfg = config(algorithm, extra);
    let dev = training_device();
    let mut trainer: Box<dyn Trainer> = match algorithm {
        "mcp" | "mcp-value" => {
            let hat = pretrain(&cfg, data, &dev, &mut Quiet).unwrap();
            Box::new(Mcp::new(cfg.clone(), data.clone(), hat, dev).unwrap())
        }
        _ => {
            mcp_learner::trainer::baseline(&cfg, data.clone(), &dev, &mut Quiet)
                .unwrap()
                .0
        }
    };
    while trainer.step_count() < STEPS {
        trainer.train_step().unwrap();
    }
    let snap = make_snapshot(
        trainer.policy(),
        &data.norm,
        Id::new("identity").unwrap(),
        STEPS,
        true,
        algorithm,
        "drawer-open",
    )
    .unwrap();
    fnv(&snap.weights)
}

fn cpu_class() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "x86-v4";
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return "x86-v3";
        }
    }
    "other"
}

#[test]
fn the_same_seed_gives_the_recorded_snapshots() {
    let data = data();
    let digests: BTreeMap<String, String> = ALGORITHMS
        .iter()
        .map(|a| (a.to_string(), digest(a, &data)))
        .collect();
    // Run to run, in one process.
    for a in ["mcp", "dppo"] {
        assert_eq!(digest(a, &data), digests[a], "{a}: a second run differs");
    }
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/digests.json");
    let mut golden: BTreeMap<String, BTreeMap<String, String>> = std::fs::read_to_string(&path)
        .ok()
        .map(|t| serde_json::from_str(&t).unwrap())
        .unwrap_or_default();
    let class = cpu_class();
    if std::env::var_os("MCP_BLESS").is_some() {
        golden.insert(class.into(), digests);
        std::fs::write(&path, serde_json::to_string_pretty(&golden).unwrap() + "\n").unwrap();
        eprintln!("recorded digests for {class} in {}", path.display());
        return;
    }
    match golden.get(class) {
        Some(want) => {
            for (a, d) in &digests {
                match want.get(a) {
                    Some(w) => {
                        assert_eq!(
                            d, w,
                            "{a}: the snapshot differs from the recorded one ({class})"
                        )
                    }
                    // An algorithm whose numerics changed on purpose, re-recorded on another
                    // class only.
                    None => eprintln!(
                        "{a}: no recorded digest for CPU class {class}: not checked against a recording"
                    ),
                }
            }
        }
        None => eprintln!(
            "no recorded digests for CPU class {class} in {}: run-to-run identity checked only",
            path.display()
        ),
    }
}

/// Snapshots do not depend on the learner's thread count: P̂'s 7 members fitted one per
/// thread (burn-flex's batch-parallel matmul, above its 128³ total) and 256-wide policy layers
/// on a 256-row batch (gemm's own tiling over threads, above 192³ per matrix) give the same
/// bytes on 1 thread as on 2.
#[test]
fn one_and_two_threads_give_the_same_snapshot() {
    let data = data();
    let wide = ["mcp.batch=256", "mcp.policy_hidden=[256, 256]"];
    for a in ["mcp", "mcp-value"] {
        let one = in_pool_of(Some(1), || digest_with(a, &data, &wide)).unwrap();
        let two = in_pool_of(Some(2), || digest_with(a, &data, &wide)).unwrap();
        assert_eq!(one, two, "{a}: 1 and 2 threads differ");
    }
}
