"""The certified ``dual`` step does no work twice (issue 22, item 2): one critic fit per role,
nothing estimated again.

- step 1 (and every step that splits its batch): one critic fit, on the fitting episodes;
  no call of the estimator;
- a later step with ``fit_on_previous_batch`` (the default): no critic fit and no estimation at
  all — the step's critic is the one the shared estimator fitted on the previous batch
  (carried by the state) and the joined batch is built from the two estimated batches;
- the result is the same, bit for bit, as refitting that critic on the previous batch (the
  code before: ``joined_batch`` + ``held_out_td_errors``).
"""

from __future__ import annotations

import dataclasses
import importlib
import warnings

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import ConstraintSpec, adapt_tasks
from safemeta.adaptation.dual import DualConfig, DualState, dual_step
from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.policies.params import flat_params
from safemeta.rollouts import Sampler, estimate
from safemeta.rollouts.batch import EpisodeBatch
from safemeta.rollouts.critics import LinearFeatureCritic, MLPCritic
from safemeta.rollouts.split import (
    joined_batch,
    joined_estimated,
    reusable_critic,
)
from safemeta.tasks.exact import ContextBanditTasks

# the modules (the package re-exports functions of the same names)
estimate_module = importlib.import_module("safemeta.rollouts.estimate")
split_module = importlib.import_module("safemeta.rollouts.split")

LOOSE = 1e3  # thresholds every step meets (so that steps are accepted and the next one moves)


class Spy:
    """Counts the calls of the critics' fits and of the estimator's entry points."""

    def __init__(self, monkeypatch):
        self.calls: dict[str, int] = {}
        for owner, name, key in (
            (LinearFeatureCritic, "fit", "LinearFeatureCritic.fit"),
            (MLPCritic, "fit", "MLPCritic.fit"),
            (split_module, "estimate", "split.estimate"),
            (split_module, "held_out_td_errors", "split.held_out_td_errors"),
            (estimate_module, "estimate", "estimate.estimate"),
        ):
            self._wrap(monkeypatch, owner, name, key)

    def _wrap(self, monkeypatch, owner, name, key):
        orig = getattr(owner, name)

        def wrapped(*a, **kw):
            self.calls[key] = self.calls.get(key, 0) + 1
            return orig(*a, **kw)

        monkeypatch.setattr(owner, name, wrapped)

    def fits(self) -> int:
        return self.calls.get("LinearFeatureCritic.fit", 0) + self.calls.get("MLPCritic.fit", 0)

    def estimates(self) -> int:
        return sum(v for k, v in self.calls.items() if k.endswith(".estimate"))

    def reset(self):
        self.calls.clear()


def _family_and_batches(tasks=1, episodes=8, horizon=10, seed=0):
    fam = ContextBanditTasks(horizon=horizon)
    test_tasks = fam.sample_test(tasks, seed=seed)
    pol = GaussianMLPPolicy(fam.obs_dim, fam.act_dim, seed=0)
    with Sampler(fam, episodes, seed=seed) as sampler:
        a = sampler.sample(test_tasks, pol)
        b = sampler.sample(test_tasks, pol)
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, np.float64) + LOOSE)
    return fam, pol, a, b, cons


def _exact(x) -> bytes:
    """Bytes of every number of an info dict (or array), NaN-exact."""
    if isinstance(x, dict):
        return b"".join(k.encode() + _exact(v) for k, v in sorted(x.items()) if k != "seconds")
    if isinstance(x, (list, tuple)):
        return b"[" + b",".join(_exact(v) for v in x) + b"]"
    if isinstance(x, torch.Tensor):
        x = x.detach().numpy()
    if isinstance(x, (float, int, np.floating, np.ndarray)) and not isinstance(x, bool):
        return np.asarray(x, np.float64).tobytes()
    return repr(x).encode()


@pytest.mark.parametrize("critic", ["linear", "mlp"])
def test_one_critic_fit_per_role_and_no_estimation_inside_the_step(monkeypatch, critic):
    _, pol, (a,), (b,), cons = _family_and_batches()
    da, db = estimate(a, critic=critic), estimate(b, critic=critic)
    spy = Spy(monkeypatch)
    cfg = DualConfig()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pol1, info1 = dual_step(pol, da, cons, cfg, None)
        # step 1: the critic of the fitting episodes, the only fit; nothing estimated
        assert spy.fits() == 1 and spy.estimates() == 0
        assert info1.certificate["critic_fitted_on"] == "fitting episodes"
        assert info1.state.previous_data is da
        spy.reset()
        pol2, info2 = dual_step(pol1, db, cons, cfg, info1.state)
    # step 2: the step's critic is the shared estimator's of the previous batch: no fit, no
    # estimate, no held-out refit
    assert spy.fits() == 0, spy.calls
    assert spy.estimates() == 0 and spy.calls.get("split.held_out_td_errors", 0) == 0
    assert info2.certificate["critic_fitted_on"] == "the previous batch"
    assert info2.certificate["fit_on_previous_batch"] is True
    assert info2.state.previous_data is db


@pytest.mark.parametrize("critic", ["linear", "mlp"])
@pytest.mark.parametrize("cost_test", ["importance", "surrogate-approx"])
def test_the_reused_critic_gives_the_refitted_step_bit_for_bit(monkeypatch, critic, cost_test):
    _, pol, (a,), (b,), cons = _family_and_batches(episodes=12)
    da, db = estimate(a, critic=critic), estimate(b, critic=critic)
    cfg = DualConfig(high_confidence={"cost_test": cost_test, "bound": "student-t-approx"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pol1, info1 = dual_step(pol, da, cons, cfg, None)
        reused = dual_step(pol1, db, cons, cfg, info1.state)
        spy = Spy(monkeypatch)
        # the same state without the estimates: the critic is fitted on the previous batch
        refit = dual_step(pol1, db, cons, cfg, DualState(1, info1.state.previous_batch))
    assert spy.fits() == 1 and spy.calls.get("split.held_out_td_errors", 0) == 1
    assert reused[1].certification != "rejected"  # the comparison covers an accepted step
    assert torch.equal(flat_params(reused[0]), flat_params(refit[0]))
    assert _exact(reused[1].as_dict()) == _exact(refit[1].as_dict())


def test_batched_later_steps_fit_no_critic(monkeypatch):
    _, pol, batches_a, batches_b, cons = _family_and_batches(tasks=3)
    cfg = DualConfig()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pols, _, states = adapt_tasks(
            "dual", [pol] * 3, [estimate(x) for x in batches_a], cons, cfg, None
        )
        datas = [estimate(x) for x in batches_b]
        spy = Spy(monkeypatch)
        _, infos, _ = adapt_tasks("dual", pols, datas, cons, cfg, states)
    assert spy.fits() == 0 and spy.estimates() == 0, spy.calls
    assert all(i.certificate["critic_fitted_on"] == "the previous batch" for i in infos)


def _ragged_batch(T, E, seed, p=2, gamma=0.9) -> EpisodeBatch:
    """Episodes of different lengths (early termination), random numbers."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, T + 1, (E,), generator=g)
    lengths[0] = T
    mask = (torch.arange(T)[:, None] < lengths[None, :]).float()
    m3 = mask[..., None]
    return EpisodeBatch(
        obs=torch.randn(T, E, 3, generator=g) * m3,
        actions=torch.randn(T, E, 2, generator=g) * m3,
        log_probs=torch.randn(T, E, generator=g) * mask,
        rewards=torch.randn(T, E, generator=g, dtype=torch.float64) * mask,
        costs=torch.rand(T, E, p, generator=g, dtype=torch.float64) * m3,
        mask=mask,
        task_index=1,
        task_id="ragged",
        gamma=gamma,
    )


@pytest.mark.parametrize("critic", ["linear", "mlp"])
def test_joined_estimated_is_joined_batch_with_the_refitted_critic(critic):
    a, b = _ragged_batch(9, 5, seed=1), _ragged_batch(9, 4, seed=2)
    da, db = estimate(a, critic=critic), estimate(b, critic=critic)
    new = joined_estimated(da, db)
    old = joined_batch(a, db)
    old = dataclasses.replace(
        old, td_errors=split_module.held_out_td_errors(old, a.num_episodes), lam=float("nan")
    )
    for f in dataclasses.fields(new):
        x, y = getattr(new, f.name), getattr(old, f.name)
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and torch.equal(x, y), f.name
        elif isinstance(x, EpisodeBatch):
            for g in ("obs", "actions", "log_probs", "rewards", "costs", "mask"):
                assert torch.equal(getattr(x, g), getattr(y, g)), (f.name, g)
        elif isinstance(x, float) and np.isnan(x):
            assert np.isnan(y)
        else:
            assert x == y, f.name


def test_a_critic_the_batch_does_not_own_is_fitted_again(monkeypatch):
    # a critic instance (warm-started by its caller) may be refitted after the estimate: the
    # step cannot take it for the fit on the previous batch
    _, pol, (a,), (b,), cons = _family_and_batches()
    inst = LinearFeatureCritic()
    da = estimate(a, critic=inst)
    db = estimate(b, critic=inst)
    assert da.critic is None and reusable_critic(da, db) is None
    # other names, other γ: not the same critic either
    dl = estimate(a)
    assert reusable_critic(dl, estimate(b, critic="mlp")) is None
    assert reusable_critic(dl, estimate(b, gamma=0.5)) is None
    assert reusable_critic(dl, estimate(b)) is dl.critic
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, info1 = dual_step(pol, da, cons, DualConfig(), None)
        spy = Spy(monkeypatch)
        _, info2 = dual_step(pol, db, cons, DualConfig(), info1.state)
    assert spy.fits() == 1 and info2.certificate["critic_fitted_on"] == "the previous batch"


def test_a_state_drops_estimates_of_other_episodes():
    _, _, (a,), (b,), _ = _family_and_batches()
    assert DualState(1, a, previous_data=estimate(b)).previous_data is None
    da = estimate(a)
    assert DualState(1, a, previous_data=da).previous_data is da


def test_bench_reports_the_later_step_ratio_where_it_was_timed():
    from safemeta.experiments.bench import algorithms as ba

    step = {"dual": 0.3, "cpo": 0.5, ba.DUAL_STEP_2: 0.2}
    rat = ba.ratios({"adaptation_step_seconds": step})
    assert rat["dual (step 2)/cpo"] == pytest.approx(0.4)
    assert rat["dual/cpo"] == pytest.approx(0.6)
    assert "dual (step 2)/cpo" in ba.format_ratios({"adaptation_step_seconds": step})
    assert "dual (step 2)/cpo" not in ba.ratios({"adaptation_step_seconds": {"dual": 1.0}})


def test_one_fisher_solve_and_at_most_two_clones_per_step(monkeypatch):
    # the natural candidate's gradients and Fisher solve do not depend on the limits: one
    # solve per step whatever the margin iterations; a replaced candidate's clone is reused
    from safemeta.adaptation import batched
    from safemeta.adaptation.dual import candidate, dual_step_gen

    _, pol, (a,), _, cons = _family_and_batches(episodes=12)
    calls = {"solve": 0, "clone": 0, "candidate": 0}

    def counted(key, fn):
        def wrapped(*args, **kw):
            calls[key] += 1
            return fn(*args, **kw)

        return wrapped

    monkeypatch.setattr(GaussianMLPPolicy, "clone", counted("clone", GaussianMLPPolicy.clone))
    monkeypatch.setattr(
        candidate, "natural_candidate", counted("candidate", candidate.natural_candidate)
    )
    solve = counted("solve", batched.solve_serial)
    data = estimate(a)
    seen = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for limit in (LOOSE, 0.3, 0.1, 0.0):  # from no margin iteration to all of them
            c = ConstraintSpec.make(np.full_like(cons.thresholds, limit))
            for k in calls:
                calls[k] = 0
            batched.run_serial(dual_step_gen(pol, data, c, DualConfig(), None), solve)
            assert calls["solve"] == 1
            assert calls["clone"] == min(calls["candidate"], 2), calls
            seen.append(calls["candidate"])
    assert max(seen) == 3, seen  # the margin iterations ran (3 candidates, 2 clones)
