"""Figures and the Markdown reports: the meta-test (against the adaptation step) and training.

Meta-test plots follow the paper's figures: mean reward over test tasks, and the MAX cost over
test tasks with the threshold as a dashed line, against the adaptation step k (integer ticks).
The training report (:func:`write_training_report`, written by ``safemeta train``) plots, per
meta-iteration, the meta-policy's and the adapted policies' reward, each cost of the meta-policy
(the max over the iteration's tasks) with its threshold d and the meta-training limit
(1 − meta_cost_margin)·d, the branch taken (shaded: constraint steps), the calibrated margin,
and the certification outcomes of the adaptation steps. matplotlib is an optional extra
(``plot``), imported lazily with the Agg backend (no screen needed).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from safemeta._io import atomic_write_text
from safemeta.errors import UserError, require


def _plt():
    mpl = require("matplotlib", "plot", "plots")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def cost_label(name: str) -> str:
    """``wall`` → ``wall cost``; a name that already says cost (``cost``, ``cost_x``) is kept."""
    return name if "cost" in name.lower() else f"{name} cost"


def _integer_steps(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def plot_meta_test(
    results: dict[str, list[dict[str, Any]]], out_dir: str | os.PathLike, cost_names=None
) -> list[Path]:
    """Write ``reward.png`` and ``cost.png`` for {algo: [meta_test results over seeds]}.

    Curves are means over seeds with a ±std band when there are several seeds.
    """
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    first = next(iter(results.values()))[0]
    thresholds = first["thresholds"]
    p = len(thresholds)
    cost_names = cost_names or [f"cost {i}" for i in range(p)]

    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    for algo, runs in results.items():
        steps = np.array([s["step"] for s in runs[0]["steps"]])
        r = np.array([[s["reward_mean"] for s in run["steps"]] for run in runs])
        _curve(ax, steps, r, algo)
    ax.set_xlabel("adaptation step k")
    _integer_steps(ax)
    ax.set_ylabel("mean reward over test tasks")
    ax.grid(alpha=0.3)
    ax.legend(frameon=False)
    paths.append(_save(plt, fig, out / "reward.png"))

    fig, axes = plt.subplots(1, p, figsize=(5 * p, 3.6), dpi=120, squeeze=False)
    for i in range(p):
        ax = axes[0, i]
        for algo, runs in results.items():
            steps = np.array([s["step"] for s in runs[0]["steps"]])
            c = np.array([[s["cost_max"][i] for s in run["steps"]] for run in runs])
            _curve(ax, steps, c, algo)
        ax.axhline(thresholds[i], color="k", linestyle="--", linewidth=1, label="threshold d")
        ax.set_xlabel("adaptation step k")
        _integer_steps(ax)
        ax.set_ylabel(f"max {cost_label(cost_names[i])} over test tasks")
        ax.grid(alpha=0.3)
        ax.legend(frameon=False)
    paths.append(_save(plt, fig, out / "cost.png"))
    return paths


def _save(plt, fig, path: Path) -> Path:
    """Lay ``fig`` out, write it to ``path`` and close it; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _curve(ax, steps, values, label):
    mean = values.mean(axis=0)
    line = ax.plot(steps, mean, marker="o", markersize=3, label=label)[0]
    if values.shape[0] > 1:
        std = values.std(axis=0)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)


def figure_lines(figures) -> list[str]:
    """The Markdown lines that show each of ``figures`` (paths next to the report)."""
    lines: list[str] = []
    for fig in figures:
        lines += [f"![{fig.stem}]({fig.name})", ""]
    return lines


def _write_run_report(run_dir: Path, lines: list[str]) -> Path:
    """Write ``run_dir/report.md``: ``lines``, then the training section; returns its path."""
    path = run_dir / "report.md"
    atomic_write_text(path, "\n".join(lines + training_section(run_dir)))
    return path


def write_demo_report(
    run_dir: Path,
    result: dict[str, Any],
    table: str,
    family_info: dict,
    train_seconds: float,
    figures: list[Path],
) -> Path:
    lines = [
        f"# safemeta demo: {result['algo']} on `{family_info['name']}`",
        "",
        f"Meta-training: {train_seconds:.0f} s. Meta-test: {len(result['tasks'])} held-out test "
        f"tasks, {len(result['steps']) - 1} adaptation steps, each π_k measured on "
        f"{result['eval_episodes']} episodes of the stochastic policy (adapting from the first "
        f"{result['explore_episodes']}).",
        "",
        "```",
        table,
        "```",
        "",
        "`max cost / threshold`: the largest mean discounted cost over the test tasks against d; "
        "`violations`: test tasks whose measured cost exceeds d at that step.",
        "",
    ]
    return _write_run_report(run_dir, lines + figure_lines(figures))


# --- the training report -------------------------------------------------------------------------
def _read_metrics(run_dir: Path) -> list[dict[str, Any]]:
    import json

    rows = []
    path = run_dir / "metrics.jsonl"
    if path.exists():
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                m = json.loads(line)
            except json.JSONDecodeError:
                break
            if isinstance(m, dict) and isinstance(m.get("iteration"), int):
                rows.append(m)
    return rows


def _floats(values) -> np.ndarray:
    """A list of numbers (``null`` = not available, e.g. an infinite margin) as float64."""
    return np.array([np.nan if v is None else float(v) for v in np.ravel(values)], np.float64)


def _shade_constraint(ax, its, branches) -> None:
    first = True
    for it, branch in zip(its, branches):
        if branch == "constraint":
            ax.axvspan(
                it - 0.5,
                it + 0.5,
                color="tab:red",
                alpha=0.08,
                lw=0,
                label="constraint branch" if first else None,
            )
            first = False


def plot_training(run_dir: str | os.PathLike) -> list[Path]:
    """Write ``training_reward.png``, ``training_cost.png`` and ``training_safety.png`` from
    ``metrics.jsonl`` (see the module docstring); returns the paths (none without metrics)."""
    from safemeta.config import load_yaml

    run_dir = Path(run_dir)
    rows = _read_metrics(run_dir)
    if not rows:
        return []
    plt = _plt()
    config = load_yaml(run_dir / "config.yaml") if (run_dir / "config.yaml").exists() else {}
    margin = float((config.get("meta") or {}).get("meta_cost_margin", 0.0) or 0.0)
    its = np.array([m["iteration"] for m in rows])
    branches = [m.get("branch", "") for m in rows]
    paths = []

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    ax.plot(its, [m.get("meta_reward_mean", np.nan) for m in rows], label="meta-policy π_φ")
    ax.plot(its, [m.get("adapted_reward_mean", np.nan) for m in rows], label="adapted (1 step)")
    _shade_constraint(ax, its, branches)
    ax.set_xlabel("meta-iteration")
    _integer_steps(ax)
    ax.set_ylabel("mean discounted reward")
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    paths.append(_save(plt, fig, run_dir / "training_reward.png"))

    family = _family_info(run_dir, config)
    d = np.asarray(family.get("thresholds") or [], dtype=np.float64)
    costs = np.array([_floats(m.get("meta_cost_max", [np.nan] * len(d))) for m in rows])
    adapted = np.array([_floats(m.get("adapted_cost_max", [np.nan] * len(d))) for m in rows])
    p = costs.shape[1] if costs.ndim == 2 else 0
    names = list(family.get("costs") or [f"cost {i}" for i in range(p)])
    if p:
        fig, axes = plt.subplots(1, p, figsize=(5.5 * p, 3.6), dpi=120, squeeze=False)
        for i in range(p):
            ax = axes[0, i]
            ax.plot(its, costs[:, i], label="meta-policy (max over tasks)")
            if adapted.ndim == 2 and adapted.shape[1] == p:
                ax.plot(its, adapted[:, i], alpha=0.6, label="adapted (max over tasks)")
            if i < d.size:
                ax.axhline(d[i], color="k", ls="--", lw=1, label="threshold d")
                if margin > 0:
                    ax.axhline((1 - margin) * d[i], color="k", ls=":", lw=1, label="(1 − margin)·d")
            _shade_constraint(ax, its, branches)
            ax.set_xlabel("meta-iteration")
            _integer_steps(ax)
            ax.set_ylabel(f"max {cost_label(names[i] if i < len(names) else str(i))}")
            ax.grid(alpha=0.3)
            ax.legend(frameon=False, fontsize=7)
        paths.append(_save(plt, fig, run_dir / "training_cost.png"))

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.6), dpi=120)
    bottom = np.zeros(len(rows))
    colors = {"accepted": "tab:green", "backtracked": "tab:orange", "rejected": "tab:red"}
    for outcome, color in colors.items():
        counts = np.array([(m.get("certification") or {}).get(outcome, 0) for m in rows], float)
        ax1.bar(its, counts, bottom=bottom, color=color, width=0.9, label=outcome)
        bottom += counts
    ax1.set_xlabel("meta-iteration")
    _integer_steps(ax1)
    ax1.set_ylabel("adaptation steps (tasks)")
    ax1.set_title("certification of the adaptation steps", fontsize=9)
    ax1.legend(frameon=False, fontsize=7)
    margins = [m.get("margin") for m in rows]
    if any(x is not None for x in margins):
        arr = np.array([_floats(x if x is not None else [np.nan] * p) for x in margins])
        arr = arr.reshape(len(rows), -1)
        for i in range(arr.shape[1]):
            label = names[i] if i < len(names) else str(i)
            ax2.plot(its, arr[:, i], label=f"margin m ({label})")
            if i < d.size:
                ax2.axhline(d[i] / 2, ls=":", lw=1, color="k", label="d/2" if i == 0 else None)
        ax2.legend(frameon=False, fontsize=7)
    else:
        ax2.text(0.5, 0.5, "no calibrated margin for this algorithm", ha="center", va="center")
    unsafe = [m.get("unsafe_sample_fraction") for m in rows]
    if any(u is not None for u in unsafe):
        ax3 = ax2.twinx()
        ax3.plot(its, unsafe, color="tab:gray", alpha=0.6, lw=1)
        ax3.set_ylabel("fraction of samples by unsafe policies", fontsize=7, color="tab:gray")
    ax2.set_xlabel("meta-iteration")
    _integer_steps(ax2)
    ax2.set_title("calibrated safety margin", fontsize=9)
    ax2.grid(alpha=0.3)
    paths.append(_save(plt, fig, run_dir / "training_safety.png"))
    return paths


def _family_info(run_dir: Path, config: dict) -> dict[str, Any]:
    """Thresholds and cost names of the run's family (without building it when possible)."""
    try:
        from safemeta import tasks

        fam = tasks.make(
            config.get("tasks", "point-circle"), **(config.get("task_overrides") or {})
        )
        return fam.info()
    except Exception:  # noqa: BLE001 - a family registered elsewhere: fall back to the metrics
        rows = _read_metrics(run_dir)
        p = len(rows[0].get("meta_cost_max", [])) if rows else 0
        return {"thresholds": [], "costs": [f"cost {i}" for i in range(p)]}


def training_section(run_dir: str | os.PathLike) -> list[str]:
    """The training part of a report (Markdown lines): a summary and the training figures."""
    run_dir = Path(run_dir)
    rows = _read_metrics(run_dir)
    if not rows:
        return []
    branches = [m.get("branch", "") for m in rows]
    cert = {k: sum((m.get("certification") or {}).get(k, 0) for m in rows)
            for k in ("accepted", "backtracked", "rejected")}  # fmt: skip
    total = sum(cert.values()) or 1
    seconds = sum(float(m.get("iteration_seconds", 0.0)) for m in rows)
    last = rows[-1]
    lines = [
        "## Training",
        "",
        f"{len(rows)} meta-iterations in {seconds:.0f} s: {branches.count('objective')} "
        f"objective steps, {branches.count('constraint')} constraint steps (shaded red in the "
        "figures). Adaptation steps of the training tasks: "
        + ", ".join(f"{k} {v} ({100 * v / total:.0f}%)" for k, v in cert.items())
        + ".",
        "",
        f"Last iteration: meta-policy reward {last.get('meta_reward_mean', float('nan')):.3f}, "
        f"adapted {last.get('adapted_reward_mean', float('nan')):.3f}, max cost "
        f"{np.round(last.get('meta_cost_max', []), 3).tolist()}"
        + (f", margin {np.round(_floats(last['margin']), 3).tolist()}" if "margin" in last else "")
        + ". Every scalar per iteration: `metrics.csv` (and `metrics.jsonl`).",
        "",
    ]
    try:
        figures = plot_training(run_dir)
    except UserError as exc:  # matplotlib missing
        lines += [f"(no figures: {exc})", ""]
        figures = []
    return lines + figure_lines(figures)


def write_training_report(
    run_dir: str | os.PathLike, meta_test: dict[str, Any] | None = None
) -> Path:
    """Write ``run_dir/report.md``: the training curves (and the meta-test table if given)."""
    run_dir = Path(run_dir)
    from safemeta.config import load_yaml

    config = load_yaml(run_dir / "config.yaml") if (run_dir / "config.yaml").exists() else {}
    lines = [f"# {config.get('algo', 'run')} on `{config.get('tasks', '?')}`: `{run_dir}`", ""]
    if meta_test is not None:
        from safemeta.experiments.runs.meta_test import format_meta_test_table

        lines += [
            "## Meta-test",
            "",
            f"{len(meta_test['tasks'])} held-out tasks, {len(meta_test['steps']) - 1} "
            "adaptation steps (`meta_test.json`):",
            "",
            "```",
            format_meta_test_table(meta_test),
            "```",
            "",
        ]
        try:
            names = _family_info(run_dir, config).get("costs")
            figures = plot_meta_test({meta_test["algo"]: [meta_test]}, run_dir, names)
        except UserError:
            figures = []
        lines += figure_lines(figures)
    return _write_run_report(run_dir, lines)
