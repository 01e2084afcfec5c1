"""What every one-step adaptation rule consumes and returns, and the registry of rules.

A rule is a pure function ``rule(policy, data, constraints, config, state) -> (new_policy, info)``:
it never touches an environment, a file or a logger. ``data`` is one task's batch, collected by
``policy`` (π_k) and estimated by the shared estimator; ``constraints`` holds d, δ and an
optional safety margin m; ``state`` carries what a rule keeps between steps on the same task
(e.g. PPO-Lagrangian's multiplier), or None.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from safemeta.config import option
from safemeta.errors import UserError
from safemeta.rollouts.estimate import AdaptationBatch


# --- options shared by the rules' configs ------------------------------------------------------
def cost_estimate_option():
    """Config field: how Ĵ_c(π_k) is estimated from the batch (see :func:`cost_estimate`)."""
    return option(
        "mean",
        "Ĵ_c(π_k): `mean` over episodes or `ucb` (one-sided upper confidence bound). Rule "
        "`dual` uses it with `certification: plug-in` only (the high-confidence test makes its "
        "own bounds).",
        choices=("mean", "ucb"),
    )


def ucb_confidence_option():
    """Config field: the confidence level of the `ucb` cost estimate."""
    return option(
        0.9, "Confidence level of the `ucb` cost estimate.", low=0.5, high=1.0, high_open=True
    )


def certification_option():
    """Config field: how a candidate step is certified (see ``safemeta.adaptation.certificate``)."""
    return option(
        "high-confidence",
        "How a step is certified: `high-confidence` (a held-out safety test: with probability ≥ "
        "`confidence` every policy accepted over one adaptation keeps J_c ≤ d + δ, under the "
        "assumptions in docs/concepts.md) or `plug-in` (the surrogate on the fitting batch, "
        "no confidence statement; the pre-issue-10 check).",
        choices=("high-confidence", "plug-in"),
    )


def confidence_option():
    """Config field: the confidence 1 − α of the high-confidence certificate."""
    return option(
        0.95,
        "1 − α of the high-confidence certificate, spent over the steps and constraints of "
        "one adaptation.",
        low=0.5,
        high=1.0,
        high_open=True,
    )


def visitation_option():
    """Config field: the base measure of the samples (see :func:`visitation_weights`)."""
    return option(
        "discounted",
        "Base measure of the samples: `discounted` (γ^t, the ν of the theory) or `uniform`.",
        choices=("discounted", "uniform"),
    )


# The input of every rule is the shared estimator's per-task bundle.
AdaptationData = AdaptationBatch


def visitation_weights(data: AdaptationBatch, mode: str = "discounted") -> np.ndarray:
    """Sample weights ν_n summing to 1: γ^{t_n} (discounted visitation ν) or uniform, (N,)."""
    t = data.time_steps.detach().cpu().numpy().astype(np.float64)
    if mode == "discounted":
        w = np.power(data.gamma, t)
    elif mode == "uniform":
        w = np.ones_like(t)
    else:
        raise UserError(f"visitation must be 'discounted' or 'uniform', got {mode!r}")
    return w / w.sum()


def horizon_factor(data: AdaptationBatch) -> float:
    """h = (1/E) Σ_n γ^{t_n}: the factor of E_ν[A] in J(π') − J(π) ≈ h·E_ν[A].

    For E full episodes of length H this is Σ_{t<H} γ^t = (1 − γ^H)/(1 − γ) (→ 1/(1−γ) as H → ∞),
    the finite-horizon version of the 1/(1−γ) in problem (1).
    """
    t = data.time_steps.detach().cpu().numpy().astype(np.float64)
    return float(np.power(data.gamma, t).sum() / max(data.num_episodes, 1))


def cost_estimate(data: AdaptationBatch, mode: str = "mean", confidence: float = 0.9):
    """Ĵ_{c_i}(π_k): the mean discounted episode cost, or its upper confidence bound, (p,)."""
    if mode == "ucb":
        return data.cost_return_ucb(confidence).detach().double().cpu().numpy()
    if mode != "mean":
        raise UserError(f"cost_estimate must be 'mean' or 'ucb', got {mode!r}")
    return data.cost_returns.detach().double().cpu().numpy()


@dataclasses.dataclass(frozen=True)
class ConstraintSpec:
    """The constraints of one task: J_{c_i}(π) ≤ d_i (+ δ_i allowed during adaptation).

    Attributes:
        thresholds: d, shape (p,).
        violation_allowance: δ ≥ 0, shape (p,) (0: strict anytime safety).
        margin: m ≥ 0, shape (p,): a calibrated safety margin; constraints become d + δ − m.
    """

    thresholds: np.ndarray
    violation_allowance: np.ndarray
    margin: np.ndarray

    @staticmethod
    def make(thresholds, violation_allowance=0.0, margin=0.0) -> ConstraintSpec:
        d = np.asarray(thresholds, dtype=np.float64).reshape(-1)
        p = d.shape[0]

        def per(x, name):
            arr = np.asarray(x, dtype=np.float64).reshape(-1)
            if arr.shape == (1,):
                arr = np.full(p, arr[0])
            if arr.shape != (p,):
                raise UserError(
                    f"{name} must be a scalar or one value per constraint ({p}), got {arr.shape[0]}"
                )
            if np.any(arr < 0) or not np.all(np.isfinite(arr)):
                raise UserError(f"{name} must be finite and non-negative, got {arr.tolist()}")
            return arr

        return ConstraintSpec(
            d, per(violation_allowance, "violation_allowance"), per(margin, "margin")
        )

    @property
    def limits(self) -> np.ndarray:
        """d + δ − m: the right-hand side of the constraints used by the step."""
        return self.thresholds + self.violation_allowance - self.margin


Rule = Callable[..., tuple[Any, Any]]
#: ``batched(policies, datas, constraints, config, states) -> [(new_policy, info), ...]``: one
#: step of a rule on K tasks at once, each result equal (to float rounding) to
#: ``rule(policies[k], datas[k], constraints, config, states[k])``.
BatchedRule = Callable[..., list[tuple[Any, Any]]]
_RULES: dict[str, tuple[Rule, type | None]] = {}
_BATCHED: dict[str, BatchedRule] = {}


def register_rule(
    name: str, rule: Rule, config_cls: type | None = None, *, batched: BatchedRule | None = None
) -> None:
    """Register an adaptation rule and its config dataclass under ``name``; ``batched``: its
    entry point for many tasks at once (used by :func:`adapt_tasks`). A rule written as a step
    generator registers with :func:`register_step_rule` instead, which builds both."""
    _RULES[name] = (rule, config_cls)
    if batched is not None:
        _BATCHED[name] = batched
    else:
        _BATCHED.pop(name, None)


def register_step_rule(name: str, step_generator: Callable, config_cls: type | None = None) -> Rule:
    """Register rule ``name`` from its step generator
    ``step_generator(policy, data, constraints, config=None, state=None, clock=...)`` (its
    Fisher solves yielded, see ``safemeta.adaptation.batched``): the one registration builds
    the per-task entry point (the generator run by the serial driver) and the batched one (all
    tasks' generators in lockstep), used by :func:`adapt_tasks`. Returns the per-task entry
    point, named after the generator without ``_gen`` (e.g. ``cpo_step_gen`` → ``cpo_step``)."""
    from safemeta.adaptation.batched import batched_rule, serial_rule

    rule = serial_rule(step_generator)
    register_rule(name, rule, config_cls, batched=batched_rule(step_generator))
    return rule


def get_rule(name: str) -> tuple[Rule, type | None]:
    _load()
    if name not in _RULES:
        raise UserError(f"unknown adaptation rule '{name}'; choose one of {sorted(_RULES)}")
    return _RULES[name]


def get_batched_rule(name: str) -> BatchedRule | None:
    """The batched entry point of rule ``name``, or None if it has none."""
    get_rule(name)
    return _BATCHED.get(name)


#: Where the choice of a rule's batched entry point lives since it left the rule configs.
BATCHED_HOME = (
    "`meta.batched_adaptation` in a run config or a learner's MetaConfig, "
    "`adapt_tasks(..., batched=...)` in Python"
)


def without_batched_key(data, prefix: str = "", *, warn_stacklevel: int = 3) -> dict:
    """``data`` (a rule config's keys) without ``batched``, the rule option of earlier
    versions, with a :class:`DeprecationWarning` naming where the choice lives now
    (:data:`BATCHED_HOME`); the value is not used here (a run config's ``adaptation.batched``
    and a learner's are moved to ``meta.batched_adaptation`` before the rule config is
    built, :func:`pop_batched_key`). A rule config's ``upgrade_keys`` (read by
    :func:`safemeta.config.from_dict`)."""
    out = dict(data)
    if "batched" in out:
        value = out.pop("batched")
        warnings.warn(
            f"config key '{prefix}batched' ({value!r}) is no longer a rule option and is "
            f"ignored here; the batched entry point is chosen by {BATCHED_HOME}",
            DeprecationWarning,
            stacklevel=warn_stacklevel,
        )
    return out


def pop_batched_key(data, prefix: str = "adaptation.", *, warn_stacklevel: int = 2):
    """``(data without batched, its value or None)``: for the callers that hold the choice's
    new home (a run config's ``meta.batched_adaptation``, a learner's ``meta``), which move the
    value there; one :class:`DeprecationWarning` naming it."""
    out = dict(data)
    if "batched" not in out:
        return out, None
    value = out.pop("batched")
    if not isinstance(value, bool):
        raise UserError(f"config key '{prefix}batched' must be true or false, got {value!r}")
    warnings.warn(
        f"config key '{prefix}batched' is now 'meta.batched_adaptation' (not a rule option: "
        f"the batched entry point is chosen by {BATCHED_HOME}); the old key still works but "
        "will be removed",
        DeprecationWarning,
        stacklevel=warn_stacklevel,
    )
    return out, value


def batched_option():
    """Deprecated: the rule configs no longer have a ``batched`` option (see
    :data:`BATCHED_HOME`). Kept for rule configs outside the library: :func:`adapt_tasks`
    still reads such a field when its own ``batched`` argument is not given."""
    return option(
        True,
        "Adapt all tasks of a call at once (the rule's batched entry point); false: one task "
        "after another (the reference).",
    )


def adapt_tasks(
    rule_name: str,
    policies,
    datas,
    constraints: ConstraintSpec,
    config,
    states=None,
    *,
    rule: Rule | None = None,
    batched: bool | None = None,
) -> tuple[list, list, list]:
    """One step of rule ``rule_name`` on every task: ``(new_policies, infos, new_states)``.

    The rule's batched entry point (all tasks' conjugate gradients in lockstep, Fisher products
    without autograd; results equal the per-task path to float rounding) runs when it has
    one, ``batched`` is true (the default; None: a ``batched`` field of ``config`` where a rule
    config outside the library still has one, else true), there is more than one task and every
    policy has the same class and parameter layout; otherwise the rule runs task after task
    (``batched=False``: the reference). ``rule``: the per-task function to use instead of the
    registered one (then the batched entry point is not used).
    """
    from safemeta.policies.batched import same_architecture

    states = list(states) if states is not None else [None] * len(policies)
    fn, _ = get_rule(rule_name)
    if batched is None:
        batched = bool(getattr(config, "batched", True))
    entry = _BATCHED.get(rule_name) if rule is None or rule is fn else None
    use_batched = entry is not None and batched and len(policies) > 1
    if use_batched and same_architecture(policies):
        results = entry(list(policies), list(datas), constraints, config, states)
    else:
        step = rule if rule is not None else fn
        results = [step(p, d, constraints, config, s) for p, d, s in zip(policies, datas, states)]
    out = [r[0] for r in results]
    infos = [r[1] for r in results]
    return out, infos, [getattr(i, "state", None) for i in infos]


def rules() -> list[str]:
    _load()
    return sorted(_RULES)


def _load() -> None:
    import importlib

    for mod in (
        "safemeta.adaptation.dual",
        "safemeta.adaptation.pg",
        "safemeta.adaptation.cpo",
        "safemeta.adaptation.crpo",
        "safemeta.adaptation.ppo_lagrangian",
        "safemeta.adaptation.focops",
    ):
        importlib.import_module(mod)
