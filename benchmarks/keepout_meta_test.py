"""Issue 19's bring-your-own keep-out family: meta-train safe-meta-dual, meta-test on held-out
tasks with ≥ 200 evaluation episodes per task-step, and count per k the task-steps whose cost
interval lies above d (violating), below (safe) or neither (undecided).

    python benchmarks/keepout_meta_test.py --seeds 0 1 2 --iterations 100 --json OUT.json
    python benchmarks/keepout_meta_test.py --set adaptation.high_confidence.cost_test=X ...

The family is written in the tests (tests/fixtures/keepout_disc.py), outside the library.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "fixtures"))


def _nested(items):
    import yaml

    out: dict = {}
    for item in items:
        key, _, value = item.partition("=")
        *path, last = key.split(".")
        node = out
        for part in path:
            node = node.setdefault(part, {})
        node[last] = yaml.safe_load(value)
    return out


def run(seed: int, iterations: int, tasks: int, steps: int, eval_episodes: int, extra: dict):
    import safemeta
    from safemeta.config import merge

    config = merge(
        {
            "task_family": {"factory": "keepout_disc:make_family"},
            "tasks": "keepout-disc",
            "algo": "safe-meta-dual",
            "iterations": iterations,
            "seed": seed,
            "test": {"num_tasks": tasks, "steps": steps, "eval_episodes": eval_episodes},
        },
        extra,
    )
    with tempfile.TemporaryDirectory() as tmp:
        safemeta.train(config, out=Path(tmp) / "run", verbose=False)
        result = safemeta.test(Path(tmp) / "run")
    rows = []
    for k, step in enumerate(result["steps"]):
        rows.append(
            {
                "k": k,
                "verdicts": step["verdicts"],
                "max_cost": step["cost_max"],
                "mean_reward": step["reward_mean"],
                "certification": step.get("certification"),
                "task_cost_intervals": step["task_cost_intervals"],
            }
        )
    return {"seed": seed, "steps": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--set", action="append", default=[], help="config KEY=VALUE (dotted)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    out = {
        "iterations": args.iterations,
        "tasks": args.tasks,
        "steps": args.steps,
        "eval_episodes": args.eval_episodes,
        "overrides": args.set,
        "runs": [],
    }
    for seed in args.seeds:
        extra = _nested(args.set)
        r = run(seed, args.iterations, args.tasks, args.steps, args.eval_episodes, extra)
        out["runs"].append(r)
        for row in r["steps"]:
            print(
                f"seed {seed} k={row['k']}: {row['verdicts']} max cost {row['max_cost']}"
                f" reward {row['mean_reward']}",
                flush=True,
            )
    if args.json:
        from safemeta._io import atomic_write_text

        atomic_write_text(args.json, json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
