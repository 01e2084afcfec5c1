"""``safemeta compare``: the parser and handler (the work is in
:mod:`safemeta.experiments.runs.compare` and :mod:`safemeta.experiments.runs.compare_rules`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from safemeta.errors import UserError
from safemeta.experiments.commands.common import (
    HelpFormatter,
    _learner_names,
    _names,
    _rule_names,
    _run_errors,
    _with_list_in_help,
)

__all__ = ["add_commands", "cmd_compare"]


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """``safemeta compare``: see :mod:`safemeta.experiments.runs.compare`."""
    p = sub.add_parser(
        "compare",
        help="train and meta-test several algorithms with identical budgets (or compare "
        "adaptation rules from one trained meta-policy); writes figures, report.md, JSON",
        description=(
            "With --algos: meta-train and meta-test every algorithm for every seed with the same "
            "budget (the documented small budget unless --config/--iterations say otherwise) "
            "into DIR/<algo>-s<seed>/, then write reward.png, cost.png, timing.png, report.md "
            "and compare.json in DIR. Re-running with the same --out skips finished runs and "
            "resumes unfinished ones. With --rules and --from-run RUN: adapt the meta-policy of "
            "RUN with every rule on the same test tasks and report per-step violations "
            "(rules_report.md, rules.json; DIR defaults to RUN/rule-comparison)."
        ),
        formatter_class=HelpFormatter,
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--algos", metavar="A,B,...", help="algorithms (safemeta train --algo)")
    what.add_argument("--rules", metavar="R,S,...", help="adaptation rules (needs --from-run)")
    p.add_argument("--tasks", default=None, metavar="FAMILY", help="task family (with --algos)")
    p.add_argument("--seeds", type=positive_int, default=3, metavar="N", help="seeds per algo")
    p.add_argument("--steps", type=nonneg_int, default=None, metavar="K", help="adaptation steps")
    p.add_argument("--iterations", type=nonneg_int, default=None, metavar="N", help="iterations")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory")
    p.add_argument("--config", default=None, metavar="FILE", help="YAML budget / overrides")
    p.add_argument("--from-run", default=None, metavar="RUN", help="trained run (with --rules)")
    _with_list_in_help(p, "algorithms (--algos)", _learner_names)
    _with_list_in_help(p, "rules (--rules)", _rule_names)
    p.set_defaults(func=cmd_compare)


@_run_errors
def cmd_compare(args: argparse.Namespace) -> int:
    from safemeta.experiments import compare

    if args.rules is not None:
        if not args.from_run:
            raise UserError("--rules needs --from-run RUN_DIR (the trained meta-policy to adapt)")
        if args.iterations is not None or args.tasks is not None:
            raise UserError("--iterations and --tasks apply to --algos, not to --rules")
        result = compare.compare_rules(
            args.from_run,
            _names(args.rules),
            out=args.out,
            steps=args.steps,
            config_file=args.config,
        )
        print(result["table"])
        out = Path(args.out) if args.out else Path(args.from_run) / "rule-comparison"
        print(f"wrote {out / 'rules_report.md'}")
        return 0
    if args.from_run:
        raise UserError("--from-run applies to --rules, not to --algos")
    out = Path(args.out or f"runs/compare-{args.tasks or 'default'}")
    result = compare.compare_algorithms(
        args.tasks,
        _names(args.algos),
        seeds=args.seeds,
        out=out,
        config_file=args.config,
        iterations=args.iterations,
        steps=args.steps,
    )
    print(result["table"])
    print(f"wrote {out / 'report.md'} and {out / 'compare.json'}")
    return 0
