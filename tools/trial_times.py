#!/usr/bin/env python3
"""Per-trial wall time of a sweep, read off its journal's lease events.

The journal keeps no clock of its own, but every lease and renewal carries the lease's
expiry (`expires_unix_ms`), each a fixed time-to-live after the event. So the time from a
lease to its last renewal is, to within one renewal interval (10 s), the time the lease ran.

For each finished trial it prints the deterministic and stochastic score, the minutes of the
lease that finished it, and how many leases it held: a trial with more than one resumed from
a checkpoint, so its last lease's time is not the trial's (RESULTS gives times only for
trials that ran in one lease).

    python3 tools/trial_times.py sweeps/budget/journal.jsonl
"""

import json
import sys


def main(path: str) -> None:
    leases: dict[str, dict] = {}  # lease id → {trial, start, last}
    per_trial: dict[str, list[str]] = {}
    done: dict[str, dict] = {}
    with open(path) as f:
        for line in f:
            e = json.loads(line)
            kind = e["event"]
            if kind == "leased":
                leases[e["lease_id"]] = {
                    "trial": e["trial"],
                    "start": e["expires_unix_ms"],
                    "last": e["expires_unix_ms"],
                }
                per_trial.setdefault(e["trial"], []).append(e["lease_id"])
            elif kind == "renewed" and e["lease_id"] in leases:
                leases[e["lease_id"]]["last"] = e["expires_unix_ms"]
            elif kind == "done":
                done[e["trial"]] = e
    print(f"{'trial':<10} {'det %':>6} {'stoch %':>8} {'min':>6} leases")
    for trial, e in done.items():
        lease = leases.get(e["lease_id"])
        minutes = (lease["last"] - lease["start"]) / 60000 if lease else float("nan")
        stoch = e.get("stochastic_score")
        stoch_text = f"{100 * stoch:8.1f}" if stoch is not None else f"{'-':>8}"
        n = len(per_trial.get(trial, []))
        print(f"{trial:<10} {100 * e['score']:6.1f} {stoch_text} {minutes:6.1f} {n}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: trial_times.py JOURNAL.jsonl")
    main(sys.argv[1])
