"""Run directories (moved): the names of this module live in :mod:`safemeta.experiments.runs`.

``build`` (:func:`resolve_config`, :func:`make_family`, :func:`build`), ``checkpoints``
(checkpoint files, :func:`load_run`), ``train`` (:func:`train`) and ``meta_test``
(:func:`run_meta_test`); every name of the former module is importable from here.
"""

from safemeta.experiments.runs.build import (
    _task_family_name,
    _torch,
    build,
    make_family,
    resolve_config,
)
from safemeta.experiments.runs.checkpoints import (
    CHECKPOINT_FORMAT,
    IncompleteRunWarning,
    _check_checkpoint,
    _checkpoint_order,
    _checkpoints,
    _ckpt_dir,
    _run_dir_error,
    checkpoint_name,
    finished_iterations,
    load_checkpoint,
    load_run,
    load_run_state,
    save_checkpoint,
    snapshot,
    warn_if_incomplete,
    write_checkpoint,
)
from safemeta.experiments.runs.config import TrainConfig
from safemeta.experiments.runs.meta_test import _test_sampler, format_meta_test_table, run_meta_test
from safemeta.experiments.runs.train import (
    TRAIN_OPTIONS,
    _last_logged,
    _ProgressBar,
    _remove_failed_run,
    _truncate_metrics,
    _with_family_source,
    report_iteration,
    train,
    train_options,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "TRAIN_OPTIONS",
    "IncompleteRunWarning",
    "TrainConfig",
    "_ProgressBar",
    "_check_checkpoint",
    "_checkpoint_order",
    "_checkpoints",
    "_ckpt_dir",
    "_last_logged",
    "_remove_failed_run",
    "_run_dir_error",
    "_task_family_name",
    "_test_sampler",
    "_torch",
    "_truncate_metrics",
    "_with_family_source",
    "build",
    "checkpoint_name",
    "finished_iterations",
    "format_meta_test_table",
    "load_checkpoint",
    "load_run",
    "load_run_state",
    "make_family",
    "report_iteration",
    "resolve_config",
    "run_meta_test",
    "save_checkpoint",
    "snapshot",
    "train",
    "train_options",
    "warn_if_incomplete",
    "write_checkpoint",
]
