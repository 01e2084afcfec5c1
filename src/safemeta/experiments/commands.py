"""Parsers and handlers of the experiment commands: train, test, demo, bench."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from safemeta.errors import UserError

DEMO_MARKER = ".safemeta-demo"


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add the experiment sub-commands to the ``safemeta`` parser."""
    p = sub.add_parser(
        "train",
        help="meta-train a meta-policy on a task family",
        description="Meta-train (Algorithm 2 for safe-meta-dual) into a run directory.",
    )
    p.add_argument("--algo", default=None, help="meta-learner (default: safe-meta-dual)")
    p.add_argument("--tasks", default=None, metavar="FAMILY", help="task family (safemeta list)")
    p.add_argument("--config", default=None, metavar="FILE", help="YAML config file")
    p.add_argument("--iterations", type=nonneg_int, default=None, help="meta-iterations")
    p.add_argument("--seed", type=nonneg_int, default=None, help="random seed")
    p.add_argument("--out", default=None, metavar="DIR", help="run directory (default runs/NAME)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument("--no-test", action="store_true", help="skip the meta-test after training")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "test",
        help="meta-test a trained run on held-out tasks (writes DIR/meta_test.json)",
    )
    p.add_argument("--run", required=True, metavar="DIR", help="run directory")
    p.add_argument("--steps", type=nonneg_int, default=None, help="adaptation steps K")
    p.add_argument("--tasks", type=positive_int, default=None, metavar="N", help="test tasks")
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        metavar="E",
        help="episodes that measure each π_k",
    )
    p.add_argument("--seed", type=nonneg_int, default=None, help="seed of the test tasks")
    p.add_argument("--split", default="test", help="task split (test or out-of-range)")
    p.set_defaults(func=cmd_test)

    p = sub.add_parser(
        "demo",
        help="meta-train and meta-test on the default family; prints a table, writes report.md",
    )
    p.add_argument("--quick", action="store_true", help="a smaller budget (about a minute)")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory")
    p.add_argument("--tasks", default="point-circle", metavar="FAMILY", help="task family")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("bench", help="run the benchmarks and write their JSON")
    p.add_argument(
        "--suite", default="core", choices=["core", "envs", "adaptation"], help="which benchmarks"
    )
    p.add_argument("--tasks", default="point-circle", metavar="FAMILY", help="task family")
    p.add_argument("--json", default=None, metavar="FILE", help="write the results to FILE")
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.set_defaults(func=cmd_bench)


def _overrides(args) -> dict:
    out = {}
    for key in ("algo", "tasks", "iterations", "seed"):
        v = getattr(args, key, None)
        if v is not None:
            out[key] = v
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from safemeta.experiments.run import (
        format_meta_test_table,
        resolve_config,
        run_meta_test,
        train,
    )

    if args.resume:
        from safemeta.config import from_dict, load_yaml
        from safemeta.experiments.config import TrainConfig

        run_dir = Path(args.resume)
        if not (run_dir / "config.yaml").is_file():
            raise UserError(f"cannot resume: '{run_dir}' has no config.yaml")
        config = from_dict(TrainConfig, load_yaml(run_dir / "config.yaml"))
        train(config, run_dir, resume=True)
    else:
        config = resolve_config(args.config, _overrides(args))
        run_dir = Path(args.out or f"runs/{config.algo}-{config.tasks}-s{config.seed}")
        train(config, run_dir)
    print(f"trained: {run_dir}")
    if not args.no_test:
        result = run_meta_test(run_dir)
        print(format_meta_test_table(result))
        print(f"wrote {run_dir / 'meta_test.json'}")
    return 0


def cmd_test(args: argparse.Namespace) -> int:
    from safemeta.experiments.run import format_meta_test_table, run_meta_test

    result = run_meta_test(
        args.run,
        steps=args.steps,
        num_tasks=args.tasks,
        episodes=args.episodes,
        seed=args.seed,
        split=args.split,
    )
    print(format_meta_test_table(result))
    print(f"wrote {Path(args.run) / 'meta_test.json'}")
    return 0


def demo_config(family: str, quick: bool, seed: int):
    from safemeta.experiments.config import quick_overrides
    from safemeta.experiments.run import resolve_config

    overrides = {"tasks": family, "seed": seed}
    if quick:
        from safemeta.config import merge

        overrides = merge(overrides, quick_overrides())
    return resolve_config(None, overrides)


def cmd_demo(args: argparse.Namespace) -> int:
    from safemeta import tasks as task_api
    from safemeta.experiments.report import plot_meta_test, write_demo_report
    from safemeta.experiments.run import format_meta_test_table, run_meta_test, train

    config = demo_config(args.tasks, args.quick, args.seed)
    out = Path(args.out or f"runs/demo-{args.tasks}{'-quick' if args.quick else ''}")
    if out.exists() and any(out.iterdir()):
        if not (out / DEMO_MARKER).exists():
            raise UserError(
                f"'{out}' exists and is not a previous demo output; choose another --out"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / DEMO_MARKER).write_text("written by safemeta demo; safe to delete\n")
    print(
        f"safemeta demo: meta-training {config.algo} on {config.tasks} for "
        f"{config.iterations} iterations ({config.tasks_per_iteration} tasks x "
        f"{config.episodes_per_task} episodes each), then meta-testing on "
        f"{config.test.num_tasks} held-out tasks ...",
        flush=True,
    )
    t0 = time.perf_counter()
    train(config, out)
    train_seconds = time.perf_counter() - t0
    result = run_meta_test(out)
    table = format_meta_test_table(result)
    family = task_api.make(config.tasks, **config.task_overrides)
    try:
        figures = plot_meta_test({config.algo: [result]}, out, list(family.cost_names))
    except UserError as exc:  # matplotlib missing: the table and JSON still stand
        print(f"(no plots: {exc})", file=sys.stderr)
        figures = []
    report = write_demo_report(out, result, table, family.info(), train_seconds, figures)
    print()
    print(table)
    print()
    viol = [s["step"] for s in result["steps"] if s["violations"] > 0]
    first, last = result["steps"][0]["reward_mean"], result["steps"][-1]["reward_mean"]
    if viol:
        print(f"anytime safety: VIOLATED at adaptation steps {viol}")
    else:
        print(
            f"anytime safety: no test task exceeded its threshold at any step "
            f"k = 0..{len(result['steps']) - 1}"
        )
    print(f"reward: {first:.3f} at step 0 -> {last:.3f} at step {len(result['steps']) - 1}")
    print(f"meta-training {train_seconds:.0f} s, meta-test {result['wall_seconds']:.0f} s")
    print(f"report: {report}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.experiments.bench import run_bench

    result = run_bench(args.suite, tasks=args.tasks, quick=args.quick)
    print(json.dumps(result, indent=2))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0
