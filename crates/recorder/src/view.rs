//! What is known about each run from the bus: its latest training metrics and its
//! evaluation results. Shared by the recorder (to know when a run is complete) and by
//! `mcp watch` (to draw the live table).

use std::collections::BTreeMap;

use mcp_proto::keys::Id;
use mcp_proto::msg::{EvalResult, ScoreBy, TrainingMetrics};

/// One run's state.
#[derive(Debug, Clone, Default)]
pub struct RunView {
    pub metrics: Option<TrainingMetrics>,
    /// First result per scheduled step (later duplicates are counted, not kept).
    pub evals: BTreeMap<u64, EvalResult>,
    pub duplicate_evals: u32,
}

impl RunView {
    /// Records a result; returns false for a step already evaluated. A second evaluation of
    /// the step counts as a duplicate; the same result delivered again (re-sent after a
    /// reconnection, or answered to a catch-up query) does not.
    pub fn add_eval(&mut self, r: EvalResult) -> bool {
        if let Some(old) = self.evals.get(&r.step) {
            let same =
                (&old.evaluator_id, old.started_unix_ms) == (&r.evaluator_id, r.started_unix_ms);
            if !same {
                self.duplicate_evals += 1;
            }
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

    /// (step, deterministic score) in step order: each result's success rate, or its return
    /// for a task scored by return (`EvalResult::score_by`).
    pub fn curve(&self) -> Vec<(u64, f64)> {
        self.evals
            .iter()
            .map(|(s, r)| (*s, r.score_by.deterministic(r)))
            .collect()
    }

    /// (step, stochastic score) in step order.
    pub fn stochastic_curve(&self) -> Vec<(u64, f64)> {
        self.evals
            .iter()
            .map(|(s, r)| (*s, r.score_by.stochastic(r)))
            .collect()
    }

    /// What this run's results are scored by (that of its latest result; success when it has
    /// none yet).
    pub fn score_by(&self) -> ScoreBy {
        self.latest().map(|r| r.score_by).unwrap_or_default()
    }

    pub fn latest(&self) -> Option<&EvalResult> {
        self.evals.values().next_back()
    }

    pub fn best(&self) -> Option<&EvalResult> {
        self.evals.values().max_by(|a, b| {
            a.score_by
                .deterministic(a)
                .total_cmp(&b.score_by.deterministic(b))
        })
    }

    /// SPEC §5: the mean deterministic score of the last `k` evaluations — success rate, or
    /// average total return for tasks without a success flag (`EvalResult::score_by`).
    pub fn score(&self, k: usize) -> Option<f64> {
        self.last_mean(k, |r| Some(r.score_by.deterministic(r)))
    }

    /// The same for the stochastic score.
    pub fn stochastic_score(&self, k: usize) -> Option<f64> {
        self.last_mean(k, |r| Some(r.score_by.stochastic(r)))
    }

    /// The same for the mixture of iterates, over the last `k` results that carry one
    /// (`None` when none does).
    pub fn mixture_score(&self, k: usize) -> Option<f64> {
        self.last_mean(k, |r| r.mixture.as_ref().map(|m| r.score_by.mixture(m)))
    }

    /// The mean of `rate` over the last `k` results it has a value for.
    fn last_mean(&self, k: usize, rate: impl Fn(&EvalResult) -> Option<f64>) -> Option<f64> {
        let last: Vec<f64> = self.evals.values().rev().filter_map(rate).take(k).collect();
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

#[cfg(test)]
mod tests {
    use super::*;
    use mcp_proto::msg::EvalProtocol;

    fn id(s: &str) -> Id {
        Id::new(s).unwrap()
    }

    fn metrics(step: u64, phase: &str) -> TrainingMetrics {
        TrainingMetrics {
            run_id: id("r"),
            step,
            total_steps: 300,
            phase: phase.into(),
            steps_per_s: 1.0,
            wall_s: 1.0,
            snapshot_every: 100,
            values: BTreeMap::new(),
        }
    }

    fn eval(step: u64, rate: f64, by: &str) -> EvalResult {
        EvalResult {
            run_id: id("r"),
            step,
            protocol: EvalProtocol::Authors,
            episodes: 1,
            success_rate: rate,
            mean_return: 0.0,
            episode_lengths: vec![1],
            stochastic_success_rate: rate / 2.0,
            stochastic_mean_return: 0.0,
            stochastic_episode_lengths: vec![1],
            wall_s: 0.0,
            evaluator_id: id(by),
            seed: 0,
            snapshot_unix_ms: 0,
            started_unix_ms: 0,
            mixture: None,
            score_by: Default::default(),
        }
    }

    #[test]
    fn completion_needs_done_training_and_every_scheduled_evaluation() {
        let mut v = RunView::default();
        assert!(!v.is_complete());
        v.set_metrics(metrics(150, "mcp"));
        for s in [0, 100, 200, 300] {
            assert!(v.add_eval(eval(s, s as f64 / 300.0, "a")));
        }
        assert!(!v.is_complete(), "training not done yet");
        v.set_metrics(metrics(300, "done"));
        assert!(v.is_complete());
        // A late "mcp" metrics message (reordered) does not undo "done".
        v.set_metrics(metrics(299, "mcp"));
        assert!(v.is_done_training());
        // Duplicates are counted, not kept: the first result stands.
        assert!(!v.add_eval(eval(100, 0.0, "b")));
        assert_eq!(v.duplicate_evals, 1);
        assert_eq!(v.evals[&100].evaluator_id.as_str(), "a");
        assert_eq!(v.best().unwrap().step, 300);
        assert_eq!(v.score(2), Some((200.0 / 300.0 + 1.0) / 2.0));
    }

    /// A task without a success flag is scored by its return: the score, the curves and the
    /// best result follow the returns, not the (always 0) success rates.
    #[test]
    fn a_task_scored_by_return_is_scored_by_its_return() {
        let mut v = RunView::default();
        for (s, ret) in [(0, 100.0), (100, 900.0), (200, 500.0)] {
            v.add_eval(EvalResult {
                success_rate: 0.0,
                stochastic_success_rate: 0.0,
                mean_return: ret,
                stochastic_mean_return: ret / 2.0,
                score_by: ScoreBy::Return,
                ..eval(s, 0.0, "a")
            });
        }
        assert_eq!(v.score_by(), ScoreBy::Return);
        assert_eq!(v.score(2), Some(700.0));
        assert_eq!(v.stochastic_score(2), Some(350.0));
        assert_eq!(v.curve(), vec![(0, 100.0), (100, 900.0), (200, 500.0)]);
        assert_eq!(v.best().unwrap().step, 100);
    }

    #[test]
    fn missing_evaluations_are_listed() {
        let mut v = RunView::default();
        assert_eq!(v.missing_evals(), None);
        v.set_metrics(metrics(300, "done"));
        v.add_eval(eval(100, 0.5, "a"));
        assert_eq!(v.missing_evals(), Some(vec![0, 200, 300]));
    }
}
