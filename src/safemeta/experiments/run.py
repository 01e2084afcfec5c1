"""Run directories: meta-training with checkpoints and metrics, resuming, and meta-testing.

A run directory holds

- ``config.yaml``   the resolved configuration (every key, defaults filled in);
- ``metrics.jsonl`` one JSON line per meta-iteration (timings under keys ending in ``_seconds``);
- ``checkpoints/``  ``ckpt-<iteration>.pt`` (the last ``checkpoint.keep``), written atomically;
  loaded with ``torch.load(weights_only=True)``, which never executes code from the file;
- ``meta_test.json`` the meta-test result (``safemeta test``), see :func:`run_meta_test`.
"""

from __future__ import annotations

import copy
import io
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from safemeta._io import append_jsonl, atomic_write_bytes, atomic_write_json, atomic_write_text
from safemeta.config import dump_yaml, from_dict, load_yaml, merge, to_dict
from safemeta.errors import ConfigError, MissingExtraError, UserError, require
from safemeta.experiments.config import TrainConfig
from safemeta.meta.safety_warnings import report_iteration
from safemeta.seeding import int_seed

CHECKPOINT_FORMAT = "safemeta-checkpoint-1"

#: The file of a run directory that records how ``safemeta train`` was called beyond the config
#: (``{"no_test": true}`` for ``--no-test``), so that ``train --resume`` keeps to it.
TRAIN_OPTIONS = "train_options.json"


class IncompleteRunWarning(UserWarning):
    """A run whose training stopped before its planned iterations is loaded (adapt, test, ...)."""


def _torch():
    return require("torch", "torch", "neural policies and meta-training")


def resolve_config(
    config_file: str | None = None, overrides: dict[str, Any] | None = None
) -> TrainConfig:
    """TrainConfig from an optional YAML file and command-line overrides (validated)."""
    data: dict[str, Any] = load_yaml(config_file) if config_file else {}
    data = merge(data, overrides or {})
    if data.get("task_family") and "tasks" not in data:
        data["tasks"] = _task_family_name(data["task_family"])
    return from_dict(TrainConfig, data)


def _task_family_name(spec: Any) -> str:
    """The name of the family a ``task_family:`` section defines (a config without ``tasks:``
    trains that family, never the default ``point-circle``)."""
    if isinstance(spec, dict) and isinstance(spec.get("name"), str) and spec["name"]:
        return spec["name"]
    from safemeta.tasks.byo import load_family_from_spec

    try:
        return load_family_from_spec(spec).name
    except UserError as exc:
        raise ConfigError(f"config key 'task_family' is invalid: {exc}") from exc


def make_family(config: TrainConfig):
    """The task family of ``config`` (its ``task_family`` registered first).

    A family that rejects ``task_overrides`` with a bare ``TypeError`` or ``ValueError`` is
    reported as a :class:`ConfigError` naming the key.
    """
    from safemeta import tasks

    if config.task_family:
        from safemeta.tasks.byo import load_family_from_spec

        try:
            load_family_from_spec({**config.task_family, "register": True, "overwrite": True})
        except UserError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise ConfigError(f"config key 'task_family' is invalid: {exc}") from exc
    try:
        return tasks.make(config.tasks, **config.task_overrides)
    except UserError as exc:
        if (
            not config.task_overrides
            or isinstance(exc, MissingExtraError)
            or str(exc).startswith(("unknown task family", "config key"))
        ):
            raise
        import re

        named = [
            k for k in config.task_overrides if re.search(rf"\b{re.escape(str(k))}\b", str(exc))
        ]
        key = f"task_overrides.{named[0]}" if len(named) == 1 else "task_overrides"
        raise ConfigError(f"config key '{key}': {exc}") from exc
    except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as exc:
        raise ConfigError(
            f"config key 'task_overrides' ({config.task_overrides}) was rejected by task "
            f"family '{config.tasks}': {type(exc).__name__}: {exc}; `safemeta list --json` "
            "shows each family's settings"
        ) from exc


def build(config: TrainConfig, *, backend: str | None = None):
    """(family, learner, sampler) for ``config``; the meta-policy is freshly initialised.

    The sampler is the back-end of ``config.sampler`` (or ``backend``, e.g. ``"local"`` when
    nothing will be sampled); close it when done.
    """
    torch = _torch()
    from safemeta.meta.base import get_learner
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.backends import make_sampler

    torch.set_num_threads(config.torch_threads)
    family = make_family(config)
    policy = GaussianMLPPolicy(
        family.obs_dim,
        family.act_dim,
        hidden_sizes=tuple(config.policy.hidden_sizes),
        activation=config.policy.activation,
        init_log_std=config.policy.init_log_std,
        seed=int_seed(config.seed, "policy") % (2**31),
    )
    backend = config.sampler.backend if backend is None else backend
    sampler = make_sampler(
        family,
        config.episodes_per_task,
        seed=int_seed(config.seed, "sampler"),
        backend=backend,
        workers=config.sampler.workers,
        address=config.sampler.address if backend == "ray" else None,
    )
    try:
        learner = get_learner(config.algo)(
            family,
            policy,
            sampler,
            config.adaptation,
            config.meta,
            gae_lambda=config.estimation.gae_lambda,
            critic=config.estimation.critic,
        )
    except BaseException:
        sampler.close()
        raise
    return family, learner, sampler


# --- checkpoints --------------------------------------------------------------------------------
def _ckpt_dir(run_dir: Path) -> Path:
    return run_dir / "checkpoints"


def snapshot(iteration: int, learner, sampler) -> dict[str, Any]:
    """Everything that determines the iterations after ``iteration`` (a deep copy: the live
    parameters keep changing), ready for :func:`write_checkpoint`."""
    return {
        "format": CHECKPOINT_FORMAT,
        "iteration": int(iteration),
        "learner": copy.deepcopy(learner.state_dict()),
        "sampler": dict(sampler.state_dict()),
    }


def save_checkpoint(run_dir: Path, iteration: int, learner, sampler, keep: int) -> Path:
    """Write the current state as ``ckpt-<iteration>.pt`` (atomically; keeps the last ``keep``)."""
    return write_checkpoint(run_dir, snapshot(iteration, learner, sampler), keep)


def checkpoint_name(iteration: int) -> str:
    """``ckpt-<iteration>.pt`` (six digits); the state before iteration 0 is ``ckpt-initial.pt``."""
    return "ckpt-initial.pt" if iteration < 0 else f"ckpt-{iteration:06d}.pt"


def _checkpoint_order(path: Path) -> int:
    """The iteration a checkpoint file holds, from its name (initial: −1; unknown names last)."""
    stem = path.stem[len("ckpt-") :]
    if stem == "initial":
        return -1
    try:
        return int(stem)
    except ValueError:
        return -2


def _checkpoints(run_dir: Path) -> list[Path]:
    """The checkpoint files of ``run_dir``, oldest first (by iteration, not by name)."""
    return sorted(_ckpt_dir(run_dir).glob("ckpt-*.pt"), key=_checkpoint_order)


def write_checkpoint(run_dir: Path, state: dict[str, Any], keep: int) -> Path:
    """Write a :func:`snapshot` atomically and delete all but the ``keep`` newest checkpoints."""
    torch = _torch()
    iteration = int(state["iteration"])
    buf = io.BytesIO()
    torch.save(state, buf)
    path = _ckpt_dir(run_dir) / checkpoint_name(iteration)
    atomic_write_bytes(path, buf.getvalue())
    for old in _checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(run_dir: Path) -> dict[str, Any] | None:
    """The newest readable checkpoint, or ``None`` when there is none.

    Files are read with ``torch.load(weights_only=True)``, which refuses pickled code (a
    malicious ``ckpt-*.pt`` is unreadable, never executed). Unreadable or incomplete newer
    checkpoints are skipped with one warning that names them and the earlier one used.

    Raises:
        UserError: checkpoint files exist but none is readable (resuming from scratch would
            silently discard the run); the message names each file and why it is unreadable.
    """
    torch = _torch()
    paths = _checkpoints(run_dir)[::-1]
    skipped: list[str] = []
    for path in paths:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            _check_checkpoint(state)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is skipped
            reason = " ".join(str(exc).split()).split(". ")[0][:160]  # its first sentence
            skipped.append(f"{path.name} is unreadable or incomplete ({type(exc).__name__}: "
                           f"{reason})")  # fmt: skip
            continue
        if skipped:
            warnings.warn(
                f"checkpoint {'; '.join(skipped)}; using the earlier {path.name}", stacklevel=2
            )
        return state
    if paths:
        which = (
            "its only checkpoint is unreadable"
            if len(paths) == 1
            else f"none of its {len(paths)} checkpoints is readable"
        )
        raise UserError(
            f"cannot load the run '{run_dir}': {which}, and there is no earlier checkpoint to "
            f"fall back to (checkpoint {'; '.join(skipped)}); restore one from a backup or start "
            "a new run with another --out"
        )
    return None


def _check_checkpoint(state: Any) -> None:
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"not a {CHECKPOINT_FORMAT} file")
    for key in ("iteration", "learner", "sampler"):
        if key not in state:
            raise ValueError(f"the checkpoint has no '{key}'")
    if not isinstance(state["learner"], dict) or not isinstance(state["sampler"], dict):
        raise ValueError("the checkpoint's 'learner' and 'sampler' must be mappings")
    int(state["iteration"])


# --- training ---------------------------------------------------------------------------------
def finished_iterations(run_dir: str | os.PathLike) -> int:
    """How many iterations the newest readable checkpoint of ``run_dir`` has finished."""
    state = load_checkpoint(Path(run_dir))
    return 0 if state is None else int(state["iteration"]) + 1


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
    from safemeta.experiments.logging import TrainingLogger, progress_line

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
    from safemeta.experiments.report import write_training_report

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


def _run_dir_error(run_dir: Path) -> UserError:
    """The error for a path that is not a run directory, saying what to pass instead."""
    if run_dir.is_file() or run_dir.parent.name == "checkpoints":
        where = run_dir.parent.parent if run_dir.parent.name == "checkpoints" else run_dir.parent
        return UserError(
            f"'{run_dir}' is a file, not a run directory: pass the run directory (the folder "
            f"holding config.yaml and checkpoints/), e.g. '{where}'"
        )
    return UserError(f"'{run_dir}' is not a run directory (no config.yaml); train one first")


def load_run(run_dir: str | os.PathLike):
    """(config, family, learner) of a run directory, with the newest checkpoint loaded."""
    return load_run_state(run_dir)[:3]


def load_run_state(run_dir: str | os.PathLike):
    """(config, family, learner, finished): :func:`load_run` and the number of iterations its
    checkpoint has finished. A run whose training stopped before ``config.iterations`` gives an
    :class:`IncompleteRunWarning` (one line, saying how far it got)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise _run_dir_error(run_dir)
    config = from_dict(TrainConfig, load_yaml(run_dir / "config.yaml"))
    state = load_checkpoint(run_dir)
    if state is None:
        raise UserError(f"'{run_dir}' has no readable checkpoint; resume training first")
    try:
        family, learner, sampler = build(config, backend="local")  # meta-test samples locally
    except UserError as exc:
        if not str(exc).startswith("unknown task family") or config.task_family:
            raise
        raise UserError(
            f"the run's task family '{config.tasks}' is not registered in this process (it was "
            "registered from Python, e.g. in a script or notebook, which safemeta cannot import "
            "again): pass --family-module MODULE (a module that registers it when imported; "
            "in Python: safemeta.load(run, family_module=...)), or train with a task_family: "
            "section in the config"
        ) from exc
    sampler.close()
    learner.load_state_dict(state["learner"])
    finished = int(state["iteration"]) + 1
    warn_if_incomplete(run_dir, finished, config.iterations)
    return config, family, learner, finished


def warn_if_incomplete(run: Any, finished: int | None, planned: int | None) -> None:
    """Warn (:class:`IncompleteRunWarning`) when ``finished`` < ``planned`` iterations."""
    if finished is None or planned is None or finished >= planned:
        return
    warnings.warn(
        IncompleteRunWarning(
            f"the meta-policy of run '{run}' was trained for {finished} of its {planned} planned "
            f"iterations (training stopped early); continue it with `safemeta train --resume "
            f"{run}`"
        ),
        stacklevel=3,
    )


def run_meta_test(
    run_dir: str | os.PathLike,
    *,
    steps: int | None = None,
    num_tasks: int | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    split: str = "test",
    verbose: bool | None = None,
    out: str | os.PathLike | None = None,
    backend: str | None = None,
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, Any]:
    """Meta-test the run's meta-policy on held-out tasks; writes ``meta_test.json`` (or ``out``).

    The episodes run on the back-end of the run's ``sampler:`` config, or on ``backend``
    (``workers``, ``address``: as ``safemeta train``'s flags, in place of the config's; a
    ``backend`` other than ``ray`` drops the config's Ray address, an ``address`` alone means
    ``ray``). The same seed gives the same result on every back-end.
    """
    from safemeta.meta.evaluator import Decision, meta_test

    run_dir = Path(run_dir)
    config, family, learner = load_run(run_dir)
    sampler_kwargs = _test_sampler(config.sampler, backend, workers, address)
    tc = config.test
    steps = tc.steps if steps is None else steps
    num_tasks = tc.num_tasks if num_tasks is None else num_tasks
    episodes = tc.eval_episodes if episodes is None else episodes
    seed = tc.seed if seed is None else seed
    tasks = family.sample(split, num_tasks, seed)
    if verbose is None:
        verbose = sys.stderr.isatty()

    def progress(k, entry):
        if verbose:
            print(
                f"step {k}: reward {entry['reward_mean']:.3f}  max cost {entry['cost_max']}  "
                f"violations {entry['violations']}",
                file=sys.stderr,
            )

    t0 = time.perf_counter()
    result = meta_test(
        learner,
        family,
        tasks,
        steps=steps,
        explore_episodes=tc.explore_episodes,
        eval_episodes=episodes,
        seed=int_seed(seed, "meta-test-sampler"),
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
        progress=progress,
        decision=Decision(
            decide=tc.decide, max_episodes=tc.max_eval_episodes, confidence=tc.eval_confidence
        ),
        **sampler_kwargs,
    )
    result["split"] = split
    result["seed"] = seed
    result["wall_seconds"] = time.perf_counter() - t0
    result["config"] = to_dict(config)
    atomic_write_json(run_dir / "meta_test.json" if out is None else Path(out), result)
    return result


def _test_sampler(sampler_config, backend, workers, address) -> dict[str, Any]:
    """``meta_test``'s ``backend``, ``workers``, ``address``: the run's ``sampler:`` config with
    the given values in place (see :func:`run_meta_test`), validated as the config is."""
    from safemeta.experiments.config import SamplerConfig

    data = to_dict(sampler_config)
    if address is not None and backend is None:
        backend = "ray"
    if backend is not None:
        data["backend"] = backend
        if backend != "ray":
            data["address"] = None  # the config's Ray address means nothing elsewhere
    for key, value in (("workers", workers), ("address", address)):
        if value is not None:
            data[key] = value
    cfg = from_dict(SamplerConfig, data, prefix="sampler.")
    return {"backend": cfg.backend, "workers": cfg.workers, "address": cfg.address}


def format_meta_test_table(result: dict[str, Any]) -> str:
    """The demo's table: step, mean reward, max cost / threshold, violations, KL."""
    d = result["thresholds"]
    n = len(result["tasks"])
    head = (
        f"{'step':>4}  {'mean reward':>12}  {'max cost / threshold':>22}  "
        f"{'violations':>10}  {'KL':>8}"
    )
    lines = [head, "-" * len(head)]
    for s in result["steps"]:
        ratio = ", ".join(f"{c:.2f}/{t:g}" for c, t in zip(s["cost_max"], d))
        lines.append(
            f"{s['step']:>4}  {s['reward_mean']:>12.3f}  {ratio:>22}  "
            f"{s['violations']:>5d} / {n:<3d}  {s['kl']:>8.4f}"
        )
    return "\n".join(lines)
