//! Sweep results: per trial the score and curve, per configuration mean ± std over seeds,
//! and the paper's table layouts (a pivot of one field against another, e.g. tasks ×
//! algorithms for Table 2 or tasks × λ1 for Table 3, the best two of each row marked),
//! plus CSV and JSON exports.

use std::collections::{BTreeMap, BTreeSet};

use mcp_proto::msg::ParamValue;
use serde_json::json;

use crate::spec::value_text;
use crate::state::{Status, SweepState};

/// One configuration (the trials that differ only in their seed).
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigResult {
    pub params: BTreeMap<String, ParamValue>,
    /// (seed, score) of its finished trials.
    pub scores: Vec<(u64, f64)>,
    pub failed: usize,
    pub unfinished: usize,
}

impl ConfigResult {
    /// Mean and (population) standard deviation of the scores, as the paper reports them.
    pub fn mean_std(&self) -> Option<(f64, f64)> {
        if self.scores.is_empty() {
            return None;
        }
        let n = self.scores.len() as f64;
        let m = self.scores.iter().map(|s| s.1).sum::<f64>() / n;
        let v = self.scores.iter().map(|s| (s.1 - m).powi(2)).sum::<f64>() / n;
        Some((m, v.sqrt()))
    }

    fn cell(&self) -> String {
        match self.mean_std() {
            Some((m, s)) => format!("{:.1} ± {:.1}", 100.0 * m, 100.0 * s),
            None if self.failed > 0 => "failed".into(),
            None => "—".into(),
        }
    }
}

/// Groups the trials of `state` by configuration, in the sweep's order.
pub fn per_config(state: &SweepState) -> Vec<ConfigResult> {
    let mut out: Vec<ConfigResult> = Vec::new();
    for id in &state.order {
        let Some(t) = state.trials.get(id) else {
            continue;
        };
        let idx = match out.iter().position(|c| c.params == t.spec.params) {
            Some(i) => i,
            None => {
                out.push(ConfigResult {
                    params: t.spec.params.clone(),
                    scores: Vec::new(),
                    failed: 0,
                    unfinished: 0,
                });
                out.len() - 1
            }
        };
        let c = &mut out[idx];
        match &t.status {
            Status::Done { score, .. } => c.scores.push((t.spec.seed, *score)),
            Status::Failed { .. } => c.failed += 1,
            _ => c.unfinished += 1,
        }
    }
    out
}

fn text(p: &BTreeMap<String, ParamValue>, k: &str) -> String {
    p.get(k).map_or_else(|| "—".into(), value_text)
}

/// A markdown table with one row per value of `row_field` and one column per value of
/// `col_field`; each cell is mean ± std (%) over seeds. The best two cells of a row are
/// marked (**best**, _second_). Every other field must be the same across the table's
/// cells, so that a cell is one configuration.
pub fn pivot_markdown(
    results: &[ConfigResult],
    row_field: &str,
    col_field: &str,
) -> Result<String, String> {
    let rows: Vec<String> = ordered(results.iter().map(|c| text(&c.params, row_field)));
    let cols: Vec<String> = ordered(results.iter().map(|c| text(&c.params, col_field)));
    let mut cells: BTreeMap<(String, String), &ConfigResult> = BTreeMap::new();
    for c in results {
        let key = (text(&c.params, row_field), text(&c.params, col_field));
        if cells.insert(key.clone(), c).is_some() {
            return Err(format!(
                "several configurations fall into the cell {row_field}={} × {col_field}={}; pick fields that vary alone",
                key.0, key.1
            ));
        }
    }
    let mut md = format!("| {row_field} \\ {col_field} | {} |\n", cols.join(" | "));
    md.push_str(&format!("|---|{}\n", "---|".repeat(cols.len())));
    for r in &rows {
        let means: Vec<Option<f64>> = cols
            .iter()
            .map(|c| {
                cells
                    .get(&(r.clone(), c.clone()))
                    .and_then(|x| x.mean_std())
                    .map(|m| m.0)
            })
            .collect();
        let mut ranked: Vec<f64> = means.iter().flatten().copied().collect();
        ranked.sort_by(|a, b| b.total_cmp(a));
        let cells_md: Vec<String> = cols
            .iter()
            .zip(&means)
            .map(|(c, m)| {
                let cell = cells
                    .get(&(r.clone(), c.clone()))
                    .map_or_else(|| "—".into(), |x| x.cell());
                match m {
                    Some(v) if ranked.first() == Some(v) => format!("**{cell}**"),
                    Some(v) if ranked.get(1) == Some(v) => format!("_{cell}_"),
                    _ => cell,
                }
            })
            .collect();
        md.push_str(&format!("| {r} | {} |\n", cells_md.join(" | ")));
    }
    Ok(md)
}

/// Values in first-seen order, without repeats.
fn ordered(values: impl Iterator<Item = String>) -> Vec<String> {
    let mut seen = BTreeSet::new();
    values.filter(|v| seen.insert(v.clone())).collect()
}

/// One CSV row per trial: id, seed, status, score, then every parameter.
pub fn trials_csv(state: &SweepState) -> String {
    let fields: BTreeSet<&String> = state
        .trials
        .values()
        .flat_map(|t| t.spec.params.keys())
        .collect();
    let mut out = format!(
        "trial,seed,status,score,attempts,{}\n",
        fields
            .iter()
            .map(|f| f.as_str())
            .collect::<Vec<_>>()
            .join(",")
    );
    for id in &state.order {
        let t = &state.trials[id];
        let (status, score) = match &t.status {
            Status::Done { score, .. } => ("done", score.to_string()),
            Status::Failed { .. } => ("failed", String::new()),
            Status::Leased { .. } => ("leased", String::new()),
            Status::Pending => ("pending", String::new()),
        };
        let vals: Vec<String> = fields.iter().map(|f| text(&t.spec.params, f)).collect();
        out.push_str(&format!(
            "{id},{},{status},{score},{},{}\n",
            t.spec.seed,
            t.attempts,
            vals.join(",")
        ));
    }
    out
}

/// Everything as JSON: per configuration its parameters, mean, std, seeds and scores.
pub fn results_json(results: &[ConfigResult]) -> serde_json::Value {
    json!(results
        .iter()
        .map(|c| {
            let (mean, std) = c.mean_std().map_or((None, None), |(m, s)| (Some(m), Some(s)));
            json!({
                "params": c.params.iter().map(|(k, v)| (k.clone(), value_text(v))).collect::<BTreeMap<_, _>>(),
                "mean": mean,
                "std": std,
                "seeds": c.scores.len(),
                "scores": c.scores,
                "failed": c.failed,
                "unfinished": c.unfinished,
            })
        })
        .collect::<Vec<_>>())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::SweepSpec;
    use crate::state::Event;
    use mcp_proto::keys::Id;

    fn finished_state() -> SweepState {
        let spec = SweepSpec::parse(
            r#"
id = "t"
seeds = [0, 1]
[fixed]
data = "d.npz"
[grid]
"mcp.lambda1" = [0.1, 1.0, 10.0]
[[coupled.task]]
task = "drawer-open"
[[coupled.task]]
task = "lever-pull"
"#,
            "t.toml",
        )
        .unwrap();
        let created = Event::Created {
            sweep: spec.id.clone(),
            trials: spec.trials.iter().map(|t| t.to_spec(&spec.id)).collect(),
            max_attempts: 1,
            lease_ms: 1000,
        };
        let mut s = SweepState::from_created(&created).unwrap();
        let w = Id::new("w").unwrap();
        let ids: Vec<Id> = s.order.clone();
        for (i, tid) in ids.iter().enumerate() {
            let l = s.lease(&w, 0).unwrap();
            s.apply(&l).unwrap();
            let Event::Leased { lease_id, .. } = l else {
                panic!()
            };
            let ev = if i == ids.len() - 1 {
                Event::Failed {
                    trial: tid.clone(),
                    lease_id,
                    reason: "x".into(),
                }
            } else {
                // Score grows with the trial index: lambda1 = 10 on lever-pull is best.
                Event::Done {
                    trial: tid.clone(),
                    lease_id,
                    worker: w.clone(),
                    score: i as f64 / 20.0,
                    curve: vec![],
                }
            };
            s.apply(&ev).unwrap();
        }
        s
    }

    #[test]
    fn configurations_aggregate_over_seeds() {
        let s = finished_state();
        let r = per_config(&s);
        assert_eq!(r.len(), 6);
        assert_eq!(r[0].scores, vec![(0, 0.0), (1, 0.05)]);
        let (m, sd) = r[0].mean_std().unwrap();
        assert!((m - 0.025).abs() < 1e-12 && (sd - 0.025).abs() < 1e-12);
        assert_eq!((r[5].scores.len(), r[5].failed), (1, 1));
        let j = results_json(&r);
        assert_eq!(j.as_array().unwrap().len(), 6);
        let csv = trials_csv(&s);
        assert_eq!(csv.lines().count(), 1 + 12);
        assert!(csv.lines().last().unwrap().contains(",failed,"));
    }

    #[test]
    fn pivot_marks_the_best_two_and_refuses_ambiguous_cells() {
        let r = per_config(&finished_state());
        let md = pivot_markdown(&r, "task", "mcp.lambda1").unwrap();
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines[0], "| task \\ mcp.lambda1 | 0.1 | 1.0 | 10.0 |");
        assert_eq!(lines.len(), 4);
        // Row order follows the sweep; on each row the largest mean is bold, the next italic.
        let dr = lines
            .iter()
            .find(|l| l.starts_with("| drawer-open"))
            .unwrap();
        let lp = lines
            .iter()
            .find(|l| l.starts_with("| lever-pull"))
            .unwrap();
        assert!(
            dr.matches("**").count() == 2 && dr.matches('_').count() == 2,
            "{dr}"
        );
        assert!(lp.contains("**"), "{lp}");
        // Task is not constant across λ1 columns if we ignore it: ambiguous.
        assert!(
            pivot_markdown(&r, "data", "mcp.lambda1")
                .unwrap_err()
                .contains("several configurations")
        );
    }
}
