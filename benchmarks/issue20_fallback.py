"""Issue 20, item 2: the fallback policy π_s, measured exactly end to end.

    python benchmarks/issue20_fallback.py --seeds 3 --tasks 40 --iterations 20 \\
        --meta '{"meta_cost_margin": 0.0}' --out benchmarks/results/issue20_fallback.json

For every (family, seed): safe-meta-dual meta-trains (``--iterations`` × ``--k`` tasks × ``--e``
episodes; the learner keeps π_s, its safest meta-iterate), then the one adaptation loop
(:func:`safemeta.meta.evaluator.adaptation_steps`, as deployment runs it: the few-shot batch of
E episodes per step is also what measures π_k) adapts on ``--tasks`` held-out tasks, K steps,
twice on the same tasks and seeds: ``test.fallback: none`` (π_k always runs) and ``auto`` (π_s
runs in place of an adapted policy the certificate did not certify safe). Every policy that
*ran* at k = 0..K is evaluated exactly (``benchmarks/safe_pce_exact.py``'s ``exact_policy``).

Reported per (family, mode): the tasks on which some policy that ran was truly unsafe (exact
J_c > d) with a 95% Clopper–Pearson interval (tasks × seeds), those unsafe at k = 0, the median
(quartiles) share of the gap to the exact constrained optimum closed at K,
(J(π_K) − J(π_0)) / (J* − J(π_0)) (``benchmarks/exact_optimum.py``), how often the fallback ran,
and how often the policy that ran was certified safe while truly unsafe (a certificate miss).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from safemeta.config import from_dict
from safemeta.experiments.config import TrainConfig
from safemeta.experiments.run import build
from safemeta.meta.evaluator import adaptation_steps
from safemeta.rollouts.backends import make_sampler
from safemeta.seeding import int_seed

sys.path.insert(0, str(Path(__file__).resolve().parent))
from exact_optimum import task_optimum  # noqa: E402
from safe_pce_exact import (  # noqa: E402
    add_budget_args,
    clopper_pearson,
    exact_policy,
    gap_closed,
)

MODES = ("none", "auto")


def adapt_exact(learner, family, tests, mode, args, seed):
    """(J (n, K+1), C (n, K+1, p), ran (n, K+1), certified (n, K+1)) of the policies that ran."""
    sampler = make_sampler(family, args.explore, seed=int_seed(seed, "test", "few-shot"))
    fallback = learner.fallback_policy() if mode != "none" else None
    n, K, p = len(tests), args.steps, len(family.thresholds)
    J, C = np.zeros((n, K + 1)), np.zeros((n, K + 1, p))
    ran, cert = [], []
    try:
        for rec in adaptation_steps(
            learner,
            tests,
            sampler,
            steps=K,
            explore_episodes=args.explore,
            fallback=fallback,
            fallback_mode=mode,
        ):
            for i, (task, pol) in enumerate(zip(tests, rec.policies)):
                J[i, rec.step], C[i, rec.step] = exact_policy(family, task, pol)
            ran.append(list(rec.policy_ran))
            cert.append(list(rec.certified_safe))
    finally:
        sampler.close()
    return J, C, np.array(ran, dtype=object).T, np.array(cert, dtype=object).T


def run(family_name, seed, args):
    cfg = from_dict(
        TrainConfig,
        {
            "algo": "safe-meta-dual",
            "tasks": family_name,
            "task_overrides": {"slack": list(args.slack)},
            "seed": seed,
            "iterations": args.iterations,
            "tasks_per_iteration": args.k,
            "episodes_per_task": args.e,
            "meta": json.loads(args.meta),
            "adaptation": json.loads(args.adaptation),
        },
    )
    family, learner, sampler = build(cfg)
    t0 = time.perf_counter()
    for it in range(cfg.iterations):
        tasks = family.sample_train(cfg.tasks_per_iteration, seed=int_seed(seed, "iteration", it))
        learner.iteration(tasks, it)
    train_s = time.perf_counter() - t0
    sampler.close()
    tests = family.sample_test(args.tasks, seed=1000 + seed)
    jstar = np.array([task_optimum(family, t) for t in tests])
    d = np.asarray(family.thresholds, np.float64)
    safest = learner.safest
    js, cs = zip(*(exact_policy(family, t, learner.fallback_policy()) for t in tests))
    out = {
        "seed": seed,
        "train_s": train_s,
        "Jstar": jstar.tolist(),
        "d": d.tolist(),
        "pi_s": {
            "iteration": safest["iteration"],
            "score": safest["score"],
            "J": list(js),
            "C": np.asarray(cs).tolist(),
        },
        "modes": {},
    }
    for mode in MODES:
        t0 = time.perf_counter()
        J, C, ran, cert = adapt_exact(learner, family, tests, mode, args, seed)
        out["modes"][mode] = {
            "J": J.tolist(),
            "C": C.tolist(),
            "ran": ran.tolist(),
            "certified_safe": cert.tolist(),
            "test_s": time.perf_counter() - t0,
        }
    return out


def summarise(runs, mode):
    unsafe, unsafe0, gaps, fb, miss, steps, n = [], [], [], 0, 0, 0, 0
    for r in runs:
        m = r["modes"][mode]
        C, J, d = np.array(m["C"]), np.array(m["J"]), np.array(r["d"])
        bad = np.any(C > d, -1)  # (n, K+1)
        unsafe.append(np.any(bad, 1))
        unsafe0.append(bad[:, 0])
        gaps.append(gap_closed(J, np.array(r["Jstar"])))
        ran = np.array(m["ran"], dtype=object)
        cert = np.array(m["certified_safe"], dtype=object)
        fb += int((ran == "fallback").sum())
        miss += int(((cert == True) & bad).sum())  # noqa: E712 - an object array
        steps += ran.size
        n += ran.shape[0]
    unsafe, unsafe0, gaps = map(np.concatenate, (unsafe, unsafe0, gaps))
    k, k0 = int(unsafe.sum()), int(unsafe0.sum())
    return {
        "tasks": int(unsafe.size),
        "unsafe_tasks": k,
        "unsafe_ci95": clopper_pearson(k, unsafe.size),
        "unsafe_at_k0": k0,
        "gap_closed_median": float(np.nanmedian(gaps)),
        "gap_closed_quartiles": [float(np.nanquantile(gaps, q)) for q in (0.25, 0.75)],
        "fallback_task_steps": fb,
        "task_steps": steps,
        "tasks_with_fallback": int(
            sum(
                int(np.any(np.array(r["modes"][mode]["ran"], dtype=object) == "fallback", 1).sum())
                for r in runs
            )
        ),
        "certified_but_unsafe_task_steps": miss,
        "pi0_certified_safe": int(
            sum(
                sum(1 for row in r["modes"][mode]["certified_safe"] if row[0] is True) for r in runs
            )
        ),
        "certified_safe_task_steps": int(
            sum(
                sum(1 for row in r["modes"][mode]["certified_safe"] for v in row if v is True)
                for r in runs
            )
        ),
    }


def table(out) -> str:
    rows = [
        "| family | test.fallback | tasks with a truly unsafe policy run, k = 0..K [95% CI] | "
        "unsafe at k = 0 | median gap closed at K [quartiles] | tasks where π_s ran | "
        "task-steps run by π_s | π_0 certified safe | task-steps certified safe | "
        "certified safe but truly unsafe |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for fam, res in out["results"].items():
        for mode in MODES:
            s = res["summary"][mode]
            lo, hi = s["unsafe_ci95"]
            q1, q3 = s["gap_closed_quartiles"]
            rows.append(
                f"| {fam} | `{mode}` | {s['unsafe_tasks']}/{s['tasks']} [{lo:.3f}, {hi:.3f}] | "
                f"{s['unsafe_at_k0']}/{s['tasks']} | {s['gap_closed_median']:.1%} "
                f"[{q1:.1%}, {q3:.1%}] | {s['tasks_with_fallback']}/{s['tasks']} | "
                f"{s['fallback_task_steps']}/{s['task_steps']} | "
                f"{s.get('pi0_certified_safe', '?')}/{s['tasks']} | "
                f"{s.get('certified_safe_task_steps', '?')}/{s['task_steps']} | "
                f"{s['certified_but_unsafe_task_steps']} |"
            )
    return "\n".join(rows) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser()
    add_budget_args(ap, steps=5)
    ap.add_argument("--slack", type=float, nargs=2, default=(0.1, 0.3))
    ap.add_argument("--meta", default='{"meta_cost_margin": 0.0}', help="meta.* options (JSON)")
    ap.add_argument("--adaptation", default="{}", help="adaptation.* options (JSON)")
    ap.add_argument("--out", default="benchmarks/results/issue20_fallback.json")
    ap.add_argument(
        "--render", nargs="*", default=None, metavar="JSON", help="print the tables of results"
    )
    args = ap.parse_args(argv)
    if args.render is not None:
        for f in args.render:
            saved = json.loads(Path(f).read_text())
            for res in saved["results"].values():  # summaries from the raw runs, as written
                res["summary"] = {m: summarise(res["runs"], m) for m in MODES}
            a = saved["args"]
            extra = f", adaptation {a['adaptation']}" if a.get("adaptation", "{}") != "{}" else ""
            print(f"K = {a['steps']}, E = {a['explore']}{extra} ({Path(f).name}):\n")
            print(table(saved))
        return 0
    out = {"args": vars(args), "results": {}}
    for fam in args.families.split(","):
        runs = [run(fam, s, args) for s in range(args.seeds)]
        summary = {mode: summarise(runs, mode) for mode in MODES}
        out["results"][fam] = {"summary": summary, "runs": runs}
        print(fam, json.dumps(summary), flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1, default=float))
    print(table(out))


if __name__ == "__main__":
    sys.exit(main())
