//! A generator run on disk: `state.bin` (everything but the buffer) and one
//! `replay-NNNNN.bin` per checkpoint with the transitions added since the one before. A chunk
//! is written before the state that lists it, and the state atomically, so a run killed at
//! any moment resumes from its last whole checkpoint (a chunk the state does not list is
//! overwritten by the next save).

use std::path::{Path, PathBuf};

use mcp_learner::Replay;
pub use mcp_learner::io::RngState;
use serde::{Deserialize, Serialize};

use crate::generator::EpisodeEnd;
use crate::{GenError, Result};

/// Bumped whenever the layout changes.
pub const VERSION: u32 = 1;

const STATE: &str = "state.bin";

/// An episode still running at a checkpoint: enough to replay it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Running {
    pub id: u64,
    /// Its reset seed.
    pub seed: u64,
    /// Its transitions' rows in the buffer, in time order.
    pub rows: Vec<u64>,
    pub ret: f64,
    pub success: bool,
}

/// Everything of a run but its buffer.
#[derive(Debug, Serialize, Deserialize)]
pub struct State {
    pub version: u32,
    pub task: String,
    pub seed: u64,
    /// The run's `GenConfig` as TOML: a resumed run must have the same.
    pub config: String,
    pub env_steps: u64,
    pub next_episode: u64,
    pub updates_due: f64,
    pub seconds: f64,
    pub act_rng: RngState,
    /// [`mcp_learner::Sac::to_bytes`].
    pub sac: Vec<u8>,
    /// The buffer's chunks, as row ranges `[from, to)`.
    pub chunks: Vec<(u64, u64)>,
    /// Per environment, its unfinished episode.
    pub running: Vec<Option<Running>>,
    pub finished: Vec<EpisodeEnd>,
}

/// Transitions `[from, to)` with the generator's columns beside the replay's.
#[derive(Debug, Serialize, Deserialize)]
pub struct Chunk {
    pub replay: Replay,
    pub timeout: Vec<bool>,
    pub success: Vec<bool>,
    pub episode: Vec<u64>,
}

fn err(path: &Path, problem: impl std::fmt::Display) -> GenError {
    GenError::Checkpoint {
        path: path.display().to_string(),
        problem: problem.to_string(),
    }
}

fn chunk_path(dir: &Path, k: usize) -> PathBuf {
    dir.join(format!("replay-{k:05}.bin"))
}

fn write<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let bytes = bincode::serde::encode_to_vec(value, bincode::config::standard())
        .map_err(|e| err(path, e))?;
    mcp_learner::io::write_atomic(path, &bytes)?;
    Ok(())
}

fn read<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).map_err(|source| GenError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let (value, _) = bincode::serde::decode_from_slice(&bytes, bincode::config::standard())
        .map_err(|e| {
            err(
                path,
                format!("unreadable ({e}); delete the directory to start over"),
            )
        })?;
    Ok(value)
}

pub fn save_chunk(dir: &Path, k: usize, chunk: &Chunk) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| GenError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    write(&chunk_path(dir, k), chunk)
}

/// Chunk `k`, which must hold rows `[from, to)`.
pub fn load_chunk(dir: &Path, k: usize, from: u64, to: u64) -> Result<Chunk> {
    let path = chunk_path(dir, k);
    let c: Chunk = read(&path)?;
    let n = (to - from) as usize;
    if c.replay.reward.len() != n || c.timeout.len() != n || c.episode.len() != n {
        return Err(err(
            &path,
            format!(
                "holds {} transitions; the state lists {n}",
                c.replay.reward.len()
            ),
        ));
    }
    Ok(c)
}

pub fn save_state(dir: &Path, state: &State) -> Result<()> {
    write(&dir.join(STATE), state)
}

/// The saved state, or `None` when `dir` holds none.
pub fn load_state(dir: &Path) -> Result<Option<State>> {
    let path = dir.join(STATE);
    if !path.exists() {
        return Ok(None);
    }
    let s: State = read(&path)?;
    if s.version != VERSION {
        return Err(err(
            &path,
            format!("layout version {}, this build reads {VERSION}", s.version),
        ));
    }
    Ok(Some(s))
}
