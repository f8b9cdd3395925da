//! IQL (Kostrikov et al., 2021), the offline RL under the Oracle, MR and PT baselines, and
//! IPL's preference objective for Q (Hejna & Sadigh, 2023), which keeps IQL's V and π.
//!
//! One gradient step, in the order of the standard implementation (CORL's `iql.py`), each in a
//! function of its own:
//! - [`Iql::value_update`]: V(s) ← the τ-expectile of Q̄(s, a) = min_k Q̄_k(s, a) (target nets);
//! - [`Iql::q_update`]: Q by TD to r + γ(1 − d)V(s') (V before this step's update) for
//!   Oracle, MR and PT; for IPL by the Bradley–Terry loss of the preferences on the implied
//!   rewards r_Q = Q(s, a) − γ(1 − d)V(s') (the inverse Bellman operator) plus λ·E[r_Q²];
//! - [`Iql::policy_update`]: π by advantage-weighted regression, weights min(exp(β(Q̄ − V)), 100),
//!   on log π(a|s) of the dataset action itself; π is the standard IQL actor
//!   ([`PolicyHead::TanhMeanGaussian`]: N(tanh μ(s), σ²) with a state-independent σ), its
//!   learning rate on a cosine schedule over the run;
//! - the target Q̄ ← τ_t Q + (1 − τ_t) Q̄.
//!
//! BC is the same policy extraction with every weight 1 (no V, no Q): the yardstick that
//! isolates what the advantage weighting adds.

use crate::config::{Algorithm, LearnerConfig};
use crate::data::{TrainData, sample_from, sample_indices};
use crate::error::{LearnerError, Result, finite};
use crate::nets::{Activation, EnsMlp, Policy, PolicyHead, scalar, tensor2};
use crate::optim::{adam, soft_update};
use crate::progress::Progress;
use crate::pt::train_pt;
use crate::reward_mle::{RewardReport, reward_mle, reward_table, soft_bce};
use crate::streams::{self, stream};
use crate::trainer::StepMetrics;
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// What Q is fitted to.
#[derive(Debug, Clone, PartialEq)]
pub enum QObjective {
    /// TD on these per-transition rewards (already normalised): Oracle, MR, PT.
    Rewards(Vec<f32>),
    /// IPL: the preferences, through the implied rewards.
    Preferences,
    /// BC: no Q at all; π clones the data.
    Clone,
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
        Algorithm::Mcp | Algorithm::Dppo | Algorithm::Appo => {
            return Err(LearnerError::Config(format!(
                "{} has no IQL objective (it trains through its own module)",
                cfg.algorithm.name()
            )));
        }
        Algorithm::Oracle => (QObjective::Rewards(min_max(&data.reward)?), None),
        Algorithm::Mr => {
            let (r, report) = mr_rewards(cfg, data, device, progress)?;
            (QObjective::Rewards(r), serde_json::to_value(&report).ok())
        }
        Algorithm::Pt => {
            let (r, report) = train_pt(
                &cfg.pt,
                data,
                cfg.seed,
                &mut stream(cfg.seed, streams::PT),
                device,
                progress,
            )?;
            (
                QObjective::Rewards(min_max(&r)?),
                serde_json::to_value(&report).ok(),
            )
        }
        Algorithm::Ipl => (QObjective::Preferences, None),
        Algorithm::Bc => (QObjective::Clone, None),
    })
}

/// MR's relabelling: r̂ fitted to the preferences (step 1, the `reward` section's ensemble on
/// its seed's stream), its ensemble mean per transition, min-max normalised (SPEC §3). APPO
/// ties its adversary to the same r̂.
pub fn mr_rewards(
    cfg: &LearnerConfig,
    data: &TrainData,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(Vec<f32>, RewardReport)> {
    let (model, report) = reward_mle(
        &cfg.reward,
        data,
        &mut stream(cfg.seed, streams::REWARD_MLE),
        device,
        progress,
    )?;
    Ok((min_max(&reward_table(&model.valid(), data))?, report))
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

/// The AWR loss −E[w · log π(a|s)] (IQL's policy extraction; BC when every w = 1).
pub fn awr_loss(weights: Tensor<1>, log_prob: Tensor<1>) -> Tensor<1> {
    (weights * log_prob).mean().neg()
}

/// The actor's learning rate at `step` of `total`: cosine annealing from `lr` to 0
/// (PyTorch's `CosineAnnealingLR` with `T_max = total`, as CORL's IQL).
pub fn cosine_lr(lr: f64, step: u64, total: u64) -> f64 {
    let t = step.min(total) as f64 / total.max(1) as f64;
    lr * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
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
        if matches!(
            algorithm,
            Algorithm::Mcp | Algorithm::Dppo | Algorithm::Appo
        ) {
            return Err(LearnerError::Config(format!(
                "IQL runs the baselines (oracle, mr, ipl, pt) and bc, not {}",
                algorithm.name()
            )));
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
        let mut init = stream(cfg.seed, streams::IQL_INIT);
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
            PolicyHead::TanhMeanGaussian,
            &mut init,
            &device,
        );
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
            rng: stream(cfg.seed, streams::IQL_LOOP),
            step: 0,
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

    /// One IQL step: V, then Q (to V as it was before the step), then π, then the target Q.
    /// BC runs only the policy extraction, with every weight 1.
    pub fn train_step(&mut self) -> Result<StepMetrics> {
        let b = self.cfg.iql.batch;
        let idx = sample_indices(self.data.n, b, &mut self.rng);
        let batch = Batch::gather(&self.data, &idx, &self.device);
        let mut values = BTreeMap::new();
        let weights = if self.objective == QObjective::Clone {
            Tensor::ones([b], &self.device.clone().inner())
        } else {
            // CORL's order: V(s') for the TD target is read before V's update.
            let next_v =
                matches!(self.objective, QObjective::Rewards(_)).then(|| self.next_value(&batch));
            let (v_loss, q_bar, v_old) = self.value_update(&batch)?;
            values.insert("v_loss".to_string(), v_loss);
            values.insert("q_mean".to_string(), scalar(q_bar.clone().mean()));
            values.extend(self.q_update(&batch, next_v)?);
            let adv = q_bar - v_old;
            values.insert("adv_mean".to_string(), scalar(adv.clone().mean()));
            awr_weights(adv, self.params.beta, self.cfg.iql.max_weight)
        };
        values.extend(self.policy_update(&batch, weights)?);
        if self.objective != QObjective::Clone {
            self.q_target = soft_update(&self.q_target, &self.q.valid(), self.cfg.iql.target_tau);
        }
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

    /// π ← argmax E[w · log π(a|s)] over the batch's dataset actions a, with the AWR weights
    /// w = min(exp(β(Q̄ − V)), cap) (all 1 for BC); the learning rate follows
    /// [`cosine_lr`] when `iql.actor_cosine` is set.
    pub fn policy_update(
        &mut self,
        batch: &Batch,
        weights: Tensor<1>,
    ) -> Result<BTreeMap<String, f64>> {
        let log_prob = self
            .policy
            .dataset_log_prob(batch.s.clone(), batch.a.clone());
        let loss = awr_loss(Tensor::from_inner(weights.clone()), log_prob);
        let value = finite(self.step, "pi_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.policy);
        let c = &self.cfg.iql;
        let lr = if c.actor_cosine {
            cosine_lr(c.lr, self.step, c.steps)
        } else {
            c.lr
        };
        self.policy = self.pi_optim.step(lr, self.policy.clone(), grads);
        Ok(BTreeMap::from([
            ("pi_loss".to_string(), value),
            ("weight_mean".to_string(), scalar(weights.mean())),
            ("pi_lr".to_string(), lr),
        ]))
    }

    /// Q by TD to r + `next_v` = γ(1 − d)V(s') (Oracle, MR, PT; read now when `None`) or by
    /// IPL's preference loss.
    pub fn q_update(
        &mut self,
        batch: &Batch,
        next_v: Option<Tensor<1>>,
    ) -> Result<BTreeMap<String, f64>> {
        let loss = match &self.objective {
            QObjective::Rewards(r) => {
                let next_v = next_v.unwrap_or_else(|| self.next_value(batch));
                let r: Vec<f32> = batch.idx.iter().map(|&i| r[i]).collect();
                let inner = self.device.clone().inner();
                let y = Tensor::<1>::from_floats(r.as_slice(), &inner) + next_v;
                let q = self.q_values(batch.sa.clone());
                let y: Tensor<2> = Tensor::from_inner(y.unsqueeze_dim(0));
                // Both members fit the same target: the mean over k of mean (Q_k − y)².
                (q - y).powi_scalar(2).mean()
            }
            QObjective::Preferences => self.ipl_loss(batch)?,
            QObjective::Clone => {
                return Err(LearnerError::Config("BC has no Q to update".into()));
            }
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
        discounted_next_value(&self.v, batch, self.cfg.iql.gamma)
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
        let bce = soft_bce(logit, y);
        let reg = (r0.powi_scalar(2).mean() + r1.powi_scalar(2).mean() + rb.powi_scalar(2).mean())
            .div_scalar(3.0);
        Ok((bce + reg.mul_scalar(c.reg_lambda)).mul_scalar(2.0))
    }
}

/// γ(1 − d)V(s') of a batch under the value net `v`, detached on the inference device, `[B]`.
pub fn discounted_next_value(v: &EnsMlp, batch: &Batch, gamma: f64) -> Tensor<1> {
    let b = batch.len;
    let s2 = batch.s2.clone().inner().unsqueeze_dim(0);
    let v = v.valid().forward(s2).reshape([b]);
    v.mul_scalar(gamma) * batch.not_done.clone()
}

/// A batch of transitions on the training device (next states and 1 − d on inference).
#[derive(Debug)]
pub struct Batch {
    pub idx: Vec<usize>,
    pub len: usize,
    pub s: Tensor<2>,
    pub a: Tensor<2>,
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
            a: tensor2(data.gather_act(idx), b, data.act_dim, device),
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
    fn awr_loss_and_cosine_schedule_match_hand_computation() {
        // −(1·(−1) + 2·(−3)) / 2 = 3.5
        let l = scalar(awr_loss(t1(&[1.0, 2.0]), t1(&[-1.0, -3.0])));
        assert!((l - 3.5).abs() < 1e-6, "{l}");
        assert!((cosine_lr(3e-4, 0, 100) - 3e-4).abs() < 1e-12);
        assert!((cosine_lr(3e-4, 50, 100) - 1.5e-4).abs() < 1e-12);
        assert!(cosine_lr(3e-4, 100, 100).abs() < 1e-12);
        assert!(
            cosine_lr(3e-4, 150, 100).abs() < 1e-12,
            "held at 0 past the end"
        );
    }

    /// An IQL actor whose mean action is `tanh(bias)` everywhere and whose σ is `sigma`.
    fn fixed_actor(bias: [f32; 2], sigma: [f32; 2]) -> Policy {
        use burn::module::Param;
        use burn::tensor::TensorData;
        let device = inference_device();
        let mut rng = stream(0, 0);
        let mut p = Policy::new(
            3,
            2,
            &[4],
            Activation::Relu,
            (-5.0, 2.0),
            PolicyHead::TanhMeanGaussian,
            &mut rng,
            &device,
        );
        let last = p.net.layers.len() - 1;
        let out = &mut p.net.layers[last];
        out.weight = Param::from_tensor(Tensor::zeros([1, 4, 2], &device));
        out.bias = Param::from_tensor(Tensor::from_data(
            TensorData::new(bias.to_vec(), [1, 1, 2]),
            &device,
        ));
        let ls: Vec<f32> = sigma.iter().map(|x| x.ln()).collect();
        p.log_std = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(ls, [1, 2]),
            &device,
        )));
        p
    }

    #[test]
    fn iql_actor_log_prob_is_that_of_the_dataset_action_under_a_tanh_mean_gaussian() {
        let device = inference_device();
        let p = fixed_actor([0.5f32.atanh(), 0.0], [0.5, 1.0]);
        let s = tensor2(vec![0.3, -1.0, 2.0, 0.0, 0.0, 0.0], 2, 3, &device);
        let a = tensor2(vec![1.0, -1.0, 0.25, 0.0], 2, 2, &device);
        let lp = crate::nets::to_vec(p.dataset_log_prob(s.clone(), a));
        // Row 0: a = (1, −1), mean (0.5, 0), σ (0.5, 1):
        //   z = (1, −1): −½·1 − ln 0.5 − ½ln 2π  +  −½·1 − 0 − ½ln 2π = −2.144731.
        // Row 1: a = (0.25, 0): z = (−0.5, 0): −0.125 + 0.693147 − 0.918939 − 0.918939.
        let want = [-2.144_731_f32, -1.269_731];
        for (g, w) in lp.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{lp:?} vs {want:?}");
        }
        // Mean action tanh(μ); sampled actions are clipped to [−1, 1].
        let zeros = tensor2(vec![0.0; 4], 2, 2, &device);
        let act = crate::nets::to_vec(p.act(s.clone(), zeros));
        assert!(
            (act[0] - 0.5).abs() < 1e-6 && act[1].abs() < 1e-6,
            "{act:?}"
        );
        let big = tensor2(vec![10.0, -10.0, 0.2, 0.2], 2, 2, &device);
        let act = crate::nets::to_vec(p.act(s, big));
        assert_eq!((act[0], act[1]), (1.0, -1.0));
        assert!(
            (act[2] - 0.6).abs() < 1e-6 && (act[3] - 0.2).abs() < 1e-6,
            "{act:?}"
        );
    }

    #[test]
    fn min_max_normalises_and_refuses_constant_rewards() {
        assert_eq!(min_max(&[2.0, 4.0, 3.0]).unwrap(), vec![0.0, 1.0, 0.5]);
        assert!(min_max(&[1.0, 1.0]).is_err());
    }
}
