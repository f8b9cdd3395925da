//! `mcp gen-data --source sac`: SAC trained online through the sim-bridge until the stop
//! rule, its replay buffer written as the dataset (mcp-datagen does the work).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use mcp_datagen::{GenConfig, Generator, StopReason, Target};
use mcp_dataset::Dataset;
use mcp_sim_bridge::BridgeConfig;
use serde_json::json;

use crate::data::GenDataArgs;

/// Where a run's checkpoints live: beside the output, removed once the dataset is written.
fn checkpoint_dir(out: &Path) -> PathBuf {
    PathBuf::from(format!("{}.sac", out.display()))
}

fn description_path(out: &Path) -> PathBuf {
    PathBuf::from(format!("{}.json", out.display()))
}

/// The generator config: defaults, `--config`, `--set`, then the named flags.
fn config(a: &GenDataArgs) -> Result<GenConfig> {
    let text = a
        .config
        .as_ref()
        .map(|p| std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display())))
        .transpose()?;
    let mut sets = a.set.clone();
    sets.push(format!("workers={}", a.workers));
    if let Some(s) = a.target_success {
        sets.push(format!("stop.success={s}"));
    }
    if let Some(r) = a.target_return {
        sets.push(format!("stop.return={r}"));
    }
    if let Some(m) = a.max_env_steps {
        sets.push(format!("max_env_steps={m}"));
    }
    if let Some(k) = a.envs_per_worker {
        sets.push(format!("envs_per_worker={k}"));
    }
    Ok(GenConfig::resolve(text.as_deref(), &sets)?)
}

pub fn gen_sac(a: &GenDataArgs) -> Result<()> {
    let cfg = config(a)?;
    let out = &a.out;
    let desc_path = description_path(out);
    if let Some(done) = finished_before(&desc_path, a, &cfg)? {
        let data = Dataset::load(out).context("re-reading the dataset generated before")?;
        println!(
            "dataset {} was generated before ({done}); nothing to do",
            out.display()
        );
        println!("{}", data.stats());
        return Ok(());
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let ckpt = checkpoint_dir(out);
    let bridge = BridgeConfig::discover()?;
    let mut g = Generator::start(&bridge, &a.task, a.seed, cfg.clone(), &ckpt)
        .with_context(|| format!("starting SAC on {}", a.task))?;
    let info = g.info().clone();
    let target = match g.target() {
        Target::Success(s) => format!("rolling success ≥ {:.0} %", 100.0 * s),
        Target::Return(r) => format!("rolling return ≥ {r}"),
        Target::None => "none (only max_env_steps stops it)".into(),
    };
    eprintln!(
        "SAC on {} ({}, obs {}, act {}, horizon {}): {} envs, stop target {target} over {} episodes, at most {} env steps{}",
        info.env_id,
        info.kind,
        info.obs_dim,
        info.act_dim,
        info.horizon,
        cfg.workers * cfg.envs_per_worker,
        cfg.stop.window,
        cfg.max_env_steps,
        if g.env_steps() > 0 {
            format!("; resumed at env step {}", g.env_steps())
        } else {
            String::new()
        }
    );
    let bar = ProgressBar::new(cfg.max_env_steps).with_style(
        ProgressStyle::with_template(
            "{spinner} [{bar:30}] {pos}/{len} env steps  {msg}  ETA {eta} (to the cap)",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_position(g.env_steps());
    let reason = g.run(a.kill_after, &mut |s| {
        bar.set_position(s.env_steps);
        let rolling = match (s.rolling_success, s.rolling_return) {
            (Some(succ), Some(ret)) if info.kind == "metaworld" => {
                format!("success {:.0} %, return {ret:.0}", 100.0 * succ)
            }
            (_, Some(ret)) => format!("return {ret:.1}"),
            _ => "warming up".into(),
        };
        bar.set_message(format!(
            "{} episodes, {rolling}, α {:.3}, {:.0} steps/s",
            s.episodes, s.alpha, s.steps_per_s
        ));
    })?;
    bar.finish_and_clear();
    if reason == StopReason::Killed {
        eprintln!(
            "stopped as if killed at env step {} (the last checkpoint is kept)",
            g.env_steps()
        );
        return Ok(());
    }
    let outcome = g.finish(reason, out)?;
    let why = match reason {
        StopReason::Target => "the stop target was met".to_string(),
        _ => format!(
            "max_env_steps ({}) came before the stop target ({target})",
            cfg.max_env_steps
        ),
    };
    let desc = json!({
        "source": "sac",
        "task": a.task,
        "env_id": info.env_id,
        "kind": info.kind,
        "obs_dim": info.obs_dim,
        "act_dim": info.act_dim,
        "seed": a.seed,
        "complete": true,
        "stop_reason": reason,
        "target": g.target(),
        "outcome": outcome,
        "config": cfg.to_toml(),
        "command": std::env::args().collect::<Vec<_>>().join(" "),
    });
    mcp_learner::io::write_atomic(&desc_path, serde_json::to_string_pretty(&desc)?.as_bytes())?;
    std::fs::remove_dir_all(&ckpt).with_context(|| format!("removing {}", ckpt.display()))?;
    let data = Dataset::load(out)?;
    println!(
        "dataset {}  (SAC on {}, seed {}, {} env steps, {:.1} s; stopped: {why})",
        out.display(),
        info.env_id,
        a.seed,
        outcome.env_steps,
        outcome.seconds
    );
    println!("{}", data.stats());
    Ok(())
}

/// `Some(summary)` when `desc` records a finished run of this very command.
fn finished_before(desc: &Path, a: &GenDataArgs, cfg: &GenConfig) -> Result<Option<String>> {
    if !desc.exists() || !a.out.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(desc)?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("reading {}", desc.display()))?;
    if v["source"] != "sac" {
        bail!(
            "{} exists and was not made by SAC; choose another --out",
            a.out.display()
        );
    }
    let same = v["task"] == a.task.as_str()
        && v["seed"] == a.seed
        && v["config"] == cfg.to_toml().as_str()
        && v["complete"] == true;
    if !same {
        bail!(
            "{} was generated by SAC with another task, seed or config ({}); choose another --out or delete it",
            a.out.display(),
            desc.display()
        );
    }
    Ok(Some(format!(
        "{} env steps, stopped by {}",
        v["outcome"]["env_steps"], v["stop_reason"]
    )))
}
