//! `mcp summarize`: the score of each run (mean of its last K evaluations, SPEC §5), mean ± std
//! over runs, the mean curve, and the dataset's own episode success; optionally written to
//! `docs/results/<topic>.json`.

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::{Map, json};
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct SummarizeArgs {
    /// Run directories (each with `evals.jsonl` from `mcp eval`).
    #[arg(long, num_args = 1.., required = true)]
    pub runs: Vec<PathBuf>,
    /// The dataset the runs trained on (its episode success is reported beside theirs).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Preference count, recorded in the output.
    #[arg(long)]
    pub preferences: Option<u64>,
    /// Evaluations averaged into a run's score.
    #[arg(long, default_value_t = 5)]
    pub last: usize,
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Mean and population standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// One evaluation's success rates: with the mean action (the score) and sampled actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Success {
    pub deterministic: f64,
    pub stochastic: f64,
}

/// A run directory's evaluations, step → success, from its `evals.jsonl` (the first result
/// of a step counts, as the recorder keeps it).
pub fn read_evals(dir: &std::path::Path) -> Result<BTreeMap<u64, Success>> {
    let path = dir.join("evals.jsonl");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {} (record the run with `mcp recorder`, or run `mcp eval --run-dir`)",
            path.display()
        )
    })?;
    let mut evals = BTreeMap::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{}:{}", path.display(), i + 1))?;
        let (Some(step), Some(det), Some(sto)) = (
            v["step"].as_u64(),
            v["success_rate"].as_f64(),
            v["stochastic_success_rate"].as_f64(),
        ) else {
            bail!(
                "{}:{}: no step / success_rate / stochastic_success_rate (results of the schema-1 evaluation, which played one mode only: evaluate the run again)",
                path.display(),
                i + 1
            );
        };
        evals.entry(step).or_insert(Success {
            deterministic: det,
            stochastic: sto,
        });
    }
    if evals.is_empty() {
        bail!("{} has no evaluations", path.display());
    }
    Ok(evals)
}

pub fn summarize(a: SummarizeArgs) -> Result<()> {
    let mut scores = Vec::new();
    let mut stochastic = Vec::new();
    let mut curves: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    let mut fields = Map::new();
    let mut steps = 0u64;
    for dir in &a.runs {
        let evals = read_evals(dir)?;
        let last: Vec<&Success> = evals.values().rev().take(a.last).collect();
        let score = mean_std(&last.iter().map(|r| r.deterministic).collect::<Vec<_>>()).0;
        let sto = mean_std(&last.iter().map(|r| r.stochastic).collect::<Vec<_>>()).0;
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        println!(
            "{name}: score {:.1} % deterministic, {:.1} % stochastic (mean of last {} evaluations); deterministic curve {}",
            100.0 * score,
            100.0 * sto,
            last.len(),
            evals
                .iter()
                .map(|(s, r)| format!("{s}:{:.0}%", 100.0 * r.deterministic))
                .collect::<Vec<_>>()
                .join(" ")
        );
        fields.insert(format!("{name}_score"), json!(score));
        fields.insert(format!("{name}_stochastic_score"), json!(sto));
        steps = steps.max(*evals.keys().last().unwrap_or(&0));
        for (s, r) in evals {
            curves.entry(s).or_default().push(r.deterministic);
        }
        scores.push(score);
        stochastic.push(sto);
    }
    let (m, s) = mean_std(&scores);
    let (sm, ss) = mean_std(&stochastic);
    println!(
        "final success {:.1} ± {:.1} % deterministic (mean action), {:.1} ± {:.1} % stochastic, over {} runs",
        100.0 * m,
        100.0 * s,
        100.0 * sm,
        100.0 * ss,
        scores.len()
    );
    fields.insert("final_success_mean".into(), json!(m));
    fields.insert("final_success_std".into(), json!(s));
    fields.insert("final_stochastic_success_mean".into(), json!(sm));
    fields.insert("final_stochastic_success_std".into(), json!(ss));
    fields.insert(
        "score".into(),
        json!("final_success_*: deterministic success (mean action); final_stochastic_*: sampled actions on the same episodes"),
    );
    fields.insert("seeds".into(), json!(scores.len()));
    fields.insert("steps".into(), json!(steps));
    fields.insert("last_evaluations".into(), json!(a.last));
    for (step, v) in &curves {
        fields.insert(format!("curve_step_{step}_mean"), json!(mean_std(v).0));
    }
    if let Some(p) = a.preferences {
        fields.insert("preferences".into(), json!(p));
    }
    if let Some(d) = &a.data {
        let data = mcp_dataset::Dataset::load(d)?;
        let ds = data.stats().episode_success;
        if let Some(x) = ds {
            println!("data's own episode success {:.1} %", 100.0 * x);
        }
        fields.insert("data_success".into(), json!(ds));
    }
    if let Some(out) = &a.out {
        crate::results::write(out, fields)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
