//! The `mcp` binary end to end on real Meta-World data (requires deploy/setup.sh's .venv).

#![allow(clippy::unwrap_used)] // tests fail loudly by design

use std::path::Path;
use std::process::{Command, Output};

use mcp_dataset::{Dataset, Preferences};
use mcp_sim_bridge::BridgeConfig;

fn mcp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mcp"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> String {
    let o = mcp(args);
    assert!(
        o.status.success(),
        "mcp {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

fn same_data(a: &Dataset, b: &Dataset) -> bool {
    a.observations == b.observations
        && a.actions == b.actions
        && a.rewards == b.rewards
        && a.next_observations == b.next_observations
        && a.timeouts == b.timeouts
        && a.success == b.success
}

fn python(script: &str) {
    let cfg = BridgeConfig::discover().unwrap();
    let st = Command::new(&cfg.python)
        .env("PYTHONPATH", &cfg.package_dir)
        .args(["-c", script])
        .status()
        .unwrap();
    assert!(st.success(), "python helper failed");
}

#[test]
fn generation_is_deterministic_validated_and_summarised() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).display().to_string();
    let out = ok(&[
        "gen-data",
        "--task",
        "lever-pull-v2",
        "--episodes",
        "6",
        "--seed",
        "5",
        "--workers",
        "2",
        "--out",
        &p("a.npz"),
    ]);
    assert!(out.contains("transitions          3000"), "{out}");
    assert!(out.contains("episode success"), "{out}");
    assert!(out.contains("behaviour modes"), "{out}");
    ok(&[
        "gen-data",
        "--task",
        "lever-pull",
        "--episodes",
        "6",
        "--seed",
        "5",
        "--workers",
        "1",
        "--out",
        &p("b.npz"),
    ]);
    ok(&[
        "gen-data",
        "--task",
        "lever-pull",
        "--episodes",
        "6",
        "--seed",
        "6",
        "--stop-range",
        "20",
        "30",
        "--out",
        &p("c.npz"),
    ]);
    let (a, b, c) = (
        Dataset::load(p("a.npz")).unwrap(),
        Dataset::load(p("b.npz")).unwrap(),
        Dataset::load(p("c.npz")).unwrap(),
    );
    assert!(
        same_data(&a, &b),
        "same seed → same data, whatever the worker count"
    );
    assert!(!same_data(&a, &c), "another seed → other data");
    assert_eq!(a.episodes.len(), 6);
    assert!(a.timeouts.iter().filter(|&&t| t).count() == 6 && a.timeouts[499] && a.timeouts[2999]);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("a.npz") + ".json").unwrap()).unwrap();
    assert_eq!(meta["episodes_detail"].as_array().unwrap().len(), 6);
    assert_eq!(meta["stop_range"], serde_json::json!([10, 120]));

    let meta_c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("c.npz") + ".json").unwrap()).unwrap();
    assert_eq!(meta_c["stop_range"], serde_json::json!([20, 30]));
    for e in meta_c["episodes_detail"].as_array().unwrap() {
        if let Some(at) = e["stop_at"].as_u64() {
            assert!(
                (20..30).contains(&at),
                "stop_at {at} outside --stop-range 20 30: {e}"
            );
        }
    }

    for name in ["p1.npz", "p2.npz"] {
        let out = ok(&[
            "gen-prefs",
            "--data",
            &p("a.npz"),
            "-n",
            "300",
            "--seed",
            "1",
            "--out",
            &p(name),
        ]);
        assert!(out.contains("pairs 300 of 25-step segments"), "{out}");
    }
    let (p1, p2) = (
        Preferences::load(p("p1.npz"), &a).unwrap(),
        Preferences::load(p("p2.npz"), &a).unwrap(),
    );
    assert_eq!(p1, p2);
    let json = ok(&[
        "inspect",
        "--data",
        &p("a.npz"),
        "--prefs",
        &p("p1.npz"),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["dataset"]["transitions"], 3000);
    assert_eq!(v["preferences"]["pairs"], 300);
}

#[test]
fn unknown_tasks_and_bad_files_fail_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.npz").display().to_string();
    let o = mcp(&[
        "gen-data",
        "--task",
        "drawer-opne",
        "--episodes",
        "1",
        "--out",
        &out,
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("unknown task") && err.contains("drawer-open"),
        "{err}"
    );
    assert!(!Path::new(&out).exists());

    std::fs::write(&out, b"garbage").unwrap();
    let o = mcp(&["inspect", "--data", &out]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a readable .npz archive"));
}

#[test]
fn lire_pickles_and_d4rl_hdf5_import() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).display().to_string();
    ok(&[
        "gen-data",
        "--task",
        "drawer-open",
        "--episodes",
        "3",
        "--seed",
        "2",
        "--out",
        &p("src.npz"),
    ]);
    let src = Dataset::load(p("src.npz")).unwrap();
    python(&format!(
        r#"
import numpy as np, pickle, h5py
d = np.load({src:?})
lire = {{k: d[k] for k in ("observations", "actions", "next_observations", "rewards")}}
lire["dones"] = d["timeouts"].astype(np.float32)
lire["success"] = d["success"]
pickle.dump(lire, open({pkl:?}, "wb"))
with h5py.File({h5:?}, "w") as f:
    for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
        f[k] = d[k]
    f["infos/success"] = d["success"]
"#,
        src = p("src.npz"),
        pkl = p("buf.pkl"),
        h5 = p("d4rl.hdf5")
    ));
    let out = ok(&[
        "import",
        "--format",
        "lire",
        "--input",
        &p("buf.pkl"),
        "--out",
        &p("lire.npz"),
    ]);
    assert!(out.contains("transitions          1500"), "{out}");
    assert!(
        same_data(&src, &Dataset::load(p("lire.npz")).unwrap()),
        "a LiRE buffer imports losslessly"
    );

    // Without next_observations each episode loses its final transition.
    let out = ok(&[
        "import",
        "--format",
        "d4rl",
        "--input",
        &p("d4rl.hdf5"),
        "--out",
        &p("d4rl.npz"),
    ]);
    assert!(out.contains("note: no `next_observations`"), "{out}");
    let d = Dataset::load(p("d4rl.npz")).unwrap();
    assert_eq!((d.len(), d.episodes.len()), (1497, 3));
    assert_eq!(d.observations.row(0), src.observations.row(0));
    assert_eq!(d.next_observations.row(10), src.next_observations.row(10));

    // A pickle that is not a replay buffer is refused with the reason.
    python(&format!(
        "import pickle; pickle.dump([1, 2], open({:?}, 'wb'))",
        p("bad.pkl")
    ));
    let o = mcp(&[
        "import",
        "--format",
        "lire",
        "--input",
        &p("bad.pkl"),
        "--out",
        &p("bad.npz"),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected a dict of arrays"));
}

/// Child pids of `pid`, from /proc.
fn children(pid: u32) -> Vec<u32> {
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|p| {
            std::fs::read_to_string(format!("/proc/{p}/stat"))
                .ok()
                .and_then(|s| {
                    s.rsplit(')')
                        .next()?
                        .split_whitespace()
                        .nth(1)?
                        .parse::<u32>()
                        .ok()
                })
                == Some(pid)
        })
        .collect()
}

/// Whether this process ignores SIGINT (`SigIgn` in `/proc/self/status`, bit 1 = signal 2).
fn sigint_ignored_here() -> bool {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let mask = status
        .lines()
        .find_map(|l| l.strip_prefix("SigIgn:"))
        .map(|m| u64::from_str_radix(m.trim(), 16).unwrap())
        .unwrap();
    mask & (1 << 1) != 0
}

#[test]
fn ctrl_c_on_the_parent_leaves_no_workers_behind() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("b.json").display().to_string();
    let mut parent = Command::new(env!("CARGO_BIN_EXE_mcp"))
        .args([
            "bench-bridge",
            "--steps",
            "1000000",
            "--repeats",
            "1",
            "--out",
            &out,
        ])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let pid = parent.id();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let workers = loop {
        let c = children(pid);
        if !c.is_empty() {
            break c;
        }
        assert!(std::time::Instant::now() < deadline, "no worker started");
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    std::thread::sleep(std::time::Duration::from_secs(2));
    // A shell without job control starts background jobs with SIGINT ignored, and the
    // parent inherits that from us: there Ctrl-C cannot reach it, so stop it the other
    // way a terminal does (the workers' side, what this test checks, is the same).
    let signal = if sigint_ignored_here() {
        eprintln!("SIGINT is ignored in this test process (inherited); sending SIGTERM");
        "-TERM"
    } else {
        "-INT"
    };
    assert!(
        Command::new("kill")
            .args([signal, &pid.to_string()])
            .status()
            .unwrap()
            .success()
    );
    parent.wait().unwrap();
    let gone = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while workers
        .iter()
        .any(|w| Path::new(&format!("/proc/{w}")).exists())
    {
        assert!(
            std::time::Instant::now() < gone,
            "workers {workers:?} outlived their parent"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}
