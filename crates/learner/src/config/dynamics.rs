//! Step 2 — the dynamics MLE's config (paper Table 6), and the structured models of the
//! paper's §5 (KNR, factored dynamics).

use crate::error::LearnerError;
use crate::nets::Activation;
use serde::{Deserialize, Serialize};

/// Which transition model P̂ (and the adversary P) is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DynamicsKind {
    /// The Gaussian MLP ensemble of Δs (paper G.3; the default).
    #[default]
    Ensemble,
    /// §5.1, the kernelized nonlinear regulator: Δs = W φ(s, a) + ε, ε ~ N(0, ζ²), φ fixed
    /// random Fourier features; Ŵ by ridge regression in closed form.
    Knr,
    /// §5.2, factored dynamics: each modelled state dim has its own masked Gaussian head that
    /// reads only its parent state dims (and the action).
    Factored,
}

/// MCP-KNR's feature map and fit (`kind = "knr"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KnrConfig {
    /// m, random Fourier features φ(x) = √(2/m)·cos(Ωx + b), Ω ~ N(0, 1/bandwidth²), b ~ U(0, 2π),
    /// of the z-normalised (s, a); a constant feature is appended (its weight is not penalised).
    pub features: usize,
    /// The RBF kernel's length scale, in z-normalised units.
    pub bandwidth: f64,
    /// λ of Ŵ = argmin_W (1/N)·Σ‖W φ(s, a) − Δs‖² + λ‖W‖²_F. The features' variance is
    /// ~1/m, so λ is small on this scale (on lever-pull, 1e-4 left the holdout error at 0.48
    /// of the variance and 1e-7 at 0.15; docs/RESULTS.md, "Structured variants").
    pub ridge: f64,
    /// Floor of ζ², the per-dim noise variance (the residual variance of the ridge fit).
    pub noise_floor: f64,
}

impl Default for KnrConfig {
    fn default() -> Self {
        Self {
            features: 1024,
            bandwidth: 8.0,
            ridge: 1e-7,
            noise_floor: 1e-6,
        }
    }
}

/// MCP-Factored's structure (`kind = "factored"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FactoredConfig {
    /// Each factor's head (members × factors heads, batched like an ensemble).
    pub hidden: Vec<usize>,
    /// Declared parents: one list of state dims per state dim (`parents[j]` = the dims s'_j
    /// depends on). Empty: from the data, by the rule of `min_corr` and `max_parents`.
    pub parents: Vec<Vec<usize>>,
    /// The data rule: dim j's parents are j itself and the state dims i whose
    /// |corr(s_i, Δs_j)| over the dataset is at least `min_corr`, the `max_parents` largest
    /// (j included). The action is an input of every factor.
    pub min_corr: f64,
    pub max_parents: usize,
}

impl Default for FactoredConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            parents: Vec::new(),
            min_corr: 0.1,
            max_parents: 8,
        }
    }
}

/// Step 2 — Gaussian dynamics ensemble of Δs (paper G.3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsConfig {
    /// The model's structure; `members`, `elites` and the training settings below apply to
    /// `ensemble` and `factored` (KNR is one closed-form fit).
    pub kind: DynamicsKind,
    pub members: usize,
    pub elites: usize,
    pub hidden: Vec<usize>,
    pub activation: Activation,
    pub lr: f64,
    pub batch: usize,
    /// Holdout = min(`holdout_max`, `holdout_frac` · N) transitions.
    pub holdout_max: usize,
    pub holdout_frac: f64,
    /// Stop after this many epochs without a relative holdout improvement above `min_improvement`.
    pub patience: usize,
    pub min_improvement: f64,
    /// Hard cap on epochs (the paper gives none; early stopping usually ends sooner).
    pub max_epochs: usize,
    pub knr: KnrConfig,
    pub factored: FactoredConfig,
}

impl Default for DynamicsConfig {
    fn default() -> Self {
        Self {
            members: 7,
            elites: 5,
            hidden: vec![200; 4],
            activation: Activation::Relu,
            lr: 3e-4,
            batch: 256,
            holdout_max: 10_000,
            holdout_frac: 0.1,
            patience: 5,
            min_improvement: 0.01,
            max_epochs: 200,
            kind: DynamicsKind::Ensemble,
            knr: KnrConfig::default(),
            factored: FactoredConfig::default(),
        }
    }
}

impl DynamicsConfig {
    pub fn validate(&self) -> Result<(), LearnerError> {
        if self.elites == 0 || self.elites > self.members {
            return super::bad(format!(
                "dynamics.elites = {} must be in 1..={}",
                self.elites, self.members
            ));
        }
        if self.hidden.is_empty() || self.batch == 0 || self.max_epochs == 0 {
            return super::bad("dynamics: hidden, batch and max_epochs must be non-zero".into());
        }
        // A setting of a structure that is not selected would silently do nothing.
        if self.kind != DynamicsKind::Knr && self.knr != KnrConfig::default() {
            return super::bad(format!(
                "dynamics.knr is set but dynamics.kind = {:?}: set dynamics.kind = \"knr\"",
                self.kind
            ));
        }
        if self.kind != DynamicsKind::Factored && self.factored != FactoredConfig::default() {
            return super::bad(format!(
                "dynamics.factored is set but dynamics.kind = {:?}: set dynamics.kind = \"factored\"",
                self.kind
            ));
        }
        let k = &self.knr;
        if k.features == 0 {
            return super::bad("dynamics.knr.features must be > 0".into());
        }
        super::positive(&[
            ("dynamics.knr.bandwidth", k.bandwidth),
            ("dynamics.knr.ridge", k.ridge),
            ("dynamics.knr.noise_floor", k.noise_floor),
        ])?;
        let f = &self.factored;
        if f.hidden.is_empty() || f.max_parents == 0 {
            return super::bad(
                "dynamics.factored: hidden and max_parents must be non-empty / > 0".into(),
            );
        }
        super::non_negative(&[("dynamics.factored.min_corr", f.min_corr)])?;
        super::positive(&[("dynamics.lr", self.lr)])
    }
}
