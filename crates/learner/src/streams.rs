//! The run's random streams. Every consumer of randomness draws from a ChaCha8 stream of its
//! own, keyed by the run's seed and an id from this table, so that a draw added in one place
//! never shifts another's and a resumed run can restore each stream's position. (burn's
//! transformer initialisers and dropout are the exception: they draw from burn's process-wide
//! generator, which PT and DPPO seed with the run's seed.)

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// MCP's loop: batches, model rollouts, noise (step 3).
pub const MCP_LOOP: u64 = 0;
/// Step 1, the reward MLE (MCP's r̂ and MR's reward ensemble alike).
pub const REWARD_MLE: u64 = 1;
/// Step 2, the dynamics MLE.
pub const DYNAMICS_MLE: u64 = 2;
/// MCP's policy, critic and model-copy initialisation.
pub const MCP_INIT: u64 = 3;
/// `conservative_gap`'s probe batch (diagnostics; the loop's stream is left untouched).
pub const CONSERVATIVE_PROBE: u64 = 7;
/// `probe_policy`'s probe batch (diagnostics).
pub const POLICY_PROBE: u64 = 8;
/// IQL's (and BC's, IPL's) Q, V, π initialisation.
pub const IQL_INIT: u64 = 10;
/// IQL's loop: batches and IPL's windows.
pub const IQL_LOOP: u64 = 11;
/// PT's holdout split and batch order.
pub const PT: u64 = 12;
/// DPPO's predictor: holdout split, batch order, smoothness pairs.
pub const DPPO_PREDICTOR: u64 = 13;
/// DPPO's policy initialisation.
pub const DPPO_INIT: u64 = 14;
/// DPPO's loop: the scored windows of each step.
pub const DPPO_LOOP: u64 = 15;
/// APPO's Q, V, π initialisation.
pub const APPO_INIT: u64 = 16;
/// APPO's loop: transition batches and preference pairs.
pub const APPO_LOOP: u64 = 17;
/// SAC's (the data generator's) π, Q and α initialisation.
pub const SAC_INIT: u64 = 18;
/// SAC's updates: batches and the noise of a' and ã.
pub const SAC_UPDATES: u64 = 19;
/// The SAC generator's actions: the random warm-up and π's exploration noise.
pub const SAC_ACT: u64 = 20;
/// Templates whose weights a checkpoint's record overwrites (seed 0).
pub const CHECKPOINT_TEMPLATE: u64 = 98;
/// The policy template a snapshot's weights are loaded into (seed 0).
pub const SNAPSHOT_TEMPLATE: u64 = 99;

/// Stream `id` of `seed`.
pub fn stream(seed: u64, id: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(id);
    rng
}
