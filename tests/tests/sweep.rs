//! A sweep over a real router: coordinator, two workers and an evaluator as processes, on a
//! tiny grid (2 λ1 × 2 datasets × 2 seeds, one dataset missing so its trials fail). One
//! worker is SIGKILLed mid-trial, then the coordinator and the other worker together (the
//! whole sweep stops) and the coordinator is resumed with a fresh worker; every trial ends
//! exactly once, nothing finished runs again, the stopped sweep's lease costs no attempt,
//! and failures are retried a bounded number of times.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use mcp_integration::{Proc, mcp, router, small_dataset, wait_until};
use mcp_proto::msg::ParamValue;
use mcp_sweep::state::{Event, Journal, Status};

fn log_has(path: &Path, needle: &str) -> bool {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .contains(needle)
}

fn journal_events(path: &Path) -> Vec<Event> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

#[test]
fn sweep_survives_worker_and_coordinator_kills() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, _prefs) = small_dataset(dir);
    let (_router, endpoint) = router(dir);
    let spec = dir.join("tiny.toml");
    std::fs::write(
        &spec,
        format!(
            r#"
id = "tiny"
seeds = [0, 1]
[fixed]
task = "drawer-open"
preferences = 120
snapshot_every = 20
"mcp.steps" = 40
"reward.epochs" = 3
"dynamics.max_epochs" = 1
"mcp.model_update_period" = 5
"mcp.batch" = 64
"mcp.e1_batch" = 32
[grid]
"mcp.lambda1" = [0.3, 3.0]
[[coupled.data]]
data = "{data}"
[[coupled.data]]
data = "{missing}"
"#,
            missing = dir.join("missing.npz").display()
        ),
    )
    .unwrap();
    // Invalid sweep files are refused with the problem named.
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "id = \"x\"\nseeds = [0]\n[grid]\nlambda = [1.0]\n").unwrap();
    let o = mcp()
        .args(["sweep", "plan", &bad.display().to_string()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown field `lambda`"));

    let sdir = dir.join("sweep");
    let sd = sdir.display().to_string();
    let coord_args = |cmd: &str| -> Vec<String> {
        let mut v: Vec<String> = vec!["sweep".into(), cmd.into()];
        if cmd == "start" {
            v.push(spec.display().to_string());
        }
        v.extend(
            [
                "--dir",
                &sd,
                "--router",
                &endpoint,
                "--lease-ms",
                "4000",
                "--max-attempts",
                "2",
                "--exit-when-finished",
            ]
            .map(String::from),
        );
        v
    };
    let c1_log = dir.join("coord1.log");
    let a: Vec<String> = coord_args("start");
    let mut coord = Proc::spawn(&a.iter().map(String::as_str).collect::<Vec<_>>(), &c1_log);
    let _ev = Proc::spawn(
        &[
            "evaluator",
            "--router",
            &endpoint,
            "--episodes",
            "2",
            "--envs-per-worker",
            "2",
        ],
        &dir.join("ev.log"),
    );
    let worker = |id: &str| {
        Proc::spawn(
            &[
                "worker",
                "--router",
                &endpoint,
                "--sweep",
                "tiny",
                "--id",
                id,
                "--dir",
                &sd,
                "--threads",
                "1",
                "--eval-timeout-s",
                "120",
            ],
            &dir.join(format!("{id}.log")),
        )
    };
    let mut w1 = worker("w1");
    let mut w2 = worker("w2");

    // Kill w1 while it runs a trial whose learner has started: one of w1's leases (the
    // coordinator logs `<trial>: leased to w1`) whose learner.log says the learner is up.
    let w1_running = || -> Option<std::path::PathBuf> {
        std::fs::read_to_string(&c1_log)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| {
                l.strip_suffix(" (attempt 1)")
                    .and_then(|l| l.strip_suffix(": leased to w1"))
            })
            .map(|trial| sdir.join("trials").join(trial).join("learner.log"))
            .find(|log| log_has(log, "learner starting"))
    };
    wait_until(Duration::from_secs(180), || w1_running().is_some());
    let w1_log = w1_running().unwrap();
    w1.kill();
    wait_until(Duration::from_secs(30), || {
        log_has(&c1_log, "worker w1 gone")
    });
    // Its learner noticed (stdin EOF) and exited instead of training on as an orphan.
    wait_until(Duration::from_secs(30), || {
        log_has(&w1_log, "stdin closed (its worker is gone)")
    });

    // Once at least one trial is done and w2 holds a lease, stop the whole sweep: the
    // coordinator, then w2 (so no live coordinator sees w2 go). Resume it with a fresh worker.
    wait_until(Duration::from_secs(300), || log_has(&c1_log, "done by"));
    let w2_lease = || {
        let (_, st) = Journal::open(&sdir.join("journal.jsonl")).ok()?;
        st.trials.values().find_map(|t| match &t.status {
            Status::Leased {
                lease_id, worker, ..
            } if worker.as_str() == "w2" => Some(lease_id.clone()),
            _ => None,
        })
    };
    wait_until(Duration::from_secs(120), || w2_lease().is_some());
    coord.kill();
    w2.kill();
    let stopped_lease = w2_lease().expect("w2's lease, journaled before the stop");
    let before: Vec<Event> = journal_events(&sdir.join("journal.jsonl"));
    let done_before: Vec<String> = before
        .iter()
        .filter_map(|e| match e {
            Event::Done { trial, .. } => Some(trial.to_string()),
            _ => None,
        })
        .collect();
    assert!(!done_before.is_empty());
    std::thread::sleep(Duration::from_secs(2));
    let c2_log = dir.join("coord2.log");
    let a: Vec<String> = coord_args("resume");
    let mut coord2 = Proc::spawn(&a.iter().map(String::as_str).collect::<Vec<_>>(), &c2_log);
    let _w3 = worker("w3");
    coord2.wait_success(Duration::from_secs(600), &c2_log);

    // The journal replays to a finished sweep: 4 good trials done, 4 failed after 2 attempts.
    let (_, state) = Journal::open(&sdir.join("journal.jsonl")).unwrap();
    assert_eq!(state.trials.len(), 8);
    let events = journal_events(&sdir.join("journal.jsonl"));
    let mut done_count: BTreeMap<String, usize> = BTreeMap::new();
    for e in &events {
        if let Event::Done { trial, .. } = e {
            *done_count.entry(trial.to_string()).or_default() += 1;
        }
    }
    for (id, t) in &state.trials {
        let good = !t.spec.params["data"]
            .clone()
            .eq(&mcp_proto::msg::ParamValue::Str(
                dir.join("missing.npz").display().to_string(),
            ));
        if good {
            assert!(
                matches!(t.status, Status::Done { .. }),
                "{id}: {:?}",
                t.status
            );
            assert_eq!(
                done_count.get(id.as_str()),
                Some(&1),
                "{id} finished more than once"
            );
            // The trial reached its learner as a typed run file holding the config the spec
            // resolves, and the learner trained with exactly that config.
            let tdir = sdir.join("trials").join(id.as_str());
            let run = mcp_learner_node::RunSpec::load(&tdir.join("trial.toml")).unwrap();
            let want = mcp_sweep::spec::learner_config(&t.spec.params, t.spec.seed).unwrap();
            assert_eq!(run.learner, want, "{id}: the run file's config");
            assert_eq!(run.learner.seed, t.spec.seed);
            let used = std::fs::read_to_string(tdir.join("config.toml")).unwrap();
            let used = mcp_learner::LearnerConfig::default()
                .apply(Some(&used), &[])
                .unwrap();
            assert_eq!(used, want, "{id}: the config it trained with");
        } else {
            let Status::Failed { reason } = &t.status else {
                panic!("{id}: {:?}", t.status)
            };
            assert_eq!(t.charged(), 2, "bounded retries");
            assert!(reason.contains("gen-prefs failed"), "{reason}");
        }
    }
    // Nothing that was done before the coordinator died was leased again.
    for trial in &done_before {
        let leases_after_done = events
            .iter()
            .skip_while(|e| !matches!(e, Event::Done { trial: t, .. } if t.as_str() == trial))
            .filter(|e| matches!(e, Event::Leased { trial: t, .. } if t.as_str() == trial))
            .count();
        assert_eq!(leases_after_done, 0, "{trial} ran again after it was done");
    }
    // The lease w2 held when the sweep stopped went back to pending at no cost.
    assert!(
        events
            .iter()
            .any(|e| matches!(e, Event::Released { lease_id, reason, .. }
            if *lease_id == stopped_lease && reason.contains("the sweep resumed"))),
        "{stopped_lease} released"
    );
    assert!(log_has(&c2_log, "no attempt charged"));
    // w1's trial went back to pending when it died, and was finished by another worker.
    assert!(
        events.iter().any(
            |e| matches!(e, Event::Returned { reason, .. } if reason.contains("w1 disappeared"))
        )
    );
    // Results were written.
    let md = std::fs::read_to_string(sdir.join("results.md")).unwrap();
    assert!(
        md.contains("| data \\ mcp.lambda1 |") || md.contains("mcp.lambda1"),
        "{md}"
    );
    let csv = std::fs::read_to_string(sdir.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 9);
}

/// `mcp sweep report` on a real journal (the committed lever-pull part of an earlier Table 2
/// run): the comparison gets the paper's average rank, and the line layout of Figure 1a
/// (success against the preference count) a JSON file and a plot per task.
#[test]
fn report_writes_average_ranks_and_the_line_layout_from_a_real_journal() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("table2");
    std::fs::create_dir_all(&dir).unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../docs/results/journals/old-protocol/table2-lever-pull");
    for f in ["journal.jsonl", "spec.toml"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let (cmp, lines) = (tmp.path().join("t2.json"), tmp.path().join("lines.json"));
    let out = mcp()
        .args(["sweep", "report", "--dir"])
        .arg(&dir)
        .arg("--comparison-out")
        .arg(&cmp)
        .arg("--lines-out")
        .arg(&lines)
        .args(["--x", "preferences"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cmp).unwrap()).unwrap();
    let ranks = &j["average_rank"];
    assert_eq!(ranks["rows_ranked"], 2, "{ranks}");
    // Four of its five algorithms ranked in each row, Oracle being the paper's reference
    // ("—"): the ranks of a row sum to 1 + … + 4 = 10.
    for g in ["500", "1000", "all"] {
        assert!(ranks[g].get("oracle").is_none(), "{g}: {ranks}");
        let sum: f64 = ranks[g]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_f64().unwrap())
            .sum();
        assert!((sum - 10.0).abs() < 1e-9, "{g}: {ranks}");
    }
    let l: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&lines).unwrap()).unwrap();
    assert_eq!(l["x"], "preferences");
    assert_eq!(l["entries"].as_array().unwrap().len(), 10);
    let png = std::fs::read(dir.join("lines-lever-pull.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let md = std::fs::read_to_string(dir.join("results.md")).unwrap();
    assert!(md.contains("| average rank (500) |"), "{md}");
    // Each algorithm's step count, from its trials' resolved configs (mcp.steps for MCP,
    // iql.steps for the baselines).
    for alg in ["oracle", "mr", "ipl", "pt", "mcp"] {
        assert_eq!(j["steps"][alg], 10000, "{}", j["steps"]);
    }
    // The budget layout wants configurations that differ only in their budget: this
    // journal varies the preference count at one budget, so it is refused, clearly.
    let out = mcp()
        .args(["sweep", "report", "--dir"])
        .arg(&dir)
        .arg("--budget-out")
        .arg(tmp.path().join("budget.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("--budget-out") && err.contains("several configurations"),
        "{err}"
    );
}

/// `sweep start --reuse`: every trial of a new sweep that a committed journal (the budget
/// sweep's Oracle and MR part on drawer-open) already ran, with the same seed and params,
/// takes that result without a lease, the journal says where it came from, and the sweep
/// finishes without a worker. A trial of other params (Oracle at 30k) is not taken.
#[test]
fn a_sweep_reuses_the_trials_another_sweep_ran_with_the_same_seed_and_params() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let src = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../docs/results/journals/budget-drawer-open-oracle-mr");
    let fixed = r#"
[fixed]
task = "drawer-open"
data = "data/drawer-open/dataset.npz"
preferences = 1000
snapshot_every = 1250
"reward.epochs" = 100
"dynamics.max_epochs" = 10
"pt.epochs" = 20
"#;
    let runs = |steps: &[u32]| -> String {
        let mut s = String::new();
        for alg in ["oracle", "mr"] {
            for n in steps {
                s += &format!(
                    "[[coupled.run]]\nalgorithm = \"{alg}\"\n\"mcp.steps\" = {n}\n\"iql.steps\" = {n}\n"
                );
            }
        }
        s
    };
    let (_router, endpoint) = router(dir);
    let start = |name: &str, steps: &[u32]| {
        let spec = dir.join(format!("{name}.toml"));
        std::fs::write(
            &spec,
            format!("id = \"{name}\"\nseeds = [0, 1, 2]\n{fixed}{}", runs(steps)),
        )
        .unwrap();
        let sdir = dir.join(name);
        let log = dir.join(format!("{name}.log"));
        let p = Proc::spawn(
            &[
                "sweep",
                "start",
                &spec.display().to_string(),
                "--dir",
                &sdir.display().to_string(),
                "--router",
                &endpoint,
                "--exit-when-finished",
                "--reuse",
                &src.display().to_string(),
            ],
            &log,
        );
        (p, sdir, log)
    };

    // Oracle and MR at 20k on seeds 0–2: all six ran in the budget sweep (c002, c008).
    let (mut p, sdir, log) = start("whole", &[20_000]);
    p.wait_success(Duration::from_secs(60), &log);
    assert!(log_has(&log, "reused 6 trial(s) done in sweep budget"));
    let events = journal_events(&sdir.join("journal.jsonl"));
    assert!(!events.iter().any(|e| matches!(e, Event::Leased { .. })));
    let source = Journal::read(&src.join("journal.jsonl")).unwrap();
    let state = Journal::read(&sdir.join("journal.jsonl")).unwrap();
    assert!(state.is_finished());
    for t in state.trials.values() {
        let Status::Done {
            scores,
            reused_from: Some((sweep, trial)),
            ..
        } = &t.status
        else {
            panic!("{}: {:?}", t.spec.trial_id, t.status)
        };
        assert_eq!(sweep.as_str(), "budget");
        let there = &source.trials[trial];
        assert_eq!(
            (there.spec.seed, &there.spec.params),
            (t.spec.seed, &t.spec.params)
        );
        let Status::Done { scores: s, .. } = &there.status else {
            panic!()
        };
        assert_eq!(scores, s);
    }
    let csv = std::fs::read_to_string(sdir.join("results.csv")).unwrap();
    assert_eq!(csv.matches(",reused,").count(), 6, "{csv}");

    // At 30k no trial matches: nothing is reused and all twelve wait for a worker.
    let (mut p, sdir, log) = start("longer", &[20_000, 30_000]);
    wait_until(Duration::from_secs(60), || {
        log_has(&log, "trials (6 done, 0 failed, 0 leased, 6 pending)")
    });
    p.signal("TERM");
    wait_until(Duration::from_secs(30), || !p.is_running());
    let state = Journal::read(&sdir.join("journal.jsonl")).unwrap();
    assert_eq!(state.progress().done, 6);
    assert!(state.trials.values().all(|t| match &t.status {
        Status::Done { .. } => t.spec.params["iql.steps"] == ParamValue::Int(20_000),
        s => *s == Status::Pending,
    }));
}

/// `mcp sweep plan … | head`: a reader that stops early ends the plan quietly (exit 0, no
/// panic on the broken pipe). The pipe's read end is closed before the plan is written.
#[test]
fn a_plan_read_in_part_ends_quietly() {
    let spec = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/sweeps/table2.toml");
    let mut child = mcp()
        .args(["sweep", "plan"])
        .arg(&spec)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
