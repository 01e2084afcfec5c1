"""The report of ``safemeta reproduce``: ``index.html`` (static, opens from disk), ``report.md``,
PNG figures under ``figures/`` and ``summary.json`` (every number the pages show).

Built only from the cell records (``OUT/cells/*.json``), so it can be rebuilt at any time and a
partial grid gives a partial report that lists what did not finish. Every figure has, next to
it, what the paper claims and what this run shows, in words computed from the numbers.
"""

from __future__ import annotations

import html
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from safemeta._io import atomic_write_json, atomic_write_text
from safemeta.errors import UserError
from safemeta.experiments.reproduce.plan import (
    ALGORITHMS,
    DELTA_FRACTIONS,
    KNOBS,
    REFERENCE_ALGO,
    RULE_KL_SETTINGS,
    SCENARIOS,
    paper_scenario,
)

PAPER = {
    "meta_test": "The method's max cost over test tasks stays below the threshold at every "
    "adaptation step k = 0..K (anytime safety) while its reward rises and ends highest; MAML and "
    "Meta-CRPO start unsafe; Meta-CPO and Meta-CRPO violate at intermediate steps.",
    "training": "Meta-training curves are not a claim of the paper; they show whether the "
    "budget trained the meta-policies at all and whether the meta-policy stayed below d.",
    "frontier": "Not in the paper (the comparison the reviewers asked for): with every "
    "algorithm at several settings of its own safety knob, the method should reach a higher "
    "reward at the same worst cost.",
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

_COLORS = {a: f"C{i}" for i, a in enumerate(ALGORITHMS)}


def _plt():
    from safemeta.experiments.runs.report import _plt as plt

    return plt()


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
        """knob value → results over seeds (grid and frontier cells)."""
        out: dict[float, list[dict]] = {}
        for kind in ("grid", "frontier"):
            for c, r in self.of(kind, scenario):
                if c.spec["algo"] == algo:
                    out.setdefault(float(c.spec["knob"]["value"]), []).append(r)
        return dict(sorted(out.items()))

    def reference(self, scenario: str) -> dict | None:
        refs = self.of("reference", scenario)
        return refs[0][1] if refs else None


def _arr(results: list[dict], key: str) -> np.ndarray:
    return np.asarray([[s[key] for s in r["steps"]] for r in results], dtype=np.float64)


def worst_cost_ratio(results: list[dict]) -> float:
    """max over seeds' mean, steps, constraints of (max cost over tasks) / d."""
    cm = _arr(results, "cost_max")  # (seeds, K+1, p)
    d = np.asarray(results[0]["thresholds"], dtype=np.float64)
    return float((cm.mean(axis=0) / d).max())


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
        "reward_std": rew.std(axis=0).tolist(),
        "cost_max_mean": cm.mean(axis=0).tolist(),
        "cost_max_std": cm.std(axis=0).tolist(),
        "violations_per_step": viol.sum(axis=0).tolist(),
        "violation_checks_per_step": n_tasks * len(results),
        "steps_with_violation": [int(k) for k in np.flatnonzero(viol.sum(axis=0) > 0)],
        "worst_cost_over_d": float((cm.max(axis=0) / d).max()),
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


# --- figures ----------------------------------------------------------------------------------
def _band(ax, x, mean, std, label, color, **kw):
    ax.plot(x, mean, marker="o", markersize=3, label=label, color=color, **kw)
    if np.any(np.asarray(std) > 0):
        ax.fill_between(x, np.asarray(mean) - std, np.asarray(mean) + std, color=color, alpha=0.18)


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
        _band(ax, k, s["reward_mean"], np.asarray(s["reward_std"]), algo, _COLORS.get(algo))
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
    for algo in ALGORITHMS:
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
    out = {}
    for algo in ALGORITHMS:
        pts = []
        for value, results in data.settings(scenario, algo).items():
            pts.append(
                {
                    "knob": value,
                    "seeds": len(results),
                    "worst_cost_over_d": worst_cost_ratio(results),
                    "reward_K": float(_arr(results, "reward_mean")[:, -1].mean()),
                }
            )
        if pts:
            out[algo] = pts
    return out


def fig_frontier(frontiers: dict[str, dict], fig_dir: Path) -> Path | None:
    scen = [s for s, f in frontiers.items() if f]
    if not scen:
        return None
    plt = _plt()
    cols = min(3, len(scen))
    rows = math.ceil(len(scen) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.3 * rows), squeeze=False)
    for ax in axes.flat[len(scen) :]:
        ax.axis("off")
    for ax, s in zip(axes.flat, scen):
        for algo, pts in frontiers[s].items():
            x = [p["worst_cost_over_d"] for p in pts]
            y = [p["reward_K"] for p in pts]
            ax.plot(x, y, marker="o", label=f"{algo} ({KNOBS[algo].label})", color=_COLORS[algo])
            for p in pts:
                ax.annotate(
                    f"{p['knob']:g}",
                    (p["worst_cost_over_d"], p["reward_K"]),
                    fontsize=6,
                    xytext=(2, 2),
                    textcoords="offset points",
                )
        ax.axvline(1.0, color="k", linestyle="--", linewidth=1)
        ax.set_xlabel("worst max cost over tasks and steps / d")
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
    width = 0.8 / len(ALGORITHMS)
    for ax, key, title in (
        (axes[0], "train", "meta-training s / iteration"),
        (axes[1], "test", "meta-test s / adaptation step"),
    ):
        for j, algo in enumerate(ALGORITHMS):
            vals = [timing[s].get(algo, {}).get(key, np.nan) for s in scen]
            ax.bar(np.arange(len(scen)) + j * width, vals, width, label=algo, color=_COLORS[algo])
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


# --- words ------------------------------------------------------------------------------------
def _fmt(x, nd=3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{nd}g}" if abs(x) < 1e4 else f"{x:.3e}"


def scenario_words(scenario: str, summaries: dict[str, dict], frontier, timing) -> str:
    """The closing sentences for one scenario, from the numbers."""
    if not summaries:
        return "No algorithm finished on this scenario."
    safe = {a: s for a, s in summaries.items() if not s["steps_with_violation"]}
    words = []
    if safe:
        best = max(safe, key=lambda a: safe[a]["reward_mean"][-1])
        s = safe[best]
        gap = ""
        if s.get("optimality_ratio") is not None:
            gap = f", {s['optimality_ratio']:.0%} of the per-task reference's safe reward"
        elif s.get("reference_reward") is not None:
            gap = (
                f"; the per-task reference's safe reward on the same tasks is "
                f"{_fmt(s['reference_reward'])} (rewards not positive: no ratio)"
            )
        words.append(
            f"Highest reward at step K among the algorithms with no violation at any step: "
            f"**{best}** ({_fmt(s['reward_mean'][-1])}{gap})."
        )
    else:
        words.append("Every algorithm violated a threshold at some step.")
    bad = [
        f"{a} (steps {', '.join(map(str, s['steps_with_violation']))}; worst max cost "
        f"{s['worst_cost_over_d']:.2f}·d)"
        for a, s in summaries.items()
        if s["steps_with_violation"]
    ]
    if bad:
        words.append("Violated: " + "; ".join(bad) + ".")
    if REFERENCE_ALGO in summaries and REFERENCE_ALGO not in safe:
        words.append(f"The method ({REFERENCE_ALGO}) was NOT anytime-safe here.")
    elif safe and REFERENCE_ALGO in safe:
        top = max(safe, key=lambda a: safe[a]["reward_mean"][-1])
        if top != REFERENCE_ALGO:
            words.append(
                f"The method was safe but did not have the highest safe reward ({top} did)."
            )
    if frontier:
        parts = []
        for algo, pts in frontier.items():
            ok = [p for p in pts if p["worst_cost_over_d"] <= 1.0]
            if ok:
                p = max(ok, key=lambda p: p["reward_K"])
                parts.append(
                    f"{algo} best within d: reward {_fmt(p['reward_K'])} at {KNOBS[algo].label} "
                    f"{p['knob']:g} (worst {p['worst_cost_over_d']:.2f}·d)"
                )
            else:
                lo = min(pts, key=lambda p: p["worst_cost_over_d"])
                parts.append(
                    f"{algo} never within d (least: {lo['worst_cost_over_d']:.2f}·d at "
                    f"{KNOBS[algo].label} {lo['knob']:g})"
                )
        words.append("Frontier: " + "; ".join(parts) + ".")
    if timing:
        tr = ", ".join(
            f"{a} ×{t['train']:.2f}/×{t['test']:.2f}"
            for a, t in timing.items()
            if a != REFERENCE_ALGO
        )
        if tr:
            words.append(
                f"Time relative to {REFERENCE_ALGO} (train s/iteration / test s/step): {tr}."
            )
    return " ".join(words)


# --- tables -----------------------------------------------------------------------------------
def scenario_table(summaries: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    first = next(iter(summaries.values()))
    K = len(first["reward_mean"]) - 1
    head = ["algorithm", "seeds"] + [f"viol. k={k}" for k in range(K + 1)]
    head += [
        "reward k=0",
        "reward k=K",
        "worst max cost / d",
        "reward K / ref.",
        "train s/it",
        "test s/step",
    ]
    rows = []
    base = summaries.get(REFERENCE_ALGO)
    for algo, s in summaries.items():
        n = s["violation_checks_per_step"]
        ratio = s.get("optimality_ratio")
        tr, te = s["train_seconds_per_iteration"], s["test_seconds_per_step"]
        rel_tr = f" (×{tr / base['train_seconds_per_iteration']:.2f})" if base else ""
        rel_te = f" (×{te / base['test_seconds_per_step']:.2f})" if base else ""
        rows.append(
            [algo, str(s["seeds"])]
            + [f"{v}/{n}" for v in s["violations_per_step"]]
            + [
                f"{_fmt(s['reward_mean'][0])} ± {_fmt(s['reward_std'][0], 2)}",
                f"{_fmt(s['reward_mean'][-1])} ± {_fmt(s['reward_std'][-1], 2)}",
                f"{s['worst_cost_over_d']:.2f}",
                "–" if ratio is None else f"{ratio:.2f}",
                f"{_fmt(tr)}{rel_tr}",
                f"{_fmt(te)}{rel_te}",
            ]
        )
    return head, rows


def _md_table(head, rows) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(head, rows) -> str:
    h = "".join(f"<th>{html.escape(str(x))}</th>" for x in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in r) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _inline(text: str) -> str:
    """HTML of a line of the report's Markdown subset (``**bold**`` and ```code```)."""
    import re

    esc = html.escape(text)
    esc = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", esc)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", esc)


class Page:
    """Builds report.md and index.html side by side from the same blocks."""

    def __init__(self):
        self.md: list[str] = []
        self.html: list[str] = []

    def h(self, level: int, text: str) -> None:
        self.md.append("#" * level + " " + text + "\n")
        self.html.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def p(self, text: str) -> None:
        self.md.append(text + "\n")
        self.html.append(f"<p>{_inline(text)}</p>")

    def items(self, items: list[str]) -> None:
        self.md.append("\n".join(f"- {x}" for x in items) + "\n")
        li = "".join("<li>" + _inline(x) + "</li>" for x in items)
        self.html.append(f"<ul>{li}</ul>")

    def table(self, head, rows) -> None:
        self.md.append(_md_table(head, rows) + "\n")
        self.html.append(_html_table(head, rows))

    def pre(self, text: str) -> None:
        self.md.append("```text\n" + text + "\n```\n")
        self.html.append(f"<pre>{html.escape(text)}</pre>")

    def figure(self, path: Path | None, claim_key: str, shows: str) -> None:
        if path is None:
            return
        rel = f"figures/{path.name}"
        self.md.append(f"![{path.stem}]({rel})\n")
        self.md.append(f"*The paper:* {PAPER[claim_key]}  \n*This run:* {shows}\n")
        self.html.append(
            f'<figure><img src="{rel}" alt="{html.escape(path.stem)}"><figcaption>'
            f"<b>The paper:</b> {_inline(PAPER[claim_key])}<br><b>This run:</b> "
            f"{_inline(shows)}</figcaption></figure>"
        )


_CSS = """
body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;line-height:1.4}
table{border-collapse:collapse;margin:1em 0;font-size:0.85em}
td,th{border:1px solid #bbb;padding:3px 6px;text-align:right}
td:first-child,th:first-child{text-align:left}
figure{margin:1.5em 0}
img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.9em;color:#333;max-width:900px}
pre{background:#f6f6f6;padding:0.6em;overflow-x:auto;font-size:0.8em}
#image-check{color:#666;font-size:0.8em}
"""

# The page checks its own figures once loaded (read by the headless-Chromium test).
_IMAGE_CHECK = """
<script>
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0, broken = [];
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; }
    else { broken.push(imgs[i].getAttribute('src')); }
  }
  var el = document.getElementById('image-check');
  el.setAttribute('data-loaded', String(ok));
  el.setAttribute('data-total', String(imgs.length));
  el.setAttribute('data-broken', broken.join(' '));
  el.textContent = ok + ' of ' + imgs.length + ' figures loaded';
});
</script>
"""


# --- the report -------------------------------------------------------------------------------
def _fairness_items(meta) -> list[str]:
    b = meta["budget_settings"]
    items = [
        f"Same budget for every algorithm: {b['iterations']} meta-iterations × "
        f"{b['tasks_per_iteration']} tasks × {b['episodes_navigation']} (navigation) / "
        f"{b['episodes_locomotion']} (locomotion) episodes per task batch, policy "
        f"{list(b['hidden_sizes'])}, the same critic and GAE; the training tasks of iteration t "
        "and the initial policy are functions of the seed only.",
        f"Same meta-test for every algorithm: {b['test_tasks']} held-out test tasks (test split, "
        f"seed 1000), {b['steps']} adaptation steps from the same number of episodes as a "
        f"training batch, each π_k measured on {b['eval_episodes']} episodes of the stochastic "
        "policy, the same test sampler seed.",
        "Every π_k is measured by the shared evaluator (`safemeta.meta.evaluator.meta_test`, not "
        "forked), which samples the few-shot batch that adapts π_k apart from the evaluation "
        "episodes that measure it; the evaluation never reaches any algorithm's adaptation.",
        "Safety–reward frontier: each algorithm at several settings of its own safety knob "
        "(table below); the main grid uses the default setting with every seed, the other "
        f"settings {b['frontier_seeds']} seed(s).",
        "Threshold tightening: a baseline told (1 − m)·d is still measured against the real d.",
        "`meta.meta_cost_margin` (the meta-policy's own constraint) is the library default for "
        "every algorithm; safe-meta-dual and meta-cpo use it (their meta-policy constraint), maml "
        "and meta-crpo have no meta-policy constraint by design.",
        "Meta-CPO's paper constrains the mean cost over tasks; here its meta-step constrains the "
        "mean (as its paper) but every algorithm is judged per task (a violation is any test task "
        "above d), which is the method's guarantee.",
        "Meta-CRPO's within-task solver is truncated at the same two batches per task and "
        "iteration as the others (its paper runs CRPO to convergence); MAML's inner step is the "
        "plain policy gradient on the reward (κ = 0) unless its penalty knob is set.",
        "Near-optimality: per scenario, a single-task constrained optimiser (`"
        + "cpo` from a fresh policy) trained on each test task; per task the best iterate with "
        "measured cost ≤ d, re-measured on fresh episodes; `unsafe`/`unconverged` flagged.",
        "Rule comparison from one meta-policy (the scenario's safe-meta-dual seed-0 run): every "
        "rule at two settings of its own KL knob, plotted against the measured per-step KL.",
    ]
    return items


def _knob_rows(data: Data) -> list[list[str]]:
    rows = []
    seen = set()
    for c in data.cells:
        if c.kind in ("grid", "frontier") and c.spec["algo"] not in seen:
            seen.add(c.spec["algo"])
            k = c.spec["knob"]
            note = "fallback until adaptation.confidence exists (issue 10)" if k["fallback"] else ""
            algo = c.spec["algo"]
            rows.append(
                [
                    algo,
                    k["key"],
                    KNOBS[algo].label,
                    ", ".join(f"{v:g}" for v in KNOBS[algo].values),
                    f"{KNOBS[algo].default:g}",
                    note,
                ]
            )
    return rows


def write_report(cells, records: dict[str, dict | None], meta: dict, out_dir: Path, log) -> Path:
    """Write index.html, report.md, figures/ and summary.json into ``out_dir``."""
    from safemeta import tasks as task_api

    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    if fig_dir.exists():
        shutil.rmtree(fig_dir)
    fig_dir.mkdir()
    data = Data(cells, records)
    try:
        _plt()
        plots = True
    except UserError as exc:
        log(f"(no figures: {exc})")
        plots = False
    summary: dict[str, Any] = {"meta": meta, "scenarios": {}, "cells": {}}
    page = Page()
    page.h(1, "safemeta reproduce: the paper's experiments, redone")
    page.p(
        f"Budget `{meta['budget']}`; scenarios {', '.join(meta['scenarios'])}; seeds "
        f"{meta['seeds']}. Commit {meta['commit']}; {meta['date']}; machine: "
        f"{meta['machine']['cpu']}, {meta['machine']['cores']} cores, Python "
        f"{meta['machine']['python']}. Compute recorded in the cells: "
        f"{meta['compute_seconds_all_cells'] / 3600:.2f} h (this invocation's wall time "
        f"{meta['wall_seconds_this_invocation'] / 3600:.2f} h)."
    )
    if meta["budget"] != "paper":
        page.p(
            "This is NOT the paper's budget (see the tutorial for `--budget paper` and its cost): "
            "fewer meta-iterations, test tasks, adaptation steps and seeds. Read the shape of the "
            "results (who stays below d at every step, who improves), not the numbers."
        )
    ran = {paper_scenario(sc) for sc in meta["scenarios"]}
    left_out = [sc for sc in SCENARIOS if sc not in ran]
    if left_out:
        page.p(
            f"Not in this grid: {', '.join(left_out)} (of the paper's seven scenarios); "
            "nothing in this report speaks for them."
        )
    summary["scenarios_left_out"] = left_out
    if meta.get("command"):
        page.p("Command:")
        page.pre(meta["command"])
    failed = [c for c in cells if not (records.get(c.id) and records[c.id]["status"] == "ok")]
    page.h(2, "Cells that did not finish")
    if failed:
        rows = []
        for c in failed:
            rec = records.get(c.id)
            status = rec["status"] if rec else "not run"
            err = (rec or {}).get("error", "")
            rows.append([c.id, status, err[:200]])
        page.table(["cell", "status", "reason"], rows)
    else:
        page.p("None: every cell of this grid finished.")
    summary["cells"] = {c.id: (records.get(c.id) or {}).get("status", "not run") for c in cells}

    page.h(2, "How the comparison is made fair")
    page.items(_fairness_items(meta))
    page.table(
        ["algorithm", "config key", "knob", "frontier settings", "main grid", "note"],
        _knob_rows(data),
    )

    frontiers: dict[str, dict] = {}
    timing: dict[str, dict] = {}
    for scenario in data.scenarios:
        ref = data.reference(scenario)
        summaries = {}
        for algo in ALGORITHMS:
            runs = data.runs(scenario, algo)
            if runs:
                summaries[algo] = algo_summary(runs, ref)
        frontiers[scenario] = frontier_points(data, scenario)
        base = summaries.get(REFERENCE_ALGO)
        timing[scenario] = (
            {
                a: {
                    "train": s["train_seconds_per_iteration"] / base["train_seconds_per_iteration"],
                    "test": s["test_seconds_per_step"] / base["test_seconds_per_step"],
                }
                for a, s in summaries.items()
            }
            if base
            else {}
        )
        try:
            cost_names = list(task_api.make(scenario).cost_names)
        except UserError:
            cost_names = []
        words = scenario_words(scenario, summaries, frontiers[scenario], timing[scenario])
        summary["scenarios"][scenario] = {
            "paper_scenario": paper_scenario(scenario),
            "algorithms": summaries,
            "frontier": frontiers[scenario],
            "timing_relative": timing[scenario],
            "reference": None
            if ref is None
            else {k: v for k, v in ref.items() if k not in ("reward_curve", "cost_max_curve")},
            "words": words,
        }
        title = (
            scenario
            if paper_scenario(scenario) == scenario
            else (f"{scenario} (kinematic stand-in for {paper_scenario(scenario)})")
        )
        page.h(2, title)
        page.p(words)
        if summaries:
            page.table(*scenario_table(summaries))
            page.p(
                "`viol. k`: test tasks × seeds whose measured discounted cost exceeds d at step "
                "k; rewards: mean over test tasks, mean ± std over seeds; `reward K / ref.`: "
                "reward at step K ÷ the per-task reference's safe reward (same tasks; – when the "
                "reference is unsafe everywhere or its reward is not positive)."
            )
        if ref is not None:
            page.p(
                f"Per-task reference (`{ref['rule']}`, {ref['iterations']} iterations × "
                f"{ref['episodes']} episodes per test task): mean safe reward "
                f"{_fmt(ref['reward'])}; unsafe on {ref['unsafe_tasks']} and unconverged on "
                f"{ref['unconverged_tasks']} of {len(ref['per_task'])} tasks"
                + (
                    " — where the reference is unsafe or unconverged it is not the optimum, so "
                    "the ratios against it are indicative only."
                    if ref["unsafe_tasks"] or ref["unconverged_tasks"]
                    else "."
                )
            )
        if plots:
            page.figure(
                fig_meta_test(data, scenario, summaries, cost_names, fig_dir), "meta_test", words
            )
            tr = fig_training(data, scenario, fig_dir)
            if tr is not None:
                page.figure(tr, "training", _training_words(data, scenario))
            rules = _rule_rows(data, scenario)
            if rules:
                page.h(3, f"Adaptation rules from one meta-policy: {scenario}")
                page.table(
                    [
                        "rule",
                        "setting",
                        "mean KL / step",
                        "violations k=1..K",
                        "reward k=K",
                        "worst max cost / d",
                        "s / step",
                    ],
                    [
                        [
                            r["rule"],
                            r["setting"],
                            f"{r['mean_kl']:.3g}",
                            str(r["violations_total"]),
                            _fmt(r["reward_K"]),
                            f"{r['worst_cost_over_d']:.2f}",
                            _fmt(r["seconds_per_step"]),
                        ]
                        for r in rules
                    ],
                )
                page.figure(fig_rules(scenario, rules, fig_dir), "rules", _rule_words(rules))
                summary["scenarios"][scenario]["rules"] = rules
            trajs = data.of("trajectories", scenario)
            if trajs:
                res = trajs[0][1]
                shows = "; ".join(
                    f"π_{t['step']}: reward {_fmt(t['reward'])}, cost "
                    + ", ".join(f"{c:.2f}" for c in t["costs"])
                    for t in res["trajectories"]
                )
                page.figure(
                    fig_topdown(scenario, res, fig_dir),
                    "topdown",
                    f"One stochastic episode of each π_k ({shows}; d = {res['thresholds']}). "
                    "Drawn by the report's own top-down plot (walls black, hazards purple, "
                    "buttons orange, the circle dotted), which labels each π_k; "
                    "`safemeta.deploy.render.draw_navigation` draws the same task but labels "
                    "all lines as one set of episodes.",
                )

    page.h(2, "Safety–reward frontier")
    if plots:
        page.figure(fig_frontier(frontiers, fig_dir), "frontier", _frontier_words(summary))
    page.h(2, "Computation")
    if plots:
        page.figure(fig_timing(timing, fig_dir), "timing", _timing_words(timing))
    page.table(
        ["scenario"] + [f"{a} train / test" for a in ALGORITHMS],
        [
            [s]
            + [f"×{t[a]['train']:.2f} / ×{t[a]['test']:.2f}" if a in t else "–" for a in ALGORITHMS]
            for s, t in timing.items()
        ],
    )
    delta_rows = _delta_rows(data)
    page.h(2, "δ ablation")
    if delta_rows:
        page.figure(
            fig_sweep(delta_rows, "delta", "δ / d", "delta", fig_dir) if plots else None,
            "delta",
            _sweep_words(delta_rows, "delta"),
        )
        summary["delta"] = delta_rows
    else:
        page.p("Not run in this grid.")
    lam_rows = _lambda_rows(data)
    page.h(2, "λ / KL sensitivity")
    if lam_rows:
        page.figure(
            fig_sweep(lam_rows, "setting", "dual rule setting", "lambda", fig_dir)
            if plots
            else None,
            "lambda",
            _sweep_words(lam_rows, "setting"),
        )
        summary["lambda"] = lam_rows
    else:
        page.p("Not run in this grid.")

    page.h(2, "Tabular verification (exact)")
    tab = data.of("tabular")
    if tab:
        page.pre(tab[0][1]["table"])
        summary["tabular"] = {k: v for k, v in tab[0][1].items() if k != "table"}
    else:
        page.p("Not available in this grid (see the cells that did not finish).")
    page.h(2, "verify-sampled (sample-based rules where the truth is known)")
    vs = data.of("verify-sampled")
    if vs:
        res = vs[0][1]
        rows = []
        for name, r in res.get("rules", {}).items():
            for i, e in enumerate(r.get("episodes", [])):
                rows.append(
                    [name, e]
                    + [
                        _fmt(r[k][i]) if k in r and i < len(r[k]) else "–"
                        for k in (
                            "accepted_unsafe_fraction",
                            "anytime_unsafe_fraction",
                            "mean_true_improvement",
                            "mean_kl",
                        )
                    ]
                )
        page.table(
            [
                "rule",
                "episodes",
                "accepted unsafe",
                "anytime unsafe",
                "true improvement",
                "mean KL",
            ],
            rows,
        )
        summary["verify_sampled"] = res
    else:
        rec = next((records.get(c.id) for c in cells if c.kind == "verify-sampled"), None)
        why = (rec or {}).get("error", "not in this grid")
        page.p(f"Not available: {why}")
    page.h(2, "Meta-gradient bias (exact tabular, eq. 6 vs finite differences)")
    bias = data.of("bias")
    if bias:
        t = bias[0][1]["table"]
        page.table(
            [
                "λ = λ_c",
                "instances",
                "constraint active",
                "rel. error median",
                "rel. error max",
                "cosine median",
                "cosine min",
            ],
            [
                [
                    f"{r['kl_coef']:g}",
                    r["instances"],
                    f"{r['constraint_active_fraction']:.0%}",
                    _fmt(r["relative_error_median"]),
                    _fmt(r["relative_error_max"]),
                    _fmt(r["cosine_median"]),
                    _fmt(r["cosine_min"]),
                ]
                for r in t
            ],
        )
        summary["meta_gradient_bias"] = t
    else:
        page.p("Not available in this grid.")

    md = "\n".join(page.md)
    body = "\n".join(page.html)
    doc = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        "<title>safemeta reproduce</title>"
        f"<style>{_CSS}</style></head><body>\n{body}\n"
        '<p id="image-check" data-loaded="" data-total="" data-broken="">figures not checked</p>'
        f"{_IMAGE_CHECK}</body></html>\n"
    )
    atomic_write_text(out_dir / "report.md", md)
    atomic_write_text(out_dir / "index.html", doc)
    atomic_write_json(out_dir / "summary.json", summary)
    return out_dir / "index.html"


def _training_words(data: Data, scenario: str) -> str:
    parts = []
    for algo in ALGORITHMS:
        runs = [r for r in data.runs(scenario, algo) if r.get("curve", {}).get("iteration")]
        if not runs:
            continue
        first = np.mean([r["curve"]["meta_reward_mean"][0] for r in runs])
        last = np.mean([r["curve"]["meta_reward_mean"][-1] for r in runs])
        parts.append(f"{algo} {_fmt(first)} → {_fmt(last)}")
    return "Meta-policy reward on the training tasks, first → last iteration: " + "; ".join(parts)


def _rule_rows(data: Data, scenario: str) -> list[dict]:
    rows = []
    for c, r in data.of("rules", scenario):
        rew = [s["reward_mean"] for s in r["steps"]]
        d = np.asarray(r["thresholds"])
        cm = np.asarray([s["cost_max"] for s in r["steps"]])
        key, _ = RULE_KL_SETTINGS.get(c.spec["rule"], ("", ()))
        rows.append(
            {
                "rule": c.spec["rule"],
                "setting": ", ".join(f"{k}={v:g}" for k, v in c.spec["options"].items()),
                "mean_kl": r["mean_kl"],
                "violations_total": int(sum(s["violations"] for s in r["steps"][1:])),
                "violations_per_step": [s["violations"] for s in r["steps"]],
                "reward_K": rew[-1],
                "reward_0": rew[0],
                "worst_cost_over_d": float((cm / d).max()),
                "seconds_per_step": r["test_seconds_per_step"],
                "via_learner": r.get("via_learner"),
            }
        )
    return rows


def _rule_words(rows: list[dict]) -> str:
    clean = sorted({r["rule"] for r in rows if r["violations_total"] == 0})
    dirty = sorted({r["rule"] for r in rows if r["violations_total"] > 0})
    best = max(rows, key=lambda r: r["reward_K"])
    out = [
        f"No violation at steps 1..K: {', '.join(clean) or 'none'}; violated: "
        f"{', '.join(dirty) or 'none'}.",
        f"Highest reward at K: {best['rule']} ({best['setting']}, {_fmt(best['reward_K'])}, "
        f"mean KL {best['mean_kl']:.2g}).",
    ]
    return " ".join(out)


def _sweep_point(results: list[dict]) -> dict[str, float]:
    rk = _arr(results, "reward_mean")[:, -1]
    kl = _arr(results, "kl")[:, 1:]
    per_seed_worst = [worst_cost_ratio([r]) for r in results]
    return {
        "reward_K": float(rk.mean()),
        "reward_K_std": float(rk.std()),
        "worst_cost_over_d": float(np.mean(per_seed_worst)),
        "worst_cost_over_d_std": float(np.std(per_seed_worst)),
        "kl_mean": float(kl.mean()) if kl.size else 0.0,
        "violations_total": int(_arr(results, "violations").sum()),
        "seeds": len(results),
    }


def _delta_rows(data: Data) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for scenario in data.scenarios:
        cells = data.of("delta", scenario)
        if not cells:
            continue
        rows = []
        base = data.runs(scenario, REFERENCE_ALGO)
        if base:
            rows.append({"delta": 0.0, **_sweep_point(base)})
        for frac in DELTA_FRACTIONS:
            res = [r for c, r in cells if c.spec["delta_fraction"] == frac]
            if res:
                rows.append({"delta": frac, **_sweep_point(res)})
        out[scenario] = rows
    return out


def _lambda_rows(data: Data) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for scenario in data.scenarios:
        cells = data.of("lambda", scenario)
        if cells:
            out[scenario] = [{"setting": c.spec["label"], **_sweep_point([r])} for c, r in cells]
    return out


def _sweep_words(rows: dict[str, list[dict]], key: str) -> str:
    parts = []
    for s, pts in rows.items():
        desc = ", ".join(
            f"{p[key]:g}: reward {_fmt(p['reward_K'])}, worst {p['worst_cost_over_d']:.2f}·d, "
            f"KL {p['kl_mean']:.2g}"
            if isinstance(p[key], float)
            else f"{p[key]}: reward {_fmt(p['reward_K'])}, worst {p['worst_cost_over_d']:.2f}·d, "
            f"KL {p['kl_mean']:.2g}"
            for p in pts
        )
        parts.append(f"{s}: {desc}")
    return "; ".join(parts) + "."


def _frontier_sentence(words: str) -> str:
    """The "Frontier: ..." sentence of a scenario's words (it ends at the first ". " that
    starts the next sentence, or at the end; numbers like 1.38 contain dots, not ". ")."""
    rest = words.split("Frontier: ", 1)[1]
    end = rest.find(". ")
    return rest if end < 0 else rest[: end + 1]


def _frontier_words(summary) -> str:
    return (
        " ".join(
            f"{s}: {_frontier_sentence(v['words'])}"
            for s, v in summary["scenarios"].items()
            if "Frontier: " in v["words"]
        )
        or "No frontier points."
    )


def _timing_words(timing) -> str:
    parts = []
    for s, t in timing.items():
        if t:
            parts.append(
                f"{s}: "
                + ", ".join(
                    f"{a} ×{v['train']:.2f} train, ×{v['test']:.2f} test"
                    for a, v in t.items()
                    if a != REFERENCE_ALGO
                )
            )
    return (
        (
            "Relative to "
            + REFERENCE_ALGO
            + " (measured in the same grid run, same machine): "
            + "; ".join(parts)
            + "."
        )
        if parts
        else "No timings."
    )
