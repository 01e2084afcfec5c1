"""Provenance of a reproduction report: the raw cell records, the commits and the load.

``raw/cells.json.gz`` keeps every finished cell's record (per task, per step, per seed), so that
every number of the report can be checked; the header says which commits the cells ran at and
under what load (timings from different loads are not comparable).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def write_raw(records: dict[str, dict | None], out_dir: Path) -> Path:
    """Every cell record (per task, per step, per seed) as ``raw/cells.json.gz`` (atomic)."""
    import gzip
    import json
    import os
    import tempfile

    raw_dir = out_dir / "raw"
    raw_dir.mkdir(exist_ok=True)
    path = raw_dir / "cells.json.gz"
    body = json.dumps({k: v for k, v in sorted(records.items()) if v}, sort_keys=True)
    fd, tmp = tempfile.mkstemp(dir=raw_dir, suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(gzip.compress(body.encode("utf-8"), mtime=0))
    os.replace(tmp, path)
    return path


def cell_provenance(records: dict[str, dict | None]) -> dict[str, Any]:
    """The commits the finished cells ran at (cells per commit) and their load averages."""
    commits: dict[str, int] = {}
    loads = []
    for rec in records.values():
        if not rec:
            continue
        c = rec.get("commit") or "not recorded"
        commits[c] = commits.get(c, 0) + 1
        for key in ("load_average_start", "load_average_end"):
            if rec.get(key):
                loads.append(float(rec[key][0]))
    return {
        "commits": commits,
        "load_average_1min": [min(loads), max(loads)] if loads else None,
    }


def provenance_words(prov: dict[str, Any], raw: Path) -> str:
    commits = prov["commits"]
    parts = [
        f"The cells ran at {len(commits)} commit(s): "
        + ", ".join(f"{c} ({n} cells)" for c, n in commits.items())
        + "."
    ]
    if prov["load_average_1min"]:
        lo, hi = prov["load_average_1min"]
        varied = hi > 1.5 * max(lo, 1.0)
        parts.append(
            f"1-minute load average at the cells' start and end: {lo:.2f}–{hi:.2f}"
            + ("; timings from different loads are not comparable." if varied else ".")
        )
    else:
        parts.append("The cells' load was not recorded: their timings are not comparable.")
    parts.append(f"Every cell's raw record (per task, step and seed): `{raw}`.")
    return " ".join(parts)
