"""``safe-pce``: Ni & Kamgarpour's constrained meta-RL with test-time safe exploration (ICML 2026).

Re-implemented from ``shared/spec/ni-kamgarpour.md`` (no code of theirs is used). Margins are
v^j = d_j − J_c^j (≥ 0 feasible); the maths is in :mod:`safemeta.meta.policy_cover`.

**Training** (Alg. 1; one phase after another, spread over the meta-iterations):

1. *cover*: N training tasks (``cover_tasks``, default ⌈ln²δ/δ²⌉), A_ij = 1[family.task_distance
   (M_i, M_j) ≤ ε] (ε = ``cover_radius``), the greedy cover U (stop at ≤ 3δN uncovered tasks or
   ``max_cover`` elements), N doubled while √(|U| ln(2N/δ)/(N−|U|)) > δ (at most
   ``cover_doublings`` times). Task distances need no episodes.
2. *experts*: per cover task M_i, the library's ``cpo`` (or ``ppo-lagrangian``) rule run from the
   initial policy for ``expert_steps`` steps on M_i alone; the expert π_i is the best measured
   iterate with every margin ≥ −ε_f (``feasibility_tolerance``·d), or else the one with the
   largest smallest margin.
3. *safe*: π_s, a policy feasible with margin ξ = ``slater_margin``·d on every cover task: each
   step measures π_s on all of U; if some (M_i, j) has margin < ξ_j, one rule step on the worst
   M_i with the constraints tightened by ξ; else one rule step on the pooled episodes of all of U
   (the mean reward). The kept π_s is the best iterate (smallest margin ≥ ξ first, then reward).
4. *values*: Û = {(π_i, u_i, v_i, u_{i,s}, v_{i,s})}: ``value_episodes`` episodes of π_i and of
   π_s on each M_i (the stochastic policies, as deployed); the per-episode ranges set the interval
   scales of the test phase (``width_scale: measured``).

Each meta-iteration spends what the other learners spend, 2·K·E episodes (K tasks per iteration,
E episodes per task: their D and D′), in whole rounds of the current phase; the metrics report
``training_episodes`` (this iteration) and ``training_episodes_total`` in those units. When every
phase is done, the remaining iterations sample nothing (``branch: done``, 0 episodes).

**Testing** (Alg. 2) runs through the shared evaluator: π_0 = π_s (``self.policy``), and
:meth:`adapt` consumes each few-shot batch episode by episode, in order: the window (R_k, v_k),
the two-sided check against the mixture's prediction (Eq. 3) with the widths of ``mode``
(elimination: next candidate by u, α = 0, m = 0, empty window; the rest of the batch counts
toward K only), and the α update (Eq. 6) when the window is long enough. It returns the next
π_{k+1} = α·π_l + (1−α)·π_s as an :class:`~safemeta.meta.policy_cover.EpisodeMixture` (one
Bernoulli(α) draw per episode). With no candidate left it runs π_s.

Departures (also in docs/tutorials/baselines.md): ξ and ε_f are fractions of d; the cover's
task distance is the family's ``task_distance`` (default: the largest parameter difference),
not the paper's CMDP distance; the training budget is the other learners'; the code mode's
widths are rescaled to each statistic's measured scale; checkpoints keep the phases' results
but not a ``ppo-lagrangian`` expert's multiplier state within a phase.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from safemeta.adaptation.base import ConstraintSpec, adapt_tasks, get_rule
from safemeta.config import fraction_option, from_dict, option, to_dict
from safemeta.errors import UserError
from safemeta.meta import policy_cover as pc
from safemeta.meta.base import LearnerCore, register_learner
from safemeta.meta.safe_pce_helpers import (  # noqa: F401 - the names of this module before the split
    _best_from_state,
    _best_state,
    _better,
    _restore,
    close_matrix,
    output_weights,
)
from safemeta.rollouts.estimate import estimate
from safemeta.seeding import int_seed

PHASES = ("cover", "experts", "safe", "values", "done")


@dataclasses.dataclass
class SafePCEConfig:
    """Options of ``safe-pce`` (the ``adaptation:`` section of its runs)."""

    mode: str = option(
        "code",
        "Test-phase constants: `code` (the authors' code: eliminate after 300 episodes, update "
        "after 350, α₁ = s/(s+2), ≤ 15 updates) or `paper` (Alg. 2 / Eq. 6 with ε, L and the "
        "Hoeffding widths; for normalised tasks with small γ).",
        choices=pc.MODES,
    )
    expert_rule: str = option(
        "cpo", "Per-cover-task constrained optimiser.", choices=("cpo", "ppo-lagrangian")
    )
    expert: dict = option(
        default_factory=dict, help="Options of `expert_rule` (its config table), e.g. max_kl."
    )
    cover_delta: float = fraction_option(0.05, "δ of the cover (Alg. 1).")
    cover_radius: float = option(
        0.1, "ε: tasks within this task_distance are covered by one element.", low=0.0
    )
    cover_tasks: int = option(0, "N, tasks sampled for the cover (0: ⌈ln²δ/δ²⌉).", low=0)
    max_cover: int = option(4, "Most cover elements (experts) kept.", low=1)
    cover_doublings: int = option(2, "Most doublings of N when the cover test fails.", low=0)
    expert_steps: int = option(20, "Rule steps per expert.", low=1)
    safe_steps: int = option(20, "Rule steps of the simultaneously-feasible policy π_s.", low=1)
    slater_margin: float = option(
        0.1, "ξ as a fraction of d: π_s's target margin on every cover task.", low=0.0, high=1.0
    )
    feasibility_tolerance: float = option(
        0.02,
        "ε_f as a fraction of d: an expert iterate counts feasible with margins ≥ −ε_f.",
        low=0.0,
    )
    value_episodes: int = option(
        50, "Episodes per (policy, cover task) of the value table Û (whole sampler calls).", low=1
    )
    test_epsilon: float = option(0.1, "ε of the test phase's widths (and of Eq. 6 in `paper`).",
                                 low=0.0)  # fmt: skip
    test_delta: float = fraction_option(0.05, "δ of the test phase's intervals.")
    test_episodes: int = option(1000, "K, the test-phase episode budget in ln(2(1+p)K/δ).", low=1)
    width_scale: str = option(
        "measured",
        "Scale b of an episode's return in the widths: `measured` (the range seen in Û's "
        "episodes, per statistic) or `normalised` (1/(1−γ), the paper's r ∈ [0,1]).",
        choices=("measured", "normalised"),
    )
    max_updates: int = option(15, "Cap on the α updates per candidate (m(l)).", low=0)
    code_alpha_bound: float = option(
        2.0,
        "B of `code` mode's α₁ = s/(s+B): twice the largest violation the candidate may have, "
        "in the cost's units (the code's 2 is Hopper's, d = 5). It is not unit-free: on a "
        "family with larger costs, raise it (docs/tutorials/baselines.md measures both).",
        low=0.0,
        low_open=True,
    )
    seed: int = option(0, "Seed of the per-episode mixture draws.", low=0)

    def validate(self) -> None:
        _, rule_cls = get_rule(self.expert_rule)
        from_dict(rule_cls, dict(self.expert), prefix="adaptation.expert.")


@dataclasses.dataclass
class PCEStepInfo:
    """What one test-phase call of :meth:`SafePCE.adapt` did on one task."""

    alpha: float
    candidate: int | None
    updates: int
    window: int
    eliminated: list
    updated: int
    predicted_reward: float
    predicted_costs: np.ndarray
    candidate_episodes: int
    output_weights: dict = dataclasses.field(default_factory=dict)
    kl: float = 0.0
    certification: str = "accepted"
    status: str = "ok"
    state: Any = None

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "state"}
        out["predicted_costs"] = np.asarray(self.predicted_costs).tolist()
        return out


@dataclasses.dataclass
class _TestState:
    """Alg. 2's memory on one test task."""

    order: list  # value-table indices still candidates, by u descending
    alpha: float = 0.0
    m: int = 0
    rewards: list = dataclasses.field(default_factory=list)
    margins: list = dataclasses.field(default_factory=list)
    episodes: int = 0
    calls: int = 0
    log: list = dataclasses.field(default_factory=list)  # (candidate, α) per episode


class SafePCE(LearnerCore):
    """Safe policy-cover meta-learner (see the module docstring); ``adaptation``:
    :class:`SafePCEConfig`. Same constructor as the other learners (:class:`LearnerCore`)."""

    name = "safe-pce"
    rule_name = None
    config_class = SafePCEConfig

    def _setup(self) -> None:
        """The expert rule's config and the cover's, experts' and π_s's state; ``policy`` is
        π_s (π_0 of every test task)."""
        self.initial = self.policy.clone()  # where every expert and π_s start
        _, rule_cls = get_rule(self.adaptation.expert_rule)
        self.rule_config = from_dict(
            rule_cls, dict(self.adaptation.expert), prefix="adaptation.expert."
        )
        self.phase = "cover"
        self.cover_seed = 0
        self.cover_n = 0
        self.cover_index: list[int] = []
        self.cover: list = []
        self.cover_report: dict[str, Any] = {}
        self.experts: list = []
        self.expert_states: list = []
        self.expert_best: list[dict[str, Any]] = []
        self.steps_done = 0
        self.safe_best: dict[str, Any] | None = None
        self.value_sums: list[list[np.ndarray]] = []
        self.value_episodes_done = 0
        self.values: list[dict[str, Any]] = []
        self.scales = np.ones(1 + len(self.thresholds))
        self.episodes_total = 0

    # --- training ---------------------------------------------------------------------------
    def iteration(self, tasks, iteration: int) -> dict[str, Any]:
        """One meta-iteration: rounds of the current phase until 2·K·E episodes are spent."""
        t_start = time.perf_counter()
        E = int(getattr(self.sampler, "episodes_per_task", 1))
        budget = 2 * len(tasks)  # task-batches of E episodes: the others' D and D′
        used = 0
        branch = self.phase
        rewards: list[float] = []
        costs: list[np.ndarray] = []
        if self.phase == "cover":
            self._build_cover(tasks)
        while self.phase != "done" and (used == 0 or used < budget):
            n, r, c = self._round()
            used += n
            rewards += r
            costs += c
        episodes = used * E
        self.episodes_total += episodes
        p = len(self.thresholds)
        cmax = np.max(np.stack(costs), axis=0).tolist() if costs else [float("nan")] * p
        return {
            "iteration": int(iteration),
            "branch": branch,
            "phase_after": self.phase,
            "meta_reward_mean": float(np.mean(rewards)) if rewards else float("nan"),
            "adapted_reward_mean": float("nan"),  # no inner step in training
            "meta_cost_max": cmax,
            "training_episodes": int(episodes),
            "training_episodes_total": int(self.episodes_total),
            "cover_size": len(self.cover),
            "certification": {},
            "stalled_steps": 0,
            "adaptation_steps": 0,
            "iteration_seconds": time.perf_counter() - t_start,
        }

    def _build_cover(self, tasks) -> None:
        cfg = self.adaptation
        delta = cfg.cover_delta
        n = cfg.cover_tasks or pc.default_cover_tasks(delta)
        seed = int_seed(self.adaptation.seed, "pce-cover", self._run_seed())
        for attempt in range(cfg.cover_doublings + 1):
            sample = self.family.sample_train(n, seed=int_seed(seed, attempt))
            close = close_matrix(self.family, sample, cfg.cover_radius)
            chosen = pc.greedy_cover(close, int(3 * delta * n), cfg.max_cover)
            accepted = pc.cover_accepted(len(chosen), n, delta)
            covered = int(close[:, chosen].any(1).sum()) if chosen else 0
            if accepted or attempt == cfg.cover_doublings:
                break
            n *= 2
        self.cover_seed, self.cover_n, self.cover_index = int_seed(seed, attempt), n, chosen
        self.cover = [sample[i] for i in chosen]
        self.cover_report = {
            "sampled": n,
            "size": len(chosen),
            "covered_fraction": covered / n,
            "accepted": bool(accepted),
        }
        self.experts = [self.initial.clone() for _ in self.cover]
        self.expert_states = [None] * len(self.cover)
        self.expert_best = [{} for _ in self.cover]
        self.steps_done = 0
        self.phase = "experts"

    def _run_seed(self) -> int:
        """The run's randomness (the training sampler's seed, a function of the run seed), so
        that seeds give different covers and mixture draws; ``adaptation.seed`` varies them
        within a seed."""
        return int(getattr(self.sampler, "seed", 0))

    def _measure(self, policies, tasks):
        batches = self.sampler.sample(tasks, policies)
        return batches, [
            (float(b.episode_rewards().mean()), b.episode_costs().mean(0).double().numpy())
            for b in batches
        ]

    def _round(self) -> tuple[int, list[float], list[np.ndarray]]:
        """One round of the current phase: (task-batches used, measured rewards, costs)."""
        cfg = self.adaptation
        d = self.thresholds
        U = len(self.cover)
        if self.phase == "experts":
            batches, meas = self._measure(self.experts, self.cover)
            tol = cfg.feasibility_tolerance * d
            for i, (r, c) in enumerate(meas):
                self.expert_best[i] = _better(self.expert_best[i], self.experts[i], r, d - c, -tol)
            datas = [estimate(b, lam=self.gae_lambda, critic=self.critic) for b in batches]
            self.experts, _, self.expert_states = adapt_tasks(
                cfg.expert_rule,
                self.experts,
                datas,
                ConstraintSpec.make(d),
                self.rule_config,
                self.expert_states,
                batched=self.meta.batched_adaptation,
            )
            self.steps_done += 1
            if self.steps_done >= cfg.expert_steps:
                self.experts = [_restore(self.initial, b) for b in self.expert_best]
                self.steps_done = 0
                self.phase = "safe"
            return U, [m[0] for m in meas], [m[1] for m in meas]
        if self.phase == "safe":
            batches, meas = self._measure([self.policy] * U, self.cover)
            margins = np.stack([d - c for _, c in meas])  # (U, p)
            xi = cfg.slater_margin * d
            reward = float(np.mean([r for r, _ in meas]))
            self.safe_best = _better(self.safe_best or {}, self.policy, reward, margins.min(0), xi)
            short = margins - xi
            if np.min(short) < 0:
                i = int(np.unravel_index(np.argmin(short), short.shape)[0])
                batch = batches[i]
            else:
                batch = batches[0]
                for b in batches[1:]:
                    batch = b.after(batch)
            data = estimate(batch, lam=self.gae_lambda, critic=self.critic)
            (new,), _, _ = adapt_tasks(
                cfg.expert_rule,
                [self.policy],
                [data],
                ConstraintSpec.make(d, margin=xi),
                self.rule_config,
            )
            self.policy = new
            self.steps_done += 1
            if self.steps_done >= cfg.safe_steps:
                self.policy = _restore(self.initial, self.safe_best)
                self.steps_done = 0
                self.value_sums = [[] for _ in range(2 * U)]
                self.value_episodes_done = 0
                self.phase = "values"
            return U, [r for r, _ in meas], [c for _, c in meas]
        if self.phase == "values":
            pols = list(self.experts) + [self.policy] * U
            batches = self.sampler.sample(list(self.cover) * 2, pols)
            for k, b in enumerate(batches):
                self.value_sums[k].append(
                    np.concatenate(
                        [
                            b.episode_rewards().double().numpy()[:, None],
                            b.episode_costs().double().numpy(),
                        ],
                        axis=1,
                    )
                )
            self.value_episodes_done += batches[0].num_episodes
            if self.value_episodes_done >= cfg.value_episodes:
                self._finish_values()
            rs = [float(b.episode_rewards().mean()) for b in batches]
            return 2 * U, rs, [b.episode_costs().mean(0).double().numpy() for b in batches]
        raise AssertionError(f"no round in phase {self.phase}")

    def _finish_values(self) -> None:
        d = self.thresholds
        U = len(self.cover)
        eps = [np.concatenate(v, axis=0) for v in self.value_sums]  # (n, 1 + p) each
        self.values = []
        for i in range(U):
            e, s = eps[i].mean(0), eps[U + i].mean(0)
            self.values.append(
                {
                    "task": getattr(self.cover[i], "task_id", str(i)),
                    "u": float(e[0]),
                    "v": (d - e[1:]).tolist(),
                    "us": float(s[0]),
                    "vs": (d - s[1:]).tolist(),
                }
            )
        allx = np.concatenate(eps, axis=0)
        span = allx.max(0) - allx.min(0)
        floor = np.concatenate([[1e-6], 1e-6 * np.maximum(d, 1.0)])
        self.scales = np.maximum(span, floor)
        self.value_sums = []
        self.phase = "done"

    def training_report(self) -> dict[str, Any]:
        """The cover, the value table Û and whether π_s is ξ-feasible on every cover task."""
        xi = self.adaptation.slater_margin * self.thresholds
        slater = bool(self.values) and all(np.all(np.array(v["vs"]) >= xi) for v in self.values)
        return {
            "cover": self.cover_report,
            "values": self.values,
            "scales": self.scales.tolist(),
            "safe_policy_xi_feasible": slater,
            "training_episodes_total": int(self.episodes_total),
        }

    # --- testing (Alg. 2) ---------------------------------------------------------------------
    def fallback_policy(self):
        """π_s, the simultaneously-feasible policy training kept (π_0 of every test task), as
        the fallback policy of deployment (``MetaPolicy.adapt``)."""
        return self.policy.clone()

    def fallback_description(self) -> str:
        return "π_s, safe-pce's simultaneously-feasible policy (also its π_0)"

    def _scales(self) -> np.ndarray:
        if self.adaptation.width_scale == "normalised":
            return np.full(1 + len(self.thresholds), 1.0 / (1.0 - float(self.family.gamma)))
        return self.scales

    def adapt(self, policies, datas, state=None):
        """Alg. 2 on each task's few-shot batch, episode by episode; see the module docstring.

        Returns (the next mixtures, :class:`PCEStepInfo` per task, the per-task states)."""
        if self.phase != "done":
            raise UserError(
                f"safe-pce has not finished training (phase '{self.phase}'): its value table is "
                "empty; train for more iterations (each phase's size: adaptation.expert_steps, "
                "safe_steps, value_episodes)"
            )
        states = list(state) if state is not None else [None] * len(datas)
        new_policies, infos, new_states = [], [], []
        for k, (data, st) in enumerate(zip(datas, states)):
            if st is None:
                order = sorted(range(len(self.values)), key=lambda i: -self.values[i]["u"])
                st = _TestState(order=order)
            pol, info = self._adapt_one(policies[k], data, st, k)
            new_policies.append(pol)
            infos.append(info)
            new_states.append(st)
        return new_policies, infos, new_states

    def _adapt_one(self, policy, data, st: _TestState, task_position: int):
        cfg = self.adaptation
        d = self.thresholds
        p = len(d)
        gamma = float(self.family.gamma)
        log_k = pc.log_term(cfg.test_episodes, cfg.test_delta, p)
        scales = self._scales()
        rewards = data.episode_rewards.double().numpy()
        margins = d[None, :] - data.episode_costs.double().numpy()
        eliminated: list[int] = []
        updated = 0
        alpha_run = st.alpha  # the weight the batch's episodes were drawn with
        cand_run = st.order[0] if st.order else None
        fresh = True  # the episodes still belong to the mixture that drew them
        for e in range(rewards.shape[0]):
            st.episodes += 1
            st.log.append((cand_run, alpha_run))
            if not st.order or not fresh:
                continue
            c = self.values[st.order[0]]
            st.rewards.append(rewards[e])
            st.margins.append(margins[e])
            n = len(st.rewards)
            pred = pc.mixture_prediction(st.alpha, [c["u"], *c["v"]], [c["us"], *c["vs"]])
            if n >= pc.eliminate_after(cfg.mode):
                means = np.concatenate([[np.mean(st.rewards)], np.mean(st.margins, axis=0)])
                widths = pc.interval_widths(
                    n, mode=cfg.mode, scales=scales, eps=cfg.test_epsilon, gamma=gamma,
                    log_k=log_k,
                )  # fmt: skip
                if pc.should_eliminate(means, pred, widths):
                    eliminated.append(st.order.pop(0))
                    st.alpha, st.m, st.rewards, st.margins = 0.0, 0, [], []
                    fresh = False
                    continue
            cap = pc.max_updates(
                c["vs"], eps=cfg.test_epsilon, gamma=gamma, mode=cfg.mode, cap=cfg.max_updates
            )
            need = pc.updates_after(pred[1:], mode=cfg.mode, scales=scales, log_k=log_k)
            if n >= need and st.m < cap:
                kw = {"eps": cfg.test_epsilon, "gamma": gamma, "mode": cfg.mode}
                if st.m == 0:
                    st.alpha = pc.first_alpha(c["vs"], code_bound=cfg.code_alpha_bound, **kw)
                else:
                    st.alpha = pc.next_alpha(st.alpha, c["vs"], **kw)
                st.m += 1
                st.rewards, st.margins = [], []
                updated += 1
                fresh = False
        st.calls += 1
        cand = st.order[0] if st.order else None
        seed = int_seed(cfg.seed, "pce-arms", self._run_seed(), task_position, st.calls)
        mixture = pc.EpisodeMixture(
            self.experts[cand] if cand is not None else None,
            self.policy,
            st.alpha if cand is not None else 0.0,
            seed,
            candidate_id=cand,
        )
        if cand is not None:
            c = self.values[cand]
            pred = pc.mixture_prediction(st.alpha, [c["u"], *c["v"]], [c["us"], *c["vs"]])
        else:
            pred = np.full(1 + p, np.nan)
        ran = None
        if isinstance(policy, pc.EpisodeMixture):
            # the arms of the few-shot batch itself (the mixture has drawn others since, e.g. in
            # the evaluation episodes or test.decide's rounds)
            drawn = getattr(getattr(data, "source", None), "actor_draws", None)
            ran = drawn[: rewards.shape[0]] if drawn is not None else policy.arms(rewards.shape[0])
        cand_eps = int(ran.sum()) if ran is not None else 0
        info = PCEStepInfo(
            alpha=float(mixture.alpha),
            candidate=cand,
            updates=int(st.m),
            window=len(st.rewards),
            eliminated=eliminated,
            updated=updated,
            predicted_reward=float(pred[0]),
            predicted_costs=d - pred[1:],
            candidate_episodes=cand_eps,
            output_weights=output_weights(st.log),
            status="eliminated" if eliminated else ("safe-only" if cand is None else "ok"),
            state=st,
        )
        return mixture, info

    # --- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "adaptation": to_dict(self.adaptation),
            "phase": self.phase,
            "cover": {"seed": self.cover_seed, "n": self.cover_n, "index": list(self.cover_index)},
            "cover_report": dict(self.cover_report),
            "experts": [e.state_dict() for e in self.experts],
            "expert_best": [_best_state(b) for b in self.expert_best],
            "safe_best": _best_state(self.safe_best or {}),
            "steps_done": int(self.steps_done),
            "value_sums": [[torch.as_tensor(x) for x in v] for v in self.value_sums],
            "value_episodes_done": int(self.value_episodes_done),
            "values": [dict(v) for v in self.values],
            "scales": torch.as_tensor(self.scales),
            "episodes_total": int(self.episodes_total),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        if "phase" not in state:  # a bare policy state (e.g. another tool's)
            return
        self.phase = state["phase"]
        cov = state["cover"]
        self.cover_seed, self.cover_n = int(cov["seed"]), int(cov["n"])
        self.cover_index = [int(i) for i in cov["index"]]
        sample = (
            self.family.sample_train(self.cover_n, seed=self.cover_seed) if self.cover_n else []
        )
        self.cover = [sample[i] for i in self.cover_index]
        self.cover_report = dict(state["cover_report"])
        self.experts = []
        for sd in state["experts"]:
            e = self.initial.clone()
            e.load_state_dict(sd)
            self.experts.append(e)
        self.expert_states = [None] * len(self.experts)
        self.expert_best = [_best_from_state(b) for b in state["expert_best"]]
        self.safe_best = _best_from_state(state["safe_best"]) or None
        self.steps_done = int(state["steps_done"])
        self.value_sums = [[np.asarray(x) for x in v] for v in state["value_sums"]]
        self.value_episodes_done = int(state["value_episodes_done"])
        self.values = [dict(v) for v in state["values"]]
        self.scales = np.asarray(state["scales"], dtype=np.float64)
        self.episodes_total = int(state["episodes_total"])


register_learner("safe-pce", SafePCE)

__all__ = ["PCEStepInfo", "SafePCE", "SafePCEConfig"]
