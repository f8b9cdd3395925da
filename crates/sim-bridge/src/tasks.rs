//! The task names the bridge opens: every Meta-World v3 task (named with or without its
//! `-v2`/`-v3` suffix; v2 names map to v3) and any registered gymnasium id. Names are checked
//! before anything runs, so a typo is refused at once with the valid names instead of
//! training for minutes and failing at the first evaluation.

use crate::{BridgeConfig, BridgeError, Result, SimWorker};

/// Every Meta-World v3 task of the pinned `metaworld` package, without its version suffix:
/// the paper's first, then the others by name (the Python side's `metaworld_tasks()`; a test
/// keeps the two equal).
pub const METAWORLD_TASKS: [&str; 50] = [
    "button-press-topdown",
    "box-close",
    "sweep",
    "button-press-topdown-wall",
    "dial-turn",
    "sweep-into",
    "drawer-open",
    "lever-pull",
    "assembly",
    "basketball",
    "bin-picking",
    "button-press",
    "button-press-wall",
    "coffee-button",
    "coffee-pull",
    "coffee-push",
    "disassemble",
    "door-close",
    "door-lock",
    "door-open",
    "door-unlock",
    "drawer-close",
    "faucet-close",
    "faucet-open",
    "hammer",
    "hand-insert",
    "handle-press",
    "handle-press-side",
    "handle-pull",
    "handle-pull-side",
    "peg-insert-side",
    "peg-unplug-side",
    "pick-out-of-hole",
    "pick-place",
    "pick-place-wall",
    "plate-slide",
    "plate-slide-back",
    "plate-slide-back-side",
    "plate-slide-side",
    "push",
    "push-back",
    "push-wall",
    "reach",
    "reach-wall",
    "shelf-place",
    "soccer",
    "stick-pull",
    "stick-push",
    "window-close",
    "window-open",
];

/// The eight Meta-World tasks of the paper's Table 2, in its order (the first of
/// [`METAWORLD_TASKS`]).
pub const PAPER_TASKS: &[&str] = METAWORLD_TASKS.as_slice().split_at(8).0;

/// The Meta-World task `name` means (`lever-pull`, `lever-pull-v2` and `lever-pull-v3` are
/// all `lever-pull`), if it is one.
pub fn metaworld_task(name: &str) -> Option<&'static str> {
    let base = name
        .strip_suffix("-v2")
        .or_else(|| name.strip_suffix("-v3"))
        .unwrap_or(name);
    METAWORLD_TASKS.iter().copied().find(|t| *t == base)
}

/// How evaluations of `name` are scored: Meta-World tasks have a success flag and are scored
/// by success rate; every other task (a gymnasium id such as Ant-v5) by average total return.
pub fn score_by(name: &str) -> mcp_proto::msg::ScoreBy {
    match metaworld_task(name) {
        Some(_) => mcp_proto::msg::ScoreBy::Success,
        None => mcp_proto::msg::ScoreBy::Return,
    }
}

/// Whether `name` looks like a gymnasium id (`Ant-v5`, `ALE/Pong-v5`): it ends in `-v<digits>`
/// and starts with a capital letter or holds a namespace.
fn gymnasium_like(name: &str) -> bool {
    let Some((head, version)) = name.rsplit_once("-v") else {
        return false;
    };
    !version.is_empty()
        && version.bytes().all(|b| b.is_ascii_digit())
        && (head.starts_with(|c: char| c.is_ascii_uppercase()) || head.contains('/'))
}

/// Checks that the bridge can open `name`. A Meta-World task is known here; a name shaped
/// like a gymnasium id is opened once in one Python worker with one environment (so the
/// learner host needs the venv only for gymnasium tasks); anything else is refused with the
/// valid names.
pub fn check_task(name: &str) -> Result<()> {
    if metaworld_task(name).is_some() {
        return Ok(());
    }
    let unknown = || {
        BridgeError::Usage(format!(
            "unknown task `{name}`: the paper's tasks are {} (any Meta-World v3 task works: {}; \
             v2 names map to v3), and any registered gymnasium id such as Ant-v5",
            PAPER_TASKS.join(", "),
            METAWORLD_TASKS[PAPER_TASKS.len()..].join(", ")
        ))
    };
    if !gymnasium_like(name) {
        return Err(unknown());
    }
    let cfg = BridgeConfig::discover()?;
    SimWorker::spawn(&cfg, name, 1)
        .map(drop)
        .map_err(|e| match e {
            BridgeError::Usage(_) => e,
            other => BridgeError::Usage(format!("{}; the bridge says: {other}", unknown())),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_with_and_without_suffixes_and_typos() {
        assert_eq!(metaworld_task("lever-pull"), Some("lever-pull"));
        assert_eq!(metaworld_task("lever-pull-v2"), Some("lever-pull"));
        assert_eq!(metaworld_task("drawer-open-v3"), Some("drawer-open"));
        assert_eq!(metaworld_task("lever-pul"), None);
        assert_eq!(score_by("lever-pull-v2"), mcp_proto::msg::ScoreBy::Success);
        assert_eq!(score_by("Ant-v5"), mcp_proto::msg::ScoreBy::Return);
        assert!(check_task("sweep-into-v2").is_ok());
        let err = check_task("lever-pul").unwrap_err().to_string();
        assert!(
            err.contains("unknown task `lever-pul`") && err.contains("lever-pull"),
            "{err}"
        );
        assert!(gymnasium_like("Ant-v5") && gymnasium_like("ALE/Pong-v5"));
        assert!(!gymnasium_like("ant-v5") && !gymnasium_like("Ant-v") && !gymnasium_like("Ant"));
        // The paper's eight, in Table 2's order (PAPER_TASKS is cut from the full list).
        assert_eq!(
            PAPER_TASKS,
            [
                "button-press-topdown",
                "box-close",
                "sweep",
                "button-press-topdown-wall",
                "dial-turn",
                "sweep-into",
                "drawer-open",
                "lever-pull"
            ]
        );
    }
}
