//! The learner's CPU threads.
//!
//! burn-flex (with its `rayon` feature) spreads a large matmul over rayon's pool (gemm splits
//! the output into tiles) and a batched ensemble matmul over its members. The gradient steps
//! run *inside* that pool ([`in_pool`]): the thread that builds the graph is then one of the
//! pool's workers and takes its share of every parallel op, rather than waiting beside the
//! workers on a machine with as many cores as workers.
//!
//! Threads: `RAYON_NUM_THREADS` when set (a sweep worker sets it per trial), else one per
//! core. The results do not depend on it: no kernel splits an inner (summed) dimension across
//! threads, so 1 and 2 threads give byte-identical snapshots (`tests/identity.rs`).

use crate::error::{LearnerError, Result};

/// Runs `f` on a worker of a fresh rayon pool (`RAYON_NUM_THREADS` threads, else one per
/// core); burn's parallel ops inside `f` use that pool.
pub fn in_pool<R: Send>(f: impl FnOnce() -> R + Send) -> Result<R> {
    in_pool_of(None, f)
}

/// [`in_pool`] with `threads` workers (`None`: rayon's default).
pub fn in_pool_of<R: Send>(threads: Option<usize>, f: impl FnOnce() -> R + Send) -> Result<R> {
    let mut builder = rayon::ThreadPoolBuilder::new().thread_name(|i| format!("learner-{i}"));
    if let Some(n) = threads {
        builder = builder.num_threads(n);
    }
    let pool = builder
        .build()
        .map_err(|e| LearnerError::Threads(e.to_string()))?;
    Ok(pool.install(f))
}
