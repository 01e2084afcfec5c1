"""The meta-iteration part of ``safemeta bench --suite scaling``: the growth exponents are exact
on power laws, a grid point measures time and peak memory, and the subprocess runner returns the
same keys (the benchmark itself is run by ``safemeta bench``, never timed here)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safemeta.experiments import bench_scaling as bs


@pytest.mark.parametrize("b_tasks,b_eps", [(1.0, 1.0), (0.8, 0.5), (1.3, 1.1), (0.0, 2.0)])
def test_exponents_recover_power_laws_exactly(b_tasks, b_eps):
    rng = np.random.default_rng(0)
    c = float(rng.uniform(0.01, 1.0))
    points = {
        f"K={K},E={E}": {
            "iteration_seconds": c * K**b_tasks * E**b_eps,
            "cpu_seconds": 0.7 * c * K**b_eps * E**b_tasks,  # exponents swapped
            "peak_rss_mb": 100.0 + K,
            "peak_increase_mb": 2.0 * K**0.5 * E,
        }
        for K in bs.META_TASK_COUNTS
        for E in bs.META_EPISODES
    }
    out = bs._exponents(points)
    for E in bs.META_EPISODES:
        assert out["exponent_tasks"][str(E)] == pytest.approx(b_tasks, abs=1e-9)
        assert out["exponent_tasks_endpoints"][str(E)] == pytest.approx(b_tasks, abs=1e-9)
        assert out["memory_exponent_tasks"][str(E)] == pytest.approx(0.5, abs=1e-9)
        assert out["cpu_exponent_tasks"][str(E)] == pytest.approx(b_eps, abs=1e-9)
        assert out["seconds"][str(E)]["10"] == pytest.approx(c * 10**b_tasks * E**b_eps)
    for K in bs.META_TASK_COUNTS:
        assert out["exponent_episodes"][str(K)] == pytest.approx(b_eps, abs=1e-9)
        assert out["cpu_exponent_episodes"][str(K)] == pytest.approx(b_tasks, abs=1e-9)
    if b_tasks == b_eps:  # t ∝ (K·E)^b
        assert out["exponent_tasks_x_episodes"] == pytest.approx(b_tasks, abs=1e-9)


def test_exponents_with_a_failed_point_are_nan_not_made_up():
    points = {
        f"K={K},E={E}": {"iteration_seconds": float(K * E)}
        for K in bs.META_TASK_COUNTS
        for E in bs.META_EPISODES
    }
    points["K=100,E=40"] = {"error": "exit code 1", "iteration_seconds": None}
    points["K=30,E=40"] = {"error": "exit code 1", "iteration_seconds": None}
    out = bs._exponents(points)
    assert out["exponent_tasks"]["10"] == pytest.approx(1.0)
    assert math.isnan(out["exponent_tasks"]["40"])  # one point left: no fit
    assert math.isnan(out["exponent_episodes"]["100"])


def test_a_grid_point_measures_time_and_peak_memory():
    spec = {"tasks": "point-circle", "K": 2, "E": 3, "backend": "local", "horizon": 20}
    out = bs.meta_iteration_point({**spec, "repeats": 2})
    assert (out["K"], out["E"], out["horizon"]) == (2, 3, 20)
    assert out["agent_steps_per_batch"] == 2 * 3 * 20
    assert len(out["iteration_seconds_all"]) == 2 and out["iteration_seconds"] > 0
    assert out["parts"]["sampling_seconds"] > 0 and out["parts"]["adaptation_seconds"] > 0
    assert 0 < out["cpu_seconds"] and out["parts"]["workers_cpu_seconds"] == 0
    assert out["peak_rss_mb"] >= out["rss_before_mb"] > 0
    assert -1.0 <= out["peak_increase_mb"] <= out["peak_rss_mb"]  # per iteration, the largest
    assert "workers_peak_rss_mb" not in out


def test_a_grid_point_on_the_process_backend_in_its_own_process():
    # enough work for the workers' CPU clocks (10 ms ticks) to advance: 2 x 10 x 500 steps
    spec = {"tasks": "point-circle", "K": 2, "E": 10, "backend": "process", "horizon": 500}
    out = bs._run_point({**spec, "repeats": 1, "workers": 2})
    assert "error" not in out, out
    assert out["backend"] == "process" and out["iteration_seconds"] > 0
    assert out["workers_peak_rss_mb"] > 0  # the two workers' peaks
    assert out["parts"]["workers_cpu_seconds"] > 0  # the workers' CPU time is counted
    assert out["cpu_seconds"] >= out["parts"]["workers_cpu_seconds"]


def test_meta_iteration_table_formats_every_point():
    points = {
        f"K={K},E={E}": {"iteration_seconds": 0.01 * K * E, "peak_rss_mb": 300.0 + K}
        for K in bs.META_TASK_COUNTS
        for E in bs.META_EPISODES
    }
    entry = {"points": points, **bs._exponents(points)}
    meta = {
        "settings": {
            "algo": "safe-meta-dual",
            "tasks": "point-circle",
            "horizon": 500,
            "repeats": 2,
            "task_counts": list(bs.META_TASK_COUNTS),
            "episodes": list(bs.META_EPISODES),
        },
        "backends": {"local": entry},
        "target": {"met": True, "max_exponent": 1.0},
    }
    text = bs.format_meta_iteration_table(meta)
    assert "40.00 /   400" in text and "1.000" in text and "met" in text


@pytest.mark.skipif(not bs._reset_peak(), reason="needs Linux /proc/self/clear_refs")
def test_peak_memory_sees_a_freed_allocation_and_resets():
    bs._reset_peak()
    before = bs._rss_mb()
    block = np.ones(200 * 2**20 // 8)  # 200 MiB, touched
    del block
    peak = bs._rss_mb(field="VmHWM")
    assert peak - before > 150.0  # the peak saw it although it is freed
    bs._reset_peak()
    assert bs._rss_mb(field="VmHWM") - bs._rss_mb() < 50.0
