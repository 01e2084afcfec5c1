"""The Python face of training and meta-testing: ``safemeta.train(...)``, ``safemeta.test(run)``.

Thin wrappers over what ``safemeta train`` and ``safemeta test`` do
(:mod:`safemeta.experiments.run`), in the manner of Stable-Baselines3: one call trains and hands
back the trained meta-policy, ready to ``adapt``::

    import safemeta

    meta = safemeta.train("my.yaml", out="runs/mine", iterations=50)   # -> MetaPolicy
    result = safemeta.test("runs/mine")                                # -> meta_test.json's dict
    policy = meta.adapt(0)
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from safemeta.errors import UserError

__all__ = ["test", "train"]


def _config_data(config_or_path: Any) -> tuple[str | None, dict[str, Any]]:
    """(YAML path or None, mapping) of ``train``'s first argument."""
    if config_or_path is None:
        return None, {}
    if isinstance(config_or_path, (str, os.PathLike)):
        return os.fspath(config_or_path), {}
    if isinstance(config_or_path, Mapping):
        return None, dict(config_or_path)
    from safemeta.config import to_dict
    from safemeta.experiments.runs.config import TrainConfig

    if isinstance(config_or_path, TrainConfig):
        return None, to_dict(config_or_path)
    raise UserError(
        f"safemeta.train() takes a config as a YAML path, a mapping or a TrainConfig (or None "
        f"for the defaults); got {type(config_or_path).__name__}"
    )


def train(
    config_or_path: Any = None,
    out: str | os.PathLike | None = None,
    *,
    resume: bool = False,
    meta_test: bool = False,
    verbose: bool | None = False,
    family_module: str | Sequence[str] | None = None,
    **overrides: Any,
):
    """Meta-train as ``safemeta train`` does and return the trained :class:`~safemeta.deploy.
    MetaPolicy`.

    Args:
        config_or_path: a YAML config file, a mapping of config keys, a ``TrainConfig``, or
            ``None`` (the defaults).
        out: the run directory (default, as the CLI: ``runs/ALGO-FAMILY-sSEED``).
        resume: continue the run in ``out`` from its newest checkpoint (``train --resume``);
            then ``config_or_path`` must be ``None`` and the only override allowed is
            ``iterations`` (the new total).
        meta_test: also meta-test the run afterwards (writes ``out/meta_test.json``; the CLI's
            default, off here: call :func:`test` when you want it).
        verbose: progress lines on stderr (``None``: as the CLI, a progress bar on a terminal).
        family_module: module(s) to import first (they register the task family).
        **overrides: config keys over the file (nested sections as mappings), e.g.
            ``iterations=50, tasks="point-button", test={"steps": 3}``; validated as the config.

    Raises:
        UserError: a bad config or override (the message names the key), a run that exists
            (pass ``resume=True`` or another ``out``).
    """
    from safemeta.deploy.meta import load
    from safemeta.experiments.runs.build import resolve_config
    from safemeta.experiments.runs.meta_test import run_meta_test
    from safemeta.experiments.runs.train import train as train_run

    if family_module:
        from safemeta.tasks.byo import import_family_modules

        import_family_modules(family_module)
    if resume:
        if out is None:
            raise UserError("safemeta.train(resume=True) needs out=RUN_DIR, the run to continue")
        if config_or_path is not None or set(overrides) - {"iterations"}:
            raise UserError(
                "safemeta.train(resume=True) continues the run as its config.yaml says: pass no "
                "config and no overrides but iterations=N (the new total)"
            )
        from safemeta.config import from_dict, load_yaml
        from safemeta.experiments.runs.config import TrainConfig

        path = Path(out) / "config.yaml"
        if not path.is_file():
            raise UserError(f"cannot resume: '{out}' has no config.yaml (not a run directory)")
        data = load_yaml(path)
        if "iterations" in overrides:
            data["iterations"] = overrides["iterations"]
        config = from_dict(TrainConfig, data)
        run_dir = Path(out)
        train_run(config, run_dir, resume=True, verbose=verbose)
    else:
        path, data = _config_data(config_or_path)
        from safemeta.config import merge

        config = resolve_config(path, merge(data, overrides))
        run_dir = Path(out or f"runs/{config.algo}-{config.tasks}-s{config.seed}")
        train_run(config, run_dir, verbose=verbose)
    if meta_test:
        run_meta_test(run_dir, verbose=bool(verbose))
    return load(run_dir)


def test(
    run: Any,
    *,
    steps: int | None = None,
    num_tasks: int | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    split: str = "test",
    out: str | os.PathLike | None = None,
    verbose: bool | None = False,
    family_module: str | Sequence[str] | None = None,
    backend: str | None = None,
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, Any]:
    """Meta-test a trained run as ``safemeta test`` does; returns the result (``meta_test.json``).

    Args:
        run: the run directory, or a :class:`~safemeta.deploy.MetaPolicy` (its ``run_dir``).
        steps: adaptation steps K, as ``safemeta test --steps`` (``None``: the run's
            ``test:`` config; likewise for the next four).
        num_tasks: the number of test tasks.
        episodes: episodes per adaptation batch.
        seed: the meta-test seed.
        split: the task split (``"test"`` or ``"train"``).
        out: the result file (default: ``RUN/meta_test.json``).
        verbose: one progress line per step on stderr.
        family_module: module(s) to import first (they register the run's task family).
        backend: where the episodes run (``--backend``).
        workers: the number of worker processes (``--workers``).
        address: the Ray cluster address (``--address``).
    """
    from safemeta.experiments.runs.meta_test import run_meta_test

    if family_module:
        from safemeta.tasks.byo import import_family_modules

        import_family_modules(family_module)
    run_dir = getattr(run, "run_dir", run)
    if not isinstance(run_dir, (str, os.PathLike)):
        raise UserError(
            f"safemeta.test() takes a run directory or a MetaPolicy; got {type(run).__name__}"
        )
    return run_meta_test(
        run_dir,
        steps=steps,
        num_tasks=num_tasks,
        episodes=episodes,
        seed=seed,
        split=split,
        verbose=verbose,
        out=out,
        backend=backend,
        workers=workers,
        address=address,
    )
