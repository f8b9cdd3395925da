//! Corrupted, truncated and inconsistent files each get their specific error; never a panic.

#![allow(clippy::unwrap_used)] // tests fail loudly by design

use std::path::{Path, PathBuf};

use mcp_dataset::{DataError, Dataset, PrefSampling, Preferences, Problem};
use ndarray::{Array1, Array2, arr0};
use ndarray_npy::NpzWriter;

const EP: usize = 30;
const EPISODES: usize = 3;
const N: usize = EP * EPISODES;

#[derive(Clone)]
enum Arr {
    F32x2(Array2<f32>),
    F32(Array1<f32>),
    F64x2(Array2<f64>),
    I32x2(Array2<i32>),
    Bool(Array1<bool>),
    U8(Array1<u8>),
    I64(Array1<i64>),
    I64x0(i64),
    I64Vec(Array1<i64>),
}

fn write(path: &Path, fields: &[(&str, Arr)]) {
    let mut w = NpzWriter::new(std::fs::File::create(path).unwrap());
    for (name, a) in fields {
        match a {
            Arr::F32x2(a) => w.add_array(*name, a),
            Arr::F32(a) => w.add_array(*name, a),
            Arr::F64x2(a) => w.add_array(*name, a),
            Arr::I32x2(a) => w.add_array(*name, a),
            Arr::Bool(a) => w.add_array(*name, a),
            Arr::U8(a) => w.add_array(*name, a),
            Arr::I64(a) | Arr::I64Vec(a) => w.add_array(*name, a),
            Arr::I64x0(v) => w.add_array(*name, &arr0(*v)),
        }
        .unwrap();
    }
    w.finish().unwrap();
}

/// A consistent dataset: obs_dim 3, act_dim 2, 3 episodes of 30 steps; the reward of a step
/// is its first observation coordinate, which grows along each episode at a per-episode rate.
fn fields() -> Vec<(&'static str, Arr)> {
    let state = |e: usize, t: usize| {
        [
            (e as f32 + 1.0) * t as f32 * 0.1,
            e as f32,
            (t as f32).sin(),
        ]
    };
    let mut obs = Array2::zeros((N, 3));
    let mut next = Array2::zeros((N, 3));
    let mut rew = Array1::zeros(N);
    let mut tout = Array1::from_elem(N, false);
    let mut ids = Array1::zeros(N);
    for e in 0..EPISODES {
        for t in 0..EP {
            let i = e * EP + t;
            for d in 0..3 {
                obs[[i, d]] = state(e, t)[d];
                next[[i, d]] = state(e, t + 1)[d];
            }
            rew[i] = state(e, t)[0];
            ids[i] = e as i64;
        }
        tout[e * EP + EP - 1] = true;
    }
    let act = Array2::from_shape_fn((N, 2), |(i, j)| ((i + j) as f32 * 0.1).sin());
    vec![
        ("observations", Arr::F32x2(obs)),
        ("actions", Arr::F32x2(act)),
        ("rewards", Arr::F32(rew)),
        ("next_observations", Arr::F32x2(next)),
        ("terminals", Arr::Bool(Array1::from_elem(N, false))),
        ("timeouts", Arr::Bool(tout)),
        (
            "success",
            Arr::Bool(Array1::from_shape_fn(N, |i| {
                (EP..2 * EP).contains(&i) && i % EP > 20
            })),
        ),
        ("episode_ids", Arr::I64(ids)),
    ]
}

fn with(mut f: Vec<(&'static str, Arr)>, name: &str, a: Option<Arr>) -> Vec<(&'static str, Arr)> {
    let pos = f.iter().position(|(n, _)| *n == name).unwrap();
    match a {
        Some(a) => f[pos].1 = a,
        None => {
            f.remove(pos);
        }
    }
    f
}

fn get(f: &[(&str, Arr)], name: &str) -> Arr {
    f.iter().find(|(n, _)| *n == name).unwrap().1.clone()
}

struct Tmp(tempfile::TempDir);
impl Tmp {
    fn new() -> Self {
        Tmp(tempfile::tempdir().unwrap())
    }
    fn file(&self, name: &str, fields: &[(&str, Arr)]) -> PathBuf {
        let p = self.0.path().join(name);
        write(&p, fields);
        p
    }
}

fn problem(err: &DataError) -> (&str, &Problem) {
    err.field_problem()
        .unwrap_or_else(|| panic!("expected a field error, got {err}"))
}

#[test]
fn a_consistent_dataset_loads_with_its_statistics() {
    let t = Tmp::new();
    let d = Dataset::load(t.file("ok.npz", &fields())).unwrap();
    assert_eq!((d.len(), d.obs_dim(), d.act_dim()), (N, 3, 2));
    assert_eq!(d.episodes, vec![0..30, 30..60, 60..90]);
    let s = d.stats();
    assert_eq!(s.episodes, 3);
    assert!((s.episode_success.unwrap() - 1.0 / 3.0).abs() < 1e-12);
    // f64 observations are accepted and converted.
    let obs = match get(&fields(), "observations") {
        Arr::F32x2(a) => a.mapv(f64::from),
        _ => unreachable!(),
    };
    let next = match get(&fields(), "next_observations") {
        Arr::F32x2(a) => a.mapv(f64::from),
        _ => unreachable!(),
    };
    let f = with(
        with(fields(), "observations", Some(Arr::F64x2(obs))),
        "next_observations",
        Some(Arr::F64x2(next)),
    );
    assert_eq!(Dataset::load(t.file("f64.npz", &f)).unwrap().len(), N);
    // u8 flags are fine too.
    let f = with(fields(), "terminals", Some(Arr::U8(Array1::zeros(N))));
    assert!(Dataset::load(t.file("u8.npz", &f)).is_ok());
}

#[test]
fn each_inconsistency_gets_its_own_error() {
    let t = Tmp::new();
    let check =
        |name: &str, f: Vec<(&'static str, Arr)>, field: &str, pred: &dyn Fn(&Problem) -> bool| {
            let path = t.file(name, &f);
            let err = Dataset::load(&path).unwrap_err();
            let (got_field, p) = problem(&err);
            assert_eq!(got_field, field, "{name}: {err}");
            assert!(pred(p), "{name}: unexpected problem: {err}");
            let msg = err.to_string();
            assert!(
                msg.contains(name) && msg.contains(field),
                "message names file and field: {msg}"
            );
        };
    check(
        "missing.npz",
        with(fields(), "rewards", None),
        "rewards",
        &|p| matches!(p, Problem::Missing { present } if present.contains("observations")),
    );
    check(
        "dtype.npz",
        with(
            fields(),
            "observations",
            Some(Arr::I32x2(Array2::zeros((N, 3)))),
        ),
        "observations",
        &|p| matches!(p, Problem::Dtype { found, .. } if found == "<i4"),
    );
    check(
        "shape.npz",
        with(
            fields(),
            "actions",
            Some(Arr::F32x2(Array2::zeros((N - 1, 2)))),
        ),
        "actions",
        &|p| matches!(p, Problem::Shape { found, .. } if *found == vec![N - 1, 2]),
    );
    let mut obs = match get(&fields(), "observations") {
        Arr::F32x2(a) => a,
        _ => unreachable!(),
    };
    obs[[5, 1]] = f32::NAN;
    check(
        "nan.npz",
        with(fields(), "observations", Some(Arr::F32x2(obs))),
        "observations",
        &|p| matches!(p, Problem::NonFinite { index: 16 }),
    );
    let mut term = Array1::<u8>::zeros(N);
    term[7] = 2;
    check(
        "flag.npz",
        with(fields(), "terminals", Some(Arr::U8(term))),
        "terminals",
        &|p| matches!(p, Problem::NotBinary { index: 7, .. }),
    );
    let mut tout = Array1::from_elem(N, false);
    tout[29] = true;
    tout[59] = true;
    check(
        "cutoff.npz",
        with(fields(), "timeouts", Some(Arr::Bool(tout))),
        "timeouts",
        &|p| matches!(p, Problem::Episodes(m) if m.contains("cut off")),
    );
    let mut ids = Array1::<i64>::zeros(N);
    ids.slice_mut(ndarray::s![40..]).fill(1);
    check(
        "ids.npz",
        with(fields(), "episode_ids", Some(Arr::I64(ids))),
        "episode_ids",
        &|p| matches!(p, Problem::Episodes(m) if m.contains("index 40")),
    );
    // Rows shuffled inside an episode: continuity breaks.
    let f = fields();
    let swap = |a: Arr| match a {
        Arr::F32x2(mut a) => {
            for d in 0..a.ncols() {
                a.swap([10, d], [11, d]);
            }
            Arr::F32x2(a)
        }
        _ => unreachable!(),
    };
    let f = with(
        f.clone(),
        "observations",
        Some(swap(get(&f, "observations"))),
    );
    check("shuffled.npz", f, "next_observations", &|p| {
        matches!(
            p,
            Problem::Discontinuity {
                index: 9,
                episode: 0,
                ..
            }
        )
    });
    let mut act = Array2::<f32>::zeros((N, 2));
    act[[3, 1]] = 1.5;
    check(
        "bounds.npz",
        with(fields(), "actions", Some(Arr::F32x2(act))),
        "actions",
        &|p| matches!(p, Problem::OutOfBounds { index: 7, .. }),
    );
}

#[test]
fn truncated_garbage_and_missing_files_never_panic() {
    let t = Tmp::new();
    let good = std::fs::read(t.file("good.npz", &fields())).unwrap();
    let cut = t.0.path().join("cut.npz");
    let mut archive_errors = 0;
    for len in (0..good.len()).step_by(97) {
        std::fs::write(&cut, &good[..len]).unwrap();
        match Dataset::load(&cut) {
            Err(DataError::Archive { .. }) => archive_errors += 1,
            Err(DataError::Field {
                problem: Problem::Unreadable(_) | Problem::Missing { .. },
                ..
            }) => {}
            Err(e) => panic!("truncation at {len}: unexpected {e}"),
            Ok(_) => panic!("truncation at {len} of {} loaded", good.len()),
        }
    }
    assert!(archive_errors > 0);
    std::fs::write(&cut, b"definitely not a zip file").unwrap();
    assert!(matches!(
        Dataset::load(&cut),
        Err(DataError::Archive { .. })
    ));
    assert!(matches!(
        Dataset::load(t.0.path().join("absent.npz")),
        Err(DataError::Io { .. })
    ));

    // Flip every byte in turn (sparsely): any outcome but a panic is acceptable.
    for pos in (0..good.len()).step_by(31) {
        let mut bad = good.clone();
        bad[pos] ^= 0xA5;
        std::fs::write(&cut, &bad).unwrap();
        let _ = Dataset::load(&cut);
    }
}

#[test]
fn a_header_declaring_more_data_than_the_file_holds_is_refused_before_reading() {
    let t = Tmp::new();
    let mut bytes = std::fs::read(t.file("good.npz", &fields())).unwrap();
    // ndarray-npy writes `'shape': (90,)}`: swap in a larger shape of the same length (99).
    let needle = b"'shape': (90,)}";
    let pos = bytes
        .windows(needle.len())
        .position(|w| w == needle)
        .expect("rewards header");
    let repl = format!("'shape': ({},)}}", "9".repeat(needle.len() - 13));
    assert_eq!(repl.len(), needle.len());
    bytes.splice(pos..pos + needle.len(), repl.bytes());
    let p = t.0.path().join("huge.npz");
    std::fs::write(&p, &bytes).unwrap();
    let err = Dataset::load(&p).unwrap_err();
    assert!(
        matches!(problem(&err), (_, Problem::Unreadable(m)) if m.contains("declares")),
        "{err}"
    );
}

fn dataset(t: &Tmp) -> Dataset {
    Dataset::load(t.file("ok.npz", &fields())).unwrap()
}

fn prefs_fields(
    idx0: Vec<i64>,
    idx1: Vec<i64>,
    labels: Vec<f32>,
    seg: Arr,
) -> Vec<(&'static str, Arr)> {
    vec![
        ("idx0", Arr::I64(Array1::from(idx0))),
        ("idx1", Arr::I64(Array1::from(idx1))),
        ("labels", Arr::F32(Array1::from(labels))),
        ("segment_len", seg),
    ]
}

#[test]
fn preference_files_are_checked_against_the_dataset() {
    let t = Tmp::new();
    let d = dataset(&t);
    let seg = || Arr::I64x0(5);
    let ok = t.file(
        "p.npz",
        &prefs_fields(vec![0, 30], vec![25, 85], vec![1.0, 0.5], seg()),
    );
    let p = Preferences::load(&ok, &d).unwrap();
    assert_eq!(
        (p.idx0.clone(), p.idx1.clone(), p.segment_len),
        (vec![0, 30], vec![25, 85], 5)
    );

    let check =
        |name: &str, f: Vec<(&'static str, Arr)>, field: &str, pred: &dyn Fn(&Problem) -> bool| {
            let err = Preferences::load(t.file(name, &f), &d).unwrap_err();
            let (got, p) = problem(&err);
            assert_eq!(got, field, "{name}: {err}");
            assert!(pred(p), "{name}: {err}");
        };
    check(
        "range.npz",
        prefs_fields(vec![0, 86], vec![0, 0], vec![1.0, 0.0], seg()),
        "idx0",
        &|p| {
            matches!(
                p,
                Problem::IndexOutOfRange {
                    pair: 1,
                    start: 86,
                    ..
                }
            )
        },
    );
    check(
        "cross.npz",
        prefs_fields(vec![0, 0], vec![3, 27], vec![1.0, 0.0], seg()),
        "idx1",
        &|p| {
            matches!(
                p,
                Problem::CrossesEpisode {
                    pair: 1,
                    start: 27,
                    episode: 0,
                    ..
                }
            )
        },
    );
    check(
        "label.npz",
        prefs_fields(vec![0, 0], vec![0, 0], vec![1.0, 0.3], seg()),
        "labels",
        &|p| matches!(p, Problem::BadLabel { pair: 1, .. }),
    );
    check(
        "neg.npz",
        prefs_fields(vec![0, -4], vec![0, 0], vec![1.0, 0.0], seg()),
        "idx0",
        &|p| {
            matches!(
                p,
                Problem::Negative {
                    index: 1,
                    value: -4
                }
            )
        },
    );
    check(
        "seg.npz",
        prefs_fields(
            vec![0],
            vec![0],
            vec![1.0],
            Arr::I64Vec(Array1::from(vec![5, 5])),
        ),
        "segment_len",
        &|p| matches!(p, Problem::Shape { .. }),
    );
    check(
        "nolen.npz",
        prefs_fields(vec![0], vec![0], vec![1.0], seg())[..3].to_vec(),
        "segment_len",
        &|p| matches!(p, Problem::Missing { .. }),
    );
    check(
        "short.npz",
        prefs_fields(vec![0, 1], vec![0], vec![1.0, 1.0], seg()),
        "idx1",
        &|p| matches!(p, Problem::Shape { .. }),
    );
}

#[test]
fn the_scripted_teacher_labels_by_true_return_and_is_seeded() {
    let t = Tmp::new();
    let d = dataset(&t);
    let s = PrefSampling {
        n: 400,
        segment_len: 5,
        tie_threshold: 2.0,
        flip_prob: 0.0,
        seed: 3,
    };
    let p = Preferences::sample(&d, &s).unwrap();
    assert_eq!(
        p,
        Preferences::sample(&d, &s).unwrap(),
        "same seed, same pairs"
    );
    assert_ne!(
        p,
        Preferences::sample(
            &d,
            &PrefSampling {
                seed: 4,
                ..s.clone()
            }
        )
        .unwrap()
    );
    for i in 0..p.len() {
        let (a, b) = (p.idx0[i], p.idx1[i]);
        assert_eq!(
            d.episode_of[a],
            d.episode_of[a + 4],
            "segments stay inside one episode"
        );
        assert_eq!(d.episode_of[b], d.episode_of[b + 4]);
        let (r0, r1) = (d.true_return(a..a + 5), d.true_return(b..b + 5));
        let want = if r1 > r0 + 2.0 {
            1.0
        } else if r0 > r1 + 2.0 {
            0.0
        } else {
            0.5
        };
        assert_eq!(p.labels[i], want, "pair {i}: returns {r0} vs {r1}");
    }
    let st = p.stats();
    assert!(
        st.sigma0_preferred > 0.1 && st.sigma1_preferred > 0.1 && st.ties > 0.01,
        "{st}"
    );

    // flip = 1 inverts every strict preference and keeps ties.
    let flipped = Preferences::sample(
        &d,
        &PrefSampling {
            flip_prob: 1.0,
            ..s.clone()
        },
    )
    .unwrap();
    for (a, b) in p.labels.iter().zip(&flipped.labels) {
        assert_eq!(*b, 1.0 - a);
    }
    // Round trip through the file format.
    let path = t.0.path().join("sampled.npz");
    p.save(&path).unwrap();
    assert_eq!(Preferences::load(&path, &d).unwrap(), p);
    // Impossible requests are errors.
    assert!(
        Preferences::sample(
            &d,
            &PrefSampling {
                segment_len: 31,
                ..s.clone()
            }
        )
        .is_err()
    );
    assert!(
        Preferences::sample(
            &d,
            &PrefSampling {
                flip_prob: 1.5,
                ..s
            }
        )
        .is_err()
    );
}

#[test]
fn a_preference_file_refuses_a_dataset_it_was_not_sampled_from() {
    let t = Tmp::new();
    let d = dataset(&t);
    // Another dataset of the same size and shape: every index of d's pairs is in range.
    let mut f = fields();
    if let Arr::F32(r) = get(&f, "rewards") {
        f = with(f, "rewards", Some(Arr::F32(r.mapv(|x| x + 1.0))));
    }
    let other = Dataset::load(t.file("other.npz", &f)).unwrap();
    assert_ne!(d.fingerprint(), other.fingerprint());
    let copy = Dataset::load(t.file("copy.npz", &fields())).unwrap();
    assert_eq!(
        d.fingerprint(),
        copy.fingerprint(),
        "same transitions, same fingerprint"
    );

    let s = PrefSampling {
        n: 50,
        segment_len: 5,
        ..PrefSampling::default()
    };
    let p = Preferences::sample(&d, &s).unwrap();
    assert_eq!(p.dataset_fingerprint, Some(d.fingerprint()));
    let path = t.0.path().join("prefs.npz");
    p.save(&path).unwrap();
    assert_eq!(Preferences::load(&path, &copy).unwrap(), p);
    let err = Preferences::load(&path, &other).unwrap_err();
    assert!(
        matches!(problem(&err), ("dataset_fingerprint", Problem::Invalid(m)) if m.contains("another dataset")),
        "{err}"
    );
    // A file made elsewhere, without the field, loads; it just cannot be checked.
    let plain = t.file(
        "plain.npz",
        &prefs_fields(
            p.idx0.iter().map(|&i| i as i64).collect(),
            p.idx1.iter().map(|&i| i as i64).collect(),
            p.labels.clone(),
            Arr::I64x0(5),
        ),
    );
    assert_eq!(
        Preferences::load(&plain, &other)
            .unwrap()
            .dataset_fingerprint,
        None
    );
}
