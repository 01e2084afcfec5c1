"""``safemeta list``: the registered task families, meta-learners (``list algos``) or rules."""

from __future__ import annotations

import argparse

from safemeta.errors import UserError
from safemeta.experiments.commands.common import EXIT_OK

__all__ = ["add_commands", "cmd_list"]


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add ``list`` to the ``safemeta`` parser."""
    p = sub.add_parser(
        "list",
        help="list the registered task families (or: list algos, list rules)",
        description="Without an argument (or with `families`): the registered task families "
        "with their costs, thresholds and horizon. `list algos`: the meta-learners (train "
        "--algo); `list rules`: the adaptation rules (compare --rules).",
    )
    p.add_argument(
        "what",
        nargs="?",
        default="families",
        choices=["families", "algos", "rules"],
        help="what to list (default: families)",
    )
    p.add_argument("--json", action="store_true", help="print the details as JSON")
    p.set_defaults(func=cmd_list)


def _list_names(what: str) -> list[str]:
    if what == "algos":
        from safemeta.meta.base import learners

        return learners()
    if what == "rules":
        from safemeta.adaptation.base import rules

        return rules()
    from safemeta import tasks

    return tasks.registered()


def cmd_list(args: argparse.Namespace) -> int:
    from safemeta import tasks

    if args.what in ("algos", "rules"):
        names = _list_names(args.what)
        if args.json:
            import json

            print(json.dumps(names))
        else:
            print("\n".join(names))
        return EXIT_OK
    names = tasks.registered()
    if args.json:
        import json

        print(json.dumps({n: tasks.make(n).info() for n in names}, indent=2))
        return EXIT_OK
    width = max((len(n) for n in names), default=4)
    for name in names:
        try:
            fam = tasks.make(name)
            info = fam.info()
            desc = (
                f"costs={','.join(info['costs'])}  d={info['thresholds']}  "
                f"H={info['horizon']}  {fam.describe()}"
            )
        except UserError as exc:  # e.g. a family whose optional extra is missing
            desc = f"(unavailable: {exc})"
        print(f"{name:<{width}}  {desc}")
    return EXIT_OK
