//! Dataset commands: gen-data, gen-prefs, inspect, import.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use mcp_dataset::{Dataset, PrefSampling, Preferences};
use serde_json::Value;

use crate::pyrun::run_module;

/// Where a dataset's behaviour comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Source {
    /// Meta-World's scripted experts with noise, mixed with other behaviours (Python).
    Scripted,
    /// SAC trained online through the sim-bridge; its replay buffer is the dataset.
    Sac,
}

#[derive(Args, Debug)]
pub struct GenDataArgs {
    /// Meta-World task (v2 or v3 name), e.g. drawer-open; with `--source sac` also any
    /// gymnasium id, e.g. Ant-v5.
    #[arg(long)]
    pub(crate) task: String,
    /// `scripted` (the default) or `sac`.
    #[arg(long, value_enum, default_value_t = Source::Scripted)]
    pub(crate) source: Source,
    /// SAC: the generator config (TOML: workers, envs_per_worker, max_env_steps,
    /// checkpoint_every, [stop], [sac]).
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// SAC: dotted overrides of the config, e.g. `--set sac.batch=128`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub(crate) set: Vec<String>,
    /// SAC: stop once the last `stop.window` episodes' success rate reaches this (Meta-World;
    /// default 0.5).
    #[arg(long)]
    pub(crate) target_success: Option<f64>,
    /// SAC: stop once the last `stop.window` episodes' mean return reaches this.
    #[arg(long)]
    pub(crate) target_return: Option<f64>,
    /// SAC: stop here whatever the target (default 1 000 000).
    #[arg(long)]
    pub(crate) max_env_steps: Option<u64>,
    /// SAC: environments per worker process.
    #[arg(long)]
    pub(crate) envs_per_worker: Option<usize>,
    /// Stop (as if killed) after this many environment steps of this process — for tests of
    /// resuming.
    #[arg(long, hide = true)]
    pub(crate) kill_after: Option<u64>,
    #[arg(long, default_value_t = 200)]
    pub(crate) episodes: u32,
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Output .npz (a description of how it was made goes beside it as .npz.json).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Python worker processes.
    #[arg(long, default_value_t = 2)]
    pub(crate) workers: u32,
    /// Expert action-noise std at the start of the schedule.
    #[arg(long, default_value_t = 1.0)]
    pub(crate) noise_max: f64,
    /// Expert action-noise std at the end of the schedule.
    #[arg(long, default_value_t = 0.1)]
    pub(crate) noise_min: f64,
    /// Override behaviour-mode weights, e.g. `--mode-weights random=0 expert=0.5`
    /// (modes: expert, other_task, biased, stop_short, delayed, random).
    #[arg(long, num_args = 1..)]
    pub(crate) mode_weights: Vec<String>,
    /// Steps at which stop-short episodes halt, uniform in [LO, HI) (default: 10 120, or the
    /// task's own range where the generator has one: 10 30 for button-press-topdown-wall).
    #[arg(long, num_args = 2, value_names = ["LO", "HI"])]
    pub(crate) stop_range: Vec<u32>,
}

pub fn gen_data(a: GenDataArgs) -> Result<()> {
    if a.source == Source::Sac {
        return crate::sac_gen::gen_sac(&a);
    }
    let mut args = vec![
        "--task".into(),
        a.task.clone(),
        "--episodes".into(),
        a.episodes.to_string(),
        "--seed".into(),
        a.seed.to_string(),
        "--out".into(),
        a.out.display().to_string(),
        "--workers".into(),
        a.workers.to_string(),
        "--noise-max".into(),
        a.noise_max.to_string(),
        "--noise-min".into(),
        a.noise_min.to_string(),
    ];
    if !a.mode_weights.is_empty() {
        args.push("--mode-weights".into());
        args.extend(a.mode_weights.iter().cloned());
    }
    if !a.stop_range.is_empty() {
        args.push("--stop-range".into());
        args.extend(a.stop_range.iter().map(u32::to_string));
    }
    let bar = ProgressBar::new(u64::from(a.episodes)).with_style(
        ProgressStyle::with_template(
            "{spinner} {msg:>12} [{bar:30}] {pos}/{len} episodes, {per_sec}, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(a.task.clone());
    let events = run_module("mcp_sim.datagen", &args, |e| {
        if e["event"] == "episode" {
            bar.set_position(e["done"].as_u64().unwrap_or(0));
            bar.set_message(format!(
                "{:.0} % succ",
                100.0 * e["success_so_far"].as_f64().unwrap_or(0.0)
            ));
        }
    })?;
    bar.finish_and_clear();
    let summary = events
        .iter()
        .find(|e| e["event"] == "done")
        .map(|e| e["summary"].clone())
        .context("the generator finished without a summary")?;

    let data = Dataset::load(&a.out).context("validating the generated dataset")?;
    println!(
        "dataset {}  ({} v3, seed {}, {:.1} s)",
        a.out.display(),
        a.task,
        a.seed,
        summary["seconds"].as_f64().unwrap_or(0.0)
    );
    println!("{}", data.stats());
    println!("behaviour modes:");
    if let Some(modes) = summary["modes"].as_object() {
        for (m, v) in modes {
            println!(
                "  {m:<11} {:>4} episodes  success {:>5.1} %  mean return {:>7.1}",
                v["episodes"],
                100.0 * v["success"].as_f64().unwrap_or(0.0),
                v["mean_return"].as_f64().unwrap_or(0.0)
            );
        }
    }
    let succ = data.stats().episode_success.unwrap_or(0.0);
    if !(0.3..=0.6).contains(&succ) {
        println!(
            "note: episode success {:.1} % is outside the 30–60 % of medium-replay data; adjust --mode-weights or the noise schedule",
            100.0 * succ
        );
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct GenPrefsArgs {
    /// Dataset .npz the segments come from.
    #[arg(long)]
    data: PathBuf,
    /// Number of labelled pairs.
    #[arg(short = 'n', long, default_value_t = 1000)]
    pairs: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 25)]
    segment_len: usize,
    /// Return difference below which a pair is a tie (y = 0.5): a number (12.5, LiRE's value
    /// for Meta-World's rewards in [0, 10]), or `auto` for 5 % of the data's largest segment
    /// return difference, 0.05 · L · (max r − min r) — the rule for other reward scales.
    #[arg(long, default_value = "12.5", value_parser = parse_tie)]
    tie_threshold: Tie,
    /// Probability of flipping each label (paper Fig. 2b).
    #[arg(long, default_value_t = 0.0)]
    flip: f64,
    #[arg(long)]
    out: PathBuf,
}

/// `--tie-threshold`: a fixed return difference or the data-scaled rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Tie {
    Fixed(f64),
    Auto,
}

fn parse_tie(s: &str) -> Result<Tie, String> {
    if s == "auto" {
        return Ok(Tie::Auto);
    }
    match s.parse::<f64>() {
        Ok(t) if t.is_finite() && t >= 0.0 => Ok(Tie::Fixed(t)),
        _ => Err(format!("`{s}` is neither `auto` nor a finite number ≥ 0")),
    }
}

pub fn gen_prefs(a: GenPrefsArgs) -> Result<()> {
    let data = Dataset::load(&a.data)?;
    let s = PrefSampling {
        n: a.pairs,
        segment_len: a.segment_len,
        tie_threshold: match a.tie_threshold {
            Tie::Fixed(t) => t,
            Tie::Auto => PrefSampling::scaled_tie_threshold(&data, a.segment_len),
        },
        flip_prob: a.flip,
        seed: a.seed,
    };
    let prefs = Preferences::sample(&data, &s)?;
    if let Some(dir) = a.out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    prefs.save(&a.out)?;
    let reread = Preferences::load(&a.out, &data).context("re-reading the written preferences")?;
    anyhow::ensure!(
        reread == prefs,
        "preferences changed on a round trip through {}",
        a.out.display()
    );
    println!(
        "preferences {}  (seed {}, flip {}, tie threshold {:.3})",
        a.out.display(),
        a.seed,
        a.flip,
        s.tie_threshold
    );
    println!("{}", prefs.stats());
    Ok(())
}

#[derive(Args, Debug)]
pub struct InspectArgs {
    #[arg(long)]
    data: PathBuf,
    #[arg(long)]
    prefs: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Also write the statistics as a flat results file (SPEC §9), e.g.
    /// docs/results/dataset-drawer-open.json.
    #[arg(long)]
    results: Option<PathBuf>,
}

pub fn inspect(a: InspectArgs) -> Result<()> {
    let data = Dataset::load(&a.data)?;
    let prefs = a
        .prefs
        .as_ref()
        .map(|p| Preferences::load(p, &data))
        .transpose()?;
    if let Some(out) = &a.results {
        let mut flat = serde_json::Map::new();
        let mut add = |prefix: &str, v: Value| {
            for (k, v) in v.as_object().into_iter().flatten() {
                flat.insert(format!("{prefix}{k}"), v.clone());
            }
        };
        add("", serde_json::to_value(data.stats())?);
        if let Some(p) = &prefs {
            add("prefs_", serde_json::to_value(p.stats())?);
        }
        crate::results::write(out, flat)?;
        println!("wrote {}", out.display());
    }
    if a.json {
        let mut v = serde_json::json!({ "dataset": data.stats() });
        if let Some(p) = &prefs {
            v["preferences"] = serde_json::to_value(p.stats())?;
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("dataset {}", a.data.display());
        println!("{}", data.stats());
        if let (Some(p), Some(path)) = (&prefs, &a.prefs) {
            println!("preferences {}", path.display());
            println!("{}", p.stats());
        }
    }
    Ok(())
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ImportFormat {
    /// LiRE replay-buffer pickle (observations, actions, next_observations, rewards, dones).
    Lire,
    /// D4RL/Minari-style HDF5 (observations, actions, rewards, terminals, timeouts, …).
    D4rl,
}

#[derive(Args, Debug)]
pub struct ImportArgs {
    #[arg(long, value_enum)]
    format: ImportFormat,
    #[arg(long)]
    input: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// Episode length for files that do not flag episode ends.
    #[arg(long, default_value_t = 500)]
    episode_len: u32,
}

pub fn import(a: ImportArgs) -> Result<()> {
    let format = match a.format {
        ImportFormat::Lire => "lire",
        ImportFormat::D4rl => "d4rl",
    };
    let abs = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_owned());
    let events = run_module(
        "mcp_sim.convert",
        &[
            "--format".into(),
            format.into(),
            "--input".into(),
            abs(&a.input).display().to_string(),
            "--out".into(),
            abs(&a.out).display().to_string(),
            "--episode-len".into(),
            a.episode_len.to_string(),
        ],
        |_: &Value| {},
    )?;
    for e in events.iter().filter(|e| e["event"] == "note") {
        println!("note: {}", e["message"].as_str().unwrap_or_default());
    }
    let data = Dataset::load(&a.out).context("validating the converted dataset")?;
    println!("imported {} → {}", a.input.display(), a.out.display());
    println!("{}", data.stats());
    Ok(())
}
