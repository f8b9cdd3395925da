//! Weights as bytes and files written atomically: what checkpoints and snapshots are made of.

use crate::error::{LearnerError, Result};
use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A module's weights as burnpack bytes.
pub fn module_bytes<M: Module>(m: &M) -> Result<Vec<u8>> {
    m.clone()
        .into_record()
        .into_bytes()
        .map(|b| b.to_vec())
        .map_err(|e| LearnerError::Snapshot(e.to_string()))
}

/// Load burnpack bytes into a module of the same structure.
pub fn load_module<M: Module>(template: M, bytes: &[u8], what: &str) -> Result<M> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
        .map_err(|e| LearnerError::Snapshot(format!("{what}: {e}")))?;
    template
        .try_load_record(record)
        .map_err(|e| LearnerError::Snapshot(format!("{what}: {e}")))
}

/// Write `bytes` to `path` atomically (temporary file + rename), so a crash mid-write leaves
/// the previous file intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source| LearnerError::Io {
        path: path.display().to_string(),
        source,
    };
    // One temporary name per process, so two runs saving the same shared file cannot
    // interleave their writes; the last rename wins with a whole file either way.
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp).map_err(io)?;
        f.write_all(bytes).map_err(io)?;
        f.sync_all().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)
}

/// An optimizer's state (Adam's moments and step counts) as bytes.
pub fn optim_bytes(o: &ModuleOptimizer) -> Result<Vec<u8>> {
    o.into_bytes()
        .map(|b| b.to_vec())
        .map_err(|e| LearnerError::Snapshot(e.to_string()))
}

/// An optimizer in the state [`optim_bytes`] wrote (the error says what is wrong).
pub fn load_optim(
    o: ModuleOptimizer,
    bytes: &[u8],
) -> std::result::Result<ModuleOptimizer, String> {
    o.from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))
        .map_err(|e| e.to_string())
}

/// Where a ChaCha stream stands: enough to continue it exactly (checkpoints). Serialised as
/// its three fields in order.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    pub word_pos: u128,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos(),
        }
    }

    /// The stream at the recorded position.
    pub fn restore(&self) -> ChaCha8Rng {
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos);
        rng
    }
}
