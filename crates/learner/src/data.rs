//! The training view of a dataset: z-normalised states, the standardised Δs targets, valid
//! start indices for sub-trajectories and segments, and row gathering for batches.

use crate::error::{LearnerError, Result};
use mcp_dataset::{Dataset, Preferences};
use mcp_proto::msg::NormStats;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Std floor of the state normalisation (SPEC §2).
pub const STD_FLOOR: f32 = 1e-3;
/// Std floor of the Δs standardisation (dims that never change stay at zero).
pub const DELTA_STD_FLOOR: f32 = 1e-4;

#[derive(Debug, Clone)]
pub struct TrainData {
    pub n: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `s̃ = (s − μ)/σ`, row-major `[n, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[n, act_dim]`.
    pub act: Vec<f32>,
    /// `s̃'`, `[n, obs_dim]`.
    pub next_obs: Vec<f32>,
    /// Dataset true reward (only for IQL-style baselines and reports, never by MCP).
    pub reward: Vec<f32>,
    /// Dynamics target transform: target = (s̃' − s̃ − μΔ)/σΔ over the modelled dims.
    pub delta_mean: Vec<f32>,
    pub delta_std: Vec<f32>,
    /// Per-dim variance of Δs̃ (the dynamics error is reported relative to it).
    pub delta_var: Vec<f32>,
    /// State dims whose Δ varies in the data; the dynamics model predicts only these (a dim
    /// that never changes — Meta-World pads absent objects with zeros — would get a near-zero
    /// variance whose huge NLL weight swamps the shared hidden layers).
    pub dyn_dims: Vec<usize>,
    pub norm: NormStats,
    /// Episode index ranges.
    pub episodes: Vec<std::ops::Range<usize>>,
    pub terminal: Vec<bool>,
    /// Preference pairs: global start indices and labels (1 = σ1 preferred).
    pub pref_idx0: Vec<usize>,
    pub pref_idx1: Vec<usize>,
    pub pref_labels: Vec<f32>,
    pub segment_len: usize,
    /// Data success rate of episodes, when recorded.
    pub episode_success: Option<f64>,
    /// Fingerprint of the arrays and the whole preference set (checkpoints and the shared
    /// pretrained cache refuse other data).
    pub fingerprint: u64,
    /// Fingerprint of the transitions alone (s, a, s′): what P̂ is fitted from, so runs that
    /// differ only in their preferences (Figure 1a's N, Figure 2b's label noise, Table 2's
    /// 500 and 1000) share one cached P̂.
    pub transitions_fingerprint: u64,
}

impl TrainData {
    pub fn new(data: &Dataset, prefs: &Preferences) -> Result<Self> {
        let n = data.len();
        let (d, a) = (data.obs_dim(), data.act_dim());
        if n == 0 {
            return Err(LearnerError::Data(format!(
                "{} has no transitions",
                data.path.display()
            )));
        }
        if prefs.is_empty() {
            return Err(LearnerError::Data(
                "the preference file has no pairs".into(),
            ));
        }
        let raw_obs: Vec<f32> = data.observations.iter().copied().collect();
        let raw_next: Vec<f32> = data.next_observations.iter().copied().collect();
        let (mean, std) = column_stats(&raw_obs, d, STD_FLOOR);
        let norm = |v: &[f32]| -> Vec<f32> {
            v.chunks(d)
                .flat_map(|r| r.iter().zip(&mean).zip(&std).map(|((x, m), s)| (x - m) / s))
                .collect()
        };
        let obs = norm(&raw_obs);
        let next_obs = norm(&raw_next);
        let delta: Vec<f32> = next_obs.iter().zip(&obs).map(|(a, b)| a - b).collect();
        let (_, delta_std) = column_stats(&delta, d, DELTA_STD_FLOOR);
        let dyn_dims: Vec<usize> = (0..d).filter(|&j| delta_std[j] > DELTA_STD_FLOOR).collect();
        let spread = &delta_std;
        if dyn_dims.is_empty() {
            return Err(LearnerError::Data(
                "no state dimension ever changes (next_observations == observations)".into(),
            ));
        }
        let delta_var: Vec<f32> = spread.iter().map(|s| s * s).collect();
        // Targets in z-normalised state units (the MBPO convention): dividing by the tiny
        // per-dim std of Δ would ask for weights ~50× larger than a few thousand bounded Adam
        // steps reach (measured: holdout error stuck at ~85 % of the variance).
        let (delta_mean, delta_std) = (vec![0f32; d], vec![1f32; d]);
        let act: Vec<f32> = data.actions.iter().copied().collect();
        // The preferences count in full: two preference sets of the same size over the same
        // data must not share a checkpoint or a cached r̂ (a sweep once fed one task's
        // preferences to another task's data, and nothing noticed).
        let pref_words = prefs.idx0.iter().chain(&prefs.idx1).map(|&i| i as u64);
        let label_words = prefs.labels.iter().map(|y| u64::from(y.to_bits()));
        let sampled = raw_obs.iter().step_by(7).chain(act.iter().step_by(3));
        let mut fingerprint = 0xcbf2_9ce4_8422_2325_u64;
        for w in sampled
            .map(|x| u64::from(x.to_bits()))
            .chain(pref_words)
            .chain(label_words)
        {
            fingerprint = (fingerprint ^ w).wrapping_mul(0x1000_0000_01b3);
        }
        fingerprint ^= (n as u64) << 32 ^ prefs.len() as u64;
        let mut transitions_fingerprint = 0xcbf2_9ce4_8422_2325_u64;
        for w in raw_obs
            .iter()
            .step_by(7)
            .chain(raw_next.iter().step_by(7))
            .chain(act.iter().step_by(3))
            .map(|x| u64::from(x.to_bits()))
        {
            transitions_fingerprint = (transitions_fingerprint ^ w).wrapping_mul(0x1000_0000_01b3);
        }
        transitions_fingerprint ^= n as u64;
        Ok(Self {
            n,
            obs_dim: d,
            act_dim: a,
            obs,
            act,
            next_obs,
            reward: data.rewards.to_vec(),
            delta_mean,
            delta_std,
            delta_var,
            dyn_dims,
            norm: NormStats { mean, std },
            episodes: data.episodes.clone(),
            terminal: data.terminals.clone(),
            pref_idx0: prefs.idx0.clone(),
            pref_idx1: prefs.idx1.clone(),
            pref_labels: prefs.labels.clone(),
            segment_len: prefs.segment_len,
            episode_success: data.stats().episode_success,
            fingerprint,
            transitions_fingerprint,
        })
    }

    pub fn sa_dim(&self) -> usize {
        self.obs_dim + self.act_dim
    }

    /// Rows `[s̃_i, a_i]` for each index, row-major `[idx.len(), obs+act]`.
    pub fn gather_sa(&self, idx: &[usize]) -> Vec<f32> {
        let (d, a) = (self.obs_dim, self.act_dim);
        let mut out = Vec::with_capacity(idx.len() * (d + a));
        for &i in idx {
            out.extend_from_slice(&self.obs[i * d..(i + 1) * d]);
            out.extend_from_slice(&self.act[i * a..(i + 1) * a]);
        }
        out
    }

    pub fn gather_obs(&self, idx: &[usize]) -> Vec<f32> {
        gather(&self.obs, self.obs_dim, idx)
    }

    pub fn gather_next_obs(&self, idx: &[usize]) -> Vec<f32> {
        gather(&self.next_obs, self.obs_dim, idx)
    }

    pub fn gather_act(&self, idx: &[usize]) -> Vec<f32> {
        gather(&self.act, self.act_dim, idx)
    }

    /// Number of state dims the dynamics model predicts.
    pub fn dyn_dim(&self) -> usize {
        self.dyn_dims.len()
    }

    /// Dynamics targets of the given transitions, `[idx.len(), dyn_dim]`.
    pub fn gather_delta_target(&self, idx: &[usize]) -> Vec<f32> {
        let d = self.obs_dim;
        let mut out = Vec::with_capacity(idx.len() * self.dyn_dims.len());
        for &i in idx {
            for &j in &self.dyn_dims {
                let delta = self.next_obs[i * d + j] - self.obs[i * d + j];
                out.push((delta - self.delta_mean[j]) / self.delta_std[j]);
            }
        }
        out
    }

    /// All `i` with `i..i+len` inside one episode.
    pub fn window_starts(&self, len: usize) -> Vec<usize> {
        self.episodes
            .iter()
            .filter(|e| e.len() >= len)
            .flat_map(|e| e.start..=e.end - len)
            .collect()
    }

    /// The indices `i, i+1, …, i+len−1` of each start, flattened.
    pub fn expand_windows(starts: &[usize], len: usize) -> Vec<usize> {
        starts.iter().flat_map(|&s| s..s + len).collect()
    }
}

fn gather(v: &[f32], width: usize, idx: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(idx.len() * width);
    for &i in idx {
        out.extend_from_slice(&v[i * width..(i + 1) * width]);
    }
    out
}

/// Per-column mean and std (population), std floored.
pub fn column_stats(v: &[f32], width: usize, floor: f32) -> (Vec<f32>, Vec<f32>) {
    let rows = (v.len() / width).max(1) as f64;
    let mut sum = vec![0f64; width];
    let mut sq = vec![0f64; width];
    for r in v.chunks(width) {
        for (j, &x) in r.iter().enumerate() {
            sum[j] += f64::from(x);
            sq[j] += f64::from(x) * f64::from(x);
        }
    }
    let mean: Vec<f32> = sum.iter().map(|s| (s / rows) as f32).collect();
    let std = sum
        .iter()
        .zip(&sq)
        .map(|(s, q)| (((q / rows) - (s / rows).powi(2)).max(0.0).sqrt() as f32).max(floor))
        .collect();
    (mean, std)
}

/// `k` indices drawn uniformly from `0..n` with replacement (the same draws as
/// `sample_from` over the pool `0..n`, without building it).
pub fn sample_indices(n: usize, k: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    (0..k).map(|_| rng.random_range(0..n)).collect()
}

/// `k` draws from `pool` with replacement.
pub fn sample_from(pool: &[usize], k: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    (0..k)
        .map(|_| pool[rng.random_range(0..pool.len())])
        .collect()
}

/// `k` standard normal draws (Box–Muller on our own stream, so a seed fixes the noise).
pub fn normals(k: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut out = Vec::with_capacity(k + 1);
    while out.len() < k {
        let u1: f64 = rng.random::<f64>().max(1e-300);
        let u2: f64 = rng.random();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = 2.0 * std::f64::consts::PI * u2;
        out.push((r * t.cos()) as f32);
        out.push((r * t.sin()) as f32);
    }
    out.truncate(k);
    out
}

/// A `[rows, cols]` tensor of standard normals from `rng` ([`normals`], row-major) on
/// `device`: the noise of every reparameterised sample and model step.
pub fn normal_tensor(
    rows: usize,
    cols: usize,
    rng: &mut ChaCha8Rng,
    device: &burn::tensor::Device,
) -> burn::tensor::Tensor<2> {
    crate::nets::tensor2(normals(rows * cols, rng), rows, cols, device)
}

/// A random permutation of `0..n`.
pub fn permutation(n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = rng.random_range(0..=i);
        p.swap(i, j);
    }
    p
}
