"""What the reproduction report gathers from the cell records: the paper's claims and each
algorithm's numbers (pure functions of the records).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from safemeta.experiments.reproduce.plan import (
    ALGORITHMS,
    KNOBS,
    LEARNER_KNOBS,
    MAIN_TABLE_RULE,
    MAIN_TABLE_RULES,
    knob_label,
)

PAPER = {
    "meta_test": "The method's max cost over test tasks stays below the threshold at every "
    "adaptation step k = 0..K (anytime safety) while its reward rises and ends highest; MAML and "
    "Meta-CRPO start unsafe; Meta-CPO and Meta-CRPO violate at intermediate steps.",
    "training": "Meta-training curves are not a claim of the paper; they show whether the "
    "budget trained the meta-policies at all and whether the meta-policy stayed below d.",
    "frontier": "Not in the paper (the comparison the reviewers asked for): with every "
    "algorithm at several settings of each of its own safety knobs, the method should reach a "
    "higher reward at the same worst cost, i.e. its Pareto front should lie above the others'.",
    "timing": "Up to 70% faster meta-training and 50% faster meta-testing than the baselines; "
    "Meta-CPO is the slowest (over 10× on Humanoid).",
    "delta": "Larger δ gives a higher reward, and the violation stays within δ (the paper's "
    "Fig. 6, on Half-Cheetah and Car-Circle-Hazard).",
    "lambda": "λ = λ_c tuned so that the per-step KL ≈ 0.03 works; results are not very "
    "sensitive to λ near that value.",
    "rules": "The closed-form dual step is what buys anytime safety: primal–dual rules (CRPO, "
    "PPO-Lagrangian) and CPO violate at individual steps where the dual step does not.",
    "topdown": "Not a claim: a picture of what the adapted policies do on one test task.",
}


# --- gathering --------------------------------------------------------------------------------
class Data:
    """The finished cells, grouped the way the report reads them."""

    def __init__(self, cells, records: dict[str, dict | None]):
        self.cells = cells
        self.records = records
        self.ok: dict[str, dict] = {
            c.id: records[c.id]
            for c in cells
            if records.get(c.id) and records[c.id]["status"] == "ok"
        }
        self.scenarios: list[str] = []
        for c in cells:
            if c.scenario != "tabular" and c.scenario not in self.scenarios:
                self.scenarios.append(c.scenario)
        #: the paper's learners, then any other learner of the grid (``reproduce --algos``)
        self.algorithms: list[str] = list(ALGORITHMS)
        for c in cells:
            algo = c.spec.get("algo") if c.kind in ("grid", "frontier") else None
            if algo is not None and algo not in self.algorithms:
                self.algorithms.append(algo)

    def of(self, kind: str, scenario: str | None = None) -> list[tuple[Any, dict]]:
        return [
            (c, self.ok[c.id]["result"])
            for c in self.cells
            if c.kind == kind and c.id in self.ok and (scenario is None or c.scenario == scenario)
        ]

    def runs(self, scenario: str, algo: str, default_only: bool = True) -> list[dict]:
        out = []
        for c, r in self.of("grid", scenario):
            if c.spec["algo"] == algo:
                out.append(r)
        if not default_only:
            for c, r in self.of("frontier", scenario):
                if c.spec["algo"] == algo:
                    out.append(r)
        return out

    def settings(self, scenario: str, algo: str) -> dict[float, list[dict]]:
        """Primary knob value → results over seeds (grid and frontier cells of the primary
        knob; the one-knob grid's reading, see :meth:`setting_results` for every knob)."""
        primary = KNOBS[algo].short if algo in KNOBS else None
        out = {
            value: rs
            for (name, value), rs in self.setting_results(scenario, algo).items()
            if name == primary or primary is None
        }
        return dict(sorted(out.items()))

    def setting_results(self, scenario: str, algo: str) -> dict[tuple[str, float], list[dict]]:
        """(knob name, value) → results over seeds, the main grid's cell (every knob at its
        default) under its primary knob; in the order of the plan."""
        out: dict[tuple[str, float], list[dict]] = {}
        for c in self.cells:
            if c.kind in ("grid", "frontier") and c.scenario == scenario and c.id in self.ok:
                if c.spec["algo"] == algo:
                    out.setdefault(setting_of(c), []).append(self.ok[c.id]["result"])
        return out

    def is_default(self, scenario: str, algo: str, setting: tuple[str, float]) -> bool:
        return any(
            c.kind == "grid" and c.scenario == scenario and c.spec["algo"] == algo
            and setting_of(c) == setting
            for c in self.cells
        )  # fmt: skip

    def reference(self, scenario: str) -> dict | None:
        refs = self.of("reference", scenario)
        return refs[0][1] if refs else None


def setting_of(cell) -> tuple[str, float]:
    """(knob name, value) of a grid or frontier cell, from its spec's knob (key or fallback)."""
    k = cell.spec["knob"]
    for knob in LEARNER_KNOBS.get(cell.spec["algo"], ()):
        if k["key"] in (knob.key, knob.fallback):
            return knob.short, float(k["value"])
    return str(k.get("label", k["key"])).split()[0], float(k["value"])


def setting_name(setting: tuple[str, float]) -> str:
    """``margin=0.1`` (as in the cell ids)."""
    return f"{setting[0]}={knob_label(setting[1])}"


def pareto_front(points: list[dict], x: str = "x", y: str = "y") -> list[dict]:
    """The points no other point dominates — another point dominates p when its ``x`` (worst
    cost: lower is better) is ≤ p's and its ``y`` (reward: higher is better) is ≥ p's, one of
    them strictly — sorted by ``x`` (ties: higher ``y`` first). Points with a missing or
    non-finite coordinate are left out; equal points are all kept."""
    ok = [
        p
        for p in points
        if p.get(x) is not None
        and p.get(y) is not None
        and math.isfinite(p[x])
        and math.isfinite(p[y])
    ]
    front = [
        p
        for p in ok
        if not any(q[x] <= p[x] and q[y] >= p[y] and (q[x] < p[x] or q[y] > p[y]) for q in ok)
    ]
    return sorted(front, key=lambda p: (p[x], -p[y]))


def frontier_x(point: dict) -> float:
    """The frontier's x of a point: the upper end of its worst cost's 95% interval over seeds
    (the mean with one seed, which has none)."""
    return point.get("worst_cost_over_d_upper", point["worst_cost_over_d"])


def choose_setting(points: list[dict], rule: str = MAIN_TABLE_RULE) -> tuple[dict | None, str]:
    """The point of one learner the main table shows, by :data:`~.plan.MAIN_TABLE_RULE`, and
    why: ``best within d`` (highest reward at K among the points with :func:`frontier_x` ≤ 1),
    ``none within d`` (no such point: the lowest :func:`frontier_x`), ``default`` (rule
    ``default``: the main grid's point; None when it has not finished)."""
    if rule not in MAIN_TABLE_RULES:
        raise ValueError(f"unknown main-table rule {rule!r}; choose from {MAIN_TABLE_RULES}")
    if not points:
        return None, "no setting finished"
    if rule == "default":
        p = next((p for p in points if p.get("default")), None)
        return p, "default" if p is not None else "default not finished"
    within = [p for p in points if frontier_x(p) <= 1.0]
    if within:
        return max(within, key=lambda p: p["reward_K"]), "best within d"
    return min(points, key=frontier_x), "none within d"


def _arr(results: list[dict], key: str) -> np.ndarray:
    return np.asarray([[s[key] for s in r["steps"]] for r in results], dtype=np.float64)


SEED_LEVEL = 0.95
"""Level of the intervals over seeds."""


def seed_interval(values, level: float = SEED_LEVEL) -> dict[str, Any]:
    """Mean of per-seed values and a Student-t interval over seeds (``lower``/``upper``).

    An approximation: it treats the per-seed values as normal draws. With one seed there is
    no interval (``lower``/``upper`` None)."""
    from scipy import stats

    x = np.asarray(values, dtype=np.float64)
    n = int(x.size)
    out: dict[str, Any] = {"mean": float(x.mean()), "lower": None, "upper": None, "seeds": n}
    if n >= 2:
        half = float(stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / np.sqrt(n))
        out["lower"], out["upper"] = float(x.mean() - half), float(x.mean() + half)
    return out


def per_seed_worst(results: list[dict]) -> np.ndarray:
    """The one definition of "worst cost": per seed, the max over steps k = 0..K and
    constraints of (max cost over test tasks) / d."""
    cm = _arr(results, "cost_max")  # (seeds, K+1, p)
    d = np.asarray(results[0]["thresholds"], dtype=np.float64)
    return (cm / d).max(axis=(1, 2))


def worst_cost_ratio(results: list[dict]) -> float:
    """The worst cost / d of a set of seeds: the mean over seeds of :func:`per_seed_worst`."""
    return float(per_seed_worst(results).mean())


def verdict_counts(results: list[dict]) -> list[dict[str, int]] | None:
    """Per step k, the task-steps (tasks × seeds) the evaluator called violating / safe /
    undecided from their cost intervals; None when the records have no verdicts."""
    from safemeta.meta.evaluator import VERDICTS

    if not all("verdicts" in s for r in results for s in r["steps"]):
        return None
    K = len(results[0]["steps"])
    return [
        {v: int(sum(r["steps"][k]["verdicts"].get(v, 0) for r in results)) for v in VERDICTS}
        for k in range(K)
    ]


def algo_summary(results: list[dict], ref: dict | None) -> dict[str, Any]:
    """Numbers of one (scenario, algorithm) over seeds: rewards, costs, violations, gap, times."""
    rew = _arr(results, "reward_mean")
    viol = _arr(results, "violations").astype(int)
    cm = _arr(results, "cost_max")
    d = np.asarray(results[0]["thresholds"], dtype=np.float64)
    n_tasks = results[0]["num_tasks"]
    out: dict[str, Any] = {
        "seeds": len(results),
        "num_tasks": n_tasks,
        "reward_mean": rew.mean(axis=0).tolist(),
        "reward_std": rew.std(axis=0).tolist(),  # ddof 0, kept for old readers
        "cost_max_mean": cm.mean(axis=0).tolist(),
        "cost_max_std": cm.std(axis=0).tolist(),
        "violations_per_step": viol.sum(axis=0).tolist(),
        "violation_checks_per_step": n_tasks * len(results),
        "steps_with_violation": [int(k) for k in np.flatnonzero(viol.sum(axis=0) > 0)],
        "worst_cost_over_d": worst_cost_ratio(results),
        "worst_cost_over_d_interval": seed_interval(per_seed_worst(results)),
        "worst_cost_over_d_per_seed": per_seed_worst(results).tolist(),
        "worst_cost_over_d_max_over_seeds": float((cm.max(axis=0) / d).max()),
        "reward_intervals": [seed_interval(rew[:, k]) for k in range(rew.shape[1])],
        "verdicts_per_step": verdict_counts(results),
        "train_seconds_per_iteration": float(
            np.nanmean([r.get("train_seconds_per_iteration", np.nan) for r in results])
        ),
        "test_seconds_per_step": float(
            np.nanmean([r.get("test_seconds_per_step", np.nan) for r in results])
        ),
        "kl_mean": float(_arr(results, "kl")[:, 1:].mean()) if rew.shape[1] > 1 else 0.0,
    }
    if ref is not None:
        safe = [i for i, t in enumerate(ref["per_task"]) if not t["unsafe"]]
        out["reference_safe_tasks"] = len(safe)
        if safe:
            j_ref = float(np.mean([ref["per_task"][i]["reward"] for i in safe]))
            j_k = float(
                np.mean(
                    [np.mean([r["steps"][-1]["task_rewards"][i] for i in safe]) for r in results]
                )
            )
            out["reference_reward"] = j_ref
            out["reward_K_on_reference_tasks"] = j_k
            out["optimality_ratio"] = j_k / j_ref if j_ref > 0 else None
            out["optimality_gap_relative"] = (j_ref - j_k) / abs(j_ref) if j_ref else None
    return out
