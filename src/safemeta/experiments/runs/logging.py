"""Watching training: one logger, several outputs (a CSV file, TensorBoard, progress lines).

:class:`TrainingLogger` receives each meta-iteration's metrics (the dict appended to
``metrics.jsonl``) and writes them to

- ``metrics.csv`` in the run directory: one row per iteration, one column per scalar of
  ``metrics.jsonl`` (lists and mappings flattened: ``meta_cost_max/wall``,
  ``certification/accepted``; a cost vector's entries are named by the family's cost names);
- TensorBoard (``logging.tensorboard: true`` or ``train --tensorboard``; the ``tensorboard``
  extra): the same scalars under ``DIR/tensorboard/``, grouped as ``reward/``, ``cost/``,
  ``safety/``, ``adaptation/``, ``time/`` and ``meta/`` (see :data:`TENSORBOARD_GROUPS`);
- stderr, one progress line per iteration, when stderr is not a terminal (SLURM logs,
  ``| tee``, CI; on a terminal the rich progress bar shows the same lines).

:func:`metrics_csv` rebuilds ``metrics.csv`` from ``metrics.jsonl`` (also for older runs).
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from safemeta._io import atomic_write_text
from safemeta.errors import require

__all__ = [
    "TENSORBOARD_GROUPS",
    "TrainingLogger",
    "flatten_metrics",
    "metrics_csv",
    "progress_line",
]

#: TensorBoard tag group of each metric key (others: ``meta/``; ``*_seconds``: ``time/``).
TENSORBOARD_GROUPS = {
    "meta_reward_mean": "reward",
    "adapted_reward_mean": "reward",
    "adaptation_gain": "reward",
    "meta_cost_max": "cost",
    "adapted_cost_max": "cost",
    "unsafe_sample_fraction": "safety",
    "certification": "safety",
    "margin": "safety",
    "dual_status": "safety",
    "adaptation_kl_mean": "adaptation",
    "kl_coef_mean": "adaptation",
}


def flatten_metrics(metrics: Mapping[str, Any], cost_names: Sequence[str] = ()) -> dict[str, float]:
    """The scalars of one ``metrics.jsonl`` line: numbers kept, lists and mappings flattened to
    ``key/name`` (cost vectors named by ``cost_names``), strings (``branch``) as a 0/1 column
    ``branch/constraint``; per-task matrices (``meta_cost_per_task``) are left out."""
    out: dict[str, float] = {}
    names = list(cost_names)

    def put(key: str, value: Any) -> None:
        if isinstance(value, bool):
            out[key] = float(value)
        elif isinstance(value, (int, float)):
            out[key] = float(value)
        elif isinstance(value, Mapping):
            for k, v in value.items():
                put(f"{key}/{k}", v)
        elif isinstance(value, (list, tuple)):
            if any(isinstance(v, (list, tuple, Mapping)) for v in value):
                return  # a matrix (per task): in metrics.jsonl only
            labels = names if len(names) == len(value) else [str(i) for i in range(len(value))]
            for label, v in zip(labels, value):
                put(f"{key}/{label}", v)

    for key, value in metrics.items():
        if key == "branch" and isinstance(value, str):
            out["branch/constraint"] = float(value == "constraint")
            continue
        if key == "iteration":
            continue
        put(key, value)
    return out


def progress_line(metrics: Mapping[str, Any], total: int | None = None) -> str:
    """One line per iteration: iteration, branch, rewards, worst costs, certification, time."""
    import numpy as np

    it = metrics.get("iteration", 0)
    of = f"/{total}" if total else ""
    cert = metrics.get("certification") or {}
    cert_s = "/".join(str(cert.get(k, 0)) for k in ("accepted", "backtracked", "rejected"))
    return (
        f"iter {it + 1:>4}{of}  {metrics.get('branch', ''):<10}  meta R "
        f"{metrics.get('meta_reward_mean', float('nan')):8.3f}  adapted R "
        f"{metrics.get('adapted_reward_mean', float('nan')):8.3f}  max cost "
        f"{np.round(metrics.get('meta_cost_max', []), 2).tolist()}  cert a/b/r {cert_s}  "
        f"{metrics.get('iteration_seconds', 0.0):.1f}s"
    )


def _rows(path: Path) -> list[dict[str, Any]]:
    rows = []
    if not path.exists():
        return rows
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                m = json.loads(line)
            except json.JSONDecodeError:
                break
            if isinstance(m, dict):
                rows.append(m)
    return rows


def _csv_text(rows: list[dict[str, Any]], cost_names: Sequence[str]) -> str:
    flat = [{"iteration": m.get("iteration"), "branch": m.get("branch", "")} for m in rows]
    for f, m in zip(flat, rows):
        f.update(flatten_metrics(m, cost_names))
    columns: list[str] = []
    for f in flat:
        columns += [k for k in f if k not in columns]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(flat)
    return buf.getvalue()


def metrics_csv(run_dir: str | os.PathLike, cost_names: Sequence[str] = ()) -> Path:
    """Write ``run_dir/metrics.csv`` from ``metrics.jsonl`` (atomically); returns its path."""
    run_dir = Path(run_dir)
    path = run_dir / "metrics.csv"
    atomic_write_text(path, _csv_text(_rows(run_dir / "metrics.jsonl"), cost_names))
    return path


class TrainingLogger:
    """The outputs of one training run (see the module docstring).

    Args:
        run_dir: the run directory.
        cost_names: the family's cost names (column names of cost vectors).
        total: the number of iterations (for the progress lines).
        tensorboard: also write TensorBoard event files to ``run_dir/tensorboard``.
        progress: write one line per iteration to stderr (default: when stderr is not a terminal).
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        cost_names: Sequence[str] = (),
        *,
        total: int | None = None,
        tensorboard: bool = False,
        progress: bool | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.cost_names = list(cost_names)
        self.total = total
        self.progress = (not sys.stderr.isatty()) if progress is None else bool(progress)
        self._csv_path = self.run_dir / "metrics.csv"
        self._columns: list[str] | None = None
        # Start from the rows already in metrics.jsonl (a resumed run).
        metrics_csv(self.run_dir, self.cost_names)
        with open(self._csv_path, encoding="utf-8") as f:
            header = f.readline().strip()
        self._columns = header.split(",") if header else None
        self._writer = None
        if tensorboard:
            require("tensorboard", "tensorboard", "TensorBoard logging")
            tb = require("torch.utils.tensorboard", "tensorboard", "TensorBoard logging")
            self._writer = tb.SummaryWriter(log_dir=str(self.run_dir / "tensorboard"))

    def log(self, metrics: Mapping[str, Any]) -> None:
        """Record one iteration's metrics in every output."""
        flat = flatten_metrics(metrics, self.cost_names)
        row = {"iteration": metrics.get("iteration"), "branch": metrics.get("branch", ""), **flat}
        if self._columns is None or any(k not in self._columns for k in row):
            metrics_csv(self.run_dir, self.cost_names)  # new columns: rewrite from the jsonl
            with open(self._csv_path, encoding="utf-8") as f:
                self._columns = f.readline().strip().split(",")
        else:
            with open(self._csv_path, "a", encoding="utf-8", newline="") as f:
                csv.DictWriter(f, fieldnames=self._columns, lineterminator="\n").writerow(row)
        if self._writer is not None:
            step = int(metrics.get("iteration", 0))
            for key, value in flat.items():
                head = key.split("/", 1)[0]
                group = TENSORBOARD_GROUPS.get(head, "meta")
                if head.endswith("_seconds"):
                    group = "time"
                self._writer.add_scalar(f"{group}/{key}", value, step)
            self._writer.flush()
        if self.progress:
            print(progress_line(metrics, self.total), file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
