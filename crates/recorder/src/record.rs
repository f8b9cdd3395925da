//! The recorder node: persists every run's metrics and evaluation results as they arrive and
//! keeps its learning-curve plot up to date.
//!
//! Per run, under `<dir>/<run>/`:
//! - `metrics.jsonl`: every training-metrics message, as received (JSON lines);
//! - `evals.jsonl`: the first result of each scheduled snapshot (JSON lines, as published);
//! - `evals.csv`: the same, one row per evaluation;
//! - `curve.png`: success rate against steps, redrawn as results arrive and when the run is
//!   complete (training done and every scheduled snapshot evaluated).
//!
//! zenoh's callbacks only hand samples to an unbounded channel, and files are written by the
//! recorder's own loop, so a slow disk never makes the bus drop anything. The recorder also
//! answers queries for the results it holds, so evaluators that start later (even after all
//! the others stopped) know what was already evaluated.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::time::{Duration, Instant};

use mcp_proto::codec;
use mcp_proto::keys::{self, Id, NodeRole};
use mcp_proto::msg::{EvalResult, ScoreBy, TrainingMetrics};
use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::query::Query;

use crate::plot::{Series, learning_curves};
use crate::view::{RunView, Views};
use crate::{RecorderError, Result, decode_eval, decode_metrics};

/// The recorder's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderConfig {
    pub router: String,
    /// Where run directories are created.
    pub dir: PathBuf,
    /// Record one run; `None`: every run.
    pub run: Option<Id>,
    /// Redraw a run's plot at most this often while results arrive.
    pub plot_every_s: f64,
    /// Stop once every recorded run is complete (for scripts; `None`: run until stopped).
    pub exit_when_complete: bool,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            router: "tcp/127.0.0.1:7447".into(),
            dir: PathBuf::from("runs"),
            run: None,
            plot_every_s: 2.0,
            exit_when_complete: false,
        }
    }
}

enum Event {
    Metrics(TrainingMetrics, Vec<u8>),
    Eval(EvalResult, Vec<u8>),
    Query(Query),
    Regained,
}

fn metrics_event(
    key: &str,
    bytes: Vec<u8>,
) -> std::result::Result<Event, mcp_bus::samples::SampleError> {
    decode_metrics(key, &bytes).map(|m| Event::Metrics(m, bytes))
}

fn eval_event(
    key: &str,
    bytes: Vec<u8>,
) -> std::result::Result<Event, mcp_bus::samples::SampleError> {
    decode_eval(key, &bytes).map(|r| Event::Eval(r, bytes))
}

struct RunFiles {
    dir: PathBuf,
    metrics: File,
    evals_jsonl: File,
    evals_csv: File,
    dirty_since: Option<Instant>,
    plotted_complete: bool,
}

/// `success_rate`, `mean_return`, `mean_length`: the mean action (the score); `stochastic_*`:
/// sampled actions on the same episodes.
const CSV_HEADER: &str = "step,success_rate,mean_return,mean_length,stochastic_success_rate,stochastic_mean_return,stochastic_mean_length,episodes,protocol,seed,evaluator_id,wall_s,snapshot_unix_ms,started_unix_ms";

fn mean_length(lengths: &[u32]) -> f64 {
    lengths.iter().map(|&l| f64::from(l)).sum::<f64>() / lengths.len().max(1) as f64
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecorderError + '_ {
    move |source| RecorderError::Io {
        path: path.to_owned(),
        source,
    }
}

fn append(path: &Path) -> Result<File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io(path))
}

impl RunFiles {
    /// Opens (or continues) a run's files; returns the results already recorded there.
    fn open(root: &Path, run: &Id) -> Result<(Self, Vec<EvalResult>)> {
        let dir = root.join(run.as_str());
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let jsonl = dir.join("evals.jsonl");
        let mut previous = Vec::new();
        if let Ok(f) = File::open(&jsonl) {
            for (i, line) in BufReader::new(f).lines().enumerate() {
                let line = line.map_err(io(&jsonl))?;
                if line.trim().is_empty() {
                    continue;
                }
                match codec::decode_json::<EvalResult>(line.as_bytes()) {
                    Ok(r) => previous.push(r),
                    Err(e) => tracing::warn!(
                        "{}:{}: skipping an unreadable line: {e}",
                        jsonl.display(),
                        i + 1
                    ),
                }
            }
        }
        let csv = dir.join("evals.csv");
        let new_csv = !csv.exists();
        let mut evals_csv = append(&csv)?;
        if new_csv {
            writeln!(evals_csv, "{CSV_HEADER}").map_err(io(&csv))?;
        }
        Ok((
            Self {
                metrics: append(&dir.join("metrics.jsonl"))?,
                evals_jsonl: append(&jsonl)?,
                evals_csv,
                dir,
                dirty_since: None,
                plotted_complete: false,
            },
            previous,
        ))
    }

    fn write_eval(&mut self, r: &EvalResult, json: &[u8]) -> Result<()> {
        let jsonl = self.dir.join("evals.jsonl");
        self.evals_jsonl.write_all(json).map_err(io(&jsonl))?;
        self.evals_jsonl.write_all(b"\n").map_err(io(&jsonl))?;
        let csv = self.dir.join("evals.csv");
        writeln!(
            self.evals_csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.step,
            r.success_rate,
            r.mean_return,
            mean_length(&r.episode_lengths),
            r.stochastic_success_rate,
            r.stochastic_mean_return,
            mean_length(&r.stochastic_episode_lengths),
            r.episodes,
            serde_json::to_value(r.protocol)
                .ok()
                .and_then(|v| v.as_str().map(str::to_owned))
                .unwrap_or_default(),
            r.seed,
            r.evaluator_id,
            r.wall_s,
            r.snapshot_unix_ms,
            r.started_unix_ms
        )
        .map_err(io(&csv))
    }
}

/// What the recorder did, returned when it stops.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct RecorderSummary {
    /// Per run: (evaluations recorded, duplicates ignored, score of the last 5).
    pub runs: BTreeMap<Id, (usize, u32, Option<f64>)>,
    pub dropped_messages: u64,
}

/// The plot of one run.
pub fn plot_run(dir: &Path, run: &Id, view: &RunView) -> Result<PathBuf> {
    let path = dir.join("curve.png");
    let what = match view.score_by() {
        ScoreBy::Success => "success rate",
        ScoreBy::Return => "average return",
    };
    let title = match &view.metrics {
        Some(m) => format!("{run}: {what} ({} steps)", m.total_steps),
        None => format!("{run}: {what}"),
    };
    learning_curves(
        &path,
        &title,
        &[
            Series {
                label: "deterministic (mean action)".into(),
                points: view.curve(),
            },
            Series {
                label: "stochastic (sampled actions)".into(),
                points: view.stochastic_curve(),
            },
        ],
    )?;
    Ok(path)
}

/// Runs the recorder until `stop` is set (or, with `exit_when_complete`, until every run it
/// has seen is complete).
pub fn run(cfg: &RecorderConfig, stop: Arc<AtomicBool>) -> Result<RecorderSummary> {
    let session = mcp_bus::open_client(&cfg.router)?;
    let me = mcp_bus::default_node_id("recorder");
    let part = cfg.run.as_ref().map_or("*".to_owned(), |r| r.to_string());
    let metrics_key = keys::metrics(cfg.run.as_ref());
    let eval_key = keys::eval_result(cfg.run.as_ref(), None);
    let (tx, rx) = mpsc::channel::<Event>();
    let dropped = Arc::new(std::sync::atomic::AtomicU64::new(0));
    // Decoded samples go to the loop; anything else is counted and logged.
    let forward =
        |decode: fn(&str, Vec<u8>) -> std::result::Result<Event, mcp_bus::samples::SampleError>| {
            let (tx, dropped) = (tx.clone(), dropped.clone());
            move |key: &str, bytes: Vec<u8>| match decode(key, bytes) {
                Ok(ev) => {
                    let _ = tx.send(ev);
                }
                Err(e) => {
                    dropped.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(%key, "dropping message: {e}");
                }
            }
        };
    let _subs = [
        mcp_bus::subscribe(&session, &metrics_key, forward(metrics_event))?,
        mcp_bus::subscribe(&session, &eval_key, forward(eval_event))?,
    ];
    let _queryable = {
        let tx = tx.clone();
        mcp_bus::declare_queryable(&session, &eval_key, move |q| {
            let _ = tx.send(Event::Query(q));
        })?
    };
    let _token = mcp_bus::declare_alive(&session, NodeRole::Recorder, &me)?;
    // Results published while the recorder was down (or while its router link was), still
    // held by the evaluators, and the learners' latest metrics: asked for on a thread, so the
    // loop below answers queries (from the runs loaded first) at once.
    let catch_up = || {
        let (session, tx, run) = (session.clone(), tx.clone(), cfg.run.clone());
        std::thread::spawn(move || {
            let h = mcp_bus::ask_history(&session, run.as_ref(), Duration::from_secs(2));
            for (m, bytes) in h.metrics {
                let _ = tx.send(Event::Metrics(m, bytes));
            }
            for (r, bytes) in h.results {
                let _ = tx.send(Event::Eval(r, bytes));
            }
        })
    };
    let mut catch_ups = vec![catch_up()];
    let _link = {
        let tx = tx.clone();
        mcp_bus::watch_link(&session, move |ev| match ev {
            mcp_bus::LinkEvent::Lost => {
                tracing::warn!(
                    "recorder lost the router; it asks again for what it missed once it is back"
                );
            }
            mcp_bus::LinkEvent::Regained { .. } => {
                let _ = tx.send(Event::Regained);
            }
        })?
    };
    tracing::info!(dir = %cfg.dir.display(), runs = %part, "recorder ready");

    let mut views = Views::default();
    let mut files: BTreeMap<Id, RunFiles> = BTreeMap::new();
    // Runs recorded before (a restarted recorder, a resumed run) are loaded now, so that the
    // results they hold are answered to evaluators from the start.
    let known: Vec<Id> = match &cfg.run {
        Some(r) => vec![r.clone()],
        None => std::fs::read_dir(&cfg.dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.path().join("evals.jsonl").exists())
            .filter_map(|e| Id::new(e.file_name().to_string_lossy().into_owned()).ok())
            .collect(),
    };
    let plot_every = Duration::from_secs_f64(cfg.plot_every_s.max(0.0));
    let open = |run: &Id, files: &mut BTreeMap<Id, RunFiles>, views: &mut Views| -> Result<()> {
        if !files.contains_key(run) {
            let (f, previous) = RunFiles::open(&cfg.dir, run)?;
            let v = views.run(run);
            for r in previous {
                v.add_eval(r);
            }
            v.duplicate_evals = 0;
            files.insert(run.clone(), f);
        }
        Ok(())
    };
    for run in &known {
        open(run, &mut files, &mut views)?;
    }
    loop {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Event::Metrics(m, bytes)) => {
                let run = m.run_id.clone();
                open(&run, &mut files, &mut views)?;
                let repeat = views.run(&run).metrics.as_ref().is_some_and(|old| {
                    (old.step, &old.phase, old.wall_s) == (m.step, &m.phase, m.wall_s)
                });
                if repeat {
                    continue; // re-sent after a reconnection, or answered to a catch-up
                }
                if let Some(f) = files.get_mut(&run) {
                    let p = f.dir.join("metrics.jsonl");
                    f.metrics.write_all(&bytes).map_err(io(&p))?;
                    f.metrics.write_all(b"\n").map_err(io(&p))?;
                    if m.phase == "done" {
                        f.dirty_since.get_or_insert_with(Instant::now);
                    }
                }
                views.run(&run).set_metrics(m);
            }
            Ok(Event::Eval(r, bytes)) => {
                let run = r.run_id.clone();
                open(&run, &mut files, &mut views)?;
                let (step, by) = (r.step, r.evaluator_id.clone());
                if views.run(&run).add_eval(r.clone()) {
                    if let Some(f) = files.get_mut(&run) {
                        f.write_eval(&r, &bytes)?;
                        f.dirty_since.get_or_insert_with(Instant::now);
                    }
                    tracing::info!(%run, step, success = r.success_rate, evaluator = %by, "recorded evaluation");
                } else {
                    tracing::debug!(%run, step, evaluator = %by, "duplicate evaluation ignored");
                }
            }
            Ok(Event::Query(q)) => {
                for (run, v) in &views.runs {
                    for r in v.evals.values() {
                        let key = keys::eval_result(Some(run), Some(r.step));
                        let Ok(ke) = zenoh::key_expr::KeyExpr::try_from(key) else {
                            continue;
                        };
                        if q.key_expr().intersects(&ke)
                            && let Ok(b) = codec::encode_json(r)
                        {
                            let _ = q.reply(ke, b).wait();
                        }
                    }
                }
            }
            Ok(Event::Regained) => {
                tracing::warn!("recorder reconnected to the router; asking for what it missed");
                catch_ups.push(catch_up());
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        // Redraw plots that changed, at most every `plot_every`, and announce completions.
        for (run, f) in &mut files {
            let view = views.run(run);
            let complete = view.is_complete();
            let due = f.dirty_since.is_some_and(|t| t.elapsed() >= plot_every)
                || (complete && !f.plotted_complete);
            if !due {
                continue;
            }
            f.dirty_since = None;
            let path = match plot_run(&f.dir, run, view) {
                Ok(p) => p,
                Err(e) => {
                    // Records matter more than pictures: keep recording.
                    tracing::error!(%run, "plot not updated: {e}");
                    continue;
                }
            };
            if complete && !f.plotted_complete {
                f.plotted_complete = true;
                let (k, unit) = match view.score_by() {
                    ScoreBy::Success => (100.0, " %"),
                    ScoreBy::Return => (1.0, " return"),
                };
                println!(
                    "run {run} complete: score {:.1}{unit} deterministic, {:.1}{unit} stochastic (mean of the last 5 of {} evaluations); plot {}",
                    k * view.score(5).unwrap_or(0.0),
                    k * view.stochastic_score(5).unwrap_or(0.0),
                    view.evals.len(),
                    path.display()
                );
            }
        }
        if cfg.exit_when_complete
            && !views.runs.is_empty()
            && views.runs.values().all(RunView::is_complete)
        {
            break;
        }
    }
    for c in catch_ups {
        let _ = c.join();
    }
    // Final plots for anything that changed since the last redraw.
    for (run, f) in &mut files {
        if f.dirty_since.is_some()
            && let Err(e) = plot_run(&f.dir, run, views.run(run))
        {
            tracing::error!(%run, "final plot not written: {e}");
        }
    }
    let summary = RecorderSummary {
        runs: views
            .runs
            .iter()
            .map(|(id, v)| (id.clone(), (v.evals.len(), v.duplicate_evals, v.score(5))))
            .collect(),
        dropped_messages: dropped.load(Ordering::Relaxed),
    };
    session
        .close()
        .wait()
        .map_err(|e| mcp_bus::BusError::op("close", "", e))?;
    Ok(summary)
}
