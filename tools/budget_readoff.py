#!/usr/bin/env python3
"""A long run's score at shorter budgets, read off its own curve.

For each run directory (one with `evals.csv`, as the evaluator writes it), the score a run of
each budget would have had: the mean of its last 5 evaluations up to that step, deterministic
and stochastic (%) — the rule of the budget layout's read-off (`ConfigResult::read_off_at` in
crates/sweep/src/report.rs, `SCORE_LAST`), which only reads off budgets a configuration has
no runs of its own at; this reads every budget off the one run. Only for algorithms that schedule nothing by the run's length (DPPO,
APPO: a run's first n steps are an n-step run's), so that budgets can be compared within one
run, on one machine:

    python3 tools/budget_readoff.py --budgets 40000,60000,80000 sweeps/budget/runs/budget-c034-s*
"""

import argparse
import csv
import os


def readoff(run: str, budgets: list[int], last: int = 5) -> list[tuple[int, float, float] | None]:
    rows = list(csv.DictReader(open(os.path.join(run, "evals.csv"))))
    by_step = {int(r["step"]): r for r in rows}
    out = []
    for b in budgets:
        # As read_off_at: up to `last` evaluations, and only if the run evaluated at b itself.
        steps = [s for s in sorted(by_step) if s <= b][-last:]
        if not steps or steps[-1] != b:
            out.append(None)  # the run has not reached b (or has no snapshot at b)
            continue
        det = sum(float(by_step[s]["success_rate"]) for s in steps) / len(steps)
        sto = sum(float(by_step[s]["stochastic_success_rate"]) for s in steps) / len(steps)
        out.append((b, 100 * det, 100 * sto))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budgets", default="10000,20000,40000,60000,80000",
                    help="comma-separated step counts")
    ap.add_argument("runs", nargs="+", help="run directories with evals.csv")
    a = ap.parse_args()
    budgets = [int(b) for b in a.budgets.split(",")]
    print("| run | " + " | ".join(f"{b // 1000}k" for b in budgets) + " |")
    print("|---" * (len(budgets) + 1) + "|")
    for run in sorted(a.runs):
        cells = ["—" if c is None else f"{c[1]:.1f} / {c[2]:.1f}" for c in readoff(run, budgets)]
        print(f"| {os.path.basename(os.path.normpath(run))} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
