//! `mcp`: the command-line entry point of the service.

mod bench;
mod data;
mod eval_bench;
mod evaluate;
mod learner_bench;
mod nodes;
mod pyrun;
mod results;
mod sac_gen;
mod summarize;
mod sweep;
mod train;
mod yardstick;

use anyhow::Result;

/// mimalloc keeps freed pages for reuse. The learner allocates its activations afresh every
/// step, and with glibc's allocator ~10 % of a training step went to page faults on freshly
/// mapped memory (docs/RESULTS.md, learner throughput).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc v3's `mi_option_purge_delay` (its `mi_option_e`) and that option's default
/// (`src/options.c`: 1000 ms).
const MI_OPTION_PURGE_DELAY: std::ffi::c_int = 15;
const MI_PURGE_DELAY_DEFAULT_MS: std::ffi::c_long = 1000;

#[allow(unsafe_code)]
mod mi {
    unsafe extern "C" {
        // Both are plain getters/setters of mimalloc's option table, linked in by
        // libmimalloc-sys; any option index and value are valid arguments.
        pub safe fn mi_option_get(option: std::ffi::c_int) -> std::ffi::c_long;
        pub safe fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
    }
}

/// Keep freed pages in the process. By default mimalloc hands pages back to the OS a second
/// after they empty; a learner step frees and re-allocates its activations, so the kernel
/// zeroed re-faulted pages for a third of every MCP step (perf: `clear_page_erms`), and the
/// main job's loop ran at 20 steps/s instead of 30 (docs/RESULTS.md). The cost is that a
/// process stays at its peak footprint. `MIMALLOC_PURGE_DELAY` in the environment wins; an
/// option table that does not look like mimalloc v3's is left alone, with a warning.
fn keep_freed_pages() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return;
    }
    let now = mi::mi_option_get(MI_OPTION_PURGE_DELAY);
    if now != MI_PURGE_DELAY_DEFAULT_MS {
        tracing::warn!(
            value = now,
            "mimalloc option {MI_OPTION_PURGE_DELAY} is not purge_delay's default; \
             leaving the allocator's purging as it is"
        );
        return;
    }
    mi::mi_option_set(MI_OPTION_PURGE_DELAY, -1);
}
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "mcp",
    version,
    about = "Offline preference-based RL experiments with MCP (Model-based Conservative Planning)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Generate a dataset: medium-replay-like from scripted experts (Meta-World), or SAC's
    /// replay buffer (`--source sac`, Meta-World or gymnasium/MuJoCo).
    GenData(data::GenDataArgs),
    /// Sample labelled preference pairs from a dataset with the scripted teacher.
    GenPrefs(data::GenPrefsArgs),
    /// Validate a dataset (and optionally a preference file) and print its statistics.
    Inspect(data::InspectArgs),
    /// Convert a LiRE replay-buffer pickle or a D4RL-style HDF5 file into a dataset.
    Import(data::ImportArgs),
    /// Benchmark env steps/s through the sim-bridge against a plain Python loop.
    BenchBridge(bench::BenchBridgeArgs),
    /// Train one MCP run (a learner node); publishes snapshots and metrics with --router.
    Train(train::TrainArgs),
    /// Behaviour cloning with IQL's actor (does BC already solve this dataset?).
    Bc(train::BcArgs),
    /// Evaluate policy snapshots in simulation (SPEC §5).
    Eval(evaluate::EvalArgs),
    /// Run a zenoh router (every other node connects to it as a client).
    Router(RouterArgs),
    /// Benchmark MCP gradient steps/s (model vs policy update) and pre-training times.
    BenchLearner(learner_bench::BenchLearnerArgs),
    /// An evaluator node: evaluates the snapshots published on the bus, sharing the work.
    Evaluator(nodes::EvaluatorArgs),
    /// Record every run's metrics and evaluations under runs/<run>/, with a learning-curve plot.
    Recorder(nodes::RecorderArgs),
    /// Live table of runs (or JSON lines) from the bus.
    Watch(nodes::WatchArgs),
    /// Learning curves of recorded runs as a PNG.
    Plot(nodes::PlotArgs),
    /// Benchmark evaluation episodes/s with 1 vs 2 evaluator nodes and snapshot→evaluation latency.
    BenchEval(eval_bench::BenchEvalArgs),
    /// Sweeps: `plan` (dry run), `start` and `resume` (the coordinator).
    Sweep(sweep::SweepArgs),
    /// A sweep worker: runs the coordinator's trials as learner runs.
    Worker(sweep::WorkerArgs),
    /// Score runs from their evaluations (mean of the last 5) and write the result file.
    Summarize(summarize::SummarizeArgs),
    /// Does a dataset separate methods? BC, Oracle-IQL and MR at one budget, both ways.
    Yardstick(yardstick::YardstickArgs),
    /// Print the router's access control (zenoh JSON) that limits each role to its own keys.
    BusAcl(BusAclArgs),
}

#[derive(clap::Args, Debug)]
struct BusAclArgs {
    /// The user name of a role (learner, evaluator, worker, coordinator, recorder, watcher)
    /// as `ROLE=USER`; a role not named authenticates as its own name.
    #[arg(long = "user", value_name = "ROLE=USER")]
    users: Vec<String>,
}

fn bus_acl(a: BusAclArgs) -> Result<()> {
    use mcp_proto::keys::NodeRole;
    let mut users: Vec<(NodeRole, String)> = NodeRole::ALL
        .iter()
        .map(|r| (*r, r.as_str().to_owned()))
        .collect();
    for u in &a.users {
        let (role, user) = u
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--user {u}: expected ROLE=USER"))?;
        let slot = users
            .iter_mut()
            .find(|(r, _)| r.as_str() == role)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--user {u}: unknown role `{role}` (learner, evaluator, worker, coordinator, recorder, watcher)"
                )
            })?;
        slot.1 = user.to_owned();
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&mcp_bus::access_control(&users))?
    );
    Ok(())
}

#[derive(clap::Args, Debug)]
struct RouterArgs {
    /// Endpoint to listen on.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    listen: String,
}

fn router(a: RouterArgs) -> Result<()> {
    let stop = mcp_bus::shutdown_flag()?;
    let session = mcp_bus::open_router(&a.listen)?;
    println!("router listening on {}", a.listen);
    // Route until SIGINT/SIGTERM, then close the session so clients see it go.
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    use zenoh::Wait;
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    println!("router stopped");
    Ok(())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(
                    "info,zenoh=warn,zenoh::net::routing::dispatcher::queries=error",
                )
            }),
        )
        .with_writer(std::io::stderr)
        .init();
    keep_freed_pages();
    match Cli::parse().command {
        Command::GenData(a) => data::gen_data(a),
        Command::GenPrefs(a) => data::gen_prefs(a),
        Command::Inspect(a) => data::inspect(a),
        Command::Import(a) => data::import(a),
        Command::BenchBridge(a) => bench::bench_bridge(a),
        Command::Train(a) => train::train(a),
        Command::Eval(a) => evaluate::eval(a),
        Command::Evaluator(a) => nodes::evaluator(a),
        Command::Recorder(a) => nodes::recorder(a),
        Command::Watch(a) => nodes::watch(a),
        Command::Plot(a) => nodes::plot(a),
        Command::BenchEval(a) => eval_bench::bench_eval(a),
        Command::Sweep(a) => sweep::sweep(a),
        Command::Worker(a) => sweep::worker(a),
        Command::Bc(a) => train::bc(a),
        Command::Router(a) => router(a),
        Command::BenchLearner(a) => learner_bench::bench_learner(a),
        Command::Summarize(a) => summarize::summarize(a),
        Command::Yardstick(a) => yardstick::yardstick(a),
        Command::BusAcl(a) => bus_acl(a),
    }
}

#[cfg(test)]
mod allocator_tests {
    use super::*;

    #[test]
    fn the_purge_option_is_mimallocs_purge_delay_and_is_switched_off() {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
            return; // the environment decides; nothing of ours to check
        }
        // Index 15 holds purge_delay's default (1000 ms): the table is v3's.
        assert_eq!(
            mi::mi_option_get(MI_OPTION_PURGE_DELAY),
            MI_PURGE_DELAY_DEFAULT_MS
        );
        keep_freed_pages();
        assert_eq!(mi::mi_option_get(MI_OPTION_PURGE_DELAY), -1);
    }
}
