"""``safemeta train``, ``test`` and ``demo``: parsers and handlers (the work is in
:mod:`safemeta.experiments.runs`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from safemeta.errors import UserError
from safemeta.experiments.commands.common import (
    HelpFormatter,
    _add_sampler_args,
    _family_module_arg,
    _import_family_module,
    _learner_names,
    _run_errors,
    _sampler_overrides,
    _with_list_in_help,
)
from safemeta.experiments.runs.demo import DEMO_MARKER, demo_config, run_demo

__all__ = ["DEMO_MARKER", "add_commands", "cmd_demo", "cmd_test", "cmd_train", "demo_config"]


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add ``train``, ``test`` and ``demo`` to the ``safemeta`` parser."""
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
    _family_module_arg(p, "the task family")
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
    _family_module_arg(p)
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        metavar="E",
        help="episodes that measure each π_k",
    )
    p.add_argument(
        "--explore-episodes",
        type=positive_int,
        default=None,
        metavar="E",
        help="episodes of π_k each adaptation step learns from (the few-shot batch; default: "
        "the run's test.explore_episodes)",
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


def _overrides(args) -> dict:
    out = {}
    for key in ("algo", "tasks", "iterations", "seed"):
        v = getattr(args, key, None)
        if v is not None:
            out[key] = v
    if getattr(args, "tensorboard", False):
        out["logging"] = {"tensorboard": True}
    return out


#: Flags that ``train --resume`` refuses: the run's config.yaml decides them.
_RESUME_REFUSES = (("--tasks", "tasks"), ("--config", "config"), ("--algo", "algo"),
                   ("--seed", "seed"), ("--out", "out"))  # fmt: skip


def _resume_config(args):
    """The config of ``train --resume DIR``: the run's ``config.yaml``, with the sampler flags and
    (to extend a run) ``--iterations`` in place; every other run-defining flag is refused."""
    from safemeta.config import from_dict, load_yaml, merge
    from safemeta.experiments.runs.config import TrainConfig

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
        from safemeta.experiments.runs.checkpoints import finished_iterations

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
    from safemeta.experiments.runs.build import resolve_config
    from safemeta.experiments.runs.meta_test import format_meta_test_table, run_meta_test
    from safemeta.experiments.runs.train import train, train_options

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
        from safemeta.experiments.runs.report import write_training_report

        print(f"report: {write_training_report(run_dir, meta_test=result)}")
    return 0


@_run_errors
def cmd_test(args: argparse.Namespace) -> int:
    from safemeta.experiments.runs.meta_test import format_meta_test_table, run_meta_test

    _import_family_module(args)
    out = Path(args.out) if args.out else Path(args.run) / "meta_test.json"
    result = run_meta_test(
        args.run,
        steps=args.steps,
        num_tasks=args.tasks,
        episodes=args.episodes,
        explore_episodes=args.explore_episodes,
        seed=args.seed,
        split=args.split,
        out=out,
        **_sampler_overrides(args).get("sampler", {}),
    )
    print(format_meta_test_table(result))
    print(f"wrote {out}")
    return 0


@_run_errors
def cmd_demo(args: argparse.Namespace) -> int:
    """``safemeta demo``: :func:`safemeta.experiments.runs.demo.run_demo` with the flags."""
    sampler = _sampler_overrides(args).get("sampler")
    return run_demo(
        args.tasks, args.quick, args.seed, args.config, out=args.out, sampler=sampler or None
    )
