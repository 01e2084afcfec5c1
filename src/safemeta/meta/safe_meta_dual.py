"""``safe-meta-dual``: safe meta-policy training, problem (2), by Algorithm 2 (method.md §3).

    max_φ E_τ[ J_τ(A^s(π_φ, Λ, Δ, τ)) ]   s.t.  J_{c_i,τ}(π_φ) ≤ d_i for all training tasks τ.

Each iteration, on K training tasks:

1. D_k: episodes of π_φ on τ_k → Â, Â_c, Ĵ_c(π_φ; τ_k) (shared sampler and estimator);
2. π_{τ_k} = A^s(π_φ, Λ, Δ, τ_k): the ``dual`` step of problem (1) (method.md §2.3);
3. D'_k: episodes of π_{τ_k} on τ_k → Â^{π_{τ_k}} (and the realised cost of π_{τ_k}, which
   calibrates the safety margin of the ``calibrated`` mode);
4. constraint first (CRPO-style switch): if the meta-policy violates (``violation_rule``: any
   task (the default), the mean, ``conformal`` (the split-conformal bound of a new task's cost,
   the mean over tasks plus a conformal quantile of leave-one-out task residuals) or
   ``task-conformal`` (the same with scores built from each task's upper confidence bound, its
   estimation noise counted; docs/concepts.md, the task-level statement), above
   (1 − meta_cost_margin)·d), a TRPO step that lowers the violated surrogate costs; otherwise a
   TRPO step along the
   **Hessian-free meta-gradient** (the paper's eq. 6)

       ĝ = mean_k mean_{n ∈ D'_k} ∇_φ log π_φ(a_n|s_n) · Â^{π_{τ_k}}_n ,

   with B, u*, η treated as constants (only first derivatives: the cost of one policy gradient).
   The line search of the objective step also keeps the meta-policy's predicted cost on every
   task below its limit, so that meta-training data keep coming from safe policies.

The task-level statement of the final meta-policy, P_τ(J_{c_i,τ}(π_φ) > d_i) ≤ α_task, is made
by :meth:`SafeMetaDual.task_statement` on fresh tasks that no step used.

**π_s, the safest meta-iterate** (the fallback policy of the meta-test and deployment,
:meth:`SafeMetaDual.fallback_policy`): at every iteration t the meta-iterate π_φ^(t) (the policy
after t meta-steps) is measured on the K training tasks of D_k before it steps; its score is

    s_t = max_{k, i} U_{k,i} / d_i,   U_{k,i} = Ĵ_{c_i}(π_φ^(t); τ_k) + t_{1−β, E−1}·s_{k,i}/√E,

the largest over the iteration's tasks and constraints of the Student-t upper confidence bound
of its cost (β = α_task/(2p), ``task_levels``) relative to d. The iterate with the smallest score
so far (the earliest on a tie) is kept, with its score, bounds and iteration, in the learner's
state, so in every checkpoint (written atomically with the rest) and restored on resume.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from safemeta.adaptation.base import (
    ConstraintSpec,
    adapt_tasks,
    cost_estimate,
    horizon_factor,
    visitation_weights,
)
from safemeta.config import to_dict
from safemeta.errors import InfeasibleError
from safemeta.meta.base import LearnerBase, register_learner
from safemeta.meta.calibration import (
    MarginCalibrator,
    task_levels,
    task_statement,
    task_upper_bounds,
)
from safemeta.policies.params import flat_grad
from safemeta.policies.trust_region import trpo_step


@dataclasses.dataclass(frozen=True)
class UncalibratedStep:
    """The info of a step not taken because the calibrated margin is still +∞ (π_{k+1} = π_k)."""

    status: str
    certification: str
    kl: float
    kl_coef: float
    predicted_costs: np.ndarray
    cost_returns: np.ndarray

    @staticmethod
    def of(data) -> UncalibratedStep:
        jc = data.cost_returns.detach().double().cpu().numpy()
        return UncalibratedStep("uncalibrated", "rejected", 0.0, float("nan"), jc.copy(), jc)

    def as_dict(self) -> dict:
        return {
            k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in dataclasses.asdict(self).items()
        }


class SafeMetaDual(LearnerBase):
    """Algorithm 2 with the ``dual`` adaptation rule (see the module docstring).

    **One rule config per phase**, resolved once in the constructor (and again only when
    ``adaptation`` is assigned): ``test_adaptation`` is the step of the meta-test and deployment
    (``adaptation`` with ``candidate_selection: auto`` resolved: by default the natural candidate
    and the high-confidence certificate); ``training_adaptation`` the inner step of
    meta-training (with ``meta.training_certification: plug-in``, the default, ``adaptation``
    with the plug-in certificate, so ``auto`` resolves to the tilt and its projection; with
    ``adaptation`` the test step itself). So by default the meta-gradient is taken through a
    step the deployed learner does not take; docs/design.md gives the measurement behind it.
    ``iteration()`` never changes either config.

    Args:
        family: the task family (thresholds d, γ, horizon).
        policy: the meta-policy π_φ (a ``GaussianMLPPolicy``), updated in place.
        sampler: the shared sampler (E episodes per task).
        adaptation: the ``dual`` rule's config (dict or ``DualConfig``).
        meta: :class:`MetaConfig`.
        gae_lambda: the shared estimator's GAE λ.
        critic: the shared estimator's critic (``linear`` or ``mlp``).
    """

    name = "safe-meta-dual"
    rule_name = "dual"

    def _setup(self) -> None:
        """The calibrators, the switch's state, π_s and the two phases' rule configs."""
        family = self.family
        allowance = getattr(self.adaptation, "violation_allowance", 0.0)
        self.allowance = np.broadcast_to(np.asarray(allowance, np.float64), self.thresholds.shape)
        self.calibrator = MarginCalibrator(
            family.num_costs, self.meta.calibration_miss_rate, self.meta.calibration_window
        )
        # residuals of the meta-policy's cost per task (the `conformal` switch)
        self.meta_calibrator = MarginCalibrator(
            family.num_costs, self.meta.meta_cost_miss_rate, self.meta.meta_cost_window
        )
        # residuals of the per-task upper bounds (the `task-conformal` switch, at α_conf)
        self.task_calibrator = MarginCalibrator(
            family.num_costs,
            task_levels(self.meta.task_miss_rate, family.num_costs)[0] * family.num_costs,
            self.meta.meta_cost_window,
        )
        self._task_scores = None  # this iteration's per-task upper bounds (task-conformal)
        self._violation_streak = 0
        self._best_violation = np.inf
        #: π_s: the safest meta-iterate so far (module docstring), or None before iteration 0
        self.safest: dict[str, Any] | None = None
        self._resolve_phases()

    @property
    def adaptation(self):
        """The rule config as given; ``training_adaptation`` and ``test_adaptation`` are
        resolved from it (assigning it resolves them again)."""
        return self._adaptation

    @adaptation.setter
    def adaptation(self, config) -> None:
        self._adaptation = config
        if getattr(self, "meta", None) is not None:
            self._resolve_phases()

    def _resolve_phases(self) -> None:
        """``training_adaptation`` and ``test_adaptation`` from ``adaptation`` (see the class
        docstring); the only place either is made."""
        from safemeta.adaptation.dual.config import resolved_selection

        def resolve(cfg):
            if hasattr(cfg, "candidate_selection") and hasattr(cfg, "certification"):
                return dataclasses.replace(cfg, candidate_selection=resolved_selection(cfg))
            return cfg

        cfg = self._adaptation
        self.test_adaptation = resolve(cfg)
        training = cfg
        if self.meta.training_certification == "plug-in" and hasattr(cfg, "certification"):
            training = dataclasses.replace(cfg, certification="plug-in")
        self.training_adaptation = resolve(training)

    # --- adaptation (used in meta-training and by the meta-test evaluator) -----------------
    @property
    def calibrated(self) -> bool:
        """True in the ``calibrated`` coefficient mode (constraints tightened by the margin)."""
        return getattr(self.adaptation, "coef_mode", "") == "calibrated"

    def margin(self) -> np.ndarray:
        """The margin m (p,) the adaptation uses: the calibrator's conformal quantile in the
        ``calibrated`` mode (+∞ while too few gaps are known), else 0."""
        if not self.calibrated:
            return np.zeros(len(self.thresholds))
        return self.calibrator.margin()

    def constraints(self) -> ConstraintSpec:
        """d, δ and (in the ``calibrated`` mode) the calibrated margin m.

        While the margin is still +∞ (fewer gaps than the miss rate needs), meta-training adapts
        with the certificate alone (m = 0 for those constraints) to collect its first gaps; the
        meta-test takes no step then (see :meth:`adapt`).
        """
        m = self.margin()
        return ConstraintSpec.make(self.thresholds, self.allowance, np.where(np.isfinite(m), m, 0))

    def adapt(self, policies, datas, state=None):
        """One meta-test ``dual`` step per task with ``test_adaptation`` (see
        :meth:`LearnerBase.adapt`). An infinite calibrated margin (too few calibration gaps
        for the miss rate) certifies nothing: every π_k is kept (certification ``rejected``,
        status ``uncalibrated``)."""
        if np.all(np.isfinite(self.margin())):
            return self._adapt_with(self.test_adaptation, policies, datas, state)
        infos = [UncalibratedStep.of(d) for d in datas]
        states = list(state) if state is not None else [None] * len(policies)
        return [p.clone() for p in policies], infos, states

    def _adapt_with(self, config, policies, datas, state=None):
        """One step of the rule with ``config`` on every task (``adapt_tasks``)."""
        return adapt_tasks(
            self.rule_name,
            policies,
            datas,
            self.constraints(),
            config,
            state,
            rule=self.rule,
            batched=self.meta.batched_adaptation,
        )

    def observe(self, infos, realised_costs) -> None:
        """Record predicted vs realised costs of adapted policies (calibration, §2.4). Called by
        meta-training with the costs measured on D'; the meta-test never calls it."""
        pred = np.stack([np.asarray(i.predicted_costs) for i in infos])
        self.calibrator.update(pred, np.asarray(realised_costs))

    # --- one meta-iteration ----------------------------------------------------------------
    def iteration(self, tasks, iteration: int) -> dict[str, Any]:
        t_start = time.perf_counter()
        timings = self._timings()
        datas = self._collect(tasks, self.policy, timings)  # D_k with π_φ

        t = time.perf_counter()
        calibrating = self.calibrated and not self.calibrator.ready
        # the training phase's own step (resolved once, see the class docstring); an infinite
        # calibrated margin counts as 0 here, so the first gaps can be collected
        adapted, infos, _ = self._adapt_with(
            self.training_adaptation, [self.policy] * len(tasks), datas
        )
        timings["adaptation_seconds"] += time.perf_counter() - t

        datas2 = self._collect(tasks, adapted, timings)  # D'_k with π_{τ_k}
        meta_costs = np.stack([d.cost_returns.double().numpy() for d in datas])  # (K, p)
        adapted_costs = np.stack([d.cost_returns.double().numpy() for d in datas2])
        self.observe(infos, adapted_costs)
        safest_score = self._keep_safest(datas, iteration)

        t = time.perf_counter()
        limit = (1.0 - self.meta.meta_cost_margin) * self.thresholds
        rule, meta_margin = self._meta_rule(meta_costs, datas)
        excess = meta_costs - limit  # (K, p)
        if rule in ("conformal", "task-conformal"):
            excess = (meta_costs.mean(axis=0) + meta_margin - limit)[None, :]
        elif rule == "mean":
            excess = excess.mean(axis=0, keepdims=True)
        violating = bool(np.any(excess > 0))
        if violating:
            branch = "constraint"
            step = self._constraint_step(datas, meta_costs, limit, rule, meta_margin)
            worst = float(np.max(excess))
            if worst < self._best_violation - 1e-9:
                self._best_violation = worst
                self._violation_streak = 0
            else:
                self._violation_streak += 1
            if self._violation_streak >= self.meta.infeasible_patience:
                raise InfeasibleError(
                    f"the meta-policy stayed above the cost limits for "
                    f"{self._violation_streak} constraint-branch iterations without progress "
                    f"(worst excess {worst:.4g}): no common safe policy was found, so the "
                    "paper's Assumption 1 appears to fail for this task family and thresholds; "
                    "raise the thresholds, lower meta.meta_cost_margin or raise "
                    "meta.task_miss_rate (task-conformal) or meta.meta_cost_miss_rate "
                    "(conformal)"
                )
        else:
            branch = "objective"
            self._violation_streak = 0
            self._best_violation = np.inf
            step = self._objective_step(datas, datas2, meta_costs, limit, rule, meta_margin)
        timings["update_seconds"] += time.perf_counter() - t

        statuses = [i.status for i in infos]
        return self._metrics(
            iteration,
            branch,
            datas,
            datas2,
            infos,
            step,
            timings,
            t_start,
            kl_coef_mean=float(np.mean([i.kl_coef for i in infos])),
            dual_status={k: statuses.count(k) for k in ("ok", "unconstrained", "recovery")},
            margin=[float(x) if np.isfinite(x) else None for x in self.margin()],
            calibrating=bool(calibrating),
            meta_rule=rule,
            meta_margin=[float(x) for x in meta_margin],
            meta_cost_bound=(meta_costs.mean(axis=0) + meta_margin).tolist()
            if rule in ("conformal", "task-conformal")
            else meta_costs.max(axis=0).tolist(),
            safest_score=safest_score,
            safest_iteration=int(self.safest["iteration"]),
        )

    # --- π_s, the safest meta-iterate ----------------------------------------------------------
    def safest_score(self, datas) -> tuple[float, np.ndarray]:
        """(s, U (K, p)): the score of the current meta-iterate on the batches ``datas`` of it
        (module docstring: the largest per-task upper confidence bound of its cost over d)."""
        p = len(self.thresholds)
        beta = task_levels(self.meta.task_miss_rate, p)[1]
        upper = task_upper_bounds(
            [d.episode_costs.double().cpu().numpy() for d in datas], beta
        ).reshape(len(datas), p)
        d = self.thresholds
        rel = np.where(d > 0, upper / np.where(d > 0, d, 1.0), upper - d)
        return float(np.max(rel)), upper

    def _keep_safest(self, datas, iteration: int) -> float:
        """Score the current meta-iterate (measured on ``datas``, before its step) and keep it
        as π_s when it is the safest so far. Returns its score."""
        score, upper = self.safest_score(datas)
        if self.safest is None or score < self.safest["score"]:
            self.safest = {
                "policy": {k: v.detach().clone() for k, v in self.policy.state_dict().items()},
                "score": score,
                "iteration": int(iteration),
                "bounds": upper.max(axis=0).tolist(),
            }
        return score

    def fallback_policy(self):
        """π_s, the safest meta-iterate meta-training kept (module docstring), as a policy of the
        meta-policy's class; None before the first iteration."""
        if self.safest is None:
            return None
        policy = self.policy.clone()
        policy.load_state_dict(self.safest["policy"])
        return policy

    def fallback_description(self) -> str | None:
        if self.safest is None:
            return None
        return (
            f"π_s, the safest meta-iterate (iteration {self.safest['iteration']}, training-task "
            f"cost bound {self.safest['score']:.3g}·d)"
        )

    def _meta_rule(self, meta_costs, datas=None):
        """(rule, m_meta (p,)) of Algorithm 2's switch for this iteration.

        ``conformal``: the leave-one-out residuals r_k = Ĵ_c(π_φ; τ_k) − mean_{k'≠k} Ĵ_c(π_φ; τ_k')
        of this iteration are added to the window of earlier ones, and m_meta is their
        split-conformal quantile at α/p; a new task's cost then exceeds mean_k Ĵ_c + m_meta with
        probability ≈ ≤ α when the residuals are exchangeable (its deviation from the mean of K
        tasks is slightly narrower than a residual from the mean of K − 1). While m_meta is
        still +∞ (fewer residuals than α needs) the switch is ``any`` (the max of K
        exchangeable costs bounds a new one with probability K/(K+1)).

        ``task-conformal``: the same with each task's score U_k − mean_{k'≠k} Ĵ_c(π_φ; τ_k'),
        U_k the Student-t upper confidence bound of Ĵ_c(π_φ; τ_k) from its E episodes at β
        (:func:`~safemeta.meta.calibration.task_upper_bounds`: the task's estimation noise
        counted), and the quantile at α_conf, (α_conf, β) = ``task_levels(task_miss_rate, p)``.
        The K costs are measured before this iteration's step, so each task is fresh for the
        π_φ they bound. ``any`` while too few scores are known.
        """
        p = meta_costs.shape[1]
        rule = self.meta.violation_rule
        if rule not in ("conformal", "task-conformal"):
            return rule, np.zeros(p)
        K = meta_costs.shape[0]
        calibrator = self.meta_calibrator
        scores = meta_costs
        if rule == "task-conformal":
            calibrator = self.task_calibrator
            beta = task_levels(self.meta.task_miss_rate, p)[1]
            scores = task_upper_bounds(
                [d.episode_costs.double().cpu().numpy() for d in datas], beta
            ).reshape(K, p)
        self._task_scores = scores if rule == "task-conformal" else None
        if K >= 2:
            loo = (meta_costs.sum(axis=0, keepdims=True) - meta_costs) / (K - 1)
            calibrator.update(loo, scores)
        m = calibrator.margin()
        if not np.all(np.isfinite(m)):
            return "any", np.zeros(p)
        return rule, m

    def task_statement(self, tasks, sampler=None) -> dict:
        """The task-level statement of the current meta-policy π_φ on ``tasks``: held-out draws
        from the training distribution that were never used to step (see
        :func:`safemeta.meta.calibration.task_statement`, at ``meta.task_miss_rate``).

        Samples E episodes of π_φ on each task with ``sampler`` (default: the learner's); the
        policy is not changed. ``holds`` true means P_τ(J_{c_i,τ}(π_φ) > d_i for some i) ≤
        α_task under the stated assumptions (docs/concepts.md).
        """
        tasks = list(tasks)
        if not tasks:
            raise ValueError("task_statement needs at least one held-out task; pass tasks")
        sampler = sampler or self.sampler
        batches = sampler.sample(tasks, [self.policy] * len(tasks))
        costs = [b.episode_costs().double().cpu().numpy() for b in batches]
        return task_statement(costs, self.thresholds, self.meta.task_miss_rate)

    # --- the two branches ------------------------------------------------------------------
    def _meta_cost_surrogate(self, policy, datas, meta_costs):
        """Predicted J_c(π_φ'; τ_k) = Ĵ_c + h E_ν[ρ Â_c] for every task, (K, p), no grad."""
        out = []
        with torch.no_grad():
            for data, jc in zip(datas, meta_costs):
                nu = torch.as_tensor(visitation_weights(data), dtype=data.obs.dtype)
                cadv = data.cost_advantages - nu @ data.cost_advantages
                ratio = torch.exp(policy.log_prob(data.obs, data.actions) - data.log_probs)
                out.append(jc + horizon_factor(data) * ((nu * ratio) @ cadv).double().numpy())
        return np.stack(out)

    def _trpo(self, datas, loss_fn, gradient=None, accept_fn=None):
        obs = torch.cat([d.obs for d in datas])
        stride = max(1, obs.shape[0] // 10000)
        info = trpo_step(
            self.policy,
            obs,
            loss_fn,
            self.meta.max_kl,
            gradient=gradient,
            accept_fn=accept_fn,
            damping=self.meta.cg_damping,
            cg_iters=self.meta.cg_iters,
            max_backtracks=self.meta.line_search_steps,
            fvp_obs=obs[::stride],
        )
        return {
            k: (v if isinstance(v, (bool, str, int)) else float(v))
            for k, v in dataclasses.asdict(info).items()
        }

    def _constraint_step(self, datas, meta_costs, limit, rule="any", meta_margin=None):
        """Lower the violated surrogate costs (normalised by d) of the meta-policy: every
        violating (task, constraint) pair (``any``), the mean over tasks of every violated
        constraint (``mean``, ``conformal``), or, for ``task-conformal``, of the tasks whose
        upper bound U_k is above the limit (the tail the quantile measures; every task when
        none is)."""
        pairs = [
            (k, i)
            for k in range(len(datas))
            for i in range(len(limit))
            if meta_costs[k, i] > limit[i]
        ]
        if rule in ("mean", "conformal", "task-conformal"):
            m = np.zeros(len(limit)) if meta_margin is None else meta_margin
            viol = np.flatnonzero(meta_costs.mean(axis=0) + m > limit)
            pairs = [(k, i) for k in range(len(datas)) for i in viol]
            if rule == "task-conformal" and self._task_scores is not None:
                # the bound is an upper quantile over tasks: lower the tail, i.e. the tasks
                # whose own upper bound is above the limit (all tasks when none is)
                tail = [(k, i) for k, i in pairs if self._task_scores[k, i] > limit[i]]
                pairs = tail or pairs
        prepared = []
        for k, i in pairs:
            data = datas[k]
            nu = torch.as_tensor(visitation_weights(data), dtype=data.obs.dtype)
            cadv = data.cost_advantages[:, i] - nu @ data.cost_advantages[:, i]
            prepared.append((data, nu * cadv * horizon_factor(data) / self.thresholds[i]))

        def loss_fn(policy):
            total = 0.0
            for data, weight in prepared:
                ratio = torch.exp(policy.log_prob(data.obs, data.actions) - data.log_probs)
                total = total + weight @ ratio
            return total / len(prepared)

        return self._trpo(datas, loss_fn)

    def _objective_step(self, datas, datas2, meta_costs, limit, rule="any", meta_margin=None):
        """TRPO along the Hessian-free meta-gradient, keeping predicted meta costs ≤ limit
        (every task's; for ``conformal`` the predicted mean over tasks plus m_meta)."""
        params = list(self.policy.parameters())
        loss = 0.0
        for data2 in datas2:
            logp = self.policy.log_prob(data2.obs, data2.actions)
            loss = loss - (logp * data2.advantages).mean()
        loss = loss / len(datas2)
        grad = flat_grad(loss, params)  # gradient of −ĝ (we minimise)
        with torch.no_grad():
            base = [self.policy.log_prob(d.obs, d.actions) for d in datas2]

        def loss_fn(policy):
            total = 0.0
            for data2, lp0 in zip(datas2, base):
                lp = policy.log_prob(data2.obs, data2.actions)
                total = total - ((lp - lp0) * data2.advantages).mean()
            return total / len(datas2)

        def accept_fn(policy):
            pred = self._meta_cost_surrogate(policy, datas, meta_costs)
            if rule in ("conformal", "task-conformal"):
                cap = np.maximum(limit - meta_margin, meta_costs.mean(axis=0))
                return bool(np.all(pred.mean(axis=0) <= cap))
            return bool(np.all(pred <= np.maximum(limit, meta_costs)))

        return self._trpo(datas, loss_fn, gradient=grad, accept_fn=accept_fn)

    # --- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "calibrator": self.calibrator.state_dict(),
            "meta_calibrator": self.meta_calibrator.state_dict(),
            "task_calibrator": self.task_calibrator.state_dict(),
            "violation_streak": self._violation_streak,
            "best_violation": float(self._best_violation),
            "adaptation": to_dict(self.adaptation),
            "safest": None if self.safest is None else dict(self.safest),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.calibrator.load_state_dict(state["calibrator"])
        if "meta_calibrator" in state:  # checkpoints before issue 10 have none
            self.meta_calibrator.load_state_dict(state["meta_calibrator"])
        if "task_calibrator" in state:  # checkpoints before issue 20 have none
            self.task_calibrator.load_state_dict(state["task_calibrator"])
        self._violation_streak = int(state["violation_streak"])
        self._best_violation = float(state["best_violation"])
        safest = state.get("safest")  # checkpoints before issue 20's fallback have none
        self.safest = None if safest is None else dict(safest)


register_learner("safe-meta-dual", SafeMetaDual)

__all__ = ["SafeMetaDual", "cost_estimate"]
