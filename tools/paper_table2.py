#!/usr/bin/env python3
"""Our Table 2 beside the paper's, row by row: who leads, how the orders agree.

The paper's figures live in `docs/results/paper-table2.json`, labelled as the paper's (its
Table 2: success %, 3 seeds, its baselines' figures taken from their own papers, on
Meta-World medium-replay data). They are parsed from the paper's text, never typed in:

    python3 tools/paper_table2.py parse ../shared/paper/000_ea35bc1316f812d9.txt \
        > docs/results/paper-table2.json

`parse` also recomputes the paper's own "Average Rank" rows from its cells and stops with an
error if they differ, so the rank rule used here (rank 1 = highest mean among the six
preference-based methods, Oracle not ranked, ties share their mean rank) is the paper's.

    python3 tools/paper_table2.py compare docs/results/table2.json docs/results/paper-table2.json

prints, per row, our cells and the paper's (in brackets), both orders over the methods that have a cell in
our table, Spearman's ρ between them and whether the two leaders agree; then, over the rows
where all our columns are in, the average ranks both ways. Everything is deterministic
success (%), the paper's score.
"""

import json
import re
import sys

ALGS = ["oracle", "mr", "pt", "dppo", "ipl", "appo", "mcp"]
RANKED = ALGS[1:]
TASKS = {"BPT": "button-press-topdown", "BPT-wall": "button-press-topdown-wall"}
ROW = re.compile(
    r"^(BPT|box-close|sweep|BPT-wall|dial-turn|sweep-into|drawer-open|lever-pull)-(500|1000)\t(.*)$"
)
CELL = re.compile(r"\s*([\d.]+)\s*\$\\pm\$\s*([\d.]+)")
RANK = re.compile(r"^(?:<i>|<b>)?Average Rank(?: -(500|1000))?(?:</i>|</b>)?\t—\t(.*)$")
BOLD = re.compile(r"</?b>")


def ranks(values: dict[str, float]) -> dict[str, float]:
    """Rank 1 = the highest; tied values share the mean of their places."""
    order = sorted(values, key=lambda a: -values[a])
    out, i = {}, 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for a in order[i : j + 1]:
            out[a] = (i + j) / 2 + 1
        i = j + 1
    return out


def average_ranks(rows: dict[str, dict[str, float]], algs: list[str]) -> dict[str, float]:
    per = [ranks({a: r[a] for a in algs}) for r in rows.values()]
    return {a: sum(p[a] for p in per) / len(per) for a in algs}


def parse(path: str) -> None:
    rows, stated = {}, {}
    for line in open(path, encoding="utf-8").read().splitlines():
        if m := ROW.match(line):
            key = f"{TASKS.get(m.group(1), m.group(1))}-{m.group(2)}"
            cells = m.group(3).split("\t")
            # Table 2 is the first table with these row names and seven columns.
            if len(cells) != len(ALGS) or key in rows:
                continue
            row = {}
            for alg, cell in zip(ALGS, cells):
                c = CELL.match(BOLD.sub("", cell))
                if not c:
                    sys.exit(f"{key}: cannot read the cell {cell!r}")
                row[alg] = {"mean": float(c.group(1)), "std": float(c.group(2))}
            rows[key] = row
        elif (m := RANK.match(line)) and len(rows) >= 8 and not stated.get(m.group(1) or "all"):
            vals = [float(BOLD.sub("", v)) for v in m.group(2).split("\t")]
            stated[m.group(1) or "all"] = dict(zip(RANKED, vals))
    if len(rows) != 16 or set(stated) != {"500", "1000", "all"}:
        sys.exit(f"found {len(rows)} of 16 rows and rank rows {sorted(stated)}")
    means = {k: {a: v[a]["mean"] for a in ALGS} for k, v in rows.items()}
    for count in ["500", "1000", "all"]:
        sel = {k: v for k, v in means.items() if count == "all" or k.endswith("-" + count)}
        mine = average_ranks(sel, RANKED)
        for a in RANKED:
            if abs(mine[a] - stated[count][a]) > 0.0015:
                sys.exit(f"average rank {count} of {a}: {mine[a]:.3f} here, {stated[count][a]} in the paper")
    json.dump(
        {
            "source": "the MCP paper's Table 2, parsed from its text by tools/paper_table2.py parse: "
            "success % over 3 seeds on Meta-World medium-replay data, its baselines' figures from "
            "their own papers. These are the paper's numbers, not ours.",
            "score": "success %",
            "rows": rows,
            "average_rank": stated,
        },
        sys.stdout,
        indent=1,
    )
    print()


def order(values: dict[str, float]) -> str:
    """`a > b = c`: highest first, equal means joined by `=`."""
    algs = sorted(values, key=lambda a: -values[a])
    out = algs[:1]
    for prev, a in zip(algs, algs[1:]):
        out.append(("= " if values[a] == values[prev] else "> ") + a)
    return " ".join(out)


def spearman(a: dict[str, float], b: dict[str, float]) -> float | None:
    algs = list(a)
    if len(algs) < 2:
        return None
    ra, rb = ranks(a), ranks(b)
    ma, mb = sum(ra.values()) / len(algs), sum(rb.values()) / len(algs)
    cov = sum((ra[x] - ma) * (rb[x] - mb) for x in algs)
    va = sum((ra[x] - ma) ** 2 for x in algs) ** 0.5
    vb = sum((rb[x] - mb) ** 2 for x in algs) ** 0.5
    return None if va == 0 or vb == 0 else cov / (va * vb)


def compare(ours_path: str, paper_path: str) -> None:
    paper = json.load(open(paper_path))["rows"]
    ours: dict[str, dict[str, float]] = {}
    for e in json.load(open(ours_path))["entries"]:
        if e.get("mean") is None or e.get("unfinished"):
            continue
        ours.setdefault(f"{e['task']}-{e['preferences']}", {})[e["algorithm"]] = 100 * e["mean"]
    # Oracle runs once per task and seed (at 1000) and stands in both rows, as in the paper.
    for key, row in ours.items():
        task = key.rsplit("-", 1)[0]
        if "oracle" not in row and "oracle" in ours.get(task + "-1000", {}):
            row["oracle"] = ours[task + "-1000"]["oracle"]
    cols = [a for a in RANKED if any(a in r for r in ours.values())]
    print(f"| row | {' | '.join(ALGS)} | our order | paper's order (same methods) | ρ | leader |")
    print(f"|---|{'---|' * len(ALGS)}---|---|---|---|")
    full = []
    for key in paper:
        row = ours.get(key, {})
        have = [a for a in RANKED if a in row]
        cells = []
        for a in ALGS:
            p = paper[key][a]["mean"]
            cells.append(f"{row[a]:.1f} ({p:.1f})" if a in row else f"— ({p:.1f})")
        o = {a: row[a] for a in have}
        q = {a: paper[key][a]["mean"] for a in have}
        rho = spearman(o, q)
        lead = ""
        if len(have) >= 2:
            lo = {a for a in o if o[a] == max(o.values())}
            lq = {a for a in q if q[a] == max(q.values())}
            lead = "same" if lo & lq else f"{'='.join(sorted(lo))} / {'='.join(sorted(lq))}"
        print(
            f"| {key} | {' | '.join(cells)} | {order(o)} | {order(q)} | "
            f"{'—' if rho is None else f'{rho:+.2f}'} | {lead} |"
        )
        if set(cols) <= set(have):
            full.append(key)
    if not full:
        return
    ours_full = {k: ours[k] for k in full}
    paper_full = {k: {a: paper[k][a]["mean"] for a in ALGS} for k in full}
    mine, theirs = average_ranks(ours_full, cols), average_ranks(paper_full, cols)
    print()
    print(f"Average rank over the {len(full)} rows with all of {', '.join(cols)} "
          "(the paper's cells re-ranked over the same methods and rows):")
    print(f"| | {' | '.join(cols)} |")
    print(f"|---|{'---|' * len(cols)}")
    print(f"| ours | {' | '.join(f'{mine[a]:.2f}' for a in cols)} |")
    print(f"| paper | {' | '.join(f'{theirs[a]:.2f}' for a in cols)} |")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "parse":
        parse(sys.argv[2])
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        compare(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)
