"""The options of rule ``dual``: every field of its configs is read on the path it configures
(an access-recording proxy around the config), and the flat keys of earlier versions still work
with one DeprecationWarning each."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from safemeta.adaptation.base import ConstraintSpec, adapt_tasks
from safemeta.adaptation.dual import (
    MOVED_KEYS,
    DualConfig,
    HighConfidenceConfig,
    TiltConfig,
    dual_step,
)
from safemeta.config import ConfigError, from_dict, to_dict
from safemeta.experiments.verify_sampled import start_policy
from safemeta.rollouts import Sampler, estimate
from safemeta.tasks.exact import ContextBanditTasks


class Recorder:
    """Forwards attribute reads to ``obj`` and records their dotted names in ``seen``."""

    def __init__(self, obj, seen: set, prefix: str = ""):
        self._obj, self._seen, self._prefix = obj, seen, prefix

    def __getattr__(self, name):
        value = getattr(self._obj, name)
        self._seen.add(self._prefix + name)
        if dataclasses.is_dataclass(value):
            return Recorder(value, self._seen, f"{self._prefix}{name}.")
        return value


def all_fields(cls=DualConfig, prefix="") -> set[str]:
    out = set()
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            out |= all_fields(type(default), f"{prefix}{f.name}.")
        else:
            out.add(prefix + f.name)
    return out


def reads(cfg: DualConfig, steps: int = 2, tasks: int = 2, episodes: int = 10) -> set[str]:
    """The fields read by ``steps`` steps of ``adapt_tasks`` (states carried) on context-bandit,
    or — for the default importance test, which needs declared cost bounds and more episodes
    to pass a step — on 8 loose tabular CMDPs with 100 episodes."""
    if cfg.certification == "high-confidence" and cfg.high_confidence.cost_test == "importance":
        from safemeta.experiments.verify_sampled import tabular_problem

        prob = tabular_problem((0.2, 0.3))
        fam, make = prob.family, prob.start_policy
        episodes, tasks = max(episodes, 100), max(tasks, 8)
    else:
        fam, make = ContextBanditTasks(horizon=10), start_policy
    task_list = fam.sample_test(tasks, seed=0)
    policies = [make(t) for t in task_list]
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, dtype=np.float64))
    seen: set[str] = set()
    states = None
    with Sampler(fam, episodes, seed=0) as sampler, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(steps):
            datas = [estimate(b) for b in sampler.sample(task_list, policies)]
            policies, _, states = adapt_tasks(
                "dual", policies, datas, cons, Recorder(cfg, seen), states
            )
    return seen


HC = {"certification": "high-confidence"}
PLUG_IN = {"certification": "plug-in"}
#: (the path: config overrides, the fields it must read). The first two are the default paths of
#: the two phases of safe-meta-dual (the meta-test's and meta-training's step); the others turn
#: on the one variant their fields configure.
PATHS = {
    "meta-test step (default)": (
        {},
        {
            "coef_mode",
            "cost_kl_ratio",
            "target_kl",
            "projection_steps",
            "fisher_samples",
            "fisher_damping",
            "fisher_solve",
            "require_improvement",
            "visitation",
            "certification",
            "confidence",
            "candidate_selection",
            *(
                f"high_confidence.{k}"
                for k in HighConfidenceConfig.__dataclass_fields__
                if k != "planned_steps"
            ),
        },
    ),
    "meta-training step (plug-in)": (
        PLUG_IN,
        {
            "coef_mode",
            "cost_kl_ratio",
            "target_kl",
            "projection_steps",
            "fisher_samples",
            "fisher_damping",
            "require_improvement",
            "visitation",
            "certification",
            "candidate_selection",
            "plug_in.cost_estimate",
            "plug_in.max_backtracks",
            "plug_in.backtrack_ratio",
            "tilt.kl_rule",
            "tilt.projection",
            "tilt.fisher_weighting",
        },
    ),
    "ucb cost estimate": (
        {**PLUG_IN, "plug_in": {"cost_estimate": "ucb"}},
        {"plug_in.ucb_confidence"},
    ),
    "uniform spending": (
        {"high_confidence": {"confidence_spending": "uniform", "planned_steps": 3}},
        {"high_confidence.planned_steps"},
    ),
    "KL rule on the policy": ({**PLUG_IN, "tilt": {"kl_rule": "policy"}}, {"tilt.max_tilt_kl"}),
    "Adam projection": ({**PLUG_IN, "tilt": {"projection": "kl"}}, {"tilt.projection_lr"}),
    "fixed coefficients": ({"coef_mode": "fixed"}, {"fixed.kl_coef", "fixed.cost_kl_coef"}),
}
#: read by the learner, not by the rule (see test_safe_meta_dual)
LEARNER_FIELDS = {"violation_allowance"}


def test_every_option_belongs_to_one_listed_path():
    listed = set().union(*(fields for _, fields in PATHS.values())) | LEARNER_FIELDS
    assert listed == all_fields()


@pytest.mark.parametrize("path", list(PATHS))
def test_every_option_is_read_on_the_path_it_configures(path):
    overrides, fields = PATHS[path]
    seen = reads(from_dict(DualConfig, overrides))
    assert fields <= seen, sorted(fields - seen)


def test_the_default_meta_test_step_reads_no_option_of_another_variant():
    seen = reads(DualConfig())
    other = {k for k in seen if k.split(".")[0] in ("tilt", "plug_in", "fixed")}
    assert not other, sorted(other)


def test_flat_keys_of_earlier_versions_move_to_their_nested_config_with_a_warning():
    flat = {"certificate_split": 0.5, "projection": "kl", "kl_coef": 2.0, "max_backtracks": 3}
    with pytest.warns(DeprecationWarning) as record:
        cfg = from_dict(DualConfig, flat, prefix="adaptation.")
    messages = sorted(str(w.message) for w in record)
    assert len(messages) == 4
    assert any(
        "'adaptation.certificate_split' is now 'adaptation.high_confidence.certificate_split'" in m
        for m in messages
    )
    assert all("\n" not in m for m in messages)
    assert cfg.high_confidence.certificate_split == 0.5 and cfg.certificate_split == 0.5
    assert cfg.tilt.projection == "kl" and cfg.fixed.kl_coef == 2.0
    assert cfg.plug_in.max_backtracks == 3
    nested = {
        "high_confidence": {"certificate_split": 0.5},
        "tilt": {"projection": "kl"},
        "fixed": {"kl_coef": 2.0},
        "plug_in": {"max_backtracks": 3},
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert from_dict(DualConfig, nested) == cfg
        assert from_dict(DualConfig, to_dict(cfg)) == cfg  # a saved config reads back
    with pytest.warns(DeprecationWarning):  # the constructor and dataclasses.replace too
        assert DualConfig(certificate_split=0.5).high_confidence.certificate_split == 0.5
        changed = dataclasses.replace(DualConfig(), projection="likelihood", kl_rule="policy")
    assert changed.tilt == TiltConfig(projection="likelihood", kl_rule="policy")
    assert set(MOVED_KEYS) == {k.split(".")[1] for k in all_fields() if "." in k}


def test_bad_nested_and_flat_values_are_named_by_their_new_key():
    with pytest.raises(ConfigError, match=r"adaptation\.high_confidence\.certificate_split"):
        from_dict(DualConfig, {"high_confidence": {"certificate_split": 2.0}}, "adaptation.")
    with pytest.raises(ConfigError, match=r"adaptation\.tilt\.projection"):
        with pytest.warns(DeprecationWarning):
            from_dict(DualConfig, {"projection": "nope"}, "adaptation.")
    with pytest.raises(TypeError, match="unexpected keyword"):
        DualConfig(bogus=1)


def test_the_flat_and_the_nested_config_give_the_same_step():
    fam = ContextBanditTasks(horizon=10)
    task = fam.sample_test(1, seed=0)[0]
    pol = start_policy(task)
    data = estimate(Sampler(fam, 10, seed=0).sample([task], [pol])[0])
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, dtype=np.float64))
    with pytest.warns(DeprecationWarning):
        flat = DualConfig(certificate_split=0.5, min_step_scale=0.25)
    nested = DualConfig(
        high_confidence=HighConfidenceConfig(certificate_split=0.5, min_step_scale=0.25)
    )
    _, a = dual_step(pol, data, cons, flat)
    _, b = dual_step(pol, data, cons, nested)
    assert a.certificate["fit_episodes"] == 5
    assert a.as_dict()["certificate"] == b.as_dict()["certificate"]
