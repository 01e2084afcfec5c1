"""The estimator: from one task's :class:`EpisodeBatch` to the flat bundle the adaptation uses.

Step 1 of the practical adaptation step (method.md §2.3): fit the critics V and V_{c_i} (one
critic, k = 1 + p outputs) on the discounted rewards- and costs-to-go, compute GAE advantages
Â and Â_{c_i} for every alive step, and the per-episode discounted returns whose mean is Ĵ and
Ĵ_{c_i} (π_k; τ).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import torch

from safemeta.errors import UserError
from safemeta.rollouts.batch import EpisodeBatch
from safemeta.rollouts.critics import Critic, make_critic
from safemeta.rollouts.gae import discounted_returns, gae


@dataclasses.dataclass(frozen=True, eq=False)
class AdaptationBatch:
    """One task's estimates for one adaptation step, flat over the N alive steps.

    The n-th entries of ``obs``, ``actions``, ``log_probs``, ``advantages``, ``cost_advantages``
    and ``time_steps`` belong to the same step (order: by time, then episode). States s_n are
    draws from the discounted visitation ν^{π_k} only up to the γ^t weighting, as usual.

    Attributes:
        obs: s_n, ``(N, obs_dim)`` float32.
        actions: a_n (unclipped), ``(N, act_dim)`` float32.
        log_probs: log π_k(a_n|s_n) of the policy that collected the data, ``(N,)`` float32.
        advantages: Â^{π_k}(s_n, a_n), GAE(γ, λ), ``(N,)`` float32 (normalised only if asked).
        cost_advantages: Â^{π_k}_{c_i}(s_n, a_n), ``(N, p)`` float32, never normalised.
        time_steps: t of each sample, ``(N,)`` int64.
        episode_rewards: Σ_t γ^t r_t per episode, ``(E,)`` float64.
        episode_costs: Σ_t γ^t c_{i,t} per episode, ``(E, p)`` float64.
        gamma: γ. lam: GAE λ. task_index, task_id: which task.
        diagnostics: ``explained_variance_reward`` and ``explained_variance_cost{i}`` of the
            critic fits (1 − Var[G − V] / Var[G] on alive steps).
        episode_index: the episode e of each sample, ``(N,)`` int64 (None when built by hand:
            rules that split by episode then assume full-length episodes).
        td_errors: the TD residuals δ_t = r_t + γ V(s_{t+1}) − V(s_t) of the reward (column 0)
            and of every cost (columns 1..p), ``(N, 1 + p)`` float64 (None when built by hand):
            with ``episode_index`` and ``time_steps`` they give GAE advantages for any other λ
            (e.g. the lower-variance ones the high-confidence certificate tests with).
        source: the :class:`EpisodeBatch` the bundle was estimated from, and ``critic_spec`` the
            critic it was estimated with (a name, or an unfitted copy of the given instance):
            together they let :func:`held_out_td_errors` refit the critic on a subset of the
            episodes (None when built by hand).
        critic: the critic fitted by :func:`estimate` on all E episodes, when it was fresh
            (``critic`` given by name) and so belongs to this batch alone; None otherwise (a
            critic instance the caller may refit later, or a hand-built batch). A later step
            whose critic must be fitted on exactly these episodes (the high-confidence
            certificate's, with ``fit_on_previous_batch``) uses it instead of fitting again.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    cost_advantages: torch.Tensor
    time_steps: torch.Tensor
    episode_rewards: torch.Tensor
    episode_costs: torch.Tensor
    gamma: float
    lam: float
    task_index: int
    task_id: str
    diagnostics: dict[str, float] = dataclasses.field(default_factory=dict)
    episode_index: torch.Tensor | None = None
    td_errors: torch.Tensor | None = None
    source: EpisodeBatch | None = dataclasses.field(default=None, repr=False)
    critic_spec: str | Critic | None = dataclasses.field(default=None, repr=False)
    critic: Critic | None = dataclasses.field(default=None, repr=False)

    @property
    def num_samples(self) -> int:
        """N, the number of alive steps."""
        return int(self.advantages.shape[0])

    @property
    def num_episodes(self) -> int:
        """E."""
        return int(self.episode_rewards.shape[0])

    @property
    def num_costs(self) -> int:
        """p."""
        return int(self.episode_costs.shape[1])

    @property
    def reward_return(self) -> float:
        """Ĵ(π_k; τ): the mean discounted episode return (not normalised)."""
        return float(self.episode_rewards.mean())

    @property
    def cost_returns(self) -> torch.Tensor:
        """Ĵ_{c_i}(π_k; τ): the mean discounted episode cost, ``(p,)`` float64."""
        return self.episode_costs.mean(0)

    def cost_return_ucb(self, confidence: float = 0.95) -> torch.Tensor:
        """One-sided upper confidence bound on J_{c_i}(π_k; τ), ``(p,)`` float64.

        mean + t_{confidence, E−1} · s / √E over the E episodes (s the sample standard
        deviation): Student's t bound, exact for normal episode costs. The ``ucb`` cost estimate
        of method.md §2.3. Needs E ≥ 2.
        """
        if not 0.0 < confidence < 1.0:
            raise UserError(f"confidence must be in (0, 1), got {confidence}")
        E = self.num_episodes
        if E < 2:
            raise UserError(
                "an upper confidence bound on the cost needs at least 2 episodes per task; "
                "raise episodes_per_task"
            )
        from scipy.stats import t as student_t

        q = float(student_t.ppf(confidence, E - 1))
        std = self.episode_costs.std(0, correction=1)
        return self.cost_returns + q * std / math.sqrt(E)


def estimate(
    batch: EpisodeBatch,
    gamma: float | None = None,
    lam: float = 0.95,
    critic: str | Critic = "linear",
    *,
    normalize_advantages: bool = False,
) -> AdaptationBatch:
    """Critics, GAE and episode returns for one task's batch; see :class:`AdaptationBatch`.

    Args:
        batch: episodes of π_k on task τ.
        gamma: γ (default: ``batch.gamma``, the family's).
        lam: GAE λ.
        critic: ``"linear"`` (default, :class:`~safemeta.rollouts.LinearFeatureCritic`),
            ``"mlp"`` (a fresh :class:`~safemeta.rollouts.MLPCritic`), or a critic instance
            (fitted on this batch in place, e.g. to warm-start an MLP across steps).
        normalize_advantages: standardise the reward advantages Â to mean 0, std 1 (off by
            default: the dual of problem (1) needs them in reward units).
    """
    gamma = batch.gamma if gamma is None else float(gamma)
    if not 0.0 < gamma <= 1.0:
        raise UserError(f"gamma must be in (0, 1], got {gamma}")
    if not 0.0 <= lam <= 1.0:
        raise UserError(f"lam (GAE λ) must be in [0, 1], got {lam}")
    signals = torch.cat([batch.rewards[:, :, None], batch.costs], dim=2).to(torch.float64)
    to_go = discounted_returns(signals, batch.mask, gamma)  # (T, E, 1 + p)
    spec = critic if isinstance(critic, str) else copy.deepcopy(critic)  # before it is fitted
    model = make_critic(critic)
    model.fit(batch.obs, batch.mask, to_go)
    values = model.predict(batch.obs)
    adv, _ = gae(signals, values, batch.mask, gamma, lam)
    td, _ = gae(signals, values, batch.mask, gamma, 0.0)

    adv_flat = batch.flat(adv)  # (N, 1 + p)
    advantages = adv_flat[:, 0]
    if normalize_advantages and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    diagnostics = _explained_variance(batch.flat(to_go), batch.flat(values), batch.num_costs)
    return AdaptationBatch(
        obs=batch.flat(batch.obs),
        actions=batch.flat(batch.actions),
        log_probs=batch.flat(batch.log_probs),
        advantages=advantages.to(torch.float32),
        cost_advantages=adv_flat[:, 1:].to(torch.float32),
        time_steps=batch.flat(batch.time_steps()),
        episode_rewards=to_go[0, :, 0].clone(),
        episode_costs=to_go[0, :, 1:].clone(),
        gamma=gamma,
        lam=float(lam),
        task_index=batch.task_index,
        task_id=batch.task_id,
        diagnostics=diagnostics,
        episode_index=batch.flat(
            torch.arange(batch.num_episodes, dtype=torch.int64)[None].expand_as(batch.mask)
        ),
        td_errors=batch.flat(td),
        source=batch,
        critic_spec=spec,
        critic=model if isinstance(critic, str) else None,
    )


def _explained_variance(targets: torch.Tensor, values: torch.Tensor, p: int) -> dict[str, float]:
    var_y = targets.var(0, correction=0)
    var_res = (targets - values).var(0, correction=0)
    ev = torch.where(var_y > 0, 1.0 - var_res / var_y.clamp_min(1e-300), torch.zeros_like(var_y))
    names = ["explained_variance_reward"] + [f"explained_variance_cost{i}" for i in range(p)]
    return {n: float(v) for n, v in zip(names, ev)}


def held_out_td_errors(
    data: AdaptationBatch, fit_episodes: int, extra: tuple[EpisodeBatch, ...] = ()
) -> torch.Tensor | None:
    """TD residuals δ_t of every sample of ``data`` (reward in column 0, costs after it, the
    layout of ``AdaptationBatch.td_errors``) from a fresh critic fitted on the first
    ``fit_episodes`` episodes only — plus, if given, every episode of the ``extra`` batches
    (earlier batches of the same task, e.g. of π_{k−1}: independent of this batch; batches
    of another horizon or number of costs are left out).

    A test on the other episodes then sees advantages whose baseline V does not depend on them:
    per held-out episode the advantage terms are functions of that episode alone (given the
    fitting episodes and the extra batches), so the episodes' statistics stay independent
    draws. None when ``data`` has no source batch (built by hand).
    """
    batch = data.source
    if batch is None or data.critic_spec is None:
        return None
    n = int(fit_episodes)
    if not 1 <= n <= batch.num_episodes:
        raise ValueError(f"fit_episodes must be in [1, {batch.num_episodes}], got {fit_episodes}")
    gamma = float(data.gamma)

    def parts(b: EpisodeBatch, upto: int | None = None):
        sig = torch.cat([b.rewards[:, :, None], b.costs], dim=2).to(torch.float64)
        to_go = discounted_returns(sig, b.mask, gamma)
        sl = slice(None) if upto is None else slice(0, upto)
        return sig, b.obs[:, sl], b.mask[:, sl], to_go[:, sl]

    signals, obs, mask, to_go = parts(batch, n)
    extra = tuple(
        b
        for b in extra
        if b is not None and b.horizon == batch.horizon and b.num_costs == batch.num_costs
    )
    if extra:
        more = [parts(b)[1:] for b in extra]
        obs = torch.cat([obs, *(m[0] for m in more)], dim=1)
        mask = torch.cat([mask, *(m[1] for m in more)], dim=1)
        to_go = torch.cat([to_go, *(m[2] for m in more)], dim=1)
    spec = data.critic_spec
    model = make_critic(spec if isinstance(spec, str) else copy.deepcopy(spec))
    model.fit(obs, mask, to_go)
    values = model.predict(batch.obs)
    td, _ = gae(signals, values, batch.mask, gamma, 0.0)
    return batch.flat(td)
