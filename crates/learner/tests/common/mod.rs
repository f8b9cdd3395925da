//! Synthetic datasets shared by the learner's tests: transitions made by a test's own world,
//! and preferences labelled by their true reward.
#![allow(clippy::unwrap_used, dead_code)]

use mcp_dataset::{Dataset, Preferences};
use ndarray::{Array1, Array2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// A dataset of `episodes` episodes of `ep_len` steps from row-major arrays (obs_dim `d`,
/// act_dim `a`); each episode's last step is a timeout.
#[allow(clippy::too_many_arguments)]
pub fn dataset(
    obs: Vec<f32>,
    act: Vec<f32>,
    next: Vec<f32>,
    rew: Vec<f32>,
    d: usize,
    a: usize,
    episodes: usize,
    ep_len: usize,
) -> Dataset {
    let n = episodes * ep_len;
    Dataset {
        path: "synthetic".into(),
        observations: Array2::from_shape_vec((n, d), obs).unwrap(),
        actions: Array2::from_shape_vec((n, a), act).unwrap(),
        rewards: Array1::from(rew),
        next_observations: Array2::from_shape_vec((n, d), next).unwrap(),
        terminals: vec![false; n],
        timeouts: (0..n).map(|i| i % ep_len == ep_len - 1).collect(),
        success: None,
        episodes: (0..episodes)
            .map(|e| e * ep_len..(e + 1) * ep_len)
            .collect(),
        episode_of: (0..n).map(|i| (i / ep_len) as u32).collect(),
    }
}

/// `pairs` random pairs of 10-step segments labelled by their true return (ties below 0.5).
pub fn preferences(
    rew: &[f32],
    episodes: usize,
    ep_len: usize,
    pairs: usize,
    rng: &mut ChaCha8Rng,
) -> Preferences {
    let len = 10;
    let start = |rng: &mut ChaCha8Rng| {
        rng.random_range(0..episodes) * ep_len + rng.random_range(0..=ep_len - len)
    };
    let (mut idx0, mut idx1, mut labels) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..pairs {
        let (i, j) = (start(rng), start(rng));
        let (r0, r1): (f32, f32) = (rew[i..i + len].iter().sum(), rew[j..j + len].iter().sum());
        idx0.push(i);
        idx1.push(j);
        labels.push(if r1 > r0 + 0.5 {
            1.0
        } else if r0 > r1 + 0.5 {
            0.0
        } else {
            0.5
        });
    }
    Preferences {
        idx0,
        idx1,
        segment_len: len,
        labels,
        dataset_fingerprint: None,
    }
}

/// Step 2 alone: the dynamics fit of `cfg` on `data`, drawing from a stream seeded `seed`.
pub fn fit_dynamics(
    cfg: &mcp_learner::config::DynamicsConfig,
    data: &mcp_learner::data::TrainData,
    seed: u64,
) -> (
    mcp_learner::dynamics_model::Dynamics,
    mcp_learner::dynamics_mle::DynamicsReport,
) {
    use rand::SeedableRng;
    mcp_learner::dynamics_mle::dynamics_mle(
        cfg,
        data,
        &mut ChaCha8Rng::seed_from_u64(seed),
        &mcp_learner::device::training_device(),
        &mut mcp_learner::progress::Quiet,
    )
    .unwrap()
}
