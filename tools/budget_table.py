#!/usr/bin/env python3
"""The budget report (`mcp sweep report --budget-out FILE.json`) as RESULTS' Markdown tables.

One table per task: a row per algorithm, a column per budget with the deterministic mean ±
std over seeds, the seeds' own scores in brackets and the stochastic mean after the slash
(all %), then the series' `flattened_at` and `no_gain_after`; under the tables each family's
budget by both rules. A cell read off a longer run's curve (DPPO, APPO: `read_off_steps`)
has no stochastic mean and is marked "read off". Everything comes from the JSON, so a table
in RESULTS can be remade from the committed file:

    python3 tools/budget_table.py docs/results/budget.json
"""

import json
import sys


def pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f}"


def steps_text(s: float | None) -> str:
    return "—" if s is None else f"{int(s) // 1000}k"


def main(path: str) -> None:
    d = json.load(open(path))
    # The per-seed scores and stochastic means are in `entries`, keyed by task, algorithm, steps.
    entries = {}
    for e in d.get("entries", []):
        task = e.get("task") or d.get("fixed", {}).get("task")
        entries[(task, e["algorithm"], int(e["steps"]))] = e
    print(f"{d['sweep']}: {d['trials']['done']} of {d['trials']['total']} trials, "
          f"complete: {str(d['complete']).lower()}; {d['score']}")
    for task, algs in sorted(d["tasks"].items()):
        budgets = sorted({int(p["steps"]) for a in algs.values() for p in a["points"]})
        print()
        print(f"| {task} | " + " | ".join(steps_text(b) for b in budgets)
              + " | flattened_at | no_gain_after |")
        print("|---" * (len(budgets) + 3) + "|")
        for alg, series in algs.items():
            cells = []
            by_steps = {int(p["steps"]): p for p in series["points"]}
            for b in budgets:
                p = by_steps.get(b)
                if p is None:
                    cells.append("")
                    continue
                cell = f"{pct(p['mean'])} ± {pct(p['std'])}"
                e = entries.get((task, alg, b))
                if e is not None and e.get("scores"):
                    cell += " (" + ", ".join(pct(s) for s in e["scores"]) + ")"
                if p.get("read_off_steps") is not None:
                    cell += " read off"
                elif e is not None and e.get("stochastic_mean") is not None:
                    cell += f" / {pct(e['stochastic_mean'])}"
                cells.append(cell)
            print(f"| {alg} | " + " | ".join(cells) + f" | {steps_text(series['flattened_at'])}"
                  f" | {steps_text(series['no_gain_after'])} |")
    print()
    for fam, f in sorted(d.get("families", {}).items()):
        print(f"family {fam} ({', '.join(f['from'])}): no_gain {steps_text(f['no_gain'])}, "
              f"flattened {steps_text(f['budget'])}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: budget_table.py BUDGET.json")
    main(sys.argv[1])
