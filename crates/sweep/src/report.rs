//! Sweep results: per trial the score and curve, per configuration mean ± std over seeds,
//! and the paper's table layouts (a pivot of one field against another, e.g. tasks ×
//! algorithms for Table 2 or tasks × λ1 for Table 3, the best two of each row marked),
//! plus CSV and JSON exports.

use std::collections::{BTreeMap, BTreeSet};

use mcp_proto::msg::{ParamValue, ScoreBy};
use serde_json::json;

use crate::spec::value_text;
use crate::state::{Status, SweepState};

/// One configuration (the trials that differ only in their seed).
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigResult {
    pub params: BTreeMap<String, ParamValue>,
    /// (seed, score) of its finished trials: deterministic success (SPEC §5).
    pub scores: Vec<(u64, f64)>,
    /// The same trials' stochastic success, in the same order.
    pub stochastic_scores: Vec<f64>,
    /// The mixture of iterates' success of the trials that output one (`mcp.output =
    /// "mixture"`), in the same order.
    pub mixture_scores: Vec<f64>,
    /// (seed, curve) of its finished trials: (step, success rate) per evaluation.
    pub curves: Vec<(u64, Vec<(u64, f64)>)>,
    pub failed: usize,
    pub unfinished: usize,
    /// What its scores are: success rates (shown in %) or average total returns.
    pub score_by: ScoreBy,
    /// `Some(n)`: the budget layout read these scores off the curves of this configuration's
    /// n-step runs (their schedules do not read the step count, [`with_budget`]); they carry
    /// no stochastic or mixture scores. `None`: the configuration's own runs.
    pub read_off: Option<u64>,
}

impl ConfigResult {
    /// Mean and (population) standard deviation of the scores, as the paper reports them.
    pub fn mean_std(&self) -> Option<(f64, f64)> {
        mean_std(self.scores.iter().map(|s| s.1))
    }

    /// The same for the stochastic scores.
    pub fn stochastic_mean_std(&self) -> Option<(f64, f64)> {
        mean_std(self.stochastic_scores.iter().copied())
    }

    /// The same for the mixture scores (`None` when no trial outputs a mixture).
    pub fn mixture_mean_std(&self) -> Option<(f64, f64)> {
        mean_std(self.mixture_scores.iter().copied())
    }

    /// The mean curve over seeds, at the steps every finished trial evaluated.
    pub fn mean_curve(&self) -> Vec<(u64, f64)> {
        let Some((_, first)) = self.curves.first() else {
            return Vec::new();
        };
        first
            .iter()
            .filter_map(|&(step, _)| {
                let ys: Vec<f64> = self
                    .curves
                    .iter()
                    .filter_map(|(_, c)| c.iter().find(|p| p.0 == step).map(|p| p.1))
                    .collect();
                (ys.len() == self.curves.len())
                    .then(|| (step, ys.iter().sum::<f64>() / ys.len() as f64))
            })
            .collect()
    }

    /// This configuration as a run of `budget` steps, read off its longer runs' curves: per
    /// seed the mean of the last [`crate::SCORE_LAST`] evaluations up to `budget`, and the
    /// curve up to it. A seed counts only if its run evaluated at `budget` itself. Only for
    /// runs whose first `budget` steps are those of a `budget`-step run
    /// ([`mcp_learner::config::Algorithm::anneals_over_run`] false); `steps` is their own
    /// length.
    fn read_off_at(&self, budget: u64, steps: u64) -> ConfigResult {
        let mut scores = Vec::new();
        let mut curves = Vec::new();
        for (seed, curve) in &self.curves {
            let upto: Vec<(u64, f64)> = curve.iter().copied().filter(|p| p.0 <= budget).collect();
            if upto.last().is_some_and(|p| p.0 == budget) {
                let last: Vec<f64> = upto
                    .iter()
                    .rev()
                    .take(crate::SCORE_LAST)
                    .map(|p| p.1)
                    .collect();
                scores.push((*seed, last.iter().sum::<f64>() / last.len() as f64));
                curves.push((*seed, upto));
            }
        }
        ConfigResult {
            params: self.params.clone(),
            unfinished: self.unfinished + (self.scores.len() - scores.len()),
            scores,
            stochastic_scores: Vec::new(),
            mixture_scores: Vec::new(),
            curves,
            failed: self.failed,
            score_by: self.score_by,
            read_off: Some(steps),
        }
    }

    fn cell(&self) -> String {
        // Success rates in %, returns as they are.
        let k = match self.score_by {
            ScoreBy::Success => 100.0,
            ScoreBy::Return => 1.0,
        };
        match self.mean_std() {
            Some((m, s)) => format!("{:.1} ± {:.1}", k * m, k * s),
            None if self.failed > 0 => "failed".into(),
            None => "—".into(),
        }
    }
}

/// Mean and population standard deviation, `None` for no values.
fn mean_std(xs: impl Iterator<Item = f64> + Clone) -> Option<(f64, f64)> {
    let n = xs.clone().count() as f64;
    if n == 0.0 {
        return None;
    }
    let m = xs.clone().sum::<f64>() / n;
    let v = xs.map(|x| (x - m).powi(2)).sum::<f64>() / n;
    Some((m, v.sqrt()))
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
                    stochastic_scores: Vec::new(),
                    mixture_scores: Vec::new(),
                    curves: Vec::new(),
                    failed: 0,
                    unfinished: 0,
                    score_by: ScoreBy::Success,
                    read_off: None,
                });
                out.len() - 1
            }
        };
        let c = &mut out[idx];
        match &t.status {
            Status::Done { scores: s, .. } => {
                c.score_by = s.score_by;
                c.scores.push((t.spec.seed, s.score));
                c.stochastic_scores.push(s.stochastic_score);
                c.mixture_scores.extend(s.mixture_score);
                c.curves.push((t.spec.seed, s.curve.clone()));
            }
            Status::Failed { .. } => c.failed += 1,
            _ => c.unfinished += 1,
        }
    }
    out
}

fn text(p: &BTreeMap<String, ParamValue>, k: &str) -> String {
    p.get(k).map_or_else(|| "—".into(), value_text)
}

/// A table layout that does not fit the sweep's configurations.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    #[error("several configurations fall into the cell {row} × {col}; pick fields that vary alone")]
    SharedCell { row: String, col: String },
    #[error("more than two varying fields: see results.csv")]
    TooManyFields,
}

/// A markdown table with one row per value of `row_field` and one column per value of
/// `col_field`; each cell is mean ± std (%) over seeds. The best two cells of a row are
/// marked (**best**, _second_), reference algorithms ([`is_reference`]) left out. Every
/// other field must be the same across the table's cells, so that a cell is one
/// configuration.
pub fn pivot_markdown(
    results: &[ConfigResult],
    row_field: &str,
    col_field: &str,
) -> Result<String, LayoutError> {
    let rows: Vec<String> = ordered(results.iter().map(|c| text(&c.params, row_field)));
    let mut cols: Vec<String> = ordered(results.iter().map(|c| text(&c.params, col_field)));
    sort_numeric(&mut cols);
    let mut cells: BTreeMap<(String, String), &ConfigResult> = BTreeMap::new();
    for c in results {
        let key = (text(&c.params, row_field), text(&c.params, col_field));
        if cells.insert(key.clone(), c).is_some() {
            return Err(LayoutError::SharedCell {
                row: format!("{row_field}={}", key.0),
                col: format!("{col_field}={}", key.1),
            });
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
        // The best two of the compared methods; a reference column (Oracle) is not one.
        let mut ranked: Vec<f64> = cols
            .iter()
            .zip(&means)
            .filter(|(c, _)| !is_reference(col_field, c))
            .filter_map(|(_, m)| *m)
            .collect();
        ranked.sort_by(|a, b| b.total_cmp(a));
        let cells_md: Vec<String> = cols
            .iter()
            .zip(&means)
            .map(|(c, m)| {
                let cell = cells
                    .get(&(r.clone(), c.clone()))
                    .map_or_else(|| "—".into(), |x| x.cell());
                match m {
                    _ if is_reference(col_field, c) => cell,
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

/// Sorts values by number when every one is a number (λ columns), else leaves them be.
fn sort_numeric(values: &mut [String]) {
    if values.iter().all(|v| v.parse::<f64>().is_ok()) {
        values.sort_by(|a, b| {
            let (a, b) = (
                a.parse::<f64>().unwrap_or(0.0),
                b.parse::<f64>().unwrap_or(0.0),
            );
            a.total_cmp(&b)
        });
    }
}

/// The sensitivity layout of the paper's Table 3: for each varying field other than the
/// task, the configurations where every other varying field sits at its task's base value
/// (the value most of that task's configurations share), so that the field varies alone.
/// The base is per task because the paper's is: Table 3 varies λ1 around λ2 = 0.03 on
/// drawer-open and around 0.1 on sweep-into (each task's Table 7 λ). Returns (field, those
/// configurations) per field, in the order of `varying`.
pub fn sensitivity<'a>(
    results: &'a [ConfigResult],
    varying: &[String],
) -> Vec<(String, Vec<&'a ConfigResult>)> {
    // A field the task determines (its dataset, coupled to it) belongs to the row, not to
    // the swept fields: Table 11 sweeps λb on two tasks, each with its own data.
    let task_of = |c: &ConfigResult| text(&c.params, "task");
    let of_task = |f: &String| {
        results.iter().all(|a| {
            results
                .iter()
                .all(|b| task_of(a) != task_of(b) || text(&a.params, f) == text(&b.params, f))
        })
    };
    let fields: Vec<&String> = varying
        .iter()
        .filter(|f| *f != "task" && !of_task(f))
        .collect();
    let base: BTreeMap<(String, &String), String> = ordered(results.iter().map(task_of))
        .into_iter()
        .flat_map(|task| fields.iter().map(move |f| (task.clone(), *f)))
        .map(|(task, f)| {
            let vals: Vec<String> = results
                .iter()
                .filter(|c| task_of(c) == task)
                .map(|c| text(&c.params, f))
                .collect();
            let order = ordered(vals.iter().cloned());
            let modal = order
                .iter()
                .max_by_key(|v| {
                    // Most frequent; the first seen wins a tie (max_by_key keeps the last max).
                    let n = vals.iter().filter(|x| x == v).count();
                    (n, std::cmp::Reverse(order.iter().position(|o| o == *v)))
                })
                .cloned()
                .unwrap_or_default();
            ((task, f), modal)
        })
        .collect();
    fields
        .iter()
        .map(|f| {
            let alone = results
                .iter()
                .filter(|c| {
                    fields
                        .iter()
                        .all(|g| g == f || text(&c.params, g) == base[&(task_of(c), *g)])
                })
                .collect();
            ((*f).clone(), alone)
        })
        .collect()
}

/// Table 3 as markdown: one table per varying field (tasks × its values, the best two of a
/// row marked), each cell the configuration where only that field differs from the base.
pub fn sensitivity_markdown(
    results: &[ConfigResult],
    varying: &[String],
) -> Result<String, LayoutError> {
    let mut md = String::new();
    for (field, configs) in sensitivity(results, varying) {
        let owned: Vec<ConfigResult> = configs.into_iter().cloned().collect();
        md.push_str(&pivot_markdown(&owned, "task", &field)?);
        md.push('\n');
    }
    Ok(md)
}

/// Table 3 as JSON: one entry per (task, field, value) with its mean, std and seeds, plus
/// the settings every trial shares (`fixed`).
pub fn sensitivity_json(results: &[ConfigResult], varying: &[String]) -> serde_json::Value {
    let mut entries = Vec::new();
    for (field, configs) in sensitivity(results, varying) {
        let mut configs = configs;
        configs.sort_by(|a, b| {
            let num = |c: &ConfigResult| text(&c.params, &field).parse::<f64>().unwrap_or(f64::NAN);
            num(a).total_cmp(&num(b))
        });
        for c in configs {
            let mut e = scores_entry(c);
            e.insert("task".into(), json!(text(&c.params, "task")));
            e.insert("param".into(), json!(field));
            e.insert("value".into(), json!(c.params.get(&field).map(param_json)));
            entries.push(serde_json::Value::Object(e));
        }
    }
    json!({ "fixed": fixed_params(results), "entries": entries })
}

/// A configuration's mean, std, seeds, scores (deterministic; `stochastic_*` beside them) and
/// failed / unfinished counts.
fn scores_entry(c: &ConfigResult) -> serde_json::Map<String, serde_json::Value> {
    let split = |ms: Option<(f64, f64)>| ms.map_or((None, None), |(m, s)| (Some(m), Some(s)));
    let (mean, std) = split(c.mean_std());
    let (s_mean, s_std) = split(c.stochastic_mean_std());
    let mut e = serde_json::Map::new();
    e.insert("mean".into(), json!(mean));
    e.insert("std".into(), json!(std));
    e.insert("stochastic_mean".into(), json!(s_mean));
    e.insert("stochastic_std".into(), json!(s_std));
    e.insert("stochastic_scores".into(), json!(c.stochastic_scores));
    if c.score_by == ScoreBy::Return {
        // Success-scored entries stay as they were; these say their figures are returns.
        e.insert("score_by".into(), json!("return"));
    }
    if let Some((m, s)) = c.mixture_mean_std() {
        e.insert("mixture_mean".into(), json!(m));
        e.insert("mixture_std".into(), json!(s));
        e.insert("mixture_scores".into(), json!(c.mixture_scores));
    }
    e.insert(
        "seeds".into(),
        json!(c.scores.iter().map(|s| s.0).collect::<Vec<_>>()),
    );
    e.insert(
        "scores".into(),
        json!(c.scores.iter().map(|s| s.1).collect::<Vec<_>>()),
    );
    e.insert("failed".into(), json!(c.failed));
    e.insert("unfinished".into(), json!(c.unfinished));
    if let Some(n) = c.read_off {
        e.insert("read_off_steps".into(), json!(n));
    }
    e
}

fn param_json(v: &ParamValue) -> serde_json::Value {
    match v {
        ParamValue::Bool(b) => json!(b),
        ParamValue::Int(i) => json!(i),
        ParamValue::Float(f) => json!(f),
        ParamValue::Str(s) => json!(s),
    }
}

/// The parameters every configuration shares, with their values.
pub fn fixed_params(results: &[ConfigResult]) -> BTreeMap<String, serde_json::Value> {
    let Some(first) = results.first() else {
        return BTreeMap::new();
    };
    first
        .params
        .iter()
        .filter(|(k, v)| results.iter().all(|c| c.params.get(*k) == Some(*v)))
        .map(|(k, v)| (k.clone(), param_json(v)))
        .collect()
}

/// The fields of a comparison's row label: the varying fields other than `col`, `data` (a
/// task's dataset is coupled to it) and a [`STEP_KEYS`] field that is a budget of the
/// column — one value per `col` value across `results`, as in Table 2, where each algorithm
/// has its own budget, which the caption and `steps` give. A step key that varies within a
/// column (a budget sweep) stays a row field. The task first, as the paper writes its rows.
fn row_fields<'a>(results: &[ConfigResult], varying: &'a [String], col: &str) -> Vec<&'a String> {
    let per_column = |f: &str| {
        let mut seen: BTreeMap<String, Option<&ParamValue>> = BTreeMap::new();
        results.iter().all(|c| {
            let v = c.params.get(f);
            *seen.entry(text(&c.params, col)).or_insert(v) == v
        })
    };
    let mut fields: Vec<&String> = varying
        .iter()
        .filter(|f| *f != col && *f != "data")
        .filter(|f| !(STEP_KEYS.contains(&f.as_str()) && per_column(f)))
        .collect();
    fields.sort_by_key(|f| *f != "task");
    fields
}

/// `configs` in the paper's row order (Table 2): grouped by the numeric row fields, smallest
/// first (all tasks at 500 preferences, then all at 1000), each group's tasks in first-seen
/// order (the spec's). A field whose values are not all numbers keeps its first-seen order.
/// Within a row the `col` values (algorithms) keep their first-seen order in `configs`, so
/// that the table's columns do not depend on which row comes first.
fn in_row_order(
    mut configs: Vec<ConfigResult>,
    fields: &[&String],
    col: &str,
) -> Vec<ConfigResult> {
    let col = col.to_string();
    let mut keyed: Vec<&String> = fields.iter().copied().filter(|f| *f != "task").collect();
    keyed.extend(fields.iter().copied().filter(|f| *f == "task"));
    keyed.push(&col);
    let orders: Vec<Vec<String>> = keyed
        .iter()
        .map(|f| {
            let mut values = ordered(configs.iter().map(|c| text(&c.params, f)));
            if **f != col {
                sort_numeric(&mut values);
            }
            values
        })
        .collect();
    let key = |c: &ConfigResult| -> Vec<usize> {
        keyed
            .iter()
            .zip(&orders)
            .map(|(f, order)| {
                let v = text(&c.params, f);
                order.iter().position(|o| *o == v).unwrap_or(usize::MAX)
            })
            .collect()
    };
    configs.sort_by_cached_key(key);
    configs
}

/// The label of a configuration's row in a comparison: the values of its [`row_fields`],
/// e.g. `drawer-open-500`.
fn row_label(c: &ConfigResult, fields: &[&String]) -> String {
    let parts: Vec<String> = fields.iter().map(|f| text(&c.params, f)).collect();
    if parts.is_empty() {
        "all".into()
    } else {
        parts.join("-")
    }
}

/// Table 2's layout: one column per value of `col` (the algorithms), one row per
/// combination of the other varying fields (task and preference count), best two marked.
pub fn comparison_markdown(
    results: &[ConfigResult],
    varying: &[String],
    col: &str,
) -> Result<String, LayoutError> {
    let fields = row_fields(results, varying, col);
    let rows: Vec<ConfigResult> = in_row_order(share_preference_free(results), &fields, col)
        .into_iter()
        .map(|mut c| {
            let label = row_label(&c, &fields);
            c.params.remove(SHARED_FROM);
            c.params.insert("setting".into(), ParamValue::Str(label));
            c
        })
        .collect();
    let mut md = pivot_markdown(&rows, "setting", col)?;
    let cells: Vec<(String, String, String, f64)> = rows
        .iter()
        .filter_map(|c| {
            let mean = c.mean_std()?.0;
            // Ranked within a row of this table (task-preferences in Table 2).
            let row = text(&c.params, "setting");
            let group = c
                .params
                .get("preferences")
                .map_or(String::new(), value_text);
            Some((row, group, text(&c.params, col), mean))
        })
        .collect();
    let ranks = average_ranks(&cells);
    let mut cols = ordered(rows.iter().map(|c| text(&c.params, col)));
    sort_numeric(&mut cols);
    if ranks["rows_ranked"].as_u64().unwrap_or(0) > 0
        && let Some(groups) = ranks.as_object()
    {
        // Per preference count, smallest first, as the paper's rows; then over all of them.
        let mut group_names: Vec<String> = groups
            .keys()
            .filter(|g| !["rows_ranked", "all", ""].contains(&g.as_str()))
            .cloned()
            .collect();
        sort_numeric(&mut group_names);
        group_names.extend(groups.contains_key("all").then(|| "all".to_string()));
        for (g, avg) in group_names.iter().map(|g| (g, &groups[g])) {
            let label = match g.as_str() {
                "all" => "average rank".to_string(),
                g => format!("average rank ({g})"),
            };
            let cells: Vec<String> = cols
                .iter()
                .map(|c| avg[c].as_f64().map_or("—".into(), |r| format!("{r:.2}")))
                .collect();
            md.push_str(&format!("| {label} | {} |\n", cells.join(" | ")));
        }
    }
    Ok(md)
}

/// Table 2 as JSON: one entry per configuration with its row's fields (task, preferences,
/// …), the `col` value, mean, std and seeds; plus the settings every trial shares.
pub fn comparison_json(results: &[ConfigResult], varying: &[String]) -> serde_json::Value {
    let entries: Vec<serde_json::Value> = share_preference_free(results)
        .iter()
        .map(|c| {
            let mut e = scores_entry(c);
            for f in varying.iter().filter(|f| *f != "data") {
                e.insert(f.clone(), c.params.get(f).map_or(json!(null), param_json));
            }
            if let Some(from) = c.params.get(SHARED_FROM) {
                e.insert(SHARED_FROM.into(), param_json(from));
            }
            serde_json::Value::Object(e)
        })
        .collect();
    json!({ "fixed": fixed_params(results), "entries": entries })
}

/// The fields of a [`comparison_json`] entry that hold its result, not its configuration:
/// all that [`scores_entry`] writes, where it was shared from, and when it was measured.
const RESULT_FIELDS: &[&str] = &[
    SHARED_FROM,
    "mean",
    "std",
    "stochastic_mean",
    "stochastic_std",
    "stochastic_scores",
    "score_by",
    "mixture_mean",
    "mixture_std",
    "mixture_scores",
    "seeds",
    "scores",
    "failed",
    "unfinished",
    "read_off_steps",
    "measured",
];

/// The configuration an entry of [`comparison_json`] is the result of (task, preferences,
/// algorithm, …).
fn entry_key(e: &serde_json::Value) -> BTreeMap<String, String> {
    e.as_object()
        .into_iter()
        .flatten()
        .filter(|(k, _)| !RESULT_FIELDS.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.to_string()))
        .collect()
}

/// Adds to `new` (a [`comparison_json`] of a part of a sweep, run with `--only`) the entries
/// of `old` (the same table written earlier) for configurations `new` has none of, so that
/// a table whose rows were measured on different days is one file. Entries of `new` replace
/// those of `old` with the same configuration. A carried entry keeps its `measured` date
/// (null when the earlier file did not record one), and so does a replacing entry whose
/// seeds and scores are the old one's (the same trials, re-derived from their journal).
/// Returns how many were carried.
pub fn merge_comparison(new: &mut serde_json::Value, old: &serde_json::Value) -> usize {
    let same_trials = |a: &serde_json::Value, b: &serde_json::Value| {
        ["seeds", "scores", "stochastic_scores"]
            .iter()
            .all(|k| a.get(k) == b.get(k))
    };
    for e in new["entries"].as_array_mut().into_iter().flatten() {
        let key = entry_key(e);
        let earlier = old["entries"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|o| entry_key(o) == key && same_trials(o, e))
            .and_then(|o| o.get("measured"))
            .filter(|m| !m.is_null())
            .cloned();
        if let Some(m) = earlier {
            e["measured"] = m;
        }
    }
    let have: BTreeSet<BTreeMap<String, String>> = new["entries"]
        .as_array()
        .into_iter()
        .flatten()
        .map(entry_key)
        .collect();
    let carried: Vec<serde_json::Value> = old["entries"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|e| !have.contains(&entry_key(e)))
        .map(|e| {
            let mut e = e.clone();
            if e.get("measured").is_none() {
                e["measured"] = serde_json::Value::Null;
            }
            e
        })
        .collect();
    let n = carried.len();
    if let Some(entries) = new["entries"].as_array_mut() {
        entries.extend(carried);
    }
    // What every trial of the merged table shares: what both parts fixed to the same value
    // (the part's `task` is not fixed across the whole table).
    if let Some(fixed) = new["fixed"].as_object_mut() {
        fixed.retain(|k, v| old["fixed"].get(k) == Some(v));
    }
    n
}

/// One algorithm's series of a line layout: its name and (x, mean, std) per point.
pub type Line = (String, Vec<(f64, f64, f64)>);

/// Figures 1a and 2b: for each task, one series per algorithm of (x, mean, std) over the
/// values of the numeric field `x` (`preferences`, `flip`), sorted by x. Configurations
/// without a finished seed are left out of their series.
pub fn line_series(results: &[ConfigResult], x: &str) -> Vec<(String, Vec<Line>)> {
    let tasks = ordered(results.iter().map(|c| text(&c.params, "task")));
    tasks
        .into_iter()
        .map(|task| {
            let here: Vec<&ConfigResult> = results
                .iter()
                .filter(|c| text(&c.params, "task") == task)
                .collect();
            let algs = ordered(here.iter().map(|c| text(&c.params, "algorithm")));
            let series = algs
                .into_iter()
                .map(|alg| {
                    let mut pts: Vec<(f64, f64, f64)> = here
                        .iter()
                        .filter(|c| text(&c.params, "algorithm") == alg)
                        .filter_map(|c| {
                            let xv = text(&c.params, x).parse::<f64>().ok()?;
                            let (m, sd) = c.mean_std()?;
                            Some((xv, m, sd))
                        })
                        .collect();
                    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                    (alg, pts)
                })
                .collect();
            (task, series)
        })
        .collect()
}

/// Figures 1a and 2b as JSON: one entry per (task, algorithm, `x` value) with its mean, std,
/// seeds and scores, plus the settings every trial shares and the field on the x axis.
pub fn lines_json(results: &[ConfigResult], x: &str) -> serde_json::Value {
    let mut entries = Vec::new();
    for c in results {
        let mut e = scores_entry(c);
        for f in ["task", "algorithm"] {
            e.insert(f.into(), json!(text(&c.params, f)));
        }
        e.insert(x.into(), c.params.get(x).map_or(json!(null), param_json));
        entries.push(serde_json::Value::Object(e));
    }
    entries.sort_by(|a, b| {
        let key = |e: &serde_json::Value| {
            (
                e["task"].to_string(),
                e["algorithm"].to_string(),
                e[x].as_f64().unwrap_or(f64::NAN),
            )
        };
        let (ka, kb) = (key(a), key(b));
        (ka.0, ka.1).cmp(&(kb.0, kb.1)).then(ka.2.total_cmp(&kb.2))
    });
    json!({ "fixed": fixed_params(results), "x": x, "entries": entries })
}

/// The gradient steps of each algorithm's trials, as their learner configs resolve them
/// (`mcp.steps` for MCP and its variants, `iql.steps` for the baselines, the defaults where
/// a sweep sets neither), keyed by the algorithm the sweep names (`mcp-no-e1` stays itself):
/// the distinct counts, ascending — one unless the sweep is a budget sweep.
pub fn steps_per_algorithm(state: &SweepState) -> BTreeMap<String, Vec<u64>> {
    let mut per: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for t in state.trials.values() {
        let Some((alg, n, _)) = resolved_steps(&t.spec.params, t.spec.seed) else {
            continue;
        };
        let seen = per.entry(alg).or_default();
        if !seen.contains(&n) {
            seen.push(n);
            seen.sort_unstable();
        }
    }
    per
}

/// A trial's algorithm (as the sweep names it; MCP when it names none), the gradient steps
/// its resolved learner config runs, and whether a schedule of that config reads them
/// ([`mcp_learner::config::Algorithm::anneals_over_run`]); `None` for params that do not
/// resolve.
fn resolved_steps(params: &BTreeMap<String, ParamValue>, seed: u64) -> Option<(String, u64, bool)> {
    let cfg = crate::spec::learner_config(params, seed).ok()?;
    let alg = match params.get("algorithm") {
        Some(ParamValue::Str(a)) => a.clone(),
        _ => cfg.algorithm.name().to_owned(),
    };
    let a = cfg.algorithm;
    Some((alg, a.steps(&cfg), a.anneals_over_run(&cfg)))
}

/// [`steps_per_algorithm`] as the results files' `steps`: per algorithm one number, or the
/// list when its trials ran several.
pub fn steps_json(state: &SweepState) -> serde_json::Value {
    steps_per_algorithm(state)
        .into_iter()
        .map(|(alg, v)| {
            let value = if v.len() == 1 { json!(v[0]) } else { json!(v) };
            (alg, value)
        })
        .collect::<serde_json::Map<_, _>>()
        .into()
}

/// The budget line of a table's caption: each algorithm's gradient steps and the seeds, e.g.
/// "Budget: mcp 20000, mr 10000 gradient steps; 3 seeds."
pub fn budget_caption(state: &SweepState) -> String {
    let steps: Vec<String> = steps_per_algorithm(state)
        .into_iter()
        .map(|(alg, v)| {
            let n: Vec<String> = v.iter().map(u64::to_string).collect();
            format!("{alg} {}", n.join("/"))
        })
        .collect();
    let seeds: BTreeSet<u64> = state.trials.values().map(|t| t.spec.seed).collect();
    format!(
        "Budget: {} gradient steps; {} seed{}.",
        steps.join(", "),
        seeds.len(),
        if seeds.len() == 1 { "" } else { "s" }
    )
}

/// The config keys a run's gradient-step count is read from: `mcp.steps` by MCP and its
/// variants, `iql.steps` by the baselines ([`crate::spec::learner_config`] decides which).
pub const STEP_KEYS: [&str; 2] = ["mcp.steps", "iql.steps"];

/// The x field of the budget layout: each configuration's own gradient-step count, whichever
/// config key its algorithm reads it from (`mcp.steps` for MCP and its variants, `iql.steps`
/// for the baselines; [`crate::spec::learner_config`] decides).
pub const BUDGET_X: &str = "steps";

/// The results with each configuration's step count as the field [`BUDGET_X`] and the two
/// step keys removed, so that a budget sweep's configurations of one task and algorithm
/// differ only in [`BUDGET_X`] and [`line_series`] can draw score against budget.
///
/// A configuration whose schedules do not read the step count (DPPO, APPO:
/// [`mcp_learner::config::Algorithm::anneals_over_run`]) also stands for every smaller budget
/// of the sweep it has no runs of its own at: its runs' first n steps are an n-step run's, so
/// those points are read off their curves ([`ConfigResult::read_off`]). A budget sweep runs
/// such algorithms at its largest budget only.
pub fn with_budget(results: &[ConfigResult]) -> Vec<ConfigResult> {
    let own: Vec<(ConfigResult, Option<(u64, bool)>)> = results
        .iter()
        .map(|c| {
            let mut c = c.clone();
            let resolved = resolved_steps(&c.params, 0).map(|(_, n, anneals)| (n, anneals));
            for k in STEP_KEYS {
                c.params.remove(k);
            }
            if let Some((n, _)) = resolved {
                c.params.insert(BUDGET_X.into(), ParamValue::Int(n as i64));
            }
            (c, resolved)
        })
        .collect();
    let budgets: BTreeSet<u64> = own.iter().filter_map(|(_, r)| r.map(|r| r.0)).collect();
    let mut out: Vec<ConfigResult> = own.iter().map(|(c, _)| c.clone()).collect();
    for (c, resolved) in &own {
        let Some((steps, false)) = *resolved else {
            continue;
        };
        for &b in budgets.range(..steps) {
            let mut params = c.params.clone();
            params.insert(BUDGET_X.into(), ParamValue::Int(b as i64));
            if out.iter().any(|o| o.params == params) {
                continue; // it ran at b: its own runs stand
            }
            let mut shorter = c.read_off_at(b, steps);
            shorter.params = params;
            out.push(shorter);
        }
    }
    out
}

/// Where a score-against-budget series has flattened: the smallest budget whose mean score
/// every larger budget of the series stays within `tolerance` of. A budget counts only when
/// at least one larger budget confirms it, so the largest never does: `None` means the
/// series is still moving by more than `tolerance` at its last step (or has one point).
/// `points` are (budget, mean, std), sorted by budget, as [`line_series`] gives them.
pub fn flattened_at(points: &[(f64, f64, f64)], tolerance: f64) -> Option<f64> {
    (0..points.len().saturating_sub(1))
        .find(|&i| {
            points[i + 1..]
                .iter()
                .all(|p| (p.1 - points[i].1).abs() <= tolerance)
        })
        .map(|i| points[i].0)
}

/// Where a score-against-budget series stops paying for more steps, allowing for the seeds'
/// spread: the smallest budget that no larger budget of the series beats by more than
/// `tolerance` plus one standard error of the difference of the two means. One-sided (a larger
/// budget that scores lower is no reason to run longer) and noise-aware (with 3 seeds whose
/// spread exceeds `tolerance`, [`flattened_at`] can confirm no budget). As there, a budget
/// counts only when a larger one confirms it. `points` are (budget, mean, population std,
/// seeds), sorted by budget; the standard error of a mean is the sample std over √n, i.e.
/// std/√(n−1), and 0 for a single seed.
pub fn no_gain_after(points: &[(f64, f64, f64, usize)], tolerance: f64) -> Option<f64> {
    let var_of_mean = |std: f64, n: usize| {
        if n > 1 {
            std * std / (n - 1) as f64
        } else {
            0.0
        }
    };
    (0..points.len().saturating_sub(1))
        .find(|&i| {
            let (_, m, s, n) = points[i];
            points[i + 1..].iter().all(|&(_, mj, sj, nj)| {
                mj - m <= tolerance + (var_of_mean(s, n) + var_of_mean(sj, nj)).sqrt()
            })
        })
        .map(|i| points[i].0)
}

/// A budget by each rule: ([`flattened_at`], [`no_gain_after`]); `None` where it found none.
type BudgetPair = (Option<f64>, Option<f64>);

/// The budget layout as JSON: per task and algorithm, the score (mean ± std over seeds,
/// deterministic) at each budget the sweep ran and where that series flattened
/// ([`flattened_at`]); per algorithm, the budget that is flat on every task
/// (`budget`: the largest of the tasks' `flattened_at`, `null` when any task's series is
/// still moving); beside each, the same by [`no_gain_after`] (`no_gain_after`,
/// `budgets_no_gain`), and per family ([`mcp_learner::config::Algorithm::family`]) the
/// largest of its members' by both rules (`families`), whose `no_gain` the Table 2 sweep
/// gives every member. `results` is
/// [`with_budget`]'s view of the configurations (the one the budget plots draw too).
pub fn budget_json(
    results: &[ConfigResult],
    tolerance: f64,
) -> Result<serde_json::Value, LayoutError> {
    // A series is one task and algorithm against steps: anything else that varies would put
    // two configurations on one point.
    for (i, a) in results.iter().enumerate() {
        let key = |c: &ConfigResult| ["task", "algorithm", BUDGET_X].map(|f| text(&c.params, f));
        if results[..i].iter().any(|b| key(b) == key(a)) {
            let [task, alg, steps] = key(a);
            return Err(LayoutError::SharedCell {
                row: format!("{task} {alg}"),
                col: format!("{steps} steps"),
            });
        }
    }
    let mut tasks = serde_json::Map::new();
    // Per algorithm, each task's (flattened_at, no_gain_after).
    let mut per_alg: BTreeMap<String, Vec<BudgetPair>> = BTreeMap::new();
    for (task, series) in line_series(results, BUDGET_X) {
        let mut algs = serde_json::Map::new();
        for (alg, points) in series {
            // The configuration behind a point: its seeds, and whether it was read off a
            // longer run (`read_off_steps`).
            let config_at = |x: f64| {
                results.iter().find(|c| {
                    text(&c.params, "task") == task
                        && text(&c.params, "algorithm") == alg
                        && text(&c.params, BUDGET_X).parse::<f64>().ok() == Some(x)
                })
            };
            let seeded: Vec<(f64, f64, f64, usize)> = points
                .iter()
                .map(|&(x, m, s)| (x, m, s, config_at(x).map_or(0, |c| c.scores.len())))
                .collect();
            let flat = flattened_at(&points, tolerance);
            let no_gain = no_gain_after(&seeded, tolerance);
            if !points.is_empty() {
                // An algorithm with no finished trial yet says nothing about its budget.
                per_alg
                    .entry(alg.clone())
                    .or_default()
                    .push((flat, no_gain));
            }
            let pts: Vec<serde_json::Value> = seeded
                .iter()
                .map(|&(x, m, s, n)| {
                    let read_off = config_at(x).and_then(|c| c.read_off);
                    json!({ BUDGET_X: x, "mean": m, "std": s, "seeds": n, "read_off_steps": read_off })
                })
                .collect();
            algs.insert(
                alg,
                json!({ "points": pts, "flattened_at": flat, "no_gain_after": no_gain }),
            );
        }
        tasks.insert(task, serde_json::Value::Object(algs));
    }
    // The largest of some flattening points; `None` when any is `None` (still moving).
    let largest = |flats: Vec<Option<f64>>| -> Option<f64> {
        let all: Option<Vec<f64>> = flats.into_iter().collect();
        all.map(|v| v.into_iter().fold(0.0, f64::max))
    };
    // Per algorithm: (budget by flattened_at, budget by no_gain_after), each over the tasks.
    let per_alg: BTreeMap<String, BudgetPair> = per_alg
        .into_iter()
        .map(|(alg, v)| {
            let (flat, no_gain): (Vec<_>, Vec<_>) = v.into_iter().unzip();
            (alg, (largest(flat), largest(no_gain)))
        })
        .collect();
    let budgets: serde_json::Map<String, serde_json::Value> = per_alg
        .iter()
        .map(|(alg, b)| (alg.clone(), json!(b.0)))
        .collect();
    let budgets_no_gain: serde_json::Map<String, serde_json::Value> = per_alg
        .iter()
        .map(|(alg, b)| (alg.clone(), json!(b.1)))
        .collect();
    // Table 2 gives one budget per family (`Algorithm::family`): the largest of its members'
    // that this sweep ran, so a member flat early still gets the budget its family needs.
    let mut per_family: BTreeMap<&'static str, Vec<&String>> = BTreeMap::new();
    for alg in per_alg.keys() {
        // The name is a preset's (`mcp-no-e1` is MCP's family); the task does not matter.
        let family = mcp_learner::config::LearnerConfig::resolve("", Some(alg), None, &[])
            .map_or("unknown", |cfg| cfg.algorithm.family());
        per_family.entry(family).or_default().push(alg);
    }
    let families: serde_json::Map<String, serde_json::Value> = per_family
        .into_iter()
        .map(|(family, algs)| {
            let b = largest(algs.iter().map(|a| per_alg[*a].0).collect());
            let no_gain = largest(algs.iter().map(|a| per_alg[*a].1).collect());
            (
                family.to_owned(),
                json!({ "budget": b, "no_gain": no_gain, "from": algs }),
            )
        })
        .collect();
    // The line layout's `fixed`, `x` and `entries`, plus the budget's own fields.
    let mut j = lines_json(results, BUDGET_X);
    j["tolerance"] = json!(tolerance);
    j["rule"] = json!(format!(
        "flattened_at: the smallest budget whose mean deterministic success every larger budget stays within {tolerance} of; budget: per algorithm the largest flattened_at over the tasks (null: still moving on some task); no_gain_after: the smallest budget no larger budget beats by more than {tolerance} plus one standard error of the difference of the means (std/sqrt(seeds-1) each); budgets_no_gain: per algorithm the largest no_gain_after over the tasks; families: per family the largest budget and no_gain of the members the sweep ran (from); Table 2 gives every member its family's no_gain (chosen before the drawer-open, MCP, DPPO and APPO rows had run: with 3 seeds whose spread exceeds the tolerance, flattened_at confirms almost nothing); read_off_steps: the point's scores are the mean of the last {n} evaluations up to its budget on the curves of runs that long, whose schedules do not read their step count (deterministic only)",
        n = crate::SCORE_LAST
    ));
    j["tasks"] = serde_json::Value::Object(tasks);
    j["budgets"] = serde_json::Value::Object(budgets);
    j["budgets_no_gain"] = serde_json::Value::Object(budgets_no_gain);
    j["families"] = serde_json::Value::Object(families);
    Ok(j)
}

/// The §5 variants side by side: per task, per algorithm (`-` written `_`: `mcp`, `mcp_knr`,
/// `mcp_factored`), the last iterate's score (`last`, deterministic, with `stochastic` beside
/// it) and the mixture of iterates' (`mixture`, `null` for runs that output their last
/// iterate), each mean ± std over seeds with the per-seed scores.
pub fn variants_json(results: &[ConfigResult]) -> serde_json::Value {
    let ms = |v: Option<(f64, f64)>, scores: Vec<f64>| {
        v.map_or(
            json!(null),
            |(m, s)| json!({ "mean": m, "std": s, "scores": scores }),
        )
    };
    let mut tasks = serde_json::Map::new();
    for c in results {
        let task = text(&c.params, "task");
        let alg = text(&c.params, "algorithm").replace('-', "_");
        let entry = json!({
            "seeds": c.scores.iter().map(|s| s.0).collect::<Vec<_>>(),
            "last": ms(c.mean_std(), c.scores.iter().map(|s| s.1).collect()),
            "stochastic": ms(c.stochastic_mean_std(), c.stochastic_scores.clone()),
            "mixture": ms(c.mixture_mean_std(), c.mixture_scores.clone()),
            "failed": c.failed,
            "unfinished": c.unfinished,
        });
        if let Some(algorithms) = tasks
            .entry(task)
            .or_insert_with(|| json!({}))
            .as_object_mut()
        {
            algorithms.insert(alg, entry);
        }
    }
    json!({ "fixed": fixed_params(results), "tasks": tasks })
}

/// Algorithms whose result does not depend on the preference count (Oracle sees the true
/// rewards, BC no labels at all): a Table 2 sweep runs them at one count, and the table
/// shows that result in every preference row ([`share_preference_free`]).
pub const PREFERENCE_FREE: &[&str] = &["oracle", "bc"];

/// Whether the `field = value` column of a table is a reference, not a compared method: the
/// [`PREFERENCE_FREE`] algorithms. As in the paper's Table 2, a reference is shown in every
/// row but neither marked best two nor ranked ("—" in the average-rank rows).
pub fn is_reference(field: &str, value: &str) -> bool {
    field == "algorithm" && PREFERENCE_FREE.contains(&value)
}

/// Copies each [`PREFERENCE_FREE`] configuration into every `preferences` row of the table
/// that has none of its own for that algorithm (same other fields), so that a sweep can run
/// Oracle once per task and seed and still fill both of Table 2's rows. The copies keep
/// their scores and say where they come from (`shared_from` in the JSON).
pub fn share_preference_free(results: &[ConfigResult]) -> Vec<ConfigResult> {
    const PREFS: &str = "preferences";
    let counts = ordered(
        results
            .iter()
            .filter_map(|c| c.params.get(PREFS).map(value_text)),
    );
    let mut out = results.to_vec();
    for c in results {
        let alg = text(&c.params, "algorithm");
        let Some(own) = c.params.get(PREFS) else {
            continue;
        };
        if !PREFERENCE_FREE.contains(&alg.as_str()) {
            continue;
        }
        for n in &counts {
            let mut params = c.params.clone();
            let value = results
                .iter()
                .find_map(|r| r.params.get(PREFS).filter(|v| value_text(v) == *n))
                .cloned()
                .unwrap_or_else(|| own.clone());
            params.insert(PREFS.into(), value);
            if out.iter().any(|r| r.params == params) {
                continue;
            }
            let mut copy = c.clone();
            copy.params = params;
            copy.params.insert(SHARED_FROM.into(), own.clone());
            out.push(copy);
        }
    }
    out
}

/// The parameter a [`share_preference_free`] copy carries: the preference count it ran at.
const SHARED_FROM: &str = "shared_from";

/// The paper's average rank: within each row (one `(row, group)` pair, e.g. a task at one
/// preference count), the `col` values (algorithms) are ranked by mean, best 1, ties sharing
/// the mean of their places; a row counts only when every column of the table has a mean
/// in it. Reference algorithms ([`is_reference`]: Oracle) are not ranked. Returns per group
/// and `"all"` the mean rank of each column, and how many rows were ranked: none when fewer
/// than two columns are compared (one algorithm's sweep ranks nothing).
pub fn average_ranks(cells: &[(String, String, String, f64)]) -> serde_json::Value {
    let cells: Vec<&(String, String, String, f64)> = cells
        .iter()
        .filter(|c| !is_reference("algorithm", &c.2))
        .collect();
    let cells = cells.as_slice();
    let cols = ordered(cells.iter().map(|c| c.2.clone()));
    if cols.len() < 2 {
        return json!({ "rows_ranked": 0 });
    }
    let rows = ordered(cells.iter().map(|c| format!("{}\u{1f}{}", c.0, c.1)));
    let mut by_group: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    let mut ranked_rows = 0;
    for row in &rows {
        let (r, g) = row.split_once('\u{1f}').unwrap_or((row, ""));
        let means: Vec<(String, f64)> = cols
            .iter()
            .filter_map(|col| {
                cells
                    .iter()
                    .find(|c| c.0 == r && c.1 == g && c.2 == *col)
                    .map(|c| (col.clone(), c.3))
            })
            .collect();
        if means.len() < cols.len() {
            continue;
        }
        ranked_rows += 1;
        for (col, m) in &means {
            let better = means.iter().filter(|x| x.1 > *m).count() as f64;
            let equal = means.iter().filter(|x| x.1 == *m).count() as f64;
            let rank = better + (equal + 1.0) / 2.0;
            for key in [g.to_string(), "all".to_string()] {
                by_group
                    .entry(key)
                    .or_default()
                    .entry(col.clone())
                    .or_default()
                    .push(rank);
            }
        }
    }
    let mut out: serde_json::Map<String, serde_json::Value> = by_group
        .into_iter()
        .map(|(g, cols)| {
            let avg: serde_json::Map<String, serde_json::Value> = cols
                .into_iter()
                .map(|(c, r)| (c, json!(r.iter().sum::<f64>() / r.len() as f64)))
                .collect();
            (g, serde_json::Value::Object(avg))
        })
        .collect();
    out.insert("rows_ranked".into(), json!(ranked_rows));
    serde_json::Value::Object(out)
}

/// A field of a [`comparison_json`] entry; a field the entry does not vary over is read from
/// the file's `fixed` settings (a part that ran one task has no `task` in its entries).
fn entry_value<'a>(
    j: &'a serde_json::Value,
    e: &'a serde_json::Value,
    k: &str,
) -> &'a serde_json::Value {
    match &e[k] {
        serde_json::Value::Null => &j["fixed"][k],
        v => v,
    }
}

/// [`entry_value`] as text, `""` when absent.
fn entry_text(j: &serde_json::Value, e: &serde_json::Value, k: &str) -> String {
    match entry_value(j, e, k) {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Null => String::new(),
        v => v.to_string(),
    }
}

/// The cell of a [`comparison_json`] entry that [`comparison_ranks`] ranks: its task,
/// preference count and `col` value.
fn ranked_cell(j: &serde_json::Value, e: &serde_json::Value, col: &str) -> [String; 3] {
    ["task", "preferences", col].map(|k| entry_text(j, e, k))
}

/// [`average_ranks`] of a [`comparison_json`] (merged or not): rows are the entries' task,
/// groups their preference count, columns their `col`.
pub fn comparison_ranks(j: &serde_json::Value, col: &str) -> serde_json::Value {
    let cells: Vec<(String, String, String, f64)> = j["entries"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let mean = e["mean"].as_f64()?;
            let [task, prefs, c] = ranked_cell(j, e, col);
            Some((task, prefs, c, mean))
        })
        .collect();
    average_ranks(&cells)
}

/// A comparison ranked again with another run of some of its columns' cells: Table 2 with
/// MCP at λb = 3 on every task, where `alt` (`mcp-lb3.json`, a [`comparison_json`]) has MCP
/// at λb = 3 on the two tasks Table 7 sets λb = 1, and `table`'s own MCP cells run at 3
/// elsewhere. Each entry of `alt` stands in for the entry of `table` with the same task,
/// preference count and `col` value (or fills that cell if `table` has none yet). Returns
/// the cells that came from `alt` — their mean, std and stochastic mean, and the mean they
/// replace (`replaces_mean`, null for a cell `table` lacked) — and [`comparison_ranks`] of
/// the table so changed (`average_rank`).
pub fn alternative_ranks(
    table: &serde_json::Value,
    alt: &serde_json::Value,
    col: &str,
) -> serde_json::Value {
    let alt_entries: Vec<&serde_json::Value> =
        alt["entries"].as_array().into_iter().flatten().collect();
    let keys: Vec<[String; 3]> = alt_entries
        .iter()
        .map(|e| ranked_cell(alt, e, col))
        .collect();
    let (replaced, kept): (Vec<&serde_json::Value>, Vec<&serde_json::Value>) = table["entries"]
        .as_array()
        .into_iter()
        .flatten()
        .partition(|e| keys.contains(&ranked_cell(table, e, col)));
    let mut entries: Vec<serde_json::Value> = kept.into_iter().cloned().collect();
    let mut cells = vec![];
    for (e, key) in alt_entries.iter().zip(&keys) {
        let mut stand_in = serde_json::Map::new();
        for k in ["task", "preferences", col] {
            stand_in.insert(k.into(), entry_value(alt, e, k).clone());
        }
        for k in ["mean", "std", "stochastic_mean", "stochastic_std", "scores"] {
            stand_in.insert(k.into(), e[k].clone());
        }
        entries.push(serde_json::Value::Object(stand_in.clone()));
        let before = replaced.iter().find(|r| ranked_cell(table, r, col) == *key);
        stand_in.insert(
            "replaces_mean".into(),
            before.map_or(json!(null), |r| r["mean"].clone()),
        );
        cells.push(serde_json::Value::Object(stand_in));
    }
    let changed = json!({ "entries": entries, "fixed": table["fixed"] });
    json!({ "cells": cells, "average_rank": comparison_ranks(&changed, col) })
}

/// Trials done, failed and in all of a [`comparison_json`]'s entries, and whether every
/// entry is finished (no failed or unfinished seed). A [`share_preference_free`] copy is
/// not a trial of its own: its trials are counted once, in the row they ran in.
pub fn comparison_progress(j: &serde_json::Value) -> (usize, usize, usize, bool) {
    let (mut done, mut failed, mut open) = (0, 0, 0);
    let ran = |e: &&serde_json::Value| e.get(SHARED_FROM).is_none();
    for e in j["entries"].as_array().into_iter().flatten().filter(ran) {
        done += e["scores"].as_array().map_or(0, Vec::len);
        failed += e["failed"].as_u64().unwrap_or(0) as usize;
        open += e["unfinished"].as_u64().unwrap_or(0) as usize;
    }
    (done, failed, done + failed + open, failed + open == 0)
}

/// The configurations of each row of [`comparison_markdown`], rows in its order:
/// one learning-curve panel per setting (`drawer-open-500`), one series per `col` value,
/// a [`PREFERENCE_FREE`] reference in every row it is shown in ([`share_preference_free`]).
pub fn comparison_rows(
    results: &[ConfigResult],
    varying: &[String],
    col: &str,
) -> Vec<(String, Vec<ConfigResult>)> {
    let fields = row_fields(results, varying, col);
    let shown = in_row_order(share_preference_free(results), &fields, col);
    let labels: Vec<String> = shown.iter().map(|c| row_label(c, &fields)).collect();
    ordered(labels.iter().cloned())
        .into_iter()
        .map(|row| {
            let configs = shown
                .iter()
                .zip(&labels)
                .filter(|(_, l)| **l == row)
                .map(|(c, _)| c.clone())
                .collect();
            (row, configs)
        })
        .collect()
}

/// Values in first-seen order, without repeats.
fn ordered(values: impl Iterator<Item = String>) -> Vec<String> {
    let mut seen = BTreeSet::new();
    values.filter(|v| seen.insert(v.clone())).collect()
}

/// One CSV row per trial: id, seed, status (`done`, `reused` — done in another sweep, see
/// [`Event::Reused`] — `failed`, `leased`, `pending`), score, attempts, then every parameter.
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
            Status::Done {
                scores,
                reused_from,
                ..
            } => (
                if reused_from.is_some() {
                    "reused"
                } else {
                    "done"
                },
                scores.score.to_string(),
            ),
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
    json!(
        results
            .iter()
            .map(|c| {
                let mut e = scores_entry(c);
                e.insert(
                    "params".into(),
                    json!(
                        c.params
                            .iter()
                            .map(|(k, v)| (k.clone(), value_text(v)))
                            .collect::<BTreeMap<_, _>>()
                    ),
                );
                e.insert("seeds".into(), json!(c.scores.len()));
                e.insert("scores".into(), json!(c.scores));
                serde_json::Value::Object(e)
            })
            .collect::<Vec<_>>()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::SweepSpec;
    use crate::state::{Event, Scores};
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
        let last = spec.trials.len() - 1;
        // Score grows with the trial index (λ1 = 10 on lever-pull is best); the last fails.
        run_all(&spec, |i| (i < last).then(|| (i as f64 / 20.0, vec![])))
    }

    /// Leases every trial of `spec` in order and ends trial i as `outcome(i)`: done with
    /// (score, curve), or failed when `None`.
    fn run_all(
        spec: &SweepSpec,
        outcome: impl Fn(usize) -> Option<(f64, Vec<(u64, f64)>)>,
    ) -> SweepState {
        run_all_with(spec, outcome, |_| None)
    }

    /// [`run_all`], with trial i's mixture score `mixture(i)`.
    fn run_all_with(
        spec: &SweepSpec,
        outcome: impl Fn(usize) -> Option<(f64, Vec<(u64, f64)>)>,
        mixture: impl Fn(usize) -> Option<f64>,
    ) -> SweepState {
        let created = Event::Created {
            sweep: spec.id.clone(),
            trials: spec.trials.iter().map(|t| t.to_spec(&spec.id)).collect(),
            max_attempts: 1,
            lease_ms: 1000,
        };
        let mut s = SweepState::from_created(&created).unwrap();
        let w = Id::new("w").unwrap();
        for (i, tid) in s.order.clone().iter().enumerate() {
            let l = s.lease(&w, 0).unwrap();
            s.apply(&l).unwrap();
            let Event::Leased { lease_id, .. } = l else {
                panic!()
            };
            let ev = match outcome(i) {
                Some((score, curve)) => Event::Done {
                    trial: tid.clone(),
                    lease_id,
                    worker: w.clone(),
                    scores: Scores {
                        score,
                        curve,
                        stochastic_score: score / 2.0,
                        mixture_score: mixture(i),
                        score_by: Default::default(),
                    },
                },
                None => Event::Failed {
                    trial: tid.clone(),
                    lease_id,
                    reason: "x".into(),
                },
            };
            s.apply(&ev).unwrap();
        }
        s
    }

    #[test]
    fn the_variants_layout_shows_last_iterate_and_mixture_per_task_and_algorithm() {
        let spec = SweepSpec::parse(
            r#"
id = "v"
seeds = [0, 1]
[fixed]
data = "d.npz"
"mcp.output" = "mixture"
[grid]
algorithm = ["mcp", "mcp-knr"]
[[coupled.task]]
task = "lever-pull"
"#,
            "v.toml",
        )
        .unwrap();
        let s = run_all_with(
            &spec,
            |i| Some((0.1 * (i + 1) as f64, vec![])),
            |i| Some(0.05 * (i + 1) as f64),
        );
        let j = variants_json(&per_config(&s));
        let knr = &j["tasks"]["lever-pull"]["mcp_knr"];
        // Trials in spec order: mcp s0, s1, then mcp-knr s0, s1.
        assert!(
            (knr["last"]["mean"].as_f64().unwrap() - 0.35).abs() < 1e-12,
            "{j}"
        );
        assert!(
            (knr["mixture"]["mean"].as_f64().unwrap() - 0.175).abs() < 1e-12,
            "{j}"
        );
        assert_eq!(knr["seeds"], json!([0, 1]));
        assert!(j["tasks"]["lever-pull"]["mcp"]["mixture"].is_object());
        // Runs without a mixture show none rather than a zero.
        let plain = run_all(&spec, |i| Some((0.1 * i as f64, vec![])));
        let j = variants_json(&per_config(&plain));
        assert!(j["tasks"]["lever-pull"]["mcp"]["mixture"].is_null(), "{j}");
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
        assert!(matches!(
            pivot_markdown(&r, "data", "mcp.lambda1").unwrap_err(),
            LayoutError::SharedCell { .. }
        ));
    }

    #[test]
    fn a_field_coupled_to_the_task_is_part_of_the_row_not_a_swept_field() {
        // Table 11: λb on two tasks, each with its own data.
        let spec = SweepSpec::parse(
            r#"
id = "t11"
seeds = [0]
[grid]
"mcp.lambda_b" = [0.1, 1.0, 10.0]
[[coupled.task]]
task = "drawer-open"
data = "d.npz"
[[coupled.task]]
task = "sweep-into"
data = "s.npz"
"#,
            "t11.toml",
        )
        .unwrap();
        let r = per_config(&run_all(&spec, |i| Some((0.1 * i as f64, vec![]))));
        let rows = sensitivity(&r, &spec.varying);
        assert_eq!(rows.len(), 1, "only λb is swept");
        assert_eq!((rows[0].0.as_str(), rows[0].1.len()), ("mcp.lambda_b", 6));
        let md = sensitivity_markdown(&r, &spec.varying).unwrap();
        assert!(md.contains("| task \\ mcp.lambda_b |"), "{md}");
        assert!(
            md.contains("| drawer-open |") && md.contains("| sweep-into |"),
            "{md}"
        );
        let j = sensitivity_json(&r, &spec.varying);
        assert_eq!(j["entries"].as_array().unwrap().len(), 6);
    }

    /// The paper's Table 3 on two tasks, each around its own Table 7 λ: drawer-open's λ1
    /// row at λ2 = 0.03, sweep-into's at λ2 = 0.1, from one sweep whose coupled points carry
    /// the task.
    #[test]
    fn each_task_varies_a_field_around_its_own_base() {
        let point = |task: &str, l1: f64, l2: f64| {
            format!(
                "[[coupled.point]]\ntask = \"{task}\"\ndata = \"{task}.npz\"\n\
                 \"mcp.lambda1\" = {l1:?}\n\"mcp.lambda2\" = {l2:?}\n"
            )
        };
        let mut toml = String::from("id = \"t3\"\nseeds = [0]\n");
        for (l1, l2) in [
            (0.1, 0.03),
            (1.0, 0.03),
            (10.0, 0.03),
            (1.0, 0.003),
            (1.0, 1.0),
        ] {
            toml += &point("drawer-open", l1, l2);
        }
        for (l1, l2) in [
            (0.1, 0.1),
            (0.3, 0.1),
            (10.0, 0.1),
            (0.3, 0.003),
            (0.3, 1.0),
        ] {
            toml += &point("sweep-into", l1, l2);
        }
        let spec = SweepSpec::parse(&toml, "t3.toml").unwrap();
        let r = per_config(&run_all(&spec, |i| Some((0.05 * i as f64, vec![]))));
        let rows = sensitivity(&r, &spec.varying);
        let fields: Vec<&str> = rows.iter().map(|(f, _)| f.as_str()).collect();
        assert_eq!(
            fields,
            ["mcp.lambda1", "mcp.lambda2"],
            "data belongs to the task"
        );
        let cells = |row: usize, task: &str| -> Vec<(String, String)> {
            rows[row]
                .1
                .iter()
                .filter(|c| text(&c.params, "task") == task)
                .map(|c| {
                    (
                        text(&c.params, "mcp.lambda1"),
                        text(&c.params, "mcp.lambda2"),
                    )
                })
                .collect()
        };
        // With one base for both tasks (λ1 = 1 or 0.3, λ2 = 0.03 or 0.1) one task's rows
        // would be empty or hold only its base point.
        let want = [
            (
                0,
                "drawer-open",
                [("0.1", "0.03"), ("1.0", "0.03"), ("10.0", "0.03")],
            ),
            (
                0,
                "sweep-into",
                [("0.1", "0.1"), ("0.3", "0.1"), ("10.0", "0.1")],
            ),
            (
                1,
                "drawer-open",
                [("1.0", "0.03"), ("1.0", "0.003"), ("1.0", "1.0")],
            ),
            (
                1,
                "sweep-into",
                [("0.3", "0.1"), ("0.3", "0.003"), ("0.3", "1.0")],
            ),
        ];
        for (row, task, points) in want {
            let points: Vec<(String, String)> = points
                .iter()
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect();
            assert_eq!(cells(row, task), points, "{task}, row {row}");
        }
        let md = sensitivity_markdown(&r, &spec.varying).unwrap();
        // One λ2 table for both tasks: a column per value either task has, "—" where a
        // task's grid does not reach it (here each base is missing from the other's row).
        let table: Vec<&str> = md
            .lines()
            .skip_while(|l| !l.starts_with("| task \\ mcp.lambda2 |"))
            .take(4)
            .collect();
        assert_eq!(
            table[0], "| task \\ mcp.lambda2 | 0.003 | 0.03 | 0.1 | 1.0 |",
            "{md}"
        );
        for (row, task) in [(2, "drawer-open"), (3, "sweep-into")] {
            assert!(table[row].starts_with(&format!("| {task} |")), "{md}");
            assert_eq!(table[row].matches('—').count(), 1, "{md}");
        }
        assert_eq!(
            sensitivity_json(&r, &spec.varying)["entries"]
                .as_array()
                .unwrap()
                .len(),
            12
        );
    }

    /// Table 3's layout from coupled (λ1, λ2) points: each row holds the configurations
    /// where only that λ leaves the base, with numeric column order and the JSON entries.
    #[test]
    fn sensitivity_rows_vary_one_field_from_the_base() {
        let spec = SweepSpec::parse(
            r#"
id = "t3"
seeds = [0]
[fixed]
task = "drawer-open"
data = "d.npz"
[[coupled.l]]
"mcp.lambda1" = 3.0
"mcp.lambda2" = 0.03
[[coupled.l]]
"mcp.lambda1" = 1.0
"mcp.lambda2" = 0.03
[[coupled.l]]
"mcp.lambda1" = 0.1
"mcp.lambda2" = 0.03
[[coupled.l]]
"mcp.lambda1" = 1.0
"mcp.lambda2" = 1.0
[[coupled.l]]
"mcp.lambda1" = 1.0
"mcp.lambda2" = 0.003
"#,
            "t3.toml",
        )
        .unwrap();
        let s = run_all(&spec, |i| {
            let score = 0.1 * (i + 1) as f64;
            Some((score, vec![(0, 0.0), (10, score)]))
        });
        let r = per_config(&s);
        let rows = sensitivity(&r, &spec.varying);
        assert_eq!(rows.len(), 2);
        // λ2 is 0.03 in three of five points, λ1 is 1 in three: those are the base values.
        let l1: Vec<String> = rows[0]
            .1
            .iter()
            .map(|c| text(&c.params, "mcp.lambda1"))
            .collect();
        assert_eq!(
            (rows[0].0.as_str(), l1),
            (
                "mcp.lambda1",
                vec!["3.0".into(), "1.0".into(), "0.1".into()]
            )
        );
        let l2: Vec<String> = rows[1]
            .1
            .iter()
            .map(|c| text(&c.params, "mcp.lambda2"))
            .collect();
        assert_eq!(l2, vec!["0.03", "1.0", "0.003"]);
        let md = sensitivity_markdown(&r, &spec.varying).unwrap();
        assert!(
            md.contains("| task \\ mcp.lambda1 | 0.1 | 1.0 | 3.0 |"),
            "{md}"
        );
        assert!(
            md.contains("| task \\ mcp.lambda2 | 0.003 | 0.03 | 1.0 |"),
            "{md}"
        );
        // λ2 = 0.003 is the last trial, with the highest score: bold; λ2 = 1 second.
        assert!(
            md.contains("| drawer-open | **50.0 ± 0.0** | 20.0 ± 0.0 | _40.0 ± 0.0_ |"),
            "{md}"
        );
        let j = sensitivity_json(&r, &spec.varying);
        let e = j["entries"].as_array().unwrap();
        assert_eq!(e.len(), 6);
        assert_eq!(e[0]["param"], "mcp.lambda1");
        assert_eq!(e[0]["value"], 0.1);
        assert!((e[0]["mean"].as_f64().unwrap() - 0.3).abs() < 1e-12);
        assert_eq!(j["fixed"]["task"], "drawer-open");
        assert!(j["fixed"].get("mcp.lambda1").is_none());
        assert_eq!(r[0].mean_curve(), vec![(0, 0.0), (10, 0.1)]);
    }

    #[test]
    fn comparison_puts_each_setting_on_a_row_and_the_compared_field_in_columns() {
        let r = per_config(&finished_state());
        let varying = vec!["mcp.lambda1".to_string(), "data".into(), "task".into()];
        // With a second row field the task leads the label.
        let mut r2 = r.clone();
        for c in &mut r2 {
            c.params.insert("preferences".into(), ParamValue::Int(500));
        }
        let v2 = vec![
            "preferences".to_string(),
            "mcp.lambda1".into(),
            "task".into(),
        ];
        let md2 = comparison_markdown(&r2, &v2, "mcp.lambda1").unwrap();
        assert!(md2.contains("| drawer-open-500 |"), "{md2}");
        let md = comparison_markdown(&r, &varying, "mcp.lambda1").unwrap();
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines[0], "| setting \\ mcp.lambda1 | 0.1 | 1.0 | 10.0 |");
        assert!(lines[2].starts_with("| drawer-open |") && lines[3].starts_with("| lever-pull |"));
        let j = comparison_json(&r, &varying);
        let e = j["entries"].as_array().unwrap();
        assert_eq!(e.len(), 6);
        assert_eq!(e[0]["task"], "drawer-open");
        assert_eq!(e[0]["mcp.lambda1"], 0.1);
        assert!(e[0].get("data").is_none());
        assert_eq!(e[0]["seeds"], json!([0, 1]));
        // Every field of an entry is its configuration's (varying) or its result's.
        for e in e {
            for k in e.as_object().unwrap().keys() {
                assert!(
                    varying.contains(k) || RESULT_FIELDS.contains(&k.as_str()),
                    "{k} is neither"
                );
            }
        }
        // A part of the table (the lever-pull row, run later with --only) merged into the
        // earlier file: its entries replace the earlier ones, the others are carried.
        let mut earlier = j.clone();
        for e in earlier["entries"].as_array_mut().unwrap() {
            e["measured"] = json!("2026-12-01");
        }
        earlier["entries"][0]["mean"] = json!(0.99);
        earlier["entries"][3]["unfinished"] = json!(2);
        // Other stochastic scores are still the same configuration: replaced, not doubled.
        assert_eq!(earlier["entries"][1]["mcp.lambda1"], 0.1);
        assert_eq!(earlier["entries"][1]["task"], "lever-pull");
        earlier["entries"][1]["stochastic_mean"] = json!(0.5);
        earlier["entries"][1]["stochastic_scores"] = json!([0.5, 0.5]);
        let part: Vec<ConfigResult> = r
            .iter()
            .filter(|c| text(&c.params, "task") == "lever-pull")
            .cloned()
            .collect();
        let mut merged = comparison_json(&part, &varying);
        assert_eq!(merged["entries"].as_array().unwrap().len(), 3);
        assert_eq!(
            merged["fixed"]["task"], "lever-pull",
            "fixed within the part"
        );
        assert_eq!(merge_comparison(&mut merged, &earlier), 3);
        let m = merged["entries"].as_array().unwrap();
        assert_eq!(m.len(), 6);
        assert!(merged["fixed"].get("task").is_none(), "{}", merged["fixed"]);
        assert_eq!(merged["fixed"]["data"], "d.npz");
        let find = |task: &str, l1: f64| {
            m.iter()
                .find(|e| e["task"] == task && e["mcp.lambda1"] == l1)
                .unwrap()
        };
        assert_eq!(find("drawer-open", 0.1)["mean"], 0.99, "carried as it was");
        assert_eq!(find("drawer-open", 0.1)["measured"], "2026-12-01");
        // The part's entries of the same trials keep the date they were measured on; one
        // whose scores changed is a new measurement (the CLI dates it today).
        assert_eq!(find("lever-pull", 1.0)["measured"], "2026-12-01");
        assert!(find("lever-pull", 0.1).get("measured").is_none());
        assert_eq!(
            find("lever-pull", 1.0)["unfinished"],
            0,
            "replaced by the part"
        );
        // λ1 = 10 on lever-pull has one failed seed.
        assert_eq!(comparison_progress(&merged), (11, 1, 12, false));
        assert_eq!(comparison_progress(&earlier), (11, 1, 14, false));
        let drawer: Vec<ConfigResult> = r
            .iter()
            .filter(|c| text(&c.params, "task") == "drawer-open")
            .cloned()
            .collect();
        assert_eq!(
            comparison_progress(&comparison_json(&drawer, &varying)),
            (6, 0, 6, true)
        );
        // One curve panel per row, holding that row's configurations only.
        let rows = comparison_rows(&r, &varying, "mcp.lambda1");
        let names: Vec<&str> = rows.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["drawer-open", "lever-pull"]);
        for (row, configs) in &rows {
            assert_eq!(configs.len(), 3, "{row}");
            assert!(configs.iter().all(|c| text(&c.params, "task") == *row));
        }
    }

    #[test]
    fn an_alternative_run_of_a_column_replaces_its_cells_and_is_ranked_apart() {
        // Table 2 so far: MCP last on drawer-open-500, first on lever-pull-500.
        let table = json!({
            "fixed": { "mcp.lambda_b": null },
            "entries": [
                { "task": "drawer-open", "preferences": 500, "algorithm": "mr", "mean": 0.9 },
                { "task": "drawer-open", "preferences": 500, "algorithm": "mcp", "mean": 0.2 },
                { "task": "drawer-open", "preferences": 500, "algorithm": "oracle", "mean": 1.0 },
                { "task": "lever-pull", "preferences": 500, "algorithm": "mr", "mean": 0.5 },
                { "task": "lever-pull", "preferences": 500, "algorithm": "mcp", "mean": 0.6 },
            ]
        });
        // MCP run again on one task (fixed in its file) and on a row the table lacks.
        let alt = json!({
            "fixed": { "task": "drawer-open", "algorithm": "mcp", "mcp.lambda_b": 3.0 },
            "entries": [
                { "preferences": 500, "mean": 0.95, "std": 0.02, "stochastic_mean": 0.9 },
                { "preferences": 1000, "mean": 1.0, "std": 0.0, "stochastic_mean": 1.0 },
            ]
        });
        assert_eq!(comparison_ranks(&table, "algorithm")["500"]["mcp"], 1.5);
        let a = alternative_ranks(&table, &alt, "algorithm");
        let cells = a["cells"].as_array().unwrap();
        assert_eq!(cells.len(), 2);
        assert_eq!(
            cells[0]["task"], "drawer-open",
            "read from the file's fixed settings"
        );
        assert_eq!(cells[0]["algorithm"], "mcp");
        assert_eq!(cells[0]["preferences"], 500);
        assert_eq!(cells[0]["mean"], 0.95);
        assert_eq!(cells[0]["stochastic_mean"], 0.9);
        assert_eq!(cells[0]["replaces_mean"], 0.2);
        assert_eq!(
            cells[1]["replaces_mean"],
            json!(null),
            "a cell the table lacked"
        );
        // drawer-open-500: MCP .95 over MR .9 now; lever-pull-500 as before; the 1000 row
        // has no MR, so it is not ranked. Oracle is not ranked.
        let r = &a["average_rank"];
        assert_eq!(r["rows_ranked"], 2, "{r}");
        assert_eq!(r["500"]["mcp"], 1.0);
        assert_eq!(r["500"]["mr"], 2.0);
        assert!(r["all"].get("oracle").is_none());
        // The table itself is not changed.
        assert_eq!(comparison_ranks(&table, "algorithm")["500"]["mcp"], 1.5);
    }

    #[test]
    fn table2_shares_oracle_across_preference_rows_and_ranks_the_algorithms() {
        // Oracle runs once per task (at 1000 preferences), MR and MCP at both counts.
        let spec = SweepSpec::parse(
            r#"
id = "t2"
seeds = [0]
[fixed]
data = "d.npz"
[[coupled.run]]
algorithm = "oracle"
preferences = 1000
"iql.steps" = 30000
"mcp.steps" = 30000
[[coupled.run]]
algorithm = "mr"
preferences = 500
"iql.steps" = 20000
"mcp.steps" = 20000
[[coupled.run]]
algorithm = "mr"
preferences = 1000
"iql.steps" = 20000
"mcp.steps" = 20000
[[coupled.run]]
algorithm = "mcp"
preferences = 500
"iql.steps" = 20000
"mcp.steps" = 20000
[[coupled.run]]
algorithm = "mcp"
preferences = 1000
"iql.steps" = 20000
"mcp.steps" = 20000
[[coupled.task]]
task = "drawer-open"
[[coupled.task]]
task = "lever-pull"
"#,
            "t2.toml",
        )
        .unwrap();
        assert_eq!(spec.trials.len(), 10);
        // Scores by (algorithm, preferences, task), in %.
        let score = |p: &BTreeMap<String, ParamValue>| -> f64 {
            match (
                text(p, "algorithm").as_str(),
                text(p, "preferences").as_str(),
                text(p, "task").as_str(),
            ) {
                ("oracle", _, "drawer-open") => 0.9,
                ("oracle", _, _) => 0.5,
                ("mr", "500", _) => 0.4,
                ("mr", _, _) => 0.6,
                ("mcp", "500", "drawer-open") => 0.8,
                ("mcp", "500", _) => 0.4, // ties MR on lever-pull-500
                ("mcp", _, _) => 0.7,
                _ => unreachable!(),
            }
        };
        let state = run_all(&spec, |i| Some((score(&spec.trials[i].params), vec![])));
        let r = per_config(&state);
        assert_eq!(r.len(), 10);
        let j = comparison_json(&r, &spec.varying);
        let e = j["entries"].as_array().unwrap();
        assert_eq!(e.len(), 12, "Oracle copied into both 500 rows");
        let copy = e
            .iter()
            .find(|e| {
                e["algorithm"] == "oracle" && e["preferences"] == 500 && e["task"] == "lever-pull"
            })
            .unwrap();
        assert_eq!(copy["shared_from"], 1000);
        assert_eq!(copy["mean"], 0.5);
        // The copies are not trials: the table is complete with the spec's 10.
        assert_eq!(comparison_progress(&j), (10, 0, 10, true));
        // Oracle is the paper's reference, not ranked ("—"): drawer-open-500: mcp .8, mr .4
        // → 1, 2; lever-pull-500: mr = mcp .4 → 1.5 each; both 1000 rows: mcp .7, mr .6.
        let ranks = comparison_ranks(&j, "algorithm");
        assert_eq!(ranks["rows_ranked"], 4);
        assert!(ranks["500"].get("oracle").is_none(), "{ranks}");
        assert!(ranks["all"].get("oracle").is_none(), "{ranks}");
        assert_eq!(ranks["500"]["mcp"], 1.25);
        assert_eq!(ranks["500"]["mr"], 1.75);
        assert_eq!(ranks["1000"]["mcp"], 1.0);
        assert_eq!(ranks["all"]["mr"], (2.0 + 1.5 + 2.0 + 2.0) / 4.0);
        let md = comparison_markdown(&r, &spec.varying, "algorithm").unwrap();
        // The rows are task-preferences, though each run sets its own step keys (Oracle
        // 30 000, the others 20 000): the budget is the caption's, not a row's.
        let rows: Vec<&str> = md
            .lines()
            .skip(2)
            .filter_map(|l| l.split(" | ").next())
            .collect();
        // In the paper's order: every task at 500, then every task at 1000 (Oracle, seen
        // first at 1000, does not decide it), then the ranks per count, smallest first.
        assert_eq!(
            rows,
            [
                "| drawer-open-500",
                "| lever-pull-500",
                "| drawer-open-1000",
                "| lever-pull-1000",
                "| average rank (500)",
                "| average rank (1000)",
                "| average rank",
            ],
            "{md}"
        );
        let panels: Vec<String> = comparison_rows(&r, &spec.varying, "algorithm")
            .into_iter()
            .map(|(row, _)| row)
            .collect();
        assert_eq!(
            panels,
            [
                "drawer-open-500",
                "lever-pull-500",
                "drawer-open-1000",
                "lever-pull-1000"
            ]
        );
        // Each panel holds the row's three algorithms, Oracle's copy in the 500 rows.
        for (row, configs) in comparison_rows(&r, &spec.varying, "algorithm") {
            let algs: Vec<String> = configs
                .iter()
                .map(|c| text(&c.params, "algorithm"))
                .collect();
            assert_eq!(algs.len(), 3, "{row}: {algs:?}");
            assert!(algs.contains(&"oracle".to_string()), "{row}: {algs:?}");
        }
        // Oracle's copy is in the 500 row, unmarked though highest; MR and MCP tie there,
        // both marked best.
        assert!(
            md.contains("| lever-pull-500 | 50.0 ± 0.0 | **40.0 ± 0.0** | **40.0 ± 0.0** |"),
            "{md}"
        );
        assert!(
            md.contains("| drawer-open-500 | 90.0 ± 0.0 | _40.0 ± 0.0_ | **80.0 ± 0.0** |"),
            "{md}"
        );
        assert!(
            md.contains("| average rank (500) | — | 1.75 | 1.25 |"),
            "{md}"
        );
        assert!(md.contains("| average rank | — | 1.88 | 1.12 |"), "{md}");
        // A row with a column missing is not ranked.
        let partial: Vec<ConfigResult> = r
            .iter()
            .filter(|c| {
                !(text(&c.params, "algorithm") == "mr" && text(&c.params, "task") == "lever-pull")
            })
            .cloned()
            .collect();
        let ranks = comparison_ranks(&comparison_json(&partial, &spec.varying), "algorithm");
        assert_eq!(ranks["rows_ranked"], 2);
        // One compared algorithm alone (a sweep of MCP only) ranks nothing.
        let alone: Vec<ConfigResult> = r
            .iter()
            .filter(|c| text(&c.params, "algorithm") == "mcp")
            .cloned()
            .collect();
        let ranks = comparison_ranks(&comparison_json(&alone, &spec.varying), "algorithm");
        assert_eq!(ranks, json!({ "rows_ranked": 0 }));
    }

    #[test]
    fn the_caption_gives_each_algorithms_own_step_count_and_the_seeds() {
        let spec = SweepSpec::parse(
            r#"
id = "c"
seeds = [0, 1, 2]
[fixed]
task = "drawer-open"
data = "d.npz"
"mcp.steps" = 20000
"iql.steps" = 10000
[grid]
algorithm = ["mcp", "mr", "mcp-no-e1"]
"#,
            "c.toml",
        )
        .unwrap();
        let state = run_all(&spec, |_| Some((0.5, vec![])));
        assert_eq!(
            budget_caption(&state),
            "Budget: mcp 20000, mcp-no-e1 20000, mr 10000 gradient steps; 3 seeds."
        );
        assert_eq!(steps_json(&state)["mr"], json!(10000));
    }

    #[test]
    fn a_series_has_flattened_where_every_larger_budget_stays_within_the_tolerance() {
        let p = |v: &[(f64, f64)]| v.iter().map(|&(x, m)| (x, m, 0.0)).collect::<Vec<_>>();
        // Rises to 20k, then within 0.05 of 0.5 at 40k and 80k: flat from 20k.
        let rising = p(&[(1e4, 0.2), (2e4, 0.5), (4e4, 0.54), (8e4, 0.47)]);
        assert_eq!(flattened_at(&rising, 0.05), Some(2e4));
        // Still climbing by more than the tolerance at its last budget: not flat.
        let climbing = p(&[(1e4, 0.2), (2e4, 0.3), (4e4, 0.4)]);
        assert_eq!(flattened_at(&climbing, 0.05), None);
        // The largest budget alone confirms nothing.
        assert_eq!(flattened_at(&p(&[(1e4, 0.2)]), 0.05), None);
        // A dip beyond the tolerance after an early plateau moves the answer later.
        let dip = p(&[(1e4, 0.5), (2e4, 0.52), (4e4, 0.3), (8e4, 0.32)]);
        assert_eq!(flattened_at(&dip, 0.05), Some(4e4));
    }

    #[test]
    fn no_gain_after_allows_for_the_seeds_spread_and_ignores_declines() {
        // Oracle on lever-pull-1000 (budget sweep, 3 seeds): 50.1 ± 3.6, 53.9 ± 2.5,
        // 62.1 ± 15.1. 40k beats 10k by 12.0 points, within 5 + √(3.6²/2 + 15.1²/2) = 16.0,
        // so 10k is enough — where the two-sided rule confirms no budget.
        let oracle = [
            (1e4, 0.501, 0.036, 3),
            (2e4, 0.539, 0.025, 3),
            (4e4, 0.621, 0.151, 3),
        ];
        assert_eq!(no_gain_after(&oracle, 0.05), Some(1e4));
        let strict: Vec<(f64, f64, f64)> = oracle.iter().map(|p| (p.0, p.1, p.2)).collect();
        assert_eq!(flattened_at(&strict, 0.05), None);
        // A rise far beyond the spread is a gain: 10k is not enough, 20k is.
        let rising = [
            (1e4, 0.1, 0.01, 3),
            (2e4, 0.6, 0.01, 3),
            (4e4, 0.62, 0.01, 3),
        ];
        assert_eq!(no_gain_after(&rising, 0.05), Some(2e4));
        // A larger budget that scores lower does not call for it (MR on lever-pull: 60.0
        // at 20k, 49.2 at 40k).
        let decline = [
            (1e4, 0.536, 0.0, 3),
            (2e4, 0.6, 0.0, 3),
            (4e4, 0.492, 0.0, 3),
        ];
        assert_eq!(no_gain_after(&decline, 0.05), Some(2e4));
        // One seed has no spread to allow for: the tolerance alone decides.
        let single = [(1e4, 0.4, 0.0, 1), (2e4, 0.46, 0.0, 1)];
        assert_eq!(no_gain_after(&single, 0.05), None);
        assert_eq!(no_gain_after(&single[..1], 0.05), None);
    }

    #[test]
    fn the_budget_layout_reads_each_algorithms_own_step_count_and_takes_the_worst_task() {
        let spec = SweepSpec::parse(
            r#"
id = "budget"
seeds = [0]
[fixed]
preferences = 1000
[grid]
algorithm = ["mcp", "mr", "oracle", "pt"]
[[coupled.budget]]
"mcp.steps" = 10000
"iql.steps" = 10000
[[coupled.budget]]
"mcp.steps" = 20000
"iql.steps" = 20000
[[coupled.budget]]
"mcp.steps" = 40000
"iql.steps" = 40000
[[coupled.task]]
task = "drawer-open"
data = "d.npz"
[[coupled.task]]
task = "lever-pull"
data = "l.npz"
"#,
            "budget.toml",
        )
        .unwrap();
        let order: Vec<(String, String, i64)> = spec
            .trials
            .iter()
            .map(|t| {
                let steps = text(&t.params, "mcp.steps").parse().unwrap();
                (text(&t.params, "task"), text(&t.params, "algorithm"), steps)
            })
            .collect();
        // MCP flat from 20k on drawer-open, from 10k on lever-pull; MR flat from 10k on
        // drawer-open, still rising on lever-pull; Oracle flat from 10k on drawer-open, from
        // 20k on lever-pull; every PT trial failed.
        let score = |i: usize| {
            let (task, alg, steps) = &order[i];
            let s = match (task.as_str(), alg.as_str(), steps) {
                ("drawer-open", "mcp", 10000) => 0.1,
                ("drawer-open", "mcp", _) => 0.6,
                ("lever-pull", "mcp", _) => 0.5,
                ("drawer-open", "mr", _) => 0.4,
                ("lever-pull", "mr", n) => *n as f64 / 50000.0,
                ("drawer-open", "oracle", _) => 0.7,
                ("lever-pull", "oracle", 10000) => 0.3,
                ("lever-pull", "oracle", _) => 0.6,
                (_, "pt", _) => return None, // no PT trial has finished
                _ => unreachable!(),
            };
            Some((s, vec![]))
        };
        let results = per_config(&run_all(&spec, score));
        // Its results.md is a comparison whose rows keep the budget: here a step key varies
        // within each algorithm's column, so it is a row field, not the column's budget.
        let md = comparison_markdown(&results, &spec.varying, "algorithm").unwrap();
        assert!(md.contains("| drawer-open-20000-20000 |"), "{md}");
        // Ranked per row of the table (task and budget: MCP first in 4 of 6, MR in 2), Oracle
        // a reference, PT without a result.
        assert!(
            md.contains("| average rank (1000) | 1.33 | 1.67 | — | — |"),
            "{md}"
        );
        let j = budget_json(&with_budget(&results), 0.05).unwrap();
        assert_eq!(
            j["tasks"]["drawer-open"]["mcp"]["flattened_at"],
            json!(20000.0)
        );
        assert_eq!(
            j["tasks"]["lever-pull"]["mcp"]["flattened_at"],
            json!(10000.0)
        );
        assert_eq!(j["tasks"]["lever-pull"]["mr"]["flattened_at"], json!(null));
        assert_eq!(j["budgets"]["mcp"], json!(20000.0));
        assert_eq!(j["budgets"]["mr"], json!(null));
        // A family's budget is its members': MR still moving leaves the IQL family's open.
        assert_eq!(
            j["families"]["mcp"],
            json!({"budget": 20000.0, "no_gain": 20000.0, "from": ["mcp"]})
        );
        assert_eq!(j["budgets"]["oracle"], json!(20000.0));
        // PT has no finished trial: it has no budget and does not hold its family's open.
        assert!(j["budgets"].get("pt").is_none());
        assert_eq!(
            j["families"]["iql"],
            json!({"budget": null, "no_gain": null, "from": ["mr", "oracle"]})
        );
        assert_eq!(j["budgets_no_gain"]["oracle"], json!(20000.0));
        assert_eq!(j["tasks"]["lever-pull"]["mr"]["no_gain_after"], json!(null));
        assert_eq!(
            j["tasks"]["drawer-open"]["mr"]["no_gain_after"],
            json!(10000.0)
        );
        let pts = j["tasks"]["lever-pull"]["mr"]["points"].as_array().unwrap();
        let xs: Vec<f64> = pts.iter().map(|p| p["steps"].as_f64().unwrap()).collect();
        assert_eq!(xs, [10000.0, 20000.0, 40000.0]);
        assert_eq!(j["entries"].as_array().unwrap().len(), 24);
    }

    #[test]
    fn the_budget_layout_reads_shorter_budgets_off_runs_whose_schedules_ignore_their_length() {
        // MR anneals its actor over the run: it runs every budget. APPO does not: it runs the
        // largest only. DPPO ran 10k itself. IPL ran only 40k but anneals: nothing to read off.
        let mut runs = String::new();
        for (alg, steps) in [
            ("mr", 10000),
            ("mr", 20000),
            ("mr", 40000),
            ("appo", 40000),
            ("dppo", 10000),
            ("dppo", 40000),
            ("ipl", 40000),
        ] {
            runs += &format!(
                "[[coupled.run]]\nalgorithm = \"{alg}\"\n\"mcp.steps\" = {steps}\n\"iql.steps\" = {steps}\n"
            );
        }
        let spec = SweepSpec::parse(
            &format!(
                "id = \"budget\"\nseeds = [0, 1]\n[fixed]\ntask = \"lever-pull\"\ndata = \"l.npz\"\n{runs}"
            ),
            "budget.toml",
        )
        .unwrap();
        // Every run is evaluated each 1 250 steps; success climbs as step / 100 000, seed 1
        // 0.1 above seed 0; the run's own score is its last five evaluations'.
        let outcome = |i: usize| {
            let t = &spec.trials[i];
            let n: u64 = text(&t.params, "iql.steps").parse().unwrap();
            let curve: Vec<(u64, f64)> = (0..=n / 1250)
                .map(|k| (k * 1250, (k * 1250) as f64 / 1e5 + 0.1 * t.seed as f64))
                .collect();
            let last: f64 = curve.iter().rev().take(5).map(|p| p.1).sum::<f64>() / 5.0;
            Some((last, curve))
        };
        let r = with_budget(&per_config(&run_all(&spec, outcome)));
        let point = |alg: &str, b: i64| {
            r.iter()
                .find(|c| {
                    text(&c.params, "algorithm") == alg
                        && c.params.get(BUDGET_X) == Some(&ParamValue::Int(b))
                })
                .cloned()
        };
        // APPO at 10k: the mean of its 40k runs' evaluations at 5k, 6.25k, …, 10k.
        let appo10 = point("appo", 10000).unwrap();
        assert_eq!(appo10.read_off, Some(40000));
        let want = [0.075, 0.175];
        for ((seed, got), w) in appo10.scores.iter().zip(want) {
            assert!((got - w).abs() < 1e-12, "seed {seed}: {got} vs {w}");
        }
        assert_eq!(appo10.curves[0].1.last(), Some(&(10000, 0.1)));
        assert!(appo10.stochastic_scores.is_empty());
        let appo20 = point("appo", 20000).unwrap();
        assert!((appo20.scores[0].1 - 0.175).abs() < 1e-12);
        // DPPO's own 10k runs stand; its 20k is read off the 40k runs.
        assert_eq!(point("dppo", 10000).unwrap().read_off, None);
        assert_eq!(point("dppo", 20000).unwrap().read_off, Some(40000));
        // MR's runs are all its own; IPL, which anneals, gets no shorter points.
        for b in [10000, 20000, 40000] {
            assert_eq!(point("mr", b).unwrap().read_off, None);
        }
        assert!(point("ipl", 10000).is_none() && point("ipl", 20000).is_none());
        assert_eq!(r.len(), 7 + 3);

        // The layout's points and entries say which were read off, and the rule says how.
        let j = budget_json(&r, 0.05).unwrap();
        let pts = j["tasks"]["lever-pull"]["appo"]["points"]
            .as_array()
            .unwrap();
        let read: Vec<&serde_json::Value> = pts.iter().map(|p| &p["read_off_steps"]).collect();
        assert_eq!(read, [&json!(40000), &json!(40000), &json!(null)]);
        assert!(j["rule"].as_str().unwrap().contains("last 5 evaluations"));
        // IPL and MR are one family (IQL's); DPPO and APPO each their own.
        let families: Vec<&String> = j["families"].as_object().unwrap().keys().collect();
        assert_eq!(families, ["appo", "dppo", "iql"]);
        assert_eq!(j["families"]["iql"]["from"], json!(["ipl", "mr"]));
        let e = j["entries"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["algorithm"] == "appo" && e["steps"] == 10000)
            .unwrap();
        assert_eq!(e["read_off_steps"], json!(40000));
        assert_eq!(e["stochastic_mean"], json!(null));
    }

    #[test]
    fn the_budget_layout_refuses_a_sweep_that_varies_more_than_the_budget() {
        // Table 3's grid: λ1 varies at one budget, so three configurations share each point.
        let r = per_config(&finished_state());
        assert!(matches!(
            budget_json(&with_budget(&r), 0.05),
            Err(LayoutError::SharedCell { .. })
        ));
    }

    #[test]
    fn lines_give_each_task_a_series_per_algorithm_sorted_by_the_swept_field() {
        let spec = SweepSpec::parse(
            r#"
id = "f1a"
seeds = [0, 1]
[fixed]
task = "drawer-open"
data = "d.npz"
[grid]
algorithm = ["mcp", "mr"]
preferences = [1000, 100, 500]
"#,
            "f1a.toml",
        )
        .unwrap();
        // Trial i scores i/20; the last one (mr, 500, seed 1) fails.
        let last = spec.trials.len() - 1;
        let state = run_all(&spec, |i| (i < last).then(|| (i as f64 / 20.0, vec![])));
        let r = per_config(&state);
        let lines = line_series(&r, "preferences");
        assert_eq!(lines.len(), 1);
        let (task, series) = &lines[0];
        assert_eq!(task, "drawer-open");
        let names: Vec<&str> = series.iter().map(|s| s.0.as_str()).collect();
        assert_eq!(names, ["mcp", "mr"]);
        let xs: Vec<f64> = series[0].1.iter().map(|p| p.0).collect();
        assert_eq!(
            xs,
            [100.0, 500.0, 1000.0],
            "sorted by N, not by the spec's order"
        );
        // mcp at N = 1000 is configuration 0: trials 0 and 1, scores 0 and 0.05.
        let p = series[0].1[2];
        assert!(
            (p.1 - 0.025).abs() < 1e-12 && (p.2 - 0.025).abs() < 1e-12,
            "{p:?}"
        );
        // mr at 500 kept its one finished seed (trial 10, 0.5) with std 0.
        assert_eq!(series[1].1[1], (500.0, 0.5, 0.0));
        let j = lines_json(&r, "preferences");
        assert_eq!(j["x"], "preferences");
        let e = j["entries"].as_array().unwrap();
        assert_eq!(e.len(), 6);
        assert_eq!(
            (e[0]["algorithm"].as_str(), e[0]["preferences"].as_i64()),
            (Some("mcp"), Some(100))
        );
        assert_eq!(
            (e[4]["preferences"].as_i64(), e[4]["failed"].as_u64()),
            (Some(500), Some(1))
        );
    }
}
