"""The report of ``safemeta reproduce``: ``index.html`` (static, opens from disk), ``report.md``,
PNG figures under ``figures/`` and ``summary.json`` (every number the pages show).

Built only from the cell records (``OUT/cells/*.json``), so it can be rebuilt at any time and a
partial grid gives a partial report that lists what did not finish. Every figure has, next to
it, what the paper claims and what this run shows, in words computed from the numbers.
"""

from __future__ import annotations

import html
import shutil
from pathlib import Path
from typing import Any

from safemeta._io import atomic_write_json, atomic_write_text
from safemeta.errors import UserError
from safemeta.experiments.reproduce.figures import (  # noqa: F401 - the former names
    _COLORS,
    _band,
    _plt,
    _save,
    data_thresholds,
    fig_frontier,
    fig_meta_test,
    fig_rules,
    fig_sweep,
    fig_timing,
    fig_topdown,
    fig_training,
    frontier_points,
)
from safemeta.experiments.reproduce.plan import (
    BUDGETS,
    KNOBS,
    LEARNER_KNOBS,
    MAIN_TABLE_RULE,
    NOT_BINDING,
    REFERENCE_ALGO,
    SCENARIOS,
    THRESHOLD_SOURCES,
    THRESHOLDS,
    knob_key,
    paper_scenario,
)
from safemeta.experiments.reproduce.provenance import (
    cell_provenance,
    provenance_words,
    write_raw,
)
from safemeta.experiments.reproduce.summary import (  # noqa: F401 - the former names
    PAPER,
    Data,
    _arr,
    algo_summary,
    choose_setting,
    worst_cost_ratio,
)
from safemeta.experiments.reproduce.words import (  # noqa: F401 - the former names
    _delta_rows,
    _fmt,
    _frontier_sentence,
    _frontier_words,
    _interval_cell,
    _lambda_rows,
    _rule_rows,
    _rule_words,
    _sweep_point,
    _sweep_words,
    _timing_words,
    _training_words,
    _violation_cells,
    _worst_cell,
    scenario_words,
)


# --- tables -----------------------------------------------------------------------------------
def scenario_table(summaries: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    first = next(iter(summaries.values()))
    K = len(first["reward_mean"]) - 1
    # the setting column where the summaries name one (main_summaries: the main-table rule)
    with_setting = any("setting" in s for s in summaries.values())
    head = ["algorithm"] + (["setting"] if with_setting else []) + ["seeds"]
    head += [f"viol. k={k}" for k in range(K + 1)]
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
        ratio = s.get("optimality_ratio")
        tr, te = s["train_seconds_per_iteration"], s["test_seconds_per_step"]
        rel_tr = f" (×{tr / base['train_seconds_per_iteration']:.2f})" if base else ""
        rel_te = f" (×{te / base['test_seconds_per_step']:.2f})" if base else ""
        rows.append(
            [algo]
            + ([_setting_cell(s)] if with_setting else [])
            + [str(s["seeds"])]
            + _violation_cells(s)
            + [
                _interval_cell(s, s["reward_mean"][0], 0),
                _interval_cell(s, s["reward_mean"][-1], -1),
                _worst_cell(s),
                "–" if ratio is None else f"{ratio:.2f}",
                f"{_fmt(tr)}{rel_tr}",
                f"{_fmt(te)}{rel_te}",
            ]
        )
    return head, rows


def _setting_cell(s: dict) -> str:
    if "setting" not in s:
        return "–"
    why = s.get("setting_rule", "")
    return s["setting"] + (f" ({why})" if why and why != "best within d" else "")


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
        "Safety–reward frontier: each algorithm at ≥ 3 settings of each of its own safety "
        "knobs, one knob at a time, the others at their defaults (table below): the meta-policy "
        "margin `meta.meta_cost_margin` for safe-meta-dual and meta-cpo (the learners that read "
        "it), threshold tightening for meta-crpo (no margin) and meta-cpo, the penalty κ for "
        "maml; the main grid's cell (every knob at its default) has every seed, the other "
        f"settings {b['frontier_seeds']} seed(s); on the scenarios whose constraint binds "
        f"({', '.join(b.get('frontier_scenarios') or ['all'])}).",
        main_table_rule_words(),
        "Threshold tightening: a baseline told (1 − m)·d is still measured against the real d.",
        "MAML in the main grid is the paper's MAML with penalty at κ = 1 (the unit-weight "
        "Lagrangian r − Σ c, not tuned on the test tasks); κ = 0 (reward only) is a frontier "
        "point.",
        "Meta-CPO's paper constrains the mean cost over tasks; here its meta-step constrains the "
        "mean (as its paper) but every algorithm is judged per task (a violation is any test task "
        "above d), which is the method's guarantee.",
        "Meta-CRPO's within-task solver is truncated at the same two batches per task and "
        "iteration as the others (its paper runs CRPO to convergence); MAML's inner step is the "
        "policy gradient on Â − κ Σ Â_c (κ its penalty knob).",
        "Near-optimality: per scenario, a single-task constrained optimiser (`"
        + "cpo` from a fresh policy) trained on each test task; per task the best iterate with "
        "measured cost ≤ d, re-measured on fresh episodes; `unsafe`/`unconverged` flagged.",
        "Rule comparison from one meta-policy (the scenario's safe-meta-dual seed-0 run): every "
        "rule at two settings of its own KL knob, plotted against the measured per-step KL.",
    ]
    return items


def main_table_rule_words(rule: str | None = None) -> str:
    """The main table's rule (default: :data:`~.plan.MAIN_TABLE_RULE`), in words."""
    rule = MAIN_TABLE_RULE if rule is None else rule
    if rule == "default":
        return (
            "Main table rule: every learner at its default setting (the main grid's cell), the "
            "same rule for every learner."
        )
    return (
        "Main table rule: every learner at its **best setting within d**: among its finished "
        "settings (every knob's, table below), the one with the highest mean reward at step K "
        "whose worst cost (per seed the max over test tasks, steps and constraints ÷ d; the "
        "upper end of its 95% interval over seeds) is at most 1; where no setting is within d, "
        "the one with the lowest such upper end, marked `none within d`. The same rule for "
        "every learner; the setting is chosen on the test tasks it is reported on, which "
        "favours every learner alike (a selection, not a held-out estimate)."
    )


def _knob_rows(data: Data) -> list[list[str]]:
    """One row per (learner, knob) of the grid: its config key, settings and default."""
    rows = []
    seen = set()
    for c in data.cells:
        if c.kind in ("grid", "frontier") and c.spec["algo"] not in seen:
            algo = c.spec["algo"]
            seen.add(algo)
            for knob in LEARNER_KNOBS.get(algo, ()):
                key, _, fallback = knob_key(algo, knob)
                note = f"fallback: {knob.key} does not exist here" if fallback else ""
                if knob is not KNOBS[algo]:
                    note = (note + "; " if note else "") + "default: the library's"
                rows.append(
                    [
                        algo,
                        key,
                        knob.label,
                        ", ".join(f"{v:g}" for v in knob.values),
                        f"{knob.default:g}",
                        note,
                    ]
                )
    return rows


def threshold_rows(scenarios, budget) -> list[list[str]]:
    """Per scenario of the grid: d and where it comes from (plan.THRESHOLD_SOURCES)."""
    from safemeta.experiments.reproduce.plan import nominal_thresholds

    rows = []
    for sc in scenarios:
        d = nominal_thresholds(sc, budget)
        own = " (the reproduction's own: task_overrides.thresholds)" if sc in THRESHOLDS else ""
        source = THRESHOLD_SOURCES.get(paper_scenario(sc), "the family's built-in d")
        if paper_scenario(sc) != sc:
            source = f"the stand-in's built-in d (for {paper_scenario(sc)}: {source})"
        rows.append([sc, ("–" if d is None else ", ".join(f"{x:g}" for x in d)) + own, source])
    return rows


def main_summaries(data: Data, scenario: str, frontier: dict[str, list[dict]], ref):
    """Per learner the summary the main table shows (:data:`~.plan.MAIN_TABLE_RULE`), with
    ``setting`` (its name), ``setting_rule`` (why: best within d, none within d, default) and
    ``settings_considered``."""
    out = {}
    for algo in data.algorithms:
        pts = frontier.get(algo, [])
        point, why = choose_setting(pts, MAIN_TABLE_RULE)
        if point is None:
            continue
        results = data.setting_results(scenario, algo).get((point["knob_name"], point["knob"]))
        if not results:
            continue
        out[algo] = {
            **algo_summary(results, ref),
            "setting": point["setting"],
            "setting_rule": why,
            "settings_considered": len(pts),
        }
    return out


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
    raw = write_raw(records, out_dir)
    provenance = cell_provenance(records)
    summary["provenance"] = provenance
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
    page.p(provenance_words(provenance, raw.relative_to(out_dir)))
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
    page.p("Where every scenario's threshold d comes from:")
    th_rows = threshold_rows(data.scenarios, BUDGETS.get(meta["budget"], BUDGETS["small"]))
    page.table(["scenario", "d", "source"], th_rows)
    summary["thresholds"] = {r[0]: {"d": r[1], "source": r[2]} for r in th_rows}
    if NOT_BINDING:
        page.p(
            f"Constraints that do not bind: {', '.join(NOT_BINDING)} (the built-in d is not "
            "reached by any policy measured); the frontier leaves them out and their tables "
            "test nothing."
        )

    frontiers: dict[str, dict] = {}
    timing: dict[str, dict] = {}
    for scenario in data.scenarios:
        ref = data.reference(scenario)
        # timings: every learner at its defaults (the main grid's cells, all seeds)
        defaults = {}
        for algo in data.algorithms:
            runs = data.runs(scenario, algo)
            if runs:
                defaults[algo] = algo_summary(runs, ref)
        frontiers[scenario] = frontier_points(data, scenario)
        # the main table: every learner at the setting MAIN_TABLE_RULE picks
        summaries = main_summaries(data, scenario, frontiers[scenario], ref)
        base = defaults.get(REFERENCE_ALGO)
        timing[scenario] = (
            {
                a: {
                    "train": s["train_seconds_per_iteration"] / base["train_seconds_per_iteration"],
                    "test": s["test_seconds_per_step"] / base["test_seconds_per_step"],
                }
                for a, s in defaults.items()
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
            "main_table_rule": MAIN_TABLE_RULE,
            "defaults": defaults,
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
                "`setting`: the learner's setting by the main table rule (above; `none within "
                "d`: no setting within d, its least costly shown); "
                "`viol. k`: task-steps (test tasks × seeds) at step k whose 95% cost interval "
                "lies above d, with the undecided ones (interval containing d) in parentheses "
                "(`(means)`: records without intervals, counting measured means above d); "
                "rewards: mean over test tasks, then mean over seeds with a 95% Student-t "
                "interval over seeds (approximate); `worst max cost / d`: per seed the max over "
                "steps and constraints of the max cost over tasks ÷ d, then its mean and 95% t "
                "interval over seeds (the one definition used by every table and figure); "
                "`reward K / ref.`: "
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
        ["scenario"] + [f"{a} train / test" for a in data.algorithms],
        [
            [s]
            + [
                f"×{t[a]['train']:.2f} / ×{t[a]['test']:.2f}" if a in t else "–"
                for a in data.algorithms
            ]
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
