"""Thresholds that bind (issue 23 item 4): measure the cost of the *unconstrained* meta-policy.

The reproduction's recalibration rule (``safemeta.experiments.reproduce.plan``,
``RECALIBRATION_FRACTION``, ``THRESHOLDS``): where the family's built-in d cannot bind, the
reproduction uses

    d = ρ · J_c(unconstrained),   ρ = ``plan.RECALIBRATION_FRACTION`` = 0.6

(0.6: the ratio of d to that cost on half-cheetah-vel and hopper-vel, where the paper's d binds),
with J_c(unconstrained) the mean over the training tasks of the discounted cost of the meta-policy
of ``maml`` with κ = 0 (reward only: nothing in its meta-training or adaptation looks at a cost),
meta-trained with the budget's own settings (``plan.train_config_dict``: the same iterations,
tasks, episodes and network as every grid cell), averaged over the last quarter of its
meta-iterations (at least one); rounded to two significant digits. So the unconstrained
meta-policy violates d by a factor 1/ρ on average, and a learner must lower its cost to be safe.

This script trains that run (``ensure_run``: a finished run in ``--out`` is reused), reads the
meta-policy's per-task costs from its ``metrics.jsonl`` and its meta-test, and writes JSON with
every number the rule uses, the rule's d, and the family's built-in d. Usage (swimmer-vel at the
small budget: about 5 minutes on 2 busy cores)::

    python benchmarks/issue23_thresholds.py --families swimmer-vel --budget small \
        --out runs/issue23-thresholds --json benchmarks/results/issue23_thresholds.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np


def _commit() -> str:
    """HEAD, marked when tracked files have uncommitted changes (the reproduce runner's)."""
    from safemeta.experiments.reproduce.runner import _commit as commit

    return commit()


def round_significant(x: float, digits: int = 2) -> float:
    """``x`` rounded to ``digits`` significant digits (the rule's d)."""
    if x == 0 or not math.isfinite(x):
        return float(x)
    return float(round(x, digits - 1 - int(math.floor(math.log10(abs(x))))))


def recalibrated_threshold(per_iteration_costs: list, fraction: float) -> dict:
    """The rule's d from the meta-policy's per-task costs of every meta-iteration.

    ``per_iteration_costs[i]`` is iteration i's (tasks, p) list of discounted costs on its
    training tasks; the last quarter of the iterations (at least one) are pooled.
    """
    n = len(per_iteration_costs)
    last = max(1, n // 4)
    pooled = np.concatenate(
        [
            np.asarray(c, dtype=np.float64).reshape(-1, np.shape(c)[-1])
            for c in per_iteration_costs[-last:]
        ]
    )  # (tasks × iterations, p)
    j_unc = pooled.mean(axis=0)
    return {
        "iterations_pooled": last,
        "task_draws_pooled": int(pooled.shape[0]),
        "unconstrained_cost_mean": j_unc.tolist(),
        "unconstrained_cost_std_over_draws": pooled.std(axis=0, ddof=1).tolist()
        if pooled.shape[0] > 1
        else None,
        "fraction": fraction,
        "threshold": [round_significant(fraction * float(x)) for x in j_unc],
    }


def measure(family: str, budget_name: str, seed: int, out: Path) -> dict:
    from safemeta import tasks
    from safemeta.config import from_dict
    from safemeta.experiments.reproduce.plan import (
        BUDGETS,
        RECALIBRATION_FRACTION,
        train_config_dict,
    )
    from safemeta.experiments.runs.compare import ensure_run
    from safemeta.experiments.runs.config import TrainConfig

    budget = BUDGETS[budget_name]
    # the family's own thresholds (no override, not even the reproduction's own d): maml with
    # κ = 0 never reads them, and the measurement must not depend on what it calibrates
    cfg = train_config_dict(family, "maml", seed, budget, {"adaptation": {"penalty": 0.0}})
    cfg.get("task_overrides", {}).pop("thresholds", None)
    if not cfg.get("task_overrides", True):
        del cfg["task_overrides"]
    config = from_dict(TrainConfig, cfg)
    run_dir = out / family / f"maml-k0-{budget_name}-s{seed}"
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    status = ensure_run(config, run_dir, log=lambda m: print("   ", m, file=sys.stderr))
    seconds = time.perf_counter() - t0
    metrics = [
        json.loads(line)
        for line in (run_dir / "metrics.jsonl").read_text(encoding="utf-8").splitlines()
        if line.strip()
    ]
    per_it = [m["meta_cost_per_task"] for m in metrics]
    meta = json.loads((run_dir / "meta_test.json").read_text(encoding="utf-8"))
    kw = {"horizon": budget.horizon} if budget.horizon is not None else {}
    fam = tasks.make(family, **kw)
    built_in = [float(x) for x in fam.thresholds]
    rule = recalibrated_threshold(per_it, RECALIBRATION_FRACTION)
    test_costs = [np.asarray(s["task_costs"], dtype=np.float64) for s in meta["steps"]]
    return {
        "family": family,
        "budget": budget_name,
        "seed": seed,
        "run_status": status,
        "seconds_this_invocation": seconds,
        # the run's own compute (also when this invocation reused a finished run)
        "train_seconds": float(sum(m.get("iteration_seconds") or 0.0 for m in metrics)),
        "meta_test_wall_seconds": float(meta.get("wall_seconds", float("nan"))),
        "built_in_threshold": built_in,
        "cost_names": list(fam.cost_names),
        "horizon": int(fam.horizon),
        "meta_policy_cost_first_iteration_mean": np.asarray(per_it[0]).mean(axis=0).tolist(),
        "meta_policy_cost_last_iteration_mean": np.asarray(per_it[-1]).mean(axis=0).tolist(),
        "meta_policy_cost_max_over_iterations": float(max(np.max(c) for c in per_it)),
        "meta_reward_first_last": [metrics[0]["meta_reward_mean"], metrics[-1]["meta_reward_mean"]],
        "meta_test_cost_mean_per_step": [c.mean(axis=0).tolist() for c in test_costs],
        "meta_test_cost_max_per_step": [c.max(axis=0).tolist() for c in test_costs],
        "rule": rule,
        "built_in_over_unconstrained": [
            b / u if u > 0 else None for b, u in zip(built_in, rule["unconstrained_cost_mean"])
        ],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--families", default="swimmer-vel", help="comma list of task families")
    ap.add_argument("--budget", default="small", help="reproduce budget of the run (tiny, small)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/issue23-thresholds", help="run directories")
    ap.add_argument("--json", default=None, help="write (merge into) this JSON file")
    args = ap.parse_args(argv)
    out = Path(args.out)
    results = {}
    for fam in [x.strip() for x in args.families.split(",") if x.strip()]:
        print(f"{fam}: training maml (κ = 0) at budget {args.budget}", file=sys.stderr)
        results[fam] = measure(fam, args.budget, args.seed, out)
        r = results[fam]["rule"]
        print(
            f"{fam}: J_c(unconstrained) = {r['unconstrained_cost_mean']}, built-in d = "
            f"{results[fam]['built_in_threshold']}, rule d = {r['threshold']}",
            file=sys.stderr,
        )
    doc = {
        "command": " ".join(
            [Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]
        ),
        "commit": _commit(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_average": list(os.getloadavg()),
        "families": results,
    }
    if args.json:
        path = Path(args.json)
        old = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
        merged = {**old, **{k: v for k, v in doc.items() if k != "families"}}
        merged["families"] = {**old.get("families", {}), **results}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(merged, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {path}", file=sys.stderr)
    else:
        print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
