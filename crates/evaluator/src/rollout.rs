//! The evaluation protocol of SPEC §5 on an [`EnvPool`]: `episodes` reset seeds, each played
//! twice — with the mean action (deterministic, the score) and with sampled actions
//! (stochastic) — to the task's horizon or, under the authors' rule, to the first success.
//!
//! Nothing depends on the pool's shape (workers × environments): episode `i` resets with seed
//! `seed·1_000_003 + i`, and its stochastic play draws its action noise from a stream of its
//! own, seeded by `(seed, step, i)`, so which environment plays it and beside which others
//! does not change a single action.
//!
//! A snapshot that carries a mixture of iterates (Algorithm 1's output) is evaluated twice on
//! the same episodes: its last iterate, and the mixture, whose episode `i` is played (both
//! ways) by the member that a stream of its own, seeded by `(seed, step, i)`, draws uniformly
//! — so an episode's mixture play is exactly that member's play of it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use mcp_learner::data::normals;
use mcp_learner::snapshot::Actor;
use mcp_proto::keys::Id;
use mcp_proto::msg::{EvalProtocol, EvalResult, MixtureResult, PolicySnapshot, ScoreBy};
use mcp_sim_bridge::EnvPool;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::{EvaluatorError, Result};

/// What one mode (mean or sampled actions) measured over the evaluation's episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct ModeOutcome {
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_length: f64,
    /// Per episode, in episode order (episode `i` reset with seed `seed·1_000_003 + i`).
    pub episode_lengths: Vec<u32>,
    pub episode_success: Vec<bool>,
    pub episode_returns: Vec<f64>,
}

impl ModeOutcome {
    fn new(episodes: usize) -> Self {
        Self {
            episode_lengths: vec![0; episodes],
            episode_success: vec![false; episodes],
            episode_returns: vec![0.0; episodes],
            ..Self::default()
        }
    }

    fn summarise(&mut self) {
        let n = self.episode_lengths.len() as f64;
        self.success_rate = self.episode_success.iter().filter(|&&s| s).count() as f64 / n;
        self.mean_return = self.episode_returns.iter().sum::<f64>() / n;
        self.mean_length = self
            .episode_lengths
            .iter()
            .map(|&l| f64::from(l))
            .sum::<f64>()
            / n;
    }
}

/// What one evaluation measured: the same episodes with the mean action and with sampled
/// actions.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalOutcome {
    pub step: u64,
    pub episodes: u32,
    pub deterministic: ModeOutcome,
    pub stochastic: ModeOutcome,
    pub wall_s: f64,
    /// Python workers restarted (and the evaluation re-run) on the way.
    pub worker_restarts: u32,
    /// The mixture of iterates on the same episodes, when the snapshot has one.
    pub mixture: Option<MixtureOutcome>,
    /// What the task is scored by (success rate, or return for a task without a success
    /// flag), from the environment's id.
    pub score_by: ScoreBy,
}

/// A mixture of iterates evaluated: `picks[k]` episodes were played by member k.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MixtureOutcome {
    pub picks: Vec<u32>,
    /// Per episode, the member that played it.
    pub members_played: Vec<usize>,
    pub deterministic: ModeOutcome,
    pub stochastic: ModeOutcome,
}

impl EvalOutcome {
    /// The wire result of this outcome for `run` (publish and start times left 0).
    pub fn result(
        &self,
        run: &Id,
        protocol: EvalProtocol,
        evaluator: &Id,
        seed: u64,
    ) -> EvalResult {
        let (det, sto) = (&self.deterministic, &self.stochastic);
        EvalResult {
            run_id: run.clone(),
            step: self.step,
            protocol,
            episodes: self.episodes,
            success_rate: det.success_rate,
            mean_return: det.mean_return,
            episode_lengths: det.episode_lengths.clone(),
            stochastic_success_rate: sto.success_rate,
            stochastic_mean_return: sto.mean_return,
            stochastic_episode_lengths: sto.episode_lengths.clone(),
            wall_s: self.wall_s,
            evaluator_id: evaluator.clone(),
            seed,
            snapshot_unix_ms: 0,
            started_unix_ms: 0,
            mixture: self.mixture.as_ref().map(|m| MixtureResult {
                members: m.picks.len() as u32,
                picks: m.picks.clone(),
                success_rate: m.deterministic.success_rate,
                mean_return: m.deterministic.mean_return,
                stochastic_success_rate: m.stochastic.success_rate,
                stochastic_mean_return: m.stochastic.mean_return,
            }),
            score_by: self.score_by,
        }
    }

    /// One line for a log: both modes' success and return (the return first, and no success,
    /// for a task without a success flag).
    pub fn summary_line(&self) -> String {
        let (det, sto) = (&self.deterministic, &self.stochastic);
        let scores = match self.score_by {
            ScoreBy::Success => format!(
                "success {:5.1} % deterministic, {:5.1} % stochastic  return {:8.1} / {:8.1}",
                100.0 * det.success_rate,
                100.0 * sto.success_rate,
                det.mean_return,
                sto.mean_return
            ),
            ScoreBy::Return => format!(
                "return {:8.1} deterministic, {:8.1} stochastic (no success flag)",
                det.mean_return, sto.mean_return
            ),
        };
        format!(
            "step {:>7}: {scores}  ({} episodes each, {:.1} s{})",
            self.step,
            self.episodes,
            self.wall_s,
            if self.worker_restarts > 0 {
                format!(", {} worker restarts", self.worker_restarts)
            } else {
                String::new()
            }
        ) + &self
            .mixture
            .as_ref()
            .map_or(String::new(), |m| match self.score_by {
                ScoreBy::Success => format!(
                    "; mixture of {}: {:5.1} % / {:5.1} %",
                    m.picks.len(),
                    100.0 * m.deterministic.success_rate,
                    100.0 * m.stochastic.success_rate
                ),
                ScoreBy::Return => format!(
                    "; mixture of {}: return {:.1} / {:.1}",
                    m.picks.len(),
                    m.deterministic.mean_return,
                    m.stochastic.mean_return
                ),
            })
    }
}

/// What to evaluate: the protocol (the episode-end rule), how many episodes, the reset seed,
/// and the snapshot's step (which also seeds the action noise).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EvalSpec {
    pub protocol: EvalProtocol,
    pub episodes: u32,
    pub seed: u64,
    pub step: u64,
}

/// The reset seed of episode `i`.
pub fn reset_seed(seed: u64, episode: u32) -> u64 {
    seed.wrapping_mul(1_000_003)
        .wrapping_add(u64::from(episode))
}

/// A stream of episode `i` of the snapshot at `step`, one per `purpose` (8 bytes).
fn episode_stream(seed: u64, step: u64, episode: u32, purpose: &[u8; 8]) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&step.to_le_bytes());
    key[16..20].copy_from_slice(&episode.to_le_bytes());
    key[24..].copy_from_slice(purpose);
    ChaCha8Rng::from_seed(key)
}

/// The action-noise stream of episode `i`'s stochastic play of the snapshot at `step`.
pub fn noise_stream(seed: u64, step: u64, episode: u32) -> ChaCha8Rng {
    episode_stream(seed, step, episode, b"mcp-eval")
}

/// The mixture member that plays episode `i` of the snapshot at `step`: uniform over
/// `members`, from a stream of the episode's own.
pub fn mixture_pick(seed: u64, step: u64, episode: u32, members: usize) -> usize {
    episode_stream(seed, step, episode, b"mcp-mixt").random_range(0..members)
}

/// What an evaluator plays of a snapshot: its last iterate and, when it carries one, its
/// mixture of iterates.
#[derive(Debug)]
pub struct SnapshotPolicy {
    pub last: Actor,
    pub mixture: Vec<Actor>,
    /// The mixture is the last iterate alone (a mixture run's snapshot at step 0): its play
    /// is the last iterate's, episode for episode, so it is copied rather than replayed.
    pub mixture_is_last: bool,
}

impl SnapshotPolicy {
    pub fn from_snapshot(
        snap: &PolicySnapshot,
        device: &mcp_learner::device::Device,
    ) -> Result<Self> {
        let last = Actor::from_snapshot(snap, device)?;
        let mixture = snap
            .mixture
            .iter()
            .map(|w| Actor::from_snapshot_weights(snap, w, device))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let mixture_is_last = snap.mixture.len() == 1 && snap.mixture[0] == snap.weights;
        Ok(Self {
            last,
            mixture,
            mixture_is_last,
        })
    }
}

/// One play of an episode in progress on an environment.
struct Play {
    episode: u32,
    /// The member (of the actors evaluated) that plays it.
    member: usize,
    /// `Some`: sampled actions from this stream; `None`: the mean action.
    noise: Option<ChaCha8Rng>,
    ret: f64,
    len: usize,
    success: bool,
}

/// Runs `spec.episodes` episodes of `actor` on the pool, each with the mean action and with
/// sampled actions, under `spec.protocol`'s episode-end rule. A deterministic policy's
/// sampled play is its mean-action play, so it plays each episode once and reports it as
/// both.
pub fn evaluate(
    pool: &mut EnvPool,
    actor: &Actor,
    spec: EvalSpec,
    abort: &AtomicBool,
) -> Result<EvalOutcome> {
    evaluate_members(pool, std::slice::from_ref(actor), |_| 0, spec, abort)
}

/// [`evaluate`] with episode `i` played by `members[pick(i)]` (all members share one
/// architecture; a step runs each member in use once, on the whole batch).
pub fn evaluate_members(
    pool: &mut EnvPool,
    members: &[Actor],
    pick: impl Fn(u32) -> usize,
    spec: EvalSpec,
    abort: &AtomicBool,
) -> Result<EvalOutcome> {
    let Some(actor) = members.first() else {
        return Err(EvaluatorError::Mismatch("no policy to evaluate".into()));
    };
    let EvalSpec {
        protocol,
        episodes,
        seed,
        step,
    } = spec;
    let t0 = Instant::now();
    let info = pool.info().clone();
    if info.obs_dim != actor.obs_dim() || info.act_dim != actor.act_dim() {
        return Err(EvaluatorError::Mismatch(format!(
            "policy is {}→{} but {} is {}→{}",
            actor.obs_dim(),
            actor.act_dim(),
            info.env_id,
            info.obs_dim,
            info.act_dim
        )));
    }
    if episodes == 0 {
        return Err(EvaluatorError::Mismatch("zero episodes requested".into()));
    }
    let n = pool.num_envs();
    let (d, a) = (info.obs_dim, info.act_dim);
    let mut modes = [
        ModeOutcome::new(episodes as usize),
        ModeOutcome::new(episodes as usize),
    ];
    // Plays j = 0..2E: episode j / 2, mean action when j is even, sampled when odd (j = 0..E,
    // all mean actions, for a deterministic policy).
    let once = actor.head().is_deterministic();
    let per_episode = if once { 1 } else { 2 };
    let plays = per_episode * episodes;
    let mut next = 0u32;
    let mut done = 0u32;
    let mut obs = vec![0f32; n * d];
    let mut playing: Vec<Option<Play>> = (0..n).map(|_| None).collect();
    let start = |env: usize,
                 next: &mut u32,
                 obs: &mut Vec<f32>,
                 playing: &mut Vec<Option<Play>>,
                 pool: &mut EnvPool|
     -> Result<()> {
        playing[env] = None;
        if *next >= plays {
            return Ok(());
        }
        let (episode, sampled) = (*next / per_episode, per_episode == 2 && *next % 2 == 1);
        let o = pool.reset_envs(&[env], &[reset_seed(seed, episode)])?;
        obs[env * d..(env + 1) * d].copy_from_slice(&o);
        playing[env] = Some(Play {
            episode,
            member: pick(episode),
            noise: sampled.then(|| noise_stream(seed, step, episode)),
            ret: 0.0,
            len: 0,
            success: false,
        });
        *next += 1;
        Ok(())
    };
    for env in 0..n {
        start(env, &mut next, &mut obs, &mut playing, pool)?;
    }
    let mut eps = vec![0f32; n * a];
    while done < plays {
        if abort.load(Ordering::Relaxed) {
            return Err(EvaluatorError::Aborted);
        }
        let active: Vec<usize> = (0..n).filter(|&e| playing[e].is_some()).collect();
        for e in 0..n {
            let row = &mut eps[e * a..(e + 1) * a];
            match playing[e].as_mut().and_then(|p| p.noise.as_mut()) {
                Some(rng) => row.copy_from_slice(&normals(a, rng)),
                None => row.fill(0.0),
            }
        }
        let mut actions = Vec::new();
        for (k, member) in members.iter().enumerate() {
            let rows: Vec<usize> = active
                .iter()
                .copied()
                .filter(|&e| playing[e].as_ref().is_some_and(|p| p.member == k))
                .collect();
            if rows.is_empty() {
                continue;
            }
            let acted = member.act(&obs, &eps);
            if actions.is_empty() {
                actions = acted;
            } else {
                for e in rows {
                    actions[e * a..(e + 1) * a].copy_from_slice(&acted[e * a..(e + 1) * a]);
                }
            }
        }
        // Some env is always playing while plays are left, so some member acted.
        debug_assert_eq!(actions.len(), n * a);
        let batch = pool.step(&actions, Some(&active))?;
        for &e in &active {
            obs[e * d..(e + 1) * d].copy_from_slice(&batch.obs[e * d..(e + 1) * d]);
            let Some(p) = playing[e].as_mut() else {
                continue;
            };
            p.ret += batch.reward[e];
            p.len += 1;
            p.success |= batch.success[e];
            let end = batch.terminated[e]
                || batch.truncated[e]
                || p.len >= info.horizon
                || (protocol.stop_at_success() && p.success);
            if end {
                let m = &mut modes[usize::from(p.noise.is_some())];
                let i = p.episode as usize;
                m.episode_lengths[i] = p.len as u32;
                m.episode_success[i] = p.success;
                m.episode_returns[i] = p.ret;
                done += 1;
                start(e, &mut next, &mut obs, &mut playing, pool)?;
            }
        }
    }
    let [mut deterministic, mut stochastic] = modes;
    deterministic.summarise();
    if once {
        stochastic = deterministic.clone();
    } else {
        stochastic.summarise();
    }
    Ok(EvalOutcome {
        step,
        episodes,
        deterministic,
        stochastic,
        wall_s: t0.elapsed().as_secs_f64(),
        worker_restarts: 0,
        mixture: None,
        score_by: mcp_sim_bridge::tasks::score_by(&pool.info().env_id),
    })
}

/// [`evaluate`], restarting crashed or hung Python workers and re-running the evaluation
/// (all its episodes, so the result is the one an undisturbed run gives) up to
/// `max_restarts` times.
pub fn evaluate_resilient(
    pool: &mut EnvPool,
    actor: &Actor,
    spec: EvalSpec,
    max_restarts: u32,
    abort: &AtomicBool,
) -> Result<EvalOutcome> {
    resilient(pool, spec, max_restarts, |p| {
        evaluate(p, actor, spec, abort)
    })
}

/// A snapshot's evaluation: its last iterate, then (when it has one) its mixture of iterates
/// on the same episodes, each resilient to worker crashes.
pub fn evaluate_snapshot(
    pool: &mut EnvPool,
    policy: &SnapshotPolicy,
    spec: EvalSpec,
    max_restarts: u32,
    abort: &AtomicBool,
) -> Result<EvalOutcome> {
    let mut out = evaluate_resilient(pool, &policy.last, spec, max_restarts, abort)?;
    let k = policy.mixture.len();
    if policy.mixture_is_last {
        out.mixture = Some(MixtureOutcome {
            picks: vec![spec.episodes],
            members_played: vec![0; spec.episodes as usize],
            deterministic: out.deterministic.clone(),
            stochastic: out.stochastic.clone(),
        });
    } else if k > 0 {
        let pick = |i: u32| mixture_pick(spec.seed, spec.step, i, k);
        let m = resilient(pool, spec, max_restarts, |p| {
            evaluate_members(p, &policy.mixture, pick, spec, abort)
        })?;
        let members_played: Vec<usize> = (0..spec.episodes).map(pick).collect();
        let mut picks = vec![0u32; k];
        for &j in &members_played {
            picks[j] += 1;
        }
        out.wall_s += m.wall_s;
        out.worker_restarts += m.worker_restarts;
        out.mixture = Some(MixtureOutcome {
            picks,
            members_played,
            deterministic: m.deterministic,
            stochastic: m.stochastic,
        });
    }
    Ok(out)
}

/// Run `f`, restarting crashed or hung workers and re-running it up to `max_restarts` times.
fn resilient(
    pool: &mut EnvPool,
    spec: EvalSpec,
    max_restarts: u32,
    mut f: impl FnMut(&mut EnvPool) -> Result<EvalOutcome>,
) -> Result<EvalOutcome> {
    let mut restarts = 0;
    loop {
        match f(pool) {
            Ok(mut out) => {
                out.worker_restarts = restarts;
                return Ok(out);
            }
            Err(EvaluatorError::Bridge(e)) if e.needs_restart() && restarts < max_restarts => {
                restarts += 1;
                tracing::warn!(
                    step = spec.step,
                    restarts,
                    "sim worker failed ({e}); restarting it and re-running the evaluation"
                );
                pool.restart_broken()?;
            }
            Err(e) => return Err(e),
        }
    }
}
