"""``safemeta bench``: the parser and handler (the suites: :mod:`safemeta.experiments.bench`)."""

from __future__ import annotations

import argparse
import json
import sys

from safemeta.experiments.commands.common import HelpFormatter

__all__ = ["add_commands", "cmd_bench"]


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add ``bench`` to the ``safemeta`` parser."""
    p = sub.add_parser(
        "bench", help="run the benchmarks and write their JSON", formatter_class=HelpFormatter
    )
    p.add_argument(
        "--suite",
        default="core",
        choices=["core", "envs", "adaptation", "demo", "scaling", "algorithms"],
        help="which benchmarks (core: envs + adaptation; demo: wall time of `safemeta demo`; "
        "scaling: sampler back-ends against workers and tasks, and meta-iteration time and "
        "peak memory against tasks and episodes (--tasks FAMILY); "
        "algorithms: meta-iteration and adaptation-step times of every algorithm and rule)",
    )
    p.add_argument("--tasks", default="point-circle", metavar="FAMILY", help="task family")
    p.add_argument("--json", default=None, metavar="FILE", help="write the results to FILE")
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.set_defaults(func=cmd_bench)


def _bench_scaling(args: argparse.Namespace) -> dict:
    from safemeta.experiments.bench.scaling import bench_scaling, format_scaling_table

    result = bench_scaling(args.quick, tasks=args.tasks)
    print(format_scaling_table(result), file=sys.stderr)
    return result


def cmd_bench(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.experiments.bench.core import run_bench

    if args.suite == "algorithms":
        return _cmd_bench_algorithms(args)
    if args.suite == "scaling":
        result = _bench_scaling(args)
    else:
        result = run_bench(args.suite, tasks=args.tasks, quick=args.quick)
    print(json.dumps(result, indent=2))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0


def _cmd_bench_algorithms(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.experiments.bench.algorithms import bench_algorithms, format_ratios

    result = bench_algorithms(args.tasks, args.quick)
    print(json.dumps(result, indent=2))
    print(format_ratios(result))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0
