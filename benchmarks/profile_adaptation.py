"""Where the time of one meta-test adaptation step goes (groundwork for issue 13's batched
adaptation).

    python benchmarks/profile_adaptation.py [--tasks point-circle] [--rule dual] [--repeats 3]
        [--json benchmarks/results/profile_adaptation_point-circle.json]

Setting as ``safemeta bench --suite adaptation``: one freshly initialised 2×64 policy, 10 test
tasks × 10 episodes of the family's horizon, one torch thread. The tasks' batches are sampled and
estimated once; then the rule runs on every task's batch ``repeats`` times under ``cProfile``.
Reported: the wall time per task and per step, the rule's own phase timings (``info.seconds``),
and the profile's functions grouped by where they live (the rule's module, the policies layer,
torch's autograd and ops, numpy/scipy, the rest), with the top functions by own time and by
cumulative time. Profiling inflates Python-heavy code more than torch kernels: the unprofiled
wall time is measured first, and the shares are those of the profile.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import sys
import time


def _group(filename: str, name: str, rule_module: str) -> str:
    f = filename.replace("\\", "/")
    if f == "~":  # a built-in: named by what it is a method of
        if "run_backward" in name or "autograd" in name:
            return "torch autograd"
        if "torch" in name:
            return "torch (ops, modules)"
        if "numpy" in name:
            return "numpy / scipy"
        return "other (builtins, python)"
    if rule_module and f.endswith(rule_module):
        return "rule (" + rule_module.rsplit("/", 1)[-1] + ")"
    if "/safemeta/adaptation/" in f:
        return "adaptation (other modules)"
    if "/safemeta/policies/" in f:
        return "policies"
    if "/safemeta/" in f:
        return "safemeta (other)"
    if "/torch/autograd" in f or "/torch/_functorch" in f:
        return "torch autograd"
    if "/torch/" in f or f.startswith("<built-in method torch") or "torch._C" in f:
        return "torch (ops, modules)"
    if "/numpy/" in f or "/scipy/" in f:
        return "numpy / scipy"
    return "other (builtins, python)"


def profile(tasks: str, rule: str, repeats: int, top: int = 25) -> dict:
    import torch

    from safemeta import tasks as task_api
    from safemeta.adaptation.base import ConstraintSpec, get_rule
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    torch.set_num_threads(1)
    family = task_api.make(tasks)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    test_tasks = family.sample_test(10, seed=0)
    with Sampler(family, 10, seed=0) as sampler:
        t0 = time.perf_counter()
        batches = sampler.sample(test_tasks, policy)
        sampling = time.perf_counter() - t0
    estimate(batches[0])  # warm-up (lazy imports)
    t0 = time.perf_counter()
    datas = [estimate(b) for b in batches]
    estimation = time.perf_counter() - t0
    fn, cls = get_rule(rule)
    cfg = cls()
    cons = ConstraintSpec.make(family.thresholds)
    module = sys.modules[fn.__module__].__file__.replace("\\", "/")
    rule_module = "/".join(module.split("/")[-3:])

    fn(policy, datas[0], cons, cfg, None)  # warm-up (lazy imports, caches)
    per_task, phases = [], {}
    for _ in range(repeats):  # unprofiled wall times
        for d in datas:
            t = time.perf_counter()
            _, info = fn(policy, d, cons, cfg, None)
            per_task.append(time.perf_counter() - t)
            for k, v in (getattr(info, "seconds", None) or {}).items():
                phases.setdefault(k, []).append(float(v))
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        for d in datas:
            fn(policy, d, cons, cfg, None)
    prof.disable()
    stats = pstats.Stats(prof)
    total = sum(v[2] for v in stats.stats.values())  # own time of every function
    groups: dict[str, float] = {}
    rows = []
    for (filename, line, name), (_, ncalls, own, cum, _) in stats.stats.items():
        g = _group(filename, name, rule_module)
        groups[g] = groups.get(g, 0.0) + own
        rows.append(
            {
                "function": f"{filename.rsplit('/', 1)[-1]}:{line}({name})",
                "group": g,
                "calls_per_task": ncalls / (repeats * len(datas)),
                "own_ms_per_task": 1e3 * own / (repeats * len(datas)),
                "cumulative_ms_per_task": 1e3 * cum / (repeats * len(datas)),
            }
        )
    by_own = sorted(rows, key=lambda r: -r["own_ms_per_task"])[:top]
    safemeta_rows = [r for r in rows if not r["group"].startswith(("torch", "numpy", "other"))]
    by_cum = sorted(safemeta_rows, key=lambda r: -r["cumulative_ms_per_task"])[:top]
    step = statistics.median(per_task) * len(datas)
    return {
        "tasks": tasks,
        "rule": rule,
        "num_tasks": len(datas),
        "episodes_per_task": 10,
        "horizon": int(family.horizon),
        "repeats": repeats,
        "sampling_seconds": sampling,
        "estimation_seconds": estimation,
        "rule_seconds_per_task_median": statistics.median(per_task),
        "rule_seconds_per_step": step,
        "share_of_step_outside_sampling": (estimation + step) / (sampling + estimation + step),
        "phase_seconds_per_task_median": {k: statistics.median(v) for k, v in phases.items()},
        "profile_own_seconds_share_by_group": {
            g: v / total for g, v in sorted(groups.items(), key=lambda kv: -kv[1])
        },
        "top_own_time": by_own,
        "top_cumulative_safemeta": by_cum,
        "date": time.strftime("%F"),
    }


def format_profile(out: dict) -> str:
    lines = [
        f"{out['rule']} on {out['tasks']}: {out['num_tasks']} tasks x {out['episodes_per_task']} "
        f"episodes x {out['horizon']} steps",
        f"sampling {out['sampling_seconds']:.3f} s, estimation {out['estimation_seconds']:.3f} s, "
        f"rule {out['rule_seconds_per_step']:.3f} s per step "
        f"({1e3 * out['rule_seconds_per_task_median']:.1f} ms per task); outside sampling "
        f"{100 * out['share_of_step_outside_sampling']:.0f}%",
        "phases (ms per task): "
        + ", ".join(f"{k} {1e3 * v:.1f}" for k, v in out["phase_seconds_per_task_median"].items()),
        "profile, own time by group:",
    ]
    for g, v in out["profile_own_seconds_share_by_group"].items():
        lines.append(f"  {100 * v:5.1f}%  {g}")
    lines.append("top safemeta functions by cumulative time (ms per task, calls per task):")
    for r in out["top_cumulative_safemeta"][:15]:
        lines.append(
            f"  {r['cumulative_ms_per_task']:7.2f}  {r['calls_per_task']:7.1f}  {r['function']}"
        )
    lines.append("top functions by own time:")
    for r in out["top_own_time"][:15]:
        lines.append(f"  {r['own_ms_per_task']:7.2f}  {r['calls_per_task']:7.1f}  {r['function']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default="point-circle")
    ap.add_argument("--rule", default="dual")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    out = profile(args.tasks, args.rule, args.repeats)
    print(format_profile(out))
    if args.json:
        from safemeta._io import atomic_write_json

        atomic_write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
