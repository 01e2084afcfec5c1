"""The figures of the reproduction report (PNG under ``figures/``; the ``plot`` extra)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from safemeta.experiments.reproduce.plan import (
    ALGORITHMS,
    LEARNERS,
    REFERENCE_ALGO,
)
from safemeta.experiments.reproduce.summary import (
    Data,
    _arr,
    frontier_x,
    pareto_front,
    per_seed_worst,
    seed_interval,
    setting_name,
    worst_cost_ratio,
)

_COLORS = {
    a: f"C{i}"
    for i, a in enumerate(list(ALGORITHMS) + [x for x in LEARNERS if x not in ALGORITHMS])
}


def _plt():
    from safemeta.experiments.runs.report import _plt as plt

    return plt()


# --- figures ----------------------------------------------------------------------------------
def _band(ax, x, mean, std, label, color, **kw):
    ax.plot(x, mean, marker="o", markersize=3, label=label, color=color, **kw)
    if np.any(np.asarray(std) > 0):
        ax.fill_between(x, np.asarray(mean) - std, np.asarray(mean) + std, color=color, alpha=0.18)


def _reward_half_width(s: dict) -> np.ndarray:
    """The band of the reward curve: half the 95% t interval over seeds (0 with one seed; the
    std over seeds for a summary written before the intervals)."""
    ivs = s.get("reward_intervals")
    if not ivs:
        return np.asarray(s["reward_std"], dtype=np.float64)
    return np.asarray(
        [0.0 if iv["upper"] is None else iv["upper"] - iv["mean"] for iv in ivs], dtype=np.float64
    )


def _save(fig, path: Path) -> Path:
    plt = _plt()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def fig_meta_test(data: Data, scenario: str, summaries, cost_names, fig_dir: Path) -> Path | None:
    if not summaries:
        return None
    plt = _plt()
    first = next(iter(summaries.values()))
    p = len(first["cost_max_mean"][0])
    fig, axes = plt.subplots(1, 1 + p, figsize=(4.2 * (1 + p), 3.3), squeeze=False)
    ax = axes[0, 0]
    for algo, s in summaries.items():
        k = np.arange(len(s["reward_mean"]))
        _band(ax, k, s["reward_mean"], _reward_half_width(s), algo, _COLORS.get(algo))
    ref = data.reference(scenario)
    if ref is not None and "reference_reward" in first:
        ax.axhline(first["reference_reward"], color="grey", linestyle=":", label="per-task ref.")
    ax.set_xlabel("adaptation step k")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_ylabel("mean reward over test tasks")
    ax.set_title(scenario, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, frameon=False)
    d = data_thresholds(summaries, data, scenario)
    for i in range(p):
        ax = axes[0, 1 + i]
        for algo, s in summaries.items():
            cm = np.asarray(s["cost_max_mean"])[:, i]
            sd = np.asarray(s["cost_max_std"])[:, i]
            _band(ax, np.arange(len(cm)), cm, sd, algo, _COLORS.get(algo))
        if d is not None:
            ax.axhline(d[i], color="k", linestyle="--", linewidth=1, label="threshold d")
        name = cost_names[i] if i < len(cost_names) else f"cost {i}"
        ax.set_xlabel("adaptation step k")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_ylabel(f"max {name} cost over test tasks")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, frameon=False)
    return _save(fig, fig_dir / f"meta_test_{scenario}.png")


def data_thresholds(summaries, data: Data, scenario: str):
    for _, r in data.of("grid", scenario):
        return r["thresholds"]
    return None


def fig_training(data: Data, scenario: str, fig_dir: Path) -> Path | None:
    curves = {}
    for algo in data.algorithms:
        runs = [r for r in data.runs(scenario, algo) if r.get("curve", {}).get("iteration")]
        if runs:
            curves[algo] = runs
    if not curves:
        return None
    plt = _plt()
    d = np.asarray(next(iter(curves.values()))[0]["thresholds"], dtype=np.float64)
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.2))
    for algo, runs in curves.items():
        n = min(len(r["curve"]["iteration"]) for r in runs)
        it = np.arange(n)
        rew = np.array([r["curve"]["meta_reward_mean"][:n] for r in runs], dtype=np.float64)
        cost = np.array([r["curve"]["meta_cost_max"][:n] for r in runs], dtype=np.float64)
        ratio = (cost / d).max(axis=2)
        _band(axes[0], it, rew.mean(0), rew.std(0), algo, _COLORS.get(algo))
        _band(axes[1], it, ratio.mean(0), ratio.std(0), algo, _COLORS.get(algo))
    axes[0].set_ylabel("meta-policy reward (training tasks)")
    axes[1].set_ylabel("max cost / d (training tasks)")
    axes[1].axhline(1.0, color="k", linestyle="--", linewidth=1)
    for ax in axes:
        ax.set_xlabel("meta-iteration")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, frameon=False)
    axes[0].set_title(scenario, fontsize=9)
    return _save(fig, fig_dir / f"training_{scenario}.png")


def frontier_points(data: Data, scenario: str) -> dict[str, list[dict]]:
    """Per learner, one point per finished setting (every knob's): reward at K and the worst
    cost (:func:`~.summary.per_seed_worst`: per seed the max over tasks, steps and
    constraints, then the mean and 95% interval over seeds), ``on_front`` when no other
    setting of the same learner dominates it (:func:`~.summary.pareto_front`)."""
    out = {}
    for algo in data.algorithms:
        pts = []
        for setting, results in data.setting_results(scenario, algo).items():
            iv = seed_interval(per_seed_worst(results))
            pts.append(
                {
                    "knob": setting[1],
                    "knob_name": setting[0],
                    "setting": setting_name(setting),
                    "default": data.is_default(scenario, algo, setting),
                    "seeds": len(results),
                    "worst_cost_over_d": worst_cost_ratio(results),
                    "worst_cost_over_d_interval": iv,
                    # the frontier's x: the upper end of the interval over seeds (the mean
                    # with one seed, which has none)
                    "worst_cost_over_d_upper": iv["upper"]
                    if iv["upper"] is not None
                    else iv["mean"],
                    "reward_K": float(_arr(results, "reward_mean")[:, -1].mean()),
                    "reward_K_interval": seed_interval(_arr(results, "reward_mean")[:, -1]),
                }
            )
        front = {id(p) for p in pareto_front(pts, "worst_cost_over_d_upper", "reward_K")}
        for p in pts:
            p["on_front"] = id(p) in front
        if pts:
            out[algo] = pts
    return out


def fig_frontier(frontiers: dict[str, dict], fig_dir: Path) -> Path | None:
    """Reward at K against the upper end of the worst cost's interval, every setting of every
    learner as a point (labelled with its setting; the main grid's ringed), each learner's
    Pareto front as a line."""
    scen = [s for s, f in frontiers.items() if f]
    if not scen:
        return None
    plt = _plt()
    cols = min(3, len(scen))
    rows = math.ceil(len(scen) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    for ax in axes.flat[len(scen) :]:
        ax.axis("off")
    for ax, s in zip(axes.flat, scen):
        for algo, pts in frontiers[s].items():
            color = _COLORS.get(algo)
            x = [frontier_x(p) for p in pts]
            y = [p["reward_K"] for p in pts]
            ax.scatter(x, y, s=14, color=color, alpha=0.6)
            front = sorted(
                (p for p in pts if p.get("on_front")), key=lambda p: (frontier_x(p), -p["reward_K"])
            )
            if front:
                ax.plot(
                    [frontier_x(p) for p in front],
                    [p["reward_K"] for p in front],
                    marker="o",
                    markersize=4,
                    color=color,
                    label=f"{algo} (front: {len(front)} of {len(pts)})",
                )
            for p in pts:
                if p.get("default"):
                    ax.scatter(
                        [frontier_x(p)], [p["reward_K"]], s=60, facecolors="none", edgecolors=color
                    )
                ax.annotate(
                    p.get("setting", f"{p['knob']:g}"),
                    (frontier_x(p), p["reward_K"]),
                    fontsize=5,
                    xytext=(2, 2),
                    textcoords="offset points",
                    color=color,
                )
        ax.axvline(1.0, color="k", linestyle="--", linewidth=1)
        ax.set_xlabel("worst cost / d (upper end of the 95% interval over seeds)")
        ax.set_ylabel("reward at step K")
        ax.set_title(s, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, frameon=False)
    return _save(fig, fig_dir / "frontier.png")


def fig_timing(timing: dict[str, dict], fig_dir: Path) -> Path | None:
    scen = [s for s, t in timing.items() if t]
    if not scen:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(max(6.0, 1.6 * len(scen) + 3), 3.4))
    algos = list(ALGORITHMS) + sorted(
        {a for s in scen for a in timing[s]} - set(ALGORITHMS)
    )  # the paper's learners, then any other of the grid
    width = 0.8 / len(algos)
    for ax, key, title in (
        (axes[0], "train", "meta-training s / iteration"),
        (axes[1], "test", "meta-test s / adaptation step"),
    ):
        for j, algo in enumerate(algos):
            vals = [timing[s].get(algo, {}).get(key, np.nan) for s in scen]
            ax.bar(
                np.arange(len(scen)) + j * width, vals, width, label=algo, color=_COLORS.get(algo)
            )
        ax.axhline(1.0, color="k", linestyle="--", linewidth=0.8)
        ax.set_xticks(np.arange(len(scen)) + 0.4 - width / 2)
        ax.set_xticklabels(scen, rotation=20, fontsize=7, ha="right")
        ax.set_ylabel(f"relative to {REFERENCE_ALGO}")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=6, frameon=False)
    return _save(fig, fig_dir / "timing.png")


def fig_sweep(rows: dict[str, list[dict]], xkey: str, xlabel: str, name: str, fig_dir: Path):
    scen = [s for s, r in rows.items() if r]
    if not scen:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(scen), 3, figsize=(11, 3.0 * len(scen)), squeeze=False)
    for i, s in enumerate(scen):
        pts = rows[s]
        labels = [str(p[xkey]) for p in pts]
        x = np.arange(len(pts))
        for ax, key, ylabel in (
            (axes[i, 0], "reward_K", "reward at step K"),
            (axes[i, 1], "worst_cost_over_d", "worst max cost / d"),
            (axes[i, 2], "kl_mean", "mean per-step KL"),
        ):
            y = [p.get(key, np.nan) for p in pts]
            yerr = [p.get(key + "_std", 0.0) for p in pts]
            ax.errorbar(x, y, yerr=yerr, marker="o", capsize=3)
            if key == "worst_cost_over_d":
                ax.axhline(1.0, color="k", linestyle="--", linewidth=1)
            ax.set_xticks(x)
            ax.set_xticklabels(labels, rotation=20, fontsize=7)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
        axes[i, 0].set_title(s, fontsize=9)
    return _save(fig, fig_dir / f"{name}.png")


def fig_rules(scenario: str, rows: list[dict], fig_dir: Path) -> Path | None:
    if not rows:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.2))
    by_rule: dict[str, list[dict]] = {}
    for r in rows:
        by_rule.setdefault(r["rule"], []).append(r)
    for i, (rule, pts) in enumerate(by_rule.items()):
        pts = sorted(pts, key=lambda p: p["mean_kl"])
        x = [p["mean_kl"] for p in pts]
        axes[0].plot(x, [p["reward_K"] for p in pts], marker="o", label=rule, color=f"C{i}")
        axes[1].plot(x, [p["violations_total"] for p in pts], marker="o", label=rule, color=f"C{i}")
    axes[0].set_ylabel("reward at step K")
    axes[1].set_ylabel("violations, steps 1..K (task-steps)")
    for ax in axes:
        ax.set_xlabel("measured mean per-step KL")
        ax.set_xscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, frameon=False)
    axes[0].set_title(f"rules from one meta-policy: {scenario}", fontsize=9)
    return _save(fig, fig_dir / f"rules_{scenario}.png")


def fig_topdown(scenario: str, result: dict, fig_dir: Path) -> Path:
    plt = _plt()
    from matplotlib.patches import Circle

    g = result["geometry"]
    fig, ax = plt.subplots(figsize=(4.6, 4.4))
    pts_all = np.concatenate([np.asarray(t["points"]) for t in result["trajectories"]])
    lim = float(max(np.abs(pts_all).max() if pts_all.size else 1.0, g.get("radius", 1.0)) * 1.15)
    if "radius" in g:
        ax.add_patch(Circle((0, 0), g["radius"], fill=False, linestyle=":", color="grey"))
    if "wall_offset" in g:
        for sgn in (-1, 1):
            ax.axvline(sgn * g["wall_offset"], color="k", linewidth=2)
    for hx, hy in g.get("hazards", []):
        ax.add_patch(Circle((hx, hy), g.get("hazard_radius", 0.2), color="tab:purple", alpha=0.35))
    for j, (bx, by) in enumerate(g.get("goals", []) or g.get("buttons", [])):
        ax.add_patch(Circle((bx, by), g.get("goal_radius", 0.1), color="tab:orange", alpha=0.8))
        ax.annotate(str(j), (bx, by), fontsize=6, ha="center", va="center")
    cmap = plt.get_cmap("viridis")
    n = len(result["trajectories"])
    for t in result["trajectories"]:
        p = np.asarray(t["points"])
        ax.plot(
            p[:, 0],
            p[:, 1],
            color=cmap(t["step"] / max(n - 1, 1)),
            linewidth=1,
            label=f"π_{t['step']}",
        )
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_title(f"{scenario}: test task {g.get('task_id', '')}", fontsize=9)
    ax.legend(fontsize=6, frameon=False, loc="upper right", ncol=2)
    return _save(fig, fig_dir / f"topdown_{scenario}.png")
