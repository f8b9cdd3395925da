//! `mcp bench-learner`: MCP gradient steps/s with the paper's batch sizes, split into the
//! model update (a) and the policy update (b) (paper Table 10), plus pre-training times;
//! with `--baselines`, the Table 2 baselines' steps/s beside MCP's (paper Table 9); with
//! `--torch-reference`, ours against the PyTorch reference step in alternating trials of the
//! same run (`../shared/perf/torch_mcp_step.py`: mode A = model update every step, mode B =
//! the authors' configuration).

use anyhow::{Context, Result};
use clap::Args;
use mcp_dataset::{Dataset, Preferences};
use mcp_learner::data::TrainData;
use mcp_learner::device::{backend_name, training_device};
use mcp_learner::progress::Quiet;
use mcp_learner::{Algorithm, LearnerConfig, Mcp, pretrain};
use serde_json::{Map, Value, json};
use std::path::PathBuf;
use std::time::Instant;

use crate::bench::median;

#[derive(Args, Debug)]
pub struct BenchLearnerArgs {
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long)]
    pub prefs: PathBuf,
    #[arg(long, default_value = "drawer-open")]
    pub task: String,
    /// Measured MCP steps per configuration.
    #[arg(long, default_value_t = 500)]
    pub steps: u64,
    /// Override config fields (e.g. `reward.epochs=30` to shorten pre-training).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Also time the Table 2 baselines (oracle, mr, ipl, pt, dppo, appo) in the same run (paper
    /// Table 9): what each fits first (`prepare`: reward model, DPPO's predictor) and its
    /// steps/s.
    #[arg(long)]
    pub baselines: bool,
    /// Write the figures to this JSON file (SPEC §9).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// cpu, cuda or wgpu (see `mcp train --device`); the JSON names it.
    #[arg(long, default_value = "cpu", value_parser = crate::train::parse_device)]
    pub device: mcp_learner::device::DeviceChoice,
    /// The PyTorch reference step (`torch_mcp_step.py`): time it against ours in alternating
    /// trials, mode A then mode B, and write both figures and the ratios ours / PyTorch.
    #[arg(long, value_name = "PY")]
    pub torch_reference: Option<PathBuf>,
    /// The Python that has torch for `--torch-reference` (a venv of its own).
    #[arg(long, default_value = "python3")]
    pub torch_python: PathBuf,
    /// Alternating trials per mode with `--torch-reference`.
    #[arg(long, default_value_t = 3)]
    pub trials: usize,
    /// Seconds per trial with `--torch-reference` (whole blocks of steps, as the reference).
    #[arg(long, default_value_t = 10.0)]
    pub trial_seconds: f64,
}

fn time_n(n: u64, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let t = Instant::now();
    for _ in 0..n {
        f()?;
    }
    Ok(t.elapsed().as_secs_f64() / n as f64)
}

pub fn bench_learner(a: BenchLearnerArgs) -> Result<()> {
    // Timed as `mcp train` runs: inside the learner's thread pool.
    mcp_learner::threads::in_pool(|| bench_learner_inner(a))?
}

fn bench_learner_inner(a: BenchLearnerArgs) -> Result<()> {
    mcp_learner::device::select(a.device).context("--device")?;
    let dataset = Dataset::load(&a.data)?;
    let prefs = Preferences::load(&a.prefs, &dataset)?;
    let data = TrainData::new(&dataset, &prefs)?;
    let cfg = LearnerConfig::resolve(&a.task, None, None, &a.set)?;
    let device = training_device();
    println!(
        "backend {}; pre-training (reward {} epochs, dynamics ≤ {} epochs)…",
        backend_name(),
        cfg.reward.epochs,
        cfg.dynamics.max_epochs
    );
    let hat = pretrain(&cfg, &data, &device, &mut Quiet)?;
    println!(
        "reward MLE {:.1} s (holdout acc {:.3}), dynamics MLE {:.1} s ({} epochs)",
        hat.reward_report.seconds,
        hat.reward_report.holdout_accuracy.unwrap_or(f64::NAN),
        hat.dynamics_report.seconds,
        hat.dynamics_report.epochs
    );
    let mut fields = Map::new();
    fields.insert("backend".into(), backend_name().into());
    fields.insert("reward_pretrain_s".into(), json!(hat.reward_report.seconds));
    fields.insert(
        "dynamics_pretrain_s".into(),
        json!(hat.dynamics_report.seconds),
    );
    fields.insert("reward_epochs".into(), json!(cfg.reward.epochs));
    fields.insert("dynamics_epochs".into(), json!(hat.dynamics_report.epochs));
    fields.insert(
        "threads".into(),
        json!(
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        ),
    );
    let variants: [(&str, Vec<&str>); 3] = [
        ("default", vec![]),
        ("period1", vec!["mcp.model_update_period=1"]),
        (
            "reinforce",
            vec!["mcp.policy_grad=\"reinforce\"", "mcp.rollout_len=2"],
        ),
    ];
    for (name, sets) in variants {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let vcfg = cfg.clone().apply(None, &sets)?;
        let period = vcfg.mcp.model_update_period;
        let mut mcp = Mcp::new(vcfg, data.clone(), hat.clone(), device.clone())?;
        for _ in 0..10 {
            mcp.train_step()?;
        }
        let model_s = time_n(20, || {
            mcp.conservative_model_update()
                .map(|_| ())
                .map_err(Into::into)
        })?;
        let policy_s = time_n(a.steps.min(200), || {
            mcp.policy_update().map(|_| ()).map_err(Into::into)
        })?;
        let whole = time_n(a.steps, || mcp.train_step().map(|_| ()).map_err(Into::into))?;
        let sps = 1.0 / whole;
        println!(
            "{name:>10}: {sps:6.1} steps/s  (model update {:.1} ms every {period} steps, policy update {:.1} ms)",
            model_s * 1e3,
            policy_s * 1e3
        );
        let prefix = if name == "default" {
            String::new()
        } else {
            format!("{name}_")
        };
        fields.insert(format!("{prefix}mcp_steps_per_s"), json!(sps));
        fields.insert(format!("{prefix}model_update_ms"), json!(model_s * 1e3));
        fields.insert(format!("{prefix}policy_update_ms"), json!(policy_s * 1e3));
    }
    if let Some(script) = &a.torch_reference {
        side_by_side(&a, script, &cfg, &data, &hat, &mut fields)?;
    }
    if a.baselines {
        let mcp_sps = fields
            .get("mcp_steps_per_s")
            .and_then(Value::as_f64)
            .unwrap_or(f64::NAN);
        let mcp_prepare = hat.reward_report.seconds + hat.dynamics_report.seconds;
        fields.insert(
            "mcp_100k_min".into(),
            json!((mcp_prepare + 1e5 / mcp_sps) / 60.0),
        );
        for alg in [
            Algorithm::Oracle,
            Algorithm::Mr,
            Algorithm::Ipl,
            Algorithm::Pt,
            Algorithm::Dppo,
            Algorithm::Appo,
        ] {
            let name = alg.name();
            let bcfg = LearnerConfig {
                algorithm: alg,
                ..cfg.clone()
            };
            let t = Instant::now();
            let (mut trainer, _) =
                mcp_learner::trainer::baseline(&bcfg, data.clone(), &device, &mut Quiet)?;
            let prepare_s = t.elapsed().as_secs_f64();
            for _ in 0..10 {
                trainer.train_step()?;
            }
            let sps = 1.0
                / time_n(a.steps, || {
                    trainer.train_step().map(|_| ()).map_err(Into::into)
                })?;
            println!(
                "{name:>10}: {sps:6.1} steps/s  (reward model / preparation {prepare_s:.1} s)"
            );
            fields.insert(format!("{name}_steps_per_s"), json!(sps));
            fields.insert(format!("{name}_prepare_s"), json!(prepare_s));
            fields.insert(
                format!("{name}_100k_min"),
                json!((prepare_s + 1e5 / sps) / 60.0),
            );
        }
    }
    if let Some(out) = &a.out {
        crate::results::write(out, fields)?;
        println!("wrote {}", out.display());
    } else {
        println!("{}", Value::Object(fields));
    }
    Ok(())
}

/// The two step variants of the PyTorch reference, as our config: mode A (Algorithm 2 read
/// literally: the model update every step, the reparameterised policy update through an
/// l = 3 rollout) and mode B (the authors' code: the model update every 50 steps, REINFORCE
/// over l = 2 mean-dynamics rollouts); `block` is the reference's trial unit in steps.
const TORCH_MODES: [(char, &[&str], u64); 2] = [
    ('A', &["mcp.model_update_period=1", "mcp.rollout_len=3"], 2),
    (
        'B',
        &[
            "mcp.model_update_period=50",
            "mcp.policy_grad=\"reinforce\"",
            "mcp.rollout_len=2",
        ],
        50,
    ),
];

/// Ours against `torch_mcp_step.py` in the same run: per mode, `trials` rounds of one trial
/// of ours then one of PyTorch's (each whole blocks of steps for `trial_seconds`), medians
/// and ratios ours / PyTorch into `fields`.
fn side_by_side(
    a: &BenchLearnerArgs,
    script: &std::path::Path,
    cfg: &LearnerConfig,
    data: &TrainData,
    hat: &mcp_learner::Pretrained,
    fields: &mut Map<String, Value>,
) -> Result<()> {
    anyhow::ensure!(
        script.is_file(),
        "--torch-reference {}: no such file",
        script.display()
    );
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut rounds = Vec::new();
    for (mode, sets, block) in TORCH_MODES {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let mut mcp = Mcp::new(
            cfg.clone().apply(None, &sets)?,
            data.clone(),
            hat.clone(),
            training_device(),
        )?;
        let warm = Instant::now();
        while warm.elapsed().as_secs_f64() < 3.0 {
            for _ in 0..block {
                mcp.train_step()?;
            }
        }
        let (mut ours, mut theirs) = (Vec::new(), Vec::new());
        for i in 0..a.trials {
            let t = our_trial(&mut mcp, block, a.trial_seconds)?;
            println!(
                "  mode {mode} trial {i}: ours {:.3} steps/s (other-cpu {:.2} cores)",
                t.steps_per_s, t.other_cpu_cores
            );
            let r = torch_trial(a, script, mode, threads)?;
            println!(
                "  mode {mode} trial {i}: PyTorch {:.3} steps/s (other-cpu {:.2} cores)",
                r.steps_per_s, r.other_cpu_cores
            );
            rounds.push(json!({
                "mode": mode.to_string(),
                "trial": i,
                "mcp_steps_per_s": t.steps_per_s,
                "mcp_other_cpu_cores": t.other_cpu_cores,
                "torch_steps_per_s": r.steps_per_s,
                "torch_other_cpu_cores": r.other_cpu_cores,
            }));
            if i == 0 {
                fields.insert("torch_info".into(), r.info.clone());
            }
            ours.push(t.steps_per_s);
            theirs.push(r.steps_per_s);
        }
        let (m, p) = (median(ours), median(theirs));
        let key = mode.to_ascii_lowercase();
        println!(
            "mode {mode}: ours {m:.3} steps/s, PyTorch {p:.3} steps/s, ratio {:.3}",
            m / p
        );
        fields.insert(format!("mcp_mode_{key}_steps_per_s"), json!(m));
        fields.insert(format!("torch_mode_{key}_steps_per_s"), json!(p));
        fields.insert(format!("ratio_{key}"), json!(m / p));
    }
    fields.insert("torch_threads".into(), json!(threads));
    fields.insert("trial_seconds".into(), json!(a.trial_seconds));
    fields.insert("side_by_side_trials".into(), Value::Array(rounds));
    Ok(())
}

struct Trial {
    steps_per_s: f64,
    /// CPU used by other processes during the trial, in cores (0: the machine was quiet).
    other_cpu_cores: f64,
    info: Value,
}

/// Busy CPU seconds of the whole machine and of this process, from /proc (in USER_HZ, which
/// Linux fixes at 100 for both files).
fn cpu_seconds() -> (f64, f64) {
    let ticks = |fields: &[&str]| -> f64 {
        fields
            .iter()
            .filter_map(|v| v.parse::<f64>().ok())
            .sum::<f64>()
            / 100.0
    };
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let cpu: Vec<&str> = stat
        .lines()
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    // user nice system idle iowait irq softirq steal: busy = all but idle and iowait.
    let busy = if cpu.len() > 8 {
        ticks(&[cpu[1], cpu[2], cpu[3], cpu[6], cpu[7]])
    } else {
        0.0
    };
    let own = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the ")" of the command name: utime and stime are the 12th and 13th.
    let after: Vec<&str> = own
        .rsplit_once(')')
        .map_or("", |(_, rest)| rest)
        .split_whitespace()
        .collect();
    let own = if after.len() > 12 {
        ticks(&[after[11], after[12]])
    } else {
        0.0
    };
    (busy, own)
}

fn our_trial(mcp: &mut Mcp, block: u64, secs: f64) -> Result<Trial> {
    let (busy0, own0) = cpu_seconds();
    let t = Instant::now();
    let mut steps = 0u64;
    while steps == 0 || t.elapsed().as_secs_f64() < secs {
        for _ in 0..block {
            mcp.train_step()?;
        }
        steps += block;
    }
    let el = t.elapsed().as_secs_f64();
    let (busy1, own1) = cpu_seconds();
    Ok(Trial {
        steps_per_s: steps as f64 / el,
        other_cpu_cores: (((busy1 - busy0) - (own1 - own0)) / el).max(0.0),
        info: Value::Null,
    })
}

/// One trial of the reference: `PY --threads T --modes M --trials 1 --trial-seconds S`.
fn torch_trial(
    a: &BenchLearnerArgs,
    script: &std::path::Path,
    mode: char,
    threads: usize,
) -> Result<Trial> {
    let out = std::env::temp_dir().join(format!("mcp-torch-ref-{}.json", std::process::id()));
    let status = std::process::Command::new(&a.torch_python)
        .arg(script)
        .args(["--threads", &threads.to_string()])
        .args(["--modes", &mode.to_string()])
        .args(["--trials", "1"])
        .args(["--trial-seconds", &a.trial_seconds.to_string()])
        .arg("--json")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .status()
        .with_context(|| format!("starting {} {}", a.torch_python.display(), script.display()))?;
    anyhow::ensure!(
        status.success(),
        "{} {} --modes {mode} failed ({status})",
        a.torch_python.display(),
        script.display()
    );
    let text =
        std::fs::read_to_string(&out).with_context(|| format!("reading {}", out.display()))?;
    let _ = std::fs::remove_file(&out);
    let v: Value = serde_json::from_str(&text).context("the reference's JSON")?;
    let r = &v["modes"][mode.to_string()];
    Ok(Trial {
        steps_per_s: r["median_steps_per_s"]
            .as_f64()
            .context("no median_steps_per_s in the reference's JSON")?,
        other_cpu_cores: r["max_other_cpu_cores"].as_f64().unwrap_or(f64::NAN),
        info: v["info"].clone(),
    })
}
