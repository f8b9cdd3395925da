//! Behaviour cloning with MCP's policy network — the yardstick a dataset must beat to tell
//! methods apart (SPEC §4: if BC already solves it, the data cannot separate MCP from others).
//!
//! Loss: mean‖tanh(μ(s)) − a‖² over dataset (s, a), Adam.

use crate::config::LearnerConfig;
use crate::data::{TrainData, sample_indices};
use crate::error::{Result, finite};
use crate::mcp::stream;
use crate::nets::{Policy, scalar, tensor2};
use crate::progress::Progress;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, activation};

/// Train a policy by behaviour cloning for `steps` Adam steps (learning rate `lr`) of
/// `cfg.mcp.batch` transitions; `on_snapshot(step, policy)` runs every `every` steps and at
/// the end.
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
    let m = &cfg.mcp;
    let mut rng = stream(cfg.seed, 4);
    let mut policy = Policy::new(
        data.obs_dim,
        data.act_dim,
        &m.policy_hidden,
        m.policy_activation,
        (m.log_std_min, m.log_std_max),
        &mut rng,
        device,
    );
    let mut optim = AdamConfig::new().with_epsilon(m.adam_eps as f32).init();
    for step in 0..steps {
        let idx = sample_indices(data.n, m.batch, &mut rng);
        let s = tensor2(data.gather_obs(&idx), m.batch, data.obs_dim, device);
        let a = tensor2(data.gather_act(&idx), m.batch, data.act_dim, device);
        let (mean, _) = policy.forward(s);
        let loss = (activation::tanh(mean) - a)
            .powi_scalar(2)
            .sum_dim(1)
            .mean();
        let value = finite(step, "bc_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &policy);
        policy = optim.step(lr, policy, grads);
        if step.is_multiple_of(200) || step + 1 == steps {
            progress.update("bc", step + 1, steps, &format!("loss {value:.4}"));
        }
        if (step + 1).is_multiple_of(every.max(1)) || step + 1 == steps {
            on_snapshot(step + 1, &policy)?;
        }
    }
    progress.finish("bc");
    Ok(policy)
}
