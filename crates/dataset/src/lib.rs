//! Offline datasets and preference sets (SPEC §4).
//!
//! * [`Dataset::load`] reads a D4RL-style `.npz` (`observations, actions, rewards,
//!   next_observations, terminals, timeouts`, optional `success, episode_ids`) and validates
//!   everything: shapes agree, dtypes, finite values, actions in [−1, 1], episode boundaries,
//!   continuity `next_observations[t] == observations[t+1]` inside episodes.
//! * [`Preferences::load`] reads `idx0, idx1, segment_len, labels` and checks them against
//!   the dataset: indices in range, segments not crossing an episode end, labels in
//!   {0, 0.5, 1}.
//! * [`Preferences::sample`] is the scripted teacher of the paper (G.2, LiRE).
//!
//! Every failure is a [`DataError`] naming the file, the field and the [`Problem`].

mod npz;
mod prefs;

use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};

use ndarray::{Array1, Array2};
use serde::Serialize;

pub use prefs::{PrefSampling, PrefStats, Preferences};

/// What is wrong with a field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    #[error("missing (the file has: {present})")]
    Missing { present: String },
    #[error("cannot be read: {0}")]
    Unreadable(String),
    #[error("has dtype {found}, expected {expected}")]
    Dtype {
        found: String,
        expected: &'static str,
    },
    #[error("has shape {found:?}, expected {expected}")]
    Shape { found: Vec<usize>, expected: String },
    #[error("holds a non-finite value at flat index {index}")]
    NonFinite { index: usize },
    #[error("value {value} at index {index} is not 0 or 1")]
    NotBinary { index: usize, value: f64 },
    #[error("value {value} at index {index} is negative")]
    Negative { index: usize, value: i64 },
    #[error("value {value} at flat index {index} is outside [{min}, {max}]{hint}")]
    OutOfBounds {
        index: usize,
        value: f64,
        min: f64,
        max: f64,
        hint: &'static str,
    },
    #[error("{0}")]
    Episodes(String),
    #[error(
        "next_observations[{index}] differs from observations[{}] by {diff} inside episode {episode}: \
         episode boundaries are missing or the data is shuffled",
        index + 1
    )]
    Discontinuity {
        index: usize,
        episode: usize,
        diff: f32,
    },
    #[error(
        "pair {pair}: segment [{start}, {start} + {len}) exceeds the dataset's {n} transitions"
    )]
    IndexOutOfRange {
        pair: usize,
        start: u64,
        len: usize,
        n: usize,
    },
    #[error("pair {pair}: segment [{start}, {start} + {len}) crosses the end of episode {episode}")]
    CrossesEpisode {
        pair: usize,
        start: usize,
        len: usize,
        episode: usize,
    },
    #[error("pair {pair}: label {value} is not 0, 0.5 or 1")]
    BadLabel { pair: usize, value: f32 },
    #[error("{0}")]
    Invalid(String),
}

/// A dataset or preference file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a readable .npz archive: {detail}", path.display())]
    Archive { path: PathBuf, detail: String },
    #[error("{}: field `{field}` {problem}", path.display())]
    Field {
        path: PathBuf,
        field: String,
        problem: Problem,
    },
    #[error("{}: cannot write: {detail}", path.display())]
    Write { path: PathBuf, detail: String },
}

impl DataError {
    /// The field and problem, for errors about one field.
    pub fn field_problem(&self) -> Option<(&str, &Problem)> {
        match self {
            DataError::Field { field, problem, .. } => Some((field, problem)),
            _ => None,
        }
    }
}

/// A validated offline dataset of transitions grouped in episodes.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub path: PathBuf,
    /// `[N, obs_dim]`
    pub observations: Array2<f32>,
    /// `[N, act_dim]`, in [−1, 1]
    pub actions: Array2<f32>,
    /// `[N]`, the true reward (never shown to preference-based learners)
    pub rewards: Array1<f32>,
    /// `[N, obs_dim]`
    pub next_observations: Array2<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    /// Per-step success flag, when the file has one.
    pub success: Option<Vec<bool>>,
    /// Transition index ranges of the episodes, in order.
    pub episodes: Vec<Range<usize>>,
    /// Episode number of every transition.
    pub episode_of: Vec<u32>,
}

impl Dataset {
    /// A 64-bit FNV-1a hash of the transitions (every observation, action, reward and
    /// terminal flag, and the shapes): two files with the same transitions have the same
    /// fingerprint, wherever they live. Preference files record the fingerprint of the
    /// dataset they were sampled from.
    pub fn fingerprint(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |w: u64| h = (h ^ w).wrapping_mul(0x0100_0000_01b3);
        eat(self.observations.nrows() as u64);
        eat(self.observations.ncols() as u64);
        eat(self.actions.ncols() as u64);
        for x in self
            .observations
            .iter()
            .chain(self.actions.iter())
            .chain(self.rewards.iter())
        {
            eat(u64::from(x.to_bits()));
        }
        for &t in &self.terminals {
            eat(u64::from(t));
        }
        h
    }
}

/// Summary numbers of a dataset.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetStats {
    pub transitions: usize,
    pub episodes: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Fraction of episodes with at least one success flag.
    pub episode_success: Option<f64>,
    /// Fraction of steps flagged successful.
    pub step_success: Option<f64>,
    pub mean_episode_return: f64,
    pub min_episode_return: f64,
    pub max_episode_return: f64,
    pub mean_episode_len: f64,
}

impl fmt::Display for DatasetStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "transitions          {}", self.transitions)?;
        writeln!(
            f,
            "episodes             {} (mean length {:.1})",
            self.episodes, self.mean_episode_len
        )?;
        writeln!(
            f,
            "obs / action dims    {} / {}",
            self.obs_dim, self.act_dim
        )?;
        if let (Some(e), Some(s)) = (self.episode_success, self.step_success) {
            writeln!(
                f,
                "episode success      {:.1} %  (steps flagged successful: {:.1} %)",
                100.0 * e,
                100.0 * s
            )?;
        }
        write!(
            f,
            "episode return       mean {:.1}, min {:.1}, max {:.1}",
            self.mean_episode_return, self.min_episode_return, self.max_episode_return
        )
    }
}

const CONTINUITY_TOL: f32 = 1e-5;

impl Dataset {
    /// Loads and validates a dataset file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let mut ar = npz::Archive::open(path)?;
        let p = ar.path().to_owned();

        let obs = ar.read("observations", &[None, None])?;
        let (n, d) = (obs.shape[0], obs.shape[1]);
        if n == 0 || d == 0 {
            return Err(field_err(
                &p,
                "observations",
                Problem::Shape {
                    found: obs.shape.clone(),
                    expected: "(N ≥ 1, obs_dim ≥ 1)".into(),
                },
            ));
        }
        let act = ar.read("actions", &[Some(n), None])?;
        let a = act.shape[1];
        if a == 0 {
            return Err(field_err(
                &p,
                "actions",
                Problem::Shape {
                    found: act.shape.clone(),
                    expected: format!("({n}, act_dim ≥ 1)"),
                },
            ));
        }
        let rew = ar.read("rewards", &[Some(n)])?;
        let next = ar.read("next_observations", &[Some(n), Some(d)])?;
        let term = ar.read("terminals", &[Some(n)])?;
        let tout = ar.read("timeouts", &[Some(n)])?;
        let success = ar.read_opt("success", &[Some(n)])?;
        let ids = ar.read_opt("episode_ids", &[Some(n)])?;

        let observations = obs.floats(&p)?;
        let actions = act.floats(&p)?;
        if let Some((index, &value)) = actions
            .iter()
            .enumerate()
            .find(|(_, x)| x.abs() > 1.0 + 1e-6)
        {
            return Err(field_err(
                &p,
                "actions",
                Problem::OutOfBounds {
                    index,
                    value: value.into(),
                    min: -1.0,
                    max: 1.0,
                    hint: " (rescale actions to [-1, 1])",
                },
            ));
        }
        let ds = Dataset {
            path: p.clone(),
            observations: Array2::from_shape_vec((n, d), observations)
                .map_err(|e| field_err(&p, "observations", Problem::Invalid(e.to_string())))?,
            actions: Array2::from_shape_vec((n, a), actions)
                .map_err(|e| field_err(&p, "actions", Problem::Invalid(e.to_string())))?,
            rewards: Array1::from(rew.floats(&p)?),
            next_observations: Array2::from_shape_vec((n, d), next.floats(&p)?)
                .map_err(|e| field_err(&p, "next_observations", Problem::Invalid(e.to_string())))?,
            terminals: term.flags(&p)?,
            timeouts: tout.flags(&p)?,
            success: success.map(|s| s.flags(&p)).transpose()?,
            episodes: Vec::new(),
            episode_of: Vec::new(),
        };
        let ids = ids.map(|f| f.indices(&p)).transpose()?;
        ds.with_episodes(ids.as_deref())
    }

    /// Derives episodes from the terminal/timeout flags, cross-checks them with
    /// `episode_ids` when given, and checks continuity inside episodes.
    fn with_episodes(mut self, ids: Option<&[u64]>) -> Result<Self, DataError> {
        let p = self.path.clone();
        let n = self.len();
        let mut episodes = Vec::new();
        let mut start = 0;
        for t in 0..n {
            if self.terminals[t] || self.timeouts[t] {
                episodes.push(start..t + 1);
                start = t + 1;
            }
        }
        if start < n {
            return Err(field_err(
                &p,
                "timeouts",
                Problem::Episodes(format!(
                    "the last episode (transitions {start}..{n}) ends with neither a terminal nor a timeout flag: the file is cut off"
                )),
            ));
        }
        if let Some(ids) = ids {
            for (e, r) in episodes.iter().enumerate() {
                if let Some(t) = (r.start + 1..r.end).find(|&t| ids[t] != ids[r.start]) {
                    return Err(field_err(
                        &p,
                        "episode_ids",
                        Problem::Episodes(format!(
                            "episode id changes at index {t} (episode {e}), where no terminal or timeout flag ends an episode"
                        )),
                    ));
                }
                if e > 0 && ids[r.start] <= ids[episodes[e - 1].start] {
                    return Err(field_err(
                        &p,
                        "episode_ids",
                        Problem::Episodes(format!(
                            "episode id {} at index {} does not increase after the episode that ended at index {}",
                            ids[r.start],
                            r.start,
                            r.start - 1
                        )),
                    ));
                }
            }
        }
        let mut episode_of = vec![0u32; n];
        for (e, r) in episodes.iter().enumerate() {
            for t in r.clone() {
                episode_of[t] = e as u32;
            }
            for t in r.start..r.end - 1 {
                let diff = self
                    .next_observations
                    .row(t)
                    .iter()
                    .zip(self.observations.row(t + 1))
                    .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
                    .fold(0.0f32, f32::max);
                if diff > CONTINUITY_TOL {
                    return Err(field_err(
                        &p,
                        "next_observations",
                        Problem::Discontinuity {
                            index: t,
                            episode: e,
                            diff,
                        },
                    ));
                }
            }
        }
        self.episodes = episodes;
        self.episode_of = episode_of;
        Ok(self)
    }

    /// Writes the `.npz` format of SPEC §4 (with `success` when the dataset has it, and
    /// `episode_ids` from the episodes), and reads the file back through [`Dataset::load`], so a
    /// file that this returns `Ok` for is one the loader accepts.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<Dataset, DataError> {
        use ndarray_npy::NpzWriter;
        let path = path.as_ref();
        let werr = |e: &dyn fmt::Display| DataError::Write {
            path: PathBuf::from(path),
            detail: e.to_string(),
        };
        let file = std::fs::File::create(path).map_err(|source| DataError::Io {
            path: path.to_owned(),
            source,
        })?;
        let mut w = NpzWriter::new(std::io::BufWriter::new(file));
        let flags = |v: &[bool]| Array1::from(v.to_vec());
        w.add_array("observations", &self.observations)
            .map_err(|e| werr(&e))?;
        w.add_array("actions", &self.actions)
            .map_err(|e| werr(&e))?;
        w.add_array("rewards", &self.rewards)
            .map_err(|e| werr(&e))?;
        w.add_array("next_observations", &self.next_observations)
            .map_err(|e| werr(&e))?;
        w.add_array("terminals", &flags(&self.terminals))
            .map_err(|e| werr(&e))?;
        w.add_array("timeouts", &flags(&self.timeouts))
            .map_err(|e| werr(&e))?;
        if let Some(s) = &self.success {
            w.add_array("success", &flags(s)).map_err(|e| werr(&e))?;
        }
        let ids = Array1::from_iter(self.episode_of.iter().map(|&e| i64::from(e)));
        w.add_array("episode_ids", &ids).map_err(|e| werr(&e))?;
        w.finish().map_err(|e| werr(&e))?;
        Dataset::load(path)
    }

    /// A dataset from its columns (row-major `[N, obs_dim]` / `[N, act_dim]`), validated as a
    /// loaded file is: episodes from the terminal/timeout flags, continuity inside them.
    #[allow(clippy::too_many_arguments)]
    pub fn from_columns(
        path: impl AsRef<Path>,
        obs_dim: usize,
        act_dim: usize,
        observations: Vec<f32>,
        actions: Vec<f32>,
        rewards: Vec<f32>,
        next_observations: Vec<f32>,
        terminals: Vec<bool>,
        timeouts: Vec<bool>,
        success: Option<Vec<bool>>,
    ) -> Result<Dataset, DataError> {
        let p = path.as_ref().to_owned();
        let n = rewards.len();
        let shape = |field: &str, v: &[f32], d: usize| -> Result<Array2<f32>, DataError> {
            Array2::from_shape_vec((n, d), v.to_vec()).map_err(|e| {
                field_err(
                    &p,
                    field,
                    Problem::Invalid(format!("{e} ({} values for {n} × {d})", v.len())),
                )
            })
        };
        let ds = Dataset {
            observations: shape("observations", &observations, obs_dim)?,
            actions: shape("actions", &actions, act_dim)?,
            next_observations: shape("next_observations", &next_observations, obs_dim)?,
            rewards: Array1::from(rewards),
            terminals,
            timeouts,
            success,
            episodes: Vec::new(),
            episode_of: Vec::new(),
            path: p.clone(),
        };
        if ds.terminals.len() != n
            || ds.timeouts.len() != n
            || ds.success.as_ref().is_some_and(|s| s.len() != n)
        {
            return Err(field_err(
                &p,
                "terminals",
                Problem::Invalid(format!("flag columns must have {n} entries")),
            ));
        }
        ds.with_episodes(None)
    }

    pub fn len(&self) -> usize {
        self.observations.nrows()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn obs_dim(&self) -> usize {
        self.observations.ncols()
    }

    pub fn act_dim(&self) -> usize {
        self.actions.ncols()
    }

    /// Sum of true rewards over `range`.
    pub fn true_return(&self, range: Range<usize>) -> f64 {
        self.rewards
            .slice(ndarray::s![range])
            .iter()
            .map(|&r| f64::from(r))
            .sum()
    }

    pub fn stats(&self) -> DatasetStats {
        let returns: Vec<f64> = self
            .episodes
            .iter()
            .map(|r| self.true_return(r.clone()))
            .collect();
        let ne = self.episodes.len() as f64;
        let (episode_success, step_success) = match &self.success {
            Some(s) => (
                Some(
                    self.episodes
                        .iter()
                        .filter(|&r| s[r.clone()].iter().any(|&x| x))
                        .count() as f64
                        / ne,
                ),
                Some(s.iter().filter(|&&x| x).count() as f64 / self.len() as f64),
            ),
            None => (None, None),
        };
        DatasetStats {
            transitions: self.len(),
            episodes: self.episodes.len(),
            obs_dim: self.obs_dim(),
            act_dim: self.act_dim(),
            episode_success,
            step_success,
            mean_episode_return: returns.iter().sum::<f64>() / ne,
            min_episode_return: returns.iter().copied().fold(f64::INFINITY, f64::min),
            max_episode_return: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            mean_episode_len: self.len() as f64 / ne,
        }
    }
}

pub(crate) fn field_err(path: &Path, field: &str, problem: Problem) -> DataError {
    DataError::Field {
        path: path.to_owned(),
        field: field.to_owned(),
        problem,
    }
}
