//! Running the Python tools of the sim-bridge package as child processes that report
//! progress as JSON lines on stdout.

use std::io::{BufRead, BufReader};
use std::process::Stdio;

use anyhow::{Context, Result, bail};
use mcp_sim_bridge::BridgeConfig;
use serde_json::Value;

/// Runs `python -m <module> <args>`, calling `on_event` for every JSON line it prints;
/// returns the events. stderr passes through.
pub fn run_module(
    module: &str,
    args: &[String],
    mut on_event: impl FnMut(&Value),
) -> Result<Vec<Value>> {
    let cfg = BridgeConfig::discover()?;
    let mut child = cfg
        .python_module(module)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {} -m {module}", cfg.python.display()))?;
    let stdout = child.stdout.take().context("no stdout pipe")?;
    let mut events = Vec::new();
    for line in BufReader::new(stdout).lines() {
        let line = line?;
        match serde_json::from_str::<Value>(&line) {
            Ok(v) => {
                on_event(&v);
                events.push(v);
            }
            Err(_) => eprintln!("{line}"),
        }
    }
    let status = child.wait()?;
    if let Some(err) = events.iter().find(|e| e["event"] == "error") {
        bail!(
            "{}",
            err["message"].as_str().unwrap_or("python tool failed")
        );
    }
    if !status.success() {
        bail!("python -m {module} failed ({status})");
    }
    Ok(events)
}
