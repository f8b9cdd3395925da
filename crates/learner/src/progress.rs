//! How long-running library work reports progress without knowing about terminals.

/// Receives progress of a phase (`"reward"`, `"dynamics"`, `"mcp"`).
pub trait Progress {
    /// `done` of `total` units finished; `msg` carries the key losses.
    fn update(&mut self, phase: &str, done: u64, total: u64, msg: &str);
    /// The phase ended.
    fn finish(&mut self, _phase: &str) {}
}

/// Discards progress (tests, benchmarks).
#[derive(Debug, Default)]
pub struct Quiet;

impl Progress for Quiet {
    fn update(&mut self, _: &str, _: u64, _: u64, _: &str) {}
}
