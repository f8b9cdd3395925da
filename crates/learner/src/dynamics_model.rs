//! The transition model P (and P̂) of Algorithm 2, whatever its structure: the Gaussian MLP
//! ensemble of G.3 (`dynamics.kind = "ensemble"`, the default) or one of the paper's §5
//! structured models —
//! - **KNR** (§5.1, `"knr"`): Δs = W φ(s, a) + ε, ε ~ N(0, ζ²·I), with φ fixed random Fourier
//!   features of the z-normalised (s, a) and a constant; Ŵ is the ridge regression
//!   argmin_W (1/N)·Σ‖W φ − Δs‖² + λ‖W‖²_F in closed form, ζ² the residual variance per dim.
//!   Only W is trainable: the adversary of step 4(a) moves W, never φ or ζ.
//! - **Factored** (§5.2, `"factored"`): each modelled state dim j has its own Gaussian head
//!   over (s_{pa(j)}, a) — the other inputs are masked to zero, so they cannot influence it —
//!   and E2 (a sum over dims) is the sum of the per-factor terms.
//!
//! Every kind predicts the standardised state change as a diagonal Gaussian `[E, B, D]`
//! (mean, log-variance), so rollouts, E2 and checkpoints treat them alike.

use crate::config::{DynamicsConfig, DynamicsKind};
use crate::data::{TrainData, normals};
use crate::error::{LearnerError, Result};
use crate::nets::{
    Activation, DynamicsEnsemble, EnsLinear, EnsMlp, param, select_rows, tensor2, to_vec,
};
use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData, activation};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// P or P̂: the structure `dynamics.kind` selects.
#[derive(Module, Debug)]
pub enum Dynamics {
    Ensemble(DynamicsEnsemble),
    Knr(KnrDynamics),
    Factored(FactoredDynamics),
}

impl Dynamics {
    /// `sa [E or 1, B, in]` → (mean, logvar) of the standardised Δs, each `[E, B, D]`.
    pub fn forward(&self, sa: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        match self {
            Self::Ensemble(m) => m.forward(sa),
            Self::Knr(m) => m.forward(sa),
            Self::Factored(m) => m.forward(sa),
        }
    }

    pub fn kind(&self) -> DynamicsKind {
        match self {
            Self::Ensemble(_) => DynamicsKind::Ensemble,
            Self::Knr(_) => DynamicsKind::Knr,
            Self::Factored(_) => DynamicsKind::Factored,
        }
    }

    /// Number of modelled state dims.
    pub fn obs_dim(&self) -> usize {
        match self {
            Self::Ensemble(m) => m.obs_dim(),
            Self::Knr(m) => m.logvar.val().dims()[2],
            Self::Factored(m) => m.max_logvar.val().dims()[2],
        }
    }

    pub fn members(&self) -> usize {
        match self {
            Self::Ensemble(m) => m.members(),
            Self::Knr(_) => 1,
            Self::Factored(m) => m.members(),
        }
    }

    pub fn device(&self) -> Device {
        match self {
            Self::Ensemble(m) => m.max_logvar.val().device(),
            Self::Knr(m) => m.logvar.val().device(),
            Self::Factored(m) => m.max_logvar.val().device(),
        }
    }

    /// The log-variance bound penalty of the NLL fit (0 for KNR, whose ζ² is fixed).
    pub fn bound_penalty(&self) -> Tensor<1> {
        match self {
            Self::Ensemble(m) => m.bound_penalty(),
            Self::Knr(m) => Tensor::zeros([1], &m.logvar.val().device()),
            Self::Factored(m) => bound_penalty(&m.max_logvar, &m.min_logvar),
        }
    }

    /// The members listed in `keep` (the elites), as a smaller model.
    pub fn select_members(&self, keep: &[usize]) -> Self {
        match self {
            Self::Ensemble(m) => Self::Ensemble(m.select_members(keep)),
            Self::Knr(m) => Self::Knr(m.clone()),
            Self::Factored(m) => Self::Factored(m.select_members(keep)),
        }
    }

    /// The same model with its log-variance bounds no longer trainable (the adversary then
    /// moves only the means; `mcp.adversary_logvar_bounds = false`).
    pub fn fix_logvar_bounds(self) -> Self {
        match self {
            Self::Ensemble(mut m) => {
                m.max_logvar = m.max_logvar.set_require_grad(false);
                m.min_logvar = m.min_logvar.set_require_grad(false);
                Self::Ensemble(m)
            }
            Self::Knr(m) => Self::Knr(m),
            Self::Factored(mut m) => {
                m.max_logvar = m.max_logvar.set_require_grad(false);
                m.min_logvar = m.min_logvar.set_require_grad(false);
                Self::Factored(m)
            }
        }
    }

    /// An untrained model of `cfg`'s kind with `members` members, the one step 2 trains; a
    /// factored model reads `parents` (one list of state dims per modelled dim), the others
    /// ignore them. KNR's W, b and ζ² are zero until fitted ([`knr_fit`]) or loaded.
    pub fn new(
        cfg: &DynamicsConfig,
        data: &TrainData,
        members: usize,
        parents: &[Vec<usize>],
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        let (i, d) = (data.sa_dim(), data.dyn_dim());
        match cfg.kind {
            DynamicsKind::Ensemble => Self::Ensemble(DynamicsEnsemble::new(
                members,
                i,
                d,
                &cfg.hidden,
                cfg.activation,
                rng,
                device,
            )),
            DynamicsKind::Knr => Self::Knr(KnrDynamics::from_parts(
                KnrParts::zeros(i, cfg.knr.features, d),
                rng,
                device,
            )),
            DynamicsKind::Factored => Self::Factored(FactoredDynamics::new(
                members,
                parents,
                data,
                &cfg.factored.hidden,
                cfg.activation,
                rng,
                device,
            )),
        }
    }

    /// A model of the shape `cfg` and `data` give `members` members of, with arbitrary
    /// weights: what a checkpoint's record is loaded into (the factored model's mask is one
    /// of its records, so the template's parents do not matter).
    pub fn template(
        cfg: &DynamicsConfig,
        data: &TrainData,
        members: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        Self::new(
            cfg,
            data,
            members,
            &vec![Vec::new(); data.dyn_dim()],
            rng,
            device,
        )
    }
}

/// The soft log-variance bounds of PETS/MBPO: `raw` squashed into [min, max].
pub fn soft_bounds(raw: Tensor<3>, max: Tensor<3>, min: Tensor<3>) -> Tensor<3> {
    let logvar = max.clone() - activation::softplus(max - raw, 1.0);
    min.clone() + activation::softplus(logvar - min, 1.0)
}

/// `0.01·(Σ max_logvar − Σ min_logvar)`, added to the NLL.
pub fn bound_penalty(max: &Param<Tensor<3>>, min: &Param<Tensor<3>>) -> Tensor<1> {
    (max.val().sum() - min.val().sum()).mul_scalar(0.01)
}

/// A parameter that never trains (KNR's Ω, b, ζ², the factored mask), id from the stream.
fn fixed<const D: usize>(t: Tensor<D>, rng: &mut ChaCha8Rng) -> Param<Tensor<D>> {
    param(t, rng).set_require_grad(false)
}

// ---------------------------------------------------------------------------------------
// KNR (§5.1)
// ---------------------------------------------------------------------------------------

/// Δs = W φ(s, a) + ε: φ(x) = √(2/m)·cos(xΩ + b) with a constant 1 appended (W's bias),
/// ε ~ N(0, diag ζ²). Ω, b and ζ² are fixed; W is the one trainable part.
#[derive(Module, Debug)]
pub struct KnrDynamics {
    /// Ω `[1, in, m]`.
    pub omega: Param<Tensor<3>>,
    /// b `[1, 1, m]`.
    pub phase: Param<Tensor<3>>,
    /// W: `[1, m, D]` weights and the constant feature's `[1, 1, D]` bias.
    pub w: EnsLinear,
    /// ln ζ² `[1, 1, D]`.
    pub logvar: Param<Tensor<3>>,
}

/// KNR's values as plain arrays (row-major), before they become a module.
#[derive(Debug, Clone)]
pub struct KnrParts {
    pub d_in: usize,
    pub m: usize,
    pub d_out: usize,
    /// `[in, m]`.
    pub omega: Vec<f32>,
    /// `[m]`.
    pub phase: Vec<f32>,
    /// `[m, D]`.
    pub w: Vec<f32>,
    /// `[D]`.
    pub bias: Vec<f32>,
    /// ln ζ², `[D]`.
    pub logvar: Vec<f32>,
}

impl KnrParts {
    fn zeros(d_in: usize, m: usize, d_out: usize) -> Self {
        Self {
            d_in,
            m,
            d_out,
            omega: vec![0.0; d_in * m],
            phase: vec![0.0; m],
            w: vec![0.0; m * d_out],
            bias: vec![0.0; d_out],
            logvar: vec![0.0; d_out],
        }
    }

    /// A random feature map: Ω ~ N(0, 1/bandwidth²), b ~ U(0, 2π).
    pub fn random_features(
        d_in: usize,
        m: usize,
        d_out: usize,
        bandwidth: f64,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let inv = (1.0 / bandwidth) as f32;
        let omega = normals(d_in * m, rng)
            .into_iter()
            .map(|z| z * inv)
            .collect();
        let phase = (0..m)
            .map(|_| rng.random_range(0.0..std::f32::consts::TAU))
            .collect();
        Self {
            omega,
            phase,
            ..Self::zeros(d_in, m, d_out)
        }
    }
}

impl KnrDynamics {
    pub fn from_parts(p: KnrParts, rng: &mut ChaCha8Rng, device: &Device) -> Self {
        let t = |v: Vec<f32>, shape: [usize; 3]| -> Tensor<3> {
            Tensor::from_data(TensorData::new(v, shape), device)
        };
        Self {
            omega: fixed(t(p.omega, [1, p.d_in, p.m]), rng),
            phase: fixed(t(p.phase, [1, 1, p.m]), rng),
            w: EnsLinear {
                weight: param(t(p.w, [1, p.m, p.d_out]), rng),
                bias: param(t(p.bias, [1, 1, p.d_out]), rng),
            },
            logvar: fixed(t(p.logvar, [1, 1, p.d_out]), rng),
        }
    }

    /// φ(x) without the constant (W's bias stands for it): `[E, B, in]` → `[E, B, m]`.
    pub fn features(&self, sa: Tensor<3>) -> Tensor<3> {
        let m = self.phase.val().dims()[2];
        let z = sa.matmul(self.omega.val()) + self.phase.val();
        z.cos().mul_scalar((2.0 / m as f64).sqrt())
    }

    pub fn forward(&self, sa: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let mean = self.w.forward(self.features(sa));
        let [e, b, d] = mean.dims();
        (mean, self.logvar.val().expand([e, b, d]))
    }
}

/// Ŵ = argmin_W (1/n)·Σ_i ‖W φ_i − y_i‖² + λ‖W‖²_F from chunks of rows `(φ [c, m+1],
/// y [c, k])` (the constant column last, not penalised): ΦᵀΦ and ΦᵀY accumulated chunk by
/// chunk (f32 matmuls, f64 sums, so memory stays O(m²) whatever the number of rows), then the
/// normal equations (ΦᵀΦ/n + λI′) Ŵ = ΦᵀY/n solved by Cholesky in f64. Returns Ŵ `[m+1, k]`
/// row-major.
pub fn ridge_solve(
    chunks: impl IntoIterator<Item = (Tensor<2>, Tensor<2>)>,
    lambda: f64,
) -> Result<Vec<f64>> {
    let (mut g, mut c) = (Vec::<f64>::new(), Vec::<f64>::new());
    let (mut n, mut m1, mut k) = (0, 0, 0);
    for (phi, y) in chunks {
        [n, m1, k] = [n + phi.dims()[0], phi.dims()[1], y.dims()[1]];
        g.resize(m1 * m1, 0.0);
        c.resize(m1 * k, 0.0);
        let pt = phi.clone().transpose();
        for (a, v) in g.iter_mut().zip(to_vec(pt.clone().matmul(phi))) {
            *a += f64::from(v);
        }
        for (a, v) in c.iter_mut().zip(to_vec(pt.matmul(y))) {
            *a += f64::from(v);
        }
    }
    if n == 0 {
        return Err(LearnerError::Data(
            "KNR ridge regression: no transitions to fit".into(),
        ));
    }
    solve_normal(g, c, n, m1, k, lambda)
}

fn solve_normal(
    mut g: Vec<f64>,
    mut c: Vec<f64>,
    n: usize,
    m1: usize,
    k: usize,
    lambda: f64,
) -> Result<Vec<f64>> {
    let inv_n = 1.0 / n.max(1) as f64;
    g.iter_mut().for_each(|v| *v *= inv_n);
    c.iter_mut().for_each(|v| *v *= inv_n);
    for a in 0..m1 - 1 {
        g[a * m1 + a] += lambda;
    }
    // The constant column is unpenalised; a tiny jitter keeps the factorisation defined
    // when every feature is constant.
    g[(m1 - 1) * m1 + m1 - 1] += 1e-12;
    // Cholesky G = L Lᵀ (lower, in place).
    for j in 0..m1 {
        let mut s = g[j * m1 + j];
        for p in 0..j {
            s -= g[j * m1 + p] * g[j * m1 + p];
        }
        if s <= 0.0 || !s.is_finite() {
            return Err(LearnerError::Data(format!(
                "KNR ridge regression: the feature covariance is not positive definite at \
                 column {j} (raise dynamics.knr.ridge)"
            )));
        }
        let l = s.sqrt();
        g[j * m1 + j] = l;
        for i in j + 1..m1 {
            let mut s = g[i * m1 + j];
            for p in 0..j {
                s -= g[i * m1 + p] * g[j * m1 + p];
            }
            g[i * m1 + j] = s / l;
        }
    }
    // Solve L Z = C, then Lᵀ W = Z, every column of C at once.
    for i in 0..m1 {
        for p in 0..i {
            let l = g[i * m1 + p];
            for j in 0..k {
                c[i * k + j] -= l * c[p * k + j];
            }
        }
        let d = g[i * m1 + i];
        c[i * k..(i + 1) * k].iter_mut().for_each(|v| *v /= d);
    }
    for i in (0..m1).rev() {
        for p in i + 1..m1 {
            let l = g[p * m1 + i];
            for j in 0..k {
                c[i * k + j] -= l * c[p * k + j];
            }
        }
        let d = g[i * m1 + i];
        c[i * k..(i + 1) * k].iter_mut().for_each(|v| *v /= d);
    }
    Ok(c)
}

/// Step 2 for KNR: draw φ, fit Ŵ by ridge regression ([`ridge_solve`]) on the `train`
/// transitions, set ζ² to the residual variance per dim (floored).
pub fn knr_fit(
    cfg: &DynamicsConfig,
    data: &TrainData,
    train: &[usize],
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Result<KnrDynamics> {
    let (k, i) = (data.dyn_dim(), data.sa_dim());
    let knr = &cfg.knr;
    let m = knr.features;
    let m1 = m + 1;
    let mut parts = KnrParts::random_features(i, m, k, knr.bandwidth, rng);
    let inner = crate::device::inference_device();
    let map = KnrDynamics::from_parts(
        parts.clone(),
        &mut crate::streams::stream(0, crate::streams::CHECKPOINT_TEMPLATE),
        &inner,
    );
    // φ with the constant column, `[c, m + 1]`, and the targets `[c, k]` of a chunk.
    let rows = |chunk: &[usize]| {
        let x = rows3(data.gather_sa(chunk), chunk.len(), i, &inner);
        let phi = map.features(x).squeeze_dim::<2>(0);
        let phi = Tensor::cat(vec![phi, Tensor::ones([chunk.len(), 1], &inner)], 1);
        let y = tensor2(data.gather_delta_target(chunk), chunk.len(), k, &inner);
        (phi, y)
    };
    let w = ridge_solve(train.chunks(2048).map(rows), knr.ridge)?;
    let w_f32: Vec<f32> = w.iter().map(|&v| v as f32).collect();
    let w_t = tensor2(w_f32.clone(), m1, k, &inner);
    // ζ²: the residual variance per dim on the fitted rows.
    let mut sq = vec![0f64; k];
    for chunk in train.chunks(2048) {
        let (phi, y) = rows(chunk);
        let r = to_vec((y - phi.matmul(w_t.clone())).powi_scalar(2).sum_dim(0));
        for (a, v) in sq.iter_mut().zip(r) {
            *a += f64::from(v);
        }
    }
    let n = train.len().max(1) as f64;
    parts.w = w_f32[..m * k].to_vec();
    parts.bias = w_f32[m * k..].to_vec();
    parts.logvar = sq
        .iter()
        .map(|s| (s / n).max(knr.noise_floor).ln() as f32)
        .collect();
    Ok(KnrDynamics::from_parts(parts, rng, device))
}

// ---------------------------------------------------------------------------------------
// Factored dynamics (§5.2)
// ---------------------------------------------------------------------------------------

/// One masked Gaussian head per modelled state dim (factor) and member: head `e·F + f` reads
/// `x ⊙ mask_f`, where `mask_f` keeps factor f's parent state dims and every action dim.
#[derive(Module, Debug)]
pub struct FactoredDynamics {
    /// E·F heads, member-major, each `in → hidden → (mean, raw log-variance)`.
    pub net: EnsMlp,
    /// `[F, 1, in]`, 1 for an input the factor reads, 0 otherwise (fixed).
    pub mask: Param<Tensor<3>>,
    /// `[E, 1, F]` soft bounds of the log-variance.
    pub max_logvar: Param<Tensor<3>>,
    pub min_logvar: Param<Tensor<3>>,
}

impl FactoredDynamics {
    /// `parents[f]`: the state dims factor f (the data's f-th modelled dim) reads.
    pub fn new(
        members: usize,
        parents: &[Vec<usize>],
        data: &TrainData,
        hidden: &[usize],
        activation: Activation,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        let (i, f) = (data.sa_dim(), parents.len());
        let mut mask = vec![0f32; f * i];
        for (r, pa) in parents.iter().enumerate() {
            for &p in pa {
                mask[r * i + p] = 1.0;
            }
            for a in data.obs_dim..i {
                mask[r * i + a] = 1.0;
            }
        }
        Self {
            net: EnsMlp::new(members * f, i, hidden, 2, activation, rng, device),
            mask: fixed(
                Tensor::from_data(TensorData::new(mask, [f, 1, i]), device),
                rng,
            ),
            max_logvar: param(Tensor::full([members, 1, f], 0.5, device), rng),
            min_logvar: param(Tensor::full([members, 1, f], -10.0, device), rng),
        }
    }

    pub fn members(&self) -> usize {
        self.max_logvar.val().dims()[0]
    }

    fn factors(&self) -> usize {
        self.max_logvar.val().dims()[2]
    }

    pub fn forward(&self, sa: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let (e, f) = (self.members(), self.factors());
        let [_, b, i] = sa.dims();
        let x =
            sa.unsqueeze_dim::<4>(1).expand([e, f, b, i]) * self.mask.val().unsqueeze_dim::<4>(0);
        let h = self.net.features(x.reshape([e * f, b, i]));
        let Some(last) = self.net.layers.last() else {
            unreachable!("an MLP has an output layer")
        };
        // [E·F, B, 1] per output → [E, B, F]; the variance head reads the features detached,
        // as the ensemble's does.
        let head = |t: Tensor<3>| t.reshape([e, f, b]).swap_dims(1, 2);
        let out = last.forward(h.clone());
        let mean = head(out.slice([0..e * f, 0..b, 0..1]));
        let raw = head(last.forward(h.detach()).slice([0..e * f, 0..b, 1..2]));
        let logvar = soft_bounds(raw, self.max_logvar.val(), self.min_logvar.val());
        (mean, logvar)
    }

    pub fn select_members(&self, keep: &[usize]) -> Self {
        let f = self.factors();
        let heads: Vec<usize> = keep.iter().flat_map(|&k| k * f..(k + 1) * f).collect();
        let device = self.max_logvar.val().device();
        let idx = crate::nets::int_tensor(keep, &device);
        Self {
            net: self.net.select_members(&heads),
            mask: self.mask.clone(),
            max_logvar: select_rows(&self.max_logvar, &idx),
            min_logvar: select_rows(&self.min_logvar, &idx),
        }
    }
}

/// The parents of each factor (the data's modelled dims, in order): the declared
/// `dynamics.factored.parents` when given, else the data rule — dim j itself and the state
/// dims i with |corr(s̃_i, Δs_j)| ≥ `min_corr`, at most `max_parents` of them by |corr|.
pub fn factor_parents(cfg: &DynamicsConfig, data: &TrainData) -> Result<Vec<Vec<usize>>> {
    let f = &cfg.factored;
    let d = data.obs_dim;
    if !f.parents.is_empty() {
        if f.parents.len() != d {
            return Err(LearnerError::Config(format!(
                "dynamics.factored.parents has {} lists; the state has {d} dims (one list per dim)",
                f.parents.len()
            )));
        }
        if let Some((j, p)) = f
            .parents
            .iter()
            .enumerate()
            .find_map(|(j, pa)| pa.iter().find(|&&p| p >= d).map(|&p| (j, p)))
        {
            return Err(LearnerError::Config(format!(
                "dynamics.factored.parents[{j}] names state dim {p}; the state has {d} dims"
            )));
        }
        return Ok(data
            .dyn_dims
            .iter()
            .map(|&j| f.parents[j].clone())
            .collect());
    }
    let corr = delta_correlations(data);
    Ok(data
        .dyn_dims
        .iter()
        .enumerate()
        .map(|(r, &j)| {
            let mut ranked: Vec<(usize, f64)> = (0..d)
                .filter(|&i| i != j)
                .map(|i| (i, corr[r * d + i].abs()))
                .filter(|&(_, c)| c >= f.min_corr)
                .collect();
            ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            let mut pa: Vec<usize> = std::iter::once(j)
                .chain(ranked.into_iter().map(|(i, _)| i))
                .take(f.max_parents)
                .collect();
            pa.sort_unstable();
            pa
        })
        .collect())
}

/// corr(s̃_i, Δs_j) over the dataset, `[modelled dim r, state dim i]` row-major.
pub fn delta_correlations(data: &TrainData) -> Vec<f64> {
    let (d, k, n) = (data.obs_dim, data.dyn_dim(), data.n as f64);
    let (mut sx, mut sxx) = (vec![0f64; d], vec![0f64; d]);
    let (mut sy, mut syy) = (vec![0f64; k], vec![0f64; k]);
    let mut sxy = vec![0f64; k * d];
    let idx: Vec<usize> = (0..data.n).collect();
    for chunk in idx.chunks(4096) {
        let obs = data.gather_obs(chunk);
        let y = data.gather_delta_target(chunk);
        for (xr, yr) in obs.chunks(d).zip(y.chunks(k)) {
            for (i, &x) in xr.iter().enumerate() {
                sx[i] += f64::from(x);
                sxx[i] += f64::from(x) * f64::from(x);
            }
            for (r, &yv) in yr.iter().enumerate() {
                let yv = f64::from(yv);
                sy[r] += yv;
                syy[r] += yv * yv;
                for (i, &x) in xr.iter().enumerate() {
                    sxy[r * d + i] += yv * f64::from(x);
                }
            }
        }
    }
    let var = |s: f64, ss: f64| (ss / n - (s / n).powi(2)).max(0.0);
    let mut out = vec![0f64; k * d];
    for r in 0..k {
        for i in 0..d {
            let cov = sxy[r * d + i] / n - (sx[i] / n) * (sy[r] / n);
            let den = (var(sx[i], sxx[i]) * var(sy[r], syy[r])).sqrt();
            out[r * d + i] = if den > 1e-12 { cov / den } else { 0.0 };
        }
    }
    out
}

/// Rows `[n, in]` as a `[1, n, in]` tensor (the one-member layout).
pub fn rows3(v: Vec<f32>, n: usize, width: usize, device: &Device) -> Tensor<3> {
    tensor2(v, n, width, device).unsqueeze_dim(0)
}
