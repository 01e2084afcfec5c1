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


class HelpFormatter(argparse.HelpFormatter):
    """Help that shows each option's default (``(default: X)``) where it has a real one."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or "default" in text
            or default in (None, False, argparse.SUPPRESS)
            or not action.option_strings
        ):
            return text
        return f"{text} (default: %(default)s)"


def _with_list_in_help(p, title: str, names) -> None:
    """Append "title: a, b, c" to ``p --help``, computed when the help is shown (listing the
    algorithms or rules imports them, which needs torch: not worth doing for every command)."""
    fmt = p.format_help

    def format_help() -> str:
        try:
            listed = ", ".join(names())
        except Exception as exc:  # noqa: BLE001 - e.g. torch missing: say why
            listed = f"(unavailable: {exc})"
        return f"{fmt().rstrip()}\n\n{title}: {listed}\n"

    p.format_help = format_help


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
        description=(
            "Meta-train (Algorithm 2 for safe-meta-dual) into a run directory: config.yaml, "
            "metrics.jsonl and metrics.csv, checkpoints/, report.md with training curves "
            "(then meta-test unless --no-test). `safemeta list algos` lists the algorithms, "
            "`safemeta list families` the task families."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--algo", default=None, help="meta-learner (default: the config's, safe-meta-dual)"
    )
    p.add_argument(
        "--tasks",
        default=None,
        metavar="FAMILY",
        help="task family (default: the config's tasks, or the family of its task_family: "
        "section, else point-circle)",
    )
    p.add_argument("--config", default=None, metavar="FILE", help="YAML config file")
    p.add_argument(
        "--iterations",
        type=nonneg_int,
        default=None,
        help="meta-iterations (default: the config's, 100); with --resume: the new total, to "
        "extend a run",
    )
    p.add_argument("--seed", type=nonneg_int, default=None, help="random seed (default: 0)")
    p.add_argument(
        "--out", default=None, metavar="DIR", help="run directory (default: runs/ALGO-FAMILY-sS)"
    )
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument(
        "--no-test",
        action="store_true",
        help="skip the meta-test after training (a run made with it is resumed without one too)",
    )
    p.add_argument(
        "--tensorboard",
        action="store_true",
        help="also log the metrics for TensorBoard into DIR/tensorboard (the tensorboard extra; "
        "config logging.tensorboard: true)",
    )
    p.add_argument(
        "--family-module",
        default=None,
        metavar="MODULE",
        help="import MODULE first (it registers the task family; for families registered from "
        "Python)",
    )
    _add_sampler_args(p, positive_int)
    _with_list_in_help(p, "algorithms (--algo)", _learner_names)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "test",
        help="meta-test a trained run on held-out tasks (writes DIR/meta_test.json)",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--run", required=True, metavar="DIR", help="run directory")
    p.add_argument(
        "--steps", type=nonneg_int, default=None, help="adaptation steps K (default: test.steps)"
    )
    p.add_argument(
        "--num-tasks",
        "--tasks",
        dest="tasks",
        type=positive_int,
        default=None,
        metavar="N",
        help="number of test tasks (default: test.num_tasks; --tasks is the old spelling)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="FILE",
        help="result file (default: DIR/meta_test.json, which training also writes)",
    )
    p.add_argument(
        "--family-module",
        default=None,
        metavar="MODULE",
        help="import MODULE first (it registers the run's task family; for families registered "
        "from Python)",
    )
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
        formatter_class=HelpFormatter,
    )
    p.add_argument("--quick", action="store_true", help="a smaller budget (about a minute)")
    p.add_argument(
        "--out", default=None, metavar="DIR", help="output directory (default: runs/demo-FAMILY)"
    )
    p.add_argument(
        "--tasks",
        default=None,
        metavar="FAMILY",
        help="task family (default: the config's, else point-circle)",
    )
    p.add_argument("--seed", type=nonneg_int, default=None, help="random seed (default: 0)")
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="YAML config over the demo's budget (its keys win; --tasks and --seed win over it)",
    )
    _add_sampler_args(p, positive_int)
    p.set_defaults(func=cmd_demo)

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

    _add_compare_command(sub, positive_int=positive_int, nonneg_int=nonneg_int)
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(
            sub, positive_int=positive_int, nonneg_int=nonneg_int
        )


#: Modules that add further sub-commands: each defines
#: ``add_commands(sub, *, positive_int, nonneg_int)`` (one module per command group, so that the
#: command groups stay apart).
COMMAND_MODULES: tuple[str, ...] = (
    "safemeta.experiments.commands_reproduce",
    "safemeta.experiments.commands_verify",
    "safemeta.experiments.commands_deploy",
)


def _overrides(args) -> dict:
    out = {}
    for key in ("algo", "tasks", "iterations", "seed"):
        v = getattr(args, key, None)
        if v is not None:
            out[key] = v
    if getattr(args, "tensorboard", False):
        out["logging"] = {"tensorboard": True}
    return out


def _learner_names() -> list[str]:
    from safemeta.meta.base import learners

    return learners()


def _rule_names() -> list[str]:
    from safemeta.adaptation.base import rules

    return rules()


def _import_family_module(args) -> None:
    if getattr(args, "family_module", None):
        from safemeta.tasks.byo import import_family_modules

        import_family_modules(args.family_module)


#: Flags that ``train --resume`` refuses: the run's config.yaml decides them.
_RESUME_REFUSES = (("--tasks", "tasks"), ("--config", "config"), ("--algo", "algo"),
                   ("--seed", "seed"), ("--out", "out"))  # fmt: skip


def _resume_config(args):
    """The config of ``train --resume DIR``: the run's ``config.yaml``, with the sampler flags and
    (to extend a run) ``--iterations`` in place; every other run-defining flag is refused."""
    from safemeta.config import from_dict, load_yaml, merge
    from safemeta.experiments.config import TrainConfig

    run_dir = Path(args.resume)
    if not (run_dir / "config.yaml").is_file():
        raise UserError(f"cannot resume: '{run_dir}' has no config.yaml")
    given = [flag for flag, key in _RESUME_REFUSES if getattr(args, key, None) is not None]
    if getattr(args, "tensorboard", False):
        given.append("--tensorboard")
    if given:
        raise UserError(
            f"--resume continues the run as its config.yaml says; {', '.join(given)} would be "
            "ignored, so they are refused: drop them (use --iterations N to extend the run to N "
            "iterations), or start a new run with --out"
        )
    data = merge(load_yaml(run_dir / "config.yaml"), _sampler_overrides(args))
    if args.iterations is not None:
        from safemeta.experiments.run import finished_iterations

        done = finished_iterations(run_dir)
        if args.iterations < done:
            raise UserError(
                f"--iterations {args.iterations} is fewer than the {done} iterations '{run_dir}' "
                "has finished; give the new total (>= the finished ones)"
            )
        data["iterations"] = args.iterations
    return run_dir, from_dict(TrainConfig, data)


def _family_hint(exc: UserError) -> UserError:
    """An unknown task family named on the command line: hint ``--family-module``."""
    text = str(exc)
    if not text.startswith("unknown task family") or "--family-module" in text:
        return exc
    return UserError(
        f"{text}; a family registered from Python (a script, a notebook) is known to the "
        "command line only through --family-module MODULE (a module that registers it on import)"
    )


@_run_errors
def cmd_train(args: argparse.Namespace) -> int:
    from safemeta.experiments.run import (
        format_meta_test_table,
        resolve_config,
        run_meta_test,
        train,
        train_options,
    )

    _import_family_module(args)
    no_test = bool(args.no_test)
    try:
        if args.resume:
            run_dir, config = _resume_config(args)
            if not no_test and train_options(run_dir).get("no_test"):
                no_test = True
                print(
                    f"(no meta-test: '{run_dir}' was made with --no-test; meta-test it with "
                    f"`safemeta test --run {run_dir}`)"
                )
            train(config, run_dir, resume=True)
        else:
            from safemeta.config import merge

            config = resolve_config(args.config, merge(_overrides(args), _sampler_overrides(args)))
            run_dir = Path(args.out or f"runs/{config.algo}-{config.tasks}-s{config.seed}")
            train(config, run_dir, options={"no_test": True} if no_test else None)
    except UserError as exc:
        hinted = _family_hint(exc)
        if hinted is exc:
            raise
        raise hinted from exc
    print(f"trained: {run_dir}")
    if not no_test:
        result = run_meta_test(run_dir, **_sampler_overrides(args).get("sampler", {}))
        print(format_meta_test_table(result))
        print(f"wrote {run_dir / 'meta_test.json'}")
        from safemeta.experiments.report import write_training_report

        print(f"report: {write_training_report(run_dir, meta_test=result)}")
    return 0


@_run_errors
def cmd_test(args: argparse.Namespace) -> int:
    from safemeta.experiments.run import format_meta_test_table, run_meta_test

    _import_family_module(args)
    out = Path(args.out) if args.out else Path(args.run) / "meta_test.json"
    result = run_meta_test(
        args.run,
        steps=args.steps,
        num_tasks=args.tasks,
        episodes=args.episodes,
        seed=args.seed,
        split=args.split,
        out=out,
        **_sampler_overrides(args).get("sampler", {}),
    )
    print(format_meta_test_table(result))
    print(f"wrote {out}")
    return 0


def demo_config(family: str | None, quick: bool, seed: int | None, config_file=None):
    """The demo's config: defaults < the demo budget < ``config_file`` < ``--tasks``/``--seed``."""
    from safemeta.config import load_yaml, merge
    from safemeta.experiments.config import demo_overrides
    from safemeta.experiments.run import resolve_config

    data = merge(demo_overrides(quick), load_yaml(config_file) if config_file else {})
    flags = {k: v for k, v in (("tasks", family), ("seed", seed)) if v is not None}
    data = merge(data, flags)
    if "tasks" not in data and "task_family" not in data:
        data["tasks"] = "point-circle"
    return resolve_config(None, data)


@_run_errors
def cmd_demo(args: argparse.Namespace) -> int:
    from safemeta import tasks as task_api
    from safemeta.experiments.report import plot_meta_test, write_demo_report
    from safemeta.experiments.run import format_meta_test_table, run_meta_test, train

    config = demo_config(args.tasks, args.quick, args.seed, args.config)
    if _sampler_overrides(args):
        import dataclasses

        from safemeta.config import from_dict
        from safemeta.experiments.config import SamplerConfig

        sampler = from_dict(SamplerConfig, _sampler_overrides(args)["sampler"], prefix="sampler.")
        config = dataclasses.replace(config, sampler=sampler)
    out = Path(args.out or f"runs/demo-{config.tasks}{'-quick' if args.quick else ''}")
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

    result = bench_scaling(args.quick, tasks=args.tasks)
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
