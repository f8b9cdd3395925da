//! Algorithm 2, line 3 — **Learn transition kernel**: P̂ = argmax Σ log P(s'|s,a).
//!
//! A Gaussian ensemble over the standardised state change Δs, trained by NLL with learnable
//! log-variance bounds; min(10 000, 10 %) transitions held out; early stopping after `patience`
//! epochs without a > 1 % holdout improvement; the members with lowest holdout MSE are elites.
//! The factored model (§5.2) trains the same way, head by head; KNR (§5.1) is one ridge
//! regression in closed form on the same training split ([`crate::dynamics_model`]).

use crate::config::{DynamicsConfig, DynamicsKind};
use crate::data::{TrainData, permutation};
use crate::dynamics_model::{Dynamics, factor_parents, knr_fit};
use crate::error::{Result, finite};
use crate::nets::{scalar, to_vec};
use crate::progress::Progress;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::time::Instant;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DynamicsReport {
    pub train_transitions: usize,
    pub holdout_transitions: usize,
    pub epochs: usize,
    /// Holdout MSE of every member relative to the variance of its targets (mean over the
    /// modelled dims; 0 = perfect, 1 = no better than the mean change), and the elites.
    pub holdout_mse: Vec<f64>,
    pub elites: Vec<usize>,
    /// Mean holdout MSE of the elites.
    pub elite_mse: f64,
    pub seconds: f64,
    /// The factored model's parents: the state dims each modelled dim reads.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parents: Option<Vec<Vec<usize>>>,
}

/// Train the ensemble and return **the elites only**, as a smaller ensemble.
pub fn dynamics_mle(
    cfg: &DynamicsConfig,
    data: &TrainData,
    rng: &mut ChaCha8Rng,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(Dynamics, DynamicsReport)> {
    let t0 = Instant::now();
    let order = permutation(data.n, rng);
    let n_hold = ((data.n as f64 * cfg.holdout_frac) as usize)
        .min(cfg.holdout_max)
        .min(data.n / 2);
    let (hold, train) = order.split_at(n_hold);
    if cfg.kind == DynamicsKind::Knr {
        return knr_mle(cfg, data, (hold, train), rng, device, progress, t0);
    }
    let e = cfg.members;
    let parents = match cfg.kind {
        DynamicsKind::Factored => Some(factor_parents(cfg, data)?),
        _ => None,
    };
    let none = vec![Vec::new(); data.dyn_dim()];
    let mut model = Dynamics::new(
        cfg,
        data,
        e,
        parents.as_deref().unwrap_or(&none),
        rng,
        device,
    );
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let batches = train.len() / cfg.batch.min(train.len()).max(1);
    let batch = cfg.batch.min(train.len());
    let mut best = vec![f64::INFINITY; e];
    let mut stale = 0usize;
    let mut epochs = 0usize;
    let mut mse = vec![f64::NAN; e];
    let mut step = 0u64;
    let total = (cfg.max_epochs * batches) as u64;
    while epochs < cfg.max_epochs {
        let perms: Vec<Vec<usize>> = (0..e).map(|_| permutation(train.len(), rng)).collect();
        let mut last = f64::NAN;
        for b in 0..batches {
            let idx: Vec<usize> = perms
                .iter()
                .flat_map(|p| p[b * batch..(b + 1) * batch].iter().map(|&k| train[k]))
                .collect();
            let x = Tensor::<3>::from_data(
                TensorData::new(data.gather_sa(&idx), [e, batch, data.sa_dim()]),
                device,
            );
            let y = Tensor::<3>::from_data(
                TensorData::new(data.gather_delta_target(&idx), [e, batch, data.dyn_dim()]),
                device,
            );
            let (mean, logvar) = model.forward(x);
            // Mean by squared error; log-variance by the Gaussian NLL at the detached mean.
            let mse = (mean.clone() - y.clone()).powi_scalar(2).mean();
            let nll = mse
                + ((mean.detach() - y).powi_scalar(2) * logvar.clone().neg().exp() + logvar).mean();
            let loss = nll + model.bound_penalty();
            last = finite(step, "dynamics_nll", scalar(loss.clone()))?;
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(cfg.lr, model, grads);
            step += 1;
            if b % 64 == 0 {
                progress.update(
                    "dynamics",
                    step,
                    total,
                    &format!("epoch {} nll {last:.3}", epochs + 1),
                );
            }
        }
        epochs += 1;
        mse = holdout_mse(&model.valid(), data, hold);
        let mut improved = false;
        for (m, &v) in mse.iter().enumerate() {
            if (best[m] - v) / best[m].abs().max(1e-12) > cfg.min_improvement
                || best[m].is_infinite()
            {
                best[m] = v;
                improved = true;
            }
        }
        stale = if improved { 0 } else { stale + 1 };
        tracing::debug!(epoch = epochs, nll = last, ?mse, "dynamics epoch");
        progress.update(
            "dynamics",
            step,
            total,
            &format!(
                "epoch {epochs} nll {last:.3} holdout mse {:.4}",
                mean_of(&mse)
            ),
        );
        if stale >= cfg.patience {
            break;
        }
    }
    progress.finish("dynamics");
    let mut ranked: Vec<usize> = (0..e).collect();
    ranked.sort_by(|&a, &b| mse[a].total_cmp(&mse[b]));
    let mut elites = ranked[..cfg.elites].to_vec();
    elites.sort_unstable();
    let elite_mse = mean_of(&elites.iter().map(|&m| mse[m]).collect::<Vec<_>>());
    let report = DynamicsReport {
        train_transitions: train.len(),
        holdout_transitions: hold.len(),
        epochs,
        holdout_mse: mse,
        elites: elites.clone(),
        elite_mse,
        seconds: t0.elapsed().as_secs_f64(),
        parents,
    };
    tracing::info!(?report, "dynamics MLE done");
    Ok((model.select_members(&elites), report))
}

/// Step 2 for KNR: the closed-form fit on the training split, reported like an ensemble of
/// one (its holdout MSE on the same holdout).
fn knr_mle(
    cfg: &DynamicsConfig,
    data: &TrainData,
    (hold, train): (&[usize], &[usize]),
    rng: &mut ChaCha8Rng,
    device: &Device,
    progress: &mut dyn Progress,
    t0: Instant,
) -> Result<(Dynamics, DynamicsReport)> {
    progress.update("dynamics", 0, 1, "KNR ridge regression");
    let model = Dynamics::Knr(knr_fit(cfg, data, train, rng, device)?);
    let mse = holdout_mse(&model.valid(), data, hold);
    progress.finish("dynamics");
    let report = DynamicsReport {
        train_transitions: train.len(),
        holdout_transitions: hold.len(),
        epochs: 1,
        elite_mse: mse[0],
        holdout_mse: mse,
        elites: vec![0],
        seconds: t0.elapsed().as_secs_f64(),
        parents: None,
    };
    tracing::info!(?report, "dynamics MLE (KNR, closed form) done");
    Ok((model, report))
}

fn mean_of(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Per-member holdout error of the predicted mean on `idx`, relative to the variance of each
/// modelled dim's target (0 = perfect, 1 = no better than the mean change), averaged over dims.
pub fn holdout_mse(model: &Dynamics, data: &TrainData, idx: &[usize]) -> Vec<f64> {
    let device = model.device();
    let e = model.members();
    let k = data.dyn_dim();
    let inv_var: Vec<f32> = data
        .dyn_dims
        .iter()
        .map(|&j| (data.delta_std[j] * data.delta_std[j] / data.delta_var[j]).min(1e12))
        .collect();
    let w = Tensor::<3>::from_data(TensorData::new(inv_var, [1, 1, k]), &device);
    let mut sums = vec![0f64; e];
    for c in idx.chunks(4096) {
        let x = Tensor::<2>::from_data(
            TensorData::new(data.gather_sa(c), [c.len(), data.sa_dim()]),
            &device,
        );
        let y = Tensor::<2>::from_data(
            TensorData::new(data.gather_delta_target(c), [c.len(), k]),
            &device,
        );
        let (mean, _) = model.forward(x.unsqueeze_dim(0));
        let se = to_vec(
            ((mean - y.unsqueeze_dim(0)).powi_scalar(2) * w.clone())
                .sum_dim(2)
                .sum_dim(1),
        );
        for (m, v) in se.iter().enumerate() {
            sums[m] += f64::from(*v);
        }
    }
    let denom = (idx.len() * k).max(1) as f64;
    sums.iter().map(|s| s / denom).collect()
}
