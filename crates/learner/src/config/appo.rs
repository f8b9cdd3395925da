//! APPO's config: the practical algorithm of Kang & Oh (2025), twin Q, V and π against the
//! learned reward r̂ (paper Table 5).

use crate::error::LearnerError;
use crate::nets::Activation;
use serde::{Deserialize, Serialize};

/// APPO (Kang & Oh, ICLR 2025), practical form, with the paper's Table 5 values: Q, V, π
/// 3×256 LeakyReLU, Adam 3e-4 for Q and V, 3e-5 for π, 256 transitions and 16 trajectory
/// pairs per batch, target τ 0.001, γ 0.99. r̂ is the `reward` section's ensemble (the one MR
/// fits). λ and the temperature's settings are not in the table; they are this
/// implementation's choices (ARCHITECTURE.md, departures). The run's step count is
/// `iql.steps` (every baseline's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AppoConfig {
    pub hidden: Vec<usize>,
    pub activation: Activation,
    /// Learning rate of Q and V (the adversary).
    pub lr: f64,
    /// Learning rate of π (the policy player, on the slower time scale).
    pub pi_lr: f64,
    /// Transitions per step (L_adv, V and π).
    pub batch: usize,
    /// Unlabelled segment pairs (τ⁰, τ¹) per step for the trajectory-pair ℓ₁ term.
    pub traj_batch: usize,
    pub gamma: f64,
    /// Soft update of the twin target Q̄ that V is regressed to.
    pub target_tau: f64,
    /// λ of L_Q = λ·L_adv + E: the weight of the adversary's pessimism
    /// E_B[Q(s, π(s)) − Q(s, a)] against the ℓ₁ tie to r̂'s segment differences.
    pub lambda: f64,
    /// The policy player's initial temperature α (log α = 0).
    pub init_alpha: f64,
    /// The target entropy H̄ α is tuned to; `None`: −|A| (SAC's).
    pub target_entropy: Option<f64>,
}

impl Default for AppoConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256; 3],
            activation: Activation::LeakyRelu,
            lr: 3e-4,
            pi_lr: 3e-5,
            batch: 256,
            traj_batch: 16,
            gamma: 0.99,
            target_tau: 0.001,
            lambda: 1.0,
            init_alpha: 1.0,
            target_entropy: None,
        }
    }
}

impl AppoConfig {
    pub fn validate(&self) -> Result<(), LearnerError> {
        let ap = self;
        super::non_negative(&[("appo.lambda", ap.lambda)])?;
        super::positive(&[
            ("appo.lr", ap.lr),
            ("appo.pi_lr", ap.pi_lr),
            ("appo.init_alpha", ap.init_alpha),
        ])?;
        if !(0.0..=1.0).contains(&ap.gamma) || !(0.0..=1.0).contains(&ap.target_tau) {
            return super::bad("appo.gamma and appo.target_tau must be in [0, 1]".into());
        }
        if ap.hidden.is_empty() || ap.batch == 0 || ap.traj_batch == 0 {
            return super::bad("appo: hidden, batch and traj_batch must be non-empty".into());
        }
        Ok(())
    }
}
