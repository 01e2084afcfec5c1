"""Reference adaptations of rule ``dual`` whose every output must stay the same, bit for bit,
under a refactoring of the certified step (issue 22, item 2).

    python benchmarks/issue22_step_reference.py --save /tmp/ref_before.pkl
    python benchmarks/issue22_step_reference.py --compare /tmp/ref_before.pkl [--save after.pkl]

For every family (safety-point-circle, context-bandit, tabular-cmdp, half-cheetah-vel) and
every configuration below, a fresh 2×64 Gaussian policy is adapted ``STEPS`` times on
``TASKS`` test tasks: each step samples ``EPISODES`` fresh episodes of every π_k, estimates
them (the shared estimator, GAE λ 0.95, linear critic) and runs one ``dual`` step with the
state the previous step returned — so from the second step on the certificate takes its
joined-batch path (``fit_on_previous_batch``). Saved: the raw bytes of every π_k's flat
parameters and every info dict (``DualStepInfo.as_dict`` without the wall-time
``seconds``, every float as its float64 bytes). ``--compare`` prints, per configuration, the
number of differing entries and the largest absolute difference, and exits 1 when any differ.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import pickle
import sys

FAMILIES = ("safety-point-circle", "context-bandit", "tabular-cmdp", "half-cheetah-vel")
TASKS, EPISODES, STEPS = 3, 10, 3

#: name -> DualConfig keyword overrides and the run's options: ``batched`` (``adapt_tasks``'s
#: argument: the batched entry point, default True; False: the serial path), ``critic``
#: (default linear), ``episodes`` (per task and step, default EPISODES), ``loose`` (the
#: thresholds raised by this much: the fresh policy violates the family's own, and only
#: feasible steps can pass the importance test)
CONFIGS = {
    "default": {},
    "default-serial": {"batched": False},
    "surrogate-approx": {
        "cfg": {"high_confidence": {"cost_test": "surrogate-approx", "bound": "student-t-approx"}}
    },
    "split-every-step": {"cfg": {"high_confidence": {"fit_on_previous_batch": False}}},
    "mlp-critic": {"critic": "mlp"},
    "loose-40ep": {"episodes": 40, "loose": 1000.0},
    "loose-40ep-serial": {"episodes": 40, "loose": 1000.0, "batched": False},
    "loose-surrogate": {
        "cfg": {"high_confidence": {"cost_test": "surrogate-approx", "bound": "student-t-approx"}},
        "loose": 1000.0,
    },
    "loose-split-mlp": {
        "cfg": {"high_confidence": {"fit_on_previous_batch": False}},
        "critic": "mlp",
        "loose": 1000.0,
        "episodes": 20,
    },
    "tilt": {"cfg": {"candidate_selection": "tilt"}, "batched": False},
    "plug-in": {"cfg": {"certification": "plug-in"}},
}


def _canonical(x):
    """Nested dicts/lists of exact byte strings: floats as float64 bytes (NaN kept)."""
    import numpy as np
    import torch

    if isinstance(x, dict):
        return {str(k): _canonical(v) for k, v in sorted(x.items())}
    if isinstance(x, (list, tuple)):
        return [_canonical(v) for v in x]
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return ("array", str(x.dtype), x.shape, x.tobytes())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return ("f8", np.float64(x).tobytes())
    return x


def run_config(family_name: str, spec: dict) -> list:
    import numpy as np
    import torch

    from safemeta import tasks as task_api
    from safemeta.adaptation.base import ConstraintSpec, adapt_tasks, get_rule
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.policies.params import flat_params
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    torch.set_num_threads(1)
    family = task_api.make(family_name)
    _, cls = get_rule("dual")
    cfg = cls(**spec.get("cfg", {}))
    batched = spec.get("batched", True)
    critic, episodes = spec.get("critic", "linear"), spec.get("episodes", EPISODES)
    cons = ConstraintSpec.make(np.asarray(family.thresholds) + spec.get("loose", 0.0))
    tasks = family.sample_test(TASKS, seed=0)
    base = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    policies = [base.clone() for _ in tasks]
    states = [None] * len(tasks)
    out = []
    with Sampler(family, episodes, seed=1) as sampler:
        for k in range(STEPS):
            batches = sampler.sample(tasks, policies)
            datas = [estimate(b, critic=critic) for b in batches]
            policies, infos, states = adapt_tasks(
                "dual", policies, datas, cons, cfg, states, batched=batched
            )
            for i, (pol, info) in enumerate(zip(policies, infos)):
                d = info.as_dict()
                d.pop("seconds", None)
                params = flat_params(pol).detach().cpu().numpy().astype(np.float32)
                out.append({"step": k, "task": i, "params": params, "info": _canonical(d)})
    return out


def run_all() -> dict:
    import time
    import warnings

    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for fam in FAMILIES:
            for name, spec in CONFIGS.items():
                t = time.perf_counter()
                rows = out[(fam, name)] = run_config(fam, spec)
                outcomes = [r["info"]["certification"] for r in rows]
                counts = {c: outcomes.count(c) for c in sorted(set(outcomes))}
                print(
                    f"ran {fam} {name} ({time.perf_counter() - t:.1f} s): {counts}",
                    file=sys.stderr,
                )
    return out


def _diff(a, b, path=""):
    """(number of differing leaves, largest absolute float difference, first differing path)."""
    import numpy as np

    if isinstance(a, dict) and isinstance(b, dict):
        n, m, first = 0, 0.0, None
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                n, first = n + 1, first or f"{path}.{k} (missing)"
                continue
            dn, dm, df = _diff(a[k], b[k], f"{path}.{k}")
            n, m, first = n + dn, max(m, dm), first or df
        return n, m, first
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        n, m, first = 0, 0.0, None
        for i, (x, y) in enumerate(zip(a, b)):
            dn, dm, df = _diff(x, y, f"{path}[{i}]")
            n, m, first = n + dn, max(m, dm), first or df
        return n, m, first
    if a == b:
        return 0, 0.0, None
    if isinstance(a, tuple) and isinstance(b, tuple) and a[0] == b[0] == "array":
        if a[1:3] == b[1:3]:
            x = np.frombuffer(a[3], dtype=a[1]).astype(np.float64)
            y = np.frombuffer(b[3], dtype=b[1]).astype(np.float64)
            d = np.abs(x - y)
            d = d[np.isfinite(d)]
            return 1, float(d.max()) if d.size else math.inf, path
    if isinstance(a, tuple) and isinstance(b, tuple) and a[0] == b[0] == "f8":
        x, y = np.frombuffer(a[1]), np.frombuffer(b[1])
        return 1, float(np.abs(x - y)[0]), path
    return 1, math.inf, path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--save", help="write the outputs (pickle) here")
    ap.add_argument("--compare", help="compare against outputs saved earlier")
    args = ap.parse_args(argv)
    result = run_all()
    blob = pickle.dumps(result, protocol=4)
    print("sha256 of all outputs:", hashlib.sha256(blob).hexdigest())
    if args.save:
        with open(args.save, "wb") as f:
            f.write(blob)
    if not args.compare:
        return 0
    with open(args.compare, "rb") as f:
        ref = pickle.load(f)
    bad = 0
    for key in sorted(set(ref) | set(result)):
        if key not in ref or key not in result:
            print(f"{key}: missing on one side")
            bad += 1
            continue
        rows_a = [
            {
                "params": ("array", "float32", r["params"].shape, r["params"].tobytes()),
                "info": r["info"],
            }
            for r in ref[key]
        ]
        rows_b = [
            {
                "params": ("array", "float32", r["params"].shape, r["params"].tobytes()),
                "info": r["info"],
            }
            for r in result[key]
        ]
        n, m, first = _diff(rows_a, rows_b)
        status = "identical" if n == 0 else f"{n} differ, max |diff| {m:.3g}, first {first}"
        print(f"{key[0]:<22} {key[1]:<18} {len(rows_a)} outputs: {status}")
        bad += n
    print("ALL IDENTICAL" if bad == 0 else f"{bad} DIFFERENCES")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
