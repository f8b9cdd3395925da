//! The learner node's loop: steps 1–2 (or a baseline's own preparation), then the learner's
//! gradient steps with scheduled snapshots, metrics every 100 steps, checkpoints, a clean stop
//! on SIGINT/SIGTERM, and (with a router) everything published on the bus.

use crate::error::io;
use crate::report::{Bars, progress_bar};
use crate::{NodeError, Result, RunSpec, pretrained, snapshot_path};
use mcp_dataset::{Dataset, Preferences};
use mcp_learner::config::OutputPolicy;
use mcp_learner::data::TrainData;
use mcp_learner::device::{Device, backend_name, training_device};
use mcp_learner::snapshot::make_snapshot;
use mcp_learner::{Algorithm, LearnerConfig, Mcp, Trainer};
use mcp_proto::keys::Id;
use mcp_proto::msg::{PolicySnapshot, TrainingMetrics};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// How this invocation treats the run directory.
#[derive(Clone, Copy, Debug, Default)]
pub struct Control {
    /// Continue from the run directory's checkpoint (its config must be the spec's, except
    /// the step counts).
    pub resume: bool,
    /// Stop (as if killed) after this many steps of this process — for tests of resuming.
    pub stop_after: Option<u64>,
}

/// How a run ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Outcome {
    /// All steps done.
    Done { steps: u64, steps_per_s: f64 },
    /// A signal arrived; the checkpoint is saved.
    Interrupted { step: u64 },
    /// `stop_after` steps were done.
    Stopped { step: u64, ran: u64 },
}

/// The run's config as it stands in its directory: on a fresh run the spec's (written to
/// `config.toml`); on resume the saved one, which the spec may change only in its step counts.
fn run_config(spec: &RunSpec, control: Control) -> Result<LearnerConfig> {
    let dir = &spec.run_dir;
    let saved = dir.join("config.toml");
    let ckpt = dir.join("checkpoint.bin");
    if !control.resume && ckpt.exists() {
        return Err(NodeError::Refused(format!(
            "{} already holds a run (checkpoint.bin); pass --resume to continue it or use a new --run-dir",
            dir.display()
        )));
    }
    if control.resume && saved.exists() {
        let text = std::fs::read_to_string(&saved).map_err(io(&saved))?;
        let mut cfg = LearnerConfig::default().apply(Some(&text), &[])?;
        let (mcp_steps, iql_steps) = (spec.learner.mcp.steps, spec.learner.iql.steps);
        cfg.mcp.steps = mcp_steps;
        cfg.iql.steps = iql_steps;
        if cfg != spec.learner {
            return Err(NodeError::Refused(format!(
                "--resume continues the saved config ({}); only the step counts may change: start a new run directory instead",
                saved.display()
            )));
        }
    }
    std::fs::write(&saved, spec.learner.to_toml()).map_err(io(&saved))?;
    Ok(spec.learner.clone())
}

/// Run the learner node for `spec` until it is done, interrupted or stopped.
pub fn run(spec: &RunSpec, control: Control) -> Result<Outcome> {
    let t0 = Instant::now();
    mcp_sim_bridge::tasks::check_task(&spec.task)?;
    let dir = &spec.run_dir;
    let snapshots = dir.join("snapshots");
    std::fs::create_dir_all(&snapshots).map_err(io(&snapshots))?;
    let cfg = run_config(spec, control)?;
    let run_id = Id::new(spec.run_id.clone())?;
    let task = spec.task.as_str();

    let dataset = Dataset::load(&spec.data)?;
    let prefs = Preferences::load(&spec.prefs, &dataset)?;
    if prefs.dataset_fingerprint.is_none() {
        tracing::warn!(
            prefs = %spec.prefs.display(),
            data = %spec.data.display(),
            "the preference file records no dataset fingerprint (made elsewhere?): cannot check that its pairs come from this dataset"
        );
    }
    let data = TrainData::new(&dataset, &prefs)?;
    let device = training_device();
    tracing::info!(backend = backend_name(), %task, run = %run_id, algorithm = cfg.algorithm.name(), steps = cfg.algorithm.steps(&cfg), "learner starting");
    let mut bus = match &spec.router {
        Some(r) => {
            let mut b = mcp_bus::Bus::connect(r)?;
            b.serve_store(&run_id, snapshots.clone())?;
            Some(b)
        }
        None => None,
    };
    let stop = mcp_bus::shutdown_flag()?;
    let mut bars = Bars::new(bus.as_ref().map(|b| (b, &run_id, t0)));
    let mut trainer: Box<dyn Trainer> = match cfg.algorithm {
        Algorithm::Mcp => Box::new(mcp_trainer(spec, control, &cfg, data, &device, &mut bars)?),
        _ => baseline_trainer(spec, control, &cfg, data, &device, &mut bars)?,
    };
    drop(bars);

    let ckpt = dir.join("checkpoint.bin");
    let algorithm = trainer.algorithm().name();
    let norm = trainer.data().norm.clone();
    let total = trainer.total_steps();
    let metrics_path = dir.join("learner-metrics.jsonl");
    let mut metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io(&metrics_path))?;
    let every = spec.snapshot_every.max(1);
    // Algorithm 1's mixture of iterates: π at every scheduled step after 0 so far (a resumed
    // run reads them back from its own snapshots).
    let mixture_on = cfg.mcp.output == OutputPolicy::Mixture;
    let mut kept: Vec<Vec<u8>> = if mixture_on {
        kept_iterates(dir, every, trainer.step_count(), total)?
    } else {
        Vec::new()
    };
    let publish_snapshot = |trainer: &dyn Trainer,
                            bus: &mut Option<mcp_bus::Bus>,
                            kept: &mut Vec<Vec<u8>>,
                            step: u64|
     -> Result<PolicySnapshot> {
        let scheduled = step.is_multiple_of(every) || step == total;
        let mut snap = make_snapshot(
            trainer.policy(),
            &norm,
            run_id.clone(),
            step,
            scheduled,
            algorithm,
            task,
        )?;
        if mixture_on {
            if scheduled && step > 0 {
                kept.push(snap.weights.clone());
            }
            snap.mixture = if kept.is_empty() {
                vec![snap.weights.clone()]
            } else {
                kept.clone()
            };
        }
        let bytes = mcp_proto::codec::encode(&snap)?;
        let path = snapshot_path(dir, step);
        std::fs::write(&path, &bytes).map_err(io(&path))?;
        if let Some(b) = bus.as_mut() {
            b.publish_snapshot(&snap, bytes)?;
        }
        Ok(snap)
    };
    if trainer.step_count() == 0 {
        publish_snapshot(trainer.as_ref(), &mut bus, &mut kept, 0)?;
    }
    let bar = progress_bar(algorithm, total);
    bar.set_position(trainer.step_count());
    let start_step = trainer.step_count();
    let loop_t0 = Instant::now();
    let metrics =
        |step: u64, phase: &str, sps: f64, values: &BTreeMap<String, f64>| TrainingMetrics {
            run_id: run_id.clone(),
            step,
            total_steps: total,
            phase: phase.into(),
            steps_per_s: sps,
            wall_s: t0.elapsed().as_secs_f64(),
            snapshot_every: spec.snapshot_every,
            values: values.clone(),
        };
    let mut last = BTreeMap::new();
    while trainer.step_count() < total {
        let m = trainer.train_step()?;
        last.extend(m.values);
        let step = m.step;
        bar.set_position(step);
        if step.is_multiple_of(100) || step == total {
            let sps = (step - start_step) as f64 / loop_t0.elapsed().as_secs_f64().max(1e-9);
            let msg: Vec<String> = trainer
                .headline()
                .iter()
                .map(|k| format!("{k} {:.4}", last.get(*k).copied().unwrap_or(f64::NAN)))
                .collect();
            bar.set_message(msg.join(" "));
            let tm = metrics(step, algorithm, sps, &last);
            let line = mcp_proto::codec::encode_json(&tm)?;
            writeln!(metrics_file, "{}", String::from_utf8_lossy(&line))
                .map_err(io(&metrics_path))?;
            if let Some(b) = bus.as_mut() {
                b.publish_metrics(&tm)?;
            }
        }
        if step.is_multiple_of(every) || step == total {
            publish_snapshot(trainer.as_ref(), &mut bus, &mut kept, step)?;
        }
        if step.is_multiple_of(spec.checkpoint_every.max(1)) || step == total {
            trainer.save_checkpoint(&ckpt)?;
        }
        if stop.load(Ordering::SeqCst) {
            bar.abandon();
            trainer.save_checkpoint(&ckpt)?;
            if let Some(b) = bus {
                b.close()?;
            }
            return Ok(Outcome::Interrupted { step });
        }
        if control.stop_after.is_some_and(|n| step - start_step >= n) {
            bar.abandon();
            return Ok(Outcome::Stopped {
                step,
                ran: step - start_step,
            });
        }
    }
    bar.finish();
    let sps = (total - start_step) as f64 / loop_t0.elapsed().as_secs_f64().max(1e-9);
    println!(
        "done: {total} steps, {sps:.1} steps/s, run dir {}",
        dir.display()
    );
    if let Some(b) = bus {
        b.publish_metrics(&metrics(total, "done", sps, &last))?;
        if spec.linger_s > 0 {
            println!(
                "serving stored snapshots for {} s more (--linger)",
                spec.linger_s
            );
            let until = Instant::now() + Duration::from_secs(spec.linger_s);
            while Instant::now() < until && !stop.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        b.close()?;
    }
    Ok(Outcome::Done {
        steps: total,
        steps_per_s: sps,
    })
}

/// Write the run's `pretrain.json`: what steps 1–2 (or a baseline's preparation) produced.
fn write_report(dir: &Path, report: serde_json::Value) -> Result<()> {
    let path = dir.join("pretrain.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| NodeError::Io {
        path: path.display().to_string(),
        source: e.into(),
    })?;
    std::fs::write(&path, text).map_err(io(&path))
}

/// MCP's trainer: steps 1–2 ([`pretrained::steps_1_2`]), then a fresh loop or the
/// checkpoint's.
fn mcp_trainer(
    spec: &RunSpec,
    control: Control,
    cfg: &LearnerConfig,
    data: TrainData,
    device: &Device,
    bars: &mut Bars<'_>,
) -> Result<Mcp> {
    let dir = &spec.run_dir;
    let hat = pretrained::steps_1_2(
        dir,
        spec.pretrained_cache.as_deref(),
        cfg,
        &data,
        device,
        bars,
    )?;
    write_report(
        dir,
        serde_json::json!({
            "task": spec.task, "backend": backend_name(),
            "data_success": data.episode_success,
            "reward": hat.reward_report, "dynamics": hat.dynamics_report,
        }),
    )?;
    println!(
        "reward MLE: holdout accuracy {} ({} pairs), {:.1} s; dynamics MLE: {} epochs, elite holdout MSE {:.4}, {:.1} s",
        hat.reward_report
            .holdout_accuracy
            .map(|x| format!("{:.1} %", 100.0 * x))
            .unwrap_or_else(|| "n/a".into()),
        hat.reward_report.holdout_pairs,
        hat.reward_report.seconds,
        hat.dynamics_report.epochs,
        hat.dynamics_report.elite_mse,
        hat.dynamics_report.seconds
    );
    let ckpt = dir.join("checkpoint.bin");
    Ok(if control.resume && ckpt.exists() {
        let m = Mcp::resume(cfg.clone(), data, hat, device.clone(), &ckpt)?;
        tracing::info!(step = m.step_count(), "resumed from {}", ckpt.display());
        m
    } else {
        Mcp::new(cfg.clone(), data, hat, device.clone())?
    })
}

/// A baseline's trainer: its reward model (MR, PT), predictor (DPPO) or none (Oracle, IPL,
/// BC), then its loop; on resume the checkpoint holds the relabelled rewards or the scored
/// windows, so nothing retrains.
fn baseline_trainer(
    spec: &RunSpec,
    control: Control,
    cfg: &LearnerConfig,
    data: TrainData,
    device: &Device,
    bars: &mut Bars<'_>,
) -> Result<Box<dyn Trainer>> {
    let ckpt = spec.run_dir.join("checkpoint.bin");
    if control.resume && ckpt.exists() {
        let t = mcp_learner::trainer::resume_baseline(cfg, data, device, &ckpt)?;
        tracing::info!(step = t.step_count(), "resumed from {}", ckpt.display());
        return Ok(t);
    }
    let (trainer, report) = mcp_learner::trainer::baseline(cfg, data, device, bars)?;
    write_report(
        &spec.run_dir,
        serde_json::json!({
            "task": spec.task, "backend": backend_name(), "algorithm": cfg.algorithm.name(),
            "data_success": trainer.data().episode_success, "reward_model": report,
        }),
    )?;
    Ok(trainer)
}

/// The iterates a mixture run had kept by `step`: π at its scheduled snapshot steps `every`,
/// `2·every`, … ≤ `step` (and `total` once reached) — the mixture its latest such snapshot
/// carries, read back from the run directory (none before the first).
fn kept_iterates(dir: &Path, every: u64, step: u64, total: u64) -> Result<Vec<Vec<u8>>> {
    let latest = if step == total {
        total
    } else {
        step / every * every
    };
    if latest == 0 {
        return Ok(Vec::new());
    }
    let path = snapshot_path(dir, latest);
    let bytes = std::fs::read(&path).map_err(|e| {
        NodeError::Refused(format!(
            "resuming a mixture run needs its snapshot at step {latest} ({}): {e}",
            path.display()
        ))
    })?;
    let snap: PolicySnapshot = mcp_proto::codec::decode(&bytes)?;
    Ok(snap.mixture)
}
