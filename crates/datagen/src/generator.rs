//! The online loop: reset the idle environments, act, step them all, record, learn, check
//! the stop rule, checkpoint.

use std::path::{Path, PathBuf};
use std::time::Instant;

use mcp_dataset::Dataset;
use mcp_learner::streams::{self, stream};
use mcp_learner::{Replay, Sac};
use mcp_sim_bridge::{BridgeConfig, EnvInfo, EnvPool};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, Chunk, Running, State};
use crate::{GenConfig, GenError, Result, Target};

/// The reset seed of generated episode `episode`: in [2³¹, 2³²), so it never coincides with
/// an evaluation episode's (the evaluator's seeds are small), and a valid seed for both
/// Meta-World and gymnasium.
pub fn episode_seed(seed: u64, episode: u64) -> u64 {
    (1 << 31) | (seed.wrapping_mul(1_000_003).wrapping_add(episode) & 0x7FFF_FFFF)
}

/// A finished episode, for the stop rule and the summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEnd {
    pub id: u64,
    pub len: u64,
    pub ret: f64,
    pub success: bool,
    /// The run's environment steps when it ended.
    pub at_env_step: u64,
}

/// Why a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The stop rule's target was met.
    Target,
    /// `max_env_steps` came first.
    MaxEnvSteps,
    /// Stopped as if killed (`kill_after`), without saving: only tests use this.
    Killed,
}

/// Where a run stands, for progress reports.
#[derive(Clone, Debug, PartialEq)]
pub struct Status {
    pub env_steps: u64,
    pub max_env_steps: u64,
    pub episodes: u64,
    /// Success rate and mean return of the last `stop.window` finished episodes.
    pub rolling_success: Option<f64>,
    pub rolling_return: Option<f64>,
    pub updates: u64,
    pub alpha: f64,
    /// Environment steps per second of this process.
    pub steps_per_s: f64,
}

/// What a finished run produced.
#[derive(Clone, Debug, Serialize)]
pub struct Outcome {
    pub reason: StopReason,
    pub env_steps: u64,
    pub episodes: u64,
    pub transitions: u64,
    pub rolling_success: Option<f64>,
    pub rolling_return: Option<f64>,
    /// Wall-clock seconds over every process of the run (a resumed run adds its own).
    pub seconds: f64,
    pub dataset_success: Option<f64>,
}

/// One environment: its unfinished episode, if any, and its current observation.
#[derive(Debug, Clone, Default)]
struct Slot {
    running: Option<Running>,
    obs: Vec<f32>,
}

/// A SAC data-generation run between pool steps.
pub struct Generator {
    pub cfg: GenConfig,
    task: String,
    seed: u64,
    target: Target,
    pool: EnvPool,
    sac: Sac,
    act_rng: ChaCha8Rng,
    replay: Replay,
    /// Per transition, beside the replay: time-limit end, success flag, episode id.
    timeout: Vec<bool>,
    success: Vec<bool>,
    episode: Vec<u64>,
    slots: Vec<Slot>,
    finished: Vec<EpisodeEnd>,
    env_steps: u64,
    next_episode: u64,
    updates_due: f64,
    /// Transitions already in checkpoint chunks, and the chunks' ranges.
    chunks: Vec<(u64, u64)>,
    seconds_before: f64,
    started: Instant,
    steps_at_start: u64,
    ckpt_dir: PathBuf,
}

impl std::fmt::Debug for Generator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Generator")
            .field("task", &self.task)
            .field("env_steps", &self.env_steps)
            .finish_non_exhaustive()
    }
}

impl Generator {
    /// A fresh run, or the one saved in `ckpt_dir` when it holds a checkpoint (whose task,
    /// seed and config must be this run's).
    pub fn start(
        bridge: &BridgeConfig,
        task: &str,
        seed: u64,
        cfg: GenConfig,
        ckpt_dir: &Path,
    ) -> Result<Self> {
        cfg.validate()?;
        let pool = EnvPool::spawn(bridge, task, cfg.workers, cfg.envs_per_worker)?;
        let info = pool.info().clone();
        let target = cfg.stop.target(&info.kind)?;
        let device = mcp_learner::device::training_device();
        let sac = Sac::new(cfg.sac.clone(), info.obs_dim, info.act_dim, seed, device)?;
        let n = pool.num_envs();
        let mut g = Self {
            task: task.to_string(),
            seed,
            target,
            sac,
            act_rng: stream(seed, streams::SAC_ACT),
            replay: Replay::new(info.obs_dim, info.act_dim),
            timeout: Vec::new(),
            success: Vec::new(),
            episode: Vec::new(),
            slots: vec![Slot::default(); n],
            finished: Vec::new(),
            env_steps: 0,
            next_episode: 0,
            updates_due: 0.0,
            chunks: Vec::new(),
            seconds_before: 0.0,
            started: Instant::now(),
            steps_at_start: 0,
            ckpt_dir: ckpt_dir.to_owned(),
            pool,
            cfg,
        };
        if let Some(state) = checkpoint::load_state(ckpt_dir)? {
            g.restore(state)?;
        }
        Ok(g)
    }

    pub fn info(&self) -> &EnvInfo {
        self.pool.info()
    }

    /// Whether the task has a success flag (Meta-World).
    fn has_success(&self) -> bool {
        self.pool.info().kind == "metaworld"
    }

    pub fn target(&self) -> Target {
        self.target
    }

    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    pub fn status(&self) -> Status {
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        Status {
            env_steps: self.env_steps,
            max_env_steps: self.cfg.max_env_steps,
            episodes: self.finished.len() as u64,
            // Tasks without a success flag have no success rate (not a rate of 0).
            rolling_success: self
                .has_success()
                .then(|| self.rolling(|e| f64::from(u8::from(e.success))))
                .flatten(),
            rolling_return: self.rolling(|e| e.ret),
            updates: self.sac.updates(),
            alpha: self.sac.alpha(),
            steps_per_s: (self.env_steps - self.steps_at_start) as f64 / secs,
        }
    }

    /// Mean of `f` over the last `stop.window` finished episodes, once there are that many.
    fn rolling(&self, f: impl Fn(&EpisodeEnd) -> f64) -> Option<f64> {
        let w = self.cfg.stop.window;
        (self.finished.len() >= w).then(|| {
            self.finished[self.finished.len() - w..]
                .iter()
                .map(f)
                .sum::<f64>()
                / w as f64
        })
    }

    fn stop_reason(&self) -> Option<StopReason> {
        let met = match self.target {
            Target::Success(s) => self
                .rolling(|e| f64::from(u8::from(e.success)))
                .is_some_and(|r| r >= s),
            Target::Return(r) => self.rolling(|e| e.ret).is_some_and(|m| m >= r),
            Target::None => false,
        };
        if met {
            Some(StopReason::Target)
        } else if self.env_steps >= self.cfg.max_env_steps {
            Some(StopReason::MaxEnvSteps)
        } else {
            None
        }
    }

    /// Runs to the stop rule (or, for tests, until `kill_after` environment steps of this
    /// process, as if killed: nothing is saved then). `progress` sees every pool step.
    pub fn run(
        &mut self,
        kill_after: Option<u64>,
        progress: &mut dyn FnMut(&Status),
    ) -> Result<StopReason> {
        loop {
            if let Some(reason) = self.stop_reason() {
                return Ok(reason);
            }
            if kill_after.is_some_and(|k| self.env_steps - self.steps_at_start >= k) {
                return Ok(StopReason::Killed);
            }
            self.step()?;
            if self.env_steps / self.cfg.checkpoint_every
                > (self.env_steps - self.pool.num_envs() as u64) / self.cfg.checkpoint_every
            {
                self.save_checkpoint()?;
                let s = self.status();
                tracing::info!(
                    env_steps = s.env_steps,
                    episodes = s.episodes,
                    rolling_success = ?s.rolling_success,
                    rolling_return = ?s.rolling_return,
                    alpha = s.alpha,
                    "checkpoint saved"
                );
            }
            progress(&self.status());
        }
    }

    /// One batched step of every environment: reset the idle ones, act (uniformly at random
    /// for the first `learning_starts` steps, then a ~ π), record, then the updates due.
    fn step(&mut self) -> Result<()> {
        self.reset_idle()?;
        let (n, a) = (self.slots.len(), self.replay.act_dim);
        let obs: Vec<f32> = self
            .slots
            .iter()
            .flat_map(|s| s.obs.iter().copied())
            .collect();
        let actions: Vec<f32> = if self.env_steps < self.cfg.sac.learning_starts {
            (0..n * a)
                .map(|_| self.act_rng.random_range(-1.0f32..=1.0))
                .collect()
        } else {
            self.sac.act(&obs, false, &mut self.act_rng)
        };
        let batch = self.pool.step(&actions, None)?;
        let d = self.replay.obs_dim;
        for i in 0..n {
            let next = &batch.obs[i * d..(i + 1) * d];
            let (term, trunc) = (batch.terminated[i], batch.truncated[i]);
            let row = self.replay.len() as u64;
            let slot = &mut self.slots[i];
            let run = slot
                .running
                .as_mut()
                .ok_or_else(|| GenError::Config(format!("env {i} stepped without an episode")))?;
            self.replay.push(
                &slot.obs,
                &actions[i * a..(i + 1) * a],
                batch.reward[i] as f32,
                next,
                term,
            );
            self.timeout.push(trunc && !term);
            self.success.push(batch.success[i]);
            self.episode.push(run.id);
            run.rows.push(row);
            run.ret += batch.reward[i];
            run.success |= batch.success[i];
            slot.obs = next.to_vec();
            if term || trunc {
                self.finished.push(EpisodeEnd {
                    id: run.id,
                    len: run.rows.len() as u64,
                    ret: run.ret,
                    success: run.success,
                    at_env_step: self.env_steps + n as u64,
                });
                slot.running = None;
            }
        }
        self.env_steps += n as u64;
        self.learn()
    }

    /// The environments with (`true`) or without an unfinished episode.
    fn envs_running(&self, running: bool) -> Vec<usize> {
        (0..self.slots.len())
            .filter(|&i| self.slots[i].running.is_some() == running)
            .collect()
    }

    /// Resets every environment without an episode, giving each the next episode id.
    fn reset_idle(&mut self) -> Result<()> {
        let idle = self.envs_running(false);
        if idle.is_empty() {
            return Ok(());
        }
        let mut seeds = Vec::with_capacity(idle.len());
        for &i in &idle {
            let id = self.next_episode;
            self.next_episode += 1;
            let seed = episode_seed(self.seed, id);
            seeds.push(seed);
            self.slots[i].running = Some(Running {
                id,
                seed,
                rows: Vec::new(),
                ret: 0.0,
                success: false,
            });
        }
        let obs = self.pool.reset_envs(&idle, &seeds)?;
        let d = self.replay.obs_dim;
        for (j, &i) in idle.iter().enumerate() {
            self.slots[i].obs = obs[j * d..(j + 1) * d].to_vec();
        }
        Ok(())
    }

    /// The updates this step's transitions are owed (`updates_per_step` each), once the
    /// warm-up is over and the buffer holds a batch.
    fn learn(&mut self) -> Result<()> {
        let c = &self.cfg.sac;
        if self.env_steps < c.learning_starts || self.replay.len() < c.batch {
            return Ok(());
        }
        self.updates_due += self.slots.len() as f64 * c.updates_per_step;
        while self.updates_due >= 1.0 {
            self.sac.update(&self.replay)?;
            self.updates_due -= 1.0;
        }
        Ok(())
    }

    /// Writes the transitions since the last checkpoint as a chunk, then the state.
    pub fn save_checkpoint(&mut self) -> Result<()> {
        let from = self.chunks.last().map_or(0, |c| c.1);
        let to = self.replay.len() as u64;
        let k = self.chunks.len();
        let range = from as usize..to as usize;
        let chunk = Chunk {
            replay: self.replay.slice(range.clone()),
            timeout: self.timeout[range.clone()].to_vec(),
            success: self.success[range.clone()].to_vec(),
            episode: self.episode[range].to_vec(),
        };
        checkpoint::save_chunk(&self.ckpt_dir, k, &chunk)?;
        self.chunks.push((from, to));
        let state = State {
            version: checkpoint::VERSION,
            task: self.task.clone(),
            seed: self.seed,
            config: self.cfg.to_toml(),
            env_steps: self.env_steps,
            next_episode: self.next_episode,
            updates_due: self.updates_due,
            seconds: self.seconds(),
            act_rng: checkpoint::RngState::of(&self.act_rng),
            sac: self.sac.to_bytes()?,
            chunks: self.chunks.clone(),
            running: self.slots.iter().map(|s| s.running.clone()).collect(),
            finished: self.finished.clone(),
        };
        checkpoint::save_state(&self.ckpt_dir, &state)
    }

    fn seconds(&self) -> f64 {
        self.seconds_before + self.started.elapsed().as_secs_f64()
    }

    /// Continues the saved run: the agent, the action stream, the buffer from its chunks,
    /// then each unfinished episode replayed from its seed and recorded actions.
    fn restore(&mut self, state: State) -> Result<()> {
        let dir = self.ckpt_dir.display().to_string();
        let mismatch = |what: &str, saved: String, now: String| GenError::Checkpoint {
            path: dir.clone(),
            problem: format!(
                "it was saved by a run with another {what} (saved: {saved}; this run: {now}); \
                 use another output path or delete the checkpoint directory"
            ),
        };
        if state.task != self.task {
            return Err(mismatch("task", state.task, self.task.clone()));
        }
        if state.seed != self.seed {
            return Err(mismatch(
                "seed",
                state.seed.to_string(),
                self.seed.to_string(),
            ));
        }
        if state.config != self.cfg.to_toml() {
            return Err(mismatch("config", state.config, self.cfg.to_toml()));
        }
        if state.running.len() != self.slots.len() {
            return Err(mismatch(
                "number of environments",
                state.running.len().to_string(),
                self.slots.len().to_string(),
            ));
        }
        self.sac = Sac::from_bytes(
            self.cfg.sac.clone(),
            &state.sac,
            mcp_learner::device::training_device(),
        )?;
        self.act_rng = state.act_rng.restore();
        for (k, &(from, to)) in state.chunks.iter().enumerate() {
            let c = checkpoint::load_chunk(&self.ckpt_dir, k, from, to)?;
            self.replay.extend(&c.replay);
            self.timeout.extend(c.timeout);
            self.success.extend(c.success);
            self.episode.extend(c.episode);
        }
        self.chunks = state.chunks;
        self.env_steps = state.env_steps;
        self.steps_at_start = state.env_steps;
        self.next_episode = state.next_episode;
        self.updates_due = state.updates_due;
        self.seconds_before = state.seconds;
        self.finished = state.finished;
        for (slot, running) in self.slots.iter_mut().zip(state.running) {
            slot.running = running;
        }
        self.replay_unfinished()
    }

    /// Resets each unfinished episode's env with its seed and steps it through its recorded
    /// actions; every observation must equal the recorded one exactly.
    fn replay_unfinished(&mut self) -> Result<()> {
        let envs = self.envs_running(true);
        if envs.is_empty() {
            return Ok(());
        }
        let (d, a) = (self.replay.obs_dim, self.replay.act_dim);
        let run = |s: &Slot| s.running.as_ref().map(|r| (r.id, r.seed, r.rows.clone()));
        let runs: Vec<(u64, u64, Vec<u64>)> =
            envs.iter().filter_map(|&i| run(&self.slots[i])).collect();
        let seeds: Vec<u64> = runs.iter().map(|r| r.1).collect();
        let obs = self.pool.reset_envs(&envs, &seeds)?;
        let bad =
            |env: usize, r: &(u64, u64, Vec<u64>), step: usize, detail: String| GenError::Replay {
                env,
                episode: r.0,
                seed: r.1,
                step,
                detail,
            };
        for (j, (&i, r)) in envs.iter().zip(&runs).enumerate() {
            let got = &obs[j * d..(j + 1) * d];
            if let Some(&first) = r.2.first() {
                let want = &self.replay.obs[first as usize * d..(first as usize + 1) * d];
                if got != want {
                    return Err(bad(i, r, 0, "the reset observation differs".into()));
                }
            }
            self.slots[i].obs = got.to_vec();
        }
        let longest = runs.iter().map(|r| r.2.len()).max().unwrap_or(0);
        for t in 0..longest {
            let mut actions = vec![0f32; self.slots.len() * a];
            let mut active = Vec::new();
            for (&i, r) in envs.iter().zip(&runs) {
                if let Some(&row) = r.2.get(t) {
                    let row = row as usize;
                    actions[i * a..(i + 1) * a]
                        .copy_from_slice(&self.replay.act[row * a..(row + 1) * a]);
                    active.push(i);
                }
            }
            let batch = self.pool.step(&actions, Some(&active))?;
            for (&i, r) in envs.iter().zip(&runs) {
                if let Some(&row) = r.2.get(t) {
                    let row = row as usize;
                    let got = &batch.obs[i * d..(i + 1) * d];
                    if got != &self.replay.next_obs[row * d..(row + 1) * d] {
                        return Err(bad(i, r, t + 1, "the observation differs".into()));
                    }
                    self.slots[i].obs = got.to_vec();
                }
            }
        }
        Ok(())
    }

    /// The dataset: every finished episode, in the order they started (their transitions in
    /// time order), with the success column for tasks that have one.
    pub fn dataset(&self, path: &Path) -> Result<Dataset> {
        let mut ids: Vec<u64> = self.finished.iter().map(|e| e.id).collect();
        ids.sort_unstable();
        let mut rows: Vec<usize> = (0..self.replay.len())
            .filter(|&r| ids.binary_search(&self.episode[r]).is_ok())
            .collect();
        rows.sort_by_key(|&r| self.episode[r]); // stable: time order inside an episode
        let (d, a) = (self.replay.obs_dim, self.replay.act_dim);
        let gather = |src: &[f32], w: usize| -> Vec<f32> {
            rows.iter()
                .flat_map(|&r| src[r * w..(r + 1) * w].iter().copied())
                .collect()
        };
        let has_success = self.has_success();
        Ok(Dataset::from_columns(
            path,
            d,
            a,
            gather(&self.replay.obs, d),
            gather(&self.replay.act, a),
            rows.iter().map(|&r| self.replay.reward[r]).collect(),
            gather(&self.replay.next_obs, d),
            rows.iter().map(|&r| self.replay.terminal[r]).collect(),
            rows.iter().map(|&r| self.timeout[r]).collect(),
            has_success.then(|| rows.iter().map(|&r| self.success[r]).collect()),
        )?)
    }

    /// Writes the dataset to `out` (validated by reading it back) and returns the outcome.
    pub fn finish(&self, reason: StopReason, out: &Path) -> Result<Outcome> {
        let data = self.dataset(out)?.save(out)?;
        let s = self.status();
        Ok(Outcome {
            reason,
            env_steps: self.env_steps,
            episodes: data.episodes.len() as u64,
            transitions: data.len() as u64,
            rolling_success: s.rolling_success,
            rolling_return: s.rolling_return,
            seconds: self.seconds(),
            dataset_success: data.stats().episode_success,
        })
    }
}
