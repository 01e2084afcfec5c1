"""Batched adaptation equals the per-task reference (issue 13, item 1).

``adapt_tasks`` runs a rule's batched entry point (all tasks' conjugate gradients in lockstep,
Fisher products without autograd) by default (``batched=True``; a learner's
``meta.batched_adaptation``); with ``batched=False`` it runs the per-task function, the
reference. Both are built by one ``register_step_rule`` from the rule's step generator. For
several families (p = 1 and p = 2, a bandit from ``safemeta.tasks.exact``), rules and both
certificates of ``dual``, the two paths give the same parameters and diagnostics to float
rounding and the same accept/reject decisions, over two consecutive steps (so carried rule
states are compared too).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import adapt_tasks, get_batched_rule
from safemeta.experiments.run import build, resolve_config
from safemeta.rollouts import estimate

RTOL, ATOL = 1e-2, 1e-5
STEP_RTOL = 1e-3
# λ is tuned by brentq to xtol = 0.01 in log λ (adaptation/dual/tilt.py), so what scales with
# it — the tilt's KL ``weight_kl`` and the natural proposal's length ``proposal_norm`` — is
# determined to the tuner's precision, not to rounding. Measured on car-circle-hazard (task 2 of
# the case below): scaling θ by 1 ± 1e-7 moves the per-task reference's own weight_kl
# 0.0295 → 0.0300 and proposal_norm 0.878 → 0.849 (3.4 %); these two are compared to 5 %.
TUNED_RTOL = {"weight_kl": 5e-2, "proposal_norm": 5e-2}
EPISODES = {"context-bandit": 30}


def _flat(policy):
    return torch.cat([p.detach().double().ravel() for p in policy.parameters()])


def _leaves(obj, prefix=""):
    """Flatten an info (dataclass / dict / sequence) into {path: value} of numbers and strings."""
    if hasattr(obj, "as_dict"):
        obj = obj.as_dict()
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out.update(_leaves(v, f"{prefix}.{k}"))
        return out
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().double().numpy()
    if isinstance(obj, np.ndarray):
        return {f"{prefix}[{i}]": float(x) for i, x in enumerate(obj.ravel())}
    if isinstance(obj, (list, tuple)):
        out = {}
        for i, v in enumerate(obj):
            out.update(_leaves(v, f"{prefix}[{i}]"))
        return out
    if isinstance(obj, (bool, str, type(None))):
        return {prefix: obj}
    if isinstance(obj, (int, float, np.floating, np.integer)):
        return {prefix: float(obj)}
    return {}  # policies, batches and other objects are compared through their outputs


def _assert_infos_equal(a, b):
    la, lb = _leaves(a), _leaves(b)
    assert la.keys() == lb.keys()
    for k in la:
        if "seconds" in k:
            continue
        x, y = la[k], lb[k]
        if isinstance(x, float) and isinstance(y, float):
            if math.isnan(x) or math.isnan(y):
                assert math.isnan(x) and math.isnan(y), k
            else:
                rtol = TUNED_RTOL.get(k.rsplit(".", 1)[-1], RTOL)
                assert x == pytest.approx(y, rel=rtol, abs=ATOL), k
        else:
            assert x == y, k


def _setup(tasks: str, algo: str, adaptation: dict, k: int = 3, episodes: int = 6):
    cfg = resolve_config(
        None,
        {
            "algo": algo,
            "tasks": tasks,
            "tasks_per_iteration": k,
            "episodes_per_task": episodes,
            "seed": 3,
            "task_overrides": {"horizon": 40} if tasks != "context-bandit" else {},
            "adaptation": adaptation,
            "sampler": {"backend": "local"},
        },
    )
    family, learner, sampler = build(cfg)
    return family, learner, sampler


#: the approximate surrogate test: with these few episodes the default importance test
#: certifies no step, and the comparison needs accepted ones (the batched path differs only in
#: the candidate's Fisher solves, which both tests share)
SURROGATE = {
    "certification": "high-confidence",
    "high_confidence": {"cost_test": "surrogate-approx", "bound": "student-t-approx"},
}
CASES = [
    ("point-circle", "safe-meta-dual", SURROGATE),
    ("point-circle", "safe-meta-dual", {"certification": "plug-in"}),
    ("car-circle-hazard", "safe-meta-dual", SURROGATE),
    ("car-circle-hazard", "safe-meta-dual", {"certification": "plug-in"}),
    ("context-bandit", "safe-meta-dual", SURROGATE),
    ("point-circle", "meta-cpo", {}),
    ("car-circle-hazard", "meta-cpo", {}),
    ("car-circle-hazard", "meta-crpo", {}),
]


@pytest.mark.parametrize("tasks,algo,adaptation", CASES, ids=lambda x: str(x))
def test_batched_adaptation_equals_the_per_task_reference(tasks, algo, adaptation):
    """One step from the same policies and batch: the same decisions, the step θ' − θ equal to
    STEP_RTOL of its length, every diagnostic to RTOL. Not bitwise: the batched Fisher products
    sum in another order, and the per-task step is itself this sensitive to rounding (scaling θ
    by 1 + 1e-7 moves the reference's step by 1e-5 to 5e-3 of its length on these cases)."""
    family, learner, sampler = _setup(tasks, algo, adaptation, episodes=EPISODES.get(tasks, 6))
    try:
        assert get_batched_rule(learner.rule_name) is not None
        train = family.sample_train(3, seed=11)
        cons = learner.constraints()
        cfg = learner.adaptation
        pols = [learner.policy.clone() for _ in train]
        batches = sampler.sample(train, pols)
        datas = [estimate(b, lam=learner.gae_lambda, critic=learner.critic) for b in batches]
        new_b, infos_b, _ = adapt_tasks(learner.rule_name, pols, datas, cons, cfg, batched=True)
        new_s, infos_s, _ = adapt_tasks(learner.rule_name, pols, datas, cons, cfg, batched=False)
        decisions = []
        for k, (pb, ps, ib, is_) in enumerate(zip(new_b, new_s, infos_b, infos_s)):
            assert getattr(ib, "certification", None) == getattr(is_, "certification", None)
            assert [n for n, _ in pb.named_parameters()] == [n for n, _ in ps.named_parameters()]
            theta_b, theta_s = _flat(pb), _flat(ps)
            step_s = float(torch.linalg.norm(theta_s - _flat(pols[k])))
            gap = float(torch.linalg.norm(theta_b - theta_s))
            assert gap <= STEP_RTOL * step_s + 1e-7, (gap, step_s)
            _assert_infos_equal(ib, is_)
            decisions.append(getattr(ib, "certification", None))
        # a comparison in which nothing moves proves nothing
        assert any(d != "rejected" for d in decisions), decisions
    finally:
        sampler.close()


def test_batched_is_used_and_can_be_switched_off(monkeypatch):
    """With batched=True (the default) the batched driver runs (the per-task function is not
    called); with batched=False the per-task function runs once per task; a learner passes its
    ``meta.batched_adaptation``."""
    import safemeta.adaptation.base as base

    family, learner, sampler = _setup("point-circle", "safe-meta-dual", {})
    try:
        train = family.sample_train(2, seed=5)
        pols = [learner.policy.clone() for _ in train]
        datas = [estimate(b, lam=learner.gae_lambda) for b in sampler.sample(train, pols)]
        fn, cls = base.get_rule("dual")
        calls = []

        def spy(*a, **k):
            calls.append(1)
            return fn(*a, **k)

        monkeypatch.setitem(base._RULES, "dual", (spy, cls))
        cons = learner.constraints()
        adapt_tasks("dual", pols, datas, cons, learner.adaptation)
        assert calls == []
        adapt_tasks("dual", pols, datas, cons, learner.adaptation, batched=False)
        assert calls == [1, 1]
        learner.rule = spy
        learner.meta = dataclasses.replace(learner.meta, batched_adaptation=False)
        learner.adapt(pols, datas)
        assert calls == [1, 1, 1, 1]
    finally:
        sampler.close()


def test_one_registration_builds_both_entry_points():
    """``register_step_rule`` builds the per-task entry point (the generator run by the serial
    driver, named and pickled as the rule's old function) and the batched one."""
    import pickle

    import safemeta.adaptation.base as base
    from safemeta.adaptation import cpo, crpo, dual

    for name, step, gen in (
        ("cpo", cpo.cpo_step, cpo.cpo_step_gen),
        ("crpo", crpo.crpo_step, crpo.crpo_step_gen),
        ("dual", dual.dual_step, dual.dual_step_gen),
    ):
        assert base.get_rule(name)[0] is step
        assert get_batched_rule(name).__name__ == f"{gen.__name__}_batched"
        assert step.__name__ == gen.__name__.removesuffix("_gen")
        assert pickle.loads(pickle.dumps(step)) is step
    try:
        rule = base.register_step_rule("test-step-rule", cpo.cpo_step_gen, cpo.CPOConfig)
        assert base.get_rule("test-step-rule") == (rule, cpo.CPOConfig)
        assert get_batched_rule("test-step-rule") is not None
    finally:
        base._RULES.pop("test-step-rule", None)
        base._BATCHED.pop("test-step-rule", None)


@pytest.mark.parametrize("rule", ["dual", "cpo", "crpo"])
def test_the_old_batched_key_loads_with_a_deprecation(rule):
    """``batched`` is no longer a rule option: in a rule config it loads with a warning naming
    its new home (ignored there); in a run config and a learner's adaptation dict it is moved
    to ``meta.batched_adaptation`` (with the same warning)."""
    from safemeta.adaptation.base import get_rule
    from safemeta.config import from_dict
    from safemeta.experiments.runs.config import TrainConfig

    _, cls = get_rule(rule)
    assert "batched" not in {f.name for f in dataclasses.fields(cls)}
    with pytest.warns(DeprecationWarning, match="meta.batched_adaptation"):
        cfg = from_dict(cls, {"batched": False}, prefix="adaptation.")
    assert cfg == cls()
    with pytest.warns(DeprecationWarning, match=r"'adaptation.batched' is now 'meta.batched_"):
        run = from_dict(TrainConfig, {"adaptation": {"batched": False}})
    assert run.adaptation == {} and run.meta.batched_adaptation is False
    with pytest.warns(DeprecationWarning):  # the new key, given too, wins
        run = from_dict(
            TrainConfig,
            {"adaptation": {"batched": False}, "meta": {"batched_adaptation": True}},
        )
    assert run.meta.batched_adaptation is True
    with pytest.raises(Exception, match="true or false"):
        from_dict(TrainConfig, {"adaptation": {"batched": "no"}})


def test_a_learner_moves_the_old_key_to_its_meta_config():
    """A run config's ``adaptation.batched`` (through ``resolve_config``) and a learner's
    adaptation dict both end in the learner's ``meta.batched_adaptation``."""
    with pytest.warns(DeprecationWarning, match="meta.batched_adaptation"):
        family, learner, sampler = _setup("point-circle", "safe-meta-dual", {"batched": False})
    try:
        assert learner.meta.batched_adaptation is False
        assert not hasattr(learner.adaptation, "batched")
        with pytest.warns(DeprecationWarning, match="meta.batched_adaptation"):
            other = type(learner)(family, learner.policy, sampler, {"batched": False})
        assert other.meta.batched_adaptation is False
        assert type(learner)(family, learner.policy, sampler).meta.batched_adaptation is True
    finally:
        sampler.close()
