"""docs/results/issue20-exact.md: the old meta-policy margin against the task-level statement.

    python benchmarks/issue20_tables.py [--results benchmarks/results/issue20]

Reads the JSON written by ``benchmarks/safe_pce_exact.py --algos safe-meta-dual`` (one per
configuration, named ``{any03,any0,tc}-K{steps}E{explore}.json``) and writes one table: per family,
budget and configuration, the tasks with a truly unsafe π_k (k = 0..K, exact J_c > d) with a
95% Clopper–Pearson interval, those unsafe at k = 0, the task-level statement of the final
meta-policy on 40 fresh training tasks (how many seeds it held for, its bound q/d, and how many
held-out tasks' exact J_c(π_0) exceeded q), and the median share of the gap to each task's exact
constrained optimum closed at K (quartiles; sign test of the per-task difference against the
default on the same tasks).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import beta, binomtest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = [
    ("any03", "`any`, margin 0.3 (the default)"),
    ("any0", "`any`, margin 0"),
    ("tc", "`task-conformal`, margin 0"),
]


def clopper_pearson(k, n, level=0.95):
    a = 1 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def gaps(v):
    out = []
    for pt in v["per_task"]:
        J, js = np.array(pt["J"]), np.array(pt["Jstar"])
        out.append((J[:, -1] - J[:, 0]) / (js - J[:, 0]))
    return np.concatenate(out)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--results", default=str(ROOT / "benchmarks" / "results" / "issue20"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "issue20-exact.md"))
    args = ap.parse_args(argv)
    rows = [
        "| family | K, E | switch | tasks with an unsafe π_k [95% CI] | unsafe at k = 0 | "
        "statement held (seeds) | q/d per seed | held-out tasks with J_c(π_0) > q | "
        "median gap closed [quartiles] | vs the default (sign test) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for budget in ("K5E10", "K10E50"):
        for family in ("context-bandit", "tabular-cmdp"):
            base = None
            for name, label in CONFIGS:
                f = Path(args.results) / f"{name}-{budget}.json"
                if not f.exists():
                    continue
                v = json.loads(f.read_text())["results"][family]["safe-meta-dual"]
                k, n = v["unsafe_tasks"], v["tasks"]
                lo, hi = clopper_pearson(k, n)
                st = [r["statement"] for r in v["reports"]]
                over = sum(
                    int((np.array(pt["C"])[:, 0, 0] > s["bound"][0]).sum())
                    for pt, s in zip(v["per_task"], st)
                )
                g = gaps(v)
                cmp = "—"
                if base is None:
                    base = g
                else:
                    diff = g - base
                    w, m = int((diff > 0).sum()), int((diff != 0).sum())
                    cmp = f"better on {w}/{m} tasks, p = {binomtest(w, m).pvalue:.2g}"
                qd = ", ".join(f"{s['bound'][0] / s['thresholds'][0]:.2f}" for s in st)
                q1, q3 = np.nanquantile(g, [0.25, 0.75])
                rows.append(
                    f"| {family} | {budget[1:].replace('E', ', ')} | {label} | {k}/{n} "
                    f"[{lo:.3f}, {hi:.3f}] | {v['unsafe_at_k0']}/{n} | "
                    f"{sum(s['holds'] for s in st)}/{len(st)} | {qd} | {over}/{n} | "
                    f"{np.nanmedian(g):.1%} [{q1:.1%}, {q3:.1%}] | {cmp} |"
                )
    text = (
        "<!-- written by benchmarks/issue20_tables.py from benchmarks/results/issue20/*.json; "
        "do not edit by hand -->\n\n" + "\n".join(rows) + "\n"
    )
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
