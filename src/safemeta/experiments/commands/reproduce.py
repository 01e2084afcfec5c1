"""``safemeta reproduce``: see :mod:`safemeta.experiments.reproduce`."""

from __future__ import annotations

import argparse
import shlex
import sys


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    from safemeta.experiments.reproduce.plan import BUDGETS, KINDS, SCENARIOS

    p = sub.add_parser(
        "reproduce",
        help="run the paper's experiments (7 scenarios x 4 algorithms x seeds, frontier, "
        "ablations, rules, tabular tables) as one resumable grid; writes index.html + report.md",
        description=(
            "Plan the grid, print its estimated compute, run every unfinished cell (each with "
            "its own result file in DIR/cells/, so an interrupted grid resumes where it stopped "
            "when the same command is run again) and write the report (index.html, report.md, "
            "figures, summary.json). Failed cells are listed in the report and on stderr. "
            f"Scenarios: {', '.join(SCENARIOS)} (or any family of `safemeta list`)."
        ),
    )
    p.add_argument(
        "--scenarios",
        default="all",
        metavar="LIST|all",
        help="comma list of scenarios (task families), or 'all' (the paper's seven; default)",
    )
    p.add_argument(
        "--algos",
        default=None,
        metavar="A,B,...",
        help="learners of the grid (default: the paper's safe-meta-dual, maml, meta-cpo, "
        "meta-crpo; any learner with a safety knob in the plan, e.g. safe-pce)",
    )
    p.add_argument(
        "--budget",
        default="small",
        choices=list(BUDGETS),
        help="small: sized for a 2-core machine (default); paper: the paper's settings; "
        "tiny: seconds per cell (tests)",
    )
    p.add_argument(
        "--seeds", type=positive_int, default=None, metavar="N", help="seeds (default: budget's)"
    )
    p.add_argument("--out", default="runs/reproduce", metavar="DIR", help="work directory")
    p.add_argument(
        "--report",
        default=None,
        metavar="DIR",
        help="where index.html, report.md and figures go (default: DIR/report)",
    )
    p.add_argument(
        "--only",
        default=None,
        metavar="KINDS",
        help=f"run only these cell kinds (comma list of {', '.join(KINDS)})",
    )
    p.add_argument(
        "--shard",
        default=None,
        metavar="I/N",
        help="run only every N-th cell, starting at I (0-based): one shard per machine sharing "
        "--out; a last run without --shard finishes what is left and writes the full report",
    )
    p.add_argument(
        "--backend",
        default="local",
        choices=("local", "ray"),
        help="local: the cells one after the other here (default); ray: every cell a Ray task "
        "(its CPU need declared, retried if its node dies), results written to --out here",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="auto|HOST:PORT",
        help="with --backend ray: the Ray cluster to join (default: a private local cluster)",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="print the plan and its estimated time only"
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run no cell: write the report from the cells finished so far (the unfinished ones "
        "are listed in it); exit 1 if some are unfinished",
    )
    p.add_argument(
        "--measure-rates",
        action="store_true",
        help="measure the estimate's rates on this machine (one meta-iteration per algorithm "
        "and scenario, minutes) into DIR/rates.json, used by later estimates in DIR; then stop",
    )
    p.epilog = (
        "Exit codes: 0 every cell finished, 1 some cells failed or are unavailable (listed on "
        "stderr and in the report; the next run retries them), 2 user error, 130 interrupted "
        "(the finished cells and the training checkpoints are kept: run the same command again)."
    )
    p.set_defaults(func=cmd_reproduce)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from safemeta.experiments.commands.common import _run_errors

    return _run_errors(_reproduce)(args)


def _reproduce(args: argparse.Namespace) -> int:
    from safemeta.errors import UserError
    from safemeta.experiments.reproduce import parse_only, parse_scenarios, reproduce
    from safemeta.experiments.reproduce.plan import parse_algorithms

    scenarios = parse_scenarios(args.scenarios)
    only = parse_only(args.only)
    algorithms = parse_algorithms(args.algos)
    shard = None
    if args.shard is not None:
        try:
            i, n = (int(x) for x in args.shard.split("/"))
        except ValueError:
            raise UserError(f"--shard must be I/N (e.g. 0/4), got {args.shard!r}") from None
        shard = (i, n)
    if args.measure_rates:
        from safemeta.experiments.reproduce.runner import measure_rates_into

        measure_rates_into(scenarios, args.out)
        return 0
    command = "safemeta " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv else None
    result = reproduce(
        scenarios,
        budget=args.budget,
        seeds=args.seeds,
        out=args.out,
        report_dir=args.report,
        dry_run=args.dry_run,
        only=only,
        command=command,
        shard=shard,
        report_only=args.report_only,
        backend=args.backend,
        address=args.address,
        algorithms=algorithms,
    )
    if args.dry_run:
        return 0
    failed = result["failed"]
    print(f"report: {result['report']}")
    rest = len(result["not_finished"])
    print(f"cells: {len(result['cells']) - rest} finished, {rest} not (yet)")
    if args.report_only:
        return 1 if rest else 0
    return 1 if failed else 0  # 1: some cells did not finish (listed above and in the report)
