"""The words of the reproduction report: what each figure shows, computed from the numbers."""

from __future__ import annotations

import math

import numpy as np

from safemeta.experiments.reproduce.plan import (
    DELTA_FRACTIONS,
    KNOBS,
    REFERENCE_ALGO,
    RULE_KL_SETTINGS,
)
from safemeta.experiments.reproduce.summary import (
    Data,
    _arr,
    choose_setting,
    frontier_x,
    pareto_front,
    per_seed_worst,
    seed_interval,
    worst_cost_ratio,
)


# --- words ------------------------------------------------------------------------------------
def _fmt(x, nd=3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{nd}g}" if abs(x) < 1e4 else f"{x:.3e}"


def _violation_cells(s: dict) -> list[str]:
    """Per step: violating task-steps (interval above d) and, where the records have verdicts,
    the undecided ones, out of tasks × seeds; else the count of measured means above d."""
    n = s["violation_checks_per_step"]
    verdicts = s.get("verdicts_per_step")
    if not verdicts:
        return [f"{v}/{n} (means)" for v in s["violations_per_step"]]
    return [f"{v['violating']}/{n} (+{v['undecided']} undec.)" for v in verdicts]


def _seed_interval_text(iv: dict | None, digits: int = 3) -> str:
    if not iv or iv.get("lower") is None:
        return " (1 seed)"
    return f" [{_fmt(iv['lower'], digits)}, {_fmt(iv['upper'], digits)}]"


def _interval_cell(s: dict, mean: float, k: int) -> str:
    ivs = s.get("reward_intervals")
    if not ivs:  # records of an older summary: ± the std over seeds
        return f"{_fmt(mean)} ± {_fmt(s['reward_std'][k], 2)}"
    return _fmt(mean) + _seed_interval_text(ivs[k])


def _worst_cell(s: dict) -> str:
    iv = s.get("worst_cost_over_d_interval")
    return f"{s['worst_cost_over_d']:.2f}" + (_seed_interval_text(iv, 2) if iv else "")


def scenario_words(scenario: str, summaries: dict[str, dict], frontier, timing) -> str:
    """The closing sentences for one scenario, from the numbers."""
    if not summaries:
        return "No algorithm finished on this scenario."
    safe = {a: s for a, s in summaries.items() if not violating_steps(s)}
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
            f"Highest reward at step K among the algorithms with no violating task-step at any "
            f"step: **{best}** ({_setting_words(s)}{_fmt(s['reward_mean'][-1])}{gap}"
            f"{_undecided_words(s)})."
        )
    else:
        words.append("Every algorithm violated a threshold at some step.")
    bad = [
        f"{a} (steps {', '.join(map(str, violating_steps(s)))}; worst max cost "
        f"{s['worst_cost_over_d']:.2f}·d{_interval_words(s.get('worst_cost_over_d_interval'))})"
        for a, s in summaries.items()
        if violating_steps(s)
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
        words.append(frontier_sentence(frontier))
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


def _front_of(pts: list[dict]) -> list[dict]:
    if all("on_front" in p for p in pts):
        return sorted(
            (p for p in pts if p["on_front"]), key=lambda p: (frontier_x(p), -p["reward_K"])
        )
    return pareto_front(pts, "worst_cost_over_d_upper", "reward_K")


def _point_name(algo: str, p: dict) -> str:
    return p.get("setting") or f"{KNOBS[algo].short}={p['knob']:g}"


def frontier_sentence(frontier: dict[str, list[dict]]) -> str:
    """The "Frontier: ..." sentence: per learner its Pareto front (reward at K against the
    upper end of the worst cost's interval over seeds, lower-left to upper-right), its best
    setting within d (or that none is), and which learners' settings make the joint front."""
    parts = []
    for algo, pts in frontier.items():
        front = _front_of(pts)
        text = " → ".join(
            f"{_point_name(algo, p)} ({frontier_x(p):.2f}·d, {_fmt(p['reward_K'])})" for p in front
        )
        best, why = choose_setting(pts, "best-within-d")
        if why == "best within d":
            tail = f"best within d {_point_name(algo, best)} (reward {_fmt(best['reward_K'])})"
        else:
            tail = f"never within d (least: {frontier_x(best):.2f}·d at {_point_name(algo, best)})"
        parts.append(f"{algo} front {text or '–'} ({len(front)} of {len(pts)} settings), {tail}")
    tagged = [{**p, "algo": a} for a, pts in frontier.items() for p in pts]
    joint = pareto_front(tagged, "worst_cost_over_d_upper", "reward_K")
    within = [p for p in joint if frontier_x(p) <= 1.0]
    joint_text = ", ".join(f"{p['algo']} {_point_name(p['algo'], p)}" for p in joint)
    if within:
        best_all = max(within, key=lambda p: p["reward_K"])
        top = f"; highest reward within d over all learners: {best_all['algo']}"
    else:
        top = "; no setting of any learner within d"
    return "Frontier: " + "; ".join(parts) + f"; joint front: {joint_text}{top}."


def _setting_words(s: dict) -> str:
    """``at margin=0: `` where the main table names the learner's setting (issue 23)."""
    return f"at {s['setting']}: " if s.get("setting") else ""


def violating_steps(s: dict) -> list[int]:
    """Steps k with a violating task-step: its cost interval above d where the records have
    verdicts, else (older records) a measured mean above d."""
    verdicts = s.get("verdicts_per_step")
    if verdicts:
        return [k for k, v in enumerate(verdicts) if v["violating"] > 0]
    return list(s["steps_with_violation"])


def _undecided_words(s: dict) -> str:
    verdicts = s.get("verdicts_per_step")
    if not verdicts:
        return "; no intervals in the records: measured means"
    und = sum(v["undecided"] for v in verdicts)
    return f"; {und} task-steps undecided" if und else "; every task-step decided"


def _interval_words(iv: dict | None) -> str:
    if not iv or iv.get("lower") is None:
        return ", 1 seed"
    return f", 95% interval over {iv['seeds']} seeds [{iv['lower']:.2f}, {iv['upper']:.2f}]"


def _training_words(data: Data, scenario: str) -> str:
    parts = []
    for algo in data.algorithms:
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
    worst = per_seed_worst(results)
    return {
        "reward_K": float(rk.mean()),
        "reward_K_std": float(rk.std()),
        "reward_K_interval": seed_interval(rk),
        "worst_cost_over_d": worst_cost_ratio(results),
        "worst_cost_over_d_std": float(np.std(worst)),
        "worst_cost_over_d_interval": seed_interval(worst),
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
