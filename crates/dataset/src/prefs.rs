//! Preference sets: pairs of equal-length segments with a soft label
//! (`y = 1`: σ1 preferred, `0`: σ0 preferred, `0.5`: tie).

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use ndarray::{Array1, arr0};
use ndarray_npy::NpzWriter;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::{DataError, Dataset, Problem, field_err, npz};

/// A validated preference set over one dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Preferences {
    /// Global start index of σ0 of each pair.
    pub idx0: Vec<usize>,
    /// Global start index of σ1 of each pair.
    pub idx1: Vec<usize>,
    pub segment_len: usize,
    /// `y` of each pair, in {0, 0.5, 1}.
    pub labels: Vec<f32>,
    /// [`Dataset::fingerprint`] of the dataset the pairs were sampled from (the file's
    /// `dataset_fingerprint`); `None` in files made elsewhere, which cannot be checked.
    pub dataset_fingerprint: Option<u64>,
}

/// The scripted teacher (paper G.2 / LiRE): both segments from random episodes and starts;
/// `y = 1` if `R*(σ1) > R*(σ0) + threshold`, `0` if the reverse, else `0.5`; then each label
/// is flipped (`y → 1 − y`) with probability `flip_prob` (ties stay ties).
#[derive(Debug, Clone, Serialize)]
pub struct PrefSampling {
    pub n: usize,
    pub segment_len: usize,
    pub tie_threshold: f64,
    pub flip_prob: f64,
    pub seed: u64,
}

impl Default for PrefSampling {
    fn default() -> Self {
        Self {
            n: 1000,
            segment_len: 25,
            tie_threshold: 12.5,
            flip_prob: 0.0,
            seed: 0,
        }
    }
}

impl PrefSampling {
    /// The tie threshold scaled to a dataset's reward scale: 5 % of the largest possible
    /// return difference of two segments, 0.05 · L · (max r − min r) over its per-step rewards.
    /// Meta-World's rewards span [0, 10], where this is the LiRE value 12.5 for L = 25 (the
    /// default, which stays fixed for Meta-World); tasks with other reward scales (MuJoCo's
    /// Ant and Humanoid) use this (`mcp gen-prefs --tie-threshold auto`).
    pub fn scaled_tie_threshold(data: &Dataset, segment_len: usize) -> f64 {
        let (lo, hi) = data
            .rewards
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &r| {
                (lo.min(r), hi.max(r))
            });
        0.05 * segment_len as f64 * f64::from((hi - lo).max(0.0))
    }
}

/// Label balance of a preference set.
#[derive(Debug, Clone, Serialize)]
pub struct PrefStats {
    pub pairs: usize,
    pub segment_len: usize,
    pub sigma0_preferred: f64,
    pub ties: f64,
    pub sigma1_preferred: f64,
}

impl std::fmt::Display for PrefStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "pairs {} of {}-step segments; labels: σ0 preferred {:.1} %, tie {:.1} %, σ1 preferred {:.1} %",
            self.pairs,
            self.segment_len,
            100.0 * self.sigma0_preferred,
            100.0 * self.ties,
            100.0 * self.sigma1_preferred
        )
    }
}

impl Preferences {
    /// Samples a preference set from a dataset's true rewards.
    pub fn sample(data: &Dataset, s: &PrefSampling) -> Result<Self, DataError> {
        let invalid = |m: String| field_err(&data.path, "rewards", Problem::Invalid(m));
        if s.segment_len == 0 || s.n == 0 {
            return Err(invalid("need n ≥ 1 pairs of segments of length ≥ 1".into()));
        }
        if !(0.0..=1.0).contains(&s.flip_prob) {
            return Err(invalid(format!(
                "flip probability {} outside [0, 1]",
                s.flip_prob
            )));
        }
        let long: Vec<usize> = (0..data.episodes.len())
            .filter(|&e| data.episodes[e].len() >= s.segment_len)
            .collect();
        if long.is_empty() {
            return Err(invalid(format!(
                "no episode is at least {} steps long",
                s.segment_len
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(s.seed);
        let segment = |rng: &mut ChaCha8Rng| {
            let r = &data.episodes[long[rng.random_range(0..long.len())]];
            r.start + rng.random_range(0..=r.len() - s.segment_len)
        };
        let (mut idx0, mut idx1, mut labels) = (
            Vec::with_capacity(s.n),
            Vec::with_capacity(s.n),
            Vec::with_capacity(s.n),
        );
        for _ in 0..s.n {
            let (i0, i1) = (segment(&mut rng), segment(&mut rng));
            let r0 = data.true_return(i0..i0 + s.segment_len);
            let r1 = data.true_return(i1..i1 + s.segment_len);
            let mut y = if r1 > r0 + s.tie_threshold {
                1.0
            } else if r0 > r1 + s.tie_threshold {
                0.0
            } else {
                0.5
            };
            // Always one draw, so the pairs are the same whatever the flip probability.
            if rng.random::<f64>() < s.flip_prob {
                y = 1.0 - y;
            }
            idx0.push(i0);
            idx1.push(i1);
            labels.push(y);
        }
        Ok(Self {
            idx0,
            idx1,
            segment_len: s.segment_len,
            labels,
            dataset_fingerprint: Some(data.fingerprint()),
        })
    }

    /// Loads a preference file and validates it against `data`: every segment inside one of
    /// its episodes, and, when the file records the fingerprint of the dataset it was
    /// sampled from, that dataset being `data` (indices of another dataset of the same size
    /// would all be in range).
    pub fn load(path: impl AsRef<Path>, data: &Dataset) -> Result<Self, DataError> {
        let mut ar = npz::Archive::open(path.as_ref())?;
        let p = ar.path().to_owned();
        let i0 = ar.read("idx0", &[None])?;
        let n = i0.shape[0];
        if n == 0 {
            return Err(field_err(
                &p,
                "idx0",
                Problem::Shape {
                    found: vec![0],
                    expected: "(N ≥ 1)".into(),
                },
            ));
        }
        let i1 = ar.read("idx1", &[Some(n)])?;
        let lab = ar.read("labels", &[Some(n)])?;
        let sl = ar.read_any("segment_len")?;
        if !(sl.shape.is_empty() || sl.shape == [1]) {
            return Err(field_err(
                &p,
                "segment_len",
                Problem::Shape {
                    found: sl.shape.clone(),
                    expected: "a scalar".into(),
                },
            ));
        }
        let segment_len = sl.indices(&p)?[0] as usize;
        if segment_len == 0 {
            return Err(field_err(
                &p,
                "segment_len",
                Problem::Invalid("segment_len is 0".into()),
            ));
        }
        let idx0 = check_segments(&p, "idx0", &i0.indices(&p)?, segment_len, data)?;
        let idx1 = check_segments(&p, "idx1", &i1.indices(&p)?, segment_len, data)?;
        let labels = lab.floats(&p)?;
        if let Some(pair) = labels
            .iter()
            .position(|&y| y != 0.0 && y != 0.5 && y != 1.0)
        {
            return Err(field_err(
                &p,
                "labels",
                Problem::BadLabel {
                    pair,
                    value: labels[pair],
                },
            ));
        }
        let dataset_fingerprint = match ar.read_opt("dataset_fingerprint", &[])? {
            None => None,
            Some(f) => {
                let fp = f.indices(&p)?[0];
                let have = data.fingerprint();
                if fp != have {
                    return Err(field_err(
                        &p,
                        "dataset_fingerprint",
                        Problem::Invalid(format!(
                            "the pairs were sampled from another dataset (fingerprint {fp:016x}; \
                             {} is {have:016x}): use the preference file made from this dataset \
                             (`mcp gen-prefs --data {}`)",
                            data.path.display(),
                            data.path.display()
                        )),
                    ));
                }
                Some(fp)
            }
        };
        Ok(Self {
            idx0,
            idx1,
            segment_len,
            labels,
            dataset_fingerprint,
        })
    }

    /// Writes the `.npz` format of SPEC §4.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), DataError> {
        let path = path.as_ref();
        let werr = |e: &dyn std::fmt::Display| DataError::Write {
            path: PathBuf::from(path),
            detail: e.to_string(),
        };
        let file = File::create(path).map_err(|source| DataError::Io {
            path: path.to_owned(),
            source,
        })?;
        let mut w = NpzWriter::new(BufWriter::new(file));
        let ints = |v: &[usize]| Array1::from_iter(v.iter().map(|&i| i as i64));
        w.add_array("idx0", &ints(&self.idx0))
            .map_err(|e| werr(&e))?;
        w.add_array("idx1", &ints(&self.idx1))
            .map_err(|e| werr(&e))?;
        w.add_array("segment_len", &arr0(self.segment_len as i64))
            .map_err(|e| werr(&e))?;
        w.add_array("labels", &Array1::from(self.labels.clone()))
            .map_err(|e| werr(&e))?;
        if let Some(fp) = self.dataset_fingerprint {
            w.add_array("dataset_fingerprint", &arr0(fp))
                .map_err(|e| werr(&e))?;
        }
        w.finish().map_err(|e| werr(&e))?;
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    pub fn stats(&self) -> PrefStats {
        let n = self.len() as f64;
        let frac = |y: f32| self.labels.iter().filter(|&&l| l == y).count() as f64 / n;
        PrefStats {
            pairs: self.len(),
            segment_len: self.segment_len,
            sigma0_preferred: frac(0.0),
            ties: frac(0.5),
            sigma1_preferred: frac(1.0),
        }
    }
}

fn check_segments(
    p: &Path,
    field: &str,
    starts: &[u64],
    len: usize,
    data: &Dataset,
) -> Result<Vec<usize>, DataError> {
    let n = data.len();
    starts
        .iter()
        .enumerate()
        .map(|(pair, &start)| {
            if start.saturating_add(len as u64) > n as u64 {
                return Err(field_err(
                    p,
                    field,
                    Problem::IndexOutOfRange {
                        pair,
                        start,
                        len,
                        n,
                    },
                ));
            }
            let s = start as usize;
            let e = data.episode_of[s];
            if data.episode_of[s + len - 1] != e {
                return Err(field_err(
                    p,
                    field,
                    Problem::CrossesEpisode {
                        pair,
                        start: s,
                        len,
                        episode: e as usize,
                    },
                ));
            }
            Ok(s)
        })
        .collect()
}
