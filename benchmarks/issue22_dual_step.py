"""The certified ``dual`` step against a ``cpo`` step on the same batches (issue 22, item 2).

    python benchmarks/issue22_dual_step.py [--tasks safety-point-circle] [--repeats 5]
        [--label after] [--json benchmarks/results/issue22_dual_step.json] [--profile]

Setting of ``safemeta bench --suite algorithms``: one freshly initialised 2×64 Gaussian policy,
10 test tasks × 10 episodes of the family's horizon, one torch thread. Two batches per task
are sampled (A, then B) and estimated once by the shared estimator (not timed: every rule
gets the same estimated batches). Timed, interleaved (each repeat runs every entry once, so a
change of machine load affects them alike), the median over repeats of one step on all 10
tasks (wall and process CPU seconds; the CPU ones are less sensitive to other load on the
machine):

- ``dual`` step 1 on B (no state) and step 2 on B (the state step 1 on A returned: the
  certificate chooses its candidate on A and tests it on B, the joined-batch path), with the
  default certificate (``cost_test: importance``) and with ``cost_test: surrogate-approx``
  (``bound: student-t-approx``: the family declares no cost bounds);
- ``cpo`` on B;

each task after task (the rule function, as ``bench --suite algorithms``) and all tasks at once
(``adapt_tasks``, the batched entry points the meta-test uses). ``--profile`` adds the
cProfile of the default ``dual`` steps 1 and 2 (serial): the functions with the most
cumulative time inside safemeta and the most own time anywhere.

The "before" of a change is this script run on the earlier code (e.g. ``PYTHONPATH`` set to
an export of the earlier ``src``) in the same session; ``--merge`` writes several runs'
JSON side by side.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import statistics
import sys
import time
import warnings

NUM_TASKS = 10
EPISODES = 10
SURROGATE = {"cost_test": "surrogate-approx", "bound": "student-t-approx"}


def _setup(tasks: str):
    import torch

    from safemeta import tasks as task_api
    from safemeta.adaptation.base import ConstraintSpec, get_rule
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    torch.set_num_threads(1)
    family = task_api.make(tasks)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    test_tasks = family.sample_test(NUM_TASKS, seed=0)
    with Sampler(family, EPISODES, seed=0) as sampler:
        batches_a = sampler.sample(test_tasks, policy)
        batches_b = sampler.sample(test_tasks, policy)
    datas_a = [estimate(b) for b in batches_a]
    datas_b = [estimate(b) for b in batches_b]
    cons = ConstraintSpec.make(family.thresholds)
    dual_fn, dual_cls = get_rule("dual")
    cpo_fn, cpo_cls = get_rule("cpo")
    cfgs = {
        "importance": dual_cls(),
        "surrogate-approx": dual_cls(high_confidence=dict(SURROGATE)),
    }
    # step 1 on A gives the state of step 2 (its earlier batch: A's episodes)
    states = {
        name: [dual_fn(policy, d, cons, cfg, None)[1].state for d in datas_a]
        for name, cfg in cfgs.items()
    }
    return policy, datas_b, cons, dual_fn, cfgs, states, cpo_fn, cpo_cls()


def _entries(policy, datas, cons, dual_fn, cfgs, states, cpo_fn, cpo_cfg):
    """name -> a function running one step on every task."""
    from safemeta.adaptation.base import adapt_tasks

    n = len(datas)
    out = {}
    for name, cfg in cfgs.items():
        st = states[name]
        out[f"dual[{name}] step 1"] = lambda cfg=cfg: [
            dual_fn(policy, d, cons, cfg, None) for d in datas
        ]
        out[f"dual[{name}] step 2"] = lambda cfg=cfg, st=st: [
            dual_fn(policy, d, cons, cfg, s) for d, s in zip(datas, st)
        ]
        out[f"dual[{name}] step 1 batched"] = lambda cfg=cfg: adapt_tasks(
            "dual", [policy] * n, datas, cons, cfg, None
        )
        out[f"dual[{name}] step 2 batched"] = lambda cfg=cfg, st=st: adapt_tasks(
            "dual", [policy] * n, datas, cons, cfg, st
        )
    out["cpo"] = lambda: [cpo_fn(policy, d, cons, cpo_cfg, None) for d in datas]
    out["cpo batched"] = lambda: adapt_tasks("cpo", [policy] * n, datas, cons, cpo_cfg, None)
    return out


def _profile(fn, repeats: int, top: int = 20) -> dict:
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        fn()
    prof.disable()
    stats = pstats.Stats(prof)
    total = sum(v[3] for k, v in stats.stats.items() if k[2] == "<lambda>")
    rows = []
    for (filename, line, name), (_, ncalls, own, cum, _) in stats.stats.items():
        rows.append(
            {
                "function": f"{filename.rsplit('/', 1)[-1]}:{line}({name})",
                "in_safemeta": "/safemeta/" in filename.replace("\\", "/"),
                "calls_per_step": ncalls / repeats,
                "own_ms_per_step": 1e3 * own / repeats,
                "cumulative_ms_per_step": 1e3 * cum / repeats,
            }
        )
    by_cum = sorted(
        (r for r in rows if r["in_safemeta"]), key=lambda r: -r["cumulative_ms_per_step"]
    )
    by_own = sorted(rows, key=lambda r: -r["own_ms_per_step"])
    return {
        "profiled_ms_per_step": 1e3 * total / repeats,
        "top_cumulative_safemeta": by_cum[:top],
        "top_own": by_own[:top],
    }


def run(tasks: str, repeats: int, label: str, profile: bool) -> dict:
    import safemeta

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        setup = _setup(tasks)
        entries = _entries(*setup)
        for fn in entries.values():  # warm-up: lazy imports, caches
            fn()
        times: dict[str, list[float]] = {k: [] for k in entries}
        cpu: dict[str, list[float]] = {k: [] for k in entries}
        for _ in range(repeats):
            for name, fn in entries.items():
                t, c = time.perf_counter(), time.process_time()
                fn()
                cpu[name].append(time.process_time() - c)
                times[name].append(time.perf_counter() - t)
        med = {k: statistics.median(v) for k, v in times.items()}
        med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
        out = {
            "label": label,
            "safemeta_src": safemeta.__file__,
            "tasks": tasks,
            "num_tasks": NUM_TASKS,
            "episodes_per_task": EPISODES,
            "repeats": repeats,
            "date": time.strftime("%F %T"),
            "step_seconds_median": med,
            "step_seconds_all": times,
            "ratio_to_cpo": {
                k: v / (med["cpo batched"] if "batched" in k else med["cpo"])
                for k, v in med.items()
                if k.startswith("dual")
            },
            # CPU seconds of the process (one torch thread): less sensitive to other load
            "step_cpu_seconds_median": med_cpu,
            "cpu_ratio_to_cpo": {
                k: v / (med_cpu["cpo batched"] if "batched" in k else med_cpu["cpo"])
                for k, v in med_cpu.items()
                if k.startswith("dual")
            },
        }
        if profile:
            out["profile"] = {
                k: _profile(entries[k], repeats)
                for k in ("dual[importance] step 1", "dual[importance] step 2")
            }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default="safety-point-circle")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--label", default="current")
    ap.add_argument("--json", help="write the result here")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--merge", nargs="+", help="merge these result files into --json")
    args = ap.parse_args(argv)
    if args.merge:
        runs = [json.load(open(p)) for p in args.merge]
        result = {"runs": runs}
    else:
        result = run(args.tasks, args.repeats, args.label, args.profile)
        runs = [result]
    for r in runs:
        print(f"[{r['label']}] {r['safemeta_src']}")
        cpu = r.get("step_cpu_seconds_median", {})
        for k, v in r["step_seconds_median"].items():
            ratio = r["ratio_to_cpo"].get(k)
            extra = f"  {ratio:.3f} x cpo" if ratio is not None else ""
            if k in cpu:
                cr = r["cpu_ratio_to_cpo"].get(k)
                extra += f"   cpu {cpu[k]:7.3f} s" + (f"  {cr:.3f} x cpo" if cr else "")
            print(f"  {k:<40} {v:7.3f} s{extra}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
