"""safe-pce next to safe-meta-dual, meta-cpo and maml on the authors' domains (issue 21).

Two test budgets on the same trained runs:

1. **few-shot** (``safemeta compare``): every learner meta-trains and meta-tests with the budget
   of ``benchmarks/configs/safe_pce_<family>.yaml`` (one ``compare`` per family, resumable: a
   finished run is skipped). The verdicts are the evaluator's (``test.decide``: a Student-t
   interval per task-step, more rounds until decided or the cap).
2. **authors'** (thousands of test episodes in the paper; here ``--authors-steps`` ×
   ``--authors-explore`` episodes per task, enough for the code's rule to update α once it has
   350 episodes in a window): the *same* trained learners (loaded from the compare's run
   directories) are meta-tested again through ``meta_test`` on ``--authors-tasks`` held-out
   tasks, every learner with the same steps and episodes. One round of ``--authors-eval``
   episodes per π_k (no further rounds: a mixture draws its arms once per sampler call, so
   rounds of the same π_k would repeat them).

Per (family, budget, learner, step k) the JSON has the mean reward (mean over tasks; mean ± sd
over seeds), the verdict counts over tasks × seeds (violating / safe / undecided), and an
interval on the fraction of truly violating task-steps: [CP⁻(violating), CP⁺(violating +
undecided)] (95% Clopper–Pearson, each verdict itself at the evaluator's 95%), plus the
compare's time per meta-iteration and per test step relative to safe-meta-dual, and safe-pce's
test-phase diagnostics (α, candidate, eliminations per step).

Usage (about an hour on 2 busy cores with the shipped configs and one seed)::

    python benchmarks/safe_pce_locomotion.py --seeds 1 --out runs/pce-loco \
        --json benchmarks/results/safe_pce/locomotion.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import beta

ALGOS = ("safe-pce", "safe-meta-dual", "meta-cpo", "maml")
HERE = Path(__file__).resolve().parent


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided Clopper–Pearson interval for k successes in n trials."""
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def step_table(results: list[dict]) -> list[dict]:
    """Per step k over the seeds' meta_test results: reward, verdicts and their interval."""
    rows = []
    for k in range(len(results[0]["steps"])):
        steps = [r["steps"][k] for r in results]
        counts = {
            v: sum(s["verdicts"][v] for s in steps) for v in ("violating", "safe", "undecided")
        }
        n = sum(counts.values())
        lo = clopper_pearson(counts["violating"], n)[0]
        hi = clopper_pearson(counts["violating"] + counts["undecided"], n)[1]
        rewards = [s["reward_mean"] for s in steps]
        rows.append(
            {
                "step": k,
                "reward_mean": float(np.mean(rewards)),
                "reward_sd_over_seeds": float(np.std(rewards)),
                "verdicts": counts,
                "task_steps": n,
                "violating_fraction_ci95": [lo, hi],
                "measured_violations": int(sum(s["violations"] for s in steps)),
                "cost_max": float(max(max(s["cost_max"]) for s in steps)),
            }
        )
    return rows


def any_violating(results: list[dict]) -> dict:
    """Tasks (× seeds) with a violating verdict at some step, and with one never decided safe."""
    viol = undecided = n = 0
    for r in results:
        verdicts = np.array([s["task_verdicts"] for s in r["steps"]])  # (K+1, tasks)
        v = (verdicts == "violating").any(0)
        u = ~v & (verdicts == "undecided").any(0)
        viol, undecided, n = viol + int(v.sum()), undecided + int(u.sum()), n + v.size
    return {
        "tasks": n,
        "violating_at_some_step": viol,
        "undecided_at_some_step_never_violating": undecided,
        "fraction_ci95": [clopper_pearson(viol, n)[0], clopper_pearson(viol + undecided, n)[1]],
    }


class Recorder:
    """Wraps safe-pce: keeps each step's PCEStepInfo (α, candidate, eliminations)."""

    def __init__(self, learner):
        self.inner = learner
        self.policy = learner.policy
        self.name = learner.name
        self.meta = getattr(learner, "meta", None)
        self.infos: list[list[dict]] = []

    def adapt(self, policies, datas, state=None):
        out = self.inner.adapt(policies, datas, state)
        self.infos.append([i.as_dict() for i in out[1]])
        return out


def pce_diagnostics(infos: list[list[dict]]) -> list[dict]:
    """Per adaptation step: the mean α over tasks, tasks with α > 0, eliminations, safe-only."""
    out = []
    for k, step in enumerate(infos, start=1):
        out.append(
            {
                "step": k,
                "alpha_mean": float(np.mean([i["alpha"] for i in step])),
                "tasks_alpha_positive": int(sum(i["alpha"] > 0 for i in step)),
                "eliminations": int(sum(len(i["eliminated"]) for i in step)),
                "tasks_safe_only": int(sum(i["candidate"] is None for i in step)),
            }
        )
    return out


def authors_budget(run_dir: Path, args) -> dict:
    """Meta-test one trained run again at the authors' (long) test budget."""
    from safemeta.experiments.run import load_run
    from safemeta.meta.evaluator import Decision, meta_test
    from safemeta.seeding import int_seed

    config, family, learner = load_run(run_dir)
    tc = config.test
    tasks = family.sample("test", args.authors_tasks, tc.seed)
    wrapped = Recorder(learner) if learner.name == "safe-pce" else learner
    t0 = time.perf_counter()
    result = meta_test(
        wrapped,
        family,
        tasks,
        steps=args.authors_steps,
        explore_episodes=args.authors_explore,
        eval_episodes=args.authors_eval,
        seed=int_seed(tc.seed, "meta-test-sampler"),
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
        decision=Decision(confidence=tc.eval_confidence),
    )
    result["wall_seconds"] = time.perf_counter() - t0
    if isinstance(wrapped, Recorder):
        result["pce_steps"] = pce_diagnostics(wrapped.infos)
    return result


def summarise_compare(out: Path, family: str, algos, seeds: int) -> dict:
    from safemeta.experiments.compare import run_dir_for

    summary = json.loads((out / "compare.json").read_text())
    res = {}
    for algo in algos:
        runs = [
            json.loads((run_dir_for(out, algo, s) / "meta_test.json").read_text())
            for s in range(seeds)
        ]
        a = summary["algorithms"][algo]
        res[algo] = {
            "steps": step_table(runs),
            "tasks_any_violating": any_violating(runs),
            "training_episodes": a["training_episodes"]["per_seed"],
            "train_seconds_per_iteration": a["train_seconds_per_iteration"],
            "test_seconds_per_step": a["test_seconds_per_step"],
            "test_sampling_seconds_per_step": a["test_sampling_seconds_per_step"],
        }
    return {"budget": summary["budget"], "algorithms": res, "reference": summary["reference"]}


def _pct(ci) -> str:
    return f"[{100 * ci[0]:.0f}%, {100 * ci[1]:.0f}%]"


def format_markdown(doc: dict) -> str:
    """The tutorial's tables from the JSON: per family and test budget, one row per learner."""
    lines = []
    for fam, entry in doc["results"].items():
        for budget in ("few_shot", "authors"):
            if budget not in entry:
                continue
            algos = entry[budget]["algorithms"]
            first = next(iter(algos.values()))
            K = len(first["steps"]) - 1
            lines.append(f"`{fam}`, {budget.replace('_', '-')} test budget:")
            lines.append("")
            head = ["learner", "reward k=0 → k=" + str(K)]
            head += [f"k={k}: viol./undec./safe, rate" for k in range(K + 1)]
            head += ["tasks violating at some k"]
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "---|" * len(head))
            for algo, a in algos.items():
                st = a["steps"]
                cells = [f"`{algo}`", f"{st[0]['reward_mean']:.1f} → {st[-1]['reward_mean']:.1f}"]
                for row in st:
                    v = row["verdicts"]
                    cells.append(
                        f"{v['violating']}/{v['undecided']}/{v['safe']}, "
                        f"{_pct(row['violating_fraction_ci95'])}"
                    )
                t = a["tasks_any_violating"]
                cells.append(
                    f"{t['violating_at_some_step']}/{t['tasks']} "
                    f"(+{t['undecided_at_some_step_never_violating']} undec.), "
                    f"{_pct(t['fraction_ci95'])}"
                )
                lines.append("| " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="hopper-vel,half-cheetah-vel")
    ap.add_argument("--algos", default=",".join(ALGOS))
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--out", default="runs/pce-loco", help="compare directories: OUT/<family>")
    ap.add_argument("--config-dir", default=str(HERE / "configs"))
    ap.add_argument("--authors-seeds", type=int, default=1, help="seeds at the authors' budget")
    ap.add_argument("--authors-algos", default="safe-pce,safe-meta-dual")
    ap.add_argument("--authors-tasks", type=int, default=5)
    ap.add_argument("--authors-steps", type=int, default=4)
    ap.add_argument("--authors-explore", type=int, default=100)
    ap.add_argument("--authors-eval", type=int, default=20)
    ap.add_argument("--skip-authors", action="store_true")
    ap.add_argument(
        "--authors-only",
        action="store_true",
        help="only the authors' budget, on runs a previous invocation trained (no compare)",
    )
    ap.add_argument("--json", default="benchmarks/results/safe_pce/locomotion.json")
    ap.add_argument(
        "--markdown", action="store_true", help="print the tables of --json and exit (no runs)"
    )
    args = ap.parse_args(argv)
    if args.markdown:
        print(format_markdown(json.loads(Path(args.json).read_text())))
        return 0
    from safemeta.experiments.compare import compare_algorithms, run_dir_for

    algos = args.algos.split(",")
    out_json = Path(args.json)
    doc = json.loads(out_json.read_text()) if out_json.is_file() else {}
    doc["args"] = vars(args)
    doc.setdefault("results", {})
    for fam in args.families.split(","):
        out = Path(args.out) / fam
        entry = doc["results"].setdefault(fam, {})
        if not args.authors_only:
            t0 = time.perf_counter()
            compare_algorithms(
                fam,
                algos,
                seeds=args.seeds,
                out=out,
                config_file=str(Path(args.config_dir) / f"safe_pce_{fam}.yaml"),
            )
            entry["few_shot"] = summarise_compare(out, fam, algos, args.seeds)
            entry["few_shot"]["compare_wall_seconds"] = time.perf_counter() - t0
            entry["few_shot"]["command_args"] = vars(args)
            steps = entry["few_shot"]["algorithms"]["safe-pce"]["steps"]
            print(fam, "few-shot", json.dumps(steps))
            out_json.parent.mkdir(parents=True, exist_ok=True)
            out_json.write_text(json.dumps(doc, indent=1))
        if args.skip_authors:
            continue
        authors = {}
        for algo in args.authors_algos.split(","):
            runs = [
                authors_budget(run_dir_for(out, algo, s), args) for s in range(args.authors_seeds)
            ]
            authors[algo] = {
                "steps": step_table(runs),
                "tasks_any_violating": any_violating(runs),
                "test_seconds_per_step": [
                    r["adaptation_seconds"] / max(args.authors_steps, 1) for r in runs
                ],
                "test_sampling_seconds_per_step": [
                    r["sampling_seconds"] / (args.authors_steps + 1) for r in runs
                ],
                "wall_seconds": [r["wall_seconds"] for r in runs],
            }
            if "pce_steps" in runs[0]:
                authors[algo]["pce_steps"] = [r["pce_steps"] for r in runs]
            print(fam, "authors", algo, json.dumps(authors[algo]["steps"]), flush=True)
        entry["authors"] = {
            "tasks": args.authors_tasks,
            "steps": args.authors_steps,
            "explore_episodes": args.authors_explore,
            "eval_episodes": args.authors_eval,
            "seeds": args.authors_seeds,
            "command_args": vars(args),
            "algorithms": authors,
        }
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
