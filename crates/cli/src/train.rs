//! `mcp train` and `mcp bc`: their arguments turned into a [`RunSpec`] (or [`BcSpec`]) and
//! handed to the learner node (`mcp_learner_node`), which owns the run.

use anyhow::{Context, Result, bail};
use clap::Args;
use mcp_learner::LearnerConfig;
use mcp_learner::device::DeviceChoice;
use mcp_learner_node::bc::BcSpec;
use mcp_learner_node::run::Outcome;
use mcp_learner_node::{Control, RunSpec};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// A run file (TOML, a resolved config with its inputs and outputs) as a sweep worker
    /// writes one per trial; everything but --resume comes from it.
    #[arg(long, conflicts_with_all = ["data", "prefs", "task", "run_dir", "run_id", "config", "set", "algorithm", "seed", "steps", "router", "pretrained_cache"])]
    pub spec: Option<PathBuf>,
    /// Dataset (.npz, D4RL keys).
    #[arg(long, required_unless_present = "spec")]
    pub data: Option<PathBuf>,
    /// Preference pairs (.npz) over that dataset.
    #[arg(long, required_unless_present = "spec")]
    pub prefs: Option<PathBuf>,
    /// Task the data comes from (a Meta-World name); read from `<data>.json` when omitted.
    #[arg(long)]
    pub task: Option<String>,
    /// Run directory: config, pretrained models, checkpoints, snapshots, metrics.
    #[arg(long, required_unless_present = "spec")]
    pub run_dir: Option<PathBuf>,
    /// Run id on the bus (default: the run directory's name).
    #[arg(long)]
    pub run_id: Option<String>,
    /// TOML config (fields it names replace the paper defaults for the task).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override one config field, e.g. `--set mcp.lambda1=3` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// The learner: mcp (default), a Table 2 baseline (oracle, mr, ipl, pt, dppo, appo), bc (the
    /// yardstick), an MCP ablation of Figure 2a (mcp-no-e1, mcp-no-e2, mcp-no-relative,
    /// mcp-value) or a structured variant of §5 (mcp-knr, mcp-factored).
    #[arg(long)]
    pub algorithm: Option<String>,
    /// Shorthands for `--set seed=N` and the steps of the run's algorithm
    /// (`mcp.steps`, or `iql.steps` for the baselines).
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub steps: Option<u64>,
    /// Snapshot (and evaluation-schedule) period, in steps.
    #[arg(long, default_value_t = 5000, value_parser = clap::value_parser!(u64).range(1..))]
    pub snapshot_every: u64,
    #[arg(long, default_value_t = 5000, value_parser = clap::value_parser!(u64).range(1..))]
    pub checkpoint_every: u64,
    /// Continue from the run directory's checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Zenoh router to publish to (e.g. `tcp/127.0.0.1:7447`); none: local files only.
    #[arg(long)]
    pub router: Option<String>,
    /// After training, keep answering snapshot queries this many seconds (late evaluators).
    #[arg(long, default_value_t = 0)]
    pub linger: u64,
    /// Stop (as if killed) after this many steps of this process — for tests of `--resume`.
    #[arg(long, hide = true)]
    pub stop_after: Option<u64>,
    /// A directory of pretrained r̂, P̂ shared between runs: steps 1–2 are loaded from it
    /// when a run with the same data, seed and reward/dynamics config trained them before,
    /// and saved to it otherwise (sweep workers pass their sweep's).
    #[arg(long)]
    pub pretrained_cache: Option<PathBuf>,
    /// Where to train: cpu (burn's flex backend, always built), cuda or wgpu (binaries built
    /// with `--features cuda` / `--features wgpu`). Snapshots are f32 weights either way.
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    pub device: DeviceChoice,
    /// Exit at once when stdin reaches EOF: a sweep worker holds the other end, so its
    /// learner dies with it (even by SIGKILL) instead of training on as an orphan. The last
    /// checkpoint stays valid.
    #[arg(long, hide = true)]
    pub exit_with_stdin: bool,
}

/// `--device`'s value.
pub fn parse_device(s: &str) -> Result<DeviceChoice, String> {
    s.parse()
        .map_err(|e: mcp_learner::LearnerError| e.to_string())
}

/// The run's task: `--task`, or the one the dataset's summary (`<data>.json`) names.
fn named_task(task: Option<&str>, data: &Path) -> Result<String> {
    if let Some(t) = task {
        return Ok(t.to_string());
    }
    let summary = PathBuf::from(format!("{}.json", data.display()));
    let text = std::fs::read_to_string(&summary).with_context(|| {
        format!(
            "no --task given and no summary {} to read it from",
            summary.display()
        )
    })?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", summary.display()))?;
    v.get("task")
        .and_then(|t| t.as_str())
        .map(str::to_string)
        .with_context(|| format!("{} has no `task`", summary.display()))
}

/// The run's config: on resume the saved one (the command that started the run may be
/// repeated as it was: its `--set`, `--seed` and `--algorithm` are accepted when they leave
/// it as it is; only `--steps` may change it), else [`LearnerConfig::resolve`] of the task,
/// `--algorithm`, `--config` and `--set` (with `--seed` and `--steps` as sets).
fn run_config(a: &TrainArgs, task: &str, dir: &Path) -> Result<LearnerConfig> {
    let mut sets = a.set.clone();
    if let Some(s) = a.seed {
        sets.push(format!("seed={s}"));
    }
    if let Some(s) = a.steps {
        sets.push(format!("mcp.steps={s}"));
        sets.push(format!("iql.steps={s}"));
    }
    if a.resume {
        let saved = dir.join("config.toml");
        let text = std::fs::read_to_string(&saved)
            .with_context(|| format!("--resume: {} is missing", saved.display()))?;
        let saved_cfg = LearnerConfig::default().apply(Some(&text), &[])?;
        if a.config.is_some() {
            bail!("--resume continues the saved config; --config cannot be given with it");
        }
        if let Some(name) = &a.algorithm {
            sets.extend(mcp_learner::config::algorithm_overrides(name).context("--algorithm")?);
        }
        let (steps, rest): (Vec<String>, Vec<String>) = sets
            .into_iter()
            .partition(|s| s.starts_with("mcp.steps=") || s.starts_with("iql.steps="));
        let mut changed = Vec::new();
        for s in &rest {
            if saved_cfg.clone().apply(None, std::slice::from_ref(s))? != saved_cfg {
                changed.push(s.as_str());
            }
        }
        if !changed.is_empty() {
            bail!(
                "--resume continues the saved config ({}); only --steps may change it, and {} \
                 would: start a new run directory instead",
                saved.display(),
                changed.join(", ")
            );
        }
        return Ok(saved_cfg.apply(None, &steps)?);
    }
    if !LearnerConfig::has_table7_row(task) {
        tracing::warn!(
            task,
            "no per-task λ in the paper's Table 7; using Table 6 defaults (λ1=1, λ2=0.01, λb=1)"
        );
    }
    let text = match &a.config {
        Some(p) => {
            Some(std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
        }
        None => None,
    };
    LearnerConfig::resolve(task, a.algorithm.as_deref(), text.as_deref(), &sets)
        .context("resolving the config")
}

/// The run the arguments describe: `--spec`'s file as it is, else one made from the flags.
fn run_spec(a: &TrainArgs) -> Result<RunSpec> {
    if let Some(p) = &a.spec {
        return Ok(RunSpec::load(p)?);
    }
    let (Some(data), Some(prefs), Some(dir)) = (&a.data, &a.prefs, &a.run_dir) else {
        bail!("--data, --prefs and --run-dir are needed without --spec");
    };
    // The node checks the task before anything else; a typo is refused before training.
    let task = named_task(a.task.as_deref(), data)?;
    let learner = run_config(a, &task, dir)?;
    let run_id = a.run_id.clone().unwrap_or_else(|| {
        dir.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into())
    });
    Ok(RunSpec {
        data: data.clone(),
        prefs: prefs.clone(),
        task,
        run_dir: dir.clone(),
        run_id,
        snapshot_every: a.snapshot_every,
        checkpoint_every: a.checkpoint_every,
        router: a.router.clone(),
        linger_s: a.linger,
        pretrained_cache: a.pretrained_cache.clone(),
        learner,
    })
}

pub fn train(a: TrainArgs) -> Result<()> {
    if a.exit_with_stdin {
        std::thread::spawn(|| {
            let mut sink = Vec::new();
            let _ = std::io::Read::read_to_end(&mut std::io::stdin(), &mut sink);
            eprintln!("learner: stdin closed (its worker is gone); exiting");
            std::process::exit(3);
        });
    }
    mcp_learner::device::select(a.device).context("--device")?;
    let spec = run_spec(&a)?;
    let control = Control {
        resume: a.resume,
        stop_after: a.stop_after,
    };
    // The gradient steps run inside the learner's thread pool (mcp_learner::threads).
    match mcp_learner::threads::in_pool(|| mcp_learner_node::run(&spec, control))?? {
        Outcome::Done { .. } => {}
        Outcome::Interrupted { step } => println!(
            "interrupted at step {step}: checkpoint saved; continue with the same command and --resume"
        ),
        Outcome::Stopped { step, ran } => {
            println!("stopped after {ran} steps (--stop-after) at step {step}")
        }
    }
    Ok(())
}

#[derive(Args, Debug, Clone)]
pub struct BcArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Task the data comes from; read from `<data>.json` when omitted.
    #[arg(long)]
    pub task: Option<String>,
    #[arg(long)]
    pub run_dir: PathBuf,
    #[arg(long, default_value_t = 10_000)]
    pub steps: u64,
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Snapshot period (each is evaluated by `mcp eval --run-dir`).
    #[arg(long, default_value_t = 2000)]
    pub snapshot_every: u64,
}

/// `mcp bc`: behaviour cloning with IQL's actor (`--algorithm bc` without preferences),
/// snapshots for `mcp eval`.
pub fn bc(a: BcArgs) -> Result<()> {
    let t0 = Instant::now();
    let task = named_task(a.task.as_deref(), &a.data)?;
    mcp_learner_node::bc::run(&BcSpec {
        data: a.data.clone(),
        task,
        run_dir: a.run_dir.clone(),
        steps: a.steps,
        lr: a.lr,
        seed: a.seed,
        snapshot_every: a.snapshot_every,
    })?;
    println!(
        "bc: {} steps in {:.1} s, snapshots in {}",
        a.steps,
        t0.elapsed().as_secs_f64(),
        a.run_dir.join("snapshots").display()
    );
    Ok(())
}
