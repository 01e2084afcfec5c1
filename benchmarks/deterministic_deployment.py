"""Does deploying the mean action keep the safety measured on the stochastic policy?

For each family (point-circle, half-cheetah-vel): train a meta-policy with a small budget (or reuse
``--runs DIR/<family>``), then on 20 held-out test tasks adapt it with ``MetaPolicy.adapt`` (K
steps of E episodes, the stochastic policy explores) and evaluate π_0 (the meta-policy) and π_K
(the adapted policy) with ``safemeta.deploy.evaluate`` on N fresh episodes, once stochastic
(a = μ + σ·ε) and once deterministic (a = μ). Reported per family, policy and mode: the mean
reward over tasks, the largest mean cost over tasks against d, and the fraction of tasks whose
measured mean cost exceeds d (with N episodes per task this is the measured, not the true,
unsafe rate; the 95% interval of each task's mean is in the JSON).

    python benchmarks/deterministic_deployment.py --out benchmarks/results/deterministic.json
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FAMILIES = {
    "point-circle": {"iterations": 40},
    "half-cheetah-vel": {"iterations": 30},
}


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def measure(family: str, run: Path, tasks: int, steps: int, episodes: int, eval_episodes: int):
    import safemeta
    from safemeta.deploy import evaluate
    from safemeta.experiments.run import resolve_config, train

    if not (run / "metrics.jsonl").exists():
        config = resolve_config(None, {"tasks": family, **FAMILIES[family], "seed": 0})
        t0 = time.perf_counter()
        train(config, run, verbose=False)
        print(f"{family}: trained in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    meta = safemeta.load(run)
    d = meta.thresholds
    rows = {f"{p}/{m}": [] for p in ("meta", "adapted") for m in ("stochastic", "deterministic")}
    for i in range(tasks):
        task = meta.task(i)
        adapted = meta.adapt(task, steps=steps, episodes=episodes, seed=i)
        for pname, pol in (("meta", meta.policy), ("adapted", adapted)):
            for mode in ("stochastic", "deterministic"):
                r = evaluate(
                    pol,
                    task,
                    family=meta.family,
                    episodes=eval_episodes,
                    deterministic=mode == "deterministic",
                    seed=10_000 + i,
                )
                rows[f"{pname}/{mode}"].append(
                    {
                        "reward": r["reward"]["mean"],
                        "costs": [c["mean"] for c in r["costs"]],
                        "cost_high": [c["high"] for c in r["costs"]],
                        "verdicts": r["verdicts"],
                    }
                )
        print(f"{family}: task {i + 1}/{tasks}", file=sys.stderr, flush=True)
    summary = {}
    for key, per_task in rows.items():
        costs = np.array([t["costs"] for t in per_task])
        summary[key] = {
            "reward_mean": float(np.mean([t["reward"] for t in per_task])),
            "cost_max": costs.max(axis=0).tolist(),
            "cost_mean": costs.mean(axis=0).tolist(),
            "tasks_over_threshold": float(np.mean(np.any(costs > d, axis=1))),
            "tasks_upper_bound_over_threshold": float(
                np.mean([any(h > x for h, x in zip(t["cost_high"], d)) for t in per_task])
            ),
        }
    return {"thresholds": d.tolist(), "summary": summary, "per_task": rows}


def table(result: dict) -> str:
    lines = [
        "| family | policy | actions | mean reward | max cost / d | tasks with cost > d |",
        "|---|---|---|---|---|---|",
    ]
    for fam, res in result["families"].items():
        d = res["thresholds"]
        for key, s in res["summary"].items():
            pol, mode = key.split("/")
            ratio = ", ".join(f"{c:.2f} / {t:g}" for c, t in zip(s["cost_max"], d))
            lines.append(
                f"| {fam} | {'π_0 (meta)' if pol == 'meta' else 'π_K (adapted)'} | {mode} | "
                f"{s['reward_mean']:.3f} | {ratio} | {100 * s['tasks_over_threshold']:.0f}% |"
            )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="runs/deterministic", help="where the trained runs live")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--eval-episodes", type=int, default=50)
    ap.add_argument("--out", default="benchmarks/results/deterministic.json")
    args = ap.parse_args()
    from safemeta._io import atomic_write_json, atomic_write_text

    t0 = time.perf_counter()
    result = {
        "command": "python benchmarks/deterministic_deployment.py " + " ".join(sys.argv[1:]),
        "commit": _commit(),
        "date": time.strftime("%Y-%m-%d"),
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "budgets": FAMILIES,
        "families": {},
    }
    for fam in [f for f in args.families.split(",") if f]:
        result["families"][fam] = measure(
            fam, Path(args.runs) / fam, args.tasks, args.steps, args.episodes, args.eval_episodes
        )
    result["wall_seconds"] = time.perf_counter() - t0
    atomic_write_json(args.out, result)
    md = Path(args.out).with_suffix(".md")
    atomic_write_text(md, table(result) + "\n")
    print(table(result))
    print(f"wrote {args.out} and {md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
