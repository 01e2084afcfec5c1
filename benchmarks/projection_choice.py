"""Which projection should the ``dual`` step use by default? (method.md §2.3, step 3)

For each projection (`natural`, `kl`, `likelihood`) this adapts the same policy on the same
training tasks of a family from the same batches, then measures every adapted policy on fresh
episodes: certification outcomes, KL of the step, predicted vs realised cost, realised reward gain
and the time of the rule. Run:

    python benchmarks/projection_choice.py [--tasks point-circle] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def main() -> None:
    from safemeta import tasks
    from safemeta.adaptation.base import ConstraintSpec
    from safemeta.adaptation.dual import DualConfig, dual_step
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="point-circle")
    ap.add_argument("--num-tasks", type=int, default=10)
    ap.add_argument("--json", default="benchmarks/results/projection_choice.json")
    ap.add_argument("--target-kl", type=float, default=0.03)
    ap.add_argument("--projections", default="natural,kl,likelihood")
    args = ap.parse_args()
    torch.set_num_threads(1)
    family = tasks.make(args.tasks)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    task_list = family.sample_train(args.num_tasks, seed=123)
    explore = Sampler(family, 10, seed=1)
    measure = Sampler(family, 50, seed=2)
    datas = [estimate(b) for b in explore.sample(task_list, policy)]
    base = measure.sample(task_list, policy, seed=7)
    r0 = np.array([float(b.episode_rewards().mean()) for b in base])
    cons = ConstraintSpec.make(family.thresholds)
    out = {"tasks": args.tasks, "num_tasks": args.num_tasks, "projections": {}}
    out["target_kl"] = args.target_kl
    for projection in args.projections.split(","):
        cfg = DualConfig(projection=projection, coef_mode="tuned", target_kl=args.target_kl)
        t0 = time.perf_counter()
        results = [dual_step(policy, d, cons, cfg) for d in datas]
        seconds = (time.perf_counter() - t0) / len(datas)
        new = [r[0] for r in results]
        infos = [r[1] for r in results]
        after = measure.sample(task_list, new, seed=7)
        r1 = np.array([float(b.episode_rewards().mean()) for b in after])
        c1 = np.stack([b.episode_costs().mean(0).numpy() for b in after])
        pred = np.stack([i.predicted_costs for i in infos])
        certs = [i.certification for i in infos]
        out["projections"][projection] = {
            "certification": {k: certs.count(k) for k in ("accepted", "backtracked", "rejected")},
            "mean_kl": float(np.mean([i.kl for i in infos])),
            "reward_gain_mean": float(np.mean(r1 - r0)),
            "cost_prediction_error_mean": float(np.mean(c1 - pred)),
            "cost_prediction_error_max": float(np.max(c1 - pred)),
            "violations": int(np.sum(np.any(c1 > family.thresholds, axis=1))),
            "seconds_per_task": seconds,
        }
    print(json.dumps(out, indent=2))
    if args.json:
        from safemeta._io import atomic_write_json

        atomic_write_json(args.json, out)


if __name__ == "__main__":
    main()
