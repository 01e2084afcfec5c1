"""verify-sampled's tables: the result dict as text (the command's output) and as Markdown."""

from __future__ import annotations

from typing import Any


def format_table(result: dict[str, Any]) -> str:
    """A readable table: one row per rule, the four metrics per E."""
    eps = result["episodes"]
    head = f"{'rule':24s}" + "".join(
        f" | E={e:<4d} {'acc-uns':>7s} {'anytime':>7s} {'gain':>8s} {'KL':>8s}" for e in eps
    )
    lines = [
        f"verify-sampled: {result['instances']} instances, K = {result['steps']} steps, "
        f"confidence {result['confidence']}",
        head,
        "-" * len(head),
    ]

    def fmt(x, spec):
        return f"{'-':>{spec}s}" if x is None else f"{x:{spec}.{3 if spec == 7 else 4}f}"

    for label, row in result["rules"].items():
        cells = []
        for j, _ in enumerate(eps):
            cells.append(
                f" | {'':6s} {fmt(row['accepted_unsafe_fraction'][j], 7)} "
                f"{fmt(row['anytime_unsafe_fraction'][j], 7)} "
                f"{row['mean_true_improvement'][j]:8.4f} {row['mean_kl'][j]:8.5f}"
            )
        lines.append(f"{label:24s}" + "".join(cells))
    lines.append(
        "acc-uns: truly unsafe fraction of accepted steps; anytime: fraction of adaptations with "
        "an unsafe π_k; gain: mean exact J(π_{k+1}) − J(π_k) per step; KL: mean exact E_ν KL."
    )
    target = 1.0 - result["confidence"]
    lines.append(f"target for dual/high-confidence: acc-uns and anytime ≤ {target:.3f}")
    return "\n".join(lines)


def format_markdown(result: dict[str, Any], rules: dict[str, Any] | None = None) -> str:
    """The table of :func:`format_table` as Markdown (for the docs): one row per rule and E."""
    rows = result["rules"] if rules is None else rules
    lines = [
        "| rule | E | accepted unsafe | anytime unsafe | mean true gain / step | mean KL | "
        "accepted |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, row in rows.items():
        for j, e in enumerate(row["episodes"]):
            acc = row["accepted_unsafe_fraction"][j]
            lines.append(
                f"| `{label}` | {e} | {'–' if acc is None else f'{acc:.3f}'} | "
                f"{row['anytime_unsafe_fraction'][j]:.3f} | "
                f"{row['mean_true_improvement'][j]:.4f} | {row['mean_kl'][j]:.4f} | "
                f"{row['accepted_fraction'][j]:.2f} |"
            )
    return "\n".join(lines)


def format_markdown_families(result: dict[str, Any]) -> str:
    """Per family, rule and E: the fractions with their 95% Wilson intervals (Markdown)."""

    def frac(x, ci):
        if x is None:
            return "–"
        return f"{x:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"

    lines = [
        "| family | rule | test / bound | E | accepted unsafe [95% CI] | anytime unsafe [95% CI] | "
        "mean true gain / step | accepted |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for fam, block in result.get("families", {}).items():
        for label, row in block["rules"].items():
            bound = row.get("bound") or "–"
            if row.get("cost_test"):
                bound = f"{row['cost_test']} / {bound}"
            for j, e in enumerate(row["episodes"]):
                lines.append(
                    f"| {fam} | `{label}` | {bound} | {e} | "
                    f"{frac(row['accepted_unsafe_fraction'][j], row['accepted_unsafe_ci'][j])} | "
                    f"{frac(row['anytime_unsafe_fraction'][j], row['anytime_unsafe_ci'][j])} | "
                    f"{row['mean_true_improvement'][j]:.4f} | {row['accepted_fraction'][j]:.2f} |"
                )
    return "\n".join(lines)
