use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::{BridgeError, Result};

/// How to start workers.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    /// The interpreter of the project venv.
    pub python: PathBuf,
    /// Directory holding the `mcp_sim` package, prepended to `PYTHONPATH`.
    pub package_dir: PathBuf,
    /// Time allowed for a worker to start and import Meta-World.
    pub startup_timeout: Duration,
    /// Time allowed for one request (a batched step, a reset, an open).
    pub op_timeout: Duration,
}

/// The `python/` directory of this crate, where the `mcp_sim` package lives.
pub fn package_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python")
}

/// The repository root this crate was built from.
fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

impl BridgeConfig {
    /// Finds the interpreter: `$MCP_PYTHON`, else `.venv/bin/python` in the repository this
    /// crate was built from, else in the current directory or one of its parents.
    pub fn discover() -> Result<Self> {
        let mut tried = Vec::new();
        if let Some(p) = std::env::var_os("MCP_PYTHON") {
            let p = PathBuf::from(p);
            if p.is_file() {
                return Ok(Self::with_python(p));
            }
            tried.push(p);
        }
        let mut candidates = vec![repo_root().join(".venv/bin/python")];
        if let Ok(cwd) = std::env::current_dir() {
            candidates.extend(cwd.ancestors().map(|d| d.join(".venv/bin/python")));
        }
        for c in candidates {
            if c.is_file() {
                return Ok(Self::with_python(c));
            }
            tried.push(c);
        }
        Err(BridgeError::PythonNotFound { tried })
    }

    /// `python -m <module>` with the `mcp_sim` package importable.
    pub fn python_module(&self, module: &str) -> std::process::Command {
        let mut pythonpath = std::ffi::OsString::from(&self.package_dir);
        if let Some(old) = std::env::var_os("PYTHONPATH") {
            pythonpath.push(":");
            pythonpath.push(old);
        }
        let mut cmd = std::process::Command::new(&self.python);
        cmd.args(["-u", "-m", module])
            .env("PYTHONPATH", pythonpath)
            .env("PYTHONDONTWRITEBYTECODE", "1");
        cmd
    }

    /// A configuration with the given interpreter and default timeouts.
    pub fn with_python(python: impl Into<PathBuf>) -> Self {
        Self {
            python: python.into(),
            package_dir: package_dir(),
            startup_timeout: Duration::from_secs(120),
            op_timeout: Duration::from_secs(60),
        }
    }
}
