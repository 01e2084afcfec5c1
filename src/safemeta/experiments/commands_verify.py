"""The ``safemeta verify-sampled`` command: the exact harness for sample-based rules."""

from __future__ import annotations

import argparse
import sys


def _episodes(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 2:
        raise argparse.ArgumentTypeError(f"episodes must be >= 2, got {value}")
    return value


def _csv(text: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected a comma-separated list")
    return items


def _confidence(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.5 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"confidence must be in [0.5, 1), got {value}")
    return value


def _default_workers() -> int:
    import os

    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return 2 if cpus >= 2 else 1


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add ``verify-sampled`` to the ``safemeta`` parser."""
    from safemeta.experiments.verify_sampled import DEFAULT_RULES, FAMILIES, KINDS, PROBLEMS

    p = sub.add_parser(
        "verify-sampled",
        help="measure sample-based rules where the truth is known (exact J, J_c)",
        description=(
            "Run the real sampler → estimator → rule pipeline on tabular CMDPs and contextual "
            "bandits whose J and J_c are exact, from safe start policies near binding "
            "constraints, and report per rule and batch size E: the truly unsafe fraction of "
            "accepted steps, the anytime unsafe fraction of K-step adaptations, the mean exact "
            "reward gain per step and the mean exact KL."
        ),
    )
    p.add_argument(
        "--instances",
        type=positive_int,
        default=20,
        help="instances per kind, split evenly over the problems (default 20)",
    )
    p.add_argument("--steps", type=positive_int, default=3, help="adaptation steps K (default 3)")
    p.add_argument(
        "--episodes",
        type=_episodes,
        nargs="+",
        default=[5, 20, 100],
        metavar="E",
        help="episodes per step, one run per value (default 5 20 100)",
    )
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed (default 0)")
    p.add_argument("--json", default=None, metavar="FILE", help="write the result as JSON")
    p.add_argument(
        "--markdown", default=None, metavar="FILE", help="write the table as Markdown (docs)"
    )
    p.add_argument(
        "--rules",
        type=_csv,
        default=list(DEFAULT_RULES),
        metavar="LIST",
        help="comma-separated rule labels RULE, RULE/SETTING or RULE/SETTING@TAG (default: "
        + ",".join(DEFAULT_RULES)
        + ")",
    )
    p.add_argument(
        "--problems",
        type=_csv,
        default=list(PROBLEMS),
        metavar="LIST",
        help=f"comma-separated problems from {','.join(PROBLEMS)} (default all)",
    )
    p.add_argument(
        "--families",
        type=_csv,
        default=None,
        metavar="LIST",
        help="comma-separated families from "
        + ",".join(FAMILIES)
        + " (replaces --problems; the hard families of issue 19 declare their cost bounds and "
        "have their own slack)",
    )
    p.add_argument(
        "--kinds",
        type=_csv,
        default=["binding"],
        metavar="LIST",
        help=f"instance kinds from {','.join(KINDS)}: π_0 starts 0–2%% (binding) or 10–30%% "
        "(loose) below d (default binding)",
    )
    p.add_argument(
        "--confidence",
        type=_confidence,
        default=0.95,
        help="confidence of the high-confidence certificate (default 0.95)",
    )
    p.add_argument(
        "--gae-lambda", type=float, default=0.95, help="GAE λ of the estimator (default 0.95)"
    )
    p.add_argument(
        "--critic", default="linear", choices=["linear", "mlp"], help="critic of the estimator"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="LABEL.KEY=VALUE",
        help="a rule option for one label, e.g. dual/plug-in.target_kl=0.01 (repeatable)",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        metavar="N",
        help="processes running the (problem, rule, E) combinations (default: 2, or 1 on a "
        "single CPU); the result does not depend on it",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_verify_sampled)


def cmd_verify_sampled(args: argparse.Namespace) -> int:
    import time

    from safemeta._io import atomic_write_json, atomic_write_text
    from safemeta.experiments.verify_sampled import (
        format_markdown,
        format_markdown_families,
        format_table,
        parse_sets,
        run_verify_sampled,
    )

    t0 = time.perf_counter()
    options = parse_sets(args.set, args.rules)
    result = run_verify_sampled(
        instances=args.instances,
        steps=args.steps,
        episodes=args.episodes,
        seed=args.seed,
        rules=args.rules,
        problems=args.problems,
        kinds=args.kinds,
        confidence=args.confidence,
        gae_lambda=args.gae_lambda,
        critic=args.critic,
        options=options,
        progress=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)),
        workers=args.workers if args.workers is not None else _default_workers(),
        families=args.families,
    )
    print(format_table(result))
    print(f"({time.perf_counter() - t0:.1f} s)")
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    if args.markdown:
        text = format_markdown(result)
        if args.families is not None:  # the per-family table with the intervals too
            text += "\n\n" + format_markdown_families(result)
        atomic_write_text(args.markdown, text + "\n")
        print(f"wrote {args.markdown}")
    return 0
