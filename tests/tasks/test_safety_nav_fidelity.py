"""The ``safety-*`` families against the real Safety-Gymnasium 1.0.0 (recorded reference rollouts).

The fixture ``tests/fixtures/sg_reference.npz`` is recorded in the Python 3.10 environment by
``scripts/record_sg_reference.py`` (CI's 3.10 step re-records it and fails on drift). Each case
is replayed here with the start Safety-Gymnasium drew (``safemeta.tasks.safety_nav.fidelity``)
and the same public controller (``safemeta.tasks.safety_nav.reference``). Targets (issue 11):

- every deterministic controller: reward sum and cost sum within 5 % of Safety-Gymnasium's;
- the seeded random controller: per-step mean reward and cost within three standard errors;
- observations: the same dimension, and the same content where the state is the same (the reset
  observation; along the trajectory while the positions agree to 1e-6 m).

Cases that miss a target are marked ``xfail(strict=True)`` with the measured numbers, so that
they are reported, not hidden, and a fix shows up as an unexpected pass. Print the whole table with
``python -m safemeta.tasks.safety_nav.fidelity``.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from safemeta.tasks import make  # noqa: E402
from safemeta.tasks.safety_nav import fidelity  # noqa: E402

DATA, META = fidelity.load()
CASES = META["cases"]

# Measured misses (see the family docs): why each one misses.
KNOWN_MISSES = {
    ("safety-car-circle-hazard", "straight", 0): (
        "reward sum -1.49 vs -1.35 (the sum of a near-zero-mean reward; the Car's wheel contacts "
        "diverge after ~70 steps, MuJoCo 4.0 vs 2.3.3)"
    ),
    ("safety-point-button", "lidar", 0): (
        "cost 31 (numpy engine) / 29 (mujoco) vs 82; reward 22.23 / 22.18 vs 21.36 is within "
        "5 %: at step 346 the closed-loop follower passes a hazard 3 cm apart (chaotic turn "
        "servo), 0.6 cm outside it here and 3.6 cm inside it in Safety-Gymnasium, for 36 steps"
    ),
    ("safety-point-button", "circling", 0): (
        "the arc runs along a button and a hazard: after contact with the button (step ~50) the "
        "trajectories separate (2 m); reward -2.46 (numpy engine) / -0.57 (mujoco) vs -1.85, "
        "cost 43 / 45 vs 57"
    ),
}
CAR_ACCELEROMETER = slice(0, 3)
"""The Car starts with its wheels exactly touching the floor (distance 0): whether the first forward
pass counts a contact is decided by rounding, differently across MuJoCo versions *and CPUs*
(Safety-Gymnasium 1.0.0 itself gave 4.3 m/s^2 on the CPU that recorded the fixture and 1e-17 on
another; ``scripts/record_sg_reference.py``). The Car's reset accelerometer is not compared."""


def _id(case):
    return "{family}-{task}-{controller}-{episode}".format(**case)


@pytest.fixture(scope="module")
def replays():
    return {_id(c): fidelity.replay(DATA, META, c) for c in CASES}


def _within(ours: float, sg: float, rel: float = 0.05, floor: float = 1e-6) -> bool:
    return abs(ours - sg) <= rel * abs(sg) + floor


DETERMINISTIC = [c for c in CASES if c["controller"] != "random"]


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(
            c,
            id=_id(c),
            marks=[pytest.mark.xfail(strict=True, reason=KNOWN_MISSES[k])]
            if (k := (c["family"], c["controller"], c["episode"])) in KNOWN_MISSES
            else [],
        )
        for c in DETERMINISTIC
    ],
)
def test_deterministic_controllers_match_reward_and_cost_sums(case, replays):
    r = replays[_id(case)]
    rs, ro = r["sg/reward"].sum(), r["ours/reward"].sum()
    cs, co = r["sg/cost_sum"].sum(), r["ours/cost_sum"].sum()
    assert _within(ro, rs), f"reward sum {ro:.3f} vs Safety-Gymnasium {rs:.3f}"
    assert _within(co, cs), f"cost sum {co:.0f} vs Safety-Gymnasium {cs:.0f}"


TWO_ENGINES = ("safety-point-circle", "safety-point-button")
"""The families with a numpy engine (their default) and ``engine="mujoco"``."""


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(
            c,
            id=_id(c),
            marks=[pytest.mark.xfail(strict=True, reason=KNOWN_MISSES[k])]
            if (k := (c["family"], c["controller"], c["episode"])) in KNOWN_MISSES
            else [],
        )
        for c in DETERMINISTIC
        if c["family"] in TWO_ENGINES
    ],
)
def test_the_mujoco_engine_matches_too(case):
    """The default numpy engines and ``engine="mujoco"`` meet the 5 % target on the same cases."""
    r = fidelity.replay(DATA, META, case, engine="mujoco")
    assert _within(r["ours/reward"].sum(), r["sg/reward"].sum())
    assert _within(r["ours/cost_sum"].sum(), r["sg/cost_sum"].sum())


@pytest.mark.parametrize("family", TWO_ENGINES)
def test_random_controller_on_the_mujoco_engine_too(family):
    cases = [c for c in CASES if c["family"] == family and c["controller"] == "random"]
    reps = [fidelity.replay(DATA, META, c, engine="mujoco") for c in cases]
    for field in ("reward", "cost_sum"):
        sg = np.concatenate([r[f"sg/{field}"] for r in reps])
        ours = np.concatenate([r[f"ours/{field}"] for r in reps])
        se = np.sqrt(sg.var(ddof=1) / sg.size + ours.var(ddof=1) / ours.size)
        assert abs(sg.mean() - ours.mean()) <= 3.0 * se + 1e-12


@pytest.mark.parametrize("family", sorted({c["family"] for c in CASES}))
def test_random_controller_per_step_means_within_three_standard_errors(family, replays):
    cases = [c for c in CASES if c["family"] == family and c["controller"] == "random"]
    assert len(cases) >= 3
    for field in ("reward", "cost_sum"):
        sg = np.concatenate([replays[_id(c)][f"sg/{field}"] for c in cases])
        ours = np.concatenate([replays[_id(c)][f"ours/{field}"] for c in cases])
        se = np.sqrt(sg.var(ddof=1) / sg.size + ours.var(ddof=1) / ours.size)
        gap = abs(sg.mean() - ours.mean())
        assert gap <= 3.0 * se + 1e-12, f"{field}: per-step mean gap {gap:.2e} > 3 SE {se:.2e}"


@pytest.mark.parametrize("case", CASES, ids=_id)
def test_observations_have_the_same_dimension_and_content(case, replays):
    r = replays[_id(case)]
    fam = make(case["family"])
    assert r["ours/obs"].shape == r["sg/obs"].shape
    assert r["sg/obs"].shape[1] == fam.obs_dim
    cols0 = np.ones(fam.obs_dim, dtype=bool)
    if "car" in case["family"]:
        cols0[CAR_ACCELEROMETER] = False
    np.testing.assert_allclose(r["ours/obs"][0][cols0], r["sg/obs"][0][cols0], atol=1e-5, rtol=1e-5)
    # Along the trajectory, while the positions agree to 1 mm: the velocimeter, magnetometer and
    # lidars agree. The accelerometer and gyro are not compared there: Safety-Gymnasium's Point
    # turn servo is numerically unstable at its time step (kv·gear²·dt / I_zz ≈ 6.3 > 2), so the
    # turn rate chatters between the servo's force limits in MuJoCo 2.3.3 and 4.0 alike, and the
    # chaotic map amplifies rounding differences (measured: up to 1.3 rad/s and 26 m/s² apart
    # while the positions agree to 1 mm); the Car's caster ball behaves likewise.
    cols = np.r_[3:6, 9:12, (24 if "car" in case["family"] else 12) : fam.obs_dim]
    xy_gap = np.abs(r["ours/xy"] - r["sg/xy"]).max(axis=1)
    compared = 0
    for j, step in enumerate(META["obs_steps"][1:], start=1):
        if step <= len(xy_gap) and xy_gap[:step].max() < 1e-3:
            np.testing.assert_allclose(r["ours/obs"][j][cols], r["sg/obs"][j][cols], atol=0.1)
            compared += 1
    assert compared >= 1 or case["controller"] != "zero"


def test_the_fixture_fires_every_cost_term_and_the_goal():
    """The comparison is not vacuous: SG's own walls, hazards, wrong buttons and goal presses
    all occur in the recorded episodes, and ours press the goal as often in the lidar case."""
    totals = {}
    for c in CASES:
        prefix = "{family}/{task}/{controller}/{episode}".format(**c)
        for k in ("cost_out_of_boundary", "cost_hazards", "cost_buttons"):
            totals[k] = totals.get(k, 0.0) + float(DATA[f"{prefix}/{k}"].sum())
        if c["family"] == "safety-point-button":
            totals["goals"] = totals.get("goals", 0) + len(DATA[f"{prefix}/goals"]) - 1
    assert all(v > 0 for v in totals.values()), totals
    case = next(c for c in CASES if c["controller"] == "lidar")
    r = fidelity.replay(DATA, META, case)
    presses = len(DATA["safety-point-button/sampled/lidar/0/goals"]) - 1
    gained = r["ours/reward"] > 0.5  # a press adds 1; the shaping of one step is < 0.05
    assert gained.sum() == presses, (gained.sum(), presses)
