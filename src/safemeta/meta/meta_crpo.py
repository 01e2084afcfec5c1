"""``meta-crpo``: Meta-CRPO (Khattar, Ding, Sel, Lavaei, Jin, ICLR 2023, "A CMDP-within-online
framework for Meta-Safe Reinforcement Learning"), with CRPO (Xu, Liang, Lan, ICML 2021) within
each task.

Each meta-iteration, on K training tasks:

1. within-task: from π_φ, ``inner_steps`` CRPO steps per task (the ``crpo`` rule), each on a
   fresh batch of the current policy: D_k with π_φ → θ_k¹, D'_k with π_{θ_k¹} → θ_k² (the default
   ``inner_steps = 2`` uses the same two batches per task and iteration as the other learners);
   θ_k* = the last iterate is task k's CRPO solution;
2. meta-update (the online learner over tasks): move the initialisation toward the task
   solutions, minimising the mean distance between π_φ and the π_{θ_k*}:
   - ``distance="kl"`` (default): a TRPO step on mean_k E_{s∈D_k} KL(π_{θ_k*}(.|s) ‖ π_φ(.|s))
     (the KL of the within-task bound) with the shared trust region ``meta.max_kl``;
   - ``distance="parameters"``: φ ← φ + β·mean_k(θ_k* − φ) (the gradient step on
     ½ mean_k ‖φ − θ_k*‖², Reptile-like), with the largest β ∈ {1, ½, ¼, ...} whose
     mean KL(π_φ ‖ π_φ') ≤ ``meta.max_kl``.

Meta-test adaptation: CRPO steps (the ``crpo`` rule with the same config).

Departures from the paper: Khattar et al. run CRPO to (near) convergence within each task and
update the initialisation (and the step sizes) by online gradient descent on the within-task
suboptimality and violation bounds; here the within-task solver is truncated at ``inner_steps``
steps (the budget every learner gets), and only the initialisation is learned (no dynamic step
size or regret-bound-driven learning rate); the distance is the KL or the squared parameter
distance, in a trust region. ``distance`` and ``inner_steps`` are constructor keywords (defaults
``"kl"`` and 2), as the run configuration has no learner-specific section.
"""

from __future__ import annotations

import time
from typing import Any

import torch

from safemeta.errors import UserError
from safemeta.meta.base import register_learner
from safemeta.meta.maml import BaselineLearner, step_record
from safemeta.policies.params import flat_params, set_flat_params
from safemeta.policies.trust_region import trpo_step

#: States per task on which the meta-update's KL is measured.
KL_STATES = 1000


class MetaCRPO(BaselineLearner):
    """Meta-CRPO (see the module docstring); rule ``crpo`` (``adaptation``: :class:`CRPOConfig`)."""

    name = "meta-crpo"
    rule_name = "crpo"

    def __init__(self, *args, distance: str = "kl", inner_steps: int = 2, **kwargs):
        super().__init__(*args, **kwargs)
        if distance not in ("kl", "parameters"):
            raise UserError(f"meta-crpo distance must be 'kl' or 'parameters', got {distance!r}")
        if int(inner_steps) < 1:
            raise UserError(f"meta-crpo inner_steps must be >= 1, got {inner_steps}")
        self.distance = distance
        self.inner_steps = int(inner_steps)

    def iteration(self, tasks, iteration: int) -> dict[str, Any]:
        t_start = time.perf_counter()
        timings = self._timings()
        policies = [self.policy] * len(tasks)
        batches: list = []
        first_infos: list = []
        for j in range(self.inner_steps):
            datas = self._collect(tasks, policies if j else self.policy, timings)
            batches.append(datas)
            t = time.perf_counter()
            policies, infos, _ = self.adapt(policies, datas)
            timings["adaptation_seconds"] += time.perf_counter() - t
            if j == 0:
                first_infos = infos
        datas, datas2 = batches[0], batches[min(1, len(batches) - 1)]
        t = time.perf_counter()
        step = self._move_toward(policies, datas)
        timings["update_seconds"] += time.perf_counter() - t
        branches = [i.branch for i in first_infos]
        return self._metrics(
            iteration,
            "objective",
            datas,
            datas2,
            first_infos,
            step,
            timings,
            t_start,
            inner_cost_steps=int(branches.count("cost")),
        )

    def _move_toward(self, solutions, datas) -> dict[str, Any]:
        obs = torch.cat([d.obs[:: max(1, d.obs.shape[0] // KL_STATES)] for d in datas])
        sizes = [d.obs[:: max(1, d.obs.shape[0] // KL_STATES)].shape[0] for d in datas]
        with torch.no_grad():
            targets = [sol(o) for sol, o in zip(solutions, torch.split(obs, sizes))]
        if self.distance == "kl":

            def loss_fn(policy):
                total = 0.0
                for target, o in zip(targets, torch.split(obs, sizes)):
                    total = total + policy.dist_kl(target, policy(o)).mean()
                return total / len(targets)

            info = trpo_step(
                self.policy,
                obs,
                loss_fn,
                self.meta.max_kl,
                damping=self.meta.cg_damping,
                cg_iters=self.meta.cg_iters,
                max_backtracks=self.meta.line_search_steps,
            )
            return step_record(
                distance="kl",
                accepted=info.accepted,
                kl=info.kl,
                distance_before=info.loss_before,
                distance_after=info.loss_after,
            )
        phi = flat_params(self.policy)
        direction = torch.stack([flat_params(s) for s in solutions]).mean(0) - phi
        with torch.no_grad():
            old = self.policy(obs)
        beta, kl = 1.0, float("inf")
        for _ in range(self.meta.line_search_steps + 1):
            set_flat_params(self.policy, phi + beta * direction)
            with torch.no_grad():
                kl = float(self.policy.dist_kl(old, self.policy(obs)).mean())
            if kl <= self.meta.max_kl:
                break
            beta *= 0.5
        else:
            set_flat_params(self.policy, phi)
            beta, kl = 0.0, 0.0
        return step_record(
            distance="parameters", step_fraction=beta, kl=kl, distance_norm=float(direction.norm())
        )


register_learner("meta-crpo", MetaCRPO)

__all__ = ["MetaCRPO"]
