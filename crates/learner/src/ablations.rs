//! MCP's Figure 2a ablations that need code of their own: the value-based planner, a critic
//! learned by TD on the dataset with the current reward r_t whose Q(s, a') replaces the
//! model return Q̃ in step 4(b). The other three are switches of the main path: no E1
//! (`mcp.lambda1 = 0`), no E2 (`mcp.lambda2 = 0`), no relative performance
//! (`mcp.relative = false`, in `conservative_update`).

use crate::data::{normal_tensor, sample_indices};
use crate::error::{Result, finite};
use crate::mcp::Mcp;
use crate::nets::{EnsMlp, scalar, tensor2};
use crate::optim::{normalised_ascent, soft_update};
use crate::rollout::reward_of;
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::Tensor;
use std::collections::BTreeMap;

/// Learned critic for `planner = "value"`.
pub(crate) struct Critic {
    pub q: EnsMlp,
    pub target: EnsMlp,
    pub optim: ModuleOptimizer,
}

impl std::fmt::Debug for Critic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Critic")
            .field("q", &self.q)
            .finish_non_exhaustive()
    }
}

impl Mcp {
    /// Step 4(b)'s objective under `planner = "value"`: the critic's Q(s, a') (no parameter
    /// gradient into it) in place of Q̃, with the same scale-free ascent.
    pub(crate) fn value_planner_objective(&self, s: Tensor<2>, a: Tensor<2>) -> (Tensor<1>, f64) {
        let b = s.dims()[0];
        let dev = self.device.clone();
        let critic = self.critic.as_ref().map(|c| c.q.clone().no_grad());
        let q = critic.map(|c| {
            c.forward(Tensor::cat(vec![s, a], 1).unsqueeze_dim(0))
                .reshape([b])
        });
        normalised_ascent(q.unwrap_or_else(|| Tensor::zeros([b], &dev)))
    }

    /// TD update of the critic for `planner = "value"`: Q(s,a) ← r_t(s,a) + γ(1−done)·Q̄(s',a'~π).
    pub fn critic_update(&mut self) -> Result<BTreeMap<String, f64>> {
        let m = self.cfg.mcp.clone();
        let b = m.batch;
        let (d, a) = (self.data.obs_dim, self.data.act_dim);
        let dev = self.device.clone();
        let inner = dev.clone().inner();
        let idx = sample_indices(self.data.n, b, &mut self.rng);
        let s = tensor2(self.data.gather_obs(&idx), b, d, &inner);
        let act = tensor2(self.data.gather_act(&idx), b, a, &inner);
        let s2 = tensor2(self.data.gather_next_obs(&idx), b, d, &inner);
        let not_done: Vec<f32> = idx
            .iter()
            .map(|&i| if self.data.terminal[i] { 0.0 } else { 1.0 })
            .collect();
        let not_done = Tensor::<1>::from_floats(not_done.as_slice(), &inner);
        let r = reward_of(&self.frozen_inner.reward, s.clone(), act.clone());
        let a2 = self
            .policy
            .valid()
            .sample(s2.clone(), normal_tensor(b, a, &mut self.rng, &inner))
            .action;
        let Some(critic) = self.critic.as_mut() else {
            return Ok(BTreeMap::new());
        };
        let q_next = critic
            .target
            .forward(Tensor::cat(vec![s2, a2], 1).unsqueeze_dim(0))
            .reshape([b]);
        let y = Tensor::<1>::from_inner(r + q_next.mul_scalar(m.gamma) * not_done);
        let q = critic
            .q
            .forward(Tensor::from_inner(Tensor::cat(vec![s, act], 1)).unsqueeze_dim(0))
            .reshape([b]);
        let loss = (q - y).powi_scalar(2).mean();
        let value = finite(self.step, "critic_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &critic.q);
        critic.q = critic.optim.step(m.critic_lr, critic.q.clone(), grads);
        critic.target = soft_update(&critic.target, &critic.q.valid(), m.target_tau);
        Ok(BTreeMap::from([("critic_loss".to_string(), value)]))
    }
}
