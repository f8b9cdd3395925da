//! Local evaluation of policy snapshots through the sim-bridge (SPEC §5): `mcp eval` scores
//! every scheduled snapshot of a run directory (or one file) both ways — mean action and
//! sampled actions on the same reset seeds — and appends the results to `evals.jsonl`.

use anyhow::{Context, Result, bail};
use clap::Args;
use mcp_evaluator::rollout::{EvalSpec, SnapshotPolicy, evaluate_snapshot};
use mcp_learner::device::inference_device;
use mcp_proto::keys::Id;
use mcp_proto::msg::{EvalProtocol, PolicySnapshot};
use mcp_sim_bridge::{BridgeConfig, EnvPool};
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Run directory whose `snapshots/` to evaluate.
    #[arg(long, conflicts_with = "snapshot")]
    pub run_dir: Option<PathBuf>,
    /// One snapshot file.
    #[arg(long)]
    pub snapshot: Option<PathBuf>,
    /// Episode-end rule: `authors` stops an episode at its first success, `lire` runs it to
    /// the horizon. Every episode is played with the mean action and with sampled actions.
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
    let never = AtomicBool::new(false);
    let local = Id::new("local-eval").context("evaluator id")?;
    for (_, path) in files {
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let snap: PolicySnapshot = mcp_proto::codec::decode(&bytes)
            .with_context(|| format!("decoding {}", path.display()))?;
        if !snap.scheduled && a.run_dir.is_some() {
            continue;
        }
        let policy = SnapshotPolicy::from_snapshot(&snap, &device)?;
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
        let spec = EvalSpec {
            protocol,
            episodes,
            seed: a.seed,
            step: snap.step,
        };
        let o = evaluate_snapshot(p, &policy, spec, 3, &never)?;
        println!("{}", o.summary_line());
        if let Some(f) = out_file.as_mut() {
            let r = o.result(&snap.run_id, protocol, &local, a.seed);
            writeln!(f, "{}", serde_json::to_string(&r)?).context("writing evals.jsonl")?;
        }
    }
    Ok(())
}
