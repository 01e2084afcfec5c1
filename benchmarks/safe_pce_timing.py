"""Time of safe-pce against safe-meta-dual, side by side in one process (issue 21).

Both learners are built from one configuration (same family, tasks per iteration, episodes,
policy initialisation) and run **interleaved**: meta-iteration t of safe-pce, then iteration t
of safe-meta-dual on the same training tasks, and so on; then both adapt on the same held-out
tasks through the shared loop (:func:`safemeta.meta.evaluator.adaptation_steps`), one step of
one learner then the same step of the other. Interleaving puts both under the same load, which
matters on a shared machine; only the ratios are meant to carry over.

Reported (JSON):

- per meta-iteration: wall seconds of ``learner.iteration`` (sampling included) and the
  episodes it sampled; safe-pce's by phase (cover, experts, safe, values; ``done`` iterations
  sample nothing and are reported apart); the ratios safe-pce / safe-meta-dual of the mean over
  the iterations that sampled, and of the seconds per 1,000 training episodes;
- per adaptation step, at each test batch size (``--explore``, e.g. the few-shot 10 and an
  authors'-style 100): the seconds of the rule (shared estimator + ``learner.adapt``) and of the
  sampling of the few-shot batch, and their ratios.

Usage::

    python benchmarks/safe_pce_timing.py --families hopper-vel,half-cheetah-vel \
        --json benchmarks/results/safe_pce/timing.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def build_pair(family_name: str, args):
    """(family, learner, sampler) of both learners from the family's benchmark config
    (``benchmarks/configs/safe_pce_<family>.yaml``, the budget of safe_pce_locomotion.py)."""
    from safemeta.experiments.compare import compare_configs
    from safemeta.experiments.run import build

    configs = compare_configs(
        family_name,
        ["safe-pce", "safe-meta-dual"],
        1,
        config_file=str(Path(args.config_dir) / f"safe_pce_{family_name}.yaml"),
    )
    return {algo: build(cfg) for (algo, _), cfg in configs.items()}, next(iter(configs.values()))


def time_training(pair, cfg, args) -> dict:
    from safemeta.seeding import int_seed

    family = pair["safe-pce"][0]
    rows: dict[str, list[dict]] = {a: [] for a in pair}
    it = 0
    # at least --iterations; more (both learners alike) until safe-pce has finished its phases
    K, E = cfg.tasks_per_iteration, cfg.episodes_per_task
    done = pair["safe-pce"][1].phase == "done"
    while it < cfg.iterations or (not done and it < args.max_iterations):
        tasks = family.sample_train(K, seed=int_seed(cfg.seed, "iteration", it))
        for algo, (_, learner, _) in pair.items():
            t0 = time.perf_counter()
            m = learner.iteration(tasks, it)
            sec = time.perf_counter() - t0
            rows[algo].append(
                {
                    "iteration": it,
                    "seconds": sec,
                    "episodes": int(m.get("training_episodes", 2 * K * E)),
                    "branch": m.get("branch"),
                }
            )
        done = pair["safe-pce"][1].phase == "done"
        it += 1
    out: dict = {"iterations": it, "per_iteration": rows}
    for algo, r in rows.items():
        sampled = [x for x in r if x["episodes"] > 0]
        out[algo] = {
            "mean_seconds_sampling_iterations": float(np.mean([x["seconds"] for x in sampled])),
            "seconds_per_1000_episodes": 1000.0
            * sum(x["seconds"] for x in sampled)
            / max(sum(x["episodes"] for x in sampled), 1),
            "iterations_that_sampled": len(sampled),
            "episodes_total": int(sum(x["episodes"] for x in r)),
        }
    phases: dict[str, list[float]] = {}
    for x in rows["safe-pce"]:
        phases.setdefault(x["branch"], []).append(x["seconds"])
    out["safe-pce"]["mean_seconds_by_phase"] = {p: float(np.mean(v)) for p, v in phases.items()}
    ref = out["safe-meta-dual"]
    out["ratio_safe_pce_over_safe_meta_dual"] = {
        "seconds_per_iteration": out["safe-pce"]["mean_seconds_sampling_iterations"]
        / ref["mean_seconds_sampling_iterations"],
        "seconds_per_1000_episodes": out["safe-pce"]["seconds_per_1000_episodes"]
        / ref["seconds_per_1000_episodes"],
    }
    return out


def time_adaptation(pair, cfg, args, explore: int, steps: int) -> dict:
    from safemeta.meta.evaluator import adaptation_steps
    from safemeta.rollouts.backends import make_sampler
    from safemeta.seeding import int_seed

    family = pair["safe-pce"][0]
    tasks = family.sample("test", args.tasks, cfg.test.seed)
    samplers, loops = {}, {}
    for algo, (_, learner, _) in pair.items():
        samplers[algo] = make_sampler(family, explore, seed=int_seed(cfg.seed, "timing", explore))
        loops[algo] = adaptation_steps(
            learner,
            tasks,
            samplers[algo],
            steps=steps,
            explore_episodes=explore,
            gae_lambda=cfg.estimation.gae_lambda,
            critic=cfg.estimation.critic,
        )
    last: dict = {}
    for _ in range(steps + 1):  # one step of each, alternating
        for algo in pair:
            last[algo] = next(loops[algo])
    for s in samplers.values():
        s.close()
    out: dict = {"explore_episodes": explore, "steps": steps, "tasks": args.tasks}
    for algo, rec in last.items():
        out[algo] = {
            "rule_seconds_per_step": rec.adaptation_seconds / max(steps, 1),
            "sampling_seconds_per_step": rec.sampling_seconds / (steps + 1),
        }
    pce, dual = out["safe-pce"], out["safe-meta-dual"]
    out["ratio_safe_pce_over_safe_meta_dual"] = {
        "rule_seconds_per_step": pce["rule_seconds_per_step"] / dual["rule_seconds_per_step"],
        "step_seconds_with_sampling": (
            pce["rule_seconds_per_step"] + pce["sampling_seconds_per_step"]
        )
        / (dual["rule_seconds_per_step"] + dual["sampling_seconds_per_step"]),
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="hopper-vel,half-cheetah-vel")
    ap.add_argument("--config-dir", default=str(Path(__file__).resolve().parent / "configs"))
    ap.add_argument(
        "--max-iterations", type=int, default=40, help="cap while safe-pce's phases run on"
    )
    ap.add_argument("--tasks", type=int, default=10, help="held-out tasks of the timed steps")
    ap.add_argument("--explore", default="10,100", help="few-shot batch sizes to time")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--json", default="benchmarks/results/safe_pce/timing.json")
    args = ap.parse_args(argv)
    doc = {"args": vars(args), "results": {}}
    for fam in args.families.split(","):
        pair, cfg = build_pair(fam, args)
        res = {"training": time_training(pair, cfg, args)}
        res["adaptation"] = [
            time_adaptation(pair, cfg, args, int(e), args.steps) for e in args.explore.split(",")
        ]
        for _, _, sampler in pair.values():
            sampler.close()
        doc["results"][fam] = res
        print(
            fam,
            json.dumps(res["training"]["ratio_safe_pce_over_safe_meta_dual"]),
            json.dumps([a["ratio_safe_pce_over_safe_meta_dual"] for a in res["adaptation"]]),
            flush=True,
        )
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
