//! Message types. Each implements [`Message`](crate::Message), whose `validate` rejects
//! values that decode fine but make no sense (NaN rates, mismatched lengths, …).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::keys::{Id, NodeRole};

/// Hidden-layer activation of a network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Relu,
    LeakyRelu,
    Tanh,
}

/// How a policy network's outputs become an action distribution. The mean action, `tanh(μ)`,
/// is the same for every head; they differ in where the noise enters and where σ comes from.
/// (A variant is only ever appended: an older peer then refuses a snapshot with a head it
/// does not know instead of misreading it.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PolicyHead {
    /// MCP's policy (SPEC §2 step 3b): the network gives μ and a state-dependent log σ,
    /// `a = tanh(μ + σε)`.
    #[default]
    TanhGaussian,
    /// The standard IQL actor (CORL's `GaussianPolicy`), also BC's: the network gives μ, a
    /// state-independent parameter gives log σ, `a = clip(tanh(μ) + σε, −1, 1)`.
    TanhMeanGaussian,
    /// A deterministic policy (DPPO's): the network gives μ and the action is `tanh(μ)`,
    /// with no noise to sample, so its stochastic evaluation is its deterministic one.
    TanhDeterministic,
}

impl PolicyHead {
    /// Whether the head has no noise to sample: its sampled play is its mean-action play.
    pub fn is_deterministic(self) -> bool {
        self == Self::TanhDeterministic
    }
}

/// The policy network's architecture: everything an evaluator needs to rebuild it from a
/// snapshot alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyArch {
    pub obs_dim: u32,
    pub act_dim: u32,
    pub hidden: Vec<u32>,
    pub activation: Activation,
    /// Bounds applied to the log-std (the network's output or the parameter).
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// Which action distribution the outputs parameterise.
    pub head: PolicyHead,
}

/// Dataset statistics used to z-normalise observations: `(s − mean) / std`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// A policy snapshot published by a learner (bincode).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySnapshot {
    pub run_id: Id,
    /// Gradient step at which the snapshot was taken.
    pub step: u64,
    /// Whether this step is on the evaluation schedule (every evaluation must happen).
    pub scheduled: bool,
    /// Algorithm that produced it (`mcp`, `iql`, …), for display.
    pub algorithm: String,
    /// Task the run trains on (a Meta-World or gymnasium id), so evaluators open the same env.
    pub task: String,
    pub arch: PolicyArch,
    pub norm: NormStats,
    /// Format of `weights`, e.g. `burn-record-bin-f32`.
    pub weights_format: String,
    pub weights: Vec<u8>,
    pub created_unix_ms: u64,
    /// Algorithm 1's output as a uniform mixture of iterates (`mcp.output = "mixture"`): the
    /// weights of every iterate kept so far — π at each scheduled snapshot step after 0, this
    /// one's included — in `arch` and `weights_format`. Empty when the run outputs its last
    /// iterate.
    pub mixture: Vec<Vec<u8>>,
}

/// Live training metrics of a run (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingMetrics {
    pub run_id: Id,
    pub step: u64,
    pub total_steps: u64,
    /// Phase of the run: `reward_mle`, `dynamics_mle`, `mcp`, `done`, …
    pub phase: String,
    pub steps_per_s: f64,
    pub wall_s: f64,
    /// Scheduled snapshots are taken at step 0, every `snapshot_every` steps and at
    /// `total_steps`; 0 when the publisher does not say.
    #[serde(default)]
    pub snapshot_every: u64,
    /// Named scalar values (losses, E1, E2, …).
    pub values: BTreeMap<String, f64>,
}

impl TrainingMetrics {
    /// The steps of every scheduled snapshot of the run, when the schedule is known.
    pub fn schedule(&self) -> Option<Vec<u64>> {
        (self.snapshot_every > 0).then(|| {
            let mut v: Vec<u64> = (0..=self.total_steps)
                .step_by(self.snapshot_every as usize)
                .collect();
            if v.last() != Some(&self.total_steps) {
                v.push(self.total_steps);
            }
            v
        })
    }
}

/// Episode rules of SPEC §5. Every evaluation plays each episode twice, with the mean action
/// (deterministic) and with sampled actions (stochastic), whatever the protocol; the
/// protocol says when an episode ends and how many are played by default. Success (the
/// flag set at any step) counts the same under both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EvalProtocol {
    /// Authors' code: 100 episodes, each stopped at its first success flag.
    #[default]
    Authors,
    /// LiRE: 50 episodes, each run to the horizon (returns over the full episode).
    Lire,
}

impl EvalProtocol {
    pub fn default_episodes(self) -> u32 {
        match self {
            EvalProtocol::Authors => 100,
            EvalProtocol::Lire => 50,
        }
    }

    /// Whether an episode stops at its first success (authors) or runs to the horizon (LiRE).
    pub fn stop_at_success(self) -> bool {
        matches!(self, EvalProtocol::Authors)
    }
}

/// A request to evaluate a snapshot (bincode).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRequest {
    pub run_id: Id,
    pub step: u64,
    pub protocol: EvalProtocol,
    pub episodes: u32,
    pub seed: u64,
}

/// What an [`EvalClaim`] says about a snapshot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClaimKind {
    /// "I would like to evaluate it": concurrent proposals are settled by rank.
    Propose,
    /// "I am evaluating it": final while the evaluator is alive.
    Started,
    /// "I am not evaluating it after all" (lost the rank, shut down, or cannot evaluate it).
    Release,
}

/// An evaluator's claim on a snapshot, so that M evaluators evaluate each snapshot once
/// (the protocol is described in `crates/evaluator/src/ledger.rs`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalClaim {
    pub run_id: Id,
    pub step: u64,
    pub evaluator_id: Id,
    pub kind: ClaimKind,
    pub unix_ms: u64,
}

/// The result of evaluating one snapshot (JSON): the same `episodes` reset seeds played with
/// the mean action (the score: `success_rate`, `mean_return`, `episode_lengths`) and with
/// sampled actions (`stochastic_*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    pub run_id: Id,
    pub step: u64,
    pub protocol: EvalProtocol,
    pub episodes: u32,
    /// Fraction of successful episodes with the mean action, in [0, 1].
    pub success_rate: f64,
    pub mean_return: f64,
    pub episode_lengths: Vec<u32>,
    /// The same with actions sampled from the policy (noise per episode).
    pub stochastic_success_rate: f64,
    pub stochastic_mean_return: f64,
    pub stochastic_episode_lengths: Vec<u32>,
    pub wall_s: f64,
    pub evaluator_id: Id,
    /// Seed of the episode resets (episode `i` resets with `seed·1_000_003 + i`).
    pub seed: u64,
    /// When the snapshot was created and when its evaluation started (Unix ms), so the
    /// publish→evaluation latency can be read off every result.
    pub snapshot_unix_ms: u64,
    pub started_unix_ms: u64,
    /// The snapshot's mixture of iterates on the same reset seeds, one member drawn uniformly
    /// per episode; `None` when the snapshot carries no mixture.
    pub mixture: Option<MixtureResult>,
    /// What the task is scored by: success rate (Meta-World) or average total return (tasks
    /// without a success flag). Records written before it existed read as success.
    #[serde(default)]
    pub score_by: ScoreBy,
}

/// What a task's evaluations are scored by: Meta-World tasks by success rate (the paper's
/// Table 2), tasks without a success flag (gymnasium's Ant and Humanoid, Table 8) by average
/// total return. Every result carries both figures and says which one is its score.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScoreBy {
    #[default]
    Success,
    Return,
}

impl ScoreBy {
    /// The deterministic (mean action) score of a result.
    pub fn deterministic(self, r: &EvalResult) -> f64 {
        match self {
            ScoreBy::Success => r.success_rate,
            ScoreBy::Return => r.mean_return,
        }
    }

    /// The stochastic (sampled action) score of a result.
    pub fn stochastic(self, r: &EvalResult) -> f64 {
        match self {
            ScoreBy::Success => r.stochastic_success_rate,
            ScoreBy::Return => r.stochastic_mean_return,
        }
    }

    /// The deterministic score of a result's mixture of iterates.
    pub fn mixture(self, m: &MixtureResult) -> f64 {
        match self {
            ScoreBy::Success => m.success_rate,
            ScoreBy::Return => m.mean_return,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ScoreBy::Success => "success",
            ScoreBy::Return => "return",
        }
    }

    pub fn is_success(&self) -> bool {
        *self == ScoreBy::Success
    }
}

/// A mixture of iterates evaluated: episode `i` is played (both ways) by the member a stream
/// seeded by (seed, step, i) draws, so the draw does not depend on the evaluator's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixtureResult {
    pub members: u32,
    /// Episodes each member played, in member order.
    pub picks: Vec<u32>,
    pub success_rate: f64,
    pub mean_return: f64,
    pub stochastic_success_rate: f64,
    pub stochastic_mean_return: f64,
}

/// A scalar value of a trial's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParamValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
}

/// One point of a sweep grid: config overrides (dotted field paths) and a seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialSpec {
    pub sweep_id: Id,
    pub trial_id: Id,
    pub seed: u64,
    pub params: BTreeMap<String, ParamValue>,
}

/// A worker asking for work (bincode, sent as a query).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeaseRequest {
    pub sweep_id: Id,
    pub worker_id: Id,
    /// Renew this lease instead of asking for a new one.
    pub renew: Option<Id>,
}

/// The coordinator's answer to a lease request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LeaseReply {
    Granted(Lease),
    Renewed {
        lease_id: Id,
        expires_unix_ms: u64,
    },
    /// Nothing pending right now; ask again later.
    NoWork,
    /// Every trial is done or failed.
    SweepFinished,
    Rejected {
        reason: String,
    },
}

/// A trial leased to one worker until `expires_unix_ms` (renewed while it runs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lease {
    pub lease_id: Id,
    pub worker_id: Id,
    pub trial: TrialSpec,
    pub attempt: u32,
    pub expires_unix_ms: u64,
}

/// How a trial ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum TrialOutcome {
    /// Score = mean of the last 5 evaluations; curve = (step, score), the score being the
    /// success rate, or the return for a task scored by return (`score_by`).
    Done {
        /// Mean deterministic score of the last 5 evaluations, and its curve.
        score: f64,
        curve: Vec<(u64, f64)>,
        /// The same score with sampled actions (0 in journals written before both were kept).
        #[serde(default)]
        stochastic_score: f64,
        /// The same score of the mixture of iterates, when the run outputs one.
        #[serde(default)]
        mixture_score: Option<f64>,
        /// What the scores are: success rates (journals written before this existed) or
        /// average total returns.
        #[serde(default)]
        score_by: ScoreBy,
    },
    Failed {
        reason: String,
    },
}

/// A worker's report of a trial's outcome (bincode).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialResult {
    pub sweep_id: Id,
    pub trial_id: Id,
    pub lease_id: Id,
    pub worker_id: Id,
    pub outcome: TrialOutcome,
}

/// The coordinator's answer to a [`TrialResult`] (sent as a query): the result is in its
/// journal, or it was refused (a stale lease) and must not be sent again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ResultAck {
    Recorded,
    Refused { reason: String },
}

/// Live progress of a sweep (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepProgress {
    pub sweep_id: Id,
    pub total: u32,
    pub pending: u32,
    pub leased: u32,
    pub done: u32,
    pub failed: u32,
    pub best_trial: Option<Id>,
    pub best_score: Option<f64>,
    pub eta_s: Option<f64>,
}

/// A node's periodic heartbeat (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    pub node_id: Id,
    pub role: NodeRole,
    pub pid: u32,
    pub host: String,
    pub unix_ms: u64,
    /// What it is doing, e.g. `evaluating run-x@5000`, `idle`.
    pub status: String,
}

pub(crate) fn check(cond: bool, detail: impl FnOnce() -> String) -> Result<(), String> {
    if cond { Ok(()) } else { Err(detail()) }
}

pub(crate) fn finite(name: &str, v: f64) -> Result<(), String> {
    check(v.is_finite(), || format!("{name} is not finite ({v})"))
}

impl PolicyArch {
    pub(crate) fn validate(&self) -> Result<(), String> {
        check(self.obs_dim > 0 && self.obs_dim <= 1 << 16, || {
            format!("obs_dim {} out of range", self.obs_dim)
        })?;
        check(self.act_dim > 0 && self.act_dim <= 1 << 12, || {
            format!("act_dim {} out of range", self.act_dim)
        })?;
        check(!self.hidden.is_empty() && self.hidden.len() <= 16, || {
            format!("{} hidden layers", self.hidden.len())
        })?;
        check(self.hidden.iter().all(|&h| h > 0 && h <= 1 << 14), || {
            format!("hidden widths {:?} out of range", self.hidden)
        })?;
        finite("log_std_min", self.log_std_min.into())?;
        finite("log_std_max", self.log_std_max.into())?;
        check(self.log_std_min < self.log_std_max, || {
            "log_std_min must be below log_std_max".into()
        })
    }
}

impl NormStats {
    pub(crate) fn validate(&self, obs_dim: u32) -> Result<(), String> {
        check(
            self.mean.len() == obs_dim as usize && self.std.len() == obs_dim as usize,
            || {
                format!(
                    "normalisation stats have {} means and {} stds for obs_dim {obs_dim}",
                    self.mean.len(),
                    self.std.len()
                )
            },
        )?;
        check(self.mean.iter().all(|v| v.is_finite()), || {
            "non-finite mean".into()
        })?;
        check(self.std.iter().all(|v| v.is_finite() && *v > 0.0), || {
            "std must be finite and > 0".into()
        })
    }
}

impl PolicySnapshot {
    pub(crate) fn validate(&self) -> Result<(), String> {
        self.arch.validate()?;
        self.norm.validate(self.arch.obs_dim)?;
        check(!self.weights.is_empty(), || "no weights".into())?;
        check(self.mixture.iter().all(|w| !w.is_empty()), || {
            "an empty mixture member".into()
        })?;
        check(!self.task.is_empty(), || "no task".into())
    }
}

impl TrainingMetrics {
    pub(crate) fn validate(&self) -> Result<(), String> {
        check(self.step <= self.total_steps, || {
            format!("step {} > total_steps {}", self.step, self.total_steps)
        })?;
        check(
            self.steps_per_s.is_finite() && self.steps_per_s >= 0.0,
            || format!("steps_per_s {}", self.steps_per_s),
        )?;
        check(self.wall_s.is_finite() && self.wall_s >= 0.0, || {
            format!("wall_s {}", self.wall_s)
        })
        // `values` may legitimately hold NaN (a diverged loss is worth seeing).
    }
}

impl EvalRequest {
    pub(crate) fn validate(&self) -> Result<(), String> {
        check(self.episodes > 0 && self.episodes <= 100_000, || {
            format!("{} episodes", self.episodes)
        })
    }
}

impl EvalResult {
    pub(crate) fn validate(&self) -> Result<(), String> {
        check(self.episodes > 0, || "zero episodes".into())?;
        for (name, rate, ret, lengths) in [
            (
                "",
                self.success_rate,
                self.mean_return,
                &self.episode_lengths,
            ),
            (
                "stochastic_",
                self.stochastic_success_rate,
                self.stochastic_mean_return,
                &self.stochastic_episode_lengths,
            ),
        ] {
            check((0.0..=1.0).contains(&rate), || {
                format!("{name}success_rate {rate} outside [0, 1]")
            })?;
            finite(&format!("{name}mean_return"), ret)?;
            check(lengths.len() == self.episodes as usize, || {
                format!(
                    "{} {name}episode lengths for {} episodes",
                    lengths.len(),
                    self.episodes
                )
            })?;
        }
        if let Some(m) = &self.mixture {
            check(
                m.members > 0
                    && m.picks.len() == m.members as usize
                    && m.picks.iter().sum::<u32>() == self.episodes,
                || {
                    format!(
                        "mixture picks {:?} of {} members for {} episodes",
                        m.picks, m.members, self.episodes
                    )
                },
            )?;
            for (name, rate, ret) in [
                ("mixture success_rate", m.success_rate, m.mean_return),
                (
                    "mixture stochastic_success_rate",
                    m.stochastic_success_rate,
                    m.stochastic_mean_return,
                ),
            ] {
                check((0.0..=1.0).contains(&rate), || {
                    format!("{name} {rate} outside [0, 1]")
                })?;
                finite(name, ret)?;
            }
        }
        check(self.wall_s.is_finite() && self.wall_s >= 0.0, || {
            format!("wall_s {}", self.wall_s)
        })
    }
}

impl TrialSpec {
    pub(crate) fn validate(&self) -> Result<(), String> {
        for (k, v) in &self.params {
            check(!k.is_empty(), || "empty parameter name".into())?;
            if let ParamValue::Float(f) = v {
                finite(k, *f)?;
            }
        }
        Ok(())
    }
}

impl TrialResult {
    pub(crate) fn validate(&self) -> Result<(), String> {
        match &self.outcome {
            TrialOutcome::Done {
                score,
                curve,
                stochastic_score,
                mixture_score,
                ..
            } => {
                finite("score", *score)?;
                finite("stochastic_score", *stochastic_score)?;
                if let Some(m) = mixture_score {
                    finite("mixture_score", *m)?;
                }
                curve
                    .iter()
                    .try_for_each(|(_, v)| finite("curve value", *v))
            }
            TrialOutcome::Failed { .. } => Ok(()),
        }
    }
}

impl SweepProgress {
    pub(crate) fn validate(&self) -> Result<(), String> {
        check(
            self.pending + self.leased + self.done + self.failed == self.total,
            || "trial counts do not add up to total".into(),
        )
    }
}
