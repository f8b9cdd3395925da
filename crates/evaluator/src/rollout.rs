//! The evaluation protocol of SPEC §5 on an [`EnvPool`]: `episodes` episodes of at most the
//! task's horizon, stochastic or deterministic actions, success at the first success flag
//! (authors) or anywhere in the full episode (LiRE).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use mcp_learner::snapshot::Actor;
use mcp_proto::msg::EvalProtocol;
use mcp_sim_bridge::EnvPool;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::{EvaluatorError, Result};

/// What one evaluation measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalOutcome {
    pub step: u64,
    pub episodes: u32,
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_length: f64,
    /// Per episode, in episode order (episode `i` reset with seed `seed·1_000_003 + i`).
    pub episode_lengths: Vec<u32>,
    pub episode_success: Vec<bool>,
    pub wall_s: f64,
    /// Python workers restarted (and the evaluation re-run) on the way.
    pub worker_restarts: u32,
}

/// What to evaluate: the protocol, how many episodes, the reset seed, and the snapshot's step
/// (which also seeds the action noise).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EvalSpec {
    pub protocol: EvalProtocol,
    pub episodes: u32,
    pub seed: u64,
    pub step: u64,
}

/// Runs `spec.episodes` episodes of `actor` on the pool under `spec.protocol`. Episode `i`
/// resets with seed `seed·1_000_003 + i`, so which episodes are played does not depend on the
/// pool's shape; the action noise comes from one ChaCha stream seeded by `(seed, step)`.
pub fn evaluate(
    pool: &mut EnvPool,
    actor: &Actor,
    spec: EvalSpec,
    abort: &AtomicBool,
) -> Result<EvalOutcome> {
    let EvalSpec {
        protocol,
        episodes,
        seed,
        step,
    } = spec;
    let t0 = Instant::now();
    let info = pool.info().clone();
    if info.obs_dim != actor.obs_dim() || info.act_dim != actor.act_dim() {
        return Err(EvaluatorError::Mismatch(format!(
            "policy is {}→{} but {} is {}→{}",
            actor.obs_dim(),
            actor.act_dim(),
            info.env_id,
            info.obs_dim,
            info.act_dim
        )));
    }
    if episodes == 0 {
        return Err(EvaluatorError::Mismatch("zero episodes requested".into()));
    }
    let n = pool.num_envs();
    let (d, a) = (info.obs_dim, info.act_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.rotate_left(17));
    let mut obs = vec![0f32; n * d];
    let mut episode_of: Vec<Option<u32>> = vec![None; n];
    let mut next = 0u32;
    let (mut ret, mut len, mut succ) = (vec![0f64; n], vec![0usize; n], vec![false; n]);
    let mut lengths = vec![0u32; episodes as usize];
    let mut success = vec![false; episodes as usize];
    let (mut returns, mut done) = (0f64, 0u32);
    let start = |env: usize,
                 next: &mut u32,
                 obs: &mut Vec<f32>,
                 episode_of: &mut Vec<Option<u32>>,
                 pool: &mut EnvPool|
     -> Result<()> {
        if *next >= episodes {
            episode_of[env] = None;
            return Ok(());
        }
        let o = pool.reset_envs(
            &[env],
            &[seed.wrapping_mul(1_000_003).wrapping_add(u64::from(*next))],
        )?;
        obs[env * d..(env + 1) * d].copy_from_slice(&o);
        episode_of[env] = Some(*next);
        *next += 1;
        Ok(())
    };
    for env in 0..n {
        start(env, &mut next, &mut obs, &mut episode_of, pool)?;
    }
    while done < episodes {
        if abort.load(Ordering::Relaxed) {
            return Err(EvaluatorError::Aborted);
        }
        let active: Vec<usize> = (0..n).filter(|&e| episode_of[e].is_some()).collect();
        let actions = actor.act(&obs, protocol.deterministic(), &mut rng);
        debug_assert_eq!(actions.len(), n * a);
        let batch = pool.step(&actions, Some(&active))?;
        for &e in &active {
            obs[e * d..(e + 1) * d].copy_from_slice(&batch.obs[e * d..(e + 1) * d]);
            ret[e] += batch.reward[e];
            len[e] += 1;
            succ[e] |= batch.success[e];
            let end = batch.terminated[e]
                || batch.truncated[e]
                || len[e] >= info.horizon
                || (protocol.stop_at_success() && succ[e]);
            if end {
                let i = episode_of[e].map_or(0, |i| i as usize);
                lengths[i] = len[e] as u32;
                success[i] = succ[e];
                returns += ret[e];
                done += 1;
                (ret[e], len[e], succ[e]) = (0.0, 0, false);
                start(e, &mut next, &mut obs, &mut episode_of, pool)?;
            }
        }
    }
    let successes = success.iter().filter(|&&s| s).count() as f64;
    Ok(EvalOutcome {
        step,
        episodes,
        success_rate: successes / f64::from(episodes),
        mean_return: returns / f64::from(episodes),
        mean_length: lengths.iter().map(|&l| f64::from(l)).sum::<f64>() / f64::from(episodes),
        episode_lengths: lengths,
        episode_success: success,
        wall_s: t0.elapsed().as_secs_f64(),
        worker_restarts: 0,
    })
}

/// [`evaluate`], restarting crashed or hung Python workers and re-running the evaluation
/// (all its episodes, so the result is the one an undisturbed run gives) up to
/// `max_restarts` times.
pub fn evaluate_resilient(
    pool: &mut EnvPool,
    actor: &Actor,
    spec: EvalSpec,
    max_restarts: u32,
    abort: &AtomicBool,
) -> Result<EvalOutcome> {
    let mut restarts = 0;
    loop {
        match evaluate(pool, actor, spec, abort) {
            Ok(mut out) => {
                out.worker_restarts = restarts;
                return Ok(out);
            }
            Err(EvaluatorError::Bridge(e)) if e.needs_restart() && restarts < max_restarts => {
                restarts += 1;
                tracing::warn!(
                    step = spec.step,
                    restarts,
                    "sim worker failed ({e}); restarting it and re-running the evaluation"
                );
                pool.restart_broken()?;
            }
            Err(e) => return Err(e),
        }
    }
}
