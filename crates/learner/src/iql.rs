//! IQL (Kostrikov et al., 2021), the offline RL under the Oracle, MR and PT baselines, and
//! IPL's preference objective for Q (Hejna & Sadigh, 2023), which keeps IQL's V and π.
//!
//! One gradient step, in IQL's order, each in a function of its own:
//! - [`Iql::value_update`]: V(s) ← the τ-expectile of Q̄(s, a) = min_k Q̄_k(s, a) (target nets);
//! - [`Iql::policy_update`]: π by advantage-weighted regression, weights min(exp(β(Q̄ − V)), 100);
//! - [`Iql::q_update`]: Q by TD to r + γ(1 − d)V(s') for Oracle, MR and PT; for IPL by the
//!   Bradley–Terry loss of the preferences on the implied rewards r_Q = Q(s, a) − γ(1 − d)V(s')
//!   (the inverse Bellman operator) plus λ·E[r_Q²];
//! - the target Q̄ ← τ_t Q + (1 − τ_t) Q̄.

use crate::config::{Algorithm, LearnerConfig};
use crate::data::{TrainData, sample_from, sample_indices};
use crate::error::{LearnerError, Result, finite};
use crate::mcp::{StepMetrics, adam, stream};
use crate::nets::{Activation, EnsMlp, Policy, scalar, tensor2};
use crate::policy_update::soft_update;
use crate::progress::Progress;
use crate::pt::train_pt;
use crate::reward_mle::{reward_mle, reward_table};
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, activation};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// Dataset actions are squashed by tanh in π; their pre-images are taken inside (−1, 1).
const ACTION_CLIP: f32 = 1.0 - 1e-4;

/// What Q is fitted to.
#[derive(Debug, Clone, PartialEq)]
pub enum QObjective {
    /// TD on these per-transition rewards (already normalised): Oracle, MR, PT.
    Rewards(Vec<f32>),
    /// IPL: the preferences, through the implied rewards.
    Preferences,
}

/// Rewards min-max normalised to [0, 1] (SPEC §3). Constant rewards are an error: they
/// carry no signal and would divide by zero.
pub fn min_max(r: &[f32]) -> Result<Vec<f32>> {
    let lo = r.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !(hi - lo).is_finite() || hi - lo <= 0.0 {
        return Err(LearnerError::Data(format!(
            "rewards span [{lo}, {hi}]: nothing to normalise (constant or non-finite)"
        )));
    }
    Ok(r.iter().map(|x| (x - lo) / (hi - lo)).collect())
}

/// What a baseline's Q is fitted to, built from the data: the true rewards (Oracle), the
/// step-1 reward ensemble's r̂ (MR), PT's per-step rewards (PT), each min-max normalised, or
/// the preferences themselves (IPL). Also returns the reward model's report, if one trained.
pub fn objective(
    cfg: &LearnerConfig,
    data: &TrainData,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(QObjective, Option<serde_json::Value>)> {
    Ok(match cfg.algorithm {
        Algorithm::Mcp => {
            return Err(LearnerError::Config(
                "mcp trains through Mcp, not a baseline objective".into(),
            ));
        }
        Algorithm::Oracle => (QObjective::Rewards(min_max(&data.reward)?), None),
        Algorithm::Mr => {
            let (model, report) = reward_mle(
                &cfg.reward,
                data,
                &mut stream(cfg.seed, 1),
                device,
                progress,
            )?;
            let r = reward_table(&model.valid(), data);
            (
                QObjective::Rewards(min_max(&r)?),
                serde_json::to_value(&report).ok(),
            )
        }
        Algorithm::Pt => {
            let (r, report) = train_pt(
                &cfg.pt,
                data,
                cfg.seed,
                &mut stream(cfg.seed, 12),
                device,
                progress,
            )?;
            (
                QObjective::Rewards(min_max(&r)?),
                serde_json::to_value(&report).ok(),
            )
        }
        Algorithm::Ipl => (QObjective::Preferences, None),
    })
}

/// IQL's asymmetric squared loss L₂^τ(u) = |τ − 1(u < 0)|·u², averaged; u = Q̄ − V.
pub fn expectile_loss(diff: Tensor<1>, tau: f64) -> Tensor<1> {
    let below = diff.clone().lower_elem(0.0).float(); // 1(u < 0)
    let weight = below.mul_scalar(1.0 - 2.0 * tau).add_scalar(tau); // τ above, 1 − τ below
    (weight * diff.powi_scalar(2)).mean()
}

/// The advantage weights of IQL's policy extraction: min(exp(β·A), cap).
pub fn awr_weights(adv: Tensor<1>, beta: f64, cap: f64) -> Tensor<1> {
    adv.mul_scalar(beta).exp().clamp_max(cap)
}

/// The network sizes and coefficients of one run (IPL has its own).
#[derive(Debug, Clone)]
struct Params {
    hidden: Vec<usize>,
    beta: f64,
    expectile: f64,
}

/// The state of an IQL / IPL run between gradient steps.
pub struct Iql {
    pub cfg: LearnerConfig,
    pub(crate) algorithm: Algorithm,
    pub(crate) data: TrainData,
    pub(crate) device: Device,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) step: u64,
    pub(crate) objective: QObjective,
    params: Params,
    /// atanh of the clipped dataset actions: the pre-tanh targets of π's log-likelihood.
    act_u: Vec<f32>,
    /// Twin Q (2 members), its target copy (inference device), V and π.
    pub(crate) q: EnsMlp,
    pub(crate) q_target: EnsMlp,
    pub(crate) v: EnsMlp,
    pub(crate) policy: Policy,
    pub(crate) q_optim: ModuleOptimizer,
    pub(crate) v_optim: ModuleOptimizer,
    pub(crate) pi_optim: ModuleOptimizer,
    /// Start indices of the preference segments' subsampled windows (IPL).
    pref_pairs: Vec<usize>,
}

impl std::fmt::Debug for Iql {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Iql")
            .field("algorithm", &self.algorithm)
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

impl Iql {
    /// A fresh run of `cfg.algorithm` (any baseline) on `data`; `objective` says what Q fits.
    pub fn new(
        cfg: LearnerConfig,
        data: TrainData,
        objective: QObjective,
        device: Device,
    ) -> Result<Self> {
        let algorithm = cfg.algorithm;
        if algorithm == Algorithm::Mcp {
            return Err(LearnerError::Config(
                "IQL runs the baselines (oracle, mr, ipl, pt), not mcp".into(),
            ));
        }
        if let QObjective::Rewards(r) = &objective
            && r.len() != data.n
        {
            return Err(LearnerError::Data(format!(
                "{} rewards for {} transitions",
                r.len(),
                data.n
            )));
        }
        let params = match algorithm {
            Algorithm::Ipl => Params {
                hidden: cfg.ipl.hidden.clone(),
                beta: cfg.ipl.beta,
                expectile: cfg.ipl.expectile,
            },
            _ => Params {
                hidden: cfg.iql.hidden.clone(),
                beta: cfg.iql.beta,
                expectile: cfg.iql.expectile,
            },
        };
        let c = &cfg.iql;
        let mut init = stream(cfg.seed, 10);
        let act = c.activation;
        let mlp = |members, d_in, rng: &mut ChaCha8Rng| {
            EnsMlp::new(members, d_in, &params.hidden, 1, act, rng, &device)
        };
        let q = mlp(2, data.sa_dim(), &mut init);
        let v = mlp(1, data.obs_dim, &mut init);
        let policy = Policy::new(
            data.obs_dim,
            data.act_dim,
            &params.hidden,
            Activation::Relu,
            (c.log_std_min, c.log_std_max),
            &mut init,
            &device,
        );
        let act_u = data
            .act
            .iter()
            .map(|a| a.clamp(-ACTION_CLIP, ACTION_CLIP).atanh())
            .collect();
        let pref_pairs = (0..data.pref_idx0.len()).collect();
        if algorithm == Algorithm::Ipl && cfg.ipl.subsample > data.segment_len {
            return Err(LearnerError::Config(format!(
                "ipl.subsample = {} is longer than the preference segments ({} steps)",
                cfg.ipl.subsample, data.segment_len
            )));
        }
        let eps = cfg.mcp.adam_eps;
        Ok(Self {
            q_target: q.valid(),
            q,
            v,
            policy,
            q_optim: adam(eps),
            v_optim: adam(eps),
            pi_optim: adam(eps),
            rng: stream(cfg.seed, 11),
            step: 0,
            act_u,
            pref_pairs,
            params,
            objective,
            algorithm,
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

    pub fn algorithm(&self) -> Algorithm {
        self.algorithm
    }

    /// One IQL step: V, then π, then Q, then the target Q.
    pub fn train_step(&mut self) -> Result<StepMetrics> {
        let b = self.cfg.iql.batch;
        let idx = sample_indices(self.data.n, b, &mut self.rng);
        let batch = Batch::gather(&self.data, &idx, &self.device);
        let mut values = BTreeMap::new();
        let (v_loss, q_bar, v_old) = self.value_update(&batch)?;
        values.insert("v_loss".to_string(), v_loss);
        values.insert("q_mean".to_string(), scalar(q_bar.clone().mean()));
        values.extend(self.policy_update(&batch, &idx, q_bar - v_old)?);
        values.extend(self.q_update(&batch)?);
        self.q_target = soft_update(&self.q_target, &self.q.valid(), self.cfg.iql.target_tau);
        self.step += 1;
        Ok(StepMetrics {
            step: self.step,
            values,
        })
    }

    /// Q̄(s, a) = min over the twin target nets, `[B]` on the inference device.
    fn q_bar(&self, sa: Tensor<2>) -> Tensor<1> {
        let b = sa.dims()[0];
        self.q_target
            .forward(sa.unsqueeze_dim(0))
            .reshape([2, b])
            .min_dim(0)
            .reshape([b])
    }

    /// V(s) ← expectile_τ(Q̄(s, a)). Returns the loss, Q̄ and the V(s) it started from (both
    /// detached, inference device) for the policy's advantages.
    pub fn value_update(&mut self, batch: &Batch) -> Result<(f64, Tensor<1>, Tensor<1>)> {
        let b = batch.len;
        let q_bar = self.q_bar(batch.sa.clone().inner());
        let v = self
            .v
            .forward(batch.s.clone().unsqueeze_dim(0))
            .reshape([b]);
        let v_old = v.clone().detach().inner();
        let loss = expectile_loss(Tensor::from_inner(q_bar.clone()) - v, self.params.expectile);
        let value = finite(self.step, "v_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.v);
        self.v = self.v_optim.step(self.cfg.iql.lr, self.v.clone(), grads);
        Ok((value, q_bar, v_old))
    }

    /// π ← argmax E[min(exp(β(Q̄ − V)), cap) · log π(a|s)] over the batch's dataset actions.
    pub fn policy_update(
        &mut self,
        batch: &Batch,
        idx: &[usize],
        adv: Tensor<1>,
    ) -> Result<BTreeMap<String, f64>> {
        let (b, a) = (batch.len, self.data.act_dim);
        let w = awr_weights(adv.clone(), self.params.beta, self.cfg.iql.max_weight);
        let u: Vec<f32> = idx
            .iter()
            .flat_map(|&i| self.act_u[i * a..(i + 1) * a].iter().copied())
            .collect();
        let u = tensor2(u, b, a, &self.device);
        let (mean, log_std) = self.policy.forward(batch.s.clone());
        // log N(u; μ, σ) summed over action dims; tanh's Jacobian does not depend on π.
        let z = (u - mean) / log_std.clone().exp();
        let log_prob = (z.powi_scalar(2).mul_scalar(-0.5) - log_std)
            .sum_dim(1)
            .reshape([b]);
        let loss = (Tensor::from_inner(w.clone()) * log_prob).mean().neg();
        let value = finite(self.step, "pi_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.policy);
        self.policy = self
            .pi_optim
            .step(self.cfg.iql.lr, self.policy.clone(), grads);
        Ok(BTreeMap::from([
            ("pi_loss".to_string(), value),
            ("adv_mean".to_string(), scalar(adv.mean())),
            ("weight_mean".to_string(), scalar(w.mean())),
        ]))
    }

    /// Q by TD (Oracle, MR, PT) or by IPL's preference loss.
    pub fn q_update(&mut self, batch: &Batch) -> Result<BTreeMap<String, f64>> {
        let loss = match &self.objective {
            QObjective::Rewards(r) => {
                let r: Vec<f32> = batch.idx.iter().map(|&i| r[i]).collect();
                let y = self.td_target(batch, &r);
                let q = self.q_values(batch.sa.clone());
                let y: Tensor<2> = Tensor::from_inner(y.unsqueeze_dim(0));
                // Both members fit the same target: Σ_k mean (Q_k − y)².
                (q - y).powi_scalar(2).mean().mul_scalar(2.0)
            }
            QObjective::Preferences => self.ipl_loss(batch)?,
        };
        let value = finite(self.step, "q_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.q);
        self.q = self.q_optim.step(self.cfg.iql.lr, self.q.clone(), grads);
        Ok(BTreeMap::from([("q_loss".to_string(), value)]))
    }

    /// Q_k(s, a) of both members, `[2, B]` (training device).
    fn q_values(&self, sa: Tensor<2>) -> Tensor<2> {
        let b = sa.dims()[0];
        self.q.forward(sa.unsqueeze_dim(0)).reshape([2, b])
    }

    /// γ(1 − d)V(s') of a batch on the inference device, `[B]`.
    fn next_value(&self, batch: &Batch) -> Tensor<1> {
        let b = batch.len;
        let s2 = batch.s2.clone().inner().unsqueeze_dim(0);
        let v = self.v.valid().forward(s2).reshape([b]);
        v.mul_scalar(self.cfg.iql.gamma) * batch.not_done.clone()
    }

    /// y = r + γ(1 − d)V(s').
    fn td_target(&self, batch: &Batch, r: &[f32]) -> Tensor<1> {
        let inner = self.device.clone().inner();
        Tensor::<1>::from_floats(r, &inner) + self.next_value(batch)
    }

    /// IPL: −E[y log σ(Σr_Q(σ¹) − Σr_Q(σ⁰)) + (1 − y) log σ(Σr_Q(σ⁰) − Σr_Q(σ¹))]
    /// + λ·E[r_Q²] over the preference windows and the batch, r_Q = Q(s, a) − γ(1 − d)V(s').
    fn ipl_loss(&mut self, batch: &Batch) -> Result<Tensor<1>> {
        let c = self.cfg.ipl.clone();
        let (len, w) = (self.data.segment_len, c.subsample);
        let pairs = sample_from(&self.pref_pairs, c.pref_batch, &mut self.rng);
        let (mut rows0, mut rows1, mut labels) = (Vec::new(), Vec::new(), Vec::new());
        for &p in &pairs {
            let off = self.rng.random_range(0..=len - w);
            rows0.extend((0..w).map(|t| self.data.pref_idx0[p] + off + t));
            rows1.extend((0..w).map(|t| self.data.pref_idx1[p] + off + t));
            labels.push(self.data.pref_labels[p]);
        }
        let (n, m) = (pairs.len(), pairs.len() * w);
        // r_Q of both windows and the batch in one pass: `[2, 2m + B]`.
        let rows: Vec<usize> = rows0
            .iter()
            .chain(&rows1)
            .chain(&batch.idx)
            .copied()
            .collect();
        let all = Batch::gather(&self.data, &rows, &self.device);
        let r_q = self.q_values(all.sa.clone())
            - Tensor::from_inner(self.next_value(&all).unsqueeze_dim(0));
        let r0 = r_q.clone().narrow(1, 0, m);
        let r1 = r_q.clone().narrow(1, m, m);
        let rb = r_q.narrow(1, 2 * m, batch.len);
        let logit = (r1.clone().reshape([2, n, w]).sum_dim(2)
            - r0.clone().reshape([2, n, w]).sum_dim(2))
        .reshape([2, n]);
        let y: Tensor<2> =
            Tensor::<1>::from_floats(labels.as_slice(), &self.device).reshape([1, n]);
        // Soft-label cross-entropy with log σ(x) = −softplus(−x).
        let bce = (y.clone() * activation::softplus(logit.clone().neg(), 1.0)
            + y.neg().add_scalar(1.0) * activation::softplus(logit, 1.0))
        .mean();
        let reg = (r0.powi_scalar(2).mean() + r1.powi_scalar(2).mean() + rb.powi_scalar(2).mean())
            .div_scalar(3.0);
        Ok((bce + reg.mul_scalar(c.reg_lambda)).mul_scalar(2.0))
    }
}

/// A batch of transitions on the training device (next states and 1 − d on inference).
#[derive(Debug)]
pub struct Batch {
    pub idx: Vec<usize>,
    pub len: usize,
    pub s: Tensor<2>,
    pub sa: Tensor<2>,
    pub s2: Tensor<2>,
    pub not_done: Tensor<1>,
}

impl Batch {
    pub fn gather(data: &TrainData, idx: &[usize], device: &Device) -> Self {
        let b = idx.len();
        let nd: Vec<f32> = idx
            .iter()
            .map(|&i| if data.terminal[i] { 0.0 } else { 1.0 })
            .collect();
        Self {
            idx: idx.to_vec(),
            len: b,
            s: tensor2(data.gather_obs(idx), b, data.obs_dim, device),
            sa: tensor2(data.gather_sa(idx), b, data.sa_dim(), device),
            s2: tensor2(data.gather_next_obs(idx), b, data.obs_dim, device),
            not_done: Tensor::<1>::from_floats(nd.as_slice(), &device.clone().inner()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::inference_device;

    fn t1(v: &[f32]) -> Tensor<1> {
        Tensor::<1>::from_floats(v, &inference_device())
    }

    #[test]
    fn expectile_loss_matches_hand_computation() {
        // u = [2, −1, 0.5, −3], τ = 0.7: weights 0.7, 0.3, 0.7, 0.3.
        // (0.7·4 + 0.3·1 + 0.7·0.25 + 0.3·9) / 4 = (2.8 + 0.3 + 0.175 + 2.7) / 4 = 1.49375.
        let l = scalar(expectile_loss(t1(&[2.0, -1.0, 0.5, -3.0]), 0.7));
        assert!((l - 1.49375).abs() < 1e-6, "{l}");
        // τ = 0.5 is half the mean squared error.
        let l = scalar(expectile_loss(t1(&[2.0, -1.0]), 0.5));
        assert!((l - 1.25).abs() < 1e-6, "{l}");
    }

    #[test]
    fn expectile_of_v_is_above_the_mean_for_tau_above_half() {
        // The constant v minimising L₂^τ(q − v) is the τ-expectile: for q ∈ {0, 1} equally
        // often and τ = 0.7, 0.7(1 − v) = 0.3v gives v = 0.7 (the mean is 0.5).
        let q = [0.0f32, 1.0, 0.0, 1.0];
        let best = (0..=1000)
            .map(|k| k as f32 / 1000.0)
            .min_by(|a, b| {
                let l = |v: f32| scalar(expectile_loss(t1(&q.map(|x| x - v)), 0.7));
                l(*a).total_cmp(&l(*b))
            })
            .unwrap();
        assert!((best - 0.7).abs() < 2e-3, "{best}");
    }

    #[test]
    fn advantage_weights_are_exp_beta_a_capped() {
        let w = crate::nets::to_vec(awr_weights(t1(&[0.0, 0.5, -1.0, 2.0]), 3.0, 100.0));
        let want = [1.0, 1.5f32.exp(), (-3.0f32).exp(), 100.0]; // exp(6) = 403 → cap 100
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-4 * b.max(1.0), "{w:?}");
        }
    }

    #[test]
    fn min_max_normalises_and_refuses_constant_rewards() {
        assert_eq!(min_max(&[2.0, 4.0, 3.0]).unwrap(), vec![0.0, 1.0, 0.5]);
        assert!(min_max(&[1.0, 1.0]).is_err());
    }
}
