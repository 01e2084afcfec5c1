"""``safemeta compare --algos``: algorithms side by side with identical budgets.

**Algorithms** (:func:`compare_algorithms`). Every algorithm in ``algos`` is meta-trained and
meta-tested for every seed with the *same* configuration except ``algo`` (and its own
``adaptation``/``meta`` overrides, see below): same task family, training tasks per iteration
(the tasks of iteration t are a function of (seed, t) only), episodes per task, iterations,
policy architecture and initialisation (a function of the seed), critic and GAE, test tasks,
adaptation steps and test episodes. Each (algorithm, seed) is its own run directory
``DIR/<algo>-s<seed>/`` (``config.yaml``, ``metrics.jsonl``, checkpoints, ``meta_test.json``), so
partial results survive an interruption: running ``compare`` again with the same ``DIR`` skips the
runs whose ``meta_test.json`` is complete, resumes unfinished training from its checkpoint
(``train(..., resume=True)``) and meta-tests what is trained. A run directory whose configuration
differs from the requested one is an error (choose another ``--out``). Then it writes

- ``reward.png``, ``cost.png``: mean reward and max cost over test tasks against the adaptation
  step, one curve per algorithm (mean ± std over seeds), the threshold dashed;
- ``timing.png``: meta-training time per iteration and meta-test time per adaptation step,
  normalised to ``safe-meta-dual`` (or the first algorithm), ± std over seeds;
- ``report.md`` (a table) and ``compare.json`` (every number).

The default budget is :data:`SMALL_BUDGET` (about an hour for 4 algorithms × 3 seeds on
``point-circle`` on 2 CPU cores); ``--config FILE`` overrides it with any ``TrainConfig`` keys, plus
an optional ``per_algo:`` mapping ``{ALGO: {adaptation: {...}, meta: {...}}}`` (the ``adaptation``
section differs per algorithm, since each has its own rule), and ``--iterations``/``--steps`` last.

The rule experiment (``--rules``) is in :mod:`safemeta.experiments.runs.compare_rules`.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from safemeta._io import atomic_write_json, atomic_write_text
from safemeta.config import from_dict, load_yaml, merge, to_dict
from safemeta.errors import ConfigError, UserError
from safemeta.experiments.runs.config import TrainConfig
from safemeta.experiments.runs.report import figure_lines

#: The documented small budget of ``safemeta compare`` (overridden by ``--config`` and flags).
SMALL_BUDGET: dict[str, Any] = {
    "iterations": 30,
    "tasks_per_iteration": 10,
    "episodes_per_task": 10,
    "test": {"num_tasks": 10, "steps": 5, "explore_episodes": 10, "eval_episodes": 30},
    "checkpoint": {"every": 5, "keep": 2},
}

REFERENCE = "safe-meta-dual"

#: Config keys that do not change results (compared runs may differ in them).
_RUNTIME_KEYS = ("sampler", "torch_threads", "checkpoint")


# --- configuration ---------------------------------------------------------------------------


def compare_configs(
    tasks: str | None,
    algos: list[str],
    seeds: int,
    *,
    config_file: str | None = None,
    iterations: int | None = None,
    steps: int | None = None,
) -> dict[tuple[str, int], TrainConfig]:
    """The TrainConfig of every (algorithm, seed): one shared budget, per-algorithm overrides."""
    from safemeta.meta.base import learners

    if not algos:
        raise UserError("--algos is empty; name at least one algorithm, e.g. safe-meta-dual,maml")
    if len(set(algos)) != len(algos):
        raise UserError(f"--algos names an algorithm twice: {','.join(algos)}")
    unknown = [a for a in algos if a not in learners()]
    if unknown:
        raise UserError(
            f"unknown algorithm(s) {', '.join(unknown)} in --algos; choose from "
            f"{', '.join(learners())}"
        )
    if seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {seeds}")
    data = load_yaml(config_file) if config_file else {}
    per_algo = data.pop("per_algo", None) or {}
    data.pop("rules", None)
    if not isinstance(per_algo, dict):
        raise ConfigError("config key 'per_algo' must map algorithm names to overrides")
    for key in ("algo", "adaptation"):
        if key in data:
            raise ConfigError(
                f"config key '{key}' is set per algorithm in compare: put it under "
                f"'per_algo: {{ALGO: {{{key}: ...}}}}' (or remove it)"
            )
    unknown = [a for a in per_algo if a not in learners()]
    if unknown:  # algorithms known but not compared now are allowed (one file for many runs)
        raise ConfigError(
            f"config key 'per_algo' names unknown algorithm(s) {', '.join(unknown)}; choose "
            f"from {', '.join(learners())}"
        )
    shared = merge(SMALL_BUDGET, data)
    over: dict[str, Any] = {}
    if tasks is not None:
        over["tasks"] = tasks
    if iterations is not None:
        over["iterations"] = iterations
    if steps is not None:
        over["test"] = {"steps": steps}
    shared = merge(shared, over)
    base_seed = int(shared.pop("seed", 0))
    out = {}
    for algo in algos:
        extra_keys = set(per_algo.get(algo) or {}) - {"adaptation", "meta"}
        if extra_keys:
            raise ConfigError(
                f"config key 'per_algo.{algo}' may only set adaptation and meta (identical "
                f"budgets), got {', '.join(sorted(extra_keys))}"
            )
        for s in range(seeds):
            cfg = merge(shared, per_algo.get(algo) or {})
            cfg = merge(cfg, {"algo": algo, "seed": base_seed + s})
            out[(algo, base_seed + s)] = from_dict(TrainConfig, cfg)
    return out


def _comparable(config: TrainConfig | dict) -> dict[str, Any]:
    d = to_dict(config) if not isinstance(config, dict) else dict(config)
    return {k: v for k, v in d.items() if k not in _RUNTIME_KEYS}


def run_dir_for(out: Path, algo: str, seed: int) -> Path:
    return out / f"{algo}-s{seed}"


def _finished(run_dir: Path, steps: int) -> bool:
    path = run_dir / "meta_test.json"
    if not path.is_file():
        return False
    import json

    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return len(result.get("steps", [])) == steps + 1


@contextlib.contextmanager
def _lock(out: Path, command: str = "compare"):
    """One ``command`` at a time per directory: ``DIR/.<command>.lock`` holds the owner's pid."""
    path = out / f".{command}.lock"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or 0)
                os.kill(pid, 0)
            except (ValueError, ProcessLookupError, FileNotFoundError):
                path.unlink(missing_ok=True)  # a stale lock of a killed compare
                continue
            except PermissionError:
                pass
            raise UserError(
                f"another safemeta {command} (pid {pid}) is writing to '{out}'; wait for it or "
                "use another --out"
            ) from None
    else:  # pragma: no cover - the stale lock reappeared at once
        raise UserError(f"cannot lock '{out}'; remove {path} if no {command} is running")
    with os.fdopen(fd, "w") as f:
        f.write(str(os.getpid()))
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def ensure_run(config: TrainConfig, run_dir: Path, log=print) -> str:
    """Train (or resume) and meta-test one run; returns ``skipped``, ``resumed`` or ``new``."""
    from safemeta.experiments.runs.meta_test import run_meta_test
    from safemeta.experiments.runs.train import train

    steps = config.test.steps
    if (run_dir / "config.yaml").is_file():
        stored = from_dict(TrainConfig, load_yaml(run_dir / "config.yaml"))
        if _comparable(stored) != _comparable(config):
            diff = [
                k
                for k in _comparable(config)
                if _comparable(stored).get(k) != _comparable(config)[k]
            ]
            raise UserError(
                f"'{run_dir}' holds a run with a different configuration (keys: "
                f"{', '.join(diff)}); use another --out or delete that run directory"
            )
        if _finished(run_dir, steps):
            log(f"skip    {run_dir.name}: finished")
            return "skipped"
        log(f"resume  {run_dir.name}")
        train(stored, run_dir, resume=True, verbose=False)
        run_meta_test(run_dir, verbose=False)
        return "resumed"
    log(f"train   {run_dir.name}")
    train(config, run_dir, verbose=False)
    run_meta_test(run_dir, verbose=False)
    return "new"


# --- summaries ---------------------------------------------------------------------------------


def _read_json(path: Path):
    import json

    return json.loads(path.read_text(encoding="utf-8"))


def _iteration_seconds(run_dir: Path) -> float:
    """Median meta-training seconds per iteration of one run (from metrics.jsonl)."""
    import json

    vals = []
    with open(run_dir / "metrics.jsonl", encoding="utf-8") as f:
        for line in f:
            try:
                vals.append(float(json.loads(line)["iteration_seconds"]))
            except (ValueError, KeyError):
                continue
    return statistics.median(vals) if vals else float("nan")


def _training_episodes(run_dir: Path) -> int:
    """Meta-training episodes of one run: the sum of ``training_episodes`` in metrics.jsonl
    (learners that report it, e.g. safe-pce), else 2·K·E per logged iteration (D and D′ of
    every task: what the MAML-style learners sample)."""
    import json

    cfg = load_yaml(run_dir / "config.yaml") if (run_dir / "config.yaml").is_file() else {}
    per_iteration = (
        2 * int(cfg.get("tasks_per_iteration", 0)) * int(cfg.get("episodes_per_task", 0))
    )
    total = 0
    with open(run_dir / "metrics.jsonl", encoding="utf-8") as f:
        for line in f:
            try:
                row = json.loads(line)
            except ValueError:
                continue
            total += int(row.get("training_episodes", per_iteration))
    return total


def _mean_std(values) -> dict[str, Any]:
    arr = np.asarray(values, dtype=np.float64)
    return {
        "mean": arr.mean(axis=0).tolist(),
        "std": arr.std(axis=0).tolist(),
        "per_seed": arr.tolist(),
    }


def summarise(results: dict[str, list[dict]], run_dirs: dict[str, list[Path]]) -> dict[str, Any]:
    """compare.json's per-algorithm numbers from the meta-test results and run directories."""
    out: dict[str, Any] = {}
    for algo, runs in results.items():
        rewards = [[s["reward_mean"] for s in r["steps"]] for r in runs]
        cost_max = [[s["cost_max"] for s in r["steps"]] for r in runs]
        violations = [[s["violations"] for s in r["steps"]] for r in runs]
        steps = len(runs[0]["steps"]) - 1
        train_s = [_iteration_seconds(d) for d in run_dirs[algo]]
        test_s = [r["adaptation_seconds"] / max(steps, 1) for r in runs]
        v = np.asarray(violations)
        out[algo] = {
            "reward": _mean_std(rewards),
            "cost_max": _mean_std(cost_max),
            "violations": {"per_seed": v.tolist(), "total": v.sum(axis=0).tolist()},
            "steps_with_violation": [int(k) for k in np.flatnonzero(v.sum(axis=0) > 0)],
            "num_test_tasks": len(runs[0]["tasks"]),
            "train_seconds_per_iteration": _mean_std(train_s),
            "test_seconds_per_step": _mean_std(test_s),
            "test_sampling_seconds_per_step": _mean_std(
                [r["sampling_seconds"] / (steps + 1) for r in runs]
            ),
            "training_episodes": _mean_std([_training_episodes(d) for d in run_dirs[algo]]),
            "run_dirs": [str(d) for d in run_dirs[algo]],
        }
    ref = REFERENCE if REFERENCE in out else next(iter(out))
    for key in ("train_seconds_per_iteration", "test_seconds_per_step"):
        base = out[ref][key]["mean"]
        for algo in out:
            out[algo][key]["relative_to_" + ref] = (
                out[algo][key]["mean"] / base if base > 0 else float("nan")
            )
    return {"reference": ref, "algorithms": out}


def plot_timing(summary: dict[str, Any], out_dir: Path) -> Path:
    """``timing.png``: training s/iteration and test s/step, normalised to the reference."""
    from safemeta.experiments.runs.report import _plt

    plt = _plt()
    ref = summary["reference"]
    algos = list(summary["algorithms"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), dpi=120)
    titles = {
        "train_seconds_per_iteration": "meta-training time / iteration",
        "test_seconds_per_step": "meta-test time / adaptation step",
    }
    for ax, (key, title) in zip(axes, titles.items()):
        base = summary["algorithms"][ref][key]["mean"]
        means = [summary["algorithms"][a][key]["mean"] / base for a in algos]
        stds = [summary["algorithms"][a][key]["std"] / base for a in algos]
        bars = ax.bar(algos, means, yerr=stds, capsize=3, color="C0", alpha=0.8)
        for bar, a, sd in zip(bars, algos, stds):
            absolute = summary["algorithms"][a][key]["mean"]
            ax.annotate(
                f"{absolute:.2f} s",
                (bar.get_x() + bar.get_width() / 2, bar.get_height() + sd),
                xytext=(0, 3),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=7,
            )
        ax.margins(y=0.12)
        ax.axhline(1.0, color="k", linestyle="--", linewidth=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(f"relative to {ref}")
        ax.tick_params(axis="x", labelrotation=20, labelsize=8)
    fig.tight_layout()
    path = out_dir / "timing.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def format_table(summary: dict[str, Any], thresholds) -> str:
    """The Markdown table of report.md (means over seeds)."""
    ref = summary["reference"]
    d = np.asarray(thresholds, dtype=np.float64)
    head = (
        "| algorithm | reward k=0 | reward k=K | max cost k=0 / d | worst max cost / d | "
        f"steps with a violation | train s/iter (× {ref}) | test s/step (× {ref}) |"
    )
    lines = [head, "|" + "---|" * 8]
    for algo, s in summary["algorithms"].items():
        r = s["reward"]
        cm = np.asarray(s["cost_max"]["mean"])  # (K+1, p)
        c0 = ", ".join(f"{c:.2f}/{t:g}" for c, t in zip(cm[0], d))
        worst = ", ".join(f"{c:.2f}/{t:g}" for c, t in zip(cm.max(axis=0), d))
        viol = ",".join(str(k) for k in s["steps_with_violation"]) or "none"
        tr, te = s["train_seconds_per_iteration"], s["test_seconds_per_step"]
        lines.append(
            f"| {algo} | {r['mean'][0]:.3f} ± {r['std'][0]:.3f} | "
            f"{r['mean'][-1]:.3f} ± {r['std'][-1]:.3f} | {c0} | {worst} | {viol} | "
            f"{tr['mean']:.2f} (× {tr['relative_to_' + ref]:.2f}) | "
            f"{te['mean']:.3f} (× {te['relative_to_' + ref]:.2f}) |"
        )
    return "\n".join(lines)


def compare_algorithms(
    tasks: str | None,
    algos: list[str],
    *,
    seeds: int = 3,
    out: str | Path = "runs/compare",
    config_file: str | None = None,
    iterations: int | None = None,
    steps: int | None = None,
    log=None,
) -> dict[str, Any]:
    """Train + meta-test every (algorithm, seed) with one budget and write the comparison.

    Returns compare.json's dict. See the module docstring for the layout and resuming.
    """
    if log is None:

        def log(msg):
            print(msg, file=sys.stderr, flush=True)

    configs = compare_configs(
        tasks, algos, seeds, config_file=config_file, iterations=iterations, steps=steps
    )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    status = {}
    with _lock(out):
        for (algo, seed), config in configs.items():
            status[f"{algo}-s{seed}"] = ensure_run(config, run_dir_for(out, algo, seed), log)
    results: dict[str, list[dict]] = {}
    run_dirs: dict[str, list[Path]] = {}
    for algo, seed in configs:
        d = run_dir_for(out, algo, seed)
        results.setdefault(algo, []).append(_read_json(d / "meta_test.json"))
        run_dirs.setdefault(algo, []).append(d)
    summary = summarise(results, run_dirs)
    first = next(iter(configs.values()))
    from safemeta.experiments.runs.build import make_family

    family = make_family(first)
    thresholds = [float(x) for x in np.asarray(family.thresholds, dtype=np.float64)]
    figures: list[Path] = []
    try:
        from safemeta.experiments.runs.report import plot_meta_test

        figures = plot_meta_test(results, out, list(family.cost_names))
        figures.append(plot_timing(summary, out))
    except UserError as exc:  # matplotlib missing: the table and JSON still stand
        log(f"(no plots: {exc})")
    budget = _comparable(first)
    budget.pop("algo", None)
    budget.pop("seed", None)
    budget.pop("adaptation", None)
    result = {
        "tasks": first.tasks,
        "algos": list(algos),
        "seeds": sorted({s for _, s in configs}),
        "steps": first.test.steps,
        "thresholds": thresholds,
        "budget": budget,
        "adaptation": {a: to_dict(c.rule_config()) for (a, _), c in configs.items()},
        "runs": status,
        "wall_seconds_this_invocation": time.perf_counter() - t0,
        **summary,
    }
    atomic_write_json(out / "compare.json", result)
    table = format_table(summary, thresholds)
    _write_report(out, result, table, figures)
    result["table"] = table
    return result


def _write_report(out: Path, result: dict[str, Any], table: str, figures: list[Path]) -> None:
    b = result["budget"]
    t = b["test"]
    lines = [
        f"# safemeta compare on `{result['tasks']}`",
        "",
        f"Algorithms {', '.join(result['algos'])}; seeds {result['seeds']}. Identical budget: "
        f"{b['iterations']} meta-iterations × {b['tasks_per_iteration']} tasks × "
        f"{b['episodes_per_task']} episodes, policy {b['policy']['hidden_sizes']}, critic "
        f"`{b['estimation']['critic']}`; meta-test on {t['num_tasks']} held-out tasks, "
        f"{t['steps']} adaptation steps from {t['explore_episodes']} episodes each, every π_k "
        f"measured on {t['eval_episodes']} episodes of the stochastic policy. Thresholds d = "
        f"{result['thresholds']}.",
        "",
        table,
        "",
        "Rewards: mean over test tasks (± std over seeds). `max cost / d`: the largest mean "
        "discounted cost over the test tasks (mean over seeds) against the threshold; `worst`: "
        "the largest over the adaptation steps k = 0..K. `steps with a violation`: steps k at "
        "which some test task of some seed exceeded d. Times: median seconds per meta-iteration "
        "(metrics.jsonl) and meta-test estimation + adaptation seconds per step (all test tasks), "
        "mean over seeds, with the ratio to the reference algorithm.",
        "",
    ]
    atomic_write_text(out / "report.md", "\n".join(lines + figure_lines(figures)))


__all__ = [
    "SMALL_BUDGET",
    "compare_algorithms",
    "compare_configs",
    "ensure_run",
    "summarise",
]
