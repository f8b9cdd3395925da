//! One serde struct per component, with the paper's defaults (Tables 5–7, SPEC §2), each in
//! a module of its own with its own `validate`. Loadable from TOML; any field can be
//! overridden by a dotted `key=value` (`mcp.lambda1=3`). [`LearnerConfig::resolve`] is the one
//! place the layers meet: paper defaults → Table 7's λ for the task → TOML → overrides → the
//! algorithm's preset.

mod appo;
mod dppo;
mod dynamics;
mod ipl;
mod iql;
mod mcp;
mod pt;
mod reward;
mod sac;

pub use appo::AppoConfig;
pub use dppo::DppoConfig;
pub use dynamics::{DynamicsConfig, DynamicsKind, FactoredConfig, KnrConfig};
pub use ipl::IplConfig;
pub use iql::IqlConfig;
pub use mcp::{E1Pairs, E2Kind, KlDecay, McpConfig, OutputPolicy, Planner, PolicyGrad};
pub use pt::PtConfig;
pub use reward::RewardConfig;
pub use sac::SacConfig;

use crate::error::LearnerError;
use serde::{Deserialize, Serialize};

/// Everything a learner run needs to be reproduced.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Which learner runs: MCP or one of the paper's Table 2 baselines.
    pub algorithm: Algorithm,
    /// Seeds every random draw of the run (initialisation, batches, noise).
    pub seed: u64,
    /// Step 1: reward MLE.
    pub reward: RewardConfig,
    /// Step 2: dynamics MLE.
    pub dynamics: DynamicsConfig,
    /// Steps 3(a)–(b): the MCP loop.
    pub mcp: McpConfig,
    /// IQL, the offline RL of the Oracle, MR and PT baselines.
    pub iql: IqlConfig,
    /// IPL's inverse-Bellman preference objective (its Q, V, π train as in IQL).
    pub ipl: IplConfig,
    /// PT's preference-transformer reward model.
    pub pt: PtConfig,
    /// DPPO's preference predictor (PT's transformer, sized by `pt`) and contrastive policy.
    pub dppo: DppoConfig,
    /// APPO's two-player game: Q, V (the reparameterised reward) against π.
    pub appo: AppoConfig,
}

/// The learner of a run: MCP, or a baseline of the paper's Table 2 (SPEC §3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// Algorithm 2 (steps 1–3).
    #[default]
    Mcp,
    /// IQL on the dataset's true rewards (an upper reference, no preferences).
    Oracle,
    /// The step-1 reward ensemble relabels the data, then IQL.
    Mr,
    /// Inverse Preference Learning: Q fitted to preferences through the inverse Bellman
    /// operator, no reward model, IQL's V and π.
    Ipl,
    /// A preference-transformer reward model relabels the data, then IQL.
    Pt,
    /// Direct preference-based policy optimisation: a preference predictor scores segments
    /// and the policy is fitted by a contrastive objective, no reward model, no RL.
    Dppo,
    /// Adversarial preference-based policy optimisation: the reward is reparameterised by Q
    /// and V, which play against π on the relative performance J(π) − J(μ) regularised by
    /// the preferences' likelihood.
    Appo,
    /// Behaviour cloning: IQL's actor fitted to the data by maximum likelihood (every AWR
    /// weight 1), the yardstick a dataset must separate from Oracle.
    Bc,
}

impl Algorithm {
    /// The name used in configs, sweep files, snapshots and results (`"mcp"`, `"oracle"`, …).
    pub fn name(self) -> &'static str {
        match self {
            Self::Mcp => "mcp",
            Self::Oracle => "oracle",
            Self::Mr => "mr",
            Self::Ipl => "ipl",
            Self::Pt => "pt",
            Self::Dppo => "dppo",
            Self::Appo => "appo",
            Self::Bc => "bc",
        }
    }

    /// Gradient steps of a run with this config.
    pub fn steps(self, cfg: &LearnerConfig) -> u64 {
        match self {
            Self::Mcp => cfg.mcp.steps,
            _ => cfg.iql.steps,
        }
    }

    /// The family the paper's Table 2 budget is chosen per (issue 15: "one budget per
    /// algorithm family"): `"iql"` for the learners that train IQL's Q, V and AWR actor on
    /// some reward (Oracle, MR, PT, IPL, and BC, its actor alone), and each learner with an
    /// optimiser of its own for itself (`"mcp"`, `"dppo"`, `"appo"`).
    pub fn family(self) -> &'static str {
        match self {
            Self::Oracle | Self::Mr | Self::Ipl | Self::Pt | Self::Bc => "iql",
            Self::Mcp | Self::Dppo | Self::Appo => self.name(),
        }
    }

    /// Whether a run with this config schedules anything by its total step count: β_KL's
    /// linear decay to 0 at the last step (MCP, `mcp.kl_decay = "linear"`) or the actor's
    /// cosine annealing over the run (the IQL-based learners, `iql.actor_cosine`). When it
    /// does not (DPPO, APPO, and the others with those schedules off), a run's first n steps
    /// are those of an n-step run, snapshot for snapshot, so one long run's curve stands for
    /// every shorter budget (the budget layout reads them off it, `mcp sweep report
    /// --budget-out`).
    pub fn anneals_over_run(self, cfg: &LearnerConfig) -> bool {
        match self {
            Self::Mcp => cfg.mcp.kl_decay == KlDecay::Linear,
            Self::Oracle | Self::Mr | Self::Ipl | Self::Pt | Self::Bc => cfg.iql.actor_cosine,
            Self::Dppo | Self::Appo => false,
        }
    }
}

/// The names a run or a sweep may give as its algorithm: the learners, MCP's ablations of
/// the paper's Figure 2a and its structured variants of §5, each with the config overrides it stands for
/// (applied after any others, so the ablation holds).
pub const ALGORITHM_PRESETS: &[(&str, &[&str])] = &[
    ("mcp", &["algorithm=mcp"]),
    ("oracle", &["algorithm=oracle"]),
    ("mr", &["algorithm=mr"]),
    ("ipl", &["algorithm=ipl"]),
    ("pt", &["algorithm=pt"]),
    ("dppo", &["algorithm=dppo"]),
    ("appo", &["algorithm=appo"]),
    ("bc", &["algorithm=bc"]),
    // Figure 2a: no reward deviation term E1 …
    ("mcp-no-e1", &["algorithm=mcp", "mcp.lambda1=0.0"]),
    // … no dynamics deviation term E2 …
    ("mcp-no-e2", &["algorithm=mcp", "mcp.lambda2=0.0"]),
    // … no relative performance (the −R_sub term dropped) …
    ("mcp-no-relative", &["algorithm=mcp", "mcp.relative=false"]),
    // … and a value-based planner (a TD critic instead of the model rollout return).
    ("mcp-value", &["algorithm=mcp", "mcp.planner=\"value\""]),
    // §5.1: MCP-KNR, a kernelized nonlinear regulator as P, E2 the log-likelihood gap …
    (
        "mcp-knr",
        &[
            "algorithm=mcp",
            "dynamics.kind=\"knr\"",
            "mcp.e2=\"loglik_gap\"",
        ],
    ),
    // … §5.2: MCP-Factored, one masked head per state dim.
    (
        "mcp-factored",
        &["algorithm=mcp", "dynamics.kind=\"factored\""],
    ),
];

/// The overrides of an algorithm name ([`ALGORITHM_PRESETS`]), or an error listing the names.
pub fn algorithm_overrides(name: &str) -> Result<Vec<String>, LearnerError> {
    ALGORITHM_PRESETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, o)| o.iter().map(|s| s.to_string()).collect())
        .ok_or_else(|| {
            let known: Vec<&str> = ALGORITHM_PRESETS.iter().map(|p| p.0).collect();
            LearnerError::Config(format!(
                "unknown algorithm `{name}` (known: {})",
                known.join(", ")
            ))
        })
}

/// Paper Table 7: (λ1, λ2, λb) per Meta-World task — except lever-pull's λb, 3 here instead
/// of the table's 0.01 (3 is the table's value on five of the other seven tasks): with the
/// `reparam` policy update (ascent normalised to −1) λb = 0.01 leaves the policy unconstrained
/// and MCP scored 0 % at every snapshot in every probe with it; λb = 1 reached 20–27 % at 10k
/// steps, λb = 3 59.3 % over 3 seeds, above MR and the data (docs/RESULTS.md, "MCP on
/// lever-pull"). `--set mcp.lambda_b=0.01` gives the table's value.
pub const TASK_LAMBDAS: [(&str, f64, f64, f64); 8] = [
    ("button-press-topdown", 10.0, 1e-5, 3.0),
    ("box-close", 0.1, 3e-3, 3.0),
    ("sweep", 10.0, 1e-3, 3.0),
    ("button-press-topdown-wall", 10.0, 0.1, 1.0),
    ("dial-turn", 10.0, 1e-2, 3.0),
    ("sweep-into", 0.3, 0.1, 3.0),
    ("drawer-open", 1.0, 3e-2, 1.0),
    ("lever-pull", 1.0, 1e-2, 3.0),
];

impl LearnerConfig {
    /// Paper defaults with Table 7's λ for `task` (`-v2`/`-v3` suffixes ignored); `None` when the
    /// task has no row (Table 6's λ then apply).
    pub fn for_task(task: &str) -> (Self, bool) {
        let base = task.trim_end_matches("-v2").trim_end_matches("-v3");
        let mut cfg = Self::default();
        let row = TASK_LAMBDAS.iter().find(|(t, ..)| *t == base);
        if let Some(&(_, l1, l2, lb)) = row {
            cfg.mcp.lambda1 = l1;
            cfg.mcp.lambda2 = l2;
            cfg.mcp.lambda_b = lb;
        }
        (cfg, row.is_some())
    }

    /// A run's config, resolved in the one place every command uses (`mcp train`, `mcp bc`,
    /// the sweep spec and its worker): the paper's defaults with Table 7's λ for `task` → the
    /// TOML document → `overrides` (dotted `key=value`, in order) → the algorithm's preset
    /// (last, so an ablation holds whatever else is set), then every section validated.
    pub fn resolve(
        task: &str,
        algorithm: Option<&str>,
        toml_text: Option<&str>,
        overrides: &[String],
    ) -> Result<Self, LearnerError> {
        let mut sets = overrides.to_vec();
        if let Some(name) = algorithm {
            sets.extend(algorithm_overrides(name)?);
        }
        Self::for_task(task).0.apply(toml_text, &sets)
    }

    /// Whether Table 7 has a row for `task` (else Table 6's λ apply).
    pub fn has_table7_row(task: &str) -> bool {
        Self::for_task(task).1
    }

    /// Apply a TOML document (fields it names replace the current values) and then dotted
    /// `key=value` overrides, then validate.
    pub fn apply(
        self,
        toml_text: Option<&str>,
        overrides: &[String],
    ) -> Result<Self, LearnerError> {
        let cfg = layered(&self, toml_text, overrides)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# config not serialisable: {e}"))
    }

    /// Every section's own check.
    pub fn validate(&self) -> Result<(), LearnerError> {
        self.reward.validate()?;
        self.dynamics.validate()?;
        self.mcp.validate()?;
        self.iql.validate()?;
        self.ipl.validate()?;
        self.pt.validate()?;
        self.dppo.validate()?;
        if self.mcp.output == OutputPolicy::Mixture && self.algorithm != Algorithm::Mcp {
            return bad(format!(
                "mcp.output = \"mixture\" is MCP's (Algorithm 1's output); {} outputs its last iterate",
                self.algorithm.name()
            ));
        }
        self.appo.validate()
    }
}

/// `base` with a TOML document's fields and then dotted `key=value` overrides laid over it
/// (unknown keys are refused, naming the known ones). Any serde config struct layers this way;
/// validating the result is the caller's.
pub fn layered<T: Serialize + serde::de::DeserializeOwned>(
    base: &T,
    toml_text: Option<&str>,
    overrides: &[String],
) -> Result<T, LearnerError> {
    let mut tree = toml::Value::try_from(base).map_err(|e| LearnerError::Config(e.to_string()))?;
    if let Some(text) = toml_text {
        let doc: toml::Value =
            toml::from_str(text).map_err(|e| LearnerError::Config(e.to_string()))?;
        merge(&mut tree, doc);
    }
    let mut added = Vec::new();
    for o in overrides {
        let (key, value) = o
            .split_once('=')
            .ok_or_else(|| LearnerError::Config(format!("override `{o}` is not key=value")))?;
        if set_path(&mut tree, key.trim(), parse_value(value.trim()))? {
            added.push(key.trim().to_string());
        }
    }
    let cfg: T = tree
        .try_into()
        .map_err(|e: toml::de::Error| LearnerError::Config(e.to_string()))?;
    // A key the defaults did not show (an unset optional field) is real if it survives the
    // round trip; a misspelt one would have been dropped (or refused by the struct).
    let back = toml::Value::try_from(&cfg).map_err(|e| LearnerError::Config(e.to_string()))?;
    for key in added {
        let mut node = Some(&back);
        for part in key.split('.') {
            node = node.and_then(|n| n.get(part));
        }
        if node.is_none() {
            return Err(LearnerError::Config(format!(
                "override `{key}`: unknown field"
            )));
        }
    }
    Ok(cfg)
}

fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) if slot.is_table() && v.is_table() => merge(slot, v),
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, o) => *b = o,
    }
}

fn parse_value(text: &str) -> toml::Value {
    // A TOML literal when it parses as one (numbers, booleans, arrays), else a bare string.
    toml::from_str::<toml::Table>(&format!("v = {text}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(text.to_string()))
}

/// Sets `key` in `tree`; `Ok(true)` when it was absent and had to be added.
fn set_path(tree: &mut toml::Value, key: &str, value: toml::Value) -> Result<bool, LearnerError> {
    let mut node = tree;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let table = node.as_table_mut().ok_or_else(|| {
            LearnerError::Config(format!(
                "override `{key}`: `{}` is not a section",
                parts[..i].join(".")
            ))
        })?;
        if !table.contains_key(*part) && i + 1 == parts.len() {
            // Perhaps an optional field left unset (TOML has no null): [`layered`] checks it.
            table.insert(part.to_string(), value);
            return Ok(true);
        }
        if !table.contains_key(*part) {
            let known: Vec<&String> = table.keys().collect();
            return Err(LearnerError::Config(format!(
                "override `{key}`: unknown field `{part}` (known: {known:?})"
            )));
        }
        if i + 1 == parts.len() {
            let slot = table
                .get_mut(*part)
                .ok_or_else(|| LearnerError::Config(key.to_string()))?;
            // `lambda1=1` parses as an integer; keep floats floats.
            *slot = match (&*slot, value) {
                (toml::Value::Float(_), toml::Value::Integer(n)) => toml::Value::Float(n as f64),
                (_, v) => v,
            };
            return Ok(false);
        }
        node = table
            .get_mut(*part)
            .ok_or_else(|| LearnerError::Config(key.to_string()))?;
    }
    Ok(false)
}

fn bad(m: String) -> Result<(), LearnerError> {
    Err(LearnerError::Config(m))
}

/// Each value finite and > 0.
fn positive(values: &[(&str, f64)]) -> Result<(), LearnerError> {
    match values.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        Some((name, v)) => bad(format!("{name} = {v} must be finite and > 0")),
        None => Ok(()),
    }
}

/// Each value finite and ≥ 0.
fn non_negative(values: &[(&str, f64)]) -> Result<(), LearnerError> {
    match values.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
        Some((name, v)) => bad(format!("{name} = {v} must be finite and ≥ 0")),
        None => Ok(()),
    }
}

/// Each value in the open interval (0, 1).
fn unit_open(values: &[(&str, f64)]) -> Result<(), LearnerError> {
    match values.iter().find(|(_, v)| !(*v > 0.0 && *v < 1.0)) {
        Some((name, v)) => bad(format!("{name} = {v} must be in (0, 1)")),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolve(toml: Option<&str>, sets: &[&str], alg: Option<&str>) -> LearnerConfig {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        LearnerConfig::resolve("lever-pull", alg, toml, &sets).unwrap()
    }

    #[test]
    fn resolve_layers_table7_then_toml_then_overrides_then_the_preset() {
        // Table 7 for lever-pull (λ1 = 1, λb = 3 here), under the paper's defaults.
        let c = resolve(None, &[], None);
        assert_eq!((c.mcp.lambda1, c.mcp.lambda_b), (1.0, 3.0));
        assert_eq!(c.mcp.steps, McpConfig::default().steps);
        // TOML over Table 7, overrides over TOML.
        let c = resolve(
            Some("[mcp]\nlambda1 = 5.0\nlambda_b = 2.0"),
            &["mcp.lambda1=7"],
            None,
        );
        assert_eq!((c.mcp.lambda1, c.mcp.lambda_b), (7.0, 2.0));
        // The preset last: the ablation holds even against an override.
        let c = resolve(None, &["mcp.lambda1=7"], Some("mcp-no-e1"));
        assert_eq!((c.algorithm, c.mcp.lambda1), (Algorithm::Mcp, 0.0));
        let c = resolve(None, &[], Some("dppo"));
        assert_eq!(c.algorithm, Algorithm::Dppo);
        // A name without a row gets Table 6's λ, and says so.
        assert!(LearnerConfig::has_table7_row("drawer-open-v3"));
        assert!(!LearnerConfig::has_table7_row("reach"));
        let e = LearnerConfig::resolve("reach", Some("mcq"), None, &[]).unwrap_err();
        assert!(e.to_string().contains("unknown algorithm `mcq`"), "{e}");
    }

    #[test]
    fn a_run_anneals_over_its_length_exactly_when_a_schedule_reads_the_total() {
        let anneals = |alg: &str, sets: &[&str]| {
            let c = resolve(None, sets, Some(alg));
            c.algorithm.anneals_over_run(&c)
        };
        // The defaults: β_KL decays linearly (MCP and its variants), the IQL actor's rate on
        // a cosine (Oracle, MR, IPL, PT, BC); DPPO and APPO keep their rates.
        for alg in ["mcp", "mcp-no-e1", "oracle", "mr", "ipl", "pt", "bc"] {
            assert!(anneals(alg, &[]), "{alg}");
        }
        for alg in ["dppo", "appo"] {
            assert!(!anneals(alg, &[]), "{alg}");
        }
        // With those schedules off, no run reads its length.
        assert!(!anneals("mcp", &["mcp.kl_decay=\"constant\""]));
        assert!(!anneals("mr", &["iql.actor_cosine=false"]));
    }

    #[test]
    fn every_section_validates_its_own_fields_and_names_the_bad_one() {
        let cases: &[(&str, &str)] = &[
            ("reward.holdout_frac=0.95", "reward.holdout_frac"),
            ("reward.lr=0", "reward.lr"),
            ("dynamics.elites=9", "dynamics.elites"),
            ("mcp.lambda_b=-1", "mcp.lambda_b"),
            ("mcp.rollout_len=0", "rollout_len"),
            ("iql.expectile=1.0", "iql.expectile"),
            ("iql.gamma=1.5", "iql.gamma"),
            ("ipl.subsample=0", "ipl.subsample"),
            ("pt.embed=30", "pt.embed"),
            ("dppo.lambda=-0.5", "dppo.lambda"),
            ("appo.pi_lr=0", "appo.pi_lr"),
        ];
        for (set, named) in cases {
            let e = LearnerConfig::resolve("lever-pull", None, None, &[set.to_string()])
                .expect_err(set)
                .to_string();
            assert!(e.contains(named), "`{set}` gave `{e}`");
        }
        assert!(RewardConfig::default().validate().is_ok());
        assert!(DynamicsConfig::default().validate().is_ok());
        assert!(McpConfig::default().validate().is_ok());
        assert!(IqlConfig::default().validate().is_ok());
        assert!(IplConfig::default().validate().is_ok());
        assert!(PtConfig::default().validate().is_ok());
        assert!(DppoConfig::default().validate().is_ok());
        assert!(AppoConfig::default().validate().is_ok());
    }

    #[test]
    fn an_override_of_an_unknown_field_is_refused_with_the_known_ones() {
        let e = LearnerConfig::resolve("lever-pull", None, None, &["mcp.lambda=1".into()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown field `lambda`") && e.contains("lambda1"),
            "{e}"
        );
    }
}
