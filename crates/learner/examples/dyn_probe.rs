//! Per-dimension holdout error of the dynamics MLE on a real dataset (diagnostics).
//!   cargo run --release -p mcp-learner --example dyn_probe -- DATA.npz PREFS.npz EPOCHS
#![allow(clippy::unwrap_used)]
use burn::module::Module;
use burn::tensor::{Tensor, TensorData};
use mcp_learner::data::TrainData;
use mcp_learner::nets::to_vec;
use rand::SeedableRng;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let ds = mcp_dataset::Dataset::load(&args[1]).unwrap();
    let prefs = mcp_dataset::Preferences::load(&args[2], &ds).unwrap();
    let data = TrainData::new(&ds, &prefs).unwrap();
    let mut cfg = mcp_learner::LearnerConfig::default().dynamics;
    cfg.max_epochs = args[3].parse().unwrap();
    cfg.patience = 100;
    if let Some(lr) = args.get(4) {
        cfg.lr = lr.parse().unwrap();
    }
    let dev = mcp_learner::device::training_device();
    let (m, rep) = mcp_learner::dynamics_mle::dynamics_mle(
        &cfg,
        &data,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
        &dev,
        &mut mcp_learner::progress::Quiet,
    )
    .unwrap();
    println!("{:?}", rep.holdout_mse);
    let m = m.valid();
    let idx: Vec<usize> = (0..4000).map(|i| i * 25).collect();
    let inner = dev.inner();
    let x = Tensor::<2>::from_data(
        TensorData::new(data.gather_sa(&idx), [idx.len(), data.sa_dim()]),
        &inner,
    );
    let y = Tensor::<2>::from_data(
        TensorData::new(data.gather_delta_target(&idx), [idx.len(), data.dyn_dim()]),
        &inner,
    );
    let (mean, logvar) = m.forward(x.unsqueeze_dim(0));
    let per_dim = to_vec(
        (mean
            .slice([0..1, 0..idx.len(), 0..data.dyn_dim()])
            .reshape([idx.len(), data.dyn_dim()])
            - y)
            .powi_scalar(2)
            .mean_dim(0),
    );
    let rel: Vec<f32> = per_dim
        .iter()
        .zip(&data.dyn_dims)
        .map(|(v, &j)| v / (data.delta_var[j] / (data.delta_std[j] * data.delta_std[j])).max(1e-12))
        .collect();
    println!(
        "per-dim mse / var(Δ) (elite 0): {:?}",
        rel.iter()
            .map(|v| (v * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>()
    );
    let lv = to_vec(logvar.mean_dim(1).slice([0..1, 0..1, 0..data.dyn_dim()]));
    println!(
        "mean logvar (elite 0): {:?}",
        lv.iter()
            .map(|v| (v * 10.0).round() / 10.0)
            .collect::<Vec<_>>()
    );
}
