"""Parsers and handlers of the experiment commands: train, test, demo, bench.

Exit codes of ``train`` and ``demo`` besides the common ones (0 ok, 2 user error, 130
interrupted after saving a checkpoint): 3 an environment returned NaN or inf (the task, step and
signal are named), 4 no safe policy was found (the paper's Assumption 1 appears to fail), 5 a
sampling worker died twice on the same tasks. Each prints one line on stderr, no traceback; the
iterations finished before the failure are kept (checkpointed), so ``--resume`` can continue.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from safemeta.errors import UserError

DEMO_MARKER = ".safemeta-demo"

EXIT_ENV_SIGNAL, EXIT_INFEASIBLE, EXIT_WORKER_FAILED = 3, 4, 5


def _add_sampler_args(p, positive_int) -> None:
    """``--backend``, ``--workers``, ``--address``: where the rollouts run (config ``sampler:``)."""
    p.add_argument(
        "--backend",
        default=None,
        choices=["local", "process", "ray"],
        help="sampler back-end (default: the config's sampler.backend, local); the same seed "
        "gives the same results on every back-end",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        metavar="N",
        help="worker processes / Ray actors (default: the CPUs available)",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="auto|HOST:PORT",
        help="Ray cluster to join (default: start a private local one); needs --backend ray",
    )


def _sampler_overrides(args) -> dict:
    """The ``sampler:`` config keys given on the command line."""
    out = {
        key: getattr(args, key)
        for key in ("backend", "workers", "address")
        if getattr(args, key, None) is not None
    }
    if "address" in out and "backend" not in out:
        out["backend"] = "ray"
    return {"sampler": out} if out else {}


def _run_errors(func):
    """Report a failed run as one line with its exit code (see the module docstring); user
    errors too (exit 2), whose messages may quote values holding line breaks."""
    import functools

    @functools.wraps(func)
    def wrapper(args: argparse.Namespace) -> int:
        from safemeta.errors import EnvironmentSignalError, InfeasibleError
        from safemeta.rollouts.backends import WorkerError

        def report(what: str, exc: BaseException, code: int) -> int:
            print(f"safemeta: {what}: {' '.join(str(exc).split())}", file=sys.stderr)
            return code

        try:
            return func(args)
        except EnvironmentSignalError as exc:
            return report("environment error", exc, EXIT_ENV_SIGNAL)
        except InfeasibleError as exc:
            return report("infeasible (Assumption 1 fails)", exc, EXIT_INFEASIBLE)
        except WorkerError as exc:
            return report("sampling worker failed", exc, EXIT_WORKER_FAILED)
        except UserError as exc:  # as the CLI does, but always on one line
            return report("error", exc, 2)

    return wrapper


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
    _add_sampler_args(p, positive_int)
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
    _add_sampler_args(p, positive_int)
    p.set_defaults(func=cmd_test)

    p = sub.add_parser(
        "demo",
        help="meta-train and meta-test on the default family; prints a table, writes report.md",
    )
    p.add_argument("--quick", action="store_true", help="a smaller budget (about a minute)")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory")
    p.add_argument("--tasks", default="point-circle", metavar="FAMILY", help="task family")
    p.add_argument("--seed", type=nonneg_int, default=0, help="random seed")
    _add_sampler_args(p, positive_int)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("bench", help="run the benchmarks and write their JSON")
    p.add_argument(
        "--suite",
        default="core",
        choices=["core", "envs", "adaptation", "demo", "scaling", "algorithms"],
        help="which benchmarks (core: envs + adaptation; demo: wall time of `safemeta demo`; "
        "scaling: sampler back-ends against workers and tasks; "
        "algorithms: meta-iteration and adaptation-step times of every algorithm and rule)",
    )
    p.add_argument("--tasks", default="point-circle", metavar="FAMILY", help="task family")
    p.add_argument("--json", default=None, metavar="FILE", help="write the results to FILE")
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.set_defaults(func=cmd_bench)

    _add_compare_command(sub, positive_int=positive_int, nonneg_int=nonneg_int)
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(
            sub, positive_int=positive_int, nonneg_int=nonneg_int
        )


#: Modules that add further sub-commands: each defines
#: ``add_commands(sub, *, positive_int, nonneg_int)`` (one module per command group, so that the
#: command groups stay apart).
COMMAND_MODULES: tuple[str, ...] = ("safemeta.experiments.commands_reproduce",)


def _overrides(args) -> dict:
    out = {}
    for key in ("algo", "tasks", "iterations", "seed"):
        v = getattr(args, key, None)
        if v is not None:
            out[key] = v
    return out


@_run_errors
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
        from safemeta.config import merge

        data = merge(load_yaml(run_dir / "config.yaml"), _sampler_overrides(args))
        config = from_dict(TrainConfig, data)
        train(config, run_dir, resume=True)
    else:
        from safemeta.config import merge

        config = resolve_config(args.config, merge(_overrides(args), _sampler_overrides(args)))
        run_dir = Path(args.out or f"runs/{config.algo}-{config.tasks}-s{config.seed}")
        train(config, run_dir)
    print(f"trained: {run_dir}")
    if not args.no_test:
        result = run_meta_test(run_dir, **_sampler_overrides(args).get("sampler", {}))
        print(format_meta_test_table(result))
        print(f"wrote {run_dir / 'meta_test.json'}")
    return 0


@_run_errors
def cmd_test(args: argparse.Namespace) -> int:
    from safemeta.experiments.run import format_meta_test_table, run_meta_test

    result = run_meta_test(
        args.run,
        steps=args.steps,
        num_tasks=args.tasks,
        episodes=args.episodes,
        seed=args.seed,
        split=args.split,
        **_sampler_overrides(args).get("sampler", {}),
    )
    print(format_meta_test_table(result))
    print(f"wrote {Path(args.run) / 'meta_test.json'}")
    return 0


def demo_config(family: str, quick: bool, seed: int):
    from safemeta.config import merge
    from safemeta.experiments.config import demo_overrides
    from safemeta.experiments.run import resolve_config

    return resolve_config(None, merge({"tasks": family, "seed": seed}, demo_overrides(quick)))


@_run_errors
def cmd_demo(args: argparse.Namespace) -> int:
    from safemeta import tasks as task_api
    from safemeta.experiments.report import plot_meta_test, write_demo_report
    from safemeta.experiments.run import format_meta_test_table, run_meta_test, train

    config = demo_config(args.tasks, args.quick, args.seed)
    if _sampler_overrides(args):
        import dataclasses

        from safemeta.config import from_dict
        from safemeta.experiments.config import SamplerConfig

        sampler = from_dict(SamplerConfig, _sampler_overrides(args)["sampler"], prefix="sampler.")
        config = dataclasses.replace(config, sampler=sampler)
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


def _bench_scaling(args: argparse.Namespace) -> dict:
    from safemeta.experiments.bench_scaling import bench_scaling, format_scaling_table

    result = bench_scaling(args.quick)
    print(format_scaling_table(result), file=sys.stderr)
    return result


def cmd_bench(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.experiments.bench import run_bench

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


# --- compare (baselines side by side) and bench --suite algorithms ----------------------------


def _add_compare_command(sub, *, positive_int, nonneg_int) -> None:
    """``safemeta compare``: see :mod:`safemeta.experiments.compare`."""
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
    p.set_defaults(func=cmd_compare)


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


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


def _cmd_bench_algorithms(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.experiments.bench_algorithms import bench_algorithms, format_ratios

    result = bench_algorithms(args.tasks, args.quick)
    print(json.dumps(result, indent=2))
    print(format_ratios(result))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0
