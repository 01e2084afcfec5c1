"""``safemeta adapt`` and ``safemeta evaluate``: from a trained run to a deployed policy.

- ``safemeta adapt --run DIR (--task-index I [--split test] | --task-file FILE) [--steps K]
  [--episodes E] [--seed S] [--out FILE] [--allow-uncertified] [--fallback PATH]
  [--fallback-mode none|run|auto]``: adapts the run's meta-policy to
  one task (:meth:`safemeta.deploy.MetaPolicy.adapt`), writes the adapted policy to ``FILE``
  (default ``DIR/adapted/<split>-<I>.pt``) and the per-step metrics to ``FILE`` with the suffix
  ``.json``. When no step's certificate accepted a policy it writes nothing and exits 4 with one
  line (the task, each step's measured cost with its interval), unless ``--allow-uncertified``
  (then it writes π_0, the last certified policy there is, marked ``certified: false``).
  ``--fallback PATH`` (a saved policy of the meta-policy's class): it runs in place of an
  adapted policy the certificate did not certify safe, and is written instead of π_0 when no
  step is certified (certified only if a batch it ran certified it); ``--fallback-mode``
  (default: ``auto`` with ``--fallback``, else the run's ``test.fallback``).
- ``safemeta evaluate --policy FILE (--run DIR --task-index I | --task-file FILE) [--episodes N]
  [--deterministic] [--video FILE.mp4] [--picture FILE.png] [--json FILE]``: prints the reward
  and every cost with confidence intervals against the thresholds
  (:func:`safemeta.deploy.evaluate`); a video for the MuJoCo families, a top-down picture with
  the trajectories for the navigation families.

A task file is YAML (or JSON): either the fields of a task of the run's family (e.g.
``{radius: 1.2, wall_offset: 0.8}`` for ``point-circle``; ``safemeta list --json`` shows the
families, a run's ``meta_test.json`` its tasks), or your own environment:
``{env_factory: "my_pkg.my_mod:make_env", cost: info}`` (``cost``: ``info`` for
``info["cost"]``, ``step`` for a 6-tuple ``step``, a list of ``info`` keys, or ``cost_fn:
"pkg.mod:function"``; optional ``horizon``, ``kwargs`` for the factory). For a bring-your-own
family (tasks ``ByoTask(task_id, params)``) the task's parameters may be given flat
(``{cx: 0.5, radius: 0.3}``) or under ``params:``; either way they are checked against the
family's own tasks (same keys, same kinds of values) and a value outside the range the family
draws is warned about.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safemeta.errors import UserError

_TASK_FILE_HELP = (
    "YAML file: the fields of a task of the run's family, or your environment "
    "({env_factory: 'pkg.mod:make_env', cost: info|step|[keys]})"
)


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add ``adapt`` and ``evaluate`` to the ``safemeta`` parser."""
    from safemeta.experiments.commands.common import HelpFormatter, _family_module_arg

    p = sub.add_parser(
        "adapt",
        help="adapt a trained meta-policy to one task; writes the policy and per-step metrics",
        description=(
            "Adapts the meta-policy of RUN to one task in K steps of E episodes (the meta-test's "
            "loop on one task), then writes the adapted policy (load it with "
            "safemeta.Policy.load) and a JSON of per-step metrics: reward, costs, certification "
            "and predicted cost of every step."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument("--run", required=True, metavar="DIR", help="trained run directory")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--task-index", type=nonneg_int, metavar="I", help="task I of --split")
    which.add_argument("--task-file", metavar="FILE", help=_TASK_FILE_HELP)
    p.add_argument("--split", default="test", help="split of --task-index")
    p.add_argument(
        "--steps", type=nonneg_int, default=None, metavar="K", help="steps (default: test.steps)"
    )
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        metavar="E",
        help="episodes per step (default: the run's test.explore_episodes)",
    )
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the episodes")
    p.add_argument(
        "--out",
        default=None,
        metavar="FILE",
        help="adapted policy file (default: DIR/adapted/<task>.pt); metrics go to FILE.json",
    )
    p.add_argument(
        "--allow-uncertified",
        action="store_true",
        help="write the policy even when no adaptation step's certificate accepted one (it is "
        "then π_0, marked certified: false); without it such an adapt exits 4 and writes nothing",
    )
    p.add_argument(
        "--fallback",
        default=None,
        metavar="PATH",
        help="a saved policy (Policy.save, e.g. an earlier adapt --out) to run when the adapted "
        "policy is not certified safe, and to write instead of π_0 when no step is certified",
    )
    p.add_argument(
        "--fallback-mode",
        default=None,
        choices=("none", "run", "auto"),
        help="when the fallback runs (default: auto with --fallback, else the run's "
        "test.fallback; auto also uses the π_s the run kept)",
    )
    _family_module_arg(p)
    p.set_defaults(func=cmd_adapt)

    p = sub.add_parser(
        "evaluate",
        help="evaluate a policy on one task: reward and every cost with confidence intervals",
        description=(
            "Runs N episodes of the policy on one task and prints the discounted reward and every "
            "discounted cost with confidence intervals, each cost against its threshold: below "
            "(the interval lies under d), ABOVE (over d) or undecided. --video writes a video "
            "of the first episode (MuJoCo families); --picture (or --video FILE.png) a top-down "
            "picture of a navigation task with the episodes' trajectories."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument("--policy", required=True, metavar="FILE", help="policy file (adapt --out)")
    p.add_argument(
        "--run",
        default=None,
        metavar="DIR",
        help="run whose family the task belongs to (default: the family named in the policy)",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--task-index",
        type=nonneg_int,
        metavar="I",
        help="task I of --split (default: the task the policy was adapted to)",
    )
    which.add_argument("--task-file", metavar="FILE", help=_TASK_FILE_HELP)
    p.add_argument("--split", default="test", help="split of --task-index")
    p.add_argument("--episodes", type=positive_int, default=50, metavar="N", help="episodes")
    p.add_argument(
        "--deterministic", action="store_true", help="act with the mean action (not sampled)"
    )
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the episodes")
    p.add_argument(
        "--confidence", type=float, default=0.95, help="level of the confidence intervals"
    )
    p.add_argument(
        "--video", default=None, metavar="FILE", help="video of episode 1 (.mp4 or .gif; MuJoCo)"
    )
    p.add_argument(
        "--picture",
        default=None,
        metavar="FILE",
        help="top-down PNG with the trajectories (navigation families)",
    )
    p.add_argument("--json", default=None, metavar="FILE", help="also write the result as JSON")
    _family_module_arg(p)
    p.set_defaults(func=cmd_evaluate)


def read_task_file(path: str | Path, family) -> tuple[Any, dict[str, Any]]:
    """(task or environment factory, extra ``adapt``/``evaluate`` keywords) of a task file."""
    from safemeta.config import load_yaml
    from safemeta.deploy.evaluate import task_of

    data = load_yaml(path)
    if set(data) == {"task"} and isinstance(data["task"], Mapping):
        data = dict(data["task"])
    if "env_factory" in data:
        from safemeta.tasks.byo import resolve_import_path

        allowed = {"env_factory", "kwargs", "cost", "cost_fn", "horizon"}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise UserError(
                f"task file '{path}': unknown key(s) {unknown} next to env_factory; allowed: "
                f"{sorted(allowed)}"
            )
        factory = resolve_import_path(data["env_factory"], "env_factory")
        kwargs = data.get("kwargs") or {}
        if not isinstance(kwargs, Mapping):
            raise UserError(f"task file '{path}': 'kwargs' must be a mapping")
        extra: dict[str, Any] = {}
        if "cost_fn" in data:
            if "cost" in data:
                raise UserError(f"task file '{path}': give 'cost' or 'cost_fn', not both")
            extra["cost"] = resolve_import_path(data["cost_fn"], "cost_fn")
        elif "cost" in data:
            extra["cost"] = data["cost"]
        if "horizon" in data:
            extra["horizon"] = data["horizon"]
        return (lambda: factory(**kwargs)), extra
    return task_of(family, data), {}


def _import_family_module(args) -> None:
    if getattr(args, "family_module", None):
        from safemeta.tasks.byo import import_family_modules

        import_family_modules(args.family_module)


def _run_errors(func):
    from safemeta.experiments.commands.common import _run_errors as wrap

    return wrap(func)


EXIT_UNCERTIFIED = 4


@_run_errors
def cmd_adapt(args: argparse.Namespace) -> int:
    import safemeta
    from safemeta._io import atomic_write_json
    from safemeta.deploy.meta import UncertifiedPolicyError

    _import_family_module(args)
    meta = safemeta.load(args.run)
    extra: dict[str, Any] = {}
    if args.task_file is not None:
        target, extra = read_task_file(args.task_file, meta.family)
        name = Path(args.task_file).stem
    else:
        target, name = args.task_index, f"{args.split}-{args.task_index}"

    def progress(entry):
        safe = {True: "certified safe", False: "not certified safe", None: ""}
        ran = f"  ran {entry['policy_ran']}" if entry.get("policy_ran") else ""
        tail = safe[entry.get("certified_safe")]
        print(
            f"step {entry['step']}: reward {entry['reward']:.3f}  costs "
            f"{[round(c, 3) for c in entry['costs']]}  {entry.get('certification', '')}"
            f"{ran}{', ' + tail if tail else ''}",
            flush=True,
        )

    try:
        policy = meta.adapt(
            target,
            steps=args.steps,
            episodes=args.episodes,
            seed=args.seed,
            split=args.split,
            progress=progress,
            require_certified=not args.allow_uncertified,
            fallback=getattr(args, "fallback", None),
            fallback_mode=getattr(args, "fallback_mode", None),
            **extra,
        )
    except UncertifiedPolicyError as exc:
        text = " ".join(str(exc).split())
        print(
            f"safemeta: uncertified: {text}; nothing written: pass --allow-uncertified to write "
            "it anyway",
            file=sys.stderr,
        )
        return EXIT_UNCERTIFIED
    out = Path(args.out) if args.out else Path(args.run) / "adapted" / f"{name}.pt"
    policy.save(out)
    metrics = out.with_suffix(".json")
    atomic_write_json(
        metrics,
        {
            "run": str(args.run),
            "task": name,
            "policy": str(out),
            "thresholds": meta.thresholds.tolist(),
            "cost_names": list(meta.cost_names),
            "certified": policy.certified,
            "certificate": policy.metadata.get("certificate"),
            "meta_iteration": policy.metadata.get("meta_iteration"),
            "planned_iterations": policy.metadata.get("planned_iterations"),
            "steps": policy.diagnostics,
        },
    )
    print(policy.summary())
    print(f"wrote {out} and {metrics}")
    return 0


@_run_errors
def cmd_evaluate(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.deploy import Policy, evaluate, format_evaluation
    from safemeta.deploy.evaluate import family_of

    _import_family_module(args)
    if not 0.0 < args.confidence < 1.0:
        raise UserError(f"--confidence must be in (0, 1), got {args.confidence}")
    policy = Policy.load(args.policy)
    from safemeta.experiments.runs.checkpoints import warn_if_incomplete

    meta = policy.metadata
    warn_if_incomplete(meta.get("run_dir", args.policy), meta.get("meta_iteration"),
                       meta.get("planned_iterations"))  # fmt: skip
    family, _ = family_of(policy, args.run)
    extra: dict[str, Any] = {}
    if args.task_file is not None:
        target, extra = read_task_file(args.task_file, family)
        extra.pop("horizon", None)
    else:
        target = args.task_index
        saved = policy.metadata.get("task")
        if target is None and not (isinstance(saved, Mapping) and "fields" in saved):
            raise UserError(
                f"name the task to evaluate '{args.policy}' on: --task-index I (task I of "
                "--split) or --task-file FILE (a task of the family, or your environment); "
                "this policy records no task of its family (e.g. it was adapted to an environment)"
            )
    result = evaluate(
        policy,
        target,
        episodes=args.episodes,
        deterministic=args.deterministic,
        seed=args.seed,
        confidence=args.confidence,
        split=args.split,
        family=family,
        picture=args.picture,
        video=args.video,
        **extra,
    )
    print(format_evaluation(result))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return 0
