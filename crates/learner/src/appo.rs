//! APPO (Kang & Oh, ICLR 2025, "Adversarial policy optimization for offline preference-based
//! reinforcement learning"), the Table 2 baseline MCP's authors built on: offline PbRL as a
//! two-player game between a policy and a model, with conservatism from the game instead of
//! an explicit confidence set, and the reward reparameterised so that no reward network is
//! fitted (the paper's Table 5 lists only Q, V and π).
//!
//! The model is a pair (Q, V) whose reward is the inverse Bellman image
//!   r_Q(s, a, s') = Q(s, a) − γ(1 − d)V(s'),
//! with V held to the value of π under Q, V(s) = Q̄(s, π(s)). Under that reward Q is π's own
//! action value, so the performance-difference lemma turns π's advantage over the behaviour μ
//! into an expectation over the data alone:
//!   J(π; r_Q) − J(μ; r_Q) = E_{(s,a)~D}[Q(s, π(s)) − Q(s, a)] / (1 − γ).
//!
//! One gradient step, each part in a function of its own:
//! - [`Appo::model_update`] — the model player: Q ← argmin of
//!   λ·E_D[Q(s, π(s)) − Q(s, a)] + L_pref(r_Q) + ρ·E[r_Q²]. Among the models the
//!   preferences find likely (the Bradley–Terry loss on whole labelled segments), the one
//!   most pessimistic about π relative to the data ([`relative_performance`]); the χ² term
//!   bounds the game's scale;
//! - [`Appo::value_update`] — V(s) ← Q̄(s, π(s)), the Bellman recursion that keeps Q π's value;
//! - [`Appo::policy_update`] — the policy player: π ← argmax E_D[Q(s, π(s))] on its slower
//!   learning rate (the two time scales of Table 5: 3e-4 against 3e-5);
//! - the target Q̄ ← τ Q + (1 − τ) Q̄.
//!
//! The policy player, by default, is ATAC's (Cheng et al. 2022, the practical algorithm of
//! the relative-pessimism game this one is an instance of): a tanh-squashed Gaussian that
//! maximises E[Q(s, ã) − α log π(ã|s)], ã ~ π(·|s), with α tuned to a target entropy of
//! −|A| (optionally Q/E|Q|, `appo.normalise_q`); the model player's relative term and V's recursion take π(s) as one such sample, so
//! the adversary lowers Q over where π may act, not at one point. It starts, as ATAC's does,
//! with a warm start (`appo.warmstart_steps`): π clones the data (its likelihood plus the
//! entropy bonus, at the model's rate) while the model player fits the preferences alone.
//! `appo.actor = "deterministic"` plays a = tanh(μ(s)) instead, optionally with a TD3+BC term
//! (`appo.bc_weight`). Only APPO's abstract and MCP's account of it were at hand: the form
//! above, the weights λ, ρ and what is taken from ATAC are this implementation's reading
//! (ARCHITECTURE.md, departures).

use crate::config::{AppoActor, LearnerConfig};
use crate::data::{TrainData, normal_tensor, sample_indices};
use crate::error::{LearnerError, Result, finite};
use crate::iql::{Batch, discounted_next_value};
use crate::nets::{EnsMlp, Policy, PolicyHead, scalar, to_vec};
use crate::optim::{adam, normalised_ascent, soft_update};
use crate::reward_mle::soft_bce;
use crate::sac::Temperature;
use crate::streams::{self, stream};
use crate::trainer::StepMetrics;
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// π's relative performance under the model, E_D[Q(s, π(s)) − Q(s, a)] (J(π) − J(μ) up to
/// 1/(1 − γ)): `q_pi` and `q_data` of the same states, `[B]`.
pub fn relative_performance(q_pi: Tensor<1>, q_data: Tensor<1>) -> Tensor<1> {
    (q_pi - q_data).mean()
}

/// The state of an APPO run between gradient steps.
pub struct Appo {
    pub cfg: LearnerConfig,
    pub(crate) data: TrainData,
    pub(crate) device: Device,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) step: u64,
    /// Q, its target copy (inference device), V and π.
    pub(crate) q: EnsMlp,
    pub(crate) q_target: EnsMlp,
    pub(crate) v: EnsMlp,
    pub(crate) policy: Policy,
    pub(crate) q_optim: ModuleOptimizer,
    pub(crate) v_optim: ModuleOptimizer,
    pub(crate) pi_optim: ModuleOptimizer,
    /// The Gaussian actor's α (unused by the deterministic one) and its optimiser.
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
    /// A fresh run on `data` (`device`: the training device).
    pub fn new(cfg: LearnerConfig, data: TrainData, device: Device) -> Result<Self> {
        if data.pref_idx0.is_empty() {
            return Err(LearnerError::Data(
                "APPO fits its model to preferences, and the data has none".into(),
            ));
        }
        let c = &cfg.appo;
        let mut init = stream(cfg.seed, streams::APPO_INIT);
        let q = EnsMlp::new(
            1,
            data.sa_dim(),
            &c.hidden,
            1,
            c.activation,
            &mut init,
            &device,
        );
        let v = EnsMlp::new(
            1,
            data.obs_dim,
            &c.hidden,
            1,
            c.activation,
            &mut init,
            &device,
        );
        let policy = Policy::new(
            data.obs_dim,
            data.act_dim,
            &c.hidden,
            c.activation,
            (cfg.iql.log_std_min, cfg.iql.log_std_max),
            match c.actor {
                AppoActor::Gaussian => PolicyHead::TanhGaussian,
                AppoActor::Deterministic => PolicyHead::TanhDeterministic,
            },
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

    /// One step of the game: the model player, V's recursion, the policy player, the target.
    pub fn train_step(&mut self) -> Result<StepMetrics> {
        let c = &self.cfg.appo;
        let warm = self.step < c.warmstart_steps;
        let idx = sample_indices(self.data.n, c.batch, &mut self.rng);
        let pairs = sample_indices(self.data.pref_idx0.len(), c.pref_batch, &mut self.rng);
        let batch = Batch::gather(&self.data, &idx, &self.device);
        // (s, π(s)) once: π does not move until the policy player's turn.
        let sa_pi = self.policy_pairs(&batch);
        let mut values = self.model_update(&batch, &pairs, sa_pi.clone(), warm)?;
        values.extend(self.value_update(&batch, sa_pi)?);
        values.extend(self.policy_update(&batch, warm)?);
        self.q_target = soft_update(&self.q_target, &self.q.valid(), self.cfg.appo.target_tau);
        self.step += 1;
        Ok(StepMetrics {
            step: self.step,
            values,
        })
    }

    /// Q(s, a) of `sa [N, S+A]` under `q`, `[N]`.
    fn q_of(q: &EnsMlp, sa: Tensor<2>) -> Tensor<1> {
        let n = sa.dims()[0];
        q.forward(sa.unsqueeze_dim(0)).reshape([n])
    }

    /// (s, π(s)) of a batch's states, π detached, on the inference device: the Gaussian
    /// actor's one sample ã ~ π(·|s) per state, the deterministic actor's tanh(μ(s)).
    fn policy_pairs(&mut self, batch: &Batch) -> Tensor<2> {
        let s = batch.s.clone().inner();
        let pi = self.policy.valid();
        let a = match self.cfg.appo.actor {
            AppoActor::Deterministic => pi.mean_action(s.clone()),
            AppoActor::Gaussian => {
                let dev = self.device.clone().inner();
                let eps = normal_tensor(batch.len, self.data.act_dim, &mut self.rng, &dev);
                pi.act(s.clone(), eps)
            }
        };
        Tensor::cat(vec![s, a], 1)
    }

    /// The model player: Q ← argmin λ·E_D[Q(s, π(s)) − Q(s, a)] + L_pref(r_Q) + ρ·E[r_Q²],
    /// r_Q = Q(s, a) − γ(1 − d)V(s') (V detached), the preference loss on the labelled pairs
    /// `pairs`' whole segments, the relative term and ρ's on the transitions of `batch` too;
    /// `sa_pi` is (s, π(s)) of the batch's states ([`Self::policy_pairs`]). In the warm start
    /// (`warm`) λ is 0: the preferences alone, as ATAC's critic fits its Bellman error alone.
    pub fn model_update(
        &mut self,
        batch: &Batch,
        pairs: &[usize],
        sa_pi: Tensor<2>,
        warm: bool,
    ) -> Result<BTreeMap<String, f64>> {
        let c = self.cfg.appo.clone();
        let lambda = if warm { 0.0 } else { c.lambda };
        let d = &self.data;
        let (l, n, b) = (d.segment_len, pairs.len(), batch.len);
        let side = |idx: &[usize]| -> Vec<usize> {
            let starts: Vec<usize> = pairs.iter().map(|&p| idx[p]).collect();
            TrainData::expand_windows(&starts, l)
        };
        let rows: Vec<usize> = side(&d.pref_idx0)
            .into_iter()
            .chain(side(&d.pref_idx1))
            .chain(batch.idx.iter().copied())
            .collect();
        let all = Batch::gather(d, &rows, &self.device);
        // Q and r_Q of σ⁰'s steps, σ¹'s, then the batch's, in one pass.
        let q_all = Self::q_of(&self.q, all.sa.clone());
        let next_v = Tensor::from_inner(discounted_next_value(&self.v, &all, c.gamma));
        let r = q_all.clone() - next_v;
        let m = n * l;
        let segment_return = |from: usize| r.clone().narrow(0, from, m).reshape([n, l]).sum_dim(1);
        let logit = (segment_return(m) - segment_return(0)).reshape([n]);
        let labels: Vec<f32> = pairs.iter().map(|&p| d.pref_labels[p]).collect();
        let y = Tensor::<1>::from_floats(labels.as_slice(), &self.device);
        let pref = soft_bce(logit.clone(), y);
        let q_data = q_all.narrow(0, 2 * m, b);
        let q_pi = Self::q_of(&self.q, Tensor::from_inner(sa_pi));
        let relative = relative_performance(q_pi, q_data.clone());
        let reg = r.powi_scalar(2).mean();
        let loss =
            pref.clone() + relative.clone().mul_scalar(lambda) + reg.mul_scalar(c.reg_lambda);
        let value = finite(self.step, "q_loss", scalar(loss.clone()))?;
        let (pref_value, gap) = (scalar(pref), -scalar(relative));
        let q_mean = scalar(q_data.mean());
        let accuracy = decided_accuracy(&to_vec(logit.detach()), &labels);
        let grads = GradientsParams::from_grads(loss.backward(), &self.q);
        self.q = self.q_optim.step(c.lr, self.q.clone(), grads);
        let mut out = BTreeMap::from([
            ("q_loss".to_string(), value),
            ("pref_loss".to_string(), pref_value),
            ("gap".to_string(), gap),
            ("q_mean".to_string(), q_mean),
        ]);
        if let Some(a) = accuracy {
            out.insert("pref_accuracy".to_string(), a);
        }
        Ok(out)
    }

    /// V(s) ← Q̄(s, π(s)) by least squares (target Q̄, π detached; `sa_pi` as for
    /// [`Self::model_update`]).
    pub fn value_update(
        &mut self,
        batch: &Batch,
        sa_pi: Tensor<2>,
    ) -> Result<BTreeMap<String, f64>> {
        let b = batch.len;
        let target = Self::q_of(&self.q_target, sa_pi);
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

    /// The policy player (Q held fixed), at `appo.pi_lr` — in the warm start (`warm`) it
    /// clones the data instead, at `appo.lr`.
    pub fn policy_update(&mut self, batch: &Batch, warm: bool) -> Result<BTreeMap<String, f64>> {
        let lr = if warm {
            self.cfg.appo.lr
        } else {
            self.cfg.appo.pi_lr
        };
        let (loss, mut out) = match self.cfg.appo.actor {
            AppoActor::Deterministic => self.deterministic_loss(batch, warm),
            AppoActor::Gaussian => self.gaussian_loss(batch, warm)?,
        };
        let value = finite(self.step, "pi_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.policy);
        self.policy = self.pi_optim.step(lr, self.policy.clone(), grads);
        out.insert("pi_loss".to_string(), value);
        Ok(out)
    }

    /// The deterministic actor's loss: −E_D[Q(s, tanh(μ(s)))], with TD3+BC's anchor when
    /// `appo.bc_weight` > 0; ‖π(s) − a‖² in the warm start (`warm`). Also ‖π(s) − a‖².
    fn deterministic_loss(&self, batch: &Batch, warm: bool) -> (Tensor<1>, BTreeMap<String, f64>) {
        let a = self.policy.mean_action(batch.s.clone());
        let mse = (a.clone() - batch.a.clone()).powi_scalar(2).mean();
        let data_mse = scalar(mse.clone());
        let sa = Tensor::cat(vec![batch.s.clone(), a], 1);
        let q = Self::q_of(&self.q.clone().no_grad(), sa);
        let bc = self.cfg.appo.bc_weight;
        let loss = if warm {
            mse
        } else if bc > 0.0 {
            // TD3+BC's form: the ascent normalised by E|Q| so that `bc_weight` is scale-free.
            normalised_ascent(q).0 + mse.mul_scalar(bc)
        } else {
            q.mean().neg()
        };
        (loss, BTreeMap::from([("action_mse".to_string(), data_mse)]))
    }

    /// The Gaussian actor's loss (ATAC's): E[α log π(ã|s) − Q(s, ã)], ã ~ π(·|s)
    /// reparameterised, Q divided by E|Q| with `appo.normalise_q`; −E_D[log π(a|s)] +
    /// α E[log π(ã|s)] in the warm start (`warm`). α is stepped first, towards the target
    /// entropy, on this batch's samples.
    fn gaussian_loss(
        &mut self,
        batch: &Batch,
        warm: bool,
    ) -> Result<(Tensor<1>, BTreeMap<String, f64>)> {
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
        let bonus = log_prob.mean().mul_scalar(alpha);
        let loss = if warm {
            bonus
                - self
                    .policy
                    .squashed_log_prob(batch.s.clone(), batch.a.clone())
                    .mean()
        } else {
            let sa = Tensor::cat(vec![batch.s.clone(), sample.action], 1);
            let q = Self::q_of(&self.q.clone().no_grad(), sa);
            let ascent = if self.cfg.appo.normalise_q {
                normalised_ascent(q).0
            } else {
                q.mean().neg()
            };
            bonus + ascent
        };
        // ‖tanh(μ(s)) − a‖², of the μ this step's sample was drawn around.
        let mean = burn::tensor::activation::tanh(sample.mean.inner());
        let mse = scalar((mean - batch.a.clone().inner()).powi_scalar(2).mean());
        Ok((
            loss,
            BTreeMap::from([
                ("action_mse".to_string(), mse),
                ("entropy".to_string(), entropy),
                ("alpha".to_string(), alpha),
                ("alpha_loss".to_string(), alpha_value),
            ]),
        ))
    }

    /// H̄: `appo.target_entropy`, or −|A|.
    fn target_entropy(&self) -> f64 {
        self.cfg
            .appo
            .target_entropy
            .unwrap_or(-(self.data.act_dim as f64))
    }
}

/// The fraction of the decided pairs (label ≠ ½) whose logit points the label's way; `None`
/// when every pair is a tie.
fn decided_accuracy(logits: &[f32], labels: &[f32]) -> Option<f64> {
    let decided: Vec<bool> = logits
        .iter()
        .zip(labels)
        .filter(|(_, y)| (**y - 0.5).abs() > 1e-6)
        .map(|(z, y)| (*z > 0.0) == (*y > 0.5))
        .collect();
    (!decided.is_empty())
        .then(|| decided.iter().filter(|&&ok| ok).count() as f64 / decided.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::inference_device;

    #[test]
    fn relative_performance_and_accuracy_match_hand_computation() {
        let t = |v: &[f32]| Tensor::<1>::from_floats(v, &inference_device());
        // ((1 − 3) + (2 − 0.5)) / 2 = −0.25
        let g = scalar(relative_performance(t(&[1.0, 2.0]), t(&[3.0, 0.5])));
        assert!((g + 0.25).abs() < 1e-6, "{g}");
        // Ties are left out; 2 of the 3 decided pairs point the label's way.
        let acc = decided_accuracy(&[1.0, -2.0, 0.5, 3.0], &[1.0, 1.0, 0.5, 1.0]);
        assert_eq!(acc, Some(2.0 / 3.0));
        assert_eq!(decided_accuracy(&[1.0], &[0.5]), None);
    }
}
