"""Meta-training into a run directory: config, metrics, checkpoints, resuming, the report.

A run directory holds

- ``config.yaml``   the resolved configuration (every key, defaults filled in);
- ``metrics.jsonl`` one JSON line per meta-iteration (timings under keys ending in ``_seconds``);
- ``checkpoints/``  ``ckpt-<iteration>.pt`` (the last ``checkpoint.keep``), written atomically;
  loaded with ``torch.load(weights_only=True)``, which never executes code from the file;
- ``meta_test.json`` the meta-test result (``safemeta test``), see
  :func:`safemeta.experiments.runs.meta_test.run_meta_test`.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path
from typing import Any

from safemeta._io import append_jsonl, atomic_write_json, atomic_write_text
from safemeta.config import dump_yaml, load_yaml
from safemeta.errors import UserError
from safemeta.experiments.runs.build import build
from safemeta.experiments.runs.checkpoints import load_checkpoint, snapshot, write_checkpoint
from safemeta.experiments.runs.config import TrainConfig
from safemeta.meta.safety_warnings import report_iteration
from safemeta.seeding import int_seed

#: The file of a run directory that records how ``safemeta train`` was called beyond the config
#: (``{"no_test": true}`` for ``--no-test``), so that ``train --resume`` keeps to it.
TRAIN_OPTIONS = "train_options.json"


# --- training ---------------------------------------------------------------------------------
def _with_family_source(config: TrainConfig) -> TrainConfig:
    """``config`` with a ``task_family:`` section that lets another process rebuild a family
    registered from Python (``safemeta test`` on the run): the factory's import path, or the
    module that registers it on import. Unchanged for the built-in families."""
    if config.task_family:
        return config
    from safemeta.tasks.base import family_source

    source = family_source(config.tasks)
    if not source or "unavailable" in source:
        return config
    if "factory" in source:  # the spec's factory must build a family of this very name
        from safemeta.tasks import make

        if make(config.tasks, **config.task_overrides).name != config.tasks:
            return config
    import dataclasses

    return dataclasses.replace(config, task_family={**source, "name": config.tasks})


def _remove_failed_run(run_dir: Path, created: bool) -> None:
    """Remove what a new run wrote when it failed before finishing an iteration (only
    ``config.yaml``, empty ``checkpoints/``, empty logs), so no husk of a run is left."""
    import shutil

    ours = {"config.yaml", "checkpoints", "metrics.jsonl", "metrics.csv", "tensorboard",
            TRAIN_OPTIONS}  # fmt: skip
    if not run_dir.is_dir() or any(p.name not in ours for p in run_dir.iterdir()):
        return
    if any((run_dir / "checkpoints").glob("*")):
        return
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists() and metrics.stat().st_size > 0:
        return
    if created:
        shutil.rmtree(run_dir, ignore_errors=True)
    else:
        for name in ours:
            path = run_dir / name
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)


def train(
    config: TrainConfig,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    verbose: bool | None = None,
    options: dict[str, Any] | None = None,
) -> Path:
    """Meta-train per ``config`` into ``out_dir``; with ``resume`` continue from its checkpoint.

    Progress: a rich progress bar when stderr is a terminal, else one line per iteration on
    stderr (``verbose=False``: neither). Besides ``metrics.jsonl`` the run directory gets
    ``metrics.csv``, TensorBoard files with ``logging.tensorboard`` and, at the end,
    ``report.md`` with the training curves. A new run that fails before its first iteration
    finishes leaves no directory behind (or, in an existing directory, nothing it wrote).
    With ``resume`` and a ``config.iterations`` other than the stored one (``train --resume DIR
    --iterations N``), the run is extended (or finished) to that total; a run without any
    checkpoint starts over from iteration 1, with a warning that says so. ``options`` (plain
    values, e.g. ``{"no_test": True}``) are written to ``TRAIN_OPTIONS`` in a new run.
    """
    from safemeta.experiments.runs.logging import TrainingLogger, progress_line

    run_dir = Path(out_dir)
    show = True if verbose is None else bool(verbose)
    tty = sys.stderr.isatty()
    created = not run_dir.exists()
    if resume:
        if not (run_dir / "config.yaml").is_file():
            raise UserError(f"cannot resume: '{run_dir}' has no config.yaml (not a run directory)")
    elif (run_dir / "metrics.jsonl").exists():
        raise UserError(
            f"'{run_dir}' already holds a run; pass --resume to continue it or choose another --out"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    if not resume:
        config = _with_family_source(config)
        atomic_write_text(run_dir / "config.yaml", dump_yaml(config))
        if options:
            atomic_write_json(run_dir / TRAIN_OPTIONS, dict(options))
    else:
        stored = load_yaml(run_dir / "config.yaml")
        if stored.get("iterations") != config.iterations:  # --resume DIR --iterations N
            import yaml

            stored["iterations"] = config.iterations
            atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(stored, sort_keys=False))
    state = load_checkpoint(run_dir) if resume else None
    if resume and state is None:
        warnings.warn(
            f"'{run_dir}' has no checkpoint (its training stopped before the first one was "
            "written): training it over from iteration 1",
            stacklevel=2,
        )
    try:
        family, learner, sampler = build(config)
    except BaseException:
        if not resume:
            _remove_failed_run(run_dir, created)
        raise
    logger = None
    pending: dict[str, Any] | None = None
    start = 0
    metrics_path = run_dir / "metrics.jsonl"
    keep = config.checkpoint.keep
    bar = None
    last_done: dict[str, Any] | None = None  # the state after the last finished iteration
    saved = -2  # the iteration of the newest checkpoint on disk
    try:
        if state is not None:
            try:
                learner.load_state_dict(state["learner"])
                sampler.load_state_dict(state["sampler"])
            except (KeyError, TypeError, ValueError, RuntimeError) as exc:
                raise UserError(
                    f"the checkpoint of '{run_dir}' does not fit its config.yaml "
                    f"({type(exc).__name__}: {exc}); was config.yaml edited?"
                ) from exc
            saved = int(state["iteration"])
            start = saved + 1
        if resume:
            _truncate_metrics(metrics_path, start)
        last_done = snapshot(start - 1, learner, sampler)
        logger = TrainingLogger(
            run_dir,
            family.cost_names,
            total=config.iterations,
            tensorboard=config.logging.tensorboard,
            progress=show and not tty,
        )
        bar = _ProgressBar(config.iterations, start, "meta-training") if show and tty else None
        for it in range(start, config.iterations):
            tasks = family.sample_train(
                config.tasks_per_iteration, seed=int_seed(config.seed, "iteration", it)
            )
            metrics = learner.iteration(tasks, it)
            report_iteration(learner, metrics)  # margins > d/2, >= 80% of steps stalled
            pending = snapshot(it, learner, sampler)  # taken before the line is written, so
            append_jsonl(metrics_path, metrics)  # an interrupt in between loses nothing
            last_done, pending = pending, None
            logger.log(metrics)
            if bar is not None:
                bar.advance(progress_line(metrics, config.iterations))
            if (it + 1) % config.checkpoint.every == 0 or it == config.iterations - 1:
                write_checkpoint(run_dir, last_done, keep)
                saved = it
    except BaseException as exc:
        # Never lose finished iterations: write the state after the last one (not the live
        # state, which may be half-way through an iteration: sampler calls made, policy moved).
        if pending is not None and _last_logged(metrics_path) == pending["iteration"]:
            last_done = pending  # interrupted just after its metrics line was written
        finished = last_done is not None and last_done["iteration"] >= 0
        if finished and last_done["iteration"] > saved:
            write_checkpoint(run_dir, last_done, keep)
        if logger is not None:
            logger.close()
            logger = None
        if not finished and not resume:
            _remove_failed_run(run_dir, created)  # nothing finished: leave no husk behind
        if isinstance(exc, KeyboardInterrupt):
            if finished:
                done = last_done["iteration"] + 1  # counted from 1, as the progress lines count
                print(
                    f"interrupted: saved a checkpoint after iteration {done}/{config.iterations} "
                    f"in {run_dir}; resume with --resume {run_dir}",
                    file=sys.stderr,
                )
            else:
                print("interrupted before the first iteration finished; nothing saved",
                      file=sys.stderr)  # fmt: skip
        raise
    finally:
        if bar is not None:
            bar.close()
        if logger is not None:
            logger.close()
        sampler.close()
    if saved < -1:  # no iteration ran and no checkpoint exists (e.g. iterations: 0)
        write_checkpoint(run_dir, last_done, keep)
    from safemeta.experiments.runs.report import write_training_report

    write_training_report(run_dir)
    return run_dir


class _ProgressBar:
    """A rich progress bar on stderr (only used when stderr is a terminal)."""

    def __init__(self, total: int, done: int, label: str):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self.progress.start()
        self.task = self.progress.add_task(label, total=total, completed=done)
        self.label = label

    def advance(self, line: str) -> None:
        self.progress.console.print(line, highlight=False)
        self.progress.advance(self.task)

    def close(self) -> None:
        self.progress.stop()


def _last_logged(path: Path) -> int | None:
    """The iteration of the last complete line of ``metrics.jsonl`` (None if there is none)."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
        return int(json.loads(lines[-1])["iteration"]) if lines else None
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return None


def _truncate_metrics(path: Path, keep_iterations: int) -> None:
    """Keep the metrics of iterations < keep_iterations (a killed run may have written more)."""
    if not path.exists():
        return
    kept = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                m = json.loads(line)
            except json.JSONDecodeError:
                break  # a half-written last line
            if not isinstance(m, dict) or not isinstance(m.get("iteration"), int):
                break
            if m["iteration"] < keep_iterations:
                kept.append(line if line.endswith("\n") else line + "\n")
    atomic_write_text(path, "".join(kept))


def train_options(run_dir: str | os.PathLike) -> dict[str, Any]:
    """What :data:`TRAIN_OPTIONS` of ``run_dir`` records (``{}`` when absent or unreadable)."""
    try:
        data = json.loads((Path(run_dir) / TRAIN_OPTIONS).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}
