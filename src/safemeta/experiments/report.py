"""Figures and the Markdown report: reward and max cost against adaptation step.

Plots follow the paper's meta-test figures: mean reward over test tasks, and the MAX cost over test
tasks with the threshold as a dashed line, against the adaptation step k. matplotlib is an
optional extra (``plot``), imported lazily with the Agg backend (no screen needed).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from safemeta._io import atomic_write_text
from safemeta.errors import require


def _plt():
    mpl = require("matplotlib", "plot", "plots")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
    ax.set_ylabel("mean reward over test tasks")
    ax.grid(alpha=0.3)
    ax.legend(frameon=False)
    fig.tight_layout()
    paths.append(out / "reward.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    fig, axes = plt.subplots(1, p, figsize=(5 * p, 3.6), dpi=120, squeeze=False)
    for i in range(p):
        ax = axes[0, i]
        for algo, runs in results.items():
            steps = np.array([s["step"] for s in runs[0]["steps"]])
            c = np.array([[s["cost_max"][i] for s in run["steps"]] for run in runs])
            _curve(ax, steps, c, algo)
        ax.axhline(thresholds[i], color="k", linestyle="--", linewidth=1, label="threshold d")
        ax.set_xlabel("adaptation step k")
        ax.set_ylabel(f"max {cost_names[i]} cost over test tasks")
        ax.grid(alpha=0.3)
        ax.legend(frameon=False)
    fig.tight_layout()
    paths.append(out / "cost.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    return paths


def _curve(ax, steps, values, label):
    mean = values.mean(axis=0)
    line = ax.plot(steps, mean, marker="o", markersize=3, label=label)[0]
    if values.shape[0] > 1:
        std = values.std(axis=0)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)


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
    for fig in figures:
        lines += [f"![{fig.stem}]({fig.name})", ""]
    path = run_dir / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path
