"""verify-sampled's rule labels: ``rule[/setting][@tag]``, their settings and options.

A label names a registered rule and, after ``/``, one of its :data:`SETTINGS` (config
overrides); ``--set LABEL.KEY=VALUE`` items add options (:func:`parse_sets`); :func:`rule_config`
turns a label into the rule function and its validated config.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from safemeta.errors import UserError


def _high_confidence(cost_test: str, bound: str, **more: Any) -> dict[str, Any]:
    """The overrides of a ``dual`` setting with the high-confidence certificate's test and bound."""
    return {
        "certification": "high-confidence",
        "high_confidence": {"cost_test": cost_test, "bound": bound, **more},
    }


#: Settings of a rule that a label ``rule/setting`` names (config overrides).
SETTINGS: dict[str, dict[str, dict[str, Any]]] = {
    "dual": {
        "high-confidence": {"certification": "high-confidence"},
        # the approximate surrogate test, as before the importance test became the default:
        # with λ = 1 advantages, and with a valid bound on J_c(π_k) only
        "high-confidence-lambda1": _high_confidence(
            "surrogate-approx", "student-t-approx", certificate_lambda=1.0
        ),
        "high-confidence-bernstein": _high_confidence("surrogate-approx", "bernstein"),
        "high-confidence-betting": _high_confidence("surrogate-approx", "betting"),
        "high-confidence-t-approx": _high_confidence("surrogate-approx", "student-t-approx"),
        "high-confidence-importance": _high_confidence("importance", "betting"),
        "high-confidence-importance-bernstein": _high_confidence("importance", "bernstein"),
        "plug-in": {"certification": "plug-in"},
        "plug-in-ucb": {"certification": "plug-in", "plug_in": {"cost_estimate": "ucb"}},
    },
}


DEFAULT_RULES = (
    "dual/high-confidence",
    "dual/plug-in",
    "cpo",
    "crpo",
    "ppo-lagrangian",
    "focops",
)


def parse_rule_label(label: str) -> tuple[str, dict[str, Any]]:
    """``rule[/setting][@tag]`` → (rule name, config overrides of the setting)."""
    from safemeta.adaptation.base import rules

    base = label.split("@", 1)[0]
    name, _, setting = base.partition("/")
    if name not in rules():
        raise UserError(f"unknown rule '{name}' in '{label}'; choose from {rules()}")
    if not setting:
        return name, {}
    table = SETTINGS.get(name, {})
    if setting not in table:
        raise UserError(
            f"unknown setting '{setting}' of rule '{name}' in '{label}'; "
            f"choose from {sorted(table) or 'none (this rule has no settings)'}"
        )
    return name, dict(table[setting])


def parse_sets(items: Sequence[str], labels: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``LABEL.KEY=VALUE`` items → {label: {key: value}} (values parsed as YAML scalars); a
    dotted KEY sets a nested option (``dual/high-confidence.high_confidence.bound=betting``)."""
    import yaml

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        head, eq, value = item.partition("=")
        matches = [lab for lab in labels if head.startswith(lab + ".")]
        label = max(matches, key=len) if matches else head.rpartition(".")[0]
        key = head[len(label) + 1 :]
        if not eq or not label or not key:
            raise UserError(
                f"--set takes LABEL.KEY=VALUE (e.g. dual/plug-in.target_kl=0.01), got {item!r}"
            )
        if label not in labels:
            raise UserError(f"--set {item!r}: '{label}' is not one of the --rules {list(labels)}")
        *path, last = key.split(".")
        node = out.setdefault(label, {})
        for part in path:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise UserError(f"--set {item!r}: '{part}' is set both as a value and a group")
        node[last] = yaml.safe_load(value)
    return out


def rule_config(label: str, confidence: float, extra: dict[str, Any] | None = None):
    """(rule function, config) of a label; ``confidence`` goes to rules that have it."""
    from safemeta.adaptation.base import get_rule
    from safemeta.config import from_dict

    name, overrides = parse_rule_label(label)
    rule, cls = get_rule(name)
    fields = {f.name for f in dataclasses.fields(cls)} if cls is not None else set()
    fields |= set(getattr(cls, "MOVED_KEYS", ()))  # earlier flat keys (from_dict moves them)
    opts = dict(overrides)
    if "confidence" in fields:
        opts.setdefault("confidence", confidence)
    for key, value in (extra or {}).items():  # nested configs merged, not replaced
        if isinstance(value, dict) and isinstance(opts.get(key), dict):
            value = {**opts[key], **value}
        opts[key] = value
    unknown = sorted(set(opts) - fields)
    if unknown:
        raise UserError(f"rule '{name}' has no option(s) {unknown} (label '{label}')")
    return rule, from_dict(cls, opts, prefix=f"{label}.") if cls is not None else None


def episode_range_of(family) -> list[float] | None:
    """The flattened per-constraint range of one episode's discounted cost (the ``cost_range``
    option of rule ``dual``) from the family's declared cost bounds; None if it declares none."""
    from safemeta.adaptation.certificate import episode_cost_range
    from safemeta.tasks.base import cost_bounds_of

    try:
        bounds = cost_bounds_of(family)
    except UserError:
        return None
    return episode_cost_range(bounds, family.gamma, family.horizon).reshape(-1).tolist()


def _with_cost_range(label: str, family, options: dict[str, Any] | None) -> dict[str, Any]:
    """``options`` with ``cost_range`` from the family's declared bounds where the rule has it
    (and it is not set): a bound that needs it then gets it."""
    from safemeta.adaptation.base import get_rule

    out = dict(options or {})
    _, cls = get_rule(parse_rule_label(label)[0])
    if cls is None or "high_confidence" not in {f.name for f in dataclasses.fields(cls)}:
        return out
    rng = episode_range_of(family)
    if rng is not None and "cost_range" not in out:
        nested = dict(out.get("high_confidence") or {})
        nested.setdefault("cost_range", rng)
        out["high_confidence"] = nested
    return out


def _high_confidence_option(label: str, name: str, confidence: float, options) -> str | None:
    """Option ``name`` of a label's high-confidence certificate, or None without one."""
    _, cfg = rule_config(label, confidence, options)
    if cfg is None or getattr(cfg, "certification", None) != "high-confidence":
        return None
    return getattr(cfg.high_confidence, name)


def rule_bound(label: str, confidence: float = 0.95, options=None) -> str | None:
    """The bound a label's certificate uses (``student-t-approx`` is approximate), or None."""
    return _high_confidence_option(label, "bound", confidence, options)


def rule_cost_test(label: str, confidence: float = 0.95, options=None) -> str | None:
    """The test a label's certificate makes (``importance``, or the approximate
    ``surrogate-approx``), or None for rules without the high-confidence certificate."""
    return _high_confidence_option(label, "cost_test", confidence, options)
