"""The grid runner: estimate, run every unfinished cell, record failures, resume, report.

Layout of ``OUT`` (``--out``):

- ``cells/<id>.json``: one record per finished (or failed) cell, written atomically when the cell
  ends: ``{"id", "kind", "scenario", "status": "ok" | "failed" | "unavailable", "spec",
  "spec_hash", "seconds", "estimated_seconds", "result" | "error"}``;
- ``runs/<scenario>/<algo>/<setting>/s<seed>/``: the run directories of the training cells (their
  checkpoints make an interrupted training resume where it stopped);
- ``.reproduce.lock``: one ``reproduce`` at a time per ``OUT``.

A cell whose record says ``ok`` with the same ``spec_hash`` (or a spec that differs only in
the cell's role, :func:`~.plan.same_result_spec`) is skipped; a failed cell is tried
again on the next invocation; a cell whose spec changed (another budget, a knob key that now
exists) runs again. The report (``index.html``, ``report.md``, figures, ``summary.json``) is
rebuilt from the records at the end of every invocation, listing every cell that did not finish.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from safemeta._io import atomic_write_json
from safemeta.errors import UserError
from safemeta.experiments.reproduce import estimate as est
from safemeta.experiments.reproduce.cells import failure_fields
from safemeta.experiments.reproduce.plan import (
    ALGORITHMS,
    BUDGETS,
    KINDS,
    Cell,
    plan_cells,
    same_result_spec,
)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cell_path(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.file_name


def read_record(out: Path, cell: Cell) -> dict[str, Any] | None:
    path = cell_path(out, cell)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def is_done(record: dict[str, Any] | None, cell: Cell) -> bool:
    """A finished cell: its record is ``ok`` with the cell's spec hash, or with a spec that
    differs only in the cell's role (:func:`~.plan.same_result_spec`: e.g. a frontier setting
    that became the main grid's default keeps its result)."""
    if not record or record.get("status") != "ok":
        return False
    return record.get("spec_hash") == cell.spec_hash or same_result_spec(record.get("spec"), cell)


def format_seconds(s: float) -> str:
    if s != s:  # nan
        return "?"
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


def estimate_table(cells: list[Cell], budget, out: Path | None) -> tuple[str, dict[str, Any]]:
    """The estimate printed before a run: cells and seconds per kind, done vs to run."""
    rows: dict[str, dict[str, float]] = {}
    unknown: set[str] = set()
    for cell in cells:
        seconds, exact = est.cell_seconds(cell, budget)
        if not exact:
            unknown.add(cell.kind if cell.scenario == "tabular" else cell.scenario)
        record = read_record(out, cell) if out is not None else None
        r = rows.setdefault(cell.kind, {"cells": 0, "done": 0, "seconds": 0.0, "todo": 0.0})
        r["cells"] += 1
        r["seconds"] += seconds
        if is_done(record, cell):
            r["done"] += 1
        else:
            r["todo"] += seconds
    total = sum(r["seconds"] for r in rows.values())
    todo = sum(r["todo"] for r in rows.values())
    lines = [
        f"safemeta reproduce: budget '{budget.name}', {len(cells)} cells; estimated compute "
        f"{format_seconds(total)} in all, {format_seconds(todo)} still to run ("
        "rates: " + ("OUT/rates.json" if est.MEASURED else "built in, measured on 2 cores") + ")",
        f"{'kind':<15} {'cells':>6} {'done':>6} {'estimate':>10} {'to run':>10}",
    ]
    for kind in KINDS:
        if kind in rows:
            r = rows[kind]
            lines.append(
                f"{kind:<15} {int(r['cells']):>6} {int(r['done']):>6} "
                f"{format_seconds(r['seconds']):>10} {format_seconds(r['todo']):>10}"
            )
    if unknown:
        lines.append(
            "guessed (no measured rate: a family's sampling is assumed "
            f"{est.UNMEASURED_SLOWDOWN:g}x slower than its kinematic stand-in): "
            + ", ".join(sorted(unknown))
        )
    return "\n".join(lines), {"total_seconds": total, "todo_seconds": todo, "per_kind": rows}


def _load_average() -> list[float] | None:
    """The 1, 5 and 15-minute load averages of this machine (None where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _commit() -> str:
    try:
        root = Path(__file__).resolve().parents[4]
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if out.returncode == 0:
            return out.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


def machine() -> dict[str, Any]:
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def reproduce(
    scenarios: list[str],
    *,
    budget: str = "small",
    seeds: int | None = None,
    out: str | Path = "runs/reproduce",
    report_dir: str | Path | None = None,
    dry_run: bool = False,
    only: tuple[str, ...] = KINDS,
    command: str | None = None,
    shard: tuple[int, int] | None = None,
    log=_stderr,
    report_only: bool = False,
    backend: str = "local",
    address: str | None = None,
    algorithms: tuple[str, ...] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the grid and write the report; see the module docstring.

    Returns ``{"estimate": ..., "cells": {id: status}, "failed": [ids of this run's cells that
    did not finish], "not_finished": [all such ids], "report": path}`` (``report`` is ``None``
    for a dry run).

    ``shard = (i, n)`` runs only the cells whose position in the plan is i mod n (several
    machines sharing ``out``, e.g. the nodes of a cluster, each run one shard; a cell whose input
    is in another shard not yet finished fails and is retried by the next run). Each shard holds
    its own lock; the report is written by every run from whatever cells have finished.
    ``report_only``: run no cell, only write the report (e.g. after interrupting the shards).

    ``algorithms``: the learners of the grid (``None``: the paper's four; e.g. add
    ``safe-pce``), see :func:`~.plan.parse_algorithms`.

    ``backend``: ``local`` (one cell after the other in this process) or ``ray`` (every cell a
    Ray task on the cluster at ``address``: ``None`` starts a private local one, ``auto`` or
    ``HOST:PORT`` joins a running one; see :mod:`.ray_grid`). The records, run directories
    and report are the same on both, timings aside.
    """
    if backend not in ("local", "ray"):
        raise UserError(f"unknown grid backend '{backend}'; choose local or ray")
    if address is not None and backend != "ray":
        raise UserError("--address is only used with --backend ray; add --backend ray")
    if budget not in BUDGETS:
        raise UserError(f"unknown budget '{budget}'; choose from {', '.join(BUDGETS)}")
    b = BUDGETS[budget]
    cells = plan_cells(scenarios, b, seeds, only, algorithms=algorithms or ALGORITHMS)
    mine = cells
    if shard is not None:
        i, n = shard
        if not (n >= 1 and 0 <= i < n):
            raise UserError(f"--shard must be I/N with 0 <= I < N, got {i}/{n}")
        mine = [c for k, c in enumerate(cells) if k % n == i]
    if report_only:
        mine = []
    out = Path(out)
    est.load_measured(out / "rates.json")
    text, estimate = estimate_table(cells, b, out)
    log(text)
    if dry_run:
        return {"estimate": estimate, "cells": {c.id: "planned" for c in cells}, "report": None}
    from safemeta.experiments.reproduce.cells import run_cell
    from safemeta.experiments.runs.compare import _lock

    out.mkdir(parents=True, exist_ok=True)
    (out / "cells").mkdir(exist_ok=True)
    started = time.time()
    statuses: dict[str, str] = {}
    actual = predicted = 0.0
    lock = "reproduce" if shard is None else f"reproduce-{shard[0]}of{shard[1]}"
    if report_only:
        lock = "reproduce-report"
    with _lock(out, lock):
        todo = [c for c in mine if not is_done(read_record(out, c), c)]
        remaining = sum(est.cell_seconds(c, b)[0] for c in todo)
        log(f"{len(mine) - len(todo)} cells already done; running {len(todo)}")

        def base_record(cell: Cell) -> dict[str, Any]:
            return {
                "id": cell.id,
                "kind": cell.kind,
                "scenario": cell.scenario,
                "spec": cell.spec,
                "spec_hash": cell.spec_hash,
                "estimated_seconds": est.cell_seconds(cell, b)[0],
                "budget": b.name,
                # where and under what load the cell ran (its timings are comparable only with
                # cells of the same commit, machine and load)
                "commit": _commit(),
                "started_utc": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                "load_average_start": _load_average(),
            }

        def finish(cell: Cell, record: dict[str, Any]) -> None:
            """Write a finished cell's record (atomically) and log the progress."""
            nonlocal actual, predicted, remaining
            record["load_average_end"] = _load_average()
            atomic_write_json(cell_path(out, cell), record)
            statuses[cell.id] = record["status"]
            guess = record["estimated_seconds"]
            actual += record["seconds"]
            predicted += guess
            remaining -= guess
            scale = actual / predicted if predicted > 0 else 1.0
            word = "ok" if record["status"] == "ok" else record["status"].upper()
            extra = "" if record["status"] == "ok" else f": {record['error'][:300]}"
            where = f" on {record['ray']['node'][:8]}" if "ray" in record else ""
            log(
                f"    {word}{where} in {format_seconds(record['seconds'])}{extra} ({cell.id}); "
                f"remaining ≈ {format_seconds(max(remaining, 0.0) * scale)} (estimates × "
                f"{scale:.2f} so far)"
            )

        if backend == "ray":
            from safemeta.experiments.reproduce.ray_grid import run_cells_on_ray

            run_cells_on_ray(todo, out, base_record, finish, address=address, log=log)
        else:
            for n, cell in enumerate(todo, 1):
                record = base_record(cell)
                log(
                    f"[{n}/{len(todo)}] {cell.kind:<14} {cell.id}  (estimate "
                    f"{format_seconds(record['estimated_seconds'])})"
                )
                t0 = time.perf_counter()
                try:
                    result, seconds = run_cell(cell, out, log)
                    record.update(status="ok", seconds=seconds, result=result)
                except KeyboardInterrupt:
                    log(f"interrupted in cell {cell.id}; run the same command again to resume")
                    raise
                except Exception as exc:  # noqa: BLE001 - every failure is recorded, never hidden
                    record.update(failure_fields(exc, time.perf_counter() - t0))
                finish(cell, record)
    records = {c.id: read_record(out, c) for c in cells}
    for cid, rec in records.items():
        statuses.setdefault(cid, rec.get("status", "missing") if rec else "missing")
    mine_ids = {c.id for c in mine}
    failed = [cid for cid, s in statuses.items() if s != "ok" and cid in mine_ids]
    not_finished = [cid for cid, s in statuses.items() if s != "ok"]
    from safemeta.experiments.reproduce.report import write_report

    meta = {
        "budget": b.name,
        "budget_settings": {k: v for k, v in vars(b).items()},
        "scenarios": scenarios,
        "seeds": seeds if seeds is not None else b.seeds,
        "only": list(only),
        "shard": list(shard) if shard else None,
        "grid_backend": backend,
        "report_only": bool(report_only),
        "command": command,
        "commit": _commit(),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "wall_seconds_this_invocation": time.time() - started,
        "compute_seconds_all_cells": sum(
            float(r.get("seconds", 0.0)) for r in records.values() if r
        ),
        "estimate": estimate,
    }
    report = write_report(
        cells, records, meta, Path(report_dir) if report_dir else out / "report", log
    )
    if failed:
        log(f"{len(failed)} cell(s) did not finish: " + ", ".join(failed))
    if len(not_finished) > len(failed):
        log(f"{len(not_finished) - len(failed)} cell(s) of other shards have not finished yet")
    log(f"report: {report}")
    return {
        "estimate": estimate,
        "cells": statuses,
        "failed": failed,
        "not_finished": not_finished,
        "report": str(report),
    }


def measure_rates_into(scenarios: list[str], out: str | Path, log=_stderr) -> Path:
    """``--measure-rates``: measure the estimate's rates here for the registered scenarios (and
    the stand-ins of the faithful ones when those are not registered) into ``OUT/rates.json``."""
    from safemeta import tasks
    from safemeta.experiments.reproduce.plan import STAND_IN_OF

    known = set(tasks.registered())
    stand_in = {v: k for k, v in STAND_IN_OF.items()}
    fams = []
    for s in scenarios:
        fam = s if s in known else stand_in.get(s)
        if fam and fam not in fams:
            fams.append(fam)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "rates.json"
    previous = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
    for fam in fams:
        previous.update(est.measure_rates([fam], log=log))
        atomic_write_json(path, previous)
    log(f"wrote {path} ({', '.join(fams)}); later estimates in this --out use it")
    return path
