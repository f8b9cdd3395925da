//! `mcp watch`: a compact live table of runs (phase, step, steps/s, losses, latest and best
//! success, which evaluator is doing what), redrawn in place on a terminal; one line per
//! event when the output is not a terminal; or every message as a JSON line with `--json`.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::time::{Duration, Instant};

use mcp_proto::codec;
use mcp_proto::keys::{self, Id, NodeRole};
use mcp_proto::msg::{EvalResult, Heartbeat, ScoreBy, SweepProgress, TrainingMetrics};
use zenoh::Wait;

use crate::view::{RunView, Views};
use crate::{RecorderError, Result, decode_eval, decode_metrics};
use mcp_bus::samples::SampleError;

#[derive(Debug, Clone)]
pub struct WatchConfig {
    pub router: String,
    /// Watch one run; `None`: every run.
    pub run: Option<Id>,
    /// Print every message as a JSON line instead of the table.
    pub json: bool,
    /// Exit once every watched run is complete (training done, every snapshot evaluated).
    pub until_complete: bool,
    /// Give up after this long (exit status says whether the runs completed).
    pub timeout: Option<Duration>,
}

enum Event {
    Metrics(TrainingMetrics, Vec<u8>),
    Eval(EvalResult, Vec<u8>),
    Beat(Heartbeat),
    Sweep(SweepProgress, Vec<u8>),
}

/// What watching ended with.
#[derive(Debug)]
pub struct WatchEnd {
    pub views: Views,
    /// Every watched run completed (only meaningful with `until_complete`).
    pub complete: bool,
}

fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

/// A result's deterministic (or stochastic) score as shown: success in %, or the return for
/// a task scored by return.
fn score_text(r: &EvalResult, stochastic: bool) -> String {
    let x = if stochastic {
        r.score_by.stochastic(r)
    } else {
        r.score_by.deterministic(r)
    };
    match r.score_by {
        ScoreBy::Success => pct(x),
        ScoreBy::Return => format!("{x:.1}"),
    }
}

/// The names of the values shown in the table: MCP's key losses when present, else the
/// first four (baselines name theirs differently).
fn shown_values(m: &TrainingMetrics) -> Vec<(String, f64)> {
    let preferred = ["q_model", "bc", "e1", "e2"];
    let mut out: Vec<(String, f64)> = preferred
        .iter()
        .filter_map(|k| m.values.get(*k).map(|v| ((*k).to_owned(), *v)))
        .collect();
    if out.is_empty() {
        out = m
            .values
            .iter()
            .take(4)
            .map(|(k, v)| (k.clone(), *v))
            .collect();
    }
    out
}

/// One line of a sweep's progress.
pub fn sweep_line(p: &SweepProgress) -> String {
    format!(
        "sweep {}: {}/{} done, {} running, {} pending, {} failed; best {}; ETA {}",
        p.sweep_id,
        p.done,
        p.total,
        p.leased,
        p.pending,
        p.failed,
        match (&p.best_trial, p.best_score) {
            (Some(t), Some(s)) => format!("{} ({t})", pct(s)),
            _ => "-".into(),
        },
        p.eta_s
            .map_or("-".into(), |s| format!("{:.0} min", s / 60.0))
    )
}

/// The table's lines for the current state.
pub fn table(
    views: &Views,
    beats: &BTreeMap<Id, Heartbeat>,
    sweeps: &BTreeMap<Id, SweepProgress>,
) -> Vec<String> {
    let mut lines: Vec<String> = sweeps.values().map(sweep_line).collect();
    lines.push(format!(
        "{:<28} {:<12} {:>15} {:>8} {:>6} {:>16} {:>8}  {}",
        "run", "phase", "step", "steps/s", "evals", "latest det (sto)", "best det", "losses"
    ));
    for (id, v) in &views.runs {
        let (phase, step, sps, vals) = match &v.metrics {
            Some(m) => (
                m.phase.clone(),
                format!("{}/{}", m.step, m.total_steps),
                format!("{:.1}", m.steps_per_s),
                shown_values(m)
                    .iter()
                    .map(|(k, x)| format!("{k} {x:.3}"))
                    .collect::<Vec<_>>()
                    .join("  "),
            ),
            None => ("?".into(), "?".into(), "-".into(), String::new()),
        };
        let latest = v.latest().map_or("-".into(), |r| {
            format!(
                "{} ({})@{}",
                score_text(r, false),
                score_text(r, true),
                r.step
            )
        });
        let best = v.best().map_or("-".into(), |r| score_text(r, false));
        let evals = match v.missing_evals() {
            Some(missing) => format!("{}/{}", v.evals.len(), v.evals.len() + missing.len()),
            None => v.evals.len().to_string(),
        };
        lines.push(format!(
            "{:<28} {:<12} {:>15} {:>8} {:>6} {:>16} {:>8}  {}",
            id.as_str(),
            phase,
            step,
            sps,
            evals,
            latest,
            best,
            vals
        ));
    }
    let now = mcp_bus::unix_ms();
    for (id, b) in beats {
        if now.saturating_sub(b.unix_ms) < 10_000 {
            lines.push(format!("  {} {id}: {}", b.role.as_str(), b.status));
        }
    }
    lines
}

fn one_line(ev: &Event) -> Option<String> {
    match ev {
        Event::Eval(r, _) => Some(format!(
            "{} step {:>7}: success {:>6} deterministic, {:>6} stochastic (return {:.1} / {:.1}, {} episodes, by {})",
            r.run_id,
            r.step,
            pct(r.success_rate),
            pct(r.stochastic_success_rate),
            r.mean_return,
            r.stochastic_mean_return,
            r.episodes,
            r.evaluator_id
        )),
        Event::Metrics(m, _) if m.phase == "done" => Some(format!(
            "{}: training done ({} steps, {:.1} steps/s)",
            m.run_id, m.total_steps, m.steps_per_s
        )),
        _ => None,
    }
}

fn stdout_err(e: std::io::Error) -> RecorderError {
    RecorderError::Io {
        path: "<stdout>".into(),
        source: e,
    }
}

/// Replaces the `drawn` lines printed last with `lines`; returns how many are on screen now.
fn redraw(out: &mut dyn Write, drawn: usize, lines: &[String]) -> Result<usize> {
    if drawn > 0 {
        write!(out, "\x1b[{drawn}A\x1b[J").map_err(stdout_err)?;
    }
    writeln!(out, "{}", lines.join("\n")).map_err(stdout_err)?;
    out.flush().map_err(stdout_err)?;
    Ok(lines.len())
}

/// Watches until `stop`, the timeout, or (with `until_complete`) completion.
pub fn watch(cfg: &WatchConfig, stop: Arc<AtomicBool>, out: &mut dyn Write) -> Result<WatchEnd> {
    let session = mcp_bus::open_client(&cfg.router)?;
    let metrics_key = keys::metrics(cfg.run.as_ref());
    let eval_key = keys::eval_result(cfg.run.as_ref(), None);
    let beat_key = keys::heartbeat(None);
    let sweep_key = keys::sweep_progress(None);
    let (tx, rx) = mpsc::channel::<Event>();
    let mut subs = Vec::new();
    for (key, kind) in [
        (&metrics_key, 0u8),
        (&eval_key, 1),
        (&beat_key, 2),
        (&sweep_key, 3),
    ] {
        let tx = tx.clone();
        subs.push(mcp_bus::subscribe(&session, key, move |k, bytes| {
            let ev = match kind {
                0 => decode_metrics(k, &bytes).map(|m| Event::Metrics(m, bytes)),
                1 => decode_eval(k, &bytes).map(|r| Event::Eval(r, bytes)),
                3 => codec::decode_json::<SweepProgress>(&bytes)
                    .map(|p| Event::Sweep(p, bytes))
                    .map_err(SampleError::from),
                _ => codec::decode_json::<Heartbeat>(&bytes)
                    .map(Event::Beat)
                    .map_err(SampleError::from),
            };
            match ev {
                Ok(ev) => {
                    let _ = tx.send(ev);
                }
                Err(e) => tracing::debug!(key = %k, "ignoring message: {e}"),
            }
        })?);
    }
    let _token = mcp_bus::declare_alive(
        &session,
        NodeRole::Watcher,
        &mcp_bus::default_node_id("watch"),
    )?;
    // History: results already published (answered by the recorder and the evaluators) and
    // the learners' latest metrics (answered by the learners).
    let ask_history = |tx: &mpsc::Sender<Event>| {
        let h = mcp_bus::ask_history(&session, cfg.run.as_ref(), Duration::from_secs(2));
        for (r, bytes) in h.results {
            let _ = tx.send(Event::Eval(r, bytes));
        }
        for (m, bytes) in h.metrics {
            let _ = tx.send(Event::Metrics(m, bytes));
        }
    };
    ask_history(&tx);
    // After the router link comes back, ask again: what was published meanwhile is lost.
    let (_link, regained) = mcp_bus::watch_regained(&session)?;
    let mut last_history = Instant::now();

    let tty = !cfg.json && std::io::stdout().is_terminal();
    let t0 = Instant::now();
    let mut views = Views::default();
    let mut beats: BTreeMap<Id, Heartbeat> = BTreeMap::new();
    let mut sweeps: BTreeMap<Id, SweepProgress> = BTreeMap::new();
    let mut drawn = 0usize;
    let mut last_draw = Instant::now() - Duration::from_secs(60);
    let mut last_progress = Instant::now();
    let w =
        |out: &mut dyn Write, s: &str| -> Result<()> { writeln!(out, "{s}").map_err(stdout_err) };
    let complete = loop {
        let done = !views.runs.is_empty()
            && views.runs.values().all(RunView::is_complete)
            && cfg.run.as_ref().is_none_or(|r| views.runs.contains_key(r));
        if cfg.until_complete && done {
            break true;
        }
        if stop.load(Ordering::SeqCst) || cfg.timeout.is_some_and(|t| t0.elapsed() >= t) {
            break done;
        }
        // A run that finished training but lacks results may have had them published before
        // this watcher subscribed (a resumed run, a recorder that was busy): ask again.
        if regained.swap(false, Ordering::SeqCst)
            || last_history.elapsed() >= Duration::from_secs(5)
                && views
                    .runs
                    .values()
                    .any(|v| v.is_done_training() && !v.is_complete())
        {
            last_history = Instant::now();
            ask_history(&tx);
        }
        let ev = match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(ev) => Some(ev),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => break done, // (tx is held: not reached)
        };
        if let Some(ev) = ev {
            if cfg.json {
                let bytes = match &ev {
                    Event::Metrics(_, b) | Event::Eval(_, b) | Event::Sweep(_, b) => {
                        Some(b.clone())
                    }
                    Event::Beat(_) => None,
                };
                if let Some(b) = bytes {
                    w(out, &String::from_utf8_lossy(&b))?;
                }
            } else if !tty && let Some(line) = one_line(&ev) {
                w(out, &line)?;
            }
            match ev {
                Event::Metrics(m, _) => views.run(&m.run_id.clone()).set_metrics(m),
                Event::Eval(r, _) => {
                    views.run(&r.run_id.clone()).add_eval(r);
                }
                Event::Beat(b) => {
                    beats.insert(b.node_id.clone(), b);
                }
                Event::Sweep(p, _) => {
                    let changed = sweeps
                        .get(&p.sweep_id)
                        .is_none_or(|old| (old.done, old.failed) != (p.done, p.failed));
                    if changed && !tty && !cfg.json {
                        w(out, &sweep_line(&p))?;
                    }
                    sweeps.insert(p.sweep_id.clone(), p);
                }
            }
        }
        if tty && last_draw.elapsed() >= Duration::from_millis(500) {
            last_draw = Instant::now();
            drawn = redraw(out, drawn, &table(&views, &beats, &sweeps))?;
        } else if !tty && !cfg.json && last_progress.elapsed() >= Duration::from_secs(30) {
            last_progress = Instant::now();
            for v in views.runs.values() {
                if let Some(m) = &v.metrics {
                    w(
                        out,
                        &format!(
                            "{}: {} step {}/{} ({:.1} steps/s)",
                            m.run_id, m.phase, m.step, m.total_steps, m.steps_per_s
                        ),
                    )?;
                }
            }
        }
    };
    if tty {
        redraw(out, drawn, &table(&views, &beats, &sweeps))?;
    }
    drop(subs);
    let _ = session.close().wait();
    Ok(WatchEnd { views, complete })
}
