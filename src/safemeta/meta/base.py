"""What every meta-learner shares: its config, its interface, and the registry.

A meta-learner owns the meta-policy π_φ and runs one meta-iteration at a time on tasks handed to
it; sampling goes through the one shared sampler, estimation through the one shared estimator,
and the adaptation at meta-test through its adaptation rule (so the evaluator is the same for all
algorithms).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from safemeta.adaptation.base import ConstraintSpec, adapt_tasks, get_rule, pop_batched_key
from safemeta.config import fraction_option, from_dict, option, to_dict
from safemeta.errors import UserError
from safemeta.rollouts.estimate import estimate


@dataclasses.dataclass
class MetaConfig:
    """Outer-loop hyperparameters shared by the meta-learners."""

    max_kl: float = option(
        0.01, "Trust-region radius of the meta-policy update (mean KL).", low=0.0, low_open=True
    )
    cg_iters: int = option(10, "Conjugate-gradient iterations of the TRPO step.", low=1)
    cg_damping: float = option(0.1, "Damping of the Fisher-vector products.", low=0.0)
    line_search_steps: int = option(10, "Backtracking steps of the TRPO line search.", low=0)
    violation_rule: str = option(
        "any",
        "When the meta-policy counts as violating (Algorithm 2's switch): `any` training task's "
        "Ĵ_c above its limit, the `mean` over tasks, `conformal` (the split-conformal upper "
        "bound of a new task's Ĵ_c, the mean over the iteration's tasks plus the quantile of "
        "leave-one-out task residuals, above its limit; `any` while too few residuals are "
        "known), or `task-conformal` (the task-level statement, docs/concepts.md: as "
        "`conformal`, but each task's score is its Student-t upper confidence bound minus the "
        "others' mean, so that its estimation noise is counted, at `task_miss_rate`; meta-cpo "
        "uses its margin too). `any` (with margin 0.3) stays the default by measurement "
        "(docs/limits.md): on the exact families `task-conformal` with margin 0 was as safe "
        "and closed the same share of the gap, but on point-circle one early iteration's "
        "outlier scores held its margin near 2.8·d for several iterations, driving the "
        "meta-policy's cost to 0.",
        choices=("any", "mean", "conformal", "task-conformal"),
    )
    meta_cost_margin: float = option(
        0.3,
        "The meta-policy is kept below (1 − margin)·d on training tasks, so that it stays safe "
        "on held-out tasks (π_0 of the anytime-safety claim). 0.3 by measurement with the "
        "default `any` switch: with 0, 14 of 120 held-out context-bandit tasks were unsafe at "
        "step 0 (and with the `conformal` switch held-out tasks exceeded d). Use 0 with "
        "`task-conformal`, whose margin is computed from data.",
        low=0.0,
        high=1.0,
        high_open=True,
    )
    meta_cost_miss_rate: float = fraction_option(
        0.05,
        "α of the `conformal` switch: the target probability that π_φ's cost on a new task "
        "exceeds the bound (spent over the p constraints).",
    )
    task_miss_rate: float = fraction_option(
        0.05,
        "α_task of the task-level statement P_τ(J_{c_i,τ}(π_φ) > d_i for some i) ≤ α_task "
        "(the `task-conformal` switch, and `SafeMetaDual.task_statement` on held-out tasks).",
    )
    training_certification: str = option(
        "plug-in",
        "Certificate of the inner step π_τ = A^s(π_φ) during meta-training (Algorithm 2; "
        "safe-meta-dual): `plug-in` (the in-sample check of method.md §2.3, which moves the "
        "adapted policies as problem (1) would, so the Hessian-free meta-gradient on D′ sees "
        "real adaptation) or `adaptation` (the rule's own `adaptation.certification`, e.g. the "
        "high-confidence one, as at meta-test). The meta-test and deployment always use "
        "`adaptation.certification`. `plug-in` by measurement: with the high-confidence "
        "certificate inside meta-training most inner steps were rejected and the meta-policy's "
        "reward after 100 iterations on point-circle was 20 instead of 48 (docs/limits.md).",
        choices=("plug-in", "adaptation"),
    )
    infeasible_patience: int = option(
        50,
        "Stop with an 'Assumption 1 fails' error after this many consecutive constraint-branch "
        "iterations without lowering the meta-policy's cost.",
        low=1,
    )
    calibration_miss_rate: float = fraction_option(
        0.05, "α of the calibrated margin (coef_mode `calibrated`)."
    )
    calibration_window: int = option(500, "Most recent (predicted, realised) gaps kept.", low=1)
    meta_cost_window: int = option(
        100,
        "Most recent leave-one-out task residuals kept by the `conformal` switch (the meta-policy "
        "changes: old residuals stop being exchangeable with new ones).",
        low=1,
    )
    batched_adaptation: bool = option(
        True,
        "Adapt all tasks of a call at once through the rule's batched entry point (every "
        "task's conjugate gradients in lockstep, Fisher products without autograd), in "
        "meta-training's inner steps, the meta-test and deployment; results equal the "
        "task-by-task path to float rounding. false: one task after another (the reference). "
        "Formerly the rule option `adaptation.batched`.",
    )


class MetaLearner(Protocol):
    """The interface of a meta-learner (see :class:`~safemeta.meta.safe_meta_dual.SafeMetaDual`)."""

    name: str
    policy: Any

    def iteration(self, tasks, iteration: int) -> dict[str, Any]:
        """One meta-iteration on ``tasks``; returns the metrics to log."""

    def adapt(self, policies, datas, state=None):
        """Adapt each task's policy from its batch: returns (new_policies, infos, state)."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


_TIMING_KEYS = ("sampling_seconds", "estimation_seconds", "adaptation_seconds", "update_seconds")


class LearnerCore:
    """The constructor every meta-learner shares:
    ``(family, policy, sampler, adaptation, meta, *, gae_lambda, critic)``.

    ``adaptation`` is the config (dict or dataclass) of :attr:`config_class`, or where that is
    None of the learner's rule ``rule_name`` (then ``self.rule`` is the rule's per-task
    function). A rule option ``batched`` of earlier versions in a dict ``adaptation`` is moved
    to ``meta.batched_adaptation`` (with a DeprecationWarning). A learner's own state is made
    by :meth:`_setup`, called last.
    """

    name = ""
    rule_name: str | None = ""
    #: the config class of ``adaptation`` (None: that of the rule ``rule_name``)
    config_class: type | None = None

    def __init__(
        self,
        family,
        policy,
        sampler,
        adaptation: Any = None,
        meta: MetaConfig | None = None,
        *,
        gae_lambda: float = 0.95,
        critic: str = "linear",
    ):
        self.family = family
        self.policy = policy
        self.sampler = sampler
        cls = self.config_class
        if cls is None:
            self.rule, cls = get_rule(self.rule_name)
        meta = meta or MetaConfig()
        if adaptation is None or isinstance(adaptation, dict):
            adaptation, batched = pop_batched_key(adaptation or {}, warn_stacklevel=3)
            if batched is not None and self.config_class is None:
                meta = dataclasses.replace(meta, batched_adaptation=batched)
            adaptation = from_dict(cls, adaptation, prefix="adaptation.")
        self.adaptation = adaptation
        self.meta = meta
        self.gae_lambda = float(gae_lambda)
        self.critic = critic
        self.thresholds = np.asarray(family.thresholds, dtype=np.float64)
        self._setup()

    def _setup(self) -> None:
        """The learner's own state, made after the shared constructor (none here)."""


class LearnerBase(LearnerCore):
    """What every meta-learner with an adaptation rule shares: construction
    (:class:`LearnerCore`), adaptation, metrics, checkpoints.

    Same constructor as :class:`~safemeta.meta.safe_meta_dual.SafeMetaDual`; ``adaptation`` is
    the config of the learner's rule ``rule_name``, which is also its meta-test rule. The
    constraints are the family's thresholds d with δ = 0 and no margin.
    """

    # --- adaptation (meta-training inner loop and the meta-test evaluator) -------------------
    def constraints(self) -> ConstraintSpec:
        return ConstraintSpec.make(self.thresholds)

    def adapt(self, policies, datas, state=None):
        """One step of the rule per task. ``state``: the per-task rule states (or None);
        returns (new_policies, infos, new_states).

        All tasks at once through the rule's batched entry point when it has one and
        ``meta.batched_adaptation`` is true (:func:`safemeta.adaptation.base.adapt_tasks`;
        results equal the per-task path to float rounding), else one task after another.
        """
        return adapt_tasks(
            self.rule_name,
            policies,
            datas,
            self.constraints(),
            self.adaptation,
            state,
            rule=self.rule,
            batched=self.meta.batched_adaptation,
        )

    def fallback_policy(self):
        """The fallback policy the learner kept (π_s: the safest policy of its training), as a
        policy of the meta-policy's class, or None (this learner keeps none)."""
        return None

    def fallback_description(self) -> str | None:
        """One phrase naming :meth:`fallback_policy` (None when there is none)."""
        return None

    # --- helpers of one meta-iteration -------------------------------------------------------
    @staticmethod
    def _timings() -> dict[str, float]:
        return dict.fromkeys(_TIMING_KEYS, 0.0)

    def _collect(self, tasks, policies, timings):
        """Sample and estimate: one AdaptationBatch per task (timings accumulated)."""
        t = time.perf_counter()
        batches = self.sampler.sample(tasks, policies)
        timings["sampling_seconds"] += time.perf_counter() - t
        t = time.perf_counter()
        datas = [estimate(b, lam=self.gae_lambda, critic=self.critic) for b in batches]
        timings["estimation_seconds"] += time.perf_counter() - t
        return datas

    def _metrics(self, iteration, branch, datas, datas2, infos, step, timings, t_start, **extra):
        meta_costs = np.stack([d.cost_returns.double().numpy() for d in datas])  # (K, p)
        adapted_costs = np.stack([d.cost_returns.double().numpy() for d in datas2])
        d = self.thresholds
        unsafe_meta = np.any(meta_costs > d, axis=1)
        unsafe_adapted = np.any(adapted_costs > d, axis=1)
        n_meta = np.array([x.num_samples for x in datas])
        n_adapted = np.array([x.num_samples for x in datas2])
        unsafe = (n_meta[unsafe_meta].sum() + n_adapted[unsafe_adapted].sum()) / max(
            n_meta.sum() + n_adapted.sum(), 1
        )
        certs = [getattr(i, "certification", "accepted") for i in infos]
        stalled = sum(
            1
            for i, c in zip(infos, certs)
            if c == "rejected" or getattr(i, "status", None) == "recovery"
        )
        return {
            "iteration": int(iteration),
            "branch": branch,
            "meta_reward_mean": float(np.mean([x.reward_return for x in datas])),
            "meta_cost_per_task": meta_costs.tolist(),
            "meta_cost_max": meta_costs.max(axis=0).tolist(),
            "adapted_reward_mean": float(np.mean([x.reward_return for x in datas2])),
            "adapted_cost_max": adapted_costs.max(axis=0).tolist(),
            "adaptation_gain": float(
                np.mean([b.reward_return - a.reward_return for a, b in zip(datas, datas2)])
            ),
            "unsafe_sample_fraction": float(unsafe),
            "adaptation_kl_mean": float(np.mean([float(i.kl) for i in infos])),
            "certification": {k: certs.count(k) for k in ("accepted", "backtracked", "rejected")},
            "stalled_steps": int(stalled),
            "adaptation_steps": len(infos),
            "meta_step": step,
            **extra,
            **timings,
            "iteration_seconds": time.perf_counter() - t_start,
        }

    # --- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "adaptation": to_dict(self.adaptation)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])


_LEARNERS: dict[str, Callable[..., MetaLearner]] = {}


def register_learner(name: str, factory: Callable[..., MetaLearner]) -> None:
    _LEARNERS[name] = factory


def learners() -> list[str]:
    _load()
    return sorted(_LEARNERS)


def get_learner(name: str) -> Callable[..., MetaLearner]:
    _load()
    if name not in _LEARNERS:
        raise UserError(f"unknown algorithm '{name}'; choose one of {', '.join(sorted(_LEARNERS))}")
    return _LEARNERS[name]


def _load() -> None:
    import importlib

    for mod in (
        "safemeta.meta.safe_meta_dual",
        "safemeta.meta.maml",
        "safemeta.meta.meta_cpo",
        "safemeta.meta.meta_crpo",
        "safemeta.meta.safe_pce",
    ):
        importlib.import_module(mod)
