use thiserror::Error;

/// Everything the learner library can fail with.
#[derive(Debug, Error)]
pub enum LearnerError {
    #[error("invalid learner config: {0}")]
    Config(String),
    /// The compute device cannot be used (not built in, unknown, or not on this machine).
    #[error("{0}")]
    Device(String),
    /// The learner's thread pool cannot be started.
    #[error("cannot start the learner's threads: {0}")]
    Threads(String),
    #[error("dataset cannot be used for training: {0}")]
    Data(String),
    /// Training produced NaN or ±inf; the last good checkpoint is untouched.
    #[error("training diverged at step {step}: loss `{loss}` = {value}")]
    NonFinite {
        step: u64,
        loss: &'static str,
        value: f64,
    },
    #[error("checkpoint {path}: {problem}")]
    Checkpoint { path: String, problem: String },
    #[error("policy snapshot: {0}")]
    Snapshot(String),
    #[error("i/o on {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

pub type Result<T, E = LearnerError> = std::result::Result<T, E>;

/// `Ok(v)` when `v` is finite, else the `NonFinite` error naming the loss.
pub fn finite(step: u64, loss: &'static str, value: f64) -> Result<f64> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(LearnerError::NonFinite { step, loss, value })
    }
}
