//! Helpers for multi-process tests: locating the `mcp` binary, free loopback ports, a router
//! process, and children that are killed when a test ends (even by panic).
#![allow(clippy::unwrap_used, clippy::missing_panics_doc)]

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The `mcp` binary of this build (cargo puts it beside the test's `deps/` directory).
pub fn mcp_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("MCP_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    let bin = dir.join("mcp");
    assert!(
        bin.exists(),
        "{} not built: run `cargo build --release -p mcp-cli` (deploy/test.sh does)",
        bin.display()
    );
    bin
}

pub fn mcp() -> Command {
    let mut c = Command::new(mcp_bin());
    c.env_remove("RUST_BACKTRACE");
    c
}

/// Run `mcp args…` to completion; panic with its output if it fails.
pub fn run_ok(args: &[&str]) -> String {
    let o: Output = mcp().args(args).output().unwrap();
    assert!(
        o.status.success(),
        "mcp {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The project's Python (the venv `deploy/setup.sh` made, or `$MCP_PYTHON`).
pub fn venv_python() -> PathBuf {
    if let Some(p) = std::env::var_os("MCP_PYTHON") {
        return PathBuf::from(p);
    }
    repo_root().join(".venv/bin/python")
}

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A loopback port nobody is listening on right now.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child process killed (SIGKILL) and reaped on drop.
#[derive(Debug)]
pub struct Proc(pub Child);

impl Proc {
    pub fn spawn(args: &[&str], log: &Path) -> Self {
        let mut cmd = mcp();
        cmd.args(args);
        Self::spawn_cmd(cmd, log)
    }

    /// Starts `cmd` with its stdout and stderr going to `log`.
    pub fn spawn_cmd(mut cmd: Command, log: &Path) -> Self {
        let f = std::fs::File::create(log).unwrap();
        let child = cmd
            .stdout(Stdio::from(f.try_clone().unwrap()))
            .stderr(Stdio::from(f))
            .spawn()
            .unwrap();
        Proc(child)
    }

    pub fn pid(&self) -> u32 {
        self.0.id()
    }

    /// Sends `sig` (e.g. `TERM`, `INT`) with the `kill` command (unsafe code is denied here).
    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{sig}"), &self.pid().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -{sig} {}", self.pid());
    }

    /// Still running (not exited)?
    pub fn is_running(&mut self) -> bool {
        self.0.try_wait().unwrap().is_none()
    }

    /// Waits up to `timeout` for the process to exit; returns its status.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let t = Instant::now();
        while t.elapsed() < timeout {
            if let Some(st) = self.0.try_wait().unwrap() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }

    pub fn kill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }

    /// Wait for exit; panics after `timeout`.
    pub fn wait_success(&mut self, timeout: Duration, log: &Path) {
        let t = Instant::now();
        loop {
            if let Some(st) = self.0.try_wait().unwrap() {
                assert!(
                    st.success(),
                    "process failed ({st}):\n{}",
                    std::fs::read_to_string(log).unwrap_or_default()
                );
                return;
            }
            assert!(
                t.elapsed() < timeout,
                "process still running after {timeout:?}:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A router on a fresh loopback port; returns the process and its endpoint.
pub fn router(dir: &Path) -> (Proc, String) {
    let port = free_port();
    (
        router_at(port, &dir.join("router.log")),
        format!("tcp/127.0.0.1:{port}"),
    )
}

/// A router listening on loopback `port` (e.g. one restarted where another was killed),
/// once it accepts connections.
pub fn router_at(port: u16, log: &Path) -> Proc {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let p = Proc::spawn(&["router", "--listen", &endpoint], log);
    wait_until(Duration::from_secs(20), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    p
}

pub fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(
            t.elapsed() < timeout,
            "condition not met within {timeout:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A small real Meta-World dataset with preferences, made by the `mcp` commands themselves.
pub fn small_dataset(dir: &Path) -> (String, String) {
    small_dataset_named(dir, "data", 3)
}

/// The same, as `<name>.npz` and `<name>-prefs.npz` from the data seed `seed` (the
/// preferences always from seed 3); `data` gives `data.npz` and `prefs.npz`.
pub fn small_dataset_named(dir: &Path, name: &str, seed: u64) -> (String, String) {
    let (data, prefs) = if name == "data" {
        (dir.join("data.npz"), dir.join("prefs.npz"))
    } else {
        (
            dir.join(format!("{name}.npz")),
            dir.join(format!("{name}-prefs.npz")),
        )
    };
    let (data, prefs) = (data.display().to_string(), prefs.display().to_string());
    let seed = seed.to_string();
    run_ok(&[
        "gen-data",
        "--task",
        "drawer-open",
        "--episodes",
        "6",
        "--seed",
        &seed,
        "--workers",
        "2",
        "--out",
        &data,
    ]);
    run_ok(&[
        "gen-prefs",
        "--data",
        &data,
        "-n",
        "120",
        "--seed",
        "3",
        "--out",
        &prefs,
    ]);
    (data, prefs)
}

/// `mcp train` arguments of a fast config (tiny budgets; the paper's architectures).
pub fn fast_train_args(data: &str, prefs: &str, run_dir: &str, steps: u64) -> Vec<String> {
    [
        "train",
        "--data",
        data,
        "--prefs",
        prefs,
        "--task",
        "drawer-open",
        "--run-dir",
        run_dir,
        "--seed",
        "1",
        "--steps",
        &steps.to_string(),
        "--snapshot-every",
        "20",
        "--checkpoint-every",
        "10",
        "--set",
        "reward.epochs=3",
        "--set",
        "dynamics.max_epochs=1",
        "--set",
        "mcp.model_update_period=5",
        "--set",
        "mcp.batch=64",
        "--set",
        "mcp.e1_batch=32",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// The `step` of every JSON line of a file (e.g. a recorder's `evals.jsonl`); none when the
/// file does not exist yet.
pub fn jsonl_steps(path: &Path) -> Vec<u64> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["step"].as_u64())
        .collect()
}
