//! Local evaluation of policy snapshots through the sim-bridge (SPEC §5): `mcp eval` scores
//! every scheduled snapshot of a run directory (or one file) and writes the curve.

use anyhow::{Context, Result, bail};
use clap::Args;
use mcp_learner::device::inference_device;
use mcp_learner::snapshot::Actor;
use mcp_proto::msg::{EvalProtocol, PolicySnapshot};
use mcp_sim_bridge::{BridgeConfig, EnvPool};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Run directory whose `snapshots/` to evaluate.
    #[arg(long, conflicts_with = "snapshot")]
    pub run_dir: Option<PathBuf>,
    /// One snapshot file.
    #[arg(long)]
    pub snapshot: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "authors")]
    pub protocol: ProtocolArg,
    /// Episodes per snapshot (default: the protocol's, 100 or 50).
    #[arg(long)]
    pub episodes: Option<u32>,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 5)]
    pub envs_per_worker: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Only snapshots at or after this step.
    #[arg(long, default_value_t = 0)]
    pub from_step: u64,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy)]
pub enum ProtocolArg {
    Authors,
    Lire,
}

impl From<ProtocolArg> for EvalProtocol {
    fn from(p: ProtocolArg) -> Self {
        match p {
            ProtocolArg::Authors => EvalProtocol::Authors,
            ProtocolArg::Lire => EvalProtocol::Lire,
        }
    }
}

/// What one evaluation measured.
#[derive(Debug, Clone, Serialize)]
pub struct EvalOutcome {
    pub step: u64,
    pub episodes: u32,
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_length: f64,
    pub wall_s: f64,
}

/// Run `episodes` episodes of `actor` on the pool under `protocol`. Episode `i` resets with
/// seed `seed·1_000_003 + i`, so results do not depend on the pool's shape.
pub fn evaluate(
    pool: &mut EnvPool,
    actor: &Actor,
    protocol: EvalProtocol,
    episodes: u32,
    seed: u64,
    step: u64,
) -> Result<EvalOutcome> {
    let t0 = Instant::now();
    let info = pool.info().clone();
    if info.obs_dim != actor.obs_dim() || info.act_dim != actor.act_dim() {
        bail!(
            "policy is {}→{} but {} is {}→{}",
            actor.obs_dim(),
            actor.act_dim(),
            info.env_id,
            info.obs_dim,
            info.act_dim
        );
    }
    let n = pool.num_envs();
    let (d, a) = (info.obs_dim, info.act_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.rotate_left(17));
    let mut obs = vec![0f32; n * d];
    let mut episode_of: Vec<Option<u32>> = vec![None; n];
    let mut next = 0u32;
    let (mut ret, mut len, mut succ) = (vec![0f64; n], vec![0usize; n], vec![false; n]);
    let (mut successes, mut returns, mut lengths, mut done) = (0u32, 0f64, 0f64, 0u32);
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
                successes += u32::from(succ[e]);
                returns += ret[e];
                lengths += len[e] as f64;
                done += 1;
                (ret[e], len[e], succ[e]) = (0.0, 0, false);
                start(e, &mut next, &mut obs, &mut episode_of, pool)?;
            }
        }
    }
    Ok(EvalOutcome {
        step,
        episodes,
        success_rate: f64::from(successes) / f64::from(episodes),
        mean_return: returns / f64::from(episodes),
        mean_length: lengths / f64::from(episodes),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let files: Vec<(u64, PathBuf)> = match (&a.run_dir, &a.snapshot) {
        (Some(dir), None) => mcp_bus::stored_snapshots(&dir.join("snapshots"))
            .into_iter()
            .filter(|(s, _)| *s >= a.from_step)
            .collect(),
        (None, Some(f)) => vec![(0, f.clone())],
        _ => bail!("give --run-dir or --snapshot"),
    };
    if files.is_empty() {
        bail!("no snapshots to evaluate");
    }
    let protocol: EvalProtocol = a.protocol.into();
    let episodes = a.episodes.unwrap_or(protocol.default_episodes());
    let device = inference_device();
    let mut pool: Option<EnvPool> = None;
    let mut out_file = match &a.run_dir {
        Some(dir) => Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(dir.join("evals.jsonl"))
                .context("opening evals.jsonl")?,
        ),
        None => None,
    };
    for (_, path) in files {
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let snap: PolicySnapshot = mcp_proto::codec::decode(&bytes)
            .with_context(|| format!("decoding {}", path.display()))?;
        if !snap.scheduled && a.run_dir.is_some() {
            continue;
        }
        let actor = Actor::from_snapshot(&snap, &device)?;
        if pool.is_none() {
            pool = Some(EnvPool::spawn(
                &BridgeConfig::discover()?,
                &snap.task,
                a.workers,
                a.envs_per_worker,
            )?);
        }
        let Some(p) = pool.as_mut() else {
            bail!("no env pool")
        };
        let r = evaluate(p, &actor, protocol, episodes, a.seed, snap.step)?;
        println!(
            "step {:>7}: success {:5.1} %  return {:8.1}  length {:5.1}  ({} episodes, {:.1} s)",
            r.step,
            100.0 * r.success_rate,
            r.mean_return,
            r.mean_length,
            r.episodes,
            r.wall_s
        );
        if let Some(f) = out_file.as_mut() {
            let mut v = serde_json::to_value(&r)?;
            v["protocol"] = serde_json::to_value(protocol)?;
            v["seed"] = a.seed.into();
            writeln!(f, "{v}").context("writing evals.jsonl")?;
        }
    }
    Ok(())
}
