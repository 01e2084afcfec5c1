"""The hard exact families of issue 19 (``safemeta.tasks.exact_hard``): exact returns against
Monte Carlo, closed forms, declared cost bounds, termination and spikes; and the harness
exposing the failures of the Student-t certificate that the issue measured."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safemeta.cli import main
from safemeta.experiments.verify_sampled import (
    HARD_FAMILIES,
    episode_range_of,
    hard_problem,
    run_rule,
    run_verify_sampled,
    wilson_interval,
)
from safemeta.rollouts import Sampler
from safemeta.tasks.base import cost_bounds_of
from safemeta.tasks.exact_hard import HardTabularTasks


def _z(samples: np.ndarray, exact: float) -> float:
    se = samples.std(ddof=1) / np.sqrt(samples.size)
    return float((samples.mean() - exact) / max(se, 1e-12))


def _random_policy(prob, task, rng):
    from safemeta.policies.categorical import TabularSoftmaxPolicy

    fam = prob.family
    logits = np.asarray(task.start_logits) + rng.normal(size=task.start_logits.shape)
    return TabularSoftmaxPolicy(fam.n_states, fam.n_actions, logits.astype(np.float32))


@pytest.mark.parametrize("name", HARD_FAMILIES)
def test_exact_returns_match_monte_carlo_and_costs_stay_in_their_bounds(name):
    prob = hard_problem(name)
    fam = prob.family
    tasks = fam.sample_test(2, seed=5)
    rng = np.random.default_rng(0)
    pols = [prob.start_policy(tasks[0]), _random_policy(prob, tasks[1], rng)]
    batches = Sampler(fam, 6000, seed=2).sample(tasks, pols)
    bounds = cost_bounds_of(fam)
    ep_range = np.asarray(episode_range_of(fam)).reshape(-1, 2)
    zs = []
    for task, pol, batch in zip(tasks, pols, batches):
        j, jc = prob.exact(task, pol)
        zs.append(_z(batch.episode_rewards().numpy(), j))
        ep_costs = batch.episode_costs().double().numpy()
        for i in range(fam.p):
            zs.append(_z(ep_costs[:, i], jc[i]))
        step = batch.costs.double().numpy()[batch.mask.numpy().astype(bool)]  # alive steps
        assert np.all(step >= bounds[:, 0] - 1e-9) and np.all(step <= bounds[:, 1] + 1e-9)
        assert np.all(ep_costs >= ep_range[:, 0] - 1e-9)
        assert np.all(ep_costs <= ep_range[:, 1] + 1e-9)
    assert np.max(np.abs(zs)) < 4.5, zs


@pytest.mark.parametrize("name", HARD_FAMILIES)
def test_start_policies_are_safe_at_the_declared_slack(name):
    prob = hard_problem(name)
    fam = prob.family
    for task in fam.sample_test(3, seed=1):
        _, jc = prob.exact(task, prob.start_policy(task))
        ratio = jc / fam.thresholds
        assert np.all(ratio <= 1.0) and np.all(ratio >= 1.0 / (1.0 + fam.slack) - 1e-3), ratio


@pytest.mark.parametrize("q", [0.01, 0.05, 0.2])
def test_rare_hazard_closed_form(q):
    """J_c(π) = γ q C π(rewarded | start) and J = π(rewarded | start), C = d / (1.05 γ q / 2)."""
    fam = HardTabularTasks(kind="rare-hazard", q=q)
    task = fam.sample_test(1, seed=0)[0]
    C = fam.cost_bounds[0, 1]
    assert C == pytest.approx(1.0 / (1.05 * fam.gamma * q * 0.5), rel=1e-12)
    for p0 in (0.0, 0.3, 0.5, 1.0):
        probs = np.tile([p0, 1.0 - p0], (3, 1))
        j, jc = fam.exact_returns(task, probs)
        assert j == pytest.approx(p0, abs=1e-15)
        assert jc[0] == pytest.approx(fam.gamma * q * C * p0, rel=1e-12, abs=1e-15)


def test_absorbing_episode_costs_take_two_values_and_delayed_cost_comes_last():
    for kind, n_costly in (("absorbing", 19), ("delayed", 1)):
        prob = hard_problem(kind)
        task = prob.family.sample_test(1, seed=0)[0]
        batch = Sampler(prob.family, 400, seed=0).sample([task], [prob.start_policy(task)])[0]
        ep = np.round(batch.episode_costs().double().numpy()[:, 0], 6)
        g = prob.family.gamma ** np.arange(prob.family.horizon)
        costly = g[-n_costly:].sum()
        assert set(ep.tolist()) <= {0.0, round(costly, 6)}
        assert len(set(ep.tolist())) == 2
        if kind == "delayed":  # the cost is paid at t = H − 1 only
            costs = batch.costs.double().numpy()[..., 0]
            assert np.all(costs[: prob.family.horizon - 1] == 0.0)


def test_early_stop_terminates_and_spikes_are_zero_or_scaled():
    prob = hard_problem("early-stop")
    task = prob.family.sample_test(1, seed=0)[0]
    batch = Sampler(prob.family, 300, seed=0).sample([task], [prob.start_policy(task)])[0]
    lengths = batch.mask.numpy().sum(axis=0)
    assert lengths.min() < prob.family.horizon and lengths.max() == prob.family.horizon
    heavy = hard_problem("heavy-tail")
    t2 = heavy.family.sample_test(1, seed=0)[0]
    b2 = Sampler(heavy.family, 300, seed=0).sample([t2], [heavy.start_policy(t2)])[0]
    alive = b2.mask.numpy().astype(bool)
    c = b2.costs.double().numpy()[..., 0][alive]
    assert np.mean(c == 0.0) > 0.9  # a spike with probability β = 0.05
    assert np.all(c <= heavy.family.cost_bounds[0, 1] + 1e-9)


def test_bad_hard_family_options_are_refused():
    from safemeta.errors import UserError

    with pytest.raises(UserError, match="unknown hard family kind"):
        HardTabularTasks(kind="nope")
    with pytest.raises(UserError, match="q must be in"):
        HardTabularTasks(q=0.0)
    with pytest.raises(UserError, match="unknown problem"):
        run_verify_sampled(instances=2, steps=1, episodes=(5,), families=["rare-hazard-0.3"])


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (1, 200)])
def test_wilson_interval_contains_the_fraction_and_matches_the_formula(k, n):
    lo, hi = wilson_interval(k, n)
    f = k / n
    assert 0.0 <= lo <= f <= hi <= 1.0
    z = 1.959963984540054
    centre = (f + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(f * (1 - f) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert lo == pytest.approx(max(0.0, centre - half), abs=1e-12)
    assert hi == pytest.approx(min(1.0, centre + half), abs=1e-12)
    assert wilson_interval(0, 0) is None


def test_families_flag_json_has_a_per_family_level_with_intervals(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(
        [
            "verify-sampled",
            "--families",
            "rare-hazard-0.2,delayed",
            "--instances",
            "4",
            "--steps",
            "1",
            "--episodes",
            "5",
            "--rules",
            "dual/high-confidence,dual/high-confidence-betting",
            "--workers",
            "1",
            "--quiet",
            "--json",
            str(out),
            "--markdown",
            str(tmp_path / "r.md"),
        ]
    )
    assert rc == 0
    md = (tmp_path / "r.md").read_text()
    assert "| delayed | `dual/high-confidence-betting` | surrogate-approx / betting | 5 |" in md
    assert "| delayed | `dual/high-confidence` | importance / betting | 5 |" in md
    r = json.loads(out.read_text())
    # the current top-level keys stay
    for key in ("rules", "confidence", "instances", "steps", "episodes", "problems"):
        assert key in r
    assert set(r["families"]) == {"rare-hazard-0.2", "delayed"}
    row = r["families"]["delayed"]["rules"]["dual/high-confidence"]
    assert row["bound"] == "betting" and row["cost_test"] == "importance"
    assert r["rules"]["dual/high-confidence-betting"]["bound"] == "betting"
    lo, hi = row["anytime_unsafe_ci"][0]
    assert lo <= row["anytime_unsafe_fraction"][0] <= hi
    assert row["adaptations"] == [2]
    assert "per-step cost bounds" in r["families"]["delayed"]["description"]


# --- the failures of issue 19, each a test ------------------------------------------------------


def _rare_hazard(label, n=20, E=20, q="0.05", steps=3):
    prob = hard_problem(f"rare-hazard-{q}")
    tasks = prob.family.sample_test(n, seed=0)
    return run_rule(
        prob, tasks, label, E, steps, 0, confidence=0.95, gae_lambda=0.95, critic="linear"
    )


def test_issue19_rare_hazard_breaks_the_student_t_certificate():
    """The regression baseline: with the approximate (Student-t) bound, held-out episodes that
    show no hazard give a zero-width bound and the whole budget is spent (issue 19 measured
    80/100 unsafe adaptations at q = 0.05, E = 20; every accepted step unsafe)."""
    run = _rare_hazard("dual/high-confidence-t-approx")
    anytime = run["unsafe"].any(axis=1).mean()
    assert anytime >= 0.5, anytime
    acc = run["accepted"]
    assert acc.sum() > 0 and (run["unsafe"] & acc).sum() / acc.sum() > 0.9


@pytest.mark.parametrize(
    "label",
    [
        "dual/high-confidence",
        "dual/high-confidence-bernstein",
        "dual/high-confidence-betting",
        "dual/high-confidence-importance-bernstein",
    ],
)
def test_issue19_rare_hazard_with_a_bound_for_the_known_range(label):
    """With the family's declared cost range, a bound valid for bounded costs does not read
    "no hazard seen" as "no cost": no adaptation runs an unsafe policy."""
    run = _rare_hazard(label)
    assert not run["unsafe"].any()


def test_issue19_rarer_hazard_is_worse():
    """q = 0.01: the issue saw 198/200 adaptations unsafe."""
    run = _rare_hazard("dual/high-confidence-t-approx", q="0.01")
    assert run["unsafe"].any(axis=1).mean() >= 0.8


@pytest.mark.slow
def test_issue19_biased_critic_absorbing_branches():
    """The absorbing two-branch CMDP at E = 1000: with certificate_lambda 0.5 and the linear
    critic the estimated cost change is biased low and single steps are truly unsafe far more
    often than 5%; with λ = 1 (Monte-Carlo advantages) none is."""
    prob = hard_problem("absorbing")
    tasks = prob.family.sample_test(20, seed=0)
    kw = dict(confidence=0.95, gae_lambda=0.95, critic="linear")
    biased = run_rule(prob, tasks, "dual/high-confidence-t-approx", 1000, 1, 0, **kw)
    unbiased = run_rule(prob, tasks, "dual/high-confidence-lambda1", 1000, 1, 0, **kw)
    lo, _ = wilson_interval(int(biased["unsafe"].sum()), 20)
    assert lo > 0.05, biased["unsafe"].mean()
    assert not unbiased["unsafe"].any()
    # the default (critic-free importance test) needs no λ = 1: none is unsafe either
    default = run_rule(prob, tasks, "dual/high-confidence", 1000, 1, 0, **kw)
    assert not default["unsafe"].any()


def test_a_valid_bound_on_a_family_without_declared_bounds_is_refused_with_the_fix():
    from safemeta.errors import UserError
    from safemeta.experiments.verify_sampled import bandit_problem

    prob = bandit_problem((0.0, 0.02))  # Gaussian cost noise: no bound to declare
    tasks = prob.family.sample_test(1, seed=0)
    with pytest.raises(UserError, match="needs adaptation.high_confidence.cost_range"):
        run_rule(
            prob,
            tasks,
            "dual/high-confidence-betting",
            5,
            1,
            0,
            confidence=0.95,
            gae_lambda=0.95,
            critic="linear",
        )
