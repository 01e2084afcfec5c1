"""Reference runs of the adaptation rules: record them once, compare after a refactor (bitwise).

    python scripts/reference_runs.py record OUT.npz      # write every parameter vector and info
    python scripts/reference_runs.py compare OUT.npz     # rerun, exit 1 on any difference

Each run adapts a few tasks of one family for K steps through the shared sampler and estimator and
``adapt_tasks`` (the rule states carried from step to step, as the meta-test does), and stores
the flat parameters of every adapted policy and every step's info (wall-time fields left out).
Two short ``safe-meta-dual`` meta-training runs store the meta-policy's parameters and the
iteration metrics after each iteration. ``compare`` checks parameters with ``np.array_equal``
and infos as exact JSON (floats written with ``repr``): a refactor that is meant to change
nothing must pass it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np
import torch


def _jsonable(v):
    if isinstance(v, torch.Tensor):
        return _jsonable(v.detach().cpu().numpy())
    if isinstance(v, np.ndarray):
        return {"array": v.tolist(), "dtype": str(v.dtype), "shape": list(v.shape)}
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items() if "seconds" not in str(k)}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (float, int, str, bool)) or v is None:
        return v
    if dataclasses.is_dataclass(v):
        return {f.name: _jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}
    return repr(v)


def _info(info):
    d = info.as_dict() if hasattr(info, "as_dict") else _jsonable(info)
    return _jsonable(d)


def _family(name):
    from safemeta import tasks as task_api
    from safemeta.tasks.exact import ContextBanditTasks, TabularCMDPTasks

    if name == "context-bandit":
        return ContextBanditTasks(horizon=10)
    if name == "tabular-cmdp":
        return TabularCMDPTasks(horizon=8, slack=(0.05, 0.05))
    return task_api.make(name)


def _policies(family, tasks):
    from safemeta.experiments.verify_sampled import start_policy
    from safemeta.policies.gaussian import GaussianMLPPolicy

    if family.name == "context-bandit":
        return [start_policy(t) for t in tasks]
    return [GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0) for _ in tasks]


def _adaptation_runs():
    """(name, family, rule, config overrides, tasks, episodes, steps)."""
    hc = {}
    pi = {"certification": "plug-in"}
    runs = []
    for fam in ("context-bandit", "tabular-cmdp", "point-circle"):
        runs += [
            (f"{fam}/dual-hc-prev-batched", fam, "dual", {**hc}, 3, 8, 3),
            (f"{fam}/dual-hc-prev-serial", fam, "dual", {**hc, "batched": False}, 3, 8, 3),
            (f"{fam}/dual-hc-split", fam, "dual", {"fit_on_previous_batch": False}, 3, 8, 3),
            (f"{fam}/dual-plugin-batched", fam, "dual", {**pi}, 3, 8, 3),
            (f"{fam}/dual-plugin-serial", fam, "dual", {**pi, "batched": False}, 3, 8, 3),
        ]
    runs += [
        (
            "point-circle/dual-hc-tilt",
            "point-circle",
            "dual",
            {"candidate_selection": "tilt"},
            2,
            8,
            3,
        ),
        (
            "context-bandit/dual-hc-fixed",
            "context-bandit",
            "dual",
            {"coef_mode": "fixed", "kl_coef": 2.0, "cost_kl_coef": 3.0},
            2,
            8,
            3,
        ),
        (
            "context-bandit/dual-hc-uniform",
            "context-bandit",
            "dual",
            {"confidence_spending": "uniform", "planned_steps": 3, "certificate_lambda": 0.95},
            2,
            8,
            3,
        ),
        (
            "point-circle/dual-plugin-kl-policy",
            "point-circle",
            "dual",
            {**pi, "projection": "kl", "kl_rule": "policy", "cost_estimate": "ucb"},
            2,
            8,
            3,
        ),
        (
            "point-circle/dual-plugin-likelihood",
            "point-circle",
            "dual",
            {**pi, "projection": "likelihood", "fisher_weighting": "uniform"},
            2,
            8,
            3,
        ),
        (
            "tabular-cmdp/dual-plugin-natural-fixed",
            "tabular-cmdp",
            "dual",
            {**pi, "candidate_selection": "natural", "coef_mode": "fixed"},
            2,
            8,
            3,
        ),
        ("context-bandit/dual-hc-prev-E20", "context-bandit", "dual", {}, 3, 20, 3),
        ("point-circle/dual-hc-prev-E16", "point-circle", "dual", {}, 2, 16, 3),
        ("context-bandit/dual-hc-few-episodes", "context-bandit", "dual", {}, 2, 2, 2),
    ]
    for fam in ("context-bandit", "point-circle"):
        for rule in ("cpo", "crpo"):
            runs.append((f"{fam}/{rule}", fam, rule, {}, 3, 8, 3))
    return runs


def adaptation_run(family_name, rule, overrides, n_tasks, episodes, steps, seed=0):
    """[(k, [flat params per task], [info per task])] of one run."""
    import warnings

    from safemeta.adaptation.base import ConstraintSpec, adapt_tasks, get_rule
    from safemeta.config import from_dict
    from safemeta.policies.params import flat_params
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    family = _family(family_name)
    _, cls = get_rule(rule)
    overrides = dict(overrides)
    batched = overrides.pop("batched", True)  # adapt_tasks's choice, not a rule option
    cfg = from_dict(cls, overrides, prefix="adaptation.")
    tasks = family.sample_test(n_tasks, seed=seed)
    policies = _policies(family, tasks)
    cons = ConstraintSpec.make(np.asarray(family.thresholds, dtype=np.float64))
    sampler = Sampler(family, episodes, seed=seed)
    states = None
    out = []
    try:
        for k in range(steps):
            batches = sampler.sample(tasks, policies)
            datas = [estimate(b) for b in batches]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                policies, infos, states = adapt_tasks(
                    rule, policies, datas, cons, cfg, states, batched=batched
                )
            params = [flat_params(p).detach().cpu().numpy().copy() for p in policies]
            out.append((k, params, [_info(i) for i in infos]))
    finally:
        sampler.close()
    return out


def meta_run(overrides, iterations=2):
    """[(i, meta-policy params, metrics)] of a short safe-meta-dual meta-training."""
    from safemeta.experiments.run import build, resolve_config
    from safemeta.policies.params import flat_params

    config = resolve_config(
        None,
        {
            "algo": "safe-meta-dual",
            "tasks": "point-circle",
            "tasks_per_iteration": 3,
            "episodes_per_task": 6,
            "torch_threads": 1,
            **overrides,
        },
    )
    family, learner, sampler = build(config)
    out = []
    try:
        for i in range(iterations):
            m = learner.iteration(family.sample_train(3, seed=100 + i), i)
            params = flat_params(learner.policy).detach().cpu().numpy().copy()
            out.append((i, params, _jsonable(m)))
    finally:
        sampler.close()
    return out


def all_runs():
    """{key: array} and {key: info json} of every reference run."""
    arrays, infos = {}, {}
    for name, fam, rule, ov, n, e, k in _adaptation_runs():
        for step, params, step_infos in adaptation_run(fam, rule, ov, n, e, k):
            for t, (p, inf) in enumerate(zip(params, step_infos)):
                key = f"{name}/k{step + 1}/task{t}"
                arrays[key] = p
                infos[key] = inf
    meta = {
        "meta/safe-meta-dual": {},
        "meta/safe-meta-dual-hc-training": {"meta": {"training_certification": "adaptation"}},
        "meta/safe-meta-dual-calibrated": {"adaptation": {"coef_mode": "calibrated"}},
    }
    for name, ov in meta.items():
        for i, params, m in meta_run(ov):
            key = f"{name}/it{i}"
            arrays[key] = params
            infos[key] = m
    return arrays, infos


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("record", "compare"))
    ap.add_argument("path", help="the .npz file (its infos go to PATH.json)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    arrays, infos = all_runs()
    json_path = args.path + ".json"
    steps = sum(1 for k in arrays if not k.startswith("meta/"))
    if args.mode == "record":
        np.savez(args.path, **arrays)
        with open(json_path, "w") as f:
            json.dump(infos, f, sort_keys=True)
        print(f"recorded {len(arrays)} vectors ({steps} task-steps) to {args.path}")
        return 0
    ref = np.load(args.path)
    with open(json_path) as f:
        ref_infos = json.load(f)
    bad = []
    if set(ref.files) != set(arrays):
        bad.append(f"keys differ: {sorted(set(ref.files) ^ set(arrays))[:5]}")
    for key in sorted(set(ref.files) & set(arrays)):
        a, b = ref[key], arrays[key]
        if a.dtype != b.dtype or not np.array_equal(a, b):
            bad.append(
                f"params {key}: max |Δ| {np.max(np.abs(a - b)) if a.shape == b.shape else 'shape'}"
            )
        now = json.loads(json.dumps(infos[key], sort_keys=True))
        if json.dumps(now, sort_keys=True) != json.dumps(ref_infos.get(key), sort_keys=True):
            diff = [
                k
                for k in set(now) | set(ref_infos.get(key, {}))
                if json.dumps(now.get(k)) != json.dumps(ref_infos.get(key, {}).get(k))
            ]
            bad.append(f"info {key}: fields {sorted(diff)}")
    for line in bad:
        print("DIFF", line)
    print(
        f"compared {len(arrays)} vectors ({steps} task-steps): "
        + ("bitwise equal" if not bad else f"{len(bad)} differences")
    )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
