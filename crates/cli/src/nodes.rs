//! The bus nodes besides the learner: `mcp evaluator`, `mcp recorder`, `mcp watch`, and
//! `mcp plot` (learning curves of recorded runs, like the paper's Figure 1b).

use anyhow::{Context, Result, bail};
use clap::Args;
use mcp_evaluator::EvaluatorConfig;
use mcp_proto::keys::Id;
use mcp_recorder::plot::{Series, learning_curves};
use mcp_recorder::record::RecorderConfig;
use mcp_recorder::watch::WatchConfig;
use mcp_sim_bridge::BridgeConfig;
use std::path::PathBuf;
use std::time::Duration;

use crate::evaluate::ProtocolArg;

#[derive(Args, Debug)]
pub struct EvaluatorArgs {
    /// TOML file with `EvaluatorConfig` fields; the flags below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    router: Option<String>,
    /// Node id (default `eval-<host>-<pid>`).
    #[arg(long)]
    id: Option<String>,
    /// Evaluate one run only (default: every run on the bus).
    #[arg(long)]
    run: Option<String>,
    /// Episode-end rule (default `authors`: stop at the first success; `lire`: to the horizon).
    /// Every episode is played with the mean action and with sampled actions.
    #[arg(long, value_enum)]
    protocol: Option<ProtocolArg>,
    /// Episodes per snapshot (default: the protocol's, 100 or 50).
    #[arg(long)]
    episodes: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    /// Python sim workers (processes) and environments per worker.
    #[arg(long)]
    workers: Option<usize>,
    #[arg(long)]
    envs_per_worker: Option<usize>,
    #[arg(long)]
    claim_window_ms: Option<u64>,
    /// Stop after this many evaluations.
    #[arg(long)]
    exit_after: Option<usize>,
}

pub fn evaluator(a: EvaluatorArgs) -> Result<()> {
    let mut cfg = match &a.config {
        Some(p) => EvaluatorConfig::load(p)?,
        None => EvaluatorConfig::default(),
    };
    macro_rules! over {
        ($($f:ident),*) => { $( if let Some(v) = a.$f { cfg.$f = v; } )* };
    }
    over!(router, seed, workers, envs_per_worker, claim_window_ms);
    if a.id.is_some() {
        cfg.id = a.id;
    }
    if let Some(r) = a.run {
        cfg.run = Some(Id::new(&r).with_context(|| format!("--run {r}"))?);
    }
    if let Some(p) = a.protocol {
        cfg.protocol = p.into();
    }
    if a.episodes.is_some() {
        cfg.episodes = a.episodes;
    }
    if a.exit_after.is_some() {
        cfg.exit_after = a.exit_after;
    }
    cfg.validate()?;
    let stop = mcp_bus::shutdown_flag()?;
    let bridge = BridgeConfig::discover()?;
    println!(
        "evaluator {} on {}: {} protocol, {} episodes per snapshot, {}×{} envs",
        cfg.node_id()?,
        cfg.router,
        serde_json::to_value(cfg.protocol)?.as_str().unwrap_or("?"),
        cfg.episodes(),
        cfg.workers,
        cfg.envs_per_worker
    );
    let summary = mcp_evaluator::node::run(&cfg, bridge, stop).context("evaluator node")?;
    println!(
        "evaluator stopped: {} evaluations, {} messages dropped",
        summary.evaluated.len(),
        summary.dropped_messages
    );
    Ok(())
}

#[derive(Args, Debug)]
pub struct RecorderArgs {
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    router: String,
    /// Directory holding one sub-directory per run.
    #[arg(long, default_value = "runs")]
    dir: PathBuf,
    /// Record one run only.
    #[arg(long)]
    run: Option<String>,
    /// Exit once every run seen is complete (training done, every snapshot evaluated).
    #[arg(long)]
    exit_when_complete: bool,
}

pub fn recorder(a: RecorderArgs) -> Result<()> {
    let cfg = RecorderConfig {
        router: a.router,
        dir: a.dir,
        run: a.run.map(Id::new).transpose().context("--run")?,
        exit_when_complete: a.exit_when_complete,
        ..RecorderConfig::default()
    };
    let stop = mcp_bus::shutdown_flag()?;
    println!(
        "recorder on {} writing into {}",
        cfg.router,
        cfg.dir.display()
    );
    let s = mcp_recorder::record::run(&cfg, stop).context("recorder node")?;
    for (run, (n, dup, score)) in &s.runs {
        println!(
            "{run}: {n} evaluations recorded ({dup} duplicates ignored){}",
            score.map_or(String::new(), |x| format!(", score {:.1} %", 100.0 * x))
        );
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct WatchArgs {
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    router: String,
    /// Watch one run only.
    #[arg(long)]
    run: Option<String>,
    /// Every message as a JSON line instead of the table.
    #[arg(long)]
    json: bool,
    /// Exit once every watched run is complete; exit status 1 if the timeout came first.
    #[arg(long)]
    until_complete: bool,
    /// Stop after this many seconds.
    #[arg(long)]
    timeout_s: Option<f64>,
}

pub fn watch(a: WatchArgs) -> Result<()> {
    let cfg = WatchConfig {
        router: a.router,
        run: a.run.map(Id::new).transpose().context("--run")?,
        json: a.json,
        until_complete: a.until_complete,
        timeout: a.timeout_s.map(Duration::from_secs_f64),
    };
    let stop = mcp_bus::shutdown_flag()?;
    let mut out = std::io::stdout();
    let end = mcp_recorder::watch::watch(&cfg, stop, &mut out)?;
    if cfg.until_complete && !end.complete {
        bail!("stopped before every watched run was complete");
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct PlotArgs {
    /// Run directories holding `evals.jsonl` (the recorder's or `mcp eval`'s).
    #[arg(long, num_args = 1.., required = true)]
    runs: Vec<PathBuf>,
    #[arg(long, default_value = "deterministic success rate (mean action)")]
    title: String,
    #[arg(long)]
    out: PathBuf,
}

pub fn plot(a: PlotArgs) -> Result<()> {
    let mut series = Vec::new();
    for dir in &a.runs {
        let points = crate::summarize::read_evals(dir)?;
        series.push(Series {
            label: dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            points: points
                .into_iter()
                .map(|(step, r)| (step, r.deterministic))
                .collect(),
        });
    }
    learning_curves(&a.out, &a.title, &series)?;
    println!("wrote {}", a.out.display());
    Ok(())
}
