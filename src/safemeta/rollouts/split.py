"""The data split of the high-confidence certificate, from already-estimated batches.

A certified step chooses its candidate on some episodes and tests it on others that the choice
never saw (docs/concepts.md). :func:`certificate_split` builds both from the shared estimator's
batch of this step (and, with ``fit_on_previous_batch``, the previous step's episodes): the
critic of the step is fitted once, on the fitting episodes only (plus an earlier batch of the
same task, which is independent of this one), its TD residuals give GAE(``lam``) advantages on
every episode, and the batch is cut into the fitting and the held-out episodes. The adaptation
rule receives the result; it never calls the estimator itself.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch

from safemeta.errors import UserError
from safemeta.rollouts.batch import EpisodeBatch
from safemeta.rollouts.estimate import AdaptationBatch, estimate, held_out_td_errors
from safemeta.rollouts.gae import discounted_returns, gae


def episode_ids(data: AdaptationBatch) -> np.ndarray:
    """The episode index of every sample, ``(N,)`` int64.

    From ``data.episode_index`` (set by the shared estimator); for a hand-built batch without
    it, the samples must be E full-length episodes ordered by (time, episode).
    """
    if data.episode_index is not None:
        return data.episode_index.detach().cpu().numpy().astype(np.int64)
    n, e = data.num_samples, data.num_episodes
    t = data.time_steps.detach().cpu().numpy()
    if e > 0 and n % e == 0 and np.array_equal(t, np.repeat(np.arange(n // e), e)):
        return np.tile(np.arange(e), n // e)
    raise UserError(
        "the batch has no episode_index and its episodes are not all full length; build it "
        "with safemeta.rollouts.estimate (or use adaptation.certification: plug-in)"
    )


def subset_episodes(data: AdaptationBatch, episodes: np.ndarray, ids: np.ndarray | None = None):
    """The batch restricted to the given episodes (samples in their original order)."""
    ids = episode_ids(data) if ids is None else ids
    episodes = np.asarray(episodes, dtype=np.int64)
    keep = np.isin(ids, episodes)
    idx = torch.as_tensor(np.flatnonzero(keep), dtype=torch.int64)
    remap = np.full(int(ids.max()) + 1 if ids.size else 1, -1, dtype=np.int64)
    remap[episodes] = np.arange(episodes.size)
    ep_t = torch.as_tensor(episodes, dtype=torch.int64)
    return dataclasses.replace(
        data,
        obs=data.obs.index_select(0, idx),
        actions=data.actions.index_select(0, idx),
        log_probs=data.log_probs.index_select(0, idx),
        advantages=data.advantages.index_select(0, idx),
        cost_advantages=data.cost_advantages.index_select(0, idx),
        time_steps=data.time_steps.index_select(0, idx),
        episode_rewards=data.episode_rewards.index_select(0, ep_t),
        episode_costs=data.episode_costs.index_select(0, ep_t),
        episode_index=torch.as_tensor(remap[ids[keep]], dtype=torch.int64),
    )


def with_gae_lambda(data: AdaptationBatch, lam: float) -> AdaptationBatch:
    """The batch with its advantages Â, Â_{c_i} recomputed as GAE(γ, ``lam``) from its TD
    residuals (``data.td_errors``), episode by episode; unchanged without TD residuals or when
    ``lam`` is the batch's own λ."""
    if data.td_errors is None or float(lam) == float(data.lam):
        return data
    from scipy.signal import lfilter

    td = data.td_errors.detach().double().cpu().numpy()
    t = data.time_steps.detach().cpu().numpy().astype(np.int64)
    e = episode_ids(data)
    grid = np.zeros((int(t.max()) + 1, data.num_episodes, td.shape[1]))
    grid[t, e] = td
    factor = float(data.gamma) * float(lam)
    adv = lfilter([1.0], [1.0, -factor], grid[::-1], axis=0)[::-1][t, e]
    return dataclasses.replace(
        data,
        advantages=torch.as_tensor(adv[:, 0], dtype=data.advantages.dtype),
        cost_advantages=torch.as_tensor(adv[:, 1:], dtype=data.cost_advantages.dtype),
        lam=float(lam),
    )


def joined_batch(earlier: EpisodeBatch, data: AdaptationBatch) -> AdaptationBatch:
    """``earlier``'s episodes followed by ``data``'s, as one batch for :func:`held_out_td_errors`.

    The samples, episode returns and indices are those :func:`estimate` would give the joined
    episodes; no critic is fitted (the advantages are zeros and ``td_errors`` is None: the
    caller refits the critic on the fitting episodes). A ``data`` without a critic spec is
    estimated in full, as before (the hand-built case).
    """
    batch = data.source.after(earlier)
    spec = data.critic_spec
    if spec is None:
        return estimate(batch, data.gamma, data.lam, "linear")
    gamma = float(data.gamma)
    signals = torch.cat([batch.rewards[:, :, None], batch.costs], dim=2).to(torch.float64)
    to_go = discounted_returns(signals, batch.mask, gamma)
    n = batch.num_steps
    return AdaptationBatch(
        obs=batch.flat(batch.obs),
        actions=batch.flat(batch.actions),
        log_probs=batch.flat(batch.log_probs),
        advantages=torch.zeros(n, dtype=data.advantages.dtype),
        cost_advantages=torch.zeros((n, batch.num_costs), dtype=data.cost_advantages.dtype),
        time_steps=batch.flat(batch.time_steps()),
        episode_rewards=to_go[0, :, 0].clone(),
        episode_costs=to_go[0, :, 1:].clone(),
        gamma=gamma,
        lam=float(data.lam),
        task_index=batch.task_index,
        task_id=batch.task_id,
        episode_index=batch.flat(
            torch.arange(batch.num_episodes, dtype=torch.int64)[None].expand_as(batch.mask)
        ),
        td_errors=None,
        source=batch,
        critic_spec=spec if isinstance(spec, str) else copy.deepcopy(spec),
    )


def reusable_critic(earlier: AdaptationBatch | None, data: AdaptationBatch):
    """The critic :func:`estimate` fitted on all of ``earlier``'s episodes, if it is the critic
    :func:`held_out_td_errors` would fit on them for a batch joined with ``data``: a fresh
    critic of the same name, the same γ, horizon and number of costs; else None."""
    if earlier is None or data.source is None or earlier.source is None:
        return None
    spec = data.critic_spec
    if earlier.critic is None or not isinstance(spec, str) or earlier.critic_spec != spec:
        return None
    if earlier.td_errors is None or earlier.episode_index is None or data.episode_index is None:
        return None
    if float(earlier.gamma) != float(data.gamma):
        return None
    a, b = earlier.source, data.source
    if a.horizon != b.horizon or a.num_costs != b.num_costs:
        return None
    return earlier.critic


def joined_estimated(earlier: AdaptationBatch, data: AdaptationBatch) -> AdaptationBatch:
    """``earlier``'s episodes followed by ``data``'s, with the TD residuals of the critic
    fitted on ``earlier``'s episodes (:func:`reusable_critic`), from the two estimated batches.

    The same batch as :func:`joined_batch` followed by :func:`held_out_td_errors` with
    ``fit_episodes = earlier.num_episodes``, without fitting a critic again (``earlier``'s
    own critic is that fit) or estimating ``earlier``'s episodes again (their TD residuals
    and returns are ``earlier``'s); only ``data``'s TD residuals under that critic are
    computed. Samples in the joined batch's order (by time, then episode).
    """
    critic = reusable_critic(earlier, data)
    if critic is None:
        raise ValueError("joined_estimated needs reusable_critic(earlier, data)")
    gamma = float(data.gamma)
    b = data.source
    signals = torch.cat([b.rewards[:, :, None], b.costs], dim=2).to(torch.float64)
    td_b, _ = gae(signals, critic.predict(b.obs), b.mask, gamma, 0.0)
    n_a = earlier.num_episodes
    t = torch.cat([earlier.time_steps, data.time_steps])
    order = torch.argsort(t, stable=True)  # by time, then episode (earlier's first)

    def cat(x, y):
        return torch.cat([x, y]).index_select(0, order)

    n = data.num_samples + earlier.num_samples
    spec = data.critic_spec
    return AdaptationBatch(
        obs=cat(earlier.obs, data.obs),
        actions=cat(earlier.actions, data.actions),
        log_probs=cat(earlier.log_probs, data.log_probs),
        advantages=torch.zeros(n, dtype=data.advantages.dtype),
        cost_advantages=torch.zeros((n, data.num_costs), dtype=data.cost_advantages.dtype),
        time_steps=t.index_select(0, order),
        episode_rewards=torch.cat([earlier.episode_rewards, data.episode_rewards]),
        episode_costs=torch.cat([earlier.episode_costs, data.episode_costs]),
        gamma=gamma,
        lam=float("nan"),
        task_index=data.task_index,
        task_id=data.task_id,
        episode_index=cat(earlier.episode_index, data.episode_index + n_a),
        td_errors=cat(earlier.td_errors.to(torch.float64), b.flat(td_b)),
        source=b.after(earlier.source),
        critic_spec=spec,
    )


@dataclasses.dataclass(frozen=True, eq=False)
class CertificateSplit:
    """What the high-confidence certificate works on (see :func:`certificate_split`).

    Attributes:
        data: every episode of the step (the earlier batch's first, if used), its advantages
            GAE(λ) from the step's critic.
        fit, test: the fitting episodes (the first ``n_fit`` of ``data``) and the held-out
            ones (the rest).
        ids: the episode of every sample of ``data``.
        n_fit, n_test: their numbers of episodes.
        earlier: True when the fitting episodes are the earlier batch's.
        critic_fitted_on: what the step's critic saw (a diagnostic).
    """

    data: AdaptationBatch
    fit: AdaptationBatch
    test: AdaptationBatch
    ids: np.ndarray
    n_fit: int
    n_test: int
    earlier: bool
    critic_fitted_on: str


def certificate_split(
    data: AdaptationBatch,
    split: float,
    lam: float,
    earlier: EpisodeBatch | None = None,
    extra: tuple[EpisodeBatch, ...] = (),
    earlier_data: AdaptationBatch | None = None,
) -> CertificateSplit | None:
    """The fitting and held-out episodes of one certified step, from estimated batches.

    With ``earlier`` (the previous step's episodes of the same task) and E ≥ 2, the candidate
    is chosen on all of ``earlier``'s episodes and tested on all E of ``data``; the critic sees
    ``earlier`` only. Otherwise the first ⌊``split``·E⌋ episodes (at least 1, leaving at least
    2) choose the candidate and the rest test it; the critic sees the fitting episodes and the
    ``extra`` batches (earlier batches of the task, independent of this one). Both use
    GAE(``lam``) advantages from that critic's TD residuals (the batch's own advantages when it
    has no source, e.g. built by hand). None when fewer than 3 episodes leave nothing to test.

    ``earlier_data``: ``earlier`` as the shared estimator returned it (its
    :class:`AdaptationBatch`, ``earlier_data.source is earlier``); when its critic is the one
    the step needs (:func:`reusable_critic`) the joined batch is built from the two estimated
    batches (:func:`joined_estimated`: no critic fitted, nothing estimated again), the same
    numbers as fitting the critic on ``earlier``'s episodes.
    """
    E = data.num_episodes
    held_out = None
    if earlier is not None and E >= 2:
        reuse = earlier_data is not None and earlier_data.source is earlier
        if reuse and reusable_critic(earlier_data, data) is not None:
            data = joined_estimated(earlier_data, data)
            held_out = data.td_errors
        else:
            data = joined_batch(earlier, data)
        n_fit, extra = earlier.num_episodes, ()
        E = data.num_episodes
    else:
        earlier = None
        n_fit = min(max(1, int(np.floor(split * E))), E - 2)
        if E < 3 or n_fit < 1:
            return None
    if held_out is None:
        held_out = held_out_td_errors(data, n_fit, extra)
    if held_out is not None:  # (the estimator's critic saw the held-out episodes: dropped)
        data = dataclasses.replace(data, td_errors=held_out, lam=float("nan"), critic=None)
    data = with_gae_lambda(data, lam)
    ids = episode_ids(data)
    if held_out is None:
        fitted_on = "all episodes"
    elif earlier is not None:
        fitted_on = "the previous batch"
    else:
        fitted_on = "fitting episodes" + (" and the previous batch" if extra else "")
    return CertificateSplit(
        data=data,
        fit=subset_episodes(data, np.arange(n_fit), ids),
        test=subset_episodes(data, np.arange(n_fit, E), ids),
        ids=ids,
        n_fit=int(n_fit),
        n_test=int(E - n_fit),
        earlier=earlier is not None,
        critic_fitted_on=fitted_on,
    )
