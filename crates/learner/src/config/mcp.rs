//! Step 3 — the MCP loop's config: the conservative model update (a) and the policy
//! update (b), with the paper's Table 6 defaults.

use crate::error::LearnerError;
use crate::nets::Activation;
use serde::{Deserialize, Serialize};

/// Which segment pairs E1 compares r against r̂ on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum E1Pairs {
    /// Random 25-step dataset segments (the authors' code).
    Random,
    /// The labelled preference pairs.
    Labelled,
}

/// The divergence E2 between P and P̂.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum E2Kind {
    /// Gaussian KL(P ‖ P̂) summed over state dims.
    Kl,
    /// |log P(s'|s,a) − log P̂(s'|s,a)| at the dataset s'.
    AbsLoglik,
    /// log P̂(s'|s,a) − log P(s'|s,a) at the dataset s', signed: the paper's §5.1 E2 for
    /// KNR (with P̂ the MLE it is ≥ 0 in expectation up to the ridge term; for KNR's fixed ζ²
    /// it is ‖(W − Ŵ)φ‖²/2ζ² in the data's feature covariance, plus that term).
    LoglikGap,
}

/// How the policy update gets its gradient.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyGrad {
    /// Back-propagate the model return through reparameterised actions and states.
    Reparam,
    /// The authors' code: mean-dynamics rollouts, standardised returns-to-go as advantage.
    Reinforce,
}

/// What scores a policy action in step 3(b).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Planner {
    /// The l-step model rollout return Q̃.
    Model,
    /// A critic learned by TD on the dataset with the current reward r_t (ablation, Fig. 2a).
    Value,
}

/// How β_KL evolves over the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KlDecay {
    Constant,
    /// Linearly from `kl_coef` to 0 at the last step ("decremental" trust region, paper G.3).
    Linear,
}

/// Which policy the run outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputPolicy {
    /// π_T (Algorithm 2 line 6).
    Last,
    /// Algorithm 1's uniform mixture of the iterates, kept at the scheduled snapshot steps:
    /// each snapshot carries the iterates so far and evaluators draw one per episode
    /// (reported beside the last iterate).
    Mixture,
}

/// Step 3 — the MCP loop: conservative model update (a) and policy update (b).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct McpConfig {
    /// T, gradient steps of the policy.
    pub steps: u64,
    /// λ1 (reward deviation E1), λ2 (dynamics deviation E2), λb (behaviour cloning).
    pub lambda1: f64,
    pub lambda2: f64,
    pub lambda_b: f64,
    /// l, model rollout length.
    pub rollout_len: usize,
    /// h, sub-trajectory length of τ_sub.
    pub sub_len: usize,
    /// Start states B of the model update and transitions of the policy batch.
    pub batch: usize,
    /// Segment pairs per E1 batch, and their length.
    pub e1_batch: usize,
    pub segment_len: usize,
    pub model_lr: f64,
    pub policy_lr: f64,
    /// Run (a) every this many steps (authors' code: 50; 1 is Algorithm 2 read literally).
    pub model_update_period: u64,
    pub e1_pairs: E1Pairs,
    pub e2: E2Kind,
    /// Keep the −R_sub term (false: the "no relative performance" ablation).
    pub relative: bool,
    /// Compare per-step means, R_eval/l − R_sub/h (default), instead of the sums. With l ≠ h
    /// (3 and 5 by default) the sums are not invariant to a constant shift of r: raising r by
    /// c lowers the loss by (h − l)·c, a direction E1 (differences of equal-length segments)
    /// cannot see, and Bradley–Terry rewards are only identified up to that constant. With
    /// the sums r drifted up all run and E2 exploded; lever-pull, seed 0, λb = 3: 34 % at 10k
    /// with the sums, 60 % per step (docs/RESULTS.md, "MCP on lever-pull").
    pub relative_per_step: bool,
    pub policy_grad: PolicyGrad,
    pub planner: Planner,
    /// β_KL, π_old refresh period, and decay.
    pub kl_coef: f64,
    pub kl_refresh: u64,
    pub kl_decay: KlDecay,
    pub policy_hidden: Vec<usize>,
    pub policy_activation: Activation,
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// Critic for `planner = "value"`.
    pub critic_hidden: Vec<usize>,
    pub critic_lr: f64,
    pub gamma: f64,
    pub target_tau: f64,
    /// Adam ε (PyTorch's 1e-8; burn's own default is 1e-5).
    pub adam_eps: f64,
    pub output: OutputPolicy,
    /// Whether the conservative update (a) may move P's log-variance soft bounds. They are a
    /// device of the MLE fit (trained there with their 0.01 penalty); (a) has no such
    /// penalty, so when trainable the adversary can widen P's noise at will.
    pub adversary_logvar_bounds: bool,
}

impl Default for McpConfig {
    fn default() -> Self {
        Self {
            steps: 100_000,
            lambda1: 1.0,
            lambda2: 0.01,
            lambda_b: 1.0,
            rollout_len: 3,
            sub_len: 5,
            batch: 256,
            e1_batch: 256,
            segment_len: 25,
            model_lr: 3e-4,
            policy_lr: 1e-4,
            model_update_period: 50,
            e1_pairs: E1Pairs::Random,
            e2: E2Kind::Kl,
            relative: true,
            relative_per_step: true,
            policy_grad: PolicyGrad::Reparam,
            planner: Planner::Model,
            kl_coef: 1.0,
            kl_refresh: 2,
            kl_decay: KlDecay::Linear,
            policy_hidden: vec![256; 3],
            policy_activation: Activation::Relu,
            log_std_min: -5.0,
            log_std_max: 2.0,
            critic_hidden: vec![256; 2],
            critic_lr: 3e-4,
            gamma: 0.99,
            target_tau: 0.005,
            adam_eps: 1e-8,
            output: OutputPolicy::Last,
            adversary_logvar_bounds: true,
        }
    }
}

impl McpConfig {
    pub fn validate(&self) -> Result<(), LearnerError> {
        let m = self;
        if m.rollout_len == 0
            || m.sub_len == 0
            || m.batch == 0
            || m.e1_batch == 0
            || m.segment_len == 0
        {
            return super::bad(
                "mcp: rollout_len, sub_len, batch, e1_batch, segment_len must be ≥ 1".into(),
            );
        }
        if m.model_update_period == 0 || m.kl_refresh == 0 {
            return super::bad("mcp: model_update_period and kl_refresh must be ≥ 1".into());
        }
        super::non_negative(&[
            ("mcp.lambda1", m.lambda1),
            ("mcp.lambda2", m.lambda2),
            ("mcp.lambda_b", m.lambda_b),
            ("mcp.kl_coef", m.kl_coef),
        ])?;
        super::positive(&[
            ("mcp.model_lr", m.model_lr),
            ("mcp.policy_lr", m.policy_lr),
            ("mcp.critic_lr", m.critic_lr),
        ])?;
        if m.log_std_min >= m.log_std_max {
            return super::bad("mcp.log_std_min must be below log_std_max".into());
        }
        if m.policy_grad == PolicyGrad::Reinforce && m.planner == Planner::Value {
            return super::bad("mcp.policy_grad = \"reinforce\" needs planner = \"model\"".into());
        }
        Ok(())
    }
}
