//! Rust side of the sim-bridge: Meta-World/MuJoCo environments stepped in Python worker
//! processes.
//!
//! The policy stays in Rust. Each [`SimWorker`] is one `python -m mcp_sim.worker` process that
//! holds K environments of one task; one batched `step` is one round trip of a frame over its
//! stdin/stdout (see `PROTOCOL.md`). An [`EnvPool`] drives several workers at once, sending
//! every worker its actions before reading any reply, so the workers simulate in parallel.
//!
//! Failures are typed ([`BridgeError`]): unknown task (with the valid names), Python or a
//! package missing (with the setup command), a worker that dies or hangs (detected with a
//! timeout; [`SimWorker::restart`] replaces it), malformed frames. Workers are killed and
//! reaped on drop; they also exit when their stdin closes or their parent dies.

pub mod config;
pub mod frame;
mod pool;
pub mod tasks;
mod worker;

use std::path::PathBuf;
use std::time::Duration;

pub use config::BridgeConfig;
pub use pool::EnvPool;
pub use worker::{EnvInfo, SimWorker, StepBatch};

/// Where `deploy/setup.sh` puts things; used in error hints.
pub const SETUP_HINT: &str = "run `deploy/setup.sh` from the repository root to create .venv";

/// Everything that can go wrong talking to a worker.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("no Python interpreter found (tried: {}); {SETUP_HINT}, or set MCP_PYTHON", tried.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    PythonNotFound { tried: Vec<PathBuf> },
    #[error("cannot start {}: {source}; {SETUP_HINT}", python.display())]
    Spawn {
        python: PathBuf,
        source: std::io::Error,
    },
    #[error("the Python package `{package}` is missing: {detail}; {SETUP_HINT}")]
    PackageMissing { package: String, detail: String },
    #[error("worker speaks protocol {found}, this build speaks {expected}")]
    ProtocolMismatch { found: u64, expected: u64 },
    #[error("unknown task `{name}`; valid Meta-World tasks: {}", valid.join(", "))]
    UnknownTask { name: String, valid: Vec<String> },
    #[error("worker rejected `{op}`: {message}")]
    Rejected { op: String, message: String },
    #[error("`{op}` on an environment whose episode has ended: {message}")]
    EpisodeOver { op: String, message: String },
    #[error("simulator error in `{op}`: {message}")]
    Env { op: String, message: String },
    #[error(
        "worker {pid} did not answer `{op}` within {after:?} (hung); it was killed, restart it"
    )]
    Timeout {
        op: String,
        after: Duration,
        pid: u32,
    },
    #[error("worker {pid} died ({status}) during `{op}`; last stderr:\n{stderr_tail}")]
    WorkerDied {
        pid: u32,
        op: String,
        status: String,
        stderr_tail: String,
    },
    #[error("malformed frame from worker {pid}: {detail}")]
    MalformedFrame { pid: u32, detail: String },
    #[error("worker {pid} failed earlier and must be restarted")]
    Broken { pid: u32 },
    #[error("bad call: {0}")]
    Usage(String),
}

impl BridgeError {
    /// Whether the worker process is gone or unusable, so that a restart is the remedy.
    pub fn needs_restart(&self) -> bool {
        matches!(
            self,
            BridgeError::Timeout { .. }
                | BridgeError::WorkerDied { .. }
                | BridgeError::MalformedFrame { .. }
                | BridgeError::Broken { .. }
        )
    }
}

pub type Result<T, E = BridgeError> = std::result::Result<T, E>;
