//! What the learner node drives, whichever algorithm runs: one gradient step at a time, the
//! policy to snapshot, and a checkpoint to resume from.

use crate::config::Algorithm;
use crate::data::TrainData;
use crate::error::Result;
use crate::iql::Iql;
use crate::mcp::{Mcp, StepMetrics};
use crate::nets::Policy;
use std::path::Path;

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
