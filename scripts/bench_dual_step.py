"""Seconds of one ``dual`` step against one ``cpo`` step on the same batches (issue 22, item 2).

    python scripts/bench_dual_step.py [--tasks point-circle] [--repeats 5]
    python scripts/bench_dual_step.py --compare OLD_SRC [--rounds 3]   # OLD_SRC/safemeta first

Step k = 1 (no state) and step k = 2 (the state of step 1, so with ``fit_on_previous_batch``
the candidate is chosen on step 1's batch), ``NUM_TASKS`` tasks × ``EPISODES`` episodes, one
torch thread, each rule task after task (the per-task path, as ``bench --suite algorithms``);
medians over repeats, the rules interleaved. Sampling and estimation are shared and not timed.
``--compare`` runs this file under another source tree (e.g. ``git archive`` of an older
commit) and under this one in alternating subprocesses and prints both rows side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

NUM_TASKS = 10
EPISODES = 10


def measure(tasks: str, repeats: int) -> dict:
    import numpy as np
    import torch

    import safemeta
    from safemeta import tasks as task_api
    from safemeta.adaptation.base import ConstraintSpec, get_rule
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    torch.set_num_threads(1)
    family = task_api.make(tasks)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    test_tasks = family.sample_test(NUM_TASKS, seed=0)
    cons = ConstraintSpec.make(family.thresholds)
    dual, dual_cls = get_rule("dual")
    cpo, cpo_cls = get_rule("cpo")
    with Sampler(family, EPISODES, seed=0) as sampler:
        first = [estimate(b) for b in sampler.sample(test_tasks, policy)]
        step1 = [dual(policy, d, cons, dual_cls(), None) for d in first]
        adapted = [p for p, _ in step1]
        second = [estimate(b) for b in sampler.sample(test_tasks, adapted)]
    states = [i.state for _, i in step1]
    times = {"dual_k1": [], "cpo_k1": [], "dual_k2": [], "cpo_k2": []}
    for _ in range(repeats):
        t = time.perf_counter()
        for d in first:
            dual(policy, d, cons, dual_cls(), None)
        times["dual_k1"].append(time.perf_counter() - t)
        t = time.perf_counter()
        for d in first:
            cpo(policy, d, cons, cpo_cls(), None)
        times["cpo_k1"].append(time.perf_counter() - t)
        t = time.perf_counter()
        infos = [dual(p, d, cons, dual_cls(), s)[1] for p, d, s in zip(adapted, second, states)]
        times["dual_k2"].append(time.perf_counter() - t)
        t = time.perf_counter()
        for p, d in zip(adapted, second):
            cpo(p, d, cons, cpo_cls(), None)
        times["cpo_k2"].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    prev = sum(bool(i.certificate.get("fit_on_previous_batch")) for i in infos)
    return {
        "source": os.path.dirname(os.path.dirname(safemeta.__file__)),
        "seconds": med,
        "dual/cpo k=1": med["dual_k1"] / med["cpo_k1"],
        "dual/cpo k=2": med["dual_k2"] / med["cpo_k2"],
        "k=2 steps fitted on the previous batch": f"{prev}/{len(infos)}",
        "k=2 predicted costs": float(np.sum([np.sum(i.predicted_costs) for i in infos])),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="point-circle")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--compare", metavar="OLD_SRC", help="another source tree to run alongside")
    ap.add_argument("--rounds", type=int, default=3, help="alternations with --compare")
    args = ap.parse_args(argv)
    if not args.compare:
        print(json.dumps(measure(args.tasks, args.repeats)))
        return 0
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")
    rows: dict[str, list[dict]] = {"before": [], "after": []}
    for _ in range(args.rounds):
        for name, src in (("before", args.compare), ("after", here)):
            env = {**os.environ, "PYTHONPATH": src}
            cmd = [sys.executable, __file__, "--tasks", args.tasks, "--repeats", str(args.repeats)]
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
            rows[name].append(json.loads(out.strip().splitlines()[-1]))
            print(name, json.dumps(rows[name][-1]), flush=True)
    for name, rs in rows.items():
        sec = {k: statistics.median(r["seconds"][k] for r in rs) for k in rs[0]["seconds"]}
        print(
            f"{name:6s} ({rs[0]['source']}): "
            + ", ".join(f"{k} {v:.3f} s" for k, v in sec.items())
            + f"; dual/cpo k=1 {sec['dual_k1'] / sec['cpo_k1']:.2f}, "
            f"k=2 {sec['dual_k2'] / sec['cpo_k2']:.2f}; "
            f"k=2 on previous batch {rs[0]['k=2 steps fitted on the previous batch']}, "
            f"Σ predicted costs {rs[0]['k=2 predicted costs']!r}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
