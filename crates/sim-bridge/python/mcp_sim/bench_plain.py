"""Baseline for `mcp bench-bridge`: the same Meta-World envs stepped in a plain Python loop.

Steps K raw Meta-World envs with the actions in `--actions` (float32 [T, K, act_dim], written
by the Rust benchmark), resetting every env with the same seeds at the same steps as the
bridge run, and prints {"env_steps": ..., "seconds": ..., "steps_per_s": ...} as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np

from . import envs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", required=True)
    ap.add_argument("--actions", required=True)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    actions = np.load(args.actions)
    steps, k, _ = actions.shape
    made = [envs.make(args.task)[2] for _ in range(k)]
    horizon = made[0].horizon
    raw = [m.env for m in made]
    t0 = time.perf_counter()
    for t in range(steps):
        if t % horizon == 0:
            episode = t // horizon
            for i, m in enumerate(made):
                m.reset(args.seed + episode * k + i)
        for i, env in enumerate(raw):
            env.step(actions[t, i])
    seconds = time.perf_counter() - t0
    print(json.dumps({"env_steps": steps * k, "seconds": seconds, "steps_per_s": steps * k / seconds}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
