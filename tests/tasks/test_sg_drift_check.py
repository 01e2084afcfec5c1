"""The drift check of ``scripts/record_sg_reference.py --check`` (run by CI in the 3.10 step).

It must pass a recording of the same Safety-Gymnasium stack made on another CPU (rounding
separates the chaotic trajectories after 1 to 180 steps) and fail on changes of the semantics.
The real cross-CPU case is measured in the script's docstring; here the recorded fixture is
compared with perturbed copies of itself.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

import record_sg_reference as rec  # noqa: E402


@pytest.fixture(scope="module")
def fixture():
    data = np.load(rec.FIXTURE)
    meta = json.loads(str(data["__meta__"]))
    return {k: data[k] for k in data.files if k != "__meta__"}, meta


def _problems(fixture, change=None, meta_change=None):
    arrays, meta = fixture
    arrays = {k: v.copy() for k, v in arrays.items()}
    meta = json.loads(json.dumps(meta))
    if change is not None:
        change(arrays)
    if meta_change is not None:
        meta_change(meta)
    return rec.compare(rec.FIXTURE, arrays, meta)


def test_the_fixture_against_itself_has_no_drift(fixture):
    assert _problems(fixture) == []


def test_rounding_level_changes_and_separated_trajectories_pass(fixture):
    def change(arrays):
        rng = np.random.default_rng(0)
        for k in list(arrays):
            if k.endswith("/start"):
                arrays[k] = arrays[k] + 1e-12
            if k.endswith("/xy") and "random/0" in k:
                # the trajectory separates half way: the tail is another path entirely
                xy = arrays[k]
                xy[xy.shape[0] // 2 :] += 0.5
                r = k[: -len("xy")] + "reward"
                arrays[r][xy.shape[0] // 2 :] = rng.permutation(arrays[r][xy.shape[0] // 2 :])

    assert _problems(fixture, change) == []


@pytest.mark.parametrize(
    "what",
    [
        "reward_scaled",
        "cost_every_step",
        "start_moved",
        "reset_obs",
        "first_goal",
        "shape",
        "random_mean",
    ],
)
def test_semantic_changes_are_reported(fixture, what):
    def change(arrays):
        for k in list(arrays):
            if what == "reward_scaled" and k.endswith("/reward"):
                arrays[k] = arrays[k] * 1.5 + 0.02
            elif (
                what == "cost_every_step"
                and "point-circle/stock/straight" in k
                and k.endswith("/cost_sum")
            ):
                arrays[k] = 1.0 - arrays[k]
            elif what == "start_moved" and k.endswith("/start"):
                arrays[k] = arrays[k] + 1e-3
            elif what == "reset_obs" and k.endswith("/obs"):
                arrays[k][0, -1] += 0.1
            elif what == "first_goal" and k.endswith("/goals") and arrays[k].size:
                arrays[k][0] += 1
            elif what == "shape" and k.endswith("/obs"):
                arrays[k] = arrays[k][:, :-1]
            elif what == "random_mean" and "/random/" in k and k.endswith("/cost_sum"):
                # after separation (xy moved), so only the pooled statistical test can see it
                arrays[k] = np.ones_like(arrays[k])
                xy = k[: -len("cost_sum")] + "xy"
                arrays[xy] = arrays[xy] + 1.0

    assert _problems(fixture, change) != []


def test_a_version_change_is_reported(fixture):
    arrays, meta = fixture
    recorded = dict(meta, versions={"mujoco": "2.3.3"})
    here = dict(meta, versions={"mujoco": "3.0.0"})
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.npz"
        rec.save(path, arrays, recorded)
        assert rec.compare(path, arrays, recorded) == []
        problems = rec.compare(path, arrays, here)
    assert any("package versions differ" in p for p in problems)
