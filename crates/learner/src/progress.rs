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

/// One receiver fed from several threads (steps 1 and 2 run side by side): each update
/// locks it. `&Shared` is the `Progress` handed to each thread.
pub struct Shared<'a>(std::sync::Mutex<&'a mut (dyn Progress + Send)>);

impl<'a> Shared<'a> {
    pub fn new(inner: &'a mut (dyn Progress + Send)) -> Self {
        Self(std::sync::Mutex::new(inner))
    }

    fn with(&self, f: impl FnOnce(&mut dyn Progress)) {
        // A thread that panicked mid-update left a bar, not an invariant: keep reporting.
        let mut inner = self.0.lock().unwrap_or_else(|e| e.into_inner());
        f(&mut **inner);
    }
}

impl std::fmt::Debug for Shared<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

impl Progress for &Shared<'_> {
    fn update(&mut self, phase: &str, done: u64, total: u64, msg: &str) {
        self.with(|p| p.update(phase, done, total, msg));
    }

    fn finish(&mut self, phase: &str) {
        self.with(|p| p.finish(phase));
    }
}
