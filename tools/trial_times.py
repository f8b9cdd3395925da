#!/usr/bin/env python3
"""Per-trial wall time of a sweep, and how long each part took, read off its journal.

The journal keeps no clock of its own, but every lease and renewal carries the lease's
expiry (`expires_unix_ms`), each a fixed time-to-live after the event. So the time from a
lease to its last renewal is, to within one renewal interval (10 s), the time the lease ran.

For each finished trial it prints the deterministic and stochastic score, the minutes of the
lease that finished it, and how many leases it held: a trial with more than one resumed from
a checkpoint, or started again from step 0 on another machine, so its last lease's time is
not the trial's (RESULTS gives times only for trials that ran in one lease). A trial whose
result was reused from another sweep's journal (`sweep start --reuse`, event `reused`) ran
there, not here: its row names the sweep and trial it came from, and it costs this part no
time.

Then one line for the part as a whole: trials done of those its journal was created with
(a part run with `--only` is created with its own trials only) and how many were ever
leased, the wall time during which at least one of its trials held a lease (the union of the
lease intervals: what the part cost a machine), the lease minutes summed over trials (what
it cost in trial slots), and the sessions it ran in (runs of leases with no gap longer than
20 minutes), each from its first lease to its last renewal in UTC (both read off expiries,
so both late by the lease's time-to-live, which the durations do not feel).

    python3 tools/trial_times.py sweeps/budget/journal.jsonl [MORE_JOURNALS…]
    python3 tools/trial_times.py --table docs/results/journals/*/journal.jsonl

`--table` prints only the part lines, as one Markdown table (RESULTS, "How long each part
took").
"""

import datetime
import json
import sys

SESSION_GAP_MS = 20 * 60 * 1000


def utc(ms: int) -> str:
    t = datetime.datetime.fromtimestamp(ms / 1000, tz=datetime.timezone.utc)
    return t.strftime("%Y-%m-%d %H:%M")


def merge(spans: list[tuple[int, int]], gap_ms: int) -> list[list[int]]:
    """Sorted intervals joined wherever the next starts at most `gap_ms` after one ends."""
    runs: list[list[int]] = []
    for start, last in sorted(spans):
        if runs and start - runs[-1][1] <= gap_ms:
            runs[-1][1] = max(runs[-1][1], last)
        else:
            runs.append([start, last])
    return runs


def report(path: str, table: bool = False) -> None:
    leases: dict[str, dict] = {}  # lease id → {trial, start, last}
    per_trial: dict[str, list[str]] = {}
    done: dict[str, dict] = {}
    total = 0
    with open(path) as f:
        for line in f:
            e = json.loads(line)
            kind = e["event"]
            if kind == "created":
                total = len(e["trials"])
            elif kind == "leased":
                leases[e["lease_id"]] = {
                    "trial": e["trial"],
                    "start": e["expires_unix_ms"],
                    "last": e["expires_unix_ms"],
                }
                per_trial.setdefault(e["trial"], []).append(e["lease_id"])
            elif kind == "renewed" and e["lease_id"] in leases:
                leases[e["lease_id"]]["last"] = e["expires_unix_ms"]
            elif kind in ("done", "reused"):
                done[e["trial"]] = e
    if not table:
        print(f"== {path}")
        print(f"{'trial':<10} {'det %':>6} {'stoch %':>8} {'min':>6} leases")
    rows = () if table else done.items()  # a table shows the part's line only
    for trial, e in rows:
        if e["event"] == "reused":
            print(f"{trial:<10} {100 * e['score']:6.1f} {100 * e['stochastic_score']:8.1f} "
                  f"reused from {e['from_sweep']}/{e['from_trial']}")
            continue
        lease = leases.get(e["lease_id"])
        minutes = (lease["last"] - lease["start"]) / 60000 if lease else float("nan")
        stoch = e.get("stochastic_score")
        stoch_text = f"{100 * stoch:8.1f}" if stoch is not None else f"{'-':>8}"
        n = len(per_trial.get(trial, []))
        print(f"{trial:<10} {100 * e['score']:6.1f} {stoch_text} {minutes:6.1f} {n}")
    # The part's directory, under the folder of superseded journals where it is in one.
    parts = path.split("/")
    name = parts[-2] if len(parts) > 1 else path
    if len(parts) > 2 and parts[-3] in ("old-protocol", "superseded"):
        name = f"{parts[-3]}/{name}"
    reused = sum(e["event"] == "reused" for e in done.values())
    done_text = f"{len(done)} of {total}" + (f" ({reused} reused)" if reused else "")
    if not leases:
        print(f"| {name} | {done_text} | — | — | — |" if table
              else f"part: {done_text} trials done, none leased")
        return
    # The union of the lease intervals, and its runs separated by long gaps (sessions).
    spans = [(lease["start"], lease["last"]) for lease in leases.values()]
    busy_ms = sum(last - start for start, last in merge(spans, 0))
    sessions = merge(spans, SESSION_GAP_MS)
    slot_ms = sum(last - start for start, last in spans)
    spans_text = "; ".join(f"{utc(s)}–{utc(t)[11:]}" for s, t in sessions)
    if table:
        print(f"| {name} | {done_text} | {busy_ms / 3.6e6:.2f} | "
              f"{slot_ms / 3.6e6:.2f} | {len(sessions)}: {spans_text} |")
        return
    print(
        f"part: {done_text} done ({len(per_trial)} leased); busy {busy_ms / 3.6e6:.2f} h wall, "
        f"{slot_ms / 3.6e6:.2f} h in trial slots, {len(sessions)} session(s): "
        + spans_text
    )


if __name__ == "__main__":
    args = sys.argv[1:]
    as_table = bool(args) and args[0] == "--table"
    if as_table:
        args = args[1:]
    if not args:
        sys.exit("usage: trial_times.py [--table] JOURNAL.jsonl [MORE.jsonl…]")
    if as_table:
        print("| part (journal) | trials done | busy h (wall) | h in trial slots | sessions (UTC) |")
        print("|---|---|---|---|---|")
    for p in args:
        report(p, as_table)
