//! Policy snapshots: the policy and its normalisation as a wire message, and an [`Actor`]
//! rebuilt from a snapshot alone (what evaluators run).

use crate::error::{LearnerError, Result};
use crate::io::{load_module, module_bytes};
use crate::nets::{Policy, tensor2, to_vec};
use burn::module::Module;
use burn::tensor::Device;
use mcp_proto::keys::Id;
use mcp_proto::msg::{NormStats, PolicyArch, PolicySnapshot};

/// `weights` of a snapshot: the policy module (either head, `arch.head` says which) as a
/// burnpack record.
pub const WEIGHTS_FORMAT: &str = "burnpack-policy-v2";

/// Describe `policy` (trained on z-normalised states) as a snapshot.
#[allow(clippy::too_many_arguments)]
pub fn make_snapshot(
    policy: &Policy,
    norm: &NormStats,
    run_id: Id,
    step: u64,
    scheduled: bool,
    algorithm: &str,
    task: &str,
) -> Result<PolicySnapshot> {
    let net = &policy.net;
    let hidden: Vec<u32> = net.layers[..net.layers.len() - 1]
        .iter()
        .map(|l| l.bias.val().dims()[2] as u32)
        .collect();
    let obs_dim = net.layers[0].weight.val().dims()[1] as u32;
    Ok(PolicySnapshot {
        run_id,
        step,
        scheduled,
        algorithm: algorithm.to_string(),
        task: task.to_string(),
        arch: PolicyArch {
            obs_dim,
            act_dim: policy.act_dim() as u32,
            hidden,
            activation: net.activation,
            log_std_min: policy.log_std_min,
            log_std_max: policy.log_std_max,
            head: policy.head(),
        },
        norm: norm.clone(),
        weights_format: WEIGHTS_FORMAT.to_string(),
        weights: module_bytes(&policy.valid())?,
        created_unix_ms: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0),
        mixture: Vec::new(),
    })
}

/// A policy ready to act on raw (unnormalised) observations.
#[derive(Debug)]
pub struct Actor {
    policy: Policy,
    norm: NormStats,
    device: Device,
    obs_dim: usize,
    act_dim: usize,
}

impl Actor {
    pub fn from_snapshot(snap: &PolicySnapshot, device: &Device) -> Result<Self> {
        Self::from_snapshot_weights(snap, &snap.weights, device)
    }

    /// The actor of `weights` in `snap`'s architecture, format and normalisation (a member
    /// of its mixture of iterates).
    pub fn from_snapshot_weights(
        snap: &PolicySnapshot,
        weights: &[u8],
        device: &Device,
    ) -> Result<Self> {
        if snap.weights_format != WEIGHTS_FORMAT {
            return Err(LearnerError::Snapshot(format!(
                "weights format `{}` is not `{WEIGHTS_FORMAT}`",
                snap.weights_format
            )));
        }
        let arch = &snap.arch;
        let (d, a) = (arch.obs_dim as usize, arch.act_dim as usize);
        if snap.norm.mean.len() != d || snap.norm.std.len() != d {
            return Err(LearnerError::Snapshot(format!(
                "normalisation has {} / {} entries for obs_dim {d}",
                snap.norm.mean.len(),
                snap.norm.std.len()
            )));
        }
        let hidden: Vec<usize> = arch.hidden.iter().map(|&h| h as usize).collect();
        let mut rng = crate::streams::stream(0, crate::streams::SNAPSHOT_TEMPLATE);
        let template = Policy::new(
            d,
            a,
            &hidden,
            arch.activation,
            (arch.log_std_min, arch.log_std_max),
            arch.head,
            &mut rng,
            device,
        );
        let policy = load_module(template, weights, "policy weights")?;
        Ok(Self {
            policy,
            norm: snap.norm.clone(),
            device: device.clone(),
            obs_dim: d,
            act_dim: a,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The policy's head: a `TanhDeterministic` actor has no noise to sample.
    pub fn head(&self) -> mcp_proto::msg::PolicyHead {
        self.policy.head()
    }

    /// Actions for `rows` raw observations (row-major) with standard-normal noise `eps`
    /// (`rows × act_dim`; a row of zeros gives that row's mean action `tanh(μ)`).
    pub fn act(&self, obs: &[f32], eps: &[f32]) -> Vec<f32> {
        let rows = obs.len() / self.obs_dim;
        debug_assert_eq!(eps.len(), rows * self.act_dim);
        let normed: Vec<f32> = obs
            .chunks(self.obs_dim)
            .flat_map(|r| {
                r.iter()
                    .zip(&self.norm.mean)
                    .zip(&self.norm.std)
                    .map(|((x, m), s)| (x - m) / s)
            })
            .collect();
        let s = tensor2(normed, rows, self.obs_dim, &self.device);
        let eps = tensor2(eps.to_vec(), rows, self.act_dim, &self.device);
        to_vec(self.policy.act(s, eps))
    }
}
