"""Medium-replay-like Meta-World datasets from scripted experts (SPEC §4).

Each episode follows one behaviour mode, drawn per episode:

- ``expert``: the task's scripted expert plus Gaussian action noise whose scale follows a
  schedule over the dataset (high early, low late, like a learning agent's replay buffer);
- ``other_task``: another task's scripted expert: purposeful-looking motion to the wrong place;
- ``biased``: the expert with a constant per-episode offset on the hand motion;
- ``stop_short``: the expert for a random number of steps, then the hand holds still, often
  just before the goal;
- ``delayed``: the expert acting on observations several steps old (it overshoots and wobbles);
- ``random``: uniform random actions.

Every episode runs the full 500 steps; the last step is flagged as a timeout. Episode ``i``
draws everything from ``numpy.random.default_rng([seed, i])``, so the data is identical for a
given seed whatever the number of worker processes. Progress and the summary are JSON lines
on stdout (read by ``mcp gen-data``); the dataset goes to ``--out`` and a description of how it
was made to ``--out`` with ``.json``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import sys
import time
import warnings

import numpy as np

from . import datasets, envs

MODES = ("expert", "other_task", "biased", "stop_short", "delayed", "random")
DEFAULT_WEIGHTS = {
    "expert": 0.35,
    "other_task": 0.2,
    "biased": 0.15,
    "stop_short": 0.15,
    "delayed": 0.05,
    "random": 0.1,
}
# Per-task weights where the defaults miss 30–60 % episode success or let BC solve the task
# (measured on 60 episodes: box-close's expert fails a fifth of the time). The button presses
# succeed even when biased or driven by another task's expert (BC 86 %, Oracle − BC +8.7 and
# +9.3), and sweep's BC reached 76.7 % (+12.0): more stop-short episodes (the arm halts on the
# way and holds still, many steps at a few states, which BC copies and Oracle learns to avoid)
# and fewer always-successful ones separate methods (docs/RESULTS.md, "Does each dataset
# separate methods?"). Lever-pull keeps the defaults: its reward pays a hand held near the
# lever more than a successful pull, and every mode that misleads BC there (other task,
# delayed) misleads Oracle-IQL as much, so no mix both separates methods and lets Oracle
# reach 80 % (a round of seven mixes: docs/RESULTS.md, "Lever-pull: a generator round").
TASK_WEIGHTS = {
    "button-press-topdown": {"expert": 0.15, "other_task": 0.15, "biased": 0.05, "stop_short": 0.35, "delayed": 0.15, "random": 0.15},
    "button-press-topdown-wall": {"expert": 0.19, "other_task": 0.05, "biased": 0.05, "stop_short": 0.33, "delayed": 0.15, "random": 0.23},
    "sweep": {"expert": 0.25, "other_task": 0.15, "biased": 0.1, "stop_short": 0.3, "delayed": 0.1, "random": 0.1},
    "box-close": {"expert": 0.5, "other_task": 0.15, "biased": 0.1, "stop_short": 0.1, "delayed": 0.05, "random": 0.1},
}
# Where a stop-short episode's hand halts: uniform in [lo, hi) steps (`--stop-range`), per
# task where the default lets the expert finish before it halts. The wall task's expert has
# pressed the button before most halts in 10–120 (68.5 % of its stop-short episodes succeed,
# BC 76 %); 10–50 made them near-misses (1.4 % succeed) that separated methods at 10k steps,
# but a hand halted at 40–50 steps holds a shaped reward of 3–4 per step, nearly the press's
# 4.2, and at Table 2's 20k IQL learns that holding still there is as good as pressing (Oracle
# 20 %, below BC). 10–30 halts where the reward is 0.8–2.0: a miss by reward as well as by
# success. With that range the wall task's mix has fewer other-task episodes (which press the
# button by chance 40 % of the time) and more random ones; at 20k its data separate methods
# (Oracle − BC +22.0; docs/RESULTS.md, "Ninth part"). Lever-pull's expert has pulled by step
# ~70, but 10–65 there separated no method (its generator round), so it keeps the default.
DEFAULT_STOP_RANGE = (10, 120)
TASK_STOP_RANGE = {"button-press-topdown-wall": (10, 30)}
# Experts whose motion looks purposeful in any task's scene.
DISTRACTORS = [
    "reach", "push", "drawer-close", "door-open", "button-press", "window-close",
    "handle-pull", "coffee-push", "lever-pull", "drawer-open", "sweep", "dial-turn",
    "plate-slide", "faucet-open",
]


def expert_for(task: str):
    import metaworld.policies as pol

    camel = "".join(p.capitalize() for p in re.split(r"[-_]", task))
    cls = getattr(pol, f"Sawyer{camel}V3Policy", None)
    if cls is None:
        raise envs.EnvError(f"no scripted expert for {task}")
    return cls()


class Config:
    def __init__(self, args):
        self.task = args.task
        self.episodes = args.episodes
        self.seed = args.seed
        self.noise_max = args.noise_max
        self.noise_min = args.noise_min
        base = envs.resolve(args.task)[1][: -len("-v3")]
        self.weights = dict(TASK_WEIGHTS.get(base, DEFAULT_WEIGHTS))
        for item in args.mode_weights or []:
            name, _, w = item.partition("=")
            if name not in MODES:
                raise SystemExit(f"unknown mode {name!r}; modes: {', '.join(MODES)}")
            self.weights[name] = float(w)
        total = sum(self.weights.values())
        if total <= 0:
            raise SystemExit("mode weights sum to zero")
        self.probs = np.array([self.weights[m] / total for m in MODES])
        self.stop_range = tuple(args.stop_range or TASK_STOP_RANGE.get(base, DEFAULT_STOP_RANGE))
        if not 0 <= self.stop_range[0] < self.stop_range[1]:
            raise SystemExit(f"--stop-range {self.stop_range}: need 0 ≤ LO < HI")


_WORKER = {}


def _init(task: str):
    warnings.filterwarnings("ignore")
    kind, env_id, env = envs.make(task)
    if kind != "metaworld":
        raise envs.EnvError(f"{task} is not a Meta-World task; scripted experts exist only there")
    base = env_id[: -len("-v3")]
    _WORKER.update(env=env, base=base, expert=expert_for(base), others={})


def _other(name: str):
    others = _WORKER["others"]
    if name not in others:
        others[name] = expert_for(name)
    return others[name]


def run_episode(job):
    cfg, i = job
    env, expert = _WORKER["env"], _WORKER["expert"]
    rng = np.random.default_rng([cfg.seed, i])
    mode = MODES[rng.choice(len(MODES), p=cfg.probs)]
    progress = i / max(cfg.episodes - 1, 1)
    noise = cfg.noise_max + (cfg.noise_min - cfg.noise_max) * progress
    noise = float(np.clip(noise * rng.uniform(0.7, 1.3), 0.0, 2.0))
    if mode != "expert":
        noise = 0.1  # only the expert follows the schedule; the failure modes add a little
    detail = {}
    policy = expert
    if mode == "other_task":
        choices = [t for t in DISTRACTORS if t != _WORKER["base"]]
        name = choices[rng.integers(len(choices))]
        policy = _other(name)
        detail["policy"] = name
    bias = np.zeros(4)
    if mode == "biased":
        bias[:3] = rng.uniform(-0.6, 0.6, size=3)
        detail["bias"] = [round(float(b), 3) for b in bias[:3]]
    stop_at = int(rng.integers(*cfg.stop_range)) if mode == "stop_short" else None
    delay = int(rng.integers(3, 11)) if mode == "delayed" else 0
    if stop_at is not None:
        detail["stop_at"] = stop_at
    if mode == "delayed":
        detail["delay"] = delay
    if mode != "random":
        detail["noise"] = round(noise, 3)

    horizon = env.horizon
    obs = env.reset(int(rng.integers(2**31)))
    d = obs.shape[0]
    o = np.empty((horizon, d), np.float32)
    no = np.empty((horizon, d), np.float32)
    a_out = np.empty((horizon, 4), np.float32)
    r = np.empty(horizon, np.float32)
    s = np.empty(horizon, bool)
    history = [obs]
    grip = 0.0
    for t in range(horizon):
        if mode == "random":
            a = rng.uniform(-1.0, 1.0, size=4)
        else:
            if stop_at is not None and t >= stop_at:
                a = np.array([0.0, 0.0, 0.0, grip])
            else:
                seen = history[max(0, len(history) - 1 - delay)]
                # A copy: some scripted policies (door-open) edit the observation in place.
                a = np.asarray(policy.get_action(seen.copy()), dtype=np.float64)
                grip = a[3]
            a = a + bias + noise * rng.standard_normal(4)
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        nxt, rew, term, trunc, succ = env.step(a)
        o[t], a_out[t], r[t], no[t], s[t] = obs, a, rew, nxt, succ
        obs = nxt
        history.append(obs)
        if len(history) > 16:
            history.pop(0)
        if term or trunc:
            if t != horizon - 1:
                raise envs.EnvError(f"episode ended early at step {t}")
    return {
        "i": i, "mode": mode, "detail": detail, "obs": o, "next_obs": no, "actions": a_out,
        "rewards": r, "success": s,
    }


def emit(event: dict):
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mcp_sim.datagen", description=__doc__.split("\n")[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--noise-max", type=float, default=1.0, help="expert noise std at the start")
    ap.add_argument("--noise-min", type=float, default=0.1, help="expert noise std at the end")
    ap.add_argument("--stop-range", type=int, nargs=2, metavar=("LO", "HI"), help="steps at which stop-short episodes halt, uniform in [LO, HI) (default: the task's TASK_STOP_RANGE entry, else 10 120)")
    ap.add_argument("--mode-weights", nargs="*", metavar="MODE=W", help=f"override mode weights (modes: {', '.join(MODES)})")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit("--episodes must be ≥ 1")
    try:
        envs.resolve(args.task)
    except envs.EnvError as e:
        emit({"event": "error", "kind": e.kind, "message": str(e)})
        return 2
    cfg = Config(args)
    t0 = time.time()
    jobs = [(cfg, i) for i in range(cfg.episodes)]
    results = [None] * cfg.episodes
    if args.workers > 1:
        ctx = mp.get_context("fork")
        pool = ctx.Pool(args.workers, initializer=_init, initargs=(cfg.task,))
        it = pool.imap(run_episode, jobs)
    else:
        _init(cfg.task)
        pool = None
        it = map(run_episode, jobs)
    done_success = 0
    for k, ep in enumerate(it):
        results[ep["i"]] = ep
        ok = bool(ep["success"].any())
        done_success += ok
        emit({"event": "episode", "done": k + 1, "total": cfg.episodes, "mode": ep["mode"],
              "success": ok, "return": float(ep["rewards"].sum()), "success_so_far": done_success / (k + 1)})
    if pool is not None:
        pool.close()
        pool.join()

    horizon = results[0]["rewards"].shape[0]
    n = horizon * cfg.episodes
    timeouts = np.zeros(n, bool)
    timeouts[horizon - 1 :: horizon] = True
    data = {
        "observations": np.concatenate([e["obs"] for e in results]),
        "actions": np.concatenate([e["actions"] for e in results]),
        "rewards": np.concatenate([e["rewards"] for e in results]),
        "next_observations": np.concatenate([e["next_obs"] for e in results]),
        "terminals": np.zeros(n, bool),
        "timeouts": timeouts,
        "success": np.concatenate([e["success"] for e in results]),
        "episode_ids": np.repeat(np.arange(cfg.episodes), horizon),
    }
    datasets.write(args.out, data)
    per_mode = {}
    for e in results:
        m = per_mode.setdefault(e["mode"], {"episodes": 0, "successes": 0, "return_sum": 0.0})
        m["episodes"] += 1
        m["successes"] += int(e["success"].any())
        m["return_sum"] += float(e["rewards"].sum())
    modes = {
        k: {"episodes": v["episodes"], "success": v["successes"] / v["episodes"], "mean_return": v["return_sum"] / v["episodes"]}
        for k, v in sorted(per_mode.items())
    }
    summary = {
        "task": cfg.task,
        "episodes": cfg.episodes,
        "transitions": n,
        "seed": cfg.seed,
        "episode_success": done_success / cfg.episodes,
        "modes": modes,
        "mode_weights": cfg.weights,
        "stop_range": list(cfg.stop_range),
        "noise_max": cfg.noise_max,
        "noise_min": cfg.noise_min,
        "seconds": time.time() - t0,
        "episodes_detail": [{"mode": e["mode"], **e["detail"], "success": bool(e["success"].any())} for e in results],
    }
    with open(args.out + ".json", "w") as f:
        json.dump(summary, f, indent=1)
    emit({"event": "done", "path": args.out, "summary": {k: v for k, v in summary.items() if k != "episodes_detail"}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
