//! Algorithm 2, step 4(a) — **Conservative model update** (every `model_update_period` steps):
//!
//! min_{r,P}  E_{d^{π_t}, P}[r(τ_eval) | s_sub] − r(τ_sub) + λ1·E1(r; D) + λ2·E2(P; D)
//!
//! (ii) τ_sub: h dataset steps from B start states s_sub; (iii) τ_eval: π_t rolled out from
//! s_sub for l steps under P; (iv) one Adam step on the trainable copies r and P.
//!
//! By default (`relative_per_step`) the two returns are compared per step, R_eval/l − R_sub/h:
//! with l ≠ h the sums move with a constant shift of r, which E1 cannot see (ARCHITECTURE.md,
//! departures).

use crate::config::{E1Pairs, E2Kind};
use crate::data::{TrainData, sample_from, sample_indices};
use crate::error::{Result, finite};
use crate::mcp::Mcp;
use crate::nets::{scalar, tensor2};
use crate::rollout::rollout_return;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use std::collections::BTreeMap;

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// |R_r(σ¹) − R_r(σ⁰) − (R_r̂(σ¹) − R_r̂(σ⁰))| below this counts as a tie (no gradient): a
/// 25-step sum of rewards in [−1, 1] carries rounding of about 1e-6.
const E1_TIE: f32 = 1e-5;

impl Mcp {
    /// One conservative step on (r, P); returns the terms as they were before the step.
    pub fn conservative_model_update(&mut self) -> Result<BTreeMap<String, f64>> {
        let (loss, out) = self.conservative_terms()?;
        let grads = GradientsParams::from_grads(loss.backward(), &self.models);
        let models = std::mem::replace(&mut self.models, self.frozen.clone());
        self.models = self.model_optim.step(self.cfg.mcp.model_lr, models, grads);
        Ok(out)
    }

    /// The model's value of π_t relative to the data, `mean R_eval − mean R_sub`, on the batch
    /// that random stream `seed` draws (the run's own stream is left untouched). Diagnostics
    /// and tests: a conservative step must lower it.
    pub fn conservative_gap(&mut self, seed: u64) -> Result<f64> {
        let saved = std::mem::replace(
            &mut self.rng,
            crate::streams::stream(seed, crate::streams::CONSERVATIVE_PROBE),
        );
        let terms = self.conservative_terms();
        self.rng = saved;
        let (_, out) = terms?;
        Ok(out["r_eval"] - out["r_sub"])
    }

    /// The loss of step 4(a)(iv) and its terms, on a fresh batch.
    fn conservative_terms(&mut self) -> Result<(Tensor<1>, BTreeMap<String, f64>)> {
        let m = self.cfg.mcp.clone();
        let (b, h, l) = (m.batch, m.sub_len, m.rollout_len);
        let (d, a) = (self.data.obs_dim, self.data.act_dim);
        let dev = self.device.clone();
        let r = &self.models.reward;
        let p = &self.models.dynamics;

        // (ii) τ_sub and R_sub = Σ_{j<h} r(s_j, a_j) along the dataset.
        let starts = sample_from(&self.sub_starts, b, &mut self.rng);
        let window = TrainData::expand_windows(&starts, h);
        let sa_sub = tensor2(self.data.gather_sa(&window), b * h, d + a, &dev);
        let r_sub = r
            .mean_reward(sa_sub)
            .reshape([b, h])
            .sum_dim(1)
            .reshape([b]);

        // (iii) τ_eval: π_t (no parameter gradient) rolled out for l steps under P.
        let pi = self.policy.clone().no_grad();
        let s_sub = tensor2(self.data.gather_obs(&starts), b, d, &dev);
        let r_eval = rollout_return(&pi, r, p, &self.scale, s_sub, None, l, &mut self.rng);

        let e1 = self.reward_deviation_e1();
        let e2 = self.dynamics_deviation_e2();

        // (iv) loss = mean R_eval − mean R_sub + λ1·E1 + λ2·E2, one Adam step on (r, P);
        // with `relative_per_step` (default) they are compared per step (R_eval/l − R_sub/h).
        let r_eval_mean = r_eval.mean();
        let r_sub_mean = r_sub.mean();
        let (per_eval, per_sub) = if m.relative_per_step {
            (1.0 / l as f64, 1.0 / h as f64)
        } else {
            (1.0, 1.0)
        };
        let mut loss = r_eval_mean.clone().mul_scalar(per_eval)
            + e1.clone().mul_scalar(m.lambda1)
            + e2.clone().mul_scalar(m.lambda2);
        if m.relative {
            loss = loss - r_sub_mean.clone().mul_scalar(per_sub);
        }
        let step = self.step;
        let mut out = BTreeMap::new();
        out.insert(
            "model_loss".into(),
            finite(step, "model_loss", scalar(loss.clone()))?,
        );
        out.insert(
            "r_eval".into(),
            finite(step, "r_eval", scalar(r_eval_mean))?,
        );
        out.insert("r_sub".into(), finite(step, "r_sub", scalar(r_sub_mean))?);
        out.insert("e1".into(), finite(step, "e1", scalar(e1))?);
        out.insert("e2".into(), finite(step, "e2", scalar(e2))?);
        Ok((loss, out))
    }

    /// E1(r; D) = mean_n |(R_r(σ¹) − R_r(σ⁰)) − (R_r̂(σ¹) − R_r̂(σ⁰))| over `e1_batch` segment
    /// pairs (random dataset segments, or the labelled pairs): how far r's preferences
    /// between segments drift from r̂'s.
    fn reward_deviation_e1(&mut self) -> Tensor<1> {
        let m = &self.cfg.mcp;
        let (d, a) = (self.data.obs_dim, self.data.act_dim);
        let dev = self.device.clone();
        let r = &self.models.reward;
        let (seg0, seg1) = match m.e1_pairs {
            E1Pairs::Random => (
                sample_from(&self.seg_starts, m.e1_batch, &mut self.rng),
                sample_from(&self.seg_starts, m.e1_batch, &mut self.rng),
            ),
            E1Pairs::Labelled => {
                let pick = sample_indices(self.data.pref_labels.len(), m.e1_batch, &mut self.rng);
                (
                    pick.iter().map(|&k| self.data.pref_idx0[k]).collect(),
                    pick.iter().map(|&k| self.data.pref_idx1[k]).collect(),
                )
            }
        };
        let len = m.segment_len;
        let n = seg0.len();
        let rows: Vec<usize> = TrainData::expand_windows(&seg0, len)
            .into_iter()
            .chain(TrainData::expand_windows(&seg1, len))
            .collect();
        let seg_r = r
            .mean_reward(tensor2(
                self.data.gather_sa(&rows),
                2 * n * len,
                d + a,
                &dev,
            ))
            .reshape([2, n, len])
            .sum_dim(2)
            .reshape([2, n]);
        let diff =
            seg_r.clone().slice([1..2, 0..n]).reshape([n]) - seg_r.slice([0..1, 0..n]).reshape([n]);
        let seg_hat = |st: &[usize]| -> Vec<f32> {
            st.iter()
                .map(|&i| self.reward_hat_table[i..i + len].iter().sum::<f32>())
                .collect()
        };
        let hat_diff: Vec<f32> = seg_hat(&seg1)
            .iter()
            .zip(seg_hat(&seg0))
            .map(|(x, y)| x - y)
            .collect();
        let gap = diff - Tensor::<1>::from_floats(hat_diff.as_slice(), &dev);
        // |gap| with no gradient where the gap is within rounding of 0 (`E1_TIE`): at the
        // first update r = r̂, and whether r̂'s table and r's forward agree to the last bit
        // depends on the matrix kernels. sign(±1e-7) = ±1 made that update push r a full
        // Adam step in a random direction per pair; sign(0) = 0 leaves it to the other terms.
        let sign = gap
            .clone()
            .inner()
            .sign()
            .mask_fill(gap.clone().inner().abs().lower_elem(E1_TIE), 0.0);
        (gap * Tensor::from_inner(sign)).mean()
    }

    /// E2(P; D) = mean over a batch of dataset (s, a) of the divergence between P(·|s, a) and
    /// P̂(·|s, a): KL(P ‖ P̂) summed over state dims, |log P(s'|s, a) − log P̂(s'|s, a)|, or
    /// the signed gap log P̂ − log P. Every dynamics kind gives a diagonal Gaussian, so the
    /// factored model's E2 is the sum of its per-factor terms and KNR's KL is
    /// ‖(W − Ŵ)φ‖²/2ζ² per dim.
    fn dynamics_deviation_e2(&mut self) -> Tensor<1> {
        let m = &self.cfg.mcp;
        let (d, a, b) = (self.data.obs_dim, self.data.act_dim, m.batch);
        let dev = self.device.clone();
        let p = &self.models.dynamics;
        let idx = sample_indices(self.data.n, b, &mut self.rng);
        let sa = tensor2(self.data.gather_sa(&idx), b, d + a, &dev);
        let (mu, lv) = p.forward(sa.clone().unsqueeze_dim(0));
        let (mu_hat, lv_hat) = self.hat.dynamics_hat.forward(sa.inner().unsqueeze_dim(0));
        let (mu_hat, lv_hat) = (Tensor::from_inner(mu_hat), Tensor::from_inner(lv_hat));
        match m.e2 {
            E2Kind::Kl => {
                // KL(N(μ, e^lv) ‖ N(μ̂, e^lv̂)) per dim, summed over dims.
                let kl = (lv_hat.clone() - lv.clone()
                    + (lv.exp() + (mu - mu_hat).powi_scalar(2)) / lv_hat.exp())
                .sub_scalar(1.0)
                .mul_scalar(0.5);
                kl.sum_dim(2).mean()
            }
            E2Kind::AbsLoglik | E2Kind::LoglikGap => {
                let y = Tensor::<3>::from_data(
                    burn::tensor::TensorData::new(
                        self.data.gather_delta_target(&idx),
                        [1, b, self.data.dyn_dim()],
                    ),
                    &dev,
                );
                let ll = |mu: Tensor<3>, lv: Tensor<3>| {
                    ((y.clone() - mu).powi_scalar(2) / lv.clone().exp() + lv)
                        .add_scalar(LN_2PI)
                        .mul_scalar(-0.5)
                        .sum_dim(2)
                };
                let gap = ll(mu_hat, lv_hat) - ll(mu, lv);
                if m.e2 == E2Kind::LoglikGap {
                    // E_D[log P̂ − log P] (§5.1), signed.
                    gap.mean()
                } else {
                    gap.abs().mean()
                }
            }
        }
    }
}
