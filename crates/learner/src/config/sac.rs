//! SAC's config: the online learner that generates medium-replay data (issue 21).

use crate::error::LearnerError;
use serde::{Deserialize, Serialize};

/// Soft actor-critic (Haarnoja et al., 2018, "Soft Actor-Critic Algorithms and
/// Applications", with the automatic temperature) at the values of its paper's Table 1 and of
/// the common implementations (SB3, CleanRL): 2×256 ReLU nets, Adam 3e-4 for π, both Q and
/// α, 256 transitions per update, γ 0.99, τ 0.005, target entropy −|A|, one update per
/// environment step after 5 000 steps of uniform random actions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Hidden layers of π and of each of the twin Q.
    pub hidden: Vec<usize>,
    /// Learning rate of π, Q and the temperature.
    pub lr: f64,
    /// Transitions per update, drawn uniformly from the replay window.
    pub batch: usize,
    pub gamma: f64,
    /// Soft update of the target Q̄.
    pub tau: f64,
    /// α at the start (the temperature's log starts at ln α).
    pub init_alpha: f64,
    /// The entropy the temperature steers to; `None`: −|A| (the paper's heuristic).
    pub target_entropy: Option<f64>,
    /// Bounds of log σ (π's squash of its raw output).
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// Environment steps of uniform random actions before π acts and updates start.
    pub learning_starts: u64,
    /// Gradient updates per environment step (the update-to-data ratio).
    pub updates_per_step: f64,
    /// Updates sample from the last `buffer_capacity` transitions (the dataset keeps all).
    pub buffer_capacity: usize,
    /// Adam's ε (PyTorch's 1e-8).
    pub adam_eps: f64,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            lr: 3e-4,
            batch: 256,
            gamma: 0.99,
            tau: 0.005,
            init_alpha: 1.0,
            target_entropy: None,
            log_std_min: -5.0,
            log_std_max: 2.0,
            learning_starts: 5000,
            updates_per_step: 1.0,
            buffer_capacity: 1_000_000,
            adam_eps: 1e-8,
        }
    }
}

impl SacConfig {
    pub fn validate(&self) -> Result<(), LearnerError> {
        super::positive(&[
            ("sac.lr", self.lr),
            ("sac.init_alpha", self.init_alpha),
            ("sac.adam_eps", self.adam_eps),
        ])?;
        super::non_negative(&[("sac.updates_per_step", self.updates_per_step)])?;
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.tau) {
            return super::bad("sac.gamma and sac.tau must be in [0, 1]".into());
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return super::bad("sac.hidden must list at least one non-empty layer".into());
        }
        if self.batch == 0 || self.buffer_capacity < self.batch {
            return super::bad(format!(
                "sac.batch = {} must be ≥ 1 and ≤ sac.buffer_capacity = {}",
                self.batch, self.buffer_capacity
            ));
        }
        if self.log_std_min.is_nan()
            || self.log_std_max.is_nan()
            || self.log_std_min >= self.log_std_max
        {
            return super::bad(format!(
                "sac.log_std_min = {} must be below sac.log_std_max = {}",
                self.log_std_min, self.log_std_max
            ));
        }
        if self.target_entropy.is_some_and(|h| !h.is_finite()) {
            return super::bad("sac.target_entropy must be finite".into());
        }
        Ok(())
    }
}
