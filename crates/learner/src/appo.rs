//! APPO (Kang & Oh, ICLR 2025, "Adversarial policy optimization for offline preference-based
//! reinforcement learning"), the Table 2 baseline MCP's authors built on, in its practical
//! form: offline PbRL as a Stackelberg game between a policy π and an adversarial value Q,
//! with the conservatism of a confidence set obtained from the game instead of built.
//!
//! The adversary reparameterises the reward through the Bellman equation: Q induces
//!   r_Q(s, a, s') = Q(s, a) − γ(1 − d)V(s'),
//! and by the performance-difference lemma π's advantage over the behaviour μ under r_Q is an
//! expectation over the data alone, E_{(s,a)~D}[Q(s, π(s)) − Q(s, a)]. The adversary makes
//! that small, while the trajectory-pair ℓ₁ term keeps the return differences r_Q induces on
//! pairs of segments at those of r̂, the reward model fitted to the preferences (the one MR
//! fits) — it may move what a segment is worth, not how segments compare.
//!
//! Before the game, [`prepare`] fits r̂ (step 1, as MR's) and tabulates it per transition.
//! One gradient step, each part in a function of its own:
//! - [`Appo::model_update`] — the adversary, for each of the twin Q_i:
//!   L_Q_i = λ·L_adv,i + E_i with L_adv,i = E_B[Q_i(s, ã) − Q_i(s, a)], ã ~ π(·|s)
//!   ([`relative_performance`]) and E_i = E_{(τ⁰,τ¹)}|[r_i(τ⁰) − r_i(τ¹)] − [r̂(τ⁰) − r̂(τ¹)]|,
//!   r_i(τ) = Σ_ℓ Q_i(s_ℓ, a_ℓ) − γV(s_{ℓ+1}) ([`trajectory_pair_l1`]), over unlabelled pairs
//!   of whole segments drawn from the data;
//! - [`Appo::value_update`] — V(s) ← min_i Q̄_i(s, ã), the clipped double-Q target;
//! - [`Appo::policy_update`] — π by E[α log π(ã|s) − Q_i(s, ã)], i ~ U{1, 2}, on its slower
//!   learning rate (Table 5: 3e-5 against 3e-4), α tuned to the target entropy;
//! - the target Q̄ ← τ Q + (1 − τ) Q̄.
//!
//! Read from a detailed account of APPO's paper (its Algorithm 4) — not from its code, which
//! is not available here; λ, r̂'s normalisation, where the segment pairs come from and α's
//! tuning are this implementation's choices (ARCHITECTURE.md, departures).

use crate::config::LearnerConfig;
use crate::data::{TrainData, normal_tensor, sample_from, sample_indices};
use crate::error::{LearnerError, Result, finite};
use crate::iql::{Batch, discounted_next_value, mr_rewards};
use crate::nets::{EnsMlp, Policy, PolicyHead, scalar};
use crate::optim::{adam, soft_update};
use crate::progress::Progress;
use crate::reward_mle::RewardReport;
use crate::sac::Temperature;
use crate::streams::{self, stream};
use crate::trainer::StepMetrics;
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// The twin critics of the adversary.
const TWIN: usize = 2;

/// π's relative performance under each member, E_B[Q_i(s, π(s)) − Q_i(s, a)] (J(π) − J(μ)
/// up to 1/(1 − γ)): `q_pi` and `q_data` of the same states, `[K, B]` → `[K]`.
pub fn relative_performance(q_pi: Tensor<2>, q_data: Tensor<2>) -> Tensor<1> {
    let k = q_pi.dims()[0];
    (q_pi - q_data).mean_dim(1).reshape([k])
}

/// The trajectory-pair ℓ₁ term of each member: `r_q [K, 2·n·L]` the induced rewards of the
/// n pairs' τ⁰ steps (segment by segment) then their τ¹ steps, `r_hat_diff [n]` the
/// r̂(τ⁰) − r̂(τ¹) of each pair. E_i = mean over pairs of |Σr_i(τ⁰) − Σr_i(τ¹) − Δr̂|, `[K]`.
pub fn trajectory_pair_l1(r_q: Tensor<2>, r_hat_diff: Tensor<1>, n: usize, l: usize) -> Tensor<1> {
    let k = r_q.dims()[0];
    let ret = |from: usize| {
        r_q.clone()
            .narrow(1, from, n * l)
            .reshape([k, n, l])
            .sum_dim(2)
    };
    let diff = (ret(0) - ret(n * l)).reshape([k, n]);
    (diff - r_hat_diff.unsqueeze_dim(0))
        .abs()
        .mean_dim(1)
        .reshape([k])
}

/// Step 1 of APPO: r̂ by the preference likelihood (the `reward` section's ensemble, on MR's
/// stream, so that APPO and MR of a seed share it), its ensemble mean tabulated per
/// transition and min-max normalised to [0, 1] (SPEC §3, as MR's), and the fit's report.
pub fn prepare(
    cfg: &LearnerConfig,
    data: &TrainData,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(Vec<f32>, RewardReport)> {
    if data.pref_idx0.is_empty() {
        return Err(LearnerError::Data(
            "APPO fits its reward model to preferences, and the data has none".into(),
        ));
    }
    mr_rewards(cfg, data, device, progress)
}

/// The state of an APPO run between gradient steps.
pub struct Appo {
    pub cfg: LearnerConfig,
    pub(crate) data: TrainData,
    pub(crate) device: Device,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) step: u64,
    /// r̂ of every transition ([`prepare`]), what the ℓ₁ term ties Q's segments to.
    pub(crate) reward: Vec<f32>,
    /// Every start of a whole segment inside one episode: the pool the pairs are drawn from.
    windows: Vec<usize>,
    /// Twin Q (2 members), its target copy (inference device), V and π.
    pub(crate) q: EnsMlp,
    pub(crate) q_target: EnsMlp,
    pub(crate) v: EnsMlp,
    pub(crate) policy: Policy,
    pub(crate) q_optim: ModuleOptimizer,
    pub(crate) v_optim: ModuleOptimizer,
    pub(crate) pi_optim: ModuleOptimizer,
    /// The policy player's α and its optimiser.
    pub(crate) temperature: Temperature,
    pub(crate) alpha_optim: ModuleOptimizer,
}

impl std::fmt::Debug for Appo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Appo")
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

impl Appo {
    /// A fresh run on `data` with `reward`, r̂ per transition ([`prepare`]; `device`: the
    /// training device).
    pub fn new(
        cfg: LearnerConfig,
        data: TrainData,
        reward: Vec<f32>,
        device: Device,
    ) -> Result<Self> {
        if reward.len() != data.n {
            return Err(LearnerError::Data(format!(
                "{} rewards for {} transitions",
                reward.len(),
                data.n
            )));
        }
        let windows = data.window_starts(data.segment_len);
        if windows.is_empty() {
            return Err(LearnerError::Data(format!(
                "no episode holds a whole {}-step segment for APPO's trajectory pairs",
                data.segment_len
            )));
        }
        let c = &cfg.appo;
        let mut init = stream(cfg.seed, streams::APPO_INIT);
        let mlp = |members, d_in, rng: &mut ChaCha8Rng| {
            EnsMlp::new(members, d_in, &c.hidden, 1, c.activation, rng, &device)
        };
        let q = mlp(TWIN, data.sa_dim(), &mut init);
        let v = mlp(1, data.obs_dim, &mut init);
        let policy = Policy::new(
            data.obs_dim,
            data.act_dim,
            &c.hidden,
            c.activation,
            (cfg.iql.log_std_min, cfg.iql.log_std_max),
            PolicyHead::TanhGaussian,
            &mut init,
            &device,
        );
        let temperature = Temperature::new(c.init_alpha, &mut init, &device);
        let eps = cfg.mcp.adam_eps;
        Ok(Self {
            q_target: q.valid(),
            q,
            v,
            policy,
            temperature,
            q_optim: adam(eps),
            v_optim: adam(eps),
            pi_optim: adam(eps),
            alpha_optim: adam(eps),
            rng: stream(cfg.seed, streams::APPO_LOOP),
            step: 0,
            reward,
            windows,
            data,
            device,
            cfg,
        })
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn total_steps(&self) -> u64 {
        self.cfg.iql.steps
    }

    pub fn data(&self) -> &TrainData {
        &self.data
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// One step of the game: the adversary, V, the policy player, the target.
    pub fn train_step(&mut self) -> Result<StepMetrics> {
        let c = &self.cfg.appo;
        let idx = sample_indices(self.data.n, c.batch, &mut self.rng);
        let starts0 = sample_from(&self.windows, c.traj_batch, &mut self.rng);
        let starts1 = sample_from(&self.windows, c.traj_batch, &mut self.rng);
        let batch = Batch::gather(&self.data, &idx, &self.device);
        // (s, ã), ã ~ π(·|s), once: π does not move until the policy player's turn.
        let sa_pi = self.policy_pairs(&batch);
        let mut values = self.model_update(&batch, &starts0, &starts1, sa_pi.clone())?;
        values.extend(self.value_update(&batch, sa_pi)?);
        values.extend(self.policy_update(&batch)?);
        self.q_target = soft_update(&self.q_target, &self.q.valid(), self.cfg.appo.target_tau);
        self.step += 1;
        Ok(StepMetrics {
            step: self.step,
            values,
        })
    }

    /// Q_i(s, a) of both members under `q`, `[K, N]`.
    fn q_of(q: &EnsMlp, sa: Tensor<2>) -> Tensor<2> {
        let n = sa.dims()[0];
        q.forward(sa.unsqueeze_dim(0)).reshape([TWIN, n])
    }

    /// (s, ã) of a batch's states, one sample ã ~ π(·|s) per state, π detached, on the
    /// inference device.
    fn policy_pairs(&mut self, batch: &Batch) -> Tensor<2> {
        let s = batch.s.clone().inner();
        let dev = self.device.clone().inner();
        let eps = normal_tensor(batch.len, self.data.act_dim, &mut self.rng, &dev);
        let a = self.policy.valid().act(s.clone(), eps);
        Tensor::cat(vec![s, a], 1)
    }

    /// The adversary: each Q_i ← argmin λ·E_B[Q_i(s, ã) − Q_i(s, a)] + E_i over the segment
    /// pairs starting at `starts0[k]`, `starts1[k]` (V detached inside r_i); `sa_pi` is
    /// (s, ã) of the batch's states ([`Self::policy_pairs`]).
    pub fn model_update(
        &mut self,
        batch: &Batch,
        starts0: &[usize],
        starts1: &[usize],
        sa_pi: Tensor<2>,
    ) -> Result<BTreeMap<String, f64>> {
        let c = self.cfg.appo.clone();
        let d = &self.data;
        let (l, n, b) = (d.segment_len, starts0.len(), batch.len);
        let rows: Vec<usize> = TrainData::expand_windows(starts0, l)
            .into_iter()
            .chain(TrainData::expand_windows(starts1, l))
            .collect();
        let segments = Batch::gather(d, &rows, &self.device);
        // Q_i of τ⁰'s steps, τ¹'s, then the batch's, in one pass; V(s') of the segments only.
        let q_all = Self::q_of(
            &self.q,
            Tensor::cat(vec![segments.sa.clone(), batch.sa.clone()], 0),
        );
        let next_v = discounted_next_value(&self.v, &segments, c.gamma);
        let m = 2 * n * l;
        let r_q = q_all.clone().narrow(1, 0, m) - Tensor::from_inner(next_v.unsqueeze_dim(0));
        let segment = |s: usize| self.reward[s..s + l].iter().sum::<f32>();
        let r_hat_diff: Vec<f32> = starts0
            .iter()
            .zip(starts1)
            .map(|(&s0, &s1)| segment(s0) - segment(s1))
            .collect();
        let r_hat_diff = Tensor::<1>::from_floats(r_hat_diff.as_slice(), &self.device);
        let e = trajectory_pair_l1(r_q, r_hat_diff, n, l);
        let q_data = q_all.narrow(1, m, b);
        let q_pi = Self::q_of(&self.q, Tensor::from_inner(sa_pi));
        let adv = relative_performance(q_pi, q_data.clone());
        // Σ_i L_Q_i: each member's own loss.
        let loss = (adv.clone().mul_scalar(c.lambda) + e.clone()).sum();
        let value = finite(self.step, "q_loss", scalar(loss.clone()))?;
        let out = BTreeMap::from([
            ("q_loss".to_string(), value),
            ("traj_l1".to_string(), scalar(e.mean())),
            ("gap".to_string(), -scalar(adv.mean())),
            ("q_mean".to_string(), scalar(q_data.mean())),
        ]);
        let grads = GradientsParams::from_grads(loss.backward(), &self.q);
        self.q = self.q_optim.step(c.lr, self.q.clone(), grads);
        Ok(out)
    }

    /// V(s) ← min_i Q̄_i(s, ã) by least squares (target Q̄, π detached; `sa_pi` as for
    /// [`Self::model_update`]).
    pub fn value_update(
        &mut self,
        batch: &Batch,
        sa_pi: Tensor<2>,
    ) -> Result<BTreeMap<String, f64>> {
        let b = batch.len;
        let target = Self::q_of(&self.q_target, sa_pi).min_dim(0).reshape([b]);
        let v = self
            .v
            .forward(batch.s.clone().unsqueeze_dim(0))
            .reshape([b]);
        let loss = (v - Tensor::from_inner(target)).powi_scalar(2).mean();
        let value = finite(self.step, "v_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.v);
        self.v = self.v_optim.step(self.cfg.appo.lr, self.v.clone(), grads);
        Ok(BTreeMap::from([("v_loss".to_string(), value)]))
    }

    /// The policy player (Q held fixed), at `appo.pi_lr`: E[α log π(ã|s) − Q_i(s, ã)], ã ~
    /// π(·|s) reparameterised, one member i drawn per step. α is stepped first, towards the
    /// target entropy, on this batch's samples (at `appo.lr`).
    pub fn policy_update(&mut self, batch: &Batch) -> Result<BTreeMap<String, f64>> {
        let i = self.rng.random_range(0..TWIN);
        let eps = normal_tensor(batch.len, self.data.act_dim, &mut self.rng, &self.device);
        let sample = self.policy.sample(batch.s.clone(), eps);
        let log_prob = sample.log_prob();
        let alpha_loss = self
            .temperature
            .loss(log_prob.clone().detach().inner(), self.target_entropy());
        let alpha_value = finite(self.step, "alpha_loss", scalar(alpha_loss.clone()))?;
        let grads = GradientsParams::from_grads(alpha_loss.backward(), &self.temperature);
        self.temperature = self
            .alpha_optim
            .step(self.cfg.appo.lr, self.temperature.clone(), grads);
        let alpha = self.temperature.alpha();
        let entropy = -scalar(log_prob.clone().detach().mean());
        let sa = Tensor::cat(vec![batch.s.clone(), sample.action], 1);
        let q_i = Self::q_of(&self.q.clone().no_grad(), sa).narrow(0, i, 1);
        let loss = log_prob.mean().mul_scalar(alpha) - q_i.mean();
        let value = finite(self.step, "pi_loss", scalar(loss.clone()))?;
        // ‖tanh(μ(s)) − a‖², of the μ this step's sample was drawn around.
        let mean = burn::tensor::activation::tanh(sample.mean.inner());
        let mse = scalar((mean - batch.a.clone().inner()).powi_scalar(2).mean());
        let grads = GradientsParams::from_grads(loss.backward(), &self.policy);
        self.policy = self
            .pi_optim
            .step(self.cfg.appo.pi_lr, self.policy.clone(), grads);
        Ok(BTreeMap::from([
            ("pi_loss".to_string(), value),
            ("action_mse".to_string(), mse),
            ("entropy".to_string(), entropy),
            ("alpha".to_string(), alpha),
            ("alpha_loss".to_string(), alpha_value),
        ]))
    }

    /// H̄: `appo.target_entropy`, or −|A|.
    fn target_entropy(&self) -> f64 {
        self.cfg
            .appo
            .target_entropy
            .unwrap_or(-(self.data.act_dim as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::inference_device;
    use crate::nets::to_vec;

    #[test]
    fn the_adversarys_terms_match_hand_computation() {
        let dev = inference_device();
        let t2 = |v: &[f32], k: usize| Tensor::<1>::from_floats(v, &dev).reshape([k, v.len() / k]);
        // Member 1: ((1 − 3) + (2 − 0.5)) / 2 = −0.25; member 2: ((0 − 0) + (4 − 1)) / 2 = 1.5.
        let g = to_vec(relative_performance(
            t2(&[1.0, 2.0, 0.0, 4.0], 2),
            t2(&[3.0, 0.5, 0.0, 1.0], 2),
        ));
        assert!(
            (g[0] + 0.25).abs() < 1e-6 && (g[1] - 1.5).abs() < 1e-6,
            "{g:?}"
        );
        // Two pairs of 2-step segments, r_q laid out τ⁰ of pair 1, of pair 2, τ¹ of pair 1,
        // of pair 2. Member 1: returns τ⁰ (3, 1), τ¹ (1, 1), so Δ = (2, 0); against Δr̂ =
        // (1, −1): (|2 − 1| + |0 + 1|) / 2 = 1. Member 2 all zeros: (1 + 1) / 2 = 1; with
        // Δr̂ = (0.5, 3) it is (0.5 + 3) / 2 = 1.75.
        let r_q = t2(
            &[
                1.0, 2.0, 0.5, 0.5, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            ],
            2,
        );
        let e = to_vec(trajectory_pair_l1(
            r_q.clone(),
            Tensor::from_floats([1.0, -1.0], &dev),
            2,
            2,
        ));
        assert!(
            (e[0] - 1.0).abs() < 1e-6 && (e[1] - 1.0).abs() < 1e-6,
            "{e:?}"
        );
        let e = to_vec(trajectory_pair_l1(
            r_q,
            Tensor::from_floats([0.5, 3.0], &dev),
            2,
            2,
        ));
        // Member 1: |2 − 0.5| + |0 − 3| = 4.5 → 2.25.
        assert!(
            (e[0] - 2.25).abs() < 1e-6 && (e[1] - 1.75).abs() < 1e-6,
            "{e:?}"
        );
    }
}
