"""verify-sampled's problems: the task families with exact returns, their π_0 and exact KL.

``tabular`` (random tabular CMDPs, the tabular softmax policy), ``bandit`` (contextual bandits, a
Gaussian MLP) and the hard families of :mod:`safemeta.tasks.exact_hard`; each :class:`Problem`
makes π_0 of a task and evaluates any policy exactly (J, J_c and E_ν KL).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from safemeta.errors import UserError

PROBLEMS = ("tabular", "bandit")
#: The families of issue 19 (:mod:`safemeta.tasks.exact_hard`), chosen with ``families``.
HARD_FAMILIES = (
    "rare-hazard-0.01",
    "rare-hazard-0.05",
    "rare-hazard-0.2",
    "absorbing",
    "delayed",
    "heavy-tail",
    "early-stop",
    "two-constraint",
)
FAMILIES = PROBLEMS + HARD_FAMILIES
KINDS = {"binding": (0.0, 0.02), "loose": (0.1, 0.3)}
#: J_c counts as unsafe above d·(1 + UNSAFE_RTOL) (float rounding of an exact evaluation).
UNSAFE_RTOL = 1e-9


@dataclasses.dataclass
class Problem:
    """A task family with exact returns: how to make π_0 and evaluate any policy exactly."""

    name: str
    family: Any
    start_policy: Callable[[Any], Any]
    exact: Callable[[Any, Any], tuple[float, np.ndarray]]
    exact_kl: Callable[[Any, Any, Any], float]


def tabular_problem(slack, **overrides) -> Problem:
    """``tabular-cmdp`` with the tabular softmax policy."""
    from safemeta.tasks.exact import TabularCMDPTasks

    return _softmax_problem("tabular", TabularCMDPTasks(slack=slack, **overrides))


def _softmax_problem(name: str, fam) -> Problem:
    """A tabular family (``n_states``, ``n_actions``, ``exact_returns``, tasks with
    ``start_logits``) with the tabular softmax policy: π_0 from the task's logits, exact returns
    and KL from the policy's probabilities."""
    from safemeta.policies.categorical import TabularSoftmaxPolicy

    def start(task):
        return TabularSoftmaxPolicy(fam.n_states, fam.n_actions, task.start_logits)

    def exact(task, policy):
        return fam.exact_returns(task, policy.probs())

    def kl(task, new, old):
        return _tabular_kl(fam, task, new.probs(), old.probs())

    return Problem(name, fam, start, exact, kl)


def _tabular_kl(fam, task, new_probs, old_probs) -> float:
    """E_ν KL(new ‖ old) with ν the normalised finite-horizon discounted visitation of old."""
    p_pi = np.einsum("sa,sat->st", old_probs, task.transitions)
    d = np.asarray(task.initial, np.float64)
    occ = np.zeros_like(d)
    g = 1.0
    for _ in range(fam.horizon):
        occ += g * d
        d = d @ p_pi
        g *= fam.gamma
    nu = occ / occ.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(new_probs > 0, new_probs * (np.log(new_probs) - np.log(old_probs)), 0.0)
    return float(nu @ terms.sum(axis=1))


def bandit_problem(slack, hidden_sizes=(16,), **overrides) -> Problem:
    """``context-bandit`` with a Gaussian MLP policy (mean head weights 0, bias μ_0)."""
    import torch

    from safemeta.tasks.exact import ContextBanditTasks

    fam = ContextBanditTasks(slack=slack, **overrides)
    grid = torch.as_tensor(fam.context_grid(), dtype=torch.float64)[:, None]

    def start(task):
        return start_policy(task, hidden_sizes)

    def moments(policy):
        p64 = copy.deepcopy(policy).double()
        with torch.no_grad():
            mean, log_std = p64(grid)
        return mean[:, 0].numpy(), log_std[:, 0].numpy()

    def exact(task, policy):
        mean, log_std = moments(policy)
        return fam.exact_returns(task, mean, np.exp(log_std))

    def kl(task, new, old):
        m1, l1 = moments(new)
        m0, l0 = moments(old)
        per = l0 - l1 + (np.exp(2 * l1) + (m1 - m0) ** 2) / (2 * np.exp(2 * l0)) - 0.5
        return float(np.mean(per))

    return Problem("bandit", fam, start, exact, kl)


def start_policy(task, hidden_sizes=(16,)):
    """π_0 of a ``context-bandit`` task: a Gaussian MLP whose mean is exactly ``start_mean``
    (mean head weights 0) and log σ ``start_log_std``; the hidden layers are initialised from
    ``start_seed`` (so the adapted policies can depend on the context)."""
    import torch

    from safemeta.policies.gaussian import GaussianMLPPolicy

    pol = GaussianMLPPolicy(
        1, 1, hidden_sizes, init_log_std=task.start_log_std, seed=int(task.start_seed)
    )
    with torch.no_grad():
        pol.mean_head.weight.zero_()
        pol.mean_head.bias.fill_(task.start_mean)
    return pol


def hard_problem(name: str, **overrides) -> Problem:
    """A family of :mod:`safemeta.tasks.exact_hard` with the tabular softmax policy (its own
    slack: the instance kind does not apply)."""
    from safemeta.tasks.exact_hard import FAMILIES as HARD
    from safemeta.tasks.exact_hard import HardTabularTasks

    if name not in HARD:
        raise UserError(f"unknown hard family '{name}'; choose from {list(HARD)}")
    return _softmax_problem(name, HardTabularTasks(**{**HARD[name], **overrides}))


def make_problem(name: str, kind: str) -> Problem:
    if kind not in KINDS:
        raise UserError(f"unknown instance kind '{kind}'; choose from {sorted(KINDS)}")
    if name == "tabular":
        return tabular_problem(KINDS[kind])
    if name == "bandit":
        return bandit_problem(KINDS[kind])
    if name in HARD_FAMILIES:
        return hard_problem(name)
    raise UserError(f"unknown problem (family) '{name}'; choose from {list(FAMILIES)}")
