"""``safemeta compare --rules``: adaptation rules side by side from one trained meta-policy.

**Adaptation rules** (:func:`compare_rules`, ``safemeta compare --rules dual,cpo,... --from-run
RUN``): from one trained meta-policy, every rule adapts on the same held-out test tasks through the
shared evaluator (same test tasks, same sampler seed, so π_0's measurement and first batch are
identical for every rule), and the per-step violations are reported (``rules.json``,
``rules_report.md``, ``reward.png``/``cost.png`` in ``DIR``, default ``RUN/rule-comparison``). The
rule of the run's own algorithm is run through the learner itself (e.g. ``dual`` with the
calibrated margin of a ``safe-meta-dual`` run); every other rule with its default config, or the
``rules: {NAME: {...}}`` section of ``--config``. Each finished rule is saved at once and skipped
when the command is re-run with the same settings.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from safemeta._io import atomic_write_json, atomic_write_text
from safemeta.config import from_dict, load_yaml, merge, to_dict
from safemeta.errors import ConfigError, UserError
from safemeta.experiments.runs.compare import _read_json
from safemeta.experiments.runs.report import figure_lines

# --- the adaptation-rule experiment ------------------------------------------------------------


class RuleAdapter:
    """A trained meta-policy with another adaptation rule: what the shared evaluator needs.

    ``adapt(policies, datas, state)`` runs ``rule`` on each task with the family's thresholds
    (δ = 0, no margin), threading each task's rule state (PPO-Lagrangian's and FOCOPS'
    multipliers) through the steps.
    """

    def __init__(self, policy, rule: str, config: dict | None, thresholds):
        from safemeta.adaptation.base import ConstraintSpec, get_rule

        self.name = rule
        self.policy = policy
        self.rule, cls = get_rule(rule)
        self.config = from_dict(cls, config or {}, prefix=f"rules.{rule}.") if cls else config
        self.constraints = ConstraintSpec.make(thresholds)

    def adapt(self, policies, datas, state=None):
        from safemeta.adaptation.base import adapt_tasks  # batched when the rule allows

        return adapt_tasks(
            self.name, policies, datas, self.constraints, self.config, state, rule=self.rule
        )


def rule_meta_test(
    run_dir: str | Path,
    rule: str,
    options: dict | None = None,
    *,
    steps: int | None = None,
    num_tasks: int | None = None,
    through_learner: bool | None = None,
    wrap=None,
) -> dict[str, Any]:
    """Adapt the meta-policy of ``run_dir`` with ``rule`` on the run's test tasks.

    The shared evaluator (:func:`safemeta.meta.evaluator.meta_test`) with the run's test settings
    (test tasks, sampler seed, exploration and evaluation episodes), so every rule sees the same
    tasks and the same first batch. ``through_learner``: adapt through a freshly loaded learner
    (its calibration state, margin and allowance; ``options`` then override its rule config);
    ``None`` (the default of ``safemeta compare --rules``) means "when ``rule`` is the run's own
    rule and no ``options`` are given". Any other rule runs as a :class:`RuleAdapter` with the
    family's thresholds. ``wrap(adapter) -> adapter`` may wrap what the evaluator adapts with
    (e.g. to record the policies π_k). Returns ``meta_test``'s dict plus ``algo`` (the rule),
    ``via_learner`` and ``options``.
    """
    from safemeta.experiments.runs.checkpoints import load_run
    from safemeta.meta.evaluator import Decision, meta_test
    from safemeta.seeding import int_seed

    config, family, learner = load_run(run_dir)
    tc = config.test
    own_rule = rule == getattr(learner, "rule_name", None)
    if through_learner is None:
        through_learner = own_rule and not options
    if through_learner:
        if not own_rule:
            raise UserError(
                f"rule '{rule}' is not the rule of the run's algorithm {config.algo} "
                f"({getattr(learner, 'rule_name', None)}); it cannot run through the learner"
            )
        adapter = learner
        if options:
            from safemeta.adaptation.base import get_rule

            _, cls = get_rule(rule)
            merged = merge(to_dict(learner.adaptation), dict(options))
            learner.adaptation = from_dict(cls, merged, prefix=f"rules.{rule}.")
    else:
        adapter = RuleAdapter(learner.policy, rule, options, family.thresholds)
    if wrap is not None:
        adapter = wrap(adapter)
    tasks = family.sample("test", tc.num_tasks if num_tasks is None else num_tasks, tc.seed)
    result = meta_test(
        adapter,
        family,
        tasks,
        steps=tc.steps if steps is None else int(steps),
        explore_episodes=tc.explore_episodes,
        eval_episodes=tc.eval_episodes,
        seed=int_seed(tc.seed, "meta-test-sampler"),
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
        decision=Decision(
            decide=tc.decide, max_episodes=tc.max_eval_episodes, confidence=tc.eval_confidence
        ),
    )
    result["algo"] = rule
    result["via_learner"] = bool(through_learner)
    result["options"] = dict(options or {})
    return result


def compare_rules(
    run_dir: str | Path,
    rules: list[str],
    *,
    out: str | Path | None = None,
    steps: int | None = None,
    config_file: str | None = None,
    log=None,
) -> dict[str, Any]:
    """Every rule in ``rules`` from the meta-policy of ``run_dir`` on the same test tasks."""
    from safemeta.adaptation.base import rules as known_rules
    from safemeta.experiments.runs.checkpoints import load_run

    if log is None:

        def log(msg):
            print(msg, file=sys.stderr, flush=True)

    if not rules:
        raise UserError("--rules is empty; name at least one rule, e.g. dual,cpo")
    unknown = [r for r in rules if r not in known_rules()]
    if unknown:
        raise UserError(
            f"unknown rule(s) {', '.join(unknown)} in --rules; choose from "
            f"{', '.join(known_rules())}"
        )
    run_dir = Path(run_dir)
    data = load_yaml(config_file) if config_file else {}
    rule_cfgs = data.get("rules") or {}
    if not isinstance(rule_cfgs, dict):
        raise ConfigError("config key 'rules' must map rule names to their options")
    config, family, learner = load_run(run_dir)
    tc = config.test
    steps = tc.steps if steps is None else int(steps)
    out = Path(out) if out is not None else run_dir / "rule-comparison"
    (out / "rules").mkdir(parents=True, exist_ok=True)
    settings = {
        "run": str(run_dir),
        "steps": steps,
        "num_tasks": tc.num_tasks,
        "seed": tc.seed,
        "explore_episodes": tc.explore_episodes,
        "eval_episodes": tc.eval_episodes,
    }
    results: dict[str, dict] = {}
    for rule in rules:
        path = out / "rules" / f"{rule}.json"
        if path.is_file():
            old = _read_json(path)
            if old.get("settings") == {**settings, "options": rule_cfgs.get(rule) or {}}:
                log(f"skip    rule {rule}: finished")
                results[rule] = old
                continue
        log(f"adapt   rule {rule}")
        result = rule_meta_test(run_dir, rule, rule_cfgs.get(rule), steps=steps)
        result["settings"] = {**settings, "options": rule_cfgs.get(rule) or {}}
        atomic_write_json(path, result)
        results[rule] = result
    thresholds = [float(x) for x in np.asarray(family.thresholds, dtype=np.float64)]
    table = format_rules_table(results, thresholds)
    figures: list[Path] = []
    try:
        from safemeta.experiments.runs.report import plot_meta_test

        figures = plot_meta_test({r: [res] for r, res in results.items()}, out, family.cost_names)
    except UserError as exc:
        log(f"(no plots: {exc})")
    summary = {
        "run": str(run_dir),
        "algo": config.algo,
        "tasks": config.tasks,
        "rules": list(rules),
        "thresholds": thresholds,
        "settings": settings,
        "per_rule": {
            r: {
                "violations": [s["violations"] for s in res["steps"]],
                "reward_mean": [s["reward_mean"] for s in res["steps"]],
                "cost_max": [s["cost_max"] for s in res["steps"]],
                "kl": [s["kl"] for s in res["steps"]],
                "adaptation_seconds_per_step": res["adaptation_seconds"] / max(steps, 1),
            }
            for r, res in results.items()
        },
    }
    atomic_write_json(out / "rules.json", summary)
    lines = [
        f"# Adaptation rules from the meta-policy of `{run_dir}` ({config.algo} on "
        f"`{config.tasks}`)",
        "",
        f"{tc.num_tasks} held-out test tasks (the same for every rule), {steps} adaptation "
        f"steps from {tc.explore_episodes} episodes each; every π_k measured on "
        f"{tc.eval_episodes} episodes of the stochastic policy. Thresholds d = {thresholds}.",
        "",
        table,
        "",
        "`violations at k`: test tasks whose measured discounted cost exceeds d at step k "
        "(k = 0 is the meta-policy itself, identical for every rule).",
        "",
    ]
    atomic_write_text(out / "rules_report.md", "\n".join(lines + figure_lines(figures)))
    summary["table"] = table
    return summary


def format_rules_table(results: dict[str, dict], thresholds) -> str:
    """Per rule: violations at every step, reward at k = 0 and K, worst max cost / d."""
    first = next(iter(results.values()))
    K = len(first["steps"]) - 1
    n = len(first["tasks"])
    d = np.asarray(thresholds, dtype=np.float64)
    head = "| rule | " + " | ".join(f"violations at k={k}" for k in range(K + 1))
    head += " | reward k=0 | reward k=K | worst max cost / d | s/step |"
    lines = [head, "|" + "---|" * (K + 6)]
    for rule, res in results.items():
        st = res["steps"]
        viol = " | ".join(f"{s['violations']}/{n}" for s in st)
        worst = np.max(np.asarray([s["cost_max"] for s in st]), axis=0)
        w = ", ".join(f"{c:.2f}/{t:g}" for c, t in zip(worst, d))
        lines.append(
            f"| {rule} | {viol} | {st[0]['reward_mean']:.3f} | {st[-1]['reward_mean']:.3f} | "
            f"{w} | {res['adaptation_seconds'] / max(K, 1):.3f} |"
        )
    return "\n".join(lines)


__all__ = ["RuleAdapter", "compare_rules", "format_rules_table", "rule_meta_test"]
