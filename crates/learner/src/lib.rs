//! **mcp-learner** — MCP (Model-based Conservative Planning, paper Algorithm 2) on burn.
//!
//! One module per step of Algorithm 2:
//! - [`reward_mle`] — line 2, learn r̂ from preferences (Bradley–Terry ensemble);
//! - [`dynamics_mle`] — line 3, learn P̂ (Gaussian ensemble of Δs, elites; or the §5
//!   structured models of [`dynamics_model`], KNR and factored);
//! - [`conservative_update`] — step 4(a), conservative model update of r, P;
//! - [`policy_update`] — step 4(b), policy update with BC weight λb and a KL trust region.
//!
//! Figure 2a's value-based planner is in [`ablations`]; what every learner shares is in
//! [`optim`] (Adam, soft updates, normalised ascent) and [`io`] (weights as bytes, atomic
//! writes).
//!
//! The paper's Table 2 baselines: [`iql`] (IQL for Oracle, MR and PT, and IPL's preference
//! objective for Q), [`pt`] (the preference-transformer reward model), [`dppo`] (a
//! preference predictor and a contrastive policy objective, no reward) and [`appo`] (a policy
//! against a model whose reward is reparameterised by its Q and V).
//!
//! [`sac`] is the online SAC whose replay buffer becomes a medium-replay dataset (the
//! environments are the caller's).
//!
//! [`mcp::Mcp`] holds a run's state and steps it; [`checkpoint`] saves and resumes it;
//! [`snapshot`] turns the policy into a wire snapshot and back. Algorithm code does no
//! networking and no file I/O beyond checkpoints.

pub mod ablations;
pub mod appo;
pub mod bc;
pub mod checkpoint;
pub mod config;
pub mod conservative_update;
pub mod data;
pub mod device;
pub mod dppo;
pub mod dynamics_mle;
pub mod dynamics_model;
pub mod error;
pub mod io;
pub mod iql;
pub mod mcp;
pub mod nets;
pub mod optim;
pub mod policy_update;
pub mod progress;
pub mod pt;
pub mod reward_mle;
pub mod rollout;
pub mod sac;
pub mod snapshot;
pub mod streams;
pub mod threads;
pub mod trainer;

pub use appo::Appo;
pub use config::{Algorithm, LearnerConfig};
pub use dppo::Dppo;
pub use error::{LearnerError, Result};
pub use iql::{Iql, QObjective};
pub use mcp::{Fitted, Mcp, Pretrained, pretrain, pretrain_from};
pub use sac::{Replay, Sac};
pub use trainer::{StepMetrics, Trainer};
