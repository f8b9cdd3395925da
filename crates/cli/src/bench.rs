//! `mcp bench-bridge`: env steps/s through the sim-bridge vs. the same envs stepped in a
//! plain Python loop with the same actions and resets, in one run.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use mcp_sim_bridge::{BridgeConfig, EnvPool};
use ndarray::Array3;
use ndarray_npy::WriteNpyExt;
use rand::{Rng, SeedableRng};
use serde_json::json;

use crate::{pyrun::run_module, results};

#[derive(Args, Debug)]
pub struct BenchBridgeArgs {
    #[arg(long, default_value = "drawer-open")]
    task: String,
    /// Environments per worker (K).
    #[arg(long, default_value_t = 4)]
    envs_per_worker: usize,
    /// Batched steps per measurement (episodes reset every 500).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Measurements of each side, alternated; medians are reported.
    #[arg(long, default_value_t = 7)]
    repeats: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also measure W workers × K envs (parallel simulation).
    #[arg(long, default_value_t = 2)]
    parallel_workers: usize,
    /// Where to write the figures.
    #[arg(long, default_value = "docs/results/bridge.json")]
    out: PathBuf,
}

/// The median of `v` (the mean of the middle two for an even count; NaN when empty).
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Steps a pool through `actions` ([T, N, act_dim]) with resets at the horizon; env steps/s.
fn run_pool(pool: &mut EnvPool, actions: &Array3<f32>, seed: u64) -> Result<f64> {
    let (steps, n, _) = actions.dim();
    let horizon = pool.info().horizon;
    let envs: Vec<usize> = (0..n).collect();
    let t0 = Instant::now();
    for t in 0..steps {
        if t % horizon == 0 {
            let episode = (t / horizon) as u64;
            let seeds: Vec<u64> = (0..n as u64)
                .map(|i| seed + episode * n as u64 + i)
                .collect();
            pool.reset_envs(&envs, &seeds)?;
        }
        let row = actions.slice(ndarray::s![t, .., ..]);
        pool.step(
            row.as_slice().context("action array is not contiguous")?,
            None,
        )?;
    }
    Ok((steps * n) as f64 / t0.elapsed().as_secs_f64())
}

pub fn bench_bridge(a: BenchBridgeArgs) -> Result<()> {
    let cfg = BridgeConfig::discover()?;
    let k = a.envs_per_worker;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let mut pool = EnvPool::spawn(&cfg, &a.task, 1, k)?;
    let act_dim = pool.info().act_dim;
    let actions = Array3::from_shape_fn((a.steps, k, act_dim), |_| rng.random_range(-1.0f32..1.0));
    let dir = tempfile::tempdir().context("creating a temporary directory")?;
    let npy = dir.path().join("actions.npy");
    actions
        .write_npy(std::fs::File::create(&npy)?)
        .context("writing the action file")?;

    let mut bridge = Vec::new();
    let mut plain = Vec::new();
    let mut ratios = Vec::new();
    for r in 0..a.repeats {
        let b = run_pool(&mut pool, &actions, a.seed)?;
        let events = run_module(
            "mcp_sim.bench_plain",
            &[
                "--task".into(),
                a.task.clone(),
                "--actions".into(),
                npy.display().to_string(),
                "--seed".into(),
                a.seed.to_string(),
            ],
            |_| {},
        )?;
        let p = events
            .last()
            .and_then(|e| e["steps_per_s"].as_f64())
            .context("bench_plain printed no rate")?;
        println!(
            "run {}: bridge {b:.0} env steps/s, plain python {p:.0} env steps/s, ratio {:.3}",
            r + 1,
            b / p
        );
        bridge.push(b);
        plain.push(p);
        ratios.push(b / p);
    }
    drop(pool);

    let w = a.parallel_workers.max(1);
    let mut par_pool = EnvPool::spawn(&cfg, &a.task, w, k)?;
    let par_actions = Array3::from_shape_fn((a.steps, w * k, act_dim), |_| {
        rng.random_range(-1.0f32..1.0)
    });
    let parallel = median(
        (0..a.repeats)
            .map(|_| run_pool(&mut par_pool, &par_actions, a.seed))
            .collect::<Result<_>>()?,
    );
    drop(par_pool);

    // Adjacent runs share the machine's state, so the median of their ratios is steadier
    // than the ratio of medians on a machine whose speed drifts.
    let (b, p, ratio) = (median(bridge), median(plain), median(ratios));
    println!(
        "median over {} runs: bridge {b:.0} env steps/s ({k} envs, 1 worker), plain python {p:.0}, ratio {ratio:.3}; {w} workers × {k} envs: {parallel:.0} env steps/s",
        a.repeats
    );
    let Some(fields) = json!({
        "task": a.task,
        "envs_per_worker": k,
        "steps_per_run": a.steps,
        "repeats": a.repeats,
        "bridge_steps_per_s": b.round(),
        "python_steps_per_s": p.round(),
        "ratio": (ratio * 1000.0).round() / 1000.0,
        "parallel_workers": w,
        "parallel_steps_per_s": parallel.round(),
    })
    .as_object()
    .cloned() else {
        unreachable!("a JSON object literal")
    };
    results::write(&a.out, fields)?;
    println!("wrote {}", a.out.display());
    Ok(())
}
