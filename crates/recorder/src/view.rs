//! What is known about each run from the bus: its latest training metrics and its
//! evaluation results. Shared by the recorder (to know when a run is complete) and by
//! `mcp watch` (to draw the live table).

use std::collections::BTreeMap;

use mcp_proto::keys::Id;
use mcp_proto::msg::{EvalResult, TrainingMetrics};

/// One run's state.
#[derive(Debug, Clone, Default)]
pub struct RunView {
    pub metrics: Option<TrainingMetrics>,
    /// First result per scheduled step (later duplicates are counted, not kept).
    pub evals: BTreeMap<u64, EvalResult>,
    pub duplicate_evals: u32,
}

impl RunView {
    /// Records a result; returns false for a duplicate of a step already evaluated.
    pub fn add_eval(&mut self, r: EvalResult) -> bool {
        if self.evals.contains_key(&r.step) {
            self.duplicate_evals += 1;
            return false;
        }
        self.evals.insert(r.step, r);
        true
    }

    pub fn set_metrics(&mut self, m: TrainingMetrics) {
        // Keep the newest; messages can arrive out of order after a resume.
        if self
            .metrics
            .as_ref()
            .is_none_or(|old| old.phase != "done" || m.phase == "done")
        {
            self.metrics = Some(m);
        }
    }

    /// (step, success rate) in step order.
    pub fn curve(&self) -> Vec<(u64, f64)> {
        self.evals
            .iter()
            .map(|(s, r)| (*s, r.success_rate))
            .collect()
    }

    pub fn latest(&self) -> Option<&EvalResult> {
        self.evals.values().next_back()
    }

    pub fn best(&self) -> Option<&EvalResult> {
        self.evals
            .values()
            .max_by(|a, b| a.success_rate.total_cmp(&b.success_rate))
    }

    /// SPEC §5: the mean success of the last `k` evaluations.
    pub fn score(&self, k: usize) -> Option<f64> {
        let last: Vec<f64> = self
            .evals
            .values()
            .rev()
            .take(k)
            .map(|r| r.success_rate)
            .collect();
        (!last.is_empty()).then(|| last.iter().sum::<f64>() / last.len() as f64)
    }

    pub fn is_done_training(&self) -> bool {
        self.metrics.as_ref().is_some_and(|m| m.phase == "done")
    }

    /// Scheduled steps still without a result (`None` while the schedule is unknown).
    pub fn missing_evals(&self) -> Option<Vec<u64>> {
        let schedule = self.metrics.as_ref()?.schedule()?;
        Some(
            schedule
                .into_iter()
                .filter(|s| !self.evals.contains_key(s))
                .collect(),
        )
    }

    /// Training finished and every scheduled snapshot has its evaluation.
    pub fn is_complete(&self) -> bool {
        self.is_done_training() && self.missing_evals().is_some_and(|m| m.is_empty())
    }
}

/// Every run seen.
#[derive(Debug, Default)]
pub struct Views {
    pub runs: BTreeMap<Id, RunView>,
}

impl Views {
    pub fn run(&mut self, id: &Id) -> &mut RunView {
        self.runs.entry(id.clone()).or_default()
    }
}
