//! Checkpoints: everything the loop needs to continue bit-for-bit — step, random stream
//! position, r/P/π/π_old (and critic) weights, both optimisers' state — plus the pretrained
//! r̂/P̂ in a file of their own, so a resumed run skips steps 1–2.

use crate::ablations::Critic;
use crate::config::LearnerConfig;
use crate::data::TrainData;
use crate::dynamics_mle::DynamicsReport;
use crate::dynamics_model::Dynamics;
use crate::error::{LearnerError, Result};
use crate::io::{RngState, load_module, module_bytes, optim_bytes, write_atomic};
use crate::mcp::{Fitted, Mcp, Pretrained};
use crate::nets::{EnsMlp, RewardEnsemble};
use crate::reward_mle::RewardReport;
use crate::rollout::Models;
use burn::module::Module;
use burn::tensor::Device;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

const CKPT_VERSION: u32 = 1;
const MAGIC: &str = "mcp-learner-checkpoint";

#[derive(Serialize, Deserialize)]
struct PretrainedFile {
    magic: String,
    version: u32,
    fingerprint: u64,
    /// Seed and step-1/2 config that produced the models (TOML), to refuse a stale cache.
    key: String,
    reward_hat: Vec<u8>,
    dynamics_hat: Vec<u8>,
    reward_report: String,
    dynamics_report: String,
}

#[derive(Serialize, Deserialize)]
struct CheckpointFile {
    loop_state: LoopState,
    models: Vec<u8>,
    model_optim: Vec<u8>,
    policy: Vec<u8>,
    policy_old: Vec<u8>,
    policy_optim: Vec<u8>,
    critic: Option<(Vec<u8>, Vec<u8>, Vec<u8>)>,
}

fn bin() -> bincode::config::Configuration {
    bincode::config::standard()
}

fn ckpt_err(path: &Path, problem: impl std::fmt::Display) -> LearnerError {
    LearnerError::Checkpoint {
        path: path.display().to_string(),
        problem: problem.to_string(),
    }
}

/// Bumped whenever the pretrained models' structure or training changes, so older caches
/// are retrained instead of refused.
const MODEL_FORMAT: u32 = 2;

fn pretrain_key(cfg: &LearnerConfig) -> String {
    format!(
        "model format {MODEL_FORMAT}\nseed = {}\n{}\n{}",
        cfg.seed,
        toml::to_string(&cfg.reward).unwrap_or_default(),
        toml::to_string(&cfg.dynamics).unwrap_or_default()
    )
}

/// FNV-1a over a key: stable across builds and platforms, unlike `DefaultHasher`.
fn key_hash(key: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// One model of steps 1–2, as the shared cache holds it: r̂ is fitted from the whole data
/// (transitions and preferences), P̂ from the transitions alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    Reward,
    Dynamics,
}

impl Part {
    fn name(self) -> &'static str {
        match self {
            Part::Reward => "reward",
            Part::Dynamics => "dynamics",
        }
    }

    /// What the part is fitted from.
    fn fingerprint(self, data: &TrainData) -> u64 {
        match self {
            Part::Reward => data.fingerprint,
            Part::Dynamics => data.transitions_fingerprint,
        }
    }

    /// Its seed and its own section of the config.
    fn key(self, cfg: &LearnerConfig) -> String {
        let section = match self {
            Part::Reward => toml::to_string(&cfg.reward),
            Part::Dynamics => toml::to_string(&cfg.dynamics),
        };
        format!(
            "model format {MODEL_FORMAT}\n{} of seed = {}\n{}",
            self.name(),
            cfg.seed,
            section.unwrap_or_default()
        )
    }

    /// Its file in a shared cache: equal names mean the same fit. Runs that differ only in
    /// their preferences share P̂; runs that differ only in step-3 settings share both.
    pub fn cache_name(self, cfg: &LearnerConfig, data: &TrainData) -> String {
        format!(
            "{}-{:016x}-{:016x}.bin",
            self.name(),
            self.fingerprint(data),
            key_hash(&self.key(cfg))
        )
    }
}

#[derive(Serialize, Deserialize)]
struct PartFile {
    magic: String,
    version: u32,
    fingerprint: u64,
    key: String,
    model: Vec<u8>,
    report: String,
}

fn save_part(
    path: &Path,
    part: Part,
    cfg: &LearnerConfig,
    data: &TrainData,
    model: Vec<u8>,
    report: String,
) -> Result<()> {
    let file = PartFile {
        magic: MAGIC.into(),
        version: CKPT_VERSION,
        fingerprint: part.fingerprint(data),
        key: part.key(cfg),
        model,
        report,
    };
    write_file(&file, path)
}

/// The part's file, `None` when it was made with another seed or config.
fn open_part(
    path: &Path,
    part: Part,
    cfg: &LearnerConfig,
    data: &TrainData,
) -> Result<Option<PartFile>> {
    let what = format!("cached {} model", part.name());
    let file: PartFile = open_as(path, &what, part.fingerprint(data), |f: &PartFile| {
        (&f.magic, f.version, f.fingerprint)
    })?;
    Ok((file.key == part.key(cfg)).then_some(file))
}

/// Save both models of `hat` into a shared cache directory, one file each.
pub fn save_cached(
    dir: &Path,
    cfg: &LearnerConfig,
    data: &TrainData,
    hat: &Pretrained,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| LearnerError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let reward = serde_json::to_string(&hat.reward_report).map_err(|e| ckpt_err(dir, e))?;
    let dynamics = serde_json::to_string(&hat.dynamics_report).map_err(|e| ckpt_err(dir, e))?;
    for (part, model, report) in [
        (Part::Reward, module_bytes(&hat.reward_hat)?, reward),
        (Part::Dynamics, module_bytes(&hat.dynamics_hat)?, dynamics),
    ] {
        save_part(
            &dir.join(part.cache_name(cfg, data)),
            part,
            cfg,
            data,
            model,
            report,
        )?;
    }
    Ok(())
}

/// What a shared cache directory holds for this run: each model whose file exists and was
/// fitted with the run's seed, config and (for P̂, transitions; for r̂, whole) data.
pub fn load_cached(dir: &Path, cfg: &LearnerConfig, data: &TrainData) -> Result<Fitted> {
    let inner = crate::device::inference_device();
    let mut fitted = Fitted::default();
    let path = dir.join(Part::Reward.cache_name(cfg, data));
    if path.exists()
        && let Some(f) = open_part(&path, Part::Reward, cfg, data)?
    {
        let model = load_module(reward_template(cfg, data, &inner), &f.model, "reward_hat")?;
        let report = serde_json::from_str(&f.report).map_err(|e| ckpt_err(&path, e))?;
        fitted.reward = Some((model, report));
    }
    let path = dir.join(Part::Dynamics.cache_name(cfg, data));
    if path.exists()
        && let Some(f) = open_part(&path, Part::Dynamics, cfg, data)?
    {
        let model = load_module(
            dynamics_template(cfg, data, &inner),
            &f.model,
            "dynamics_hat",
        )?;
        let report = serde_json::from_str(&f.report).map_err(|e| ckpt_err(&path, e))?;
        fitted.dynamics = Some((model, report));
    }
    Ok(fitted)
}

/// Decode a file of ours and check its magic, version and data fingerprint.
fn open<T: serde::de::DeserializeOwned>(
    path: &Path,
    what: &str,
    data: &TrainData,
    header: impl Fn(&T) -> (&String, u32, u64),
) -> Result<T> {
    open_as(path, what, data.fingerprint, header)
}

/// [`open`], checking the header's fingerprint against `expected`.
fn open_as<T: serde::de::DeserializeOwned>(
    path: &Path,
    what: &str,
    expected: u64,
    header: impl Fn(&T) -> (&String, u32, u64),
) -> Result<T> {
    let bytes = read(path)?;
    let (file, _): (T, usize) = bincode::serde::decode_from_slice(&bytes, bin())
        .map_err(|e| ckpt_err(path, format!("not a {what}: {e}")))?;
    let (magic, version, fingerprint) = header(&file);
    if magic != MAGIC || version != CKPT_VERSION {
        return Err(ckpt_err(
            path,
            format!("format {magic} v{version} is not {MAGIC} v{CKPT_VERSION}"),
        ));
    }
    if fingerprint != expected {
        return Err(ckpt_err(
            path,
            format!("this {what} was made from a different dataset or preference file"),
        ));
    }
    Ok(file)
}

/// A checkpoint's config must be the run's, except the step counts (a run may be extended).
fn same_config(saved: &str, cfg: &LearnerConfig, path: &Path) -> Result<()> {
    let mut saved: LearnerConfig =
        toml::from_str(saved).map_err(|e| ckpt_err(path, format!("config: {e}")))?;
    saved.mcp.steps = cfg.mcp.steps;
    saved.iql.steps = cfg.iql.steps;
    if &saved != cfg {
        return Err(ckpt_err(
            path,
            "it was written with a different config; resume with the run's own config",
        ));
    }
    Ok(())
}

/// What every checkpoint starts with: the file header, the run's config, and where the loop
/// and its random stream stand. (Serialised field by field, as the flat layout it replaced.)
#[derive(Serialize, Deserialize)]
struct LoopState {
    magic: String,
    version: u32,
    fingerprint: u64,
    config: String,
    step: u64,
    /// bincode writes a nested struct as its fields in order: the layout of the flat
    /// `rng_seed, rng_stream, rng_word_pos` it replaced.
    rng: RngState,
}

impl LoopState {
    fn new(cfg: &LearnerConfig, fingerprint: u64, step: u64, rng: &ChaCha8Rng) -> Self {
        Self {
            magic: MAGIC.into(),
            version: CKPT_VERSION,
            fingerprint,
            config: cfg.to_toml(),
            step,
            rng: RngState::of(rng),
        }
    }

    fn header(&self) -> (&String, u32, u64) {
        (&self.magic, self.version, self.fingerprint)
    }

    /// The random stream at the recorded position.
    fn rng(&self) -> ChaCha8Rng {
        self.rng.restore()
    }
}

/// Encode one of our files and write it atomically.
fn write_file<T: Serialize>(file: &T, path: &Path) -> Result<()> {
    let bytes = bincode::serde::encode_to_vec(file, bin()).map_err(|e| ckpt_err(path, e))?;
    write_atomic(path, &bytes)
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| LearnerError::Io {
        path: path.display().to_string(),
        source,
    })
}

fn load_optim(
    o: burn::optim::ModuleOptimizer,
    bytes: &[u8],
    path: &Path,
) -> Result<burn::optim::ModuleOptimizer> {
    crate::io::load_optim(o, bytes).map_err(|e| ckpt_err(path, format!("optimizer state: {e}")))
}

fn reward_template(cfg: &LearnerConfig, data: &TrainData, device: &Device) -> RewardEnsemble {
    let r = &cfg.reward;
    RewardEnsemble {
        net: EnsMlp::new(
            r.members,
            data.sa_dim(),
            &r.hidden,
            1,
            r.activation,
            &mut crate::streams::stream(0, crate::streams::CHECKPOINT_TEMPLATE),
            device,
        ),
    }
}

fn dynamics_template(cfg: &LearnerConfig, data: &TrainData, device: &Device) -> Dynamics {
    Dynamics::template(
        &cfg.dynamics,
        data,
        cfg.dynamics.elites,
        &mut crate::streams::stream(0, crate::streams::CHECKPOINT_TEMPLATE),
        device,
    )
}

/// Save r̂, P̂ and their reports.
pub fn save_pretrained(
    path: &Path,
    cfg: &LearnerConfig,
    data: &TrainData,
    hat: &Pretrained,
) -> Result<()> {
    let file = PretrainedFile {
        magic: MAGIC.into(),
        version: CKPT_VERSION,
        fingerprint: data.fingerprint,
        key: pretrain_key(cfg),
        reward_hat: module_bytes(&hat.reward_hat)?,
        dynamics_hat: module_bytes(&hat.dynamics_hat)?,
        reward_report: serde_json::to_string(&hat.reward_report).map_err(|e| ckpt_err(path, e))?,
        dynamics_report: serde_json::to_string(&hat.dynamics_report)
            .map_err(|e| ckpt_err(path, e))?,
    };
    write_file(&file, path)
}

/// Load r̂, P̂ saved by [`save_pretrained`] for this config and data; `Ok(None)` when the file
/// was made with another seed or step-1/2 config (the caller retrains).
pub fn load_pretrained(
    path: &Path,
    cfg: &LearnerConfig,
    data: &TrainData,
) -> Result<Option<Pretrained>> {
    let file: PretrainedFile = open(path, "pretrained-model file", data, |f: &PretrainedFile| {
        (&f.magic, f.version, f.fingerprint)
    })?;
    if file.key != pretrain_key(cfg) {
        return Ok(None);
    }
    let inner = crate::device::inference_device();
    Ok(Some(Pretrained {
        reward_hat: load_module(
            reward_template(cfg, data, &inner),
            &file.reward_hat,
            "reward_hat",
        )?,
        dynamics_hat: load_module(
            dynamics_template(cfg, data, &inner),
            &file.dynamics_hat,
            "dynamics_hat",
        )?,
        reward_report: serde_json::from_str::<RewardReport>(&file.reward_report)
            .map_err(|e| ckpt_err(path, e))?,
        dynamics_report: serde_json::from_str::<DynamicsReport>(&file.dynamics_report)
            .map_err(|e| ckpt_err(path, e))?,
    }))
}

impl Mcp {
    /// Write the loop state atomically: a crash mid-write leaves the previous checkpoint.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let critic = match &self.critic {
            Some(c) => Some((
                module_bytes(&c.q)?,
                module_bytes(&c.target)?,
                optim_bytes(&c.optim)?,
            )),
            None => None,
        };
        let file = CheckpointFile {
            loop_state: LoopState::new(&self.cfg, self.data.fingerprint, self.step, &self.rng),
            models: module_bytes(&self.models)?,
            model_optim: optim_bytes(&self.model_optim)?,
            policy: module_bytes(&self.policy)?,
            policy_old: module_bytes(&self.policy_old)?,
            policy_optim: optim_bytes(&self.policy_optim)?,
            critic,
        };
        write_file(&file, path)
    }

    /// Continue a run from a checkpoint. The config must match the one it was written with
    /// (except `mcp.steps`, which may grow); the data must be the same.
    pub fn resume(
        cfg: LearnerConfig,
        data: TrainData,
        hat: Pretrained,
        device: Device,
        path: &Path,
    ) -> Result<Self> {
        let file: CheckpointFile = open(path, "checkpoint", &data, |f: &CheckpointFile| {
            f.loop_state.header()
        })?;
        same_config(&file.loop_state.config, &cfg, path)?;
        let mut mcp = Mcp::new(cfg, data, hat, device.clone())?;
        let inner = device.clone().inner();
        let models = Models {
            reward: mcp.models.reward.clone(),
            dynamics: mcp.models.dynamics.clone(),
        };
        mcp.models = load_module(models, &file.models, "models")?;
        mcp.refresh_frozen();
        mcp.model_optim = load_optim(mcp.model_optim, &file.model_optim, path)?;
        mcp.policy = load_module(mcp.policy.clone(), &file.policy, "policy")?;
        mcp.policy_old = load_module(
            mcp.policy_old.clone().fork(&inner),
            &file.policy_old,
            "policy_old",
        )?;
        mcp.policy_optim = load_optim(mcp.policy_optim, &file.policy_optim, path)?;
        match (mcp.critic.take(), file.critic) {
            (Some(c), Some((q, target, optim))) => {
                mcp.critic = Some(Critic {
                    q: load_module(c.q, &q, "critic")?,
                    target: load_module(c.target, &target, "critic target")?,
                    optim: load_optim(c.optim, &optim, path)?,
                });
            }
            (None, None) => {}
            _ => {
                return Err(ckpt_err(
                    path,
                    "critic state does not match planner setting",
                ));
            }
        }
        mcp.rng = file.loop_state.rng();
        mcp.step = file.loop_state.step;
        Ok(mcp)
    }
}

/// The Q, its target, V, π and their three optimisers: what IQL (and BC, IPL) and APPO
/// hold alike. Nested in their files, it encodes exactly as the same fields written flat.
#[derive(Serialize, Deserialize)]
struct QvPiBytes {
    q: Vec<u8>,
    q_target: Vec<u8>,
    v: Vec<u8>,
    policy: Vec<u8>,
    q_optim: Vec<u8>,
    v_optim: Vec<u8>,
    pi_optim: Vec<u8>,
}

/// [`QvPiBytes`] of a trainer with fields `q`, `q_target`, `v`, `policy`, `q_optim`,
/// `v_optim`, `pi_optim` (inside a function returning [`Result`]).
macro_rules! capture_qvpi {
    ($t:expr) => {
        QvPiBytes {
            q: module_bytes(&$t.q)?,
            q_target: module_bytes(&$t.q_target)?,
            v: module_bytes(&$t.v)?,
            policy: module_bytes(&$t.policy)?,
            q_optim: optim_bytes(&$t.q_optim)?,
            v_optim: optim_bytes(&$t.v_optim)?,
            pi_optim: optim_bytes(&$t.pi_optim)?,
        }
    };
}

/// Loads [`QvPiBytes`] into such a trainer (the target Q on the inference device).
macro_rules! restore_qvpi {
    ($t:ident, $b:expr, $device:expr, $path:expr) => {
        let b = $b;
        let inner = $device.inner();
        $t.q = load_module($t.q.clone(), &b.q, "q")?;
        $t.q_target = load_module($t.q_target.clone().fork(&inner), &b.q_target, "q_target")?;
        $t.v = load_module($t.v.clone(), &b.v, "v")?;
        $t.policy = load_module($t.policy.clone(), &b.policy, "policy")?;
        $t.q_optim = load_optim($t.q_optim, &b.q_optim, $path)?;
        $t.v_optim = load_optim($t.v_optim, &b.v_optim, $path)?;
        $t.pi_optim = load_optim($t.pi_optim, &b.pi_optim, $path)?;
    };
}

#[derive(Serialize, Deserialize)]
struct IqlCheckpointFile {
    loop_state: LoopState,
    nets: QvPiBytes,
    /// The (normalised) rewards Q is fitted to; `None` for IPL. Kept so that a resumed MR or
    /// PT run does not retrain its reward model.
    rewards: Option<Vec<f32>>,
}

impl crate::iql::Iql {
    /// Write the loop state atomically, with the rewards it trains on.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let file = IqlCheckpointFile {
            loop_state: LoopState::new(&self.cfg, self.data.fingerprint, self.step, &self.rng),
            nets: capture_qvpi!(self),
            rewards: match &self.objective {
                crate::iql::QObjective::Rewards(r) => Some(r.clone()),
                crate::iql::QObjective::Preferences | crate::iql::QObjective::Clone => None,
            },
        };
        write_file(&file, path)
    }

    /// Continue a baseline run; the config must be the saved one (except `iql.steps`).
    pub fn resume(
        cfg: LearnerConfig,
        data: TrainData,
        device: Device,
        path: &Path,
    ) -> Result<Self> {
        let file: IqlCheckpointFile = open(path, "checkpoint", &data, |f: &IqlCheckpointFile| {
            f.loop_state.header()
        })?;
        same_config(&file.loop_state.config, &cfg, path)?;
        let objective = match (file.rewards, cfg.algorithm) {
            (Some(r), _) => crate::iql::QObjective::Rewards(r),
            (None, crate::config::Algorithm::Bc) => crate::iql::QObjective::Clone,
            (None, _) => crate::iql::QObjective::Preferences,
        };
        let mut t = crate::iql::Iql::new(cfg, data, objective, device.clone())?;
        restore_qvpi!(t, file.nets, device, path);
        t.step = file.loop_state.step;
        t.rng = file.loop_state.rng();
        Ok(t)
    }
}

#[derive(Serialize, Deserialize)]
struct DppoCheckpointFile {
    loop_state: LoopState,
    policy: Vec<u8>,
    optim: Vec<u8>,
    /// The scored windows, so a resumed run does not refit the predictor.
    starts: Vec<u64>,
    scores: Vec<f32>,
}

impl crate::dppo::Dppo {
    /// Write the loop state atomically, with the scored windows it trains on.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let file = DppoCheckpointFile {
            loop_state: LoopState::new(&self.cfg, self.data.fingerprint, self.step, &self.rng),
            policy: module_bytes(&self.policy)?,
            optim: optim_bytes(&self.optim)?,
            starts: self.scored.starts.iter().map(|&s| s as u64).collect(),
            scores: self.scored.scores.clone(),
        };
        write_file(&file, path)
    }

    /// Continue a DPPO run; the config must be the saved one (except `iql.steps`).
    pub fn resume(
        cfg: LearnerConfig,
        data: TrainData,
        device: Device,
        path: &Path,
    ) -> Result<Self> {
        let file: DppoCheckpointFile =
            open(path, "checkpoint", &data, |f: &DppoCheckpointFile| {
                f.loop_state.header()
            })?;
        same_config(&file.loop_state.config, &cfg, path)?;
        let scored = crate::dppo::Scored {
            starts: file.starts.iter().map(|&s| s as usize).collect(),
            scores: file.scores,
        };
        let mut t = crate::dppo::Dppo::new(cfg, data, scored, device)?;
        t.policy = load_module(t.policy.clone(), &file.policy, "policy")?;
        t.optim = load_optim(t.optim, &file.optim, path)?;
        t.step = file.loop_state.step;
        t.rng = file.loop_state.rng();
        Ok(t)
    }
}

#[derive(Serialize, Deserialize)]
struct AppoCheckpointFile {
    loop_state: LoopState,
    nets: QvPiBytes,
    /// The policy player's temperature and its optimiser.
    temperature: Vec<u8>,
    alpha_optim: Vec<u8>,
    /// r̂ per transition, so that a resumed run does not refit its reward model.
    reward: Vec<f32>,
}

impl crate::appo::Appo {
    /// Write the loop state atomically: both players, their optimisers and r̂.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let file = AppoCheckpointFile {
            loop_state: LoopState::new(&self.cfg, self.data.fingerprint, self.step, &self.rng),
            nets: capture_qvpi!(self),
            temperature: module_bytes(&self.temperature)?,
            alpha_optim: optim_bytes(&self.alpha_optim)?,
            reward: self.reward.clone(),
        };
        write_file(&file, path)
    }

    /// Continue an APPO run; the config must be the saved one (except `iql.steps`).
    pub fn resume(
        cfg: LearnerConfig,
        data: TrainData,
        device: Device,
        path: &Path,
    ) -> Result<Self> {
        let file: AppoCheckpointFile =
            open(path, "checkpoint", &data, |f: &AppoCheckpointFile| {
                f.loop_state.header()
            })?;
        same_config(&file.loop_state.config, &cfg, path)?;
        let mut t = crate::appo::Appo::new(cfg, data, file.reward, device.clone())?;
        restore_qvpi!(t, file.nets, device, path);
        t.temperature = load_module(t.temperature.clone(), &file.temperature, "temperature")?;
        t.alpha_optim = load_optim(t.alpha_optim, &file.alpha_optim, path)?;
        t.step = file.loop_state.step;
        t.rng = file.loop_state.rng();
        Ok(t)
    }
}
