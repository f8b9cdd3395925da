//! Faults of the network itself. A router killed with SIGKILL mid-run and restarted loses
//! nothing: every scheduled snapshot — those published while it was down included — is
//! evaluated exactly once by two evaluators, and the recorder sees the run complete.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use mcp_integration::{Proc, free_port, jsonl_steps, router_at, small_dataset, wait_until};

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// Steps an evaluator says it evaluated: its stdout lines `<run> step N: …`.
fn evaluated_steps(log: &Path, run: &str) -> Vec<u64> {
    read(log)
        .lines()
        .filter_map(|l| l.strip_prefix(&format!("{run} step ")))
        .filter_map(|rest| rest.split(':').next()?.trim().parse().ok())
        .collect()
}

#[test]
fn router_killed_and_restarted_mid_run_loses_no_evaluation() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, prefs) = small_dataset(dir);
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut router = router_at(port, &dir.join("router-1.log"));
    let run = "restart-test";
    let (steps, every) = (1500u64, 100u64);
    let rec_log = dir.join("recorder.log");
    let mut recorder = Proc::spawn(
        &[
            "recorder",
            "--router",
            &endpoint,
            "--dir",
            &dir.join("runs").display().to_string(),
            "--run",
            run,
            "--exit-when-complete",
        ],
        &rec_log,
    );
    let ev_logs = [dir.join("ev-a.log"), dir.join("ev-b.log")];
    let _evaluators: Vec<Proc> = ["ev-a", "ev-b"]
        .iter()
        .zip(&ev_logs)
        .map(|(id, log)| {
            Proc::spawn(
                &[
                    "evaluator",
                    "--router",
                    &endpoint,
                    "--id",
                    id,
                    "--run",
                    run,
                    "--episodes",
                    "2",
                    "--envs-per-worker",
                    "2",
                    "--seed",
                    "4",
                ],
                log,
            )
        })
        .collect();
    for log in &ev_logs {
        wait_until(Duration::from_secs(120), || {
            read(log).contains("evaluator ready")
        });
    }
    let learner_log = dir.join("learner.log");
    let _learner = Proc::spawn(
        &[
            "train",
            "--algorithm",
            "oracle",
            "--data",
            &data,
            "--prefs",
            &prefs,
            "--task",
            "drawer-open",
            "--run-dir",
            &dir.join(run).display().to_string(),
            "--seed",
            "1",
            "--steps",
            &steps.to_string(),
            "--snapshot-every",
            &every.to_string(),
            "--checkpoint-every",
            "500",
            "--router",
            &endpoint,
            "--run-id",
            run,
            "--linger",
            "300",
        ],
        &learner_log,
    );
    // Kill the router once the first results are in and training is under way, keep it down
    // for 5 s while the learner goes on publishing, then start a new one on the same port.
    let evals = dir.join("runs").join(run).join("evals.jsonl");
    wait_until(Duration::from_secs(300), || !jsonl_steps(&evals).is_empty());
    router.signal("KILL");
    let _ = router.wait_exit(Duration::from_secs(5));
    let killed_at = Instant::now();
    let snaps = dir.join(run).join("snapshots");
    let stored = |d: &Path| std::fs::read_dir(d).map_or(0, |r| r.count());
    let before = stored(&snaps);
    std::thread::sleep(Duration::from_secs(5));
    let during = stored(&snaps) - before;
    let _router = router_at(port, &dir.join("router-2.log"));
    let restarted_after = killed_at.elapsed();

    // The recorder sees the run complete and exits by itself.
    let st = recorder.wait_exit(Duration::from_secs(400));
    let logs = || {
        format!(
            "recorder:\n{}\nev-a:\n{}\nev-b:\n{}\nlearner:\n{}",
            read(&rec_log),
            read(&ev_logs[0]),
            read(&ev_logs[1]),
            read(&learner_log)
        )
    };
    assert!(
        st.is_some_and(|s| s.success()),
        "recorder did not see the run complete:\n{}",
        logs()
    );
    assert!(
        during >= 1,
        "no snapshot was written during the outage: the test did not test anything"
    );
    let schedule: Vec<u64> = (0..=steps / every).map(|i| i * every).collect();
    let mut recorded = jsonl_steps(&evals);
    recorded.sort_unstable();
    assert_eq!(recorded, schedule, "recorded steps\n{}", logs());
    // Exactly once: over both evaluators, each scheduled step evaluated one time.
    let mut times: BTreeMap<u64, usize> = BTreeMap::new();
    for log in &ev_logs {
        for s in evaluated_steps(log, run) {
            *times.entry(s).or_default() += 1;
        }
    }
    let twice: Vec<u64> = times
        .iter()
        .filter(|(_, n)| **n > 1)
        .map(|(s, _)| *s)
        .collect();
    assert!(
        twice.is_empty(),
        "evaluated more than once: {twice:?}\n{}",
        logs()
    );
    assert_eq!(times.keys().copied().collect::<Vec<_>>(), schedule);
    // Every node said what happened.
    assert!(
        read(&learner_log).contains("learner reconnected to the router"),
        "{}",
        logs()
    );
    for log in &ev_logs {
        assert!(
            read(log).contains("evaluator lost the router"),
            "{}",
            logs()
        );
    }
    assert!(
        read(&rec_log).contains("recorder reconnected"),
        "{}",
        logs()
    );
    println!(
        "router down for {restarted_after:?}; {during} snapshot(s) written meanwhile; all {} evaluated once",
        schedule.len()
    );
}
