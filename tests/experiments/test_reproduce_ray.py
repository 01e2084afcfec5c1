"""``safemeta reproduce --backend ray``: on a two-node ``ray.cluster_utils.Cluster`` that loses a
node mid-grid, the grid gives the same records and run directories as a local run of the same
cells; a killed driver resumes (slow test).

Results are compared with every timing removed (keys with ``seconds`` in their name, and the
record's ``ray`` field: the node that ran the cell).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safemeta._io import atomic_write_json
from safemeta.experiments.reproduce import ray_grid
from safemeta.experiments.reproduce.cells import run_cell
from safemeta.experiments.reproduce.plan import BUDGETS, plan_cells

ray = pytest.importorskip("ray")


def strip(x):
    """A record or result without its timings (and without where, when and under what load
    it ran)."""
    if isinstance(x, dict):
        return {
            k: strip(v)
            for k, v in x.items()
            if "seconds" not in k
            and k not in ("ray", "traceback", "started_utc")
            and not k.startswith("load_average")
        }
    if isinstance(x, list):
        return [strip(v) for v in x]
    return x


def records(out: Path) -> dict[str, dict]:
    return {p.name: json.loads(p.read_text()) for p in sorted((out / "cells").glob("*.json"))}


def run_files(out: Path) -> list[str]:
    """The files of the run directories, but the ones that hold timings (metrics, reports)."""
    skip = ("metrics", "report", "meta_test.json", "events")
    return sorted(
        str(p.relative_to(out))
        for p in (out / "runs").rglob("*")
        if p.is_file() and not p.name.startswith(skip)
    )


def _cells():
    """Four tiny cells: two trainings, a rule cell that reads the first one's run directory,
    and the tabular table."""
    cells = plan_cells(["point-circle"], BUDGETS["tiny"], only=("grid", "rules", "tabular"))
    main = next(c for c in cells if c.kind == "grid" and "safe-meta-dual" in c.id)
    other = next(c for c in cells if c.kind == "grid" and "/maml/" in c.id)
    rule = next(c for c in cells if c.kind == "rules" and c.depends == (main.id,))
    table = next(c for c in cells if c.kind == "tabular")
    return [main, other, rule, table]


def _base(cell):
    return {"id": cell.id, "spec_hash": cell.spec_hash, "estimated_seconds": 0.0}


def _local(cells, out: Path) -> None:
    (out / "cells").mkdir(parents=True)
    for cell in cells:
        result, seconds = run_cell(cell, out, lambda m: None)
        atomic_write_json(
            out / "cells" / cell.file_name,
            {**_base(cell), "status": "ok", "seconds": seconds, "result": result},
        )


@pytest.fixture()
def cluster():
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    try:
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


def test_a_node_removed_mid_grid_gives_the_local_results(tmp_path, cluster):
    cells = _cells()
    _local(cells, tmp_path / "local")

    first = cluster.add_node(num_cpus=1)  # the only node with CPUs: every cell starts there
    cluster.wait_for_nodes()
    out = tmp_path / "ray"
    (out / "cells").mkdir(parents=True)
    seen: list[dict] = []
    nodes = {}

    def finish(cell, record):
        atomic_write_json(out / "cells" / cell.file_name, record)
        seen.append(record)
        if len(seen) == 1:  # mid-grid: the next cell runs on `first`, the others wait
            nodes["first"] = first.node_id
            cluster.remove_node(first)  # the cells left wait (no CPU) and the one running dies
            nodes["removed_at"] = time.time()
            nodes["second"] = cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()

    ray_grid.run_cells_on_ray(cells, out, _base, finish, address=cluster.address, log=print)

    got, want = records(out), records(tmp_path / "local")
    assert set(got) == set(want) and len(got) == 4
    for name in want:
        assert got[name]["status"] == "ok", got[name].get("error")
        assert strip(got[name]) == strip(want[name]), name
    assert run_files(out) == run_files(tmp_path / "local")
    # the first cell ran on the removed node; every later one on the new node, except one that
    # had finished there while the driver was still writing the first record
    assert seen[0]["ray"]["node"] == nodes["first"]
    for r in seen[1:]:
        assert r["ray"]["node"] == nodes["second"].node_id or (
            r["ray"]["node"] == nodes["first"] and r["ray"]["started"] < nodes["removed_at"]
        )
    assert sum(r["ray"]["node"] == nodes["second"].node_id for r in seen) >= 2
    # the rule cell got its source run directory shipped to it (no shared filesystem needed)
    assert got[cells[2].file_name]["result"]["steps"]


def test_cpu_needs_are_declared_and_archives_stay_inside(tmp_path):
    from safemeta.errors import UserError

    cells = _cells()
    assert ray_grid.cell_cpus(cells[0]) == 1 and ray_grid.cell_cpus(cells[3]) == 1
    assert ray_grid.inputs_of(cells[0], tmp_path) == [ray_grid.run_dir_of(cells[0])]
    assert ray_grid.inputs_of(cells[2], tmp_path) == [f"cells/{cells[0].file_name}"]
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / "b" / "x.txt").write_text("hi")
    data = ray_grid.pack(tmp_path, ["a", "missing"])
    ray_grid.unpack(data, tmp_path / "copy")
    assert (tmp_path / "copy" / "a" / "b" / "x.txt").read_text() == "hi"
    import io
    import tarfile

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        info = tarfile.TarInfo("../evil.txt")
        info.size = 1
        tar.addfile(info, io.BytesIO(b"x"))
    with pytest.raises(UserError, match="outside"):
        ray_grid.unpack(buf.getvalue(), tmp_path / "copy")


@pytest.mark.slow
def test_a_killed_driver_resumes_on_a_cluster_that_lost_a_node(tmp_path, cluster):
    """The CLI end to end: the driver is killed (SIGKILL) after its first cells and a node is
    removed; the same command run again finishes the grid, equal to a local run."""
    a = cluster.add_node(num_cpus=1)
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    args = ["--scenarios", "point-circle", "--budget", "tiny", "--only", "grid,rules"]
    exe = [str(Path(sys.executable).parent / "safemeta"), "reproduce", *args]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    local = subprocess.run(
        [*exe, "--out", str(tmp_path / "local")], env=env, capture_output=True, timeout=600
    )
    assert local.returncode == 0, local.stderr.decode()[-2000:]
    out = tmp_path / "ray"
    cmd = [*exe, "--out", str(out), "--backend", "ray", "--address", cluster.address]
    driver = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and len(list((out / "cells").glob("*.json"))) < 2:
        time.sleep(0.2)
    os.kill(driver.pid, signal.SIGKILL)
    driver.wait()
    cluster.remove_node(a)
    done_before = len(records(out))
    assert 2 <= done_before < len(records(tmp_path / "local"))
    again = subprocess.run(cmd, env=env, capture_output=True, timeout=600)
    log = again.stderr.decode()
    assert again.returncode == 0, log[-2000:]
    assert f"{done_before} cells already done" in log
    got, want = records(out), records(tmp_path / "local")
    assert set(got) == set(want)
    for name in want:
        assert strip(got[name]) == strip(want[name]), name
    assert run_files(out) == run_files(tmp_path / "local")
