//! **mcp-datagen** — medium-replay data the way the paper's were made: SAC learns a task
//! online, through the sim-bridge, and everything it saw is written as a dataset once a stop
//! rule is met (Meta-World: a rolling episode success; MuJoCo: a rolling return).
//!
//! - The agent ([`mcp_learner::Sac`]) is in Rust on burn; the K = workers × envs_per_worker
//!   environments are Python workers ([`mcp_sim_bridge::EnvPool`]), all stepped in one batch.
//! - Episode `e` starts from reset seed [`episode_seed`]`(seed, e)`; a terminated episode's
//!   last transition is terminal, a time-limit truncation is a timeout (bootstrapped).
//! - The run is checkpointed every `checkpoint_every` environment steps ([`checkpoint`]):
//!   the agent's whole state, the stream of the actions, and the transitions since the last
//!   checkpoint as a chunk of their own, so a save costs what was added, not the buffer. A
//!   resumed run resets each unfinished episode with its seed and replays its recorded
//!   actions, checking every observation bit for bit, so it continues exactly where the saved
//!   run stood: the same command, interrupted or not, writes the same dataset.
//! - The dataset holds every finished episode in the order they started; the at most K
//!   episodes still running at the stop are left out (they have no end flag).

pub mod checkpoint;
mod generator;

use mcp_learner::config::{SacConfig, layered};
use serde::{Deserialize, Serialize};

pub use generator::{Generator, Outcome, Status, StopReason, episode_seed};

/// Everything that can go wrong generating data.
#[derive(Debug, thiserror::Error)]
pub enum GenError {
    #[error("invalid generator config: {0}")]
    Config(String),
    #[error(transparent)]
    Bridge(#[from] mcp_sim_bridge::BridgeError),
    #[error(transparent)]
    Learner(#[from] mcp_learner::LearnerError),
    #[error(transparent)]
    Data(#[from] mcp_dataset::DataError),
    #[error("checkpoint {path}: {problem}")]
    Checkpoint { path: String, problem: String },
    #[error(
        "resuming: env {env} did not replay its unfinished episode {episode} (seed {seed}) \
         deterministically at step {step}: {detail}"
    )]
    Replay {
        env: usize,
        episode: u64,
        seed: u64,
        step: usize,
        detail: String,
    },
    #[error("i/o on {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

pub type Result<T, E = GenError> = std::result::Result<T, E>;

/// When the generator stops and writes its buffer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StopRule {
    /// Stop once the success rate of the last `window` finished episodes reaches this
    /// (Meta-World tasks; 0.5 when neither target is set, the paper's "around 50 %").
    pub success: Option<f64>,
    /// Stop once the mean return of the last `window` finished episodes reaches this
    /// (tasks without a success flag, e.g. MuJoCo's Ant and Humanoid).
    #[serde(rename = "return")]
    pub return_: Option<f64>,
    /// Finished episodes the rolling figures are taken over.
    pub window: usize,
}

impl Default for StopRule {
    fn default() -> Self {
        Self {
            success: None,
            return_: None,
            window: 20,
        }
    }
}

/// A SAC data-generation run (TOML + `--set`, like the learner's config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GenConfig {
    /// Python worker processes.
    pub workers: usize,
    /// Environments per worker; K = workers × envs_per_worker step in one batch.
    pub envs_per_worker: usize,
    /// The run stops here whatever the stop rule says (the summary says which ended it).
    pub max_env_steps: u64,
    /// Environment steps between checkpoints.
    pub checkpoint_every: u64,
    pub stop: StopRule,
    pub sac: SacConfig,
}

impl Default for GenConfig {
    fn default() -> Self {
        Self {
            workers: 2,
            envs_per_worker: 1,
            max_env_steps: 1_000_000,
            checkpoint_every: 25_000,
            stop: StopRule::default(),
            sac: SacConfig::default(),
        }
    }
}

impl GenConfig {
    /// Defaults, then a TOML document, then dotted `key=value` overrides; validated.
    pub fn resolve(toml_text: Option<&str>, overrides: &[String]) -> Result<Self> {
        let cfg: Self = layered(&Self::default(), toml_text, overrides)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        self.sac.validate()?;
        let bad = |m: String| Err(GenError::Config(m));
        if self.workers == 0 || self.envs_per_worker == 0 {
            return bad("workers and envs_per_worker must be ≥ 1".into());
        }
        if self.max_env_steps == 0 || self.checkpoint_every == 0 || self.stop.window == 0 {
            return bad("max_env_steps, checkpoint_every and stop.window must be ≥ 1".into());
        }
        if self.stop.success.is_some() && self.stop.return_.is_some() {
            return bad("set one stop target: stop.success (Meta-World) or stop.return".into());
        }
        if self.stop.success.is_some_and(|s| !(0.0..=1.0).contains(&s)) {
            return bad("stop.success must be in [0, 1]".into());
        }
        if self.stop.return_.is_some_and(|r| !r.is_finite()) {
            return bad("stop.return must be finite".into());
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# config not serialisable: {e}"))
    }
}

/// The stop target a run on an env of `kind` (`metaworld` or `gymnasium`) uses.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// Rolling episode success ≥ this.
    Success(f64),
    /// Rolling mean return ≥ this.
    Return(f64),
    /// Only `max_env_steps` stops the run.
    None,
}

impl StopRule {
    /// The target for an env of `kind`: a success target needs a success flag (Meta-World).
    pub fn target(&self, kind: &str) -> Result<Target> {
        match (self.success, self.return_, kind) {
            (Some(_), _, k) if k != "metaworld" => Err(GenError::Config(format!(
                "stop.success needs a task with a success flag (Meta-World); this one is {k}: \
                 set stop.return instead"
            ))),
            (Some(s), _, _) => Ok(Target::Success(s)),
            (None, Some(r), _) => Ok(Target::Return(r)),
            (None, None, "metaworld") => Ok(Target::Success(0.5)),
            (None, None, _) => Ok(Target::None),
        }
    }
}
