//! Model rollouts shared by steps 3(a) and 3(b): one transition under the dynamics ensemble
//! with a random elite per row, and the ensemble-mean reward of (s, a) rows.

use crate::data::{TrainData, normal_tensor, permutation};
use crate::dynamics_model::Dynamics;
use crate::nets::{Policy, RewardEnsemble, int_tensor, tensor2};
use burn::tensor::{Device, Int, Tensor};
use rand_chacha::ChaCha8Rng;

/// The trainable or frozen pair (r, P) that rollouts run under.
#[derive(burn::module::Module, Debug)]
pub struct Models {
    pub reward: RewardEnsemble,
    pub dynamics: Dynamics,
}

/// Which elite each row of a batch uses. Rows are shuffled and dealt to the E elites in equal
/// groups of G = ⌈B/E⌉ (the last group padded), so one batched matmul evaluates each row under
/// its own member only: a random elite per row, stratified so every elite gets B/E rows.
#[derive(Debug, Clone)]
pub struct EliteAssignment {
    members: usize,
    group: usize,
    /// `[E·G]`: the row each grouped slot reads.
    gather: Tensor<1, Int>,
    /// `[B]`: the slot holding each row's result.
    scatter: Tensor<1, Int>,
}

impl EliteAssignment {
    pub fn random(rows: usize, members: usize, rng: &mut ChaCha8Rng, device: &Device) -> Self {
        let group = rows.div_ceil(members);
        let perm = permutation(rows, rng);
        let mut gather = Vec::with_capacity(members * group);
        let mut scatter = vec![0usize; rows];
        for slot in 0..members * group {
            let row = perm[slot % rows];
            if slot < rows {
                scatter[row] = slot;
            }
            gather.push(row);
        }
        Self {
            members,
            group,
            gather: int_tensor(&gather, device),
            scatter: int_tensor(&scatter, device),
        }
    }
}

/// Δs standardisation as tensors: s̃' = s̃ + μΔ + (σΔ·d)·Π.
#[derive(Debug, Clone)]
pub struct DeltaScale {
    mean: Tensor<2>,
    std: Tensor<2>,
    /// One-hot `Π [k, D]` placing the k modelled dims (static dims keep their mean change).
    place: Tensor<2>,
}

impl DeltaScale {
    pub fn new(data: &TrainData, device: &Device) -> Self {
        let (d, k) = (data.obs_dim, data.dyn_dim());
        let mut place = vec![0f32; k * d];
        for (row, &j) in data.dyn_dims.iter().enumerate() {
            place[row * d + j] = 1.0;
        }
        let std: Vec<f32> = data.dyn_dims.iter().map(|&j| data.delta_std[j]).collect();
        Self {
            mean: tensor2(data.delta_mean.clone(), 1, d, device),
            std: tensor2(std, 1, k, device),
            place: tensor2(place, k, d, device),
        }
    }
}

/// s' ~ P(·|s, a) under each row's elite: reparameterised with `noise` (`[E·G, D]` standard
/// normals), or the elite's mean when `noise` is `None`.
pub fn model_step(
    p: &Dynamics,
    scale: &DeltaScale,
    s: Tensor<2>,
    a: Tensor<2>,
    assign: &EliteAssignment,
    noise: Option<Tensor<2>>,
) -> Tensor<2> {
    let b = s.dims()[0];
    let d = p.obs_dim();
    let sa = Tensor::cat(vec![s.clone(), a], 1);
    let in_dim = sa.dims()[1];
    let (e, g) = (assign.members, assign.group);
    let grouped = sa.select(0, assign.gather.clone()).reshape([e, g, in_dim]);
    let (mean, logvar) = p.forward(grouped);
    let delta = match noise {
        Some(eps) => mean + logvar.mul_scalar(0.5).exp() * eps.reshape([e, g, d]),
        None => mean,
    };
    let delta = delta.reshape([e * g, d]).select(0, assign.scatter.clone());
    debug_assert_eq!(delta.dims(), [b, d]);
    s + scale.mean.clone() + (scale.std.clone() * delta).matmul(scale.place.clone())
}

/// Standard-normal noise for one model step.
pub fn step_noise(
    assign: &EliteAssignment,
    d: usize,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Tensor<2> {
    let rows = assign.members * assign.group;
    normal_tensor(rows, d, rng, device)
}

/// Ensemble-mean r(s, a) of rows → `[B]`.
pub fn reward_of(r: &RewardEnsemble, s: Tensor<2>, a: Tensor<2>) -> Tensor<1> {
    r.mean_reward(Tensor::cat(vec![s, a], 1))
}

/// Σ_{k<l} r(s_k, a_k) along an l-step rollout from `s0` under `p`, with a_k ~ π(·|s_k)
/// reparameterised (a_0 = `a0` when given) and s_{k+1} ~ P(·|s_k, a_k) under a random elite
/// per row. The rewards of all l steps are evaluated in one batched pass at the end.
#[allow(clippy::too_many_arguments)]
pub fn rollout_return(
    policy: &Policy,
    r: &RewardEnsemble,
    p: &Dynamics,
    scale: &DeltaScale,
    s0: Tensor<2>,
    a0: Option<Tensor<2>>,
    l: usize,
    rng: &mut ChaCha8Rng,
) -> Tensor<1> {
    let [b, _] = s0.dims();
    let a_dim = policy.act_dim();
    let dev = s0.device();
    let (mut states, mut actions) = (Vec::with_capacity(l), Vec::with_capacity(l));
    let mut s = s0;
    let mut given = a0;
    for k in 0..l {
        let act = match given.take() {
            Some(a) => a,
            None => {
                policy
                    .sample(s.clone(), normal_tensor(b, a_dim, rng, &dev))
                    .action
            }
        };
        states.push(s.clone());
        actions.push(act.clone());
        if k + 1 < l {
            let assign = EliteAssignment::random(b, p.members(), rng, &dev);
            let noise = step_noise(&assign, p.obs_dim(), rng, &dev);
            s = model_step(p, scale, s, act, &assign, Some(noise));
        }
    }
    reward_of(r, Tensor::cat(states, 0), Tensor::cat(actions, 0))
        .reshape([l, b])
        .sum_dim(0)
        .reshape([b])
}
