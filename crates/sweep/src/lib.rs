//! **mcp-sweep** — hyper-parameter sweeps (SPEC §6):
//! - [`spec`]: the sweep file (TOML): fixed fields, a Cartesian grid, coupled groups and
//!   seeds, validated against the trial fields and the learner's config, expanded into
//!   trials;
//! - [`state`]: every trial's state (pending / leased / done / failed after n attempts) and
//!   the leasing rules, replayed from and written to an append-only journal.

pub mod coordinator;
pub mod report;
pub mod spec;
pub mod state;
pub mod worker;

/// SPEC §5: a trial's score is the mean of its last this many evaluations (deterministic,
/// stochastic and mixture alike); the budget layout reads shorter budgets off a curve by the
/// same rule.
pub const SCORE_LAST: usize = 5;

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("sweep spec {file}: {problem}")]
    Spec { file: String, problem: String },
    #[error("journal {file}: {problem}")]
    Journal { file: String, problem: String },
    #[error(transparent)]
    Bus(#[from] mcp_bus::BusError),
    #[error("{0}")]
    Node(String),
    #[error(transparent)]
    Id(#[from] mcp_proto::keys::IdError),
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

pub type Result<T, E = SweepError> = std::result::Result<T, E>;
