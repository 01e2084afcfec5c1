"""``maml``: MAML-TRPO (Finn, Abbeel, Levine, ICML 2017), and what the baseline learners share.

Each meta-iteration, on K training tasks:

1. D_k: episodes of π_φ on τ_k → Â, Â_c (the shared sampler and estimator);
2. inner step (the ``pg`` rule): θ_k(φ) = φ + α ∇_φ L_k(φ), with the ratio-form surrogate
   L_k(φ) = Σ_n w_n exp(log π_φ(a_n|s_n) − log π_φ₀(a_n|s_n)) Ã_n and Ã = Â − κ Σ_i Â_{c_i}
   (κ = ``adaptation.penalty``: "MAML with penalty"; 0 = reward only), standardised;
3. D'_k: episodes of π_{θ_k} on τ_k → Â';
4. outer TRPO step on φ for the post-adaptation surrogate

       F(φ) = mean_k mean_{n ∈ D'_k} ρ_k,n(φ) Ã'_n,
       ρ_k,n(φ) = exp(log π_{θ_k(φ)}(a'_n|s'_n) − log π_{θ_k(φ₀)}(a'_n|s'_n)),

   (Ã' = Â' − κ Σ_i Â'_{c_i}), differentiating *through* the inner step: ∇_φ F = mean_k
   (I + α ∇²L_k(φ)) ∇_θ F_k(θ_k) by autograd (second order). The trust region is on the mean
   KL(π_{θ_k(φ₀)} ‖ π_{θ_k(φ)}) of the *adapted* policies on D'_k's states (as in Finn et al.'s
   code); its Fisher-vector products are Hessian-vector products through the inner step
   (autograd double backward), and the line search re-runs the inner step at every trial φ.

Meta-test adaptation is the same inner step, repeated (the ``pg`` rule with the same config).

Departures from the paper: the inner surrogate is the importance-ratio one, whose Hessian includes
the score-function term (Rothfuss et al. 2019, ProMP's "LVC"; Finn et al. differentiate
Σ log π · Â, whose Hessian omits it); the advantages come from the shared estimator (GAE) rather
than a linear-feature baseline on Monte-Carlo returns (the default ``linear`` critic is close to
it); the KL of the trust region is estimated on at most ``KL_STATES`` states per task. The
sampling distribution's dependence on φ is ignored, as in the paper.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from safemeta.adaptation.pg import (
    PGConfig,
    functional_policy,
    pg_scores,
    pg_surrogate,
)
from safemeta.meta.base import LearnerBase, register_learner
from safemeta.policies.params import flat_params, set_flat_params
from safemeta.policies.trust_region import backtracking_line_search, conjugate_gradient

BaselineLearner = LearnerBase  # the baselines' shared base, under its first name

#: States per task on which the outer trust region's KL (and its Fisher) is estimated.
KL_STATES = 1000


def step_record(**values) -> dict[str, Any]:
    """A JSON-ready record of a meta-step (floats, ints, bools, strings)."""
    out = {}
    for k, v in values.items():
        if isinstance(v, (bool, str, int)) or v is None:
            out[k] = v
        elif isinstance(v, np.ndarray):
            out[k] = v.tolist()
        else:
            out[k] = float(v)
    return out


# --- MAML's maths (pure functions of φ and fixed batches) ---------------------------------------


def inner_parameters(dist, phi, datas, prepared, lr: float, create_graph: bool):
    """θ_k(φ) = φ + α ∇_φ L_k(φ) for every task: a list of flat tensors.

    ``prepared[k]`` = (w, Ã) of task k (:func:`~safemeta.adaptation.pg.pg_scores`). With
    ``create_graph`` the θ_k are differentiable functions of ``phi`` (which must require grad).
    """
    thetas = []
    for data, (w, score) in zip(datas, prepared):
        surrogate = pg_surrogate(dist.log_prob(dist(phi, data.obs), data.actions), data, w, score)
        (grad,) = torch.autograd.grad(surrogate, phi, create_graph=create_graph)
        thetas.append(phi + lr * grad)
    return thetas


def outer_scores(datas2, penalty: float) -> list[torch.Tensor]:
    """Ã'_k = Â' − κ Σ_i Â'_{c_i} on each post-adaptation batch (N'_k,)."""
    out = []
    for d in datas2:
        adv = d.advantages.to(d.obs.dtype)
        if penalty:
            adv = adv - penalty * d.cost_advantages.to(d.obs.dtype).sum(1)
        out.append(adv)
    return out


def outer_objective(dist, thetas, datas2, scores2) -> torch.Tensor:
    """F = mean_k mean_n exp(log π_θk(a'_n|s'_n) − log p'_n) Ã'_n (scalar)."""
    total = 0.0
    for theta, d2, score in zip(thetas, datas2, scores2):
        logp = dist.log_prob(dist(theta, d2.obs), d2.actions)
        total = total + (torch.exp(logp - d2.log_probs.to(logp.dtype)) * score).mean()
    return total / len(thetas)


def maml_meta_gradient(policy, datas, datas2, cfg: PGConfig) -> torch.Tensor:
    """∇_φ F(φ) at the policy's parameters, second order through the inner step (n,)."""
    dist = functional_policy(policy)
    phi = flat_params(policy).requires_grad_(True)
    prepared = [pg_scores(d, cfg) for d in datas]
    thetas = inner_parameters(dist, phi, datas, prepared, cfg.lr, create_graph=True)
    obj = outer_objective(dist, thetas, datas2, outer_scores(datas2, cfg.penalty))
    (grad,) = torch.autograd.grad(obj, phi)
    return grad.detach()


class MAML(BaselineLearner):
    """MAML-TRPO (see the module docstring); rule ``pg`` (``adaptation``: :class:`PGConfig`)."""

    name = "maml"
    rule_name = "pg"

    def iteration(self, tasks, iteration: int) -> dict[str, Any]:
        t_start = time.perf_counter()
        timings = self._timings()
        datas = self._collect(tasks, self.policy, timings)
        t = time.perf_counter()
        adapted, infos, _ = self.adapt([self.policy] * len(tasks), datas)
        timings["adaptation_seconds"] += time.perf_counter() - t
        datas2 = self._collect(tasks, adapted, timings)
        t = time.perf_counter()
        step = self._outer_step(datas, datas2)
        timings["update_seconds"] += time.perf_counter() - t
        return self._metrics(iteration, "objective", datas, datas2, infos, step, timings, t_start)

    def _outer_step(self, datas, datas2) -> dict[str, Any]:
        cfg: PGConfig = self.adaptation
        dist = functional_policy(self.policy)
        phi0 = flat_params(self.policy)
        phi = phi0.clone().requires_grad_(True)
        prepared = [pg_scores(d, cfg) for d in datas]
        scores2 = outer_scores(datas2, cfg.penalty)
        thetas = inner_parameters(dist, phi, datas, prepared, cfg.lr, create_graph=True)
        obj = outer_objective(dist, thetas, datas2, scores2)
        (g,) = torch.autograd.grad(obj, phi, retain_graph=True)
        obj0 = float(obj.detach())

        kl_obs = [d2.obs[:: max(1, d2.obs.shape[0] // KL_STATES)] for d2 in datas2]
        with torch.no_grad():
            old = [dist(th.detach(), o) for th, o in zip(thetas, kl_obs)]

        def mean_kl(ths):
            total = 0.0
            for th, o, old_params in zip(ths, kl_obs, old):
                total = total + dist.kl(old_params, dist(th, o)).mean()
            return total / len(ths)

        (grad_kl,) = torch.autograd.grad(mean_kl(thetas), phi, create_graph=True)
        damping = self.meta.cg_damping

        def fvp(v):
            (hv,) = torch.autograd.grad(grad_kl @ v.detach(), phi, retain_graph=True)
            return hv + damping * v

        x = conjugate_gradient(fvp, g.detach(), iters=self.meta.cg_iters)
        shs = float(x @ fvp(x))
        if not (math.isfinite(shs) and shs > 0):
            return step_record(accepted=False, reason="Fisher quadratic form not positive")
        full = math.sqrt(2 * self.meta.max_kl / shs) * x
        last: dict[str, float] = {}

        def f(candidate):  # minimised: −F at the trial φ, inner step re-run
            trial = candidate.detach().clone().requires_grad_(True)
            ths = inner_parameters(dist, trial, datas, prepared, cfg.lr, create_graph=False)
            ths = [th.detach() for th in ths]
            with torch.no_grad():
                last["kl"] = float(mean_kl(ths))
                return -float(outer_objective(dist, ths, datas2, scores2))

        def accept(candidate, improvement, expected):
            return improvement > 0 and last["kl"] <= self.meta.max_kl

        res = backtracking_line_search(
            f,
            phi0,
            full,
            float(g @ full),
            accept,
            self.meta.line_search_steps,
            0.5,
            f0=-obj0,
        )
        set_flat_params(self.policy, res.x)
        return step_record(
            accepted=res.accepted,
            step_fraction=res.step_fraction,
            backtracks=res.backtracks,
            kl=last.get("kl", 0.0) if res.accepted else 0.0,
            objective_before=obj0,
            objective_after=-res.value,
            grad_norm=float(g.norm()),
        )


register_learner("maml", MAML)

__all__ = ["MAML", "BaselineLearner", "inner_parameters", "maml_meta_gradient", "outer_objective"]
