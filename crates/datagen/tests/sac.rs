//! SAC data generation against real simulators through the bridge (requires
//! `deploy/setup.sh`'s .venv): it learns, its buffer is a valid dataset, and a run killed
//! between checkpoints and resumed writes the same dataset as one that was not.

#![allow(clippy::unwrap_used)] // tests fail loudly by design

use std::path::Path;

use mcp_datagen::{GenConfig, Generator, StopReason, Target};
use mcp_dataset::Dataset;
use mcp_sim_bridge::BridgeConfig;

fn bridge() -> BridgeConfig {
    BridgeConfig::discover().expect("the project venv is needed: run deploy/setup.sh")
}

fn config(sets: &[&str]) -> GenConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    GenConfig::resolve(None, &sets).unwrap()
}

fn run_to_end(task: &str, cfg: &GenConfig, dir: &Path, out: &Path) -> (StopReason, Dataset) {
    let mut g = Generator::start(&bridge(), task, 0, cfg.clone(), dir).unwrap();
    let reason = g.run(None, &mut |_| {}).unwrap();
    g.finish(reason, out).unwrap();
    (reason, Dataset::load(out).unwrap())
}

/// InvertedPendulum-v5 pays 1 per step until the pole falls: uniform random actions keep it
/// up for ~5–10 steps. SAC must reach a rolling return of 40 within 5 000 environment steps
/// (1 000 of them random); the run stops on that target, and its buffer is a dataset the
/// loader accepts, with the falls as terminals.
#[test]
fn sac_learns_the_inverted_pendulum_and_its_buffer_is_a_valid_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(&[
        "workers=1",
        "max_env_steps=5000",
        "checkpoint_every=100000",
        "stop.return=40",
        "sac.learning_starts=1000",
    ]);
    let out = tmp.path().join("ip.npz");
    let mut g = Generator::start(
        &bridge(),
        "InvertedPendulum-v5",
        0,
        cfg,
        &tmp.path().join("ckpt"),
    )
    .unwrap();
    assert_eq!(g.target(), Target::Return(40.0));
    let mut random_phase = None;
    let reason = g
        .run(None, &mut |s| {
            if s.env_steps == 1000 {
                random_phase = s.rolling_return;
            }
        })
        .unwrap();
    let random = random_phase.expect("20 episodes finish within 1 000 random steps");
    let outcome = g.finish(reason, &out).unwrap();
    assert_eq!(
        reason,
        StopReason::Target,
        "no rolling return of 40 by 5 000 steps: {outcome:?}"
    );
    let learned = outcome.rolling_return.unwrap();
    assert!(
        learned >= 40.0 && learned > 4.0 * random,
        "SAC's rolling return {learned} against the random policy's {random}"
    );

    let data = Dataset::load(&out).unwrap();
    assert_eq!(data.len() as u64, outcome.transitions);
    assert_eq!(data.episodes.len() as u64, outcome.episodes);
    assert!(
        data.success.is_none(),
        "gymnasium tasks have no success flag"
    );
    assert!(data.actions.iter().all(|a| a.abs() <= 1.0));
    // Every episode shorter than the horizon ended by a fall: a terminal, not a timeout.
    for r in &data.episodes {
        let last = r.end - 1;
        if r.len() < 1000 {
            assert!(
                data.terminals[last] && !data.timeouts[last],
                "episode {r:?}"
            );
        }
        assert!(data.terminals[r.start..last].iter().all(|&t| !t));
    }
}

/// Two environments whose episodes end at different times, killed 300 steps after its
/// checkpoint at 1 000 (so the resumed run replays both unfinished episodes and redoes the
/// lost steps): the same dataset as the uninterrupted run, bit for bit.
#[test]
fn a_killed_and_resumed_run_writes_the_same_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(&[
        "workers=1",
        "envs_per_worker=2",
        "max_env_steps=1600",
        "checkpoint_every=500",
        "sac.learning_starts=400",
        "sac.batch=64",
        "sac.hidden=[64, 64]",
    ]);
    let task = "InvertedPendulum-v5";
    let (_, whole) = run_to_end(task, &cfg, &tmp.path().join("a"), &tmp.path().join("a.npz"));

    let dir = tmp.path().join("b");
    let mut g = Generator::start(&bridge(), task, 0, cfg.clone(), &dir).unwrap();
    assert_eq!(g.run(Some(1300), &mut |_| {}).unwrap(), StopReason::Killed);
    drop(g);
    let mut g = Generator::start(&bridge(), task, 0, cfg.clone(), &dir).unwrap();
    assert_eq!(
        g.env_steps(),
        1000,
        "resumed from the checkpoint before the kill"
    );
    let reason = g.run(None, &mut |_| {}).unwrap();
    g.finish(reason, &tmp.path().join("b.npz")).unwrap();
    let resumed = Dataset::load(tmp.path().join("b.npz")).unwrap();

    assert!(whole.len() > 1000);
    assert_eq!(whole.observations, resumed.observations);
    assert_eq!(whole.actions, resumed.actions);
    assert_eq!(whole.rewards, resumed.rewards);
    assert_eq!(whole.next_observations, resumed.next_observations);
    assert_eq!(
        (&whole.terminals, &whole.timeouts),
        (&resumed.terminals, &resumed.timeouts)
    );

    // A checkpoint is refused by a run with another config.
    let other = config(&["workers=1", "envs_per_worker=2", "sac.batch=32"]);
    let dir_c = tmp.path().join("c");
    let mut g = Generator::start(&bridge(), task, 0, cfg, &dir_c).unwrap();
    g.save_checkpoint().unwrap();
    drop(g);
    let err = Generator::start(&bridge(), task, 0, other, &dir_c).unwrap_err();
    assert!(err.to_string().contains("another config"), "{err}");
}

/// Meta-World episodes run to the 500-step horizon: timeouts, never terminals, and the
/// success column is kept. A return target there is allowed; a success target on a task
/// without a success flag is refused.
#[test]
fn meta_world_episodes_end_in_timeouts_with_a_success_column() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(&[
        "workers=1",
        "envs_per_worker=2",
        "max_env_steps=1000",
        "sac.learning_starts=2000",
    ]);
    let (reason, data) = run_to_end(
        "lever-pull",
        &cfg,
        &tmp.path().join("ckpt"),
        &tmp.path().join("lp.npz"),
    );
    assert_eq!(reason, StopReason::MaxEnvSteps);
    assert_eq!(data.len(), 1000);
    assert_eq!(data.episodes, vec![0..500, 500..1000]);
    assert!(data.success.is_some());
    assert!(data.timeouts[499] && data.timeouts[999] && !data.terminals.iter().any(|&t| t));

    let refused = Generator::start(
        &bridge(),
        "InvertedPendulum-v5",
        0,
        config(&["workers=1", "stop.success=0.5"]),
        &tmp.path().join("x"),
    )
    .unwrap_err();
    assert!(refused.to_string().contains("success flag"), "{refused}");
}
