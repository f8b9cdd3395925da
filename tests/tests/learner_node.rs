//! The learner node over a real router: snapshots and metrics reach a subscriber, a late
//! client fetches every scheduled snapshot from the learner's store, and a run killed with
//! SIGKILL resumes to the same final weights as an uninterrupted run.
#![allow(clippy::unwrap_used)]

use mcp_integration::{Proc, fast_train_args, router, small_dataset, wait_until};
use mcp_learner::device::inference_device;
use mcp_learner::snapshot::Actor;
use mcp_proto::keys::{self, Id};
use mcp_proto::msg::{PolicySnapshot, TrainingMetrics};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

fn final_weights(run_dir: &std::path::Path, step: u64) -> Vec<u8> {
    let bytes = std::fs::read(
        run_dir
            .join("snapshots")
            .join(format!("step-{step:09}.snap")),
    )
    .unwrap();
    mcp_proto::codec::decode::<PolicySnapshot>(&bytes)
        .unwrap()
        .weights
}

#[test]
fn learner_publishes_snapshots_and_metrics_and_serves_late_joiners() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, prefs) = small_dataset(dir);
    let (_router, endpoint) = router(dir);

    let session = mcp_bus::open_client(&endpoint).unwrap();
    let run = Id::new("node-test").unwrap();
    let snaps: Arc<Mutex<Vec<PolicySnapshot>>> = Arc::default();
    let metrics: Arc<Mutex<Vec<TrainingMetrics>>> = Arc::default();
    let (s2, m2) = (snaps.clone(), metrics.clone());
    let _sub_s = session
        .declare_subscriber(keys::snapshot(Some(&run), None))
        .callback(move |sample| {
            s2.lock()
                .unwrap()
                .push(mcp_proto::codec::decode(&sample.payload().to_bytes()).unwrap());
        })
        .wait()
        .unwrap();
    let _sub_m = session
        .declare_subscriber(keys::metrics(Some(&run)))
        .callback(move |sample| {
            m2.lock()
                .unwrap()
                .push(mcp_proto::codec::decode_json(&sample.payload().to_bytes()).unwrap());
        })
        .wait()
        .unwrap();

    let run_dir = dir.join("run");
    let mut args = fast_train_args(&data, &prefs, &run_dir.display().to_string(), 60);
    args.extend(
        [
            "--router",
            &endpoint,
            "--run-id",
            "node-test",
            "--linger",
            "30",
        ]
        .map(String::from),
    );
    let log = dir.join("train.log");
    let args_ref: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut learner = Proc::spawn(&args_ref, &log);
    wait_until(Duration::from_secs(240), || {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains("serving stored snapshots")
    });

    // Every snapshot reached the live subscriber intact, in order, on schedule.
    let got: Vec<u64> = snaps.lock().unwrap().iter().map(|s| s.step).collect();
    assert_eq!(got, vec![0, 20, 40, 60], "live snapshots");
    assert!(
        snaps
            .lock()
            .unwrap()
            .iter()
            .all(|s| s.scheduled && s.task == "drawer-open" && s.run_id == run)
    );
    let m = metrics.lock().unwrap();
    assert!(
        m.iter().any(|x| x.phase == "done" && x.step == 60),
        "no final metrics: {:?}",
        m.last()
    );
    assert!(m.iter().all(|x| x.values.values().all(|v| v.is_finite())));
    drop(m);

    // A client joining after the fact fetches every scheduled snapshot from the store, and the
    // policy rebuilt from the fetched bytes acts exactly like the one streamed live.
    let late = mcp_bus::open_client(&endpoint).unwrap();
    let fetched = mcp_bus::fetch_snapshots(&late, &run, Duration::from_secs(10)).unwrap();
    assert_eq!(
        fetched.iter().map(|s| s.step).collect::<Vec<_>>(),
        vec![0, 20, 40, 60]
    );
    let live = snaps.lock().unwrap().last().unwrap().clone();
    assert!(fetched[3].weights == live.weights);
    let obs: Vec<f32> = (0..39 * 3).map(|i| (i % 7) as f32 * 0.1).collect();
    let dev = inference_device();
    let mean_action = vec![0.0; 4 * 3];
    assert_eq!(
        Actor::from_snapshot(&fetched[3], &dev)
            .unwrap()
            .act(&obs, &mean_action),
        Actor::from_snapshot(&live, &dev)
            .unwrap()
            .act(&obs, &mean_action)
    );
    learner.kill();
}

#[test]
fn a_run_killed_mid_training_resumes_to_the_weights_of_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, prefs) = small_dataset(dir);

    let whole = dir.join("whole");
    let args = fast_train_args(&data, &prefs, &whole.display().to_string(), 60);
    let args_ref: Vec<&str> = args.iter().map(String::as_str).collect();
    mcp_integration::run_ok(&args_ref);

    // Same run, SIGKILLed once it has checkpointed step ≥ 30, then resumed.
    let cut = dir.join("cut");
    let cut_s = cut.display().to_string();
    let args = fast_train_args(&data, &prefs, &cut_s, 60);
    let args_ref: Vec<&str> = args.iter().map(String::as_str).collect();
    let log = dir.join("cut.log");
    let mut p = Proc::spawn(&args_ref, &log);
    wait_until(Duration::from_secs(240), || {
        cut.join("snapshots").join("step-000000040.snap").exists()
    });
    p.kill();
    assert!(
        !cut.join("snapshots").join("step-000000060.snap").exists(),
        "the run finished before it was killed"
    );
    // A second run into the same directory without --resume is refused.
    let o = mcp_integration::mcp().args(&args_ref).output().unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--resume"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // --resume with a setting that would change the saved config is refused, naming it.
    let mut changed = fast_train_args(&data, &prefs, &cut_s, 60);
    changed.extend(["--set".into(), "mcp.lambda_b=7".into(), "--resume".into()]);
    let o = mcp_integration::mcp().args(&changed).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("mcp.lambda_b=7"),
        "{err}"
    );
    // The very command that started the run, plus --resume, continues it.
    let mut resume = fast_train_args(&data, &prefs, &cut_s, 60);
    resume.push("--resume".into());
    let resume: Vec<&str> = resume.iter().map(String::as_str).collect();
    let out = mcp_integration::run_ok(&resume);
    assert!(out.contains("done: 60 steps"), "{out}");
    assert!(
        final_weights(&whole, 60) == final_weights(&cut, 60),
        "resumed run ended with other weights"
    );
}

/// Inputs are checked before any training: a mistyped task is refused with the valid names,
/// and a preference file sampled from another dataset is refused even though its indices
/// are all in range.
#[test]
fn a_mistyped_task_or_another_datasets_preferences_are_refused_before_training() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, prefs) = small_dataset(dir);
    // A second dataset of the same size (same episodes, another seed).
    let (_, other_prefs) = mcp_integration::small_dataset_named(dir, "other", 4);
    let train = |prefs: &str, task: &str| {
        let run_dir = dir.join(format!("run-{task}")).display().to_string();
        let mut args = fast_train_args(&data, prefs, &run_dir, 20);
        let t = args.iter().position(|a| a == "--task").unwrap();
        args[t + 1] = task.into();
        let t0 = std::time::Instant::now();
        let o = mcp_integration::mcp().args(&args).output().unwrap();
        (o, t0.elapsed())
    };
    let (o, took) = train(&prefs, "lever-pul");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("unknown task `lever-pul`") && err.contains("lever-pull"),
        "{err}"
    );
    assert!(
        took < Duration::from_secs(10),
        "refused only after {took:?}"
    );
    let (o, _) = train(&other_prefs, "drawer-open");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("dataset_fingerprint") && err.contains("another dataset"),
        "{err}"
    );
    // The right pairing trains.
    let (o, _) = train(&prefs, "drawer-open");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn snapshot_at(run_dir: &std::path::Path, step: u64) -> PolicySnapshot {
    let bytes = std::fs::read(
        run_dir
            .join("snapshots")
            .join(format!("step-{step:09}.snap")),
    )
    .unwrap();
    mcp_proto::codec::decode::<PolicySnapshot>(&bytes).unwrap()
}

/// `mcp.output = "mixture"`: each snapshot carries the iterates at the scheduled steps so
/// far, and a run stopped and resumed carries the same ones.
#[test]
fn a_mixture_run_carries_its_iterates_and_a_resumed_one_the_same() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let (data, prefs) = small_dataset(dir);
    let mixture = |run: &std::path::Path| {
        let mut a = fast_train_args(&data, &prefs, &run.display().to_string(), 60);
        a.extend(["--set".into(), "mcp.output=mixture".into()]);
        a
    };
    let whole = dir.join("whole");
    let a = mixture(&whole);
    mcp_integration::run_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let w = |s: u64| snapshot_at(&whole, s).weights;
    assert_eq!(snapshot_at(&whole, 0).mixture, vec![w(0)]);
    assert_eq!(snapshot_at(&whole, 20).mixture, vec![w(20)]);
    assert_eq!(snapshot_at(&whole, 60).mixture, vec![w(20), w(40), w(60)]);

    let cut = dir.join("cut");
    let mut a = mixture(&cut);
    a.extend(["--stop-after".into(), "30".into()]);
    let out = mcp_integration::run_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(out.contains("stopped after 30 steps"), "{out}");
    let mut a = mixture(&cut);
    a.push("--resume".into());
    mcp_integration::run_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        snapshot_at(&cut, 60).mixture == snapshot_at(&whole, 60).mixture,
        "the resumed run's mixture differs"
    );

    // A baseline has no mixture to output: refused by name.
    let mut a = mixture(&dir.join("mr"));
    a.extend(["--algorithm".into(), "mr".into()]);
    let o = mcp_integration::mcp().args(&a).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("mixture"), "{err}");
}
