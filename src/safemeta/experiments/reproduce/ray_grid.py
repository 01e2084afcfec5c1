"""The grid on Ray (``safemeta reproduce --backend ray``): every cell is one Ray task.

The driver (the machine that runs ``safemeta reproduce``) keeps ``OUT``; the cluster's nodes
need no shared filesystem. For each unfinished cell whose inputs have finished, the driver
submits :func:`run_remote` with the cell and a tar archive of what the cell reads from ``OUT``
(:func:`inputs_of`: a training cell's own run directory when an earlier invocation left
checkpoints there, so that it resumes from them; the record and run directory of the cell a
``rules`` / ``lambda`` / ``trajectories`` cell reads). The task runs the cell exactly as the
local runner does (:func:`~.cells.run_cell`), in a scratch copy of that part of ``OUT`` on its
node, and returns the cell's result with an archive of what it wrote (:func:`outputs_of`: a
training cell's run directory). The driver unpacks the archive into ``OUT`` and writes the
cell's record atomically, as a local run does; so the records, run directories and report are
the same as those of a local run of the same cells (timings aside, and a ``ray`` field in the
record: the node that ran it).

- **CPU need**: each task declares ``num_cpus`` = the cell's ``torch_threads`` (1 by default;
  :func:`cell_cpus`), so Ray never runs more cells on a node than it has CPUs.
- **A node that dies**: Ray resubmits the cell's task elsewhere (``max_retries`` =
  :data:`RETRIES` system failures; an exception raised by the cell itself is not retried but
  recorded as the cell's failure, as locally). A cell whose retries are all used up is recorded
  as ``failed`` with the Ray error, and the next invocation runs it again.
- **A driver that dies**: its tasks die with it (Ray ties a task to its owner). Every cell that
  finished before has its record in ``OUT``, so the same command resumes with the cells left;
  a training cell that was running restarts from the checkpoints the driver holds (none from a
  node's scratch copy: those are returned only when the cell finishes).

Ray is the ``ray`` extra, imported only here.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from safemeta.errors import UserError

#: How many times Ray resubmits a cell whose worker or node died (system failures only).
RETRIES = 3

#: Cell kinds that train a run directory of their own under ``OUT/runs/``.
TRAINING_KINDS = ("grid", "frontier", "delta")


def cell_cpus(cell) -> int:
    """The CPUs a cell's task declares: its config's ``torch_threads`` (at least 1)."""
    config = cell.spec.get("config") or {}
    return max(1, int(config.get("torch_threads") or 1))


def run_dir_of(cell) -> str | None:
    """A training cell's run directory, relative to ``OUT`` (as :func:`~.cells.run_train`)."""
    if cell.kind not in TRAINING_KINDS:
        return None
    return "runs/" + cell.id.removeprefix("train/").removeprefix("delta/")


def pack(root: Path, paths: list[str]) -> bytes:
    """A gzip tar archive of ``paths`` (files or directories, relative to ``root``; missing
    ones are left out)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for rel in paths:
            path = root / rel
            if path.exists():
                tar.add(path, arcname=rel)
    return buf.getvalue()


def unpack(data: bytes, root: Path) -> None:
    """Extract an archive of :func:`pack` under ``root`` (regular files and directories only,
    inside ``root``); a file that exists is replaced by a rename, never half-written."""
    root = Path(root)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        for member in tar.getmembers():
            target = (root / member.name).resolve()
            if not target.is_relative_to(root.resolve()) or not (member.isfile() or member.isdir()):
                raise UserError(f"refusing to unpack '{member.name}' outside {root}")
            if member.isdir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            src = tar.extractfile(member)
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
            with os.fdopen(fd, "wb") as f:
                f.write(src.read())
            os.replace(tmp, target)


def inputs_of(cell, out: Path) -> list[str]:
    """What the cell reads from ``OUT`` (relative paths): see the module docstring."""
    paths = []
    own = run_dir_of(cell)
    if own is not None:
        paths.append(own)
    for dep in cell.depends:
        rec = f"cells/{dep.replace('/', '__')}.json"
        paths.append(rec)
        try:
            record = json.loads((out / rec).read_text(encoding="utf-8"))
            run_dir = (record.get("result") or {}).get("run_dir")
        except (OSError, ValueError):
            run_dir = None
        if run_dir:
            paths.append(run_dir)
    return paths


def outputs_of(cell, result: dict[str, Any]) -> list[str]:
    """What the cell wrote that the driver keeps (relative paths): a training cell's run dir."""
    run_dir = result.get("run_dir") if isinstance(result, dict) else None
    return [run_dir] if cell.kind in TRAINING_KINDS and run_dir else []


def run_remote(cell, inputs: bytes) -> dict[str, Any]:
    """The body of a cell's Ray task: run the cell in a scratch ``OUT`` holding ``inputs``.

    Returns ``{"status": "ok", "result", "seconds", "outputs", "log", "node", "started"}``, or
    for a cell that raised the failure fields of :func:`~.cells.failure_fields` instead of
    ``result`` / ``outputs`` (so Ray retries only a dead worker or node, never a failing cell).
    """
    import ray

    from safemeta.experiments.reproduce.cells import failure_fields, run_cell

    started = time.time()
    node = ray.get_runtime_context().get_node_id()
    lines: list[str] = []
    with tempfile.TemporaryDirectory(prefix="safemeta-cell-") as tmp:
        work = Path(tmp)
        unpack(inputs, work)
        (work / "cells").mkdir(exist_ok=True)
        t0 = time.perf_counter()
        try:
            result, seconds = run_cell(cell, work, lines.append)
        except Exception as exc:  # noqa: BLE001 - recorded by the driver, as locally
            return {
                **failure_fields(exc, time.perf_counter() - t0),
                "log": lines,
                "node": node,
                "started": started,
            }
        outputs = pack(work, outputs_of(cell, result))
    return {
        "status": "ok",
        "result": result,
        "seconds": seconds,
        "outputs": outputs,
        "log": lines,
        "node": node,
        "started": started,
    }


def connect(address: str | None):
    """``ray`` connected to ``address`` (None: a private local cluster with this machine's
    CPUs); returns ``(ray, owns)`` with ``owns`` True when this call started the connection."""
    from safemeta.rollouts.backends.ray_backend import _ray, init_ray

    ray = _ray()
    if ray.is_initialized():
        return ray, False
    init_ray(address, os.cpu_count() or 1)
    return ray, True


def run_cells_on_ray(
    todo: list,
    out: Path,
    base_record: Callable[[Any], dict[str, Any]],
    finish: Callable[[Any, dict[str, Any]], None],
    *,
    address: str | None = None,
    log: Callable[[str], None] = print,
    retries: int = RETRIES,
) -> None:
    """Run ``todo`` as Ray tasks; ``finish(cell, record)`` writes each record as it arrives.

    A cell is submitted once every cell it depends on that is also in ``todo`` has finished (a
    dependency outside ``todo`` is read as it is, and a missing or failed one fails the cell
    with the local runner's message). ``base_record(cell)`` gives the record's common fields.
    """
    ray, owns = connect(address)
    unfinished = {c.id for c in todo}
    try:
        task = ray.remote(run_remote)
        cpus = ray.cluster_resources().get("CPU", 0.0)
        log(
            f"Ray cluster at {ray.get_runtime_context().gcs_address}: {cpus:g} CPUs; "
            f"{len(todo)} cells as Ray tasks (retried up to {retries} times if a node dies)"
        )
        for cell in todo:
            if cell_cpus(cell) > cpus:
                raise UserError(
                    f"cell {cell.id} needs {cell_cpus(cell)} CPUs and the Ray cluster has "
                    f"{cpus:g}; lower torch_threads or add nodes"
                )
        waiting = list(todo)
        pending: dict[Any, tuple[Any, float]] = {}
        while waiting or pending:
            ready = [c for c in waiting if not (set(c.depends) & unfinished)]
            for cell in ready:
                waiting.remove(cell)
                ref = task.options(
                    num_cpus=cell_cpus(cell), max_retries=int(retries), retry_exceptions=False
                ).remote(cell, pack(out, inputs_of(cell, out)))
                pending[ref] = (cell, time.perf_counter())
                log(f"submitted {cell.kind:<14} {cell.id}  ({cell_cpus(cell)} CPU)")
            if not pending:  # pragma: no cover - a dependency cycle (the plan has none)
                raise UserError("cells wait on each other: " + ", ".join(c.id for c in waiting))
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                cell, t0 = pending.pop(ref)
                record = base_record(cell)
                try:
                    payload = ray.get(ref)
                except ray.exceptions.RayError as exc:  # its node died more than `retries` times
                    from safemeta.experiments.reproduce.cells import failure_fields

                    record.update(failure_fields(exc, time.perf_counter() - t0))
                else:
                    for line in payload.pop("log", []):
                        log(line)
                    outputs = payload.pop("outputs", b"")
                    if outputs:
                        unpack(outputs, out)
                    record["ray"] = {
                        "node": payload.pop("node"),
                        "started": payload.pop("started"),
                    }
                    record.update(payload)
                unfinished.discard(cell.id)
                finish(cell, record)
    except KeyboardInterrupt:
        log(
            f"interrupted with {len(unfinished)} cells unfinished; run the same command again "
            "to resume"
        )
        raise
    finally:
        if owns:
            ray.shutdown()
