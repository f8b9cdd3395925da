//! `mcp sweep …`: sweeps. For now `plan`: validate a sweep file and print its trials (the
//! dry run); the coordinator and workers are the rest of issue 5.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use mcp_sweep::spec::SweepSpec;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct SweepArgs {
    #[command(subcommand)]
    command: SweepCommand,
}

#[derive(Subcommand, Debug)]
enum SweepCommand {
    /// Validate a sweep file and print the trials it expands to (nothing runs).
    Plan {
        /// The sweep file (TOML; see crates/sweep/src/spec.rs).
        spec: PathBuf,
        /// One JSON object per trial instead of the table.
        #[arg(long)]
        json: bool,
    },
}

pub fn sweep(a: SweepArgs) -> Result<()> {
    match a.command {
        SweepCommand::Plan { spec, json } => {
            let s = SweepSpec::load(&spec)?;
            if json {
                for t in &s.trials {
                    println!(
                        "{}",
                        serde_json::to_string(&t.to_spec(&s.id)).context("encoding a trial")?
                    );
                }
            } else {
                println!(
                    "sweep {}: {} trials = {} configurations × {} seeds; varying: {}",
                    s.id,
                    s.trials.len(),
                    s.trials.len() / s.seeds.len(),
                    s.seeds.len(),
                    if s.varying.is_empty() {
                        "nothing".to_owned()
                    } else {
                        s.varying.join(", ")
                    }
                );
                for line in s.describe_trials() {
                    println!("  {line}");
                }
            }
            Ok(())
        }
    }
}
