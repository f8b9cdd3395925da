//! Behaviour cloning — the yardstick a dataset must beat to tell methods apart (SPEC §4: if BC
//! already solves it, the data cannot separate MCP from others).
//!
//! BC is IQL's policy extraction with every advantage weight 1 ([`Algorithm::Bc`]): the same
//! actor (N(tanh μ(s), σ²), σ state-independent and trained), the same loss on the dataset
//! actions' log-likelihood, the same learning-rate schedule. So Oracle − BC on one dataset is
//! what the advantage weighting, and nothing else, adds.

use crate::config::{Algorithm, LearnerConfig};
use crate::data::TrainData;
use crate::error::Result;
use crate::iql::{Iql, QObjective};
use crate::nets::Policy;
use crate::progress::Progress;
use burn::tensor::Device;

/// Train a policy by behaviour cloning for `steps` steps of `cfg.iql.batch` transitions at
/// learning rate `lr` (annealed as `cfg.iql.actor_cosine` says); `on_snapshot(step, policy)`
/// runs every `every` steps and at the end.
#[allow(clippy::too_many_arguments)]
pub fn behaviour_cloning(
    cfg: &LearnerConfig,
    data: &TrainData,
    steps: u64,
    lr: f64,
    every: u64,
    device: &Device,
    progress: &mut dyn Progress,
    on_snapshot: &mut dyn FnMut(u64, &Policy) -> Result<()>,
) -> Result<Policy> {
    let mut cfg = cfg.clone();
    cfg.algorithm = Algorithm::Bc;
    cfg.iql.steps = steps;
    cfg.iql.lr = lr;
    let mut run = Iql::new(cfg, data.clone(), QObjective::Clone, device.clone())?;
    while run.step_count() < steps {
        let m = run.train_step()?;
        let step = m.step;
        if step.is_multiple_of(200) || step == steps {
            let loss = m.values.get("pi_loss").copied().unwrap_or(f64::NAN);
            progress.update("bc", step, steps, &format!("loss {loss:.4}"));
        }
        if step.is_multiple_of(every.max(1)) || step == steps {
            on_snapshot(step, run.policy())?;
        }
    }
    progress.finish("bc");
    Ok(run.policy().clone())
}
