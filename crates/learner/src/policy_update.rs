//! Algorithm 2, step 4(b) — **Policy update** (every step):
//!
//! (ii) a batch of dataset (s, a), a' ~ π_t(·|s); (iii) π_loc maximises the model return
//! ⟨π, E_{P_t}[r_t(τ)|s, ·]⟩ − λb (a' − a)²; (iv) the KL to π_old keeps it in a trust region
//! (mirror descent, Algorithm 1 line 6):
//!
//! loss = −Q̃.mean()/mean|Q̃| + λb·mean‖a' − a‖² + β_KL·KL(π(·|s) ‖ π_old(·|s))

use crate::config::{Planner, PolicyGrad};
use crate::data::{normal_tensor, sample_indices};
use crate::error::{Result, finite};
use crate::mcp::Mcp;
use crate::nets::{PolicySample, gaussian_kl, scalar, tensor2};
use crate::optim::normalised_ascent;
use crate::rollout::{EliteAssignment, model_step, reward_of, rollout_return};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use std::collections::BTreeMap;

impl Mcp {
    pub fn policy_update(&mut self) -> Result<BTreeMap<String, f64>> {
        let m = self.cfg.mcp.clone();
        let l = m.rollout_len;
        if self.step.is_multiple_of(m.kl_refresh) {
            self.policy_old = self.policy.valid();
        }
        let (s, a_data, first) = self.policy_batch();

        let (objective, q_mean) = match (m.policy_grad, m.planner) {
            (PolicyGrad::Reparam, Planner::Model) => {
                let q = self.model_return(s.clone(), first.action.clone(), l);
                normalised_ascent(q)
            }
            (PolicyGrad::Reparam, Planner::Value) => {
                self.value_planner_objective(s.clone(), first.action.clone())
            }
            (PolicyGrad::Reinforce, _) => self.reinforce_objective(s.clone(), &first, l),
        };

        // λb·mean‖a' − a‖²: TD3-BC-style behaviour cloning towards the dataset action.
        let bc = (first.action.clone() - a_data)
            .powi_scalar(2)
            .sum_dim(1)
            .mean();
        // β_KL·KL(π ‖ π_old) of the pre-tanh Gaussians (equal to that of the squashed ones).
        let (mean_old, log_std_old) = self.policy_old.forward(s.inner());
        let kl = gaussian_kl(
            first.mean.clone(),
            first.log_std.clone(),
            Tensor::from_inner(mean_old),
            Tensor::from_inner(log_std_old),
        )
        .mean();
        let beta = self.kl_coef();
        let loss =
            objective.clone() + bc.clone().mul_scalar(m.lambda_b) + kl.clone().mul_scalar(beta);

        let step = self.step;
        let mut out = BTreeMap::new();
        out.insert(
            "policy_loss".into(),
            finite(step, "policy_loss", scalar(loss.clone()))?,
        );
        out.insert("q_model".into(), finite(step, "q_model", q_mean)?);
        out.insert("bc".into(), finite(step, "bc", scalar(bc))?);
        out.insert("kl".into(), finite(step, "kl", scalar(kl))?);
        out.insert("beta_kl".into(), beta);
        let grads = GradientsParams::from_grads(loss.backward(), &self.policy);
        let policy = self.policy.clone();
        self.policy = self.policy_optim.step(m.policy_lr, policy, grads);
        Ok(out)
    }

    /// Model return Q̃ of a' ~ π and the BC distance mean‖a' − a‖² on the batch that random
    /// stream `seed` draws (the run's stream is untouched). Diagnostics and tests.
    pub fn probe_policy(&mut self, seed: u64) -> (f64, f64) {
        let saved = std::mem::replace(
            &mut self.rng,
            crate::streams::stream(seed, crate::streams::POLICY_PROBE),
        );
        let l = self.cfg.mcp.rollout_len;
        let (s, a_data, first) = self.policy_batch();
        let q = scalar(self.model_return(s, first.action.clone(), l).mean());
        let bc = scalar((first.action - a_data).powi_scalar(2).sum_dim(1).mean());
        self.rng = saved;
        (q, bc)
    }

    /// Step (b)(ii): a batch of dataset (s, a) and a' ~ π_t(·|s), reparameterised.
    fn policy_batch(&mut self) -> (Tensor<2>, Tensor<2>, PolicySample) {
        let b = self.cfg.mcp.batch;
        let (d, a) = (self.data.obs_dim, self.data.act_dim);
        let dev = self.device.clone();
        let idx = sample_indices(self.data.n, b, &mut self.rng);
        let s = tensor2(self.data.gather_obs(&idx), b, d, &dev);
        let a_data = tensor2(self.data.gather_act(&idx), b, a, &dev);
        let first = self
            .policy
            .sample(s.clone(), normal_tensor(b, a, &mut self.rng, &dev));
        (s, a_data, first)
    }

    /// Q̃(s, a') = Σ_{k<l} r_t(s_k, a_k) along an l-step rollout under P_t from (s, a'),
    /// reparameterised so the gradient reaches π through every action and state.
    fn model_return(&mut self, s0: Tensor<2>, a0: Tensor<2>, l: usize) -> Tensor<1> {
        let (r, p) = (&self.frozen.reward, &self.frozen.dynamics);
        rollout_return(
            &self.policy,
            r,
            p,
            &self.scale,
            s0,
            Some(a0),
            l,
            &mut self.rng,
        )
    }

    /// The authors' REINFORCE variant: l-step rollouts with each row's elite mean (no gradient
    /// into the models), standardised returns-to-go as the advantage of log π(a_k|s_k).
    ///
    /// π is run once per rollout state, with its graph: a_k is drawn from those outputs'
    /// values, and log π(a_k|s_k) is taken of the same outputs. At s_0 they are `first`'s,
    /// the pass the BC and KL terms use, so one backward serves all three.
    fn reinforce_objective(
        &mut self,
        s0: Tensor<2>,
        first: &PolicySample,
        l: usize,
    ) -> (Tensor<1>, f64) {
        let b = s0.dims()[0];
        let a_dim = self.data.act_dim;
        let dev = self.device.clone();
        let inner = dev.clone().inner();
        let (r, p, scale) = (
            &self.frozen_inner.reward,
            &self.frozen_inner.dynamics,
            &self.scale_inner,
        );
        let mut s = s0.inner();
        let (mut dists, mut us, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..l {
            let (mean, log_std) = if k == 0 {
                (first.mean.clone(), first.log_std.clone())
            } else {
                self.policy.forward(Tensor::from_inner(s.clone()))
            };
            // a_k = tanh(u), u = μ + σ·ε from the values of π's outputs (no gradient path).
            let eps = normal_tensor(b, a_dim, &mut self.rng, &inner);
            let u = mean.clone().inner() + log_std.clone().inner().exp() * eps;
            let action = burn::tensor::activation::tanh(u.clone());
            rewards.push(reward_of(r, s.clone(), action.clone()));
            dists.push((mean, log_std));
            us.push(u);
            if k + 1 < l {
                let assign = EliteAssignment::random(b, p.members(), &mut self.rng, &inner);
                s = model_step(p, scale, s, action, &assign, None);
            }
        }
        // Returns-to-go G_k = Σ_{j≥k} r_j, standardised over the batch and k.
        let rew = Tensor::stack::<2>(rewards, 1); // [B, l]
        let q_mean = scalar(rew.clone().sum_dim(1).mean());
        let rtg = rew.flip([1]).cumsum(1).flip([1]);
        let (var, mean) = rtg.clone().reshape([b * l]).var_mean(0);
        let adv = (rtg - mean.unsqueeze_dim(0)) / var.sqrt().add_scalar(1e-6).unsqueeze_dim(0);
        let mut objective = Tensor::<1>::zeros([1], &dev);
        for (k, ((mean, log_std), u)) in dists.into_iter().zip(us).enumerate() {
            let sample = PolicySample {
                action: Tensor::zeros([b, a_dim], &dev),
                mean,
                log_std,
                u: Tensor::from_inner(u),
            };
            let adv_k = Tensor::<1>::from_inner(adv.clone().slice([0..b, k..k + 1]).reshape([b]));
            objective = objective - (sample.log_prob() * adv_k).mean().div_scalar(l as f64);
        }
        (objective, q_mean)
    }
}
