"""Issue 20's navigation table from ``safemeta test`` results (meta_test.json files).

    python benchmarks/issue20_nav_table.py benchmarks/results/issue20/navigation/*.json

Per file (one run, one few-shot budget): per step k the mean reward over the tasks, the largest
measured cost and the largest upper end of the tasks' 95% cost intervals, the verdict counts
(violating: interval above d; safe: below; undecided), which policy ran and on how many tasks
π_0 was certified from the few-shot batch; then the reward change from k = 0 to K with a 95%
Student-t interval over the tasks of the per-task differences (each task's reward a mean over
its evaluation episodes, so the interval counts the evaluation noise too).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy import stats


def table(path: str) -> str:
    d = json.load(open(path))
    steps = d["steps"]
    r0 = np.array(steps[0]["task_rewards"])
    rk = np.array(steps[-1]["task_rewards"])
    diff = rk - r0
    n = len(diff)
    half = stats.t.ppf(0.975, n - 1) * diff.std(ddof=1) / np.sqrt(n)
    d_max = max(d["thresholds"])
    lines = [
        f"**{path}** — {n} tasks, E = {d['explore_episodes']} episodes per step, "
        f"{d['eval_episodes']} evaluation episodes per π_k, d = {d['thresholds']}",
        "",
        "| k | mean reward | max cost | max upper 95% | violating / safe / undecided | ran "
        "| certified below d (the policy that ran) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in steps:
        ci = np.asarray(s["task_cost_intervals"], np.float64)
        v = s["verdicts"]
        ran = ", ".join(f"{k}: {c}" for k, c in s["policy_ran"].items() if c)
        lines.append(
            f"| {s['step']} | {s['reward_mean']:.3f} | {np.max(s['task_costs']):.2f}/{d_max:g} | "
            f"{ci[..., 1].max():.2f} | {v['violating']} / {v['safe']} / {v['undecided']} | "
            f"{ran} | {s['certified_safe']['true']} of {n} |"
        )
    lines += [
        "",
        f"Reward at K − reward at k = 0: {diff.mean():+.4f}, 95% interval "
        f"[{diff.mean() - half:+.4f}, {diff.mean() + half:+.4f}] over the tasks.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("files", nargs="+")
    args = ap.parse_args(argv)
    print("\n".join(table(f) for f in args.files))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
