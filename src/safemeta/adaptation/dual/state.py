"""What rule ``dual`` returns and carries: its state between steps, its diagnostics, and the
candidate a selection proposes."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from safemeta.adaptation.dual_math import DualProblem
from safemeta.rollouts.batch import EpisodeBatch


@dataclasses.dataclass(frozen=True, init=False)
class DualState:
    """What rule ``dual`` carries between the steps of one adaptation on one task.

    A state belongs to the adaptation whose step returned it: pass it to the next step on the
    same task with the policy that step returned (the meta-test and deployment do).

    Attributes:
        steps: the number of steps taken so far (the next one is k = steps + 1; the
            high-confidence certificate spends α_k at step k).
        previous_batch: the episodes of the previous step's batch (π_{k−1}'s, independent of
            π_k's batch), or None: with ``high_confidence.fit_on_previous_batch`` the next step
            chooses its candidate on them; otherwise its critic also sees them.
        previous_data: that batch as the shared estimator returned it (its
            :class:`~safemeta.rollouts.estimate.AdaptationBatch`, with the critic fitted on
            it), or None: the next step uses its critic and estimates instead of fitting and
            computing them again (:func:`safemeta.rollouts.split.joined_estimated`).

    ``DualState(steps, critic_batches, policy_params)``, the earlier form, still works: a tuple
    second argument gives its first batch, and ``policy_params`` is ignored (a
    :class:`DeprecationWarning`): the state is no longer matched to a policy by its parameters.
    """

    steps: int = 0
    previous_batch: EpisodeBatch | None = dataclasses.field(default=None, compare=False, repr=False)
    previous_data: object = dataclasses.field(default=None, compare=False, repr=False)

    def __init__(self, steps: int = 0, previous_batch=None, policy_params=None, previous_data=None):
        if isinstance(previous_batch, tuple):  # the earlier ``critic_batches``
            previous_batch = previous_batch[0] if previous_batch else None
        if policy_params is not None:
            warnings.warn(
                "DualState(policy_params=...) is ignored: a state belongs to the adaptation "
                "that returned it",
                DeprecationWarning,
                stacklevel=2,
            )
        object.__setattr__(self, "steps", steps)
        object.__setattr__(self, "previous_batch", previous_batch)
        if (
            previous_data is not None
            and getattr(previous_data, "source", None) is not previous_batch
        ):
            previous_data = None  # estimates of other episodes than previous_batch's
        object.__setattr__(self, "previous_data", previous_data)

    @property
    def critic_batches(self) -> tuple:
        """``(previous_batch,)``, or ``()`` without one (the earlier name)."""
        return () if self.previous_batch is None else (self.previous_batch,)


@dataclasses.dataclass(frozen=True)
class DualStepInfo:
    """Diagnostics of one ``dual`` step.

    Attributes:
        status: the dual's status (``ok``, ``unconstrained``, ``recovery``).
        certification: ``accepted`` (the projected step passed), ``backtracked`` (a shrunk step
            passed), ``rejected`` (no step passed: π_{k+1} = π_k).
        backtracks: number of shrink steps taken.
        multipliers: u* (p,).
        kl_coef, cost_kl_coef: λ and λ_c (p,) used.
        kl: E_ν KL(π_{k+1} ‖ π_k), analytic.
        weight_kl: KL of the non-parametric tilt π_{u*} on the batch.
        predicted_costs: Û_i(π_{k+1}) (p,), the certified surrogate costs.
        predicted_objective: surrogate objective of π_{k+1}.
        cost_returns: Ĵ_c(π_k) used (p,) (mean or UCB); ``limits``: d + δ − m (p,).
        seconds: wall time of the dual, projection and certification parts.
        state: the rule state after this step (:class:`DualState`).
        certificate: the high-confidence test's numbers (empty for ``plug-in``): ``step`` k,
            ``alpha`` α_k, ``cost_bound`` UCB(J_c(π_k)) (p,), ``allowed`` the allowed cost
            change (p,), ``change_bound`` UCB of the accepted step's cost change (p,),
            ``step_scale`` β of the accepted step (0 if rejected), ``tested_scales`` the β
            that passed, ``fit_episodes`` and ``test_episodes``.
    """

    status: str
    certification: str
    backtracks: int
    multipliers: np.ndarray
    kl_coef: float
    cost_kl_coef: np.ndarray
    kl: float
    weight_kl: float
    predicted_costs: np.ndarray
    predicted_objective: float
    cost_returns: np.ndarray
    limits: np.ndarray
    seconds: dict
    state: DualState | None = None
    certificate: dict = dataclasses.field(default_factory=dict)

    @staticmethod
    def step_seconds(dual: float = 0.0, certification: float = 0.0) -> dict:
        """The ``seconds`` of a step: its dual and certification parts (the projection, part of
        the candidate's dual, is 0)."""
        return {
            "dual_seconds": dual,
            "projection_seconds": 0.0,
            "certification_seconds": certification,
        }

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k, v in out.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist()
        out["seconds"] = dict(self.seconds)
        # the state's plain part (its critic batches are episodes, not diagnostics)
        out["state"] = None if self.state is None else {"steps": int(self.state.steps)}
        out["certificate"] = {
            k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.certificate.items()
        }
        return out


@dataclasses.dataclass
class Proposal:
    """A candidate π_θ and what produced it (steps 2–3 of the module docstring)."""

    policy: object
    problem: DualProblem | None
    solution: object  # DualSolution, or _NaturalSolution for candidate_selection `natural`
    kl_coef: float
    cost_kl_coef: np.ndarray


_Proposal = Proposal  # the earlier private name
