//! What the learner node drives, whichever algorithm runs: one gradient step at a time, the
//! policy to snapshot, and a checkpoint to resume from.

use crate::appo::{self, Appo};
use crate::config::{Algorithm, LearnerConfig};
use crate::data::TrainData;
use crate::dppo::{self, Dppo};
use crate::error::{LearnerError, Result};
use crate::iql::{self, Iql};
use crate::mcp::Mcp;
use crate::nets::Policy;
use crate::progress::Progress;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The scalars of one gradient step of any learner (losses, diagnostics), by name.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    pub step: u64,
    pub values: BTreeMap<String, f64>,
}

pub trait Trainer {
    fn algorithm(&self) -> Algorithm;
    fn train_step(&mut self) -> Result<StepMetrics>;
    fn step_count(&self) -> u64;
    fn total_steps(&self) -> u64;
    fn policy(&self) -> &Policy;
    fn data(&self) -> &TrainData;
    fn save_checkpoint(&self, path: &Path) -> Result<()>;
    /// The metrics a progress line shows.
    fn headline(&self) -> &'static [&'static str];
}

/// A fresh run of a baseline (every algorithm but MCP, whose steps 1–2 are cached apart):
/// what it fits first — MR's, PT's and APPO's reward model, DPPO's predictor and scores —
/// then its trainer, with the report of that fit (`None` when nothing was fitted).
pub fn baseline(
    cfg: &LearnerConfig,
    data: TrainData,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<(Box<dyn Trainer>, Option<serde_json::Value>)> {
    match cfg.algorithm {
        Algorithm::Mcp => Err(LearnerError::Config(
            "mcp is not a baseline: it starts from its pretrained r̂, P̂".into(),
        )),
        Algorithm::Dppo => {
            let (scored, report) = dppo::prepare(cfg, &data, device, progress)?;
            let t = Dppo::new(cfg.clone(), data, scored, device.clone())?;
            Ok((Box::new(t), serde_json::to_value(&report).ok()))
        }
        Algorithm::Appo => {
            let (reward, report) = appo::prepare(cfg, &data, device, progress)?;
            let t = Appo::new(cfg.clone(), data, reward, device.clone())?;
            Ok((Box::new(t), serde_json::to_value(&report).ok()))
        }
        _ => {
            let (objective, report) = iql::objective(cfg, &data, device, progress)?;
            let t = Iql::new(cfg.clone(), data, objective, device.clone())?;
            Ok((Box::new(t), report))
        }
    }
}

/// A baseline run continued from its checkpoint (which holds whatever it had fitted).
pub fn resume_baseline(
    cfg: &LearnerConfig,
    data: TrainData,
    device: &Device,
    path: &Path,
) -> Result<Box<dyn Trainer>> {
    Ok(match cfg.algorithm {
        Algorithm::Mcp => {
            return Err(LearnerError::Config(
                "mcp resumes through Mcp::resume, with its pretrained r̂, P̂".into(),
            ));
        }
        Algorithm::Dppo => Box::new(Dppo::resume(cfg.clone(), data, device.clone(), path)?),
        Algorithm::Appo => Box::new(Appo::resume(cfg.clone(), data, device.clone(), path)?),
        _ => Box::new(Iql::resume(cfg.clone(), data, device.clone(), path)?),
    })
}

impl Trainer for Mcp {
    fn algorithm(&self) -> Algorithm {
        Algorithm::Mcp
    }
    fn train_step(&mut self) -> Result<StepMetrics> {
        Mcp::train_step(self)
    }
    fn step_count(&self) -> u64 {
        Mcp::step_count(self)
    }
    fn total_steps(&self) -> u64 {
        Mcp::total_steps(self)
    }
    fn policy(&self) -> &Policy {
        Mcp::policy(self)
    }
    fn data(&self) -> &TrainData {
        Mcp::data(self)
    }
    fn save_checkpoint(&self, path: &Path) -> Result<()> {
        Mcp::save_checkpoint(self, path)
    }
    fn headline(&self) -> &'static [&'static str] {
        &["q_model", "bc", "e1", "e2"]
    }
}

impl Trainer for Iql {
    fn algorithm(&self) -> Algorithm {
        Iql::algorithm(self)
    }
    fn train_step(&mut self) -> Result<StepMetrics> {
        Iql::train_step(self)
    }
    fn step_count(&self) -> u64 {
        Iql::step_count(self)
    }
    fn total_steps(&self) -> u64 {
        Iql::total_steps(self)
    }
    fn policy(&self) -> &Policy {
        Iql::policy(self)
    }
    fn data(&self) -> &TrainData {
        Iql::data(self)
    }
    fn save_checkpoint(&self, path: &Path) -> Result<()> {
        Iql::save_checkpoint(self, path)
    }
    fn headline(&self) -> &'static [&'static str] {
        &["q_loss", "v_loss", "pi_loss", "adv_mean"]
    }
}

impl Trainer for Dppo {
    fn algorithm(&self) -> Algorithm {
        Algorithm::Dppo
    }
    fn train_step(&mut self) -> Result<StepMetrics> {
        Dppo::train_step(self)
    }
    fn step_count(&self) -> u64 {
        Dppo::step_count(self)
    }
    fn total_steps(&self) -> u64 {
        Dppo::total_steps(self)
    }
    fn policy(&self) -> &Policy {
        Dppo::policy(self)
    }
    fn data(&self) -> &TrainData {
        Dppo::data(self)
    }
    fn save_checkpoint(&self, path: &Path) -> Result<()> {
        Dppo::save_checkpoint(self, path)
    }
    fn headline(&self) -> &'static [&'static str] {
        &["pi_loss", "distance", "pair_accuracy"]
    }
}

impl Trainer for Appo {
    fn algorithm(&self) -> Algorithm {
        Algorithm::Appo
    }
    fn train_step(&mut self) -> Result<StepMetrics> {
        Appo::train_step(self)
    }
    fn step_count(&self) -> u64 {
        Appo::step_count(self)
    }
    fn total_steps(&self) -> u64 {
        Appo::total_steps(self)
    }
    fn policy(&self) -> &Policy {
        Appo::policy(self)
    }
    fn data(&self) -> &TrainData {
        Appo::data(self)
    }
    fn save_checkpoint(&self, path: &Path) -> Result<()> {
        Appo::save_checkpoint(self, path)
    }
    fn headline(&self) -> &'static [&'static str] {
        &["traj_l1", "gap", "q_mean", "pi_loss"]
    }
}
