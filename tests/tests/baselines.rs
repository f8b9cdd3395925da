//! The Table 2 baselines and the Figure 2a ablations through the `mcp` binary: each trains on
//! real Meta-World data and writes snapshots that name it, a baseline killed mid-run resumes
//! to the weights of an uninterrupted one, its snapshots evaluate in the simulator like
//! MCP's, a run's first steps are a shorter run's exactly when no schedule reads its length,
//! and an unknown algorithm is refused with the known names.
#![allow(clippy::unwrap_used)]

use mcp_integration::{fast_train_args, mcp, run_ok, small_dataset};
use mcp_proto::msg::PolicySnapshot;
use std::path::Path;

fn snapshot(run: &Path, step: u64) -> PolicySnapshot {
    let bytes = std::fs::read(run.join("snapshots").join(format!("step-{step:09}.snap"))).unwrap();
    mcp_proto::codec::decode::<PolicySnapshot>(&bytes).unwrap()
}

/// The fast config's arguments with `--algorithm alg` and small baseline budgets.
fn args(alg: &str, data: &str, prefs: &str, run: &Path, steps: u64) -> Vec<String> {
    let mut v = fast_train_args(data, prefs, &run.display().to_string(), steps);
    v.extend(["--algorithm".into(), alg.into()]);
    for s in ["pt.epochs=2", "pt.embed=32", "iql.batch=64"] {
        v.extend(["--set".into(), s.into()]);
    }
    v
}

/// `mcp eval` of a run's snapshots from `from_step` on, 2 episodes: its evals.jsonl.
fn eval(run: &Path, from_step: u64) -> String {
    run_ok(&[
        "eval",
        "--run-dir",
        &run.display().to_string(),
        "--episodes",
        "2",
        "--seed",
        "0",
        "--from-step",
        &from_step.to_string(),
    ]);
    std::fs::read_to_string(run.join("evals.jsonl")).unwrap()
}

fn run(v: &[String]) -> String {
    run_ok(&v.iter().map(String::as_str).collect::<Vec<_>>())
}

#[test]
fn every_baseline_trains_resumes_and_evaluates_through_the_cli() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, prefs) = small_dataset(dir);
    for alg in ["oracle", "mr", "ipl", "pt", "dppo", "appo"] {
        let r = dir.join(alg);
        let out = run(&args(alg, &data, &prefs, &r, 40));
        assert!(out.contains("done: 40 steps"), "{alg}: {out}");
        for step in [0, 20, 40] {
            assert_eq!(snapshot(&r, step).algorithm, alg);
        }
        let pre = std::fs::read_to_string(r.join("pretrain.json")).unwrap();
        assert!(pre.contains(&format!("\"algorithm\": \"{alg}\"")), "{pre}");
        // MR, PT and APPO fit a reward model, DPPO its preference predictor.
        let reward_model = matches!(alg, "mr" | "pt" | "dppo" | "appo");
        assert_eq!(
            !pre.contains("\"reward_model\": null"),
            reward_model,
            "{pre}"
        );
    }

    // A run's first 20 steps are a 20-step run's exactly when no schedule of its config reads
    // its length: DPPO and APPO keep their rates (the budget layout reads their shorter
    // budgets off one long run), MR anneals its actor on a cosine over the run.
    for (alg, same) in [("dppo", true), ("appo", true), ("mr", false)] {
        let short = dir.join(format!("{alg}-20"));
        run(&args(alg, &data, &prefs, &short, 20));
        let eq = snapshot(&short, 20).weights == snapshot(&dir.join(alg), 20).weights;
        assert_eq!(
            eq, same,
            "{alg}: the 20-step run's weights against the 40-step run's at 20"
        );
        let cfg = mcp_learner::config::LearnerConfig::resolve("drawer-open", Some(alg), None, &[])
            .unwrap();
        assert_eq!(cfg.algorithm.anneals_over_run(&cfg), !same, "{alg}");
    }

    // Stopped at step 20 and resumed (the checkpoint holds the relabelled rewards, DPPO's
    // scored windows or APPO's r̂): the same final weights as the uninterrupted run, nothing
    // refitted.
    for (alg, fit) in [
        ("mr", "reward MLE done"),
        ("dppo", "preference transformer done"),
        ("appo", "reward MLE done"),
    ] {
        let cut = dir.join(format!("{alg}-cut"));
        let mut a = args(alg, &data, &prefs, &cut, 40);
        a.extend(["--stop-after".into(), "20".into()]);
        assert!(run(&a).contains("stopped after 20 steps"), "{alg}");
        let resume: Vec<String> = vec![
            "train".into(),
            "--data".into(),
            data.clone(),
            "--prefs".into(),
            prefs.clone(),
            "--task".into(),
            "drawer-open".into(),
            "--run-dir".into(),
            cut.display().to_string(),
            "--snapshot-every".into(),
            "20".into(),
            "--resume".into(),
        ];
        let o = mcp().args(&resume).output().unwrap();
        let log = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            o.status.success() && log.contains("resumed from"),
            "{alg}: {log}"
        );
        assert!(!log.contains(fit), "the resumed {alg} run refitted: {log}");
        assert_eq!(
            snapshot(&cut, 40).weights,
            snapshot(&dir.join(alg), 40).weights,
            "{alg}"
        );
    }

    // A baseline's snapshots evaluate in Meta-World like MCP's.
    let r = dir.join("oracle");
    let evals = eval(&r, 0);
    assert_eq!(evals.lines().count(), 3, "{evals}");
    // Each run's snapshot head, and its first evaluation (both modes) at step 40.
    let head_and_eval = |alg: &str| {
        let r = dir.join(alg);
        let head = snapshot(&r, 40).arch.head;
        let evals = eval(&r, 40);
        let e: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
        (head, e)
    };
    // DPPO's deterministic head: its stochastic evaluation is the deterministic one.
    let (head, e) = head_and_eval("dppo");
    assert_eq!(head, mcp_proto::msg::PolicyHead::TanhDeterministic);
    assert_eq!(e["mean_return"], e["stochastic_mean_return"], "dppo: {e}");
    assert_eq!(
        e["episode_lengths"], e["stochastic_episode_lengths"],
        "dppo: {e}"
    );
    // APPO's policy player is a tanh-Gaussian: its snapshot says so, and its evaluation
    // samples it beside the mean action.
    let (head, e) = head_and_eval("appo");
    assert_eq!(head, mcp_proto::msg::PolicyHead::TanhGaussian);
    assert!(
        e["mean_return"].is_number() && e["stochastic_mean_return"].is_number(),
        "appo: {e}"
    );
    assert_ne!(e["mean_return"], e["stochastic_mean_return"], "appo: {e}");

    // An ablation is MCP with its overrides; an unknown name is refused with the known ones.
    let abl = dir.join("abl");
    run(&args("mcp-no-relative", &data, &prefs, &abl, 5));
    let cfg = std::fs::read_to_string(abl.join("config.toml")).unwrap();
    assert!(
        cfg.contains("relative = false") && cfg.contains("algorithm = \"mcp\""),
        "{cfg}"
    );
    let a = args("ppo", &data, &prefs, &dir.join("ppo"), 5);
    let o = mcp().args(&a).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("unknown algorithm `ppo`"),
        "{err}"
    );
    assert!(
        err.contains("oracle, mr, ipl, pt, dppo, appo, bc, mcp-no-e1"),
        "{err}"
    );
}
