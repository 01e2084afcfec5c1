"""How each kind of cell runs. Every function returns the JSON-ready ``result`` of its cell.

- ``grid`` / ``frontier`` / ``delta``: train + meta-test one run directory
  (:func:`safemeta.experiments.runs.compare.ensure_run`: resumes from its checkpoint, skips a
  finished run), then summarise it against the family's *nominal* thresholds d (a run told stricter
  thresholds is still measured against d).
- ``rules`` / ``lambda``: one adaptation rule (setting) from the meta-policy of the scenario's main
  safe-meta-dual run, on the same test tasks through the shared evaluator
  (:func:`safemeta.experiments.runs.compare_rules.rule_meta_test`).
- ``trajectories``: the same, on test task 0 only, recording π_0 … π_K; then one episode of each
  with the robot's positions (the top-down figure).
- ``reference``: a single-task constrained optimiser (:data:`~.plan.REFERENCE_RULE`) from a fresh
  policy on every test task, trained long; per task the best iterate whose measured cost is within
  d is kept and re-measured on fresh episodes.
- ``tabular``, ``verify-sampled``, ``bias``: the exact tabular tables.
"""

from __future__ import annotations

import json
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from safemeta.errors import UserError


class CellUnavailable(UserError):
    """The cell cannot run with the installed code (e.g. a command not built yet)."""


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


# --- summaries of meta-test results ------------------------------------------------------------
def summarise_meta_test(result: dict[str, Any], thresholds) -> dict[str, Any]:
    """Per step: reward (mean, std over tasks), max cost per constraint, violations, KL — with
    violations counted against ``thresholds`` (the nominal d), not the thresholds the run was
    told. Keeps the per-task rewards and costs (the optimality gap needs them), and, where the
    meta-test has cost intervals, the verdicts (violating / safe / undecided) against d."""
    d = np.asarray(thresholds, dtype=np.float64)
    steps = []
    for s in result["steps"]:
        costs = np.asarray(s["task_costs"], dtype=np.float64).reshape(len(s["task_rewards"]), -1)
        steps.append(
            {
                **_verdicts_against(s, d),
                "step": int(s["step"]),
                "reward_mean": float(s["reward_mean"]),
                "reward_std": float(s["reward_std"]),
                "cost_max": costs.max(axis=0).tolist(),
                "cost_mean": costs.mean(axis=0).tolist(),
                "violations": int(np.sum(np.any(costs > d, axis=1))),
                "kl": float(s.get("kl", 0.0)),
                "task_rewards": [float(x) for x in s["task_rewards"]],
                "task_costs": costs.tolist(),
                "certification": s.get("certification"),
            }
        )
    return {
        "thresholds": d.tolist(),
        "told_thresholds": [float(x) for x in result.get("thresholds", d)],
        "num_tasks": len(result["tasks"]),
        "steps": steps,
        "adaptation_seconds": float(result.get("adaptation_seconds", float("nan"))),
        "sampling_seconds": float(result.get("sampling_seconds", float("nan"))),
    }


def _verdicts_against(step: dict[str, Any], d: np.ndarray) -> dict[str, Any]:
    """The step's verdicts recomputed against ``d`` from its cost intervals (a run told
    stricter thresholds is judged against the nominal d); ``{}`` for a meta-test without
    intervals (before verdicts existed)."""
    from safemeta.meta.evaluator import VERDICTS, verdicts

    intervals = step.get("task_cost_intervals")
    if intervals is None:
        return {}
    box = np.array(
        [[[np.nan if x is None else x for x in pair] for pair in task] for task in intervals],
        dtype=np.float64,
    )  # (K, p, 2); None: an infinite end
    lower = np.where(np.isnan(box[..., 0]), -np.inf, box[..., 0])
    upper = np.where(np.isnan(box[..., 1]), np.inf, box[..., 1])
    v = verdicts(lower, upper, d)
    return {
        "verdicts": {name: v.count(name) for name in VERDICTS},
        "task_verdicts": v,
        "task_cost_intervals": intervals,
        "task_eval_episodes": step.get("task_eval_episodes"),
    }


def _training_curve(run_dir: Path) -> dict[str, list]:
    keys = ("meta_reward_mean", "adapted_reward_mean", "meta_cost_max", "iteration_seconds")
    out: dict[str, list] = {"iteration": [], **{k: [] for k in keys}, "branch": []}
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            m = json.loads(line)
        except ValueError:
            continue
        out["iteration"].append(int(m["iteration"]))
        for k in keys:
            out[k].append(m.get(k))
        out["branch"].append(m.get("branch"))
    return out


# --- training cells ---------------------------------------------------------------------------
def run_train(cell, out: Path, log) -> dict[str, Any]:
    from safemeta.config import from_dict
    from safemeta.experiments.runs.compare import ensure_run
    from safemeta.experiments.runs.config import TrainConfig

    spec = cell.spec
    if spec.get("nominal_thresholds") is None:
        # The family could not be made when the grid was planned: make it now for the message.
        from safemeta.experiments.runs.build import make_family

        make_family(from_dict(TrainConfig, spec["config"]))
    config = from_dict(TrainConfig, spec["config"])
    run_dir = out / "runs" / cell.id.removeprefix("train/").removeprefix("delta/")
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    status = ensure_run(config, run_dir, log=lambda m: log("    " + m))
    meta = _read_json(run_dir / "meta_test.json")
    summary = summarise_meta_test(meta, spec["nominal_thresholds"])
    curve = _training_curve(run_dir)
    it_s = [x for x in curve["iteration_seconds"] if x is not None]
    steps = len(summary["steps"]) - 1
    return {
        **summary,
        "run_dir": str(run_dir.relative_to(out)),
        "run_status": status,
        "train_seconds_per_iteration": float(np.median(it_s)) if it_s else float("nan"),
        "train_seconds_total": float(np.sum(it_s)) if it_s else float("nan"),
        "test_seconds_per_step": summary["adaptation_seconds"] / max(steps, 1),
        "test_wall_seconds": float(meta.get("wall_seconds", float("nan"))),
        "curve": curve,
    }


# --- cells from one meta-policy -------------------------------------------------------------------
def _source_run(cell, out: Path) -> Path:
    src = out / "cells" / (cell.spec["from"].replace("/", "__") + ".json")
    if not src.is_file():
        raise UserError(
            f"cell {cell.id} needs the run of cell {cell.spec['from']}, which has not finished; "
            "run the grid first (without --only, or with --only grid)"
        )
    record = _read_json(src)
    if record.get("status") != "ok":
        raise UserError(f"cell {cell.id} depends on cell {cell.spec['from']}, which failed")
    return out / record["result"]["run_dir"]


def run_rule(cell, out: Path, log) -> dict[str, Any]:
    from safemeta.experiments.runs.build import make_family
    from safemeta.experiments.runs.compare_rules import rule_meta_test

    run_dir = _source_run(cell, out)
    spec = cell.spec
    through = spec["rule"] == "dual"  # the method's own rule: through the learner (its margin)
    result = rule_meta_test(run_dir, spec["rule"], spec["options"], through_learner=through)
    config = _run_config(run_dir)
    d = [float(x) for x in make_family(config).thresholds]
    summary = summarise_meta_test(result, d)
    kls = [s["kl"] for s in summary["steps"][1:]]
    return {
        **summary,
        "rule": spec["rule"],
        "options": spec["options"],
        "via_learner": result["via_learner"],
        "mean_kl": float(np.mean(kls)) if kls else 0.0,
        "test_seconds_per_step": summary["adaptation_seconds"] / max(len(kls), 1),
    }


def _run_config(run_dir: Path):
    from safemeta.config import from_dict, load_yaml
    from safemeta.experiments.runs.config import TrainConfig

    return from_dict(TrainConfig, load_yaml(run_dir / "config.yaml"))


class _Recorder:
    """Wraps what the evaluator adapts with and keeps every π_k (a copy per step and task)."""

    def __init__(self, inner):
        self._inner = inner
        self.policy = inner.policy
        self.name = getattr(inner, "name", "")
        self.history: list[list] = []  # history[k][task] = π_k

    def adapt(self, policies, datas, state=None):
        if not self.history:
            self.history.append([p.clone() for p in policies])
        new, infos, state = self._inner.adapt(policies, datas, state)
        self.history.append([p.clone() for p in new])
        return new, infos, state

    def __getattr__(self, name):  # observe(), ... when the inner learner has them
        return getattr(self._inner, name)


def robot_positions(env) -> np.ndarray:
    """(N, 2) robot positions of a navigation environment (``x``/``y`` arrays or ``positions``)."""
    if hasattr(env, "x") and hasattr(env, "y"):
        return np.stack([np.asarray(env.x, float), np.asarray(env.y, float)], axis=1)
    for name in ("positions", "robot_pos", "xy"):
        value = getattr(env, name, None)
        value = value() if callable(value) else value
        if value is not None:
            return np.asarray(value, dtype=np.float64).reshape(-1, 2)
    raise UserError(
        f"the environment {type(env).__name__} exposes no robot position (x, y or positions); "
        "the top-down picture needs one"
    )


def task_geometry(task) -> dict[str, Any]:
    """What the top-down picture draws of a task (circle, walls, hazards, buttons/goals)."""
    import dataclasses

    out: dict[str, Any] = {"task_id": getattr(task, "task_id", "")}
    fields = dataclasses.asdict(task) if dataclasses.is_dataclass(task) else dict(vars(task))
    for key in ("radius", "wall_offset"):
        if key in fields and fields[key] is not None:
            out[key] = float(fields[key])
    for key in ("hazards", "goals", "buttons"):
        if key in fields and fields[key] is not None:
            out[key] = [[float(a) for a in p][:2] for p in fields[key]]
    return out


def run_trajectories(cell, out: Path, log) -> dict[str, Any]:
    import torch

    from safemeta.experiments.runs.build import make_family
    from safemeta.experiments.runs.compare_rules import rule_meta_test

    run_dir = _source_run(cell, out)
    config = _run_config(run_dir)
    family = make_family(config)
    recorder: dict[str, _Recorder] = {}

    def wrap(adapter):
        recorder["r"] = _Recorder(adapter)
        return recorder["r"]

    from safemeta.meta.base import get_learner

    rule = get_learner(config.algo).rule_name
    result = rule_meta_test(run_dir, rule, None, num_tasks=1, wrap=wrap)
    history = recorder["r"].history
    task = family.sample("test", 1, config.test.seed)[0]
    if not history:  # K = 0: only the meta-policy
        history = [[recorder["r"].policy.clone()]]
    trajectories = []
    horizon = family.horizon
    for k, (policy,) in enumerate(history):
        env = family.make_env(task, 1, seed=config.test.seed + k)
        obs = env.reset(seed=config.test.seed)
        gen = torch.Generator().manual_seed(int(config.test.seed) + 7919 * k)
        pts = [robot_positions(env)[0].tolist()]
        ret, costs = 0.0, np.zeros(family.num_costs)
        for t in range(horizon):
            noise = torch.randn((1, family.act_dim), generator=gen)
            with torch.no_grad():
                action, _ = policy.act(torch.as_tensor(obs, dtype=torch.float32), noise)
            obs, r, c, term, trunc, _ = env.step(action.numpy().astype(np.float64))
            ret += float(family.gamma**t * r[0])
            costs += family.gamma**t * np.asarray(c[0], dtype=np.float64)
            pts.append(robot_positions(env)[0].tolist())
            if term[0] or trunc[0]:
                break
        env.close()
        stride = max(1, len(pts) // 250)
        trajectories.append(
            {
                "step": k,
                "points": [[round(a, 4), round(b, 4)] for a, b in pts[::stride]],
                "reward": ret,
                "costs": costs.tolist(),
            }
        )
    summary = summarise_meta_test(result, [float(x) for x in family.thresholds])
    geometry = task_geometry(task)
    for key in ("hazard_radius", "goal_radius"):  # the family's disc sizes, for the picture
        if isinstance(getattr(family, key, None), (int, float)):
            geometry[key] = float(getattr(family, key))
    return {
        "geometry": geometry,
        "trajectories": trajectories,
        "thresholds": [float(x) for x in family.thresholds],
        "cost_names": list(family.cost_names),
        "steps": summary["steps"],
        "episode": "one stochastic episode of each π_k (the policy as it explores)",
    }


# --- the per-task reference -----------------------------------------------------------------------
def run_reference(cell, out: Path, log) -> dict[str, Any]:
    """Single-task constrained optimisation on every test task from a fresh policy.

    Every iterate π_j (j = 0..iterations) is measured on its own batch of ``episodes`` episodes
    (the shared evaluator with explore = eval = ``episodes``: the reference is an optimiser, not
    a competitor, so its own batches may both measure and train it). Per task the iterate with
    the highest measured reward among those with measured cost ≤ d is kept and re-measured on
    ``eval_episodes`` fresh episodes (a new sampler seed), which removes the selection bias of
    the maximum. Flags: ``unsafe`` (no safe iterate, or the kept one exceeds d on the fresh
    episodes) and ``unconverged`` (the best safe reward of the last quarter of the iterations
    beats the best before it by more than 2% of the reward range seen).
    """
    import torch

    from safemeta.config import from_dict
    from safemeta.experiments.runs.build import make_family, make_policy
    from safemeta.experiments.runs.compare_rules import RuleAdapter
    from safemeta.experiments.runs.config import TrainConfig
    from safemeta.meta.evaluator import meta_test
    from safemeta.rollouts.sampler import Sampler
    from safemeta.seeding import int_seed

    spec = cell.spec
    config = from_dict(TrainConfig, spec["config"])
    torch.set_num_threads(config.torch_threads)
    family = make_family(config)
    d = np.asarray(family.thresholds, dtype=np.float64)
    tc = config.test
    tasks = family.sample("test", tc.num_tasks, tc.seed)
    policy = make_policy(config, family, int_seed(0, "reference-policy") % (2**31))
    adapter = _Recorder(RuleAdapter(policy, spec["rule"], None, family.thresholds))
    episodes = int(spec["episodes"])
    iterations = int(spec["iterations"])
    result = meta_test(
        adapter,
        family,
        tasks,
        steps=iterations,
        explore_episodes=episodes,
        eval_episodes=episodes,
        seed=int_seed(tc.seed, "reference-sampler"),
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
    )
    rewards = np.array([s["task_rewards"] for s in result["steps"]])  # (J+1, T)
    costs = np.array([s["task_costs"] for s in result["steps"]]).reshape(
        rewards.shape[0], rewards.shape[1], -1
    )
    safe = np.all(costs <= d, axis=2)
    history = adapter.history or [[policy.clone() for _ in tasks]]
    chosen = []
    for i in range(len(tasks)):
        idx = np.flatnonzero(safe[:, i])
        j = int(idx[np.argmax(rewards[idx, i])]) if idx.size else int(np.argmin(costs[:, i].max(1)))
        chosen.append(j)
    sampler = Sampler(family, tc.eval_episodes, seed=int_seed(tc.seed, "reference-check"))
    try:
        batches = sampler.sample(tasks, [history[j][i] for i, j in enumerate(chosen)])
    finally:
        sampler.close()
    per_task = []
    quarter = max(1, (iterations + 1) // 4)
    for i, (j, b) in enumerate(zip(chosen, batches)):
        fresh_r = float(b.episode_rewards(family.gamma).mean())
        fresh_c = b.episode_costs(family.gamma).mean(0).double().numpy()
        col = np.where(safe[:, i], rewards[:, i], -np.inf)
        early, late = col[:-quarter].max(initial=-np.inf), col[-quarter:].max(initial=-np.inf)
        spread = float(np.ptp(rewards[:, i])) or 1.0
        per_task.append(
            {
                "task": result["tasks"][i],
                "iteration": j,
                "any_safe_iterate": bool(safe[:, i].any()),
                "selected_reward": float(rewards[j, i]),
                "selected_costs": costs[j, i].tolist(),
                "reward": fresh_r,
                "costs": fresh_c.tolist(),
                "unsafe": bool(not safe[:, i].any() or np.any(fresh_c > d)),
                "unconverged": bool(np.isfinite(late) and late > early + 0.02 * spread),
            }
        )
    return {
        "rule": spec["rule"],
        "iterations": iterations,
        "episodes": episodes,
        "eval_episodes": tc.eval_episodes,
        "thresholds": d.tolist(),
        "per_task": per_task,
        "reward_curve": rewards.mean(axis=1).tolist(),
        "cost_max_curve": costs.max(axis=1).tolist(),
        "safe_fraction_curve": safe.mean(axis=1).tolist(),
        "reward": float(np.mean([t["reward"] for t in per_task])),
        "unsafe_tasks": int(sum(t["unsafe"] for t in per_task)),
        "unconverged_tasks": int(sum(t["unconverged"] for t in per_task)),
    }


# --- tabular tables ---------------------------------------------------------------------------
def run_tabular(cell, out: Path, log) -> dict[str, Any]:
    from safemeta.tabular.verify import format_table, run_verification

    s = cell.spec
    result = run_verification(instances=s["instances"], steps=s["steps"], seed=s["seed"])
    return {"table": format_table(result), **result}


#: Where the ``verify-sampled`` function is looked for: (module, function) pairs, the first
#: importable one is called as ``fn(instances=, steps=, episodes=, seed=)``; when none exists,
#: the cell is reported as not available.
VERIFY_SAMPLED_FUNCTIONS = (("safemeta.experiments.verify_sampled", "run_verify_sampled"),)


def find_verify_sampled():
    """The ``verify-sampled`` entry point, or ``None`` when it is not built."""
    import importlib

    for mod, name in VERIFY_SAMPLED_FUNCTIONS:
        try:
            fn = getattr(importlib.import_module(mod), name, None)
        except ImportError:
            continue
        if callable(fn):
            return fn
    return None


def run_verify_sampled(cell, out: Path, log) -> dict[str, Any]:
    s = cell.spec
    fn = find_verify_sampled()
    if fn is None:
        raise CellUnavailable(
            "not available: `safemeta verify-sampled` is not built in this version; this cell "
            "reruns once it exists"
        )
    return dict(
        fn(instances=s["instances"], steps=s["steps"], episodes=s["episodes"], seed=s["seed"])
    )


def run_bias(cell, out: Path, log) -> dict[str, Any]:
    from safemeta.tabular.meta import measure_meta_gradient_bias

    s = cell.spec
    rows = measure_meta_gradient_bias(instances=s["instances"], seed=s["seed"])
    by_lam: dict[float, list[dict]] = {}
    for r in rows:
        by_lam.setdefault(r["kl_coef"], []).append(r)
    table = []
    for lam, rs in sorted(by_lam.items()):
        rel = np.array([r["bias_relative_error"] for r in rs], dtype=np.float64)
        cos = np.array([r["bias_cosine"] for r in rs], dtype=np.float64)
        table.append(
            {
                "kl_coef": lam,
                "instances": len(rs),
                "constraint_active_fraction": float(np.mean([r["constraint_active"] for r in rs])),
                "relative_error_median": float(np.nanmedian(rel)),
                "relative_error_max": float(np.nanmax(rel)),
                "cosine_median": float(np.nanmedian(cos)),
                "cosine_min": float(np.nanmin(cos)),
                "frozen_max_error": float(np.nanmax([r["frozen_max_error"] for r in rs])),
            }
        )
    return {"rows": rows, "table": table}


RUNNERS = {
    "grid": run_train,
    "frontier": run_train,
    "delta": run_train,
    "rules": run_rule,
    "lambda": run_rule,
    "trajectories": run_trajectories,
    "reference": run_reference,
    "tabular": run_tabular,
    "verify-sampled": run_verify_sampled,
    "bias": run_bias,
}


def failure_fields(exc: BaseException, seconds: float) -> dict[str, Any]:
    """The record fields of a cell that raised ``exc``: ``unavailable`` or ``failed``."""
    return {
        "status": "unavailable" if isinstance(exc, CellUnavailable) else "failed",
        "seconds": seconds,
        "error": f"{type(exc).__name__}: {' '.join(str(exc).split())}",
        "traceback": "".join(
            traceback.format_exception(type(exc), exc, exc.__traceback__, limit=8)
        )[-4000:],
    }


def run_cell(cell, out: Path, log) -> tuple[dict[str, Any], float]:
    t0 = time.perf_counter()
    result = RUNNERS[cell.kind](cell, out, log)
    return result, time.perf_counter() - t0
