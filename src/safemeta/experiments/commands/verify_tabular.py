"""``safemeta verify-tabular``: one-step safety and monotonicity, exactly, on tabular CMDPs."""

from __future__ import annotations

import argparse

from safemeta.errors import UserError
from safemeta.experiments.commands.common import EXIT_OK

__all__ = ["add_commands", "cmd_verify_tabular"]


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add ``verify-tabular`` to the ``safemeta`` parser."""
    p = sub.add_parser(
        "verify-tabular",
        help="check one-step safety and monotonicity exactly on random tabular CMDPs",
        description=(
            "Runs K adaptation steps of problem (1) from a safe start on N random tight tabular "
            "CMDPs with exact evaluation, for the coefficient modes certified, tuned and "
            "calibrated, and prints the fraction of safe and monotone steps, the mean KL per "
            "step and the gap to the LP optimum."
        ),
    )
    p.add_argument("--instances", type=positive_int, default=200, help="number of test CMDPs N")
    p.add_argument("--steps", type=positive_int, default=10, help="adaptation steps K")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed S")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON to FILE")
    p.set_defaults(func=cmd_verify_tabular)


def cmd_verify_tabular(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.tabular.verify import format_table, run_verification

    try:
        result = run_verification(instances=args.instances, steps=args.steps, seed=args.seed)
    except UserError as exc:
        import re

        need = re.search(r"too few calibration instances \((\d+)\).*need at least (\d+)", str(exc))
        if need is None:
            raise
        raise UserError(
            f"--instances {need.group(1)} is too few: the calibration of the coefficients needs "
            f"at least {need.group(2)} instances; pass --instances {need.group(2)} or more"
        ) from exc
    print(format_table(result))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return EXIT_OK
