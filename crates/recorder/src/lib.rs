//! **mcp-recorder** — the bus's memory and its live views:
//! - [`record`]: the recorder node (`mcp recorder`): per-run metrics and evaluations on disk
//!   as they arrive, learning-curve PNGs;
//! - [`watch`]: `mcp watch`, a live table of runs (or JSON lines);
//! - [`view`]: what is known about a run (shared by both);
//! - [`plot`]: the PNG learning curves.

pub mod plot;
pub mod record;
pub mod view;
pub mod watch;

use std::path::PathBuf;

pub use mcp_bus::samples::{eval_result as decode_eval, metrics as decode_metrics};

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error(transparent)]
    Bus(#[from] mcp_bus::BusError),
    #[error(transparent)]
    Proto(#[from] mcp_proto::ProtoError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("drawing a plot: {0}")]
    Plot(String),
}

pub type Result<T, E = RecorderError> = std::result::Result<T, E>;
