//! SAC (Haarnoja et al., 2018, with the automatic temperature): the online learner whose
//! replay buffer becomes a medium-replay dataset (issue 21; the environments are stepped by
//! the caller, through the sim-bridge).
//!
//! One update, each part in a function of its own, in the order of the paper's Algorithm 1:
//! - [`Sac::critic_update`]: both Q_k(s, a) by TD to y = r + γ(1 − d)(min_k Q̄_k(s', a') −
//!   α log π(a'|s')), a' ~ π(·|s') (target nets Q̄);
//! - [`Sac::actor_update`]: π by E[α log π(ã|s) − min_k Q_k(s, ã)], ã ~ π(·|s)
//!   reparameterised (tanh-squashed Gaussian, [`PolicyHead::TanhGaussian`]);
//! - [`Sac::temperature_update`]: log α by E[−log α · (log π(ã|s) + H̄)], H̄ the target
//!   entropy;
//! - the target Q̄ ← τ Q + (1 − τ) Q̄.
//!
//! Everything random draws from the agent's own ChaCha stream, and [`Sac::to_bytes`] /
//! [`Sac::from_bytes`] carry the whole state (weights, Adam moments, the stream's position),
//! so a run that is stopped and resumed makes the same updates as one that is not.

use crate::config::SacConfig;
use crate::data::{normal_tensor, sample_indices};
use crate::error::{LearnerError, Result, finite};
use crate::io::{RngState, load_module, load_optim, module_bytes, optim_bytes};
use crate::nets::{Activation, EnsMlp, Policy, PolicyHead, param, scalar, tensor2, to_vec};
use crate::optim::{adam, soft_update};
use crate::streams::{self, stream};
use burn::module::{Module, Param};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The learned temperature, log α, as a module so that Adam can step it (SAC's, and APPO's
/// entropy-regularised policy player).
#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<1>>,
}

impl Temperature {
    /// log α = ln(`init_alpha`) on `device`.
    pub fn new(init_alpha: f64, rng: &mut ChaCha8Rng, device: &Device) -> Self {
        let log_alpha =
            Tensor::from_data(TensorData::new(vec![init_alpha.ln() as f32], [1]), device);
        Self {
            log_alpha: param(log_alpha, rng),
        }
    }

    /// α = exp(log α).
    pub fn alpha(&self) -> f64 {
        scalar(self.log_alpha.val().exp())
    }

    /// The automatic temperature's loss E[−log α · (log π(ã|s) + H̄)] for log π(ã|s) of the
    /// policy's samples, `[B]`, taken off the graph (`.detach().inner()`), and the target
    /// entropy H̄.
    pub fn loss(&self, log_prob: Tensor<1>, target_entropy: f64) -> Tensor<1> {
        let gap = Tensor::<1>::from_inner(log_prob.add_scalar(target_entropy));
        (self.log_alpha.val().neg() * gap).mean()
    }
}

/// The transitions an agent learns from, row-major, in arrival order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Replay {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[N, obs_dim]`
    pub obs: Vec<f32>,
    /// `[N, act_dim]`, in [−1, 1]
    pub act: Vec<f32>,
    pub reward: Vec<f32>,
    /// `[N, obs_dim]`
    pub next_obs: Vec<f32>,
    /// The episode ended in a true terminal state (no bootstrapping); a time-limit
    /// truncation is not terminal.
    pub terminal: Vec<bool>,
}

impl Replay {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            ..Self::default()
        }
    }

    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Appends one transition.
    pub fn push(
        &mut self,
        obs: &[f32],
        act: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminal: bool,
    ) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(act.len(), self.act_dim);
        self.obs.extend_from_slice(obs);
        self.act.extend_from_slice(act);
        self.reward.push(reward);
        self.next_obs.extend_from_slice(next_obs);
        self.terminal.push(terminal);
    }

    /// Transitions `range` as a replay of their own (a checkpoint's chunk).
    pub fn slice(&self, range: std::ops::Range<usize>) -> Self {
        let (d, a) = (self.obs_dim, self.act_dim);
        Self {
            obs_dim: d,
            act_dim: a,
            obs: self.obs[range.start * d..range.end * d].to_vec(),
            act: self.act[range.start * a..range.end * a].to_vec(),
            reward: self.reward[range.clone()].to_vec(),
            next_obs: self.next_obs[range.start * d..range.end * d].to_vec(),
            terminal: self.terminal[range].to_vec(),
        }
    }

    /// Appends every transition of `other` (same dimensions).
    pub fn extend(&mut self, other: &Replay) {
        self.obs.extend_from_slice(&other.obs);
        self.act.extend_from_slice(&other.act);
        self.reward.extend_from_slice(&other.reward);
        self.next_obs.extend_from_slice(&other.next_obs);
        self.terminal.extend_from_slice(&other.terminal);
    }

    fn gather(&self, idx: &[usize], device: &Device) -> SacBatch {
        let (d, a, b) = (self.obs_dim, self.act_dim, idx.len());
        let rows = |src: &[f32], w: usize| -> Vec<f32> {
            idx.iter()
                .flat_map(|&i| src[i * w..(i + 1) * w].iter().copied())
                .collect()
        };
        let inner = device.clone().inner();
        let reward: Vec<f32> = idx.iter().map(|&i| self.reward[i]).collect();
        let not_done: Vec<f32> = idx
            .iter()
            .map(|&i| if self.terminal[i] { 0.0 } else { 1.0 })
            .collect();
        SacBatch {
            s: tensor2(rows(&self.obs, d), b, d, device),
            a: tensor2(rows(&self.act, a), b, a, device),
            s2: tensor2(rows(&self.next_obs, d), b, d, &inner),
            reward: Tensor::from_floats(reward.as_slice(), &inner),
            not_done: Tensor::from_floats(not_done.as_slice(), &inner),
        }
    }
}

/// One update's transitions: (s, a) on the training device, the TD target's inputs on the
/// inference device.
struct SacBatch {
    s: Tensor<2>,
    a: Tensor<2>,
    s2: Tensor<2>,
    reward: Tensor<1>,
    not_done: Tensor<1>,
}

/// A SAC agent between updates.
pub struct Sac {
    pub cfg: SacConfig,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    rng: ChaCha8Rng,
    updates: u64,
    target_entropy: f64,
    /// Twin Q (2 members, training device) and its target copy (inference device).
    q: EnsMlp,
    q_target: EnsMlp,
    policy: Policy,
    temperature: Temperature,
    q_optim: ModuleOptimizer,
    pi_optim: ModuleOptimizer,
    alpha_optim: ModuleOptimizer,
}

impl std::fmt::Debug for Sac {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sac")
            .field("updates", &self.updates)
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .finish_non_exhaustive()
    }
}

/// What [`Sac::to_bytes`] writes.
#[derive(Serialize, Deserialize)]
struct SacState {
    config: String,
    obs_dim: usize,
    act_dim: usize,
    updates: u64,
    rng: RngState,
    q: Vec<u8>,
    q_target: Vec<u8>,
    policy: Vec<u8>,
    temperature: Vec<u8>,
    q_optim: Vec<u8>,
    pi_optim: Vec<u8>,
    alpha_optim: Vec<u8>,
}

impl Sac {
    /// A fresh agent for `obs_dim`-dimensional states and `act_dim` actions in [−1, 1],
    /// initialised from `seed`'s stream. `device` is the training (autodiff) device.
    pub fn new(
        cfg: SacConfig,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: Device,
    ) -> Result<Self> {
        cfg.validate()?;
        if obs_dim == 0 || act_dim == 0 {
            return Err(LearnerError::Config(format!(
                "SAC needs states and actions (got {obs_dim} and {act_dim} dimensions)"
            )));
        }
        let mut init = stream(seed, streams::SAC_INIT);
        let q = EnsMlp::new(
            2,
            obs_dim + act_dim,
            &cfg.hidden,
            1,
            Activation::Relu,
            &mut init,
            &device,
        );
        let policy = Policy::new(
            obs_dim,
            act_dim,
            &cfg.hidden,
            Activation::Relu,
            (cfg.log_std_min, cfg.log_std_max),
            PolicyHead::TanhGaussian,
            &mut init,
            &device,
        );
        let temperature = Temperature::new(cfg.init_alpha, &mut init, &device);
        let eps = cfg.adam_eps;
        Ok(Self {
            target_entropy: cfg.target_entropy.unwrap_or(-(act_dim as f64)),
            q_target: q.valid(),
            q,
            policy,
            temperature,
            q_optim: adam(eps),
            pi_optim: adam(eps),
            alpha_optim: adam(eps),
            rng: stream(seed, streams::SAC_UPDATES),
            updates: 0,
            obs_dim,
            act_dim,
            device,
            cfg,
        })
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// α = exp(log α).
    pub fn alpha(&self) -> f64 {
        self.temperature.alpha()
    }

    /// Actions in [−1, 1] for states `obs [n, obs_dim]`: a = tanh(μ + σ·ε) with ε drawn from
    /// `rng`, or the mean action tanh(μ) when `deterministic`.
    pub fn act(&self, obs: &[f32], deterministic: bool, rng: &mut ChaCha8Rng) -> Vec<f32> {
        let n = obs.len() / self.obs_dim;
        let inner = self.device.clone().inner();
        let pi = self.policy.valid();
        let s = tensor2(obs.to_vec(), n, self.obs_dim, &inner);
        let eps = if deterministic {
            Tensor::zeros([n, self.act_dim], &inner)
        } else {
            normal_tensor(n, self.act_dim, rng, &inner)
        };
        to_vec(pi.act(s, eps))
    }

    /// One SAC update on a batch from the last `buffer_capacity` transitions of `replay`.
    pub fn update(&mut self, replay: &Replay) -> Result<BTreeMap<String, f64>> {
        if replay.len() < self.cfg.batch {
            return Err(LearnerError::Data(format!(
                "SAC update on {} transitions, fewer than a batch of {}",
                replay.len(),
                self.cfg.batch
            )));
        }
        let window = replay.len().min(self.cfg.buffer_capacity);
        let first = replay.len() - window;
        let idx: Vec<usize> = sample_indices(window, self.cfg.batch, &mut self.rng)
            .into_iter()
            .map(|i| first + i)
            .collect();
        let batch = replay.gather(&idx, &self.device);
        let mut out = self.critic_update(&batch)?;
        let log_prob = self.actor_update(&batch, &mut out)?;
        out.extend(self.temperature_update(log_prob)?);
        self.q_target = soft_update(&self.q_target, &self.q.valid(), self.cfg.tau);
        self.updates += 1;
        Ok(out)
    }

    /// min_k over the twin nets `net` of Q_k(s, a), `[B]`.
    fn min_q(net: &EnsMlp, s: Tensor<2>, a: Tensor<2>) -> Tensor<1> {
        let b = s.dims()[0];
        net.forward(Tensor::cat(vec![s, a], 1).unsqueeze_dim(0))
            .reshape([2, b])
            .min_dim(0)
            .reshape([b])
    }

    /// Both Q_k by TD to y = r + γ(1 − d)(min_k Q̄_k(s', a') − α log π(a'|s')).
    fn critic_update(&mut self, batch: &SacBatch) -> Result<BTreeMap<String, f64>> {
        let b = batch.reward.dims()[0];
        let inner = self.device.clone().inner();
        let alpha = self.alpha();
        let next = self.policy.valid().sample(
            batch.s2.clone(),
            normal_tensor(b, self.act_dim, &mut self.rng, &inner),
        );
        let next_log_prob = next.log_prob();
        let soft_q = Self::min_q(&self.q_target, batch.s2.clone(), next.action)
            - next_log_prob.mul_scalar(alpha);
        let y = batch.reward.clone() + (batch.not_done.clone() * soft_q).mul_scalar(self.cfg.gamma);
        let q = self
            .q
            .forward(Tensor::cat(vec![batch.s.clone(), batch.a.clone()], 1).unsqueeze_dim(0))
            .reshape([2, b]);
        let y: Tensor<2> = Tensor::from_inner(y.unsqueeze_dim(0));
        // Σ_k mean (Q_k − y)², the sum of the two critics' losses.
        let loss = (q.clone() - y).powi_scalar(2).mean().mul_scalar(2.0);
        let value = finite(self.updates, "sac_q_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.q);
        self.q = self.q_optim.step(self.cfg.lr, self.q.clone(), grads);
        Ok(BTreeMap::from([
            ("q_loss".to_string(), value),
            ("q_mean".to_string(), scalar(q.detach().mean())),
        ]))
    }

    /// π by E[α log π(ã|s) − min_k Q_k(s, ã)]; returns log π(ã|s) (detached) for α.
    fn actor_update(
        &mut self,
        batch: &SacBatch,
        out: &mut BTreeMap<String, f64>,
    ) -> Result<Tensor<1>> {
        let b = batch.reward.dims()[0];
        let alpha = self.alpha();
        let sample = self.policy.sample(
            batch.s.clone(),
            normal_tensor(b, self.act_dim, &mut self.rng, &self.device),
        );
        let log_prob = sample.log_prob();
        let q = Self::min_q(&self.q, batch.s.clone(), sample.action);
        let loss = (log_prob.clone().mul_scalar(alpha) - q).mean();
        let value = finite(self.updates, "sac_pi_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.policy);
        self.policy = self.pi_optim.step(self.cfg.lr, self.policy.clone(), grads);
        let log_prob = log_prob.detach().inner();
        out.insert("pi_loss".into(), value);
        out.insert("entropy".into(), -scalar(log_prob.clone().mean()));
        Ok(log_prob)
    }

    /// log α by E[−log α · (log π(ã|s) + H̄)].
    fn temperature_update(&mut self, log_prob: Tensor<1>) -> Result<BTreeMap<String, f64>> {
        let loss = self.temperature.loss(log_prob, self.target_entropy);
        let value = finite(self.updates, "sac_alpha_loss", scalar(loss.clone()))?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.temperature);
        self.temperature = self
            .alpha_optim
            .step(self.cfg.lr, self.temperature.clone(), grads);
        Ok(BTreeMap::from([
            ("alpha_loss".to_string(), value),
            ("alpha".to_string(), self.alpha()),
        ]))
    }

    /// The whole state: config, weights, Adam moments, the update stream's position.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let state = SacState {
            config: toml::to_string(&self.cfg).map_err(|e| LearnerError::Config(e.to_string()))?,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            updates: self.updates,
            rng: RngState::of(&self.rng),
            q: module_bytes(&self.q)?,
            q_target: module_bytes(&self.q_target)?,
            policy: module_bytes(&self.policy)?,
            temperature: module_bytes(&self.temperature)?,
            q_optim: optim_bytes(&self.q_optim)?,
            pi_optim: optim_bytes(&self.pi_optim)?,
            alpha_optim: optim_bytes(&self.alpha_optim)?,
        };
        bincode::serde::encode_to_vec(&state, bincode::config::standard())
            .map_err(|e| LearnerError::Snapshot(e.to_string()))
    }

    /// An agent in the state [`Sac::to_bytes`] wrote; `cfg` must be the saved config.
    pub fn from_bytes(cfg: SacConfig, bytes: &[u8], device: Device) -> Result<Self> {
        let bad = |what: &str, e: &dyn std::fmt::Display| {
            LearnerError::Snapshot(format!("SAC state, {what}: {e}"))
        };
        let (state, _): (SacState, _) =
            bincode::serde::decode_from_slice(bytes, bincode::config::standard())
                .map_err(|e| bad("decode", &e))?;
        let saved: SacConfig = toml::from_str(&state.config).map_err(|e| bad("config", &e))?;
        if saved != cfg {
            return Err(LearnerError::Config(format!(
                "the saved SAC config differs from this run's:\nsaved:\n{}\nthis run:\n{}",
                state.config,
                toml::to_string(&cfg).unwrap_or_default()
            )));
        }
        let mut t = Self::new(cfg, state.obs_dim, state.act_dim, 0, device)?;
        t.q = load_module(t.q.clone(), &state.q, "q")?;
        t.q_target = load_module(t.q_target.clone(), &state.q_target, "q_target")?;
        t.policy = load_module(t.policy.clone(), &state.policy, "policy")?;
        t.temperature = load_module(t.temperature.clone(), &state.temperature, "temperature")?;
        let load =
            |o: ModuleOptimizer, b: &[u8], what: &str| load_optim(o, b).map_err(|e| bad(what, &e));
        t.q_optim = load(t.q_optim, &state.q_optim, "q optimizer")?;
        t.pi_optim = load(t.pi_optim, &state.pi_optim, "pi optimizer")?;
        t.alpha_optim = load(t.alpha_optim, &state.alpha_optim, "alpha optimizer")?;
        t.updates = state.updates;
        t.rng = state.rng.restore();
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use rand::Rng;

    /// One-step episodes (every transition terminal) with reward −‖a − a*‖²: whatever the
    /// temperature, the best policy centres on a*, so SAC's mean action must reach it.
    #[test]
    fn sac_finds_the_best_action_of_a_one_step_problem() {
        let cfg = SacConfig {
            hidden: vec![32, 32],
            batch: 64,
            learning_starts: 0,
            ..SacConfig::default()
        };
        let mut sac = Sac::new(cfg, 2, 2, 0, crate::device::training_device()).unwrap();
        let best = [0.5f32, -0.3];
        let mut replay = Replay::new(2, 2);
        let mut rng = stream(0, 77);
        let reward = |a: &[f32]| -> f32 {
            -a.iter()
                .zip(best)
                .map(|(x, y)| (x - y).powi(2))
                .sum::<f32>()
        };
        for _ in 0..5000 {
            let s = [
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
            ];
            let a = sac.act(&s, false, &mut rng);
            replay.push(&s, &a, reward(&a), &s, true);
            if replay.len() >= 64 {
                sac.update(&replay).unwrap();
            }
        }
        let probe = [0.0f32, 0.0, 0.9, -0.9, -0.5, 0.4];
        let mean = sac.act(&probe, true, &mut rng);
        for a in mean.chunks(2) {
            assert!(
                (a[0] - best[0]).abs() < 0.1 && (a[1] - best[1]).abs() < 0.1,
                "mean action {a:?}, best {best:?}"
            );
        }
        // The state round-trips: the restored agent acts as the saved one.
        let bytes = sac.to_bytes().unwrap();
        let back =
            Sac::from_bytes(sac.cfg.clone(), &bytes, crate::device::training_device()).unwrap();
        assert_eq!(back.updates(), sac.updates());
        assert_eq!(back.act(&probe, true, &mut rng), mean);
    }
}
