//! Algorithm 2 — the MCP trainer: holds r̂, P̂ (steps 1–2), the trainable copies r, P, the
//! policy π_t with its trust-region anchor π_old, their optimisers and the random stream, and
//! runs step 3 one gradient step at a time. Checkpoints capture all of it.

use crate::ablations::Critic;
use crate::config::{LearnerConfig, Planner};
use crate::data::TrainData;
use crate::dynamics_mle::{DynamicsReport, dynamics_mle};
use crate::dynamics_model::Dynamics;
use crate::error::{LearnerError, Result};
use crate::nets::{EnsMlp, Policy, PolicyHead, RewardEnsemble};
use crate::optim::adam;
use crate::progress::{Progress, Shared};
use crate::reward_mle::{RewardReport, reward_mle, reward_table};
use crate::rollout::{DeltaScale, Models};
use crate::streams::{self, stream};
use crate::trainer::StepMetrics;
use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::tensor::Device;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// The products of steps 1 and 2, frozen (inference device).
#[derive(Debug, Clone)]
pub struct Pretrained {
    pub reward_hat: RewardEnsemble,
    pub dynamics_hat: Dynamics,
    pub reward_report: RewardReport,
    pub dynamics_report: DynamicsReport,
}

/// Steps 1–2: r̂ and P̂ (elites only). `device` is the autodiff training device.
pub fn pretrain(
    cfg: &LearnerConfig,
    data: &TrainData,
    device: &Device,
    progress: &mut (dyn Progress + Send),
) -> Result<Pretrained> {
    pretrain_from(cfg, data, device, progress, Fitted::default())
}

/// Models of steps 1–2 fitted before (a cache), on the inference device, with their reports.
#[derive(Debug, Clone, Default)]
pub struct Fitted {
    pub reward: Option<(RewardEnsemble, RewardReport)>,
    pub dynamics: Option<(Dynamics, DynamicsReport)>,
}

/// Steps 1–2, fitting only what `have` lacks.
///
/// The two fits share nothing but the data, and each draws from its own stream (1: r̂,
/// 2: P̂), so they run side by side on two threads — the result is the same as one after the
/// other, in the time of the longer one — and a model taken from `have` is the one its own
/// fit would have produced for the same seed, config and data.
pub fn pretrain_from(
    cfg: &LearnerConfig,
    data: &TrainData,
    device: &Device,
    progress: &mut (dyn Progress + Send),
    have: Fitted,
) -> Result<Pretrained> {
    let shared = Shared::new(progress);
    let fit_dynamics = || {
        let mut progress = &shared;
        dynamics_mle(
            &cfg.dynamics,
            data,
            &mut stream(cfg.seed, streams::DYNAMICS_MLE),
            device,
            &mut progress,
        )
        .map(|(m, r)| (m.valid(), r))
    };
    let fit_reward = || {
        let mut progress = &shared;
        reward_mle(
            &cfg.reward,
            data,
            &mut stream(cfg.seed, streams::REWARD_MLE),
            device,
            &mut progress,
        )
        .map(|(m, r)| (m.valid(), r))
    };
    let Fitted { reward, dynamics } = have;
    let (reward, dynamics) = std::thread::scope(|s| {
        let dynamics = s.spawn(|| dynamics.map_or_else(fit_dynamics, Ok));
        let reward = reward.map_or_else(fit_reward, Ok);
        let dynamics = dynamics
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        (reward, dynamics)
    });
    let (reward_hat, reward_report) = reward?;
    let (dynamics_hat, dynamics_report) = dynamics?;
    Ok(Pretrained {
        reward_hat,
        dynamics_hat,
        reward_report,
        dynamics_report,
    })
}

/// The state of an MCP run between gradient steps.
pub struct Mcp {
    pub cfg: LearnerConfig,
    pub(crate) data: TrainData,
    pub(crate) device: Device,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) step: u64,
    pub(crate) hat: Pretrained,
    /// r̂(s_i, a_i) of every dataset transition.
    pub(crate) reward_hat_table: Vec<f32>,
    /// Trainable r, P (Algorithm 2 (a)(i): initialised once from r̂, P̂).
    pub(crate) models: Models,
    /// The same weights without parameter gradients, for step (b).
    pub(crate) frozen: Models,
    /// The same weights on the inference device, for the gradient-free rollouts of the
    /// `reinforce` objective and the critic's TD targets.
    pub(crate) frozen_inner: Models,
    /// Δs scale on the inference device.
    pub(crate) scale_inner: DeltaScale,
    pub(crate) model_optim: ModuleOptimizer,
    pub(crate) policy: Policy,
    /// π_old of the KL trust region (inference device).
    pub(crate) policy_old: Policy,
    pub(crate) policy_optim: ModuleOptimizer,
    pub(crate) critic: Option<Critic>,
    pub(crate) scale: DeltaScale,
    pub(crate) sub_starts: Vec<usize>,
    pub(crate) seg_starts: Vec<usize>,
}

impl std::fmt::Debug for Mcp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mcp")
            .field("step", &self.step)
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

impl Mcp {
    /// Start step 3 from the pretrained models. Algorithm 2 line 1 asks for a uniform initial
    /// policy; a freshly initialised tanh-Gaussian with near-zero mean is close to that.
    pub fn new(
        cfg: LearnerConfig,
        data: TrainData,
        hat: Pretrained,
        device: Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let m = &cfg.mcp;
        let mut init_rng = stream(cfg.seed, streams::MCP_INIT);
        let models = Models {
            reward: RewardEnsemble {
                net: hat.reward_hat.net.clone(),
            }
            .fork(&device),
            dynamics: hat.dynamics_hat.clone().fork(&device),
        }
        .train();
        let mut models = models;
        if !m.adversary_logvar_bounds {
            models.dynamics = models.dynamics.fix_logvar_bounds();
        }
        let policy = Policy::new(
            data.obs_dim,
            data.act_dim,
            &m.policy_hidden,
            m.policy_activation,
            (m.log_std_min, m.log_std_max),
            PolicyHead::TanhGaussian,
            &mut init_rng,
            &device,
        );
        let critic = (m.planner == Planner::Value).then(|| {
            let q = EnsMlp::new(
                1,
                data.sa_dim(),
                &m.critic_hidden,
                1,
                m.policy_activation,
                &mut init_rng,
                &device,
            );
            Critic {
                target: q.valid(),
                q,
                optim: adam(m.adam_eps),
            }
        });
        let sub_starts = data.window_starts(m.sub_len);
        let seg_starts = data.window_starts(m.segment_len);
        if sub_starts.is_empty() || seg_starts.is_empty() {
            return Err(LearnerError::Data(format!(
                "no episode is as long as h = {} and the segment length {}",
                m.sub_len, m.segment_len
            )));
        }
        let reward_hat_table = reward_table(&hat.reward_hat, &data);
        Ok(Self {
            scale: DeltaScale::new(&data, &device),
            frozen: models.clone().no_grad(),
            frozen_inner: models.valid(),
            scale_inner: DeltaScale::new(&data, &device.clone().inner()),
            models,
            model_optim: adam(m.adam_eps),
            policy_old: policy.valid(),
            policy,
            policy_optim: adam(m.adam_eps),
            critic,
            rng: stream(cfg.seed, streams::MCP_LOOP),
            step: 0,
            hat,
            reward_hat_table,
            sub_starts,
            seg_starts,
            data,
            device,
            cfg,
        })
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn total_steps(&self) -> u64 {
        self.cfg.mcp.steps
    }

    pub fn data(&self) -> &TrainData {
        &self.data
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    pub fn pretrained(&self) -> &Pretrained {
        &self.hat
    }

    /// r̂(s_i, a_i) of every dataset transition, as E1 reads it. Tests shift it by
    /// rounding-sized amounts, as other matrix kernels would.
    #[doc(hidden)]
    pub fn reward_hat_table_mut(&mut self) -> &mut [f32] {
        &mut self.reward_hat_table
    }

    /// The trainable (r, P) of step 4(a) as they stand.
    pub fn trained_models(&self) -> &Models {
        &self.models
    }

    /// One iteration t of Algorithm 2 step 4: (a) every `model_update_period` steps, then (b).
    pub fn train_step(&mut self) -> Result<StepMetrics> {
        let mut values = BTreeMap::new();
        if self.step.is_multiple_of(self.cfg.mcp.model_update_period) {
            values.extend(self.conservative_model_update()?);
            self.refresh_frozen();
        }
        if self.critic.is_some() {
            values.extend(self.critic_update()?);
        }
        values.extend(self.policy_update()?);
        self.step += 1;
        Ok(StepMetrics {
            step: self.step,
            values,
        })
    }

    /// Re-derive the gradient-free copies of (r, P) after the models changed.
    pub(crate) fn refresh_frozen(&mut self) {
        self.frozen = self.models.clone().no_grad();
        self.frozen_inner = self.models.valid();
    }

    /// β_KL at the current step.
    pub(crate) fn kl_coef(&self) -> f64 {
        let m = &self.cfg.mcp;
        match m.kl_decay {
            crate::config::KlDecay::Constant => m.kl_coef,
            crate::config::KlDecay::Linear => {
                m.kl_coef * (1.0 - self.step as f64 / m.steps.max(1) as f64).max(0.0)
            }
        }
    }
}
