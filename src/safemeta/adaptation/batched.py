"""Batched adaptation: one rule step on many tasks at once, equal to the per-task step.

A rule's step is written once, as a *generator* over one task: wherever it needs a Fisher solve
(the conjugate gradient of a natural or trust-region step, the expensive part), it yields a
:class:`FisherSolve` request and receives a :class:`FisherSolution`; everything else (numpy
control flow, forward passes, the certificate) runs inside the generator as in the per-task
code. Two drivers run such generators:

- :func:`run_serial`: one task, each request solved by the per-task reference kernels
  (:func:`safemeta.policies.trust_region.weighted_fvp` or
  :func:`safemeta.policies.trust_region.fisher_vector_product`, double backprop per product,
  and :func:`~safemeta.policies.trust_region.conjugate_gradient` per right-hand side): the
  rules' per-task functions (``dual_step``, ``cpo_step``, ...) are this driver, bitwise equal
  to their code before batching. A request with ``operator="closed-form"`` (rule ``dual``'s
  natural candidate, option ``fisher_solve``) is solved instead by the policy class's
  hand-written Fisher operator (:func:`safemeta.policies.batched.closed_form_operator`) and one
  conjugate gradient over all its right-hand sides in lockstep, as one task of the batched
  driver (the autograd reference where the class has no closed form).
- :func:`run_batched`: K tasks in lockstep. Each round collects the pending request of every
  task and solves them together (:func:`solve_batched`: one Fisher operator per task without
  autograd, :func:`safemeta.policies.batched.fisher_operator`, and one conjugate gradient over
  all tasks × right-hand sides, :func:`safemeta.policies.batched.batched_conjugate_gradient`).
  The results equal the serial driver's to float rounding (the Fisher products are the same
  matrix computed in another order); per-task control flow — margin iterations, recovery, the
  fixed sequence of step sizes, line searches — stays in each task's generator.

Each generator gets a :class:`TaskClock` for its ``seconds`` diagnostics: in the batched driver
a task's clock runs while its own code runs, plus its share of every batched solve it waits
on, so the ``seconds`` of K tasks add up to the batch's wall time.
"""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Callable, Generator, Sequence
from typing import Any

import torch

#: The values of :attr:`FisherSolve.operator`.
OPERATORS = ("reference", "closed-form")


@dataclasses.dataclass(frozen=True, eq=False)
class FisherSolve:
    """A request: x_m = (F + damping·I)⁻¹ rhs_m by ``iters`` conjugate-gradient steps.

    Attributes:
        policy: the policy at θ_k (F is its Fisher matrix there; not modified until the
            solution is back).
        obs: the states s_n of F, ``(N, obs_dim)``.
        weights: w_n ``(N,)``: F = ∇²_θ Σ_n w_n KL(π_θk ‖ π_θ)(s_n) (``weighted_fvp``); None:
            the mean KL (``fisher_vector_product``).
        damping: the damping added to F.
        rhs: the right-hand sides, ``(M, P)``.
        iters: conjugate-gradient iterations.
        operator: ``reference`` (the per-task driver's autograd kernels, the batched driver's
            :func:`~safemeta.policies.batched.fisher_operator`) or ``closed-form`` (both
            drivers: the class's hand-written operator,
            :func:`~safemeta.policies.batched.closed_form_operator`, and the lockstep conjugate
            gradient; the reference where the class has none). The same matrix: the solutions
            differ by float rounding, amplified by the conjugate gradient.
    """

    policy: Any
    obs: torch.Tensor
    weights: torch.Tensor | None
    damping: float
    rhs: torch.Tensor
    iters: int
    operator: str = "reference"

    def __post_init__(self):
        if self.operator not in OPERATORS:
            raise ValueError(f"operator must be one of {OPERATORS}, got {self.operator!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class FisherSolution:
    """``x`` ``(M, P)``: the solutions; ``fvp``: v ↦ (F + damping·I) v for 1-D v (the
    operator of the solve, for the step's later quadratic forms)."""

    x: torch.Tensor
    fvp: Callable[[torch.Tensor], torch.Tensor]


StepGenerator = Generator[FisherSolve, FisherSolution, Any]


class TaskClock:
    """A task's own wall clock (seconds): real time while the task's code runs, plus its share
    of the batched solves it waited on. ``clock()`` reads it."""

    def __init__(self):
        self._elapsed = 0.0
        self._since: float | None = None

    def __call__(self) -> float:
        if self._since is None:
            return self._elapsed
        return self._elapsed + time.perf_counter() - self._since

    def start(self) -> None:
        self._since = time.perf_counter()

    def stop(self) -> None:
        if self._since is not None:
            self._elapsed += time.perf_counter() - self._since
            self._since = None

    def add(self, seconds: float) -> None:
        self._elapsed += float(seconds)


# --- solvers -----------------------------------------------------------------------------------


def solve_serial(req: FisherSolve) -> FisherSolution:
    """The per-task solve: the reference (autograd Fisher-vector products and one CG per
    right-hand side) or, for ``operator="closed-form"`` where the class has a closed form, that
    operator and one lockstep CG over the right-hand sides."""
    from safemeta.policies.batched import batched_conjugate_gradient
    from safemeta.policies.trust_region import (
        conjugate_gradient,
        fisher_vector_product,
        weighted_fvp,
    )

    op = _closed_form(req) if req.operator == "closed-form" else None
    if op is not None:  # one system of K = 1 task; the products of stopped rows are not used

        def apply(V: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
            return op.matmat(V[0])[None]

        x = batched_conjugate_gradient(apply, req.rhs.detach()[None], req.iters)
        return FisherSolution(x[0], op)
    if req.weights is None:
        fvp = fisher_vector_product(req.policy, req.obs, damping=req.damping)
    else:
        fvp = weighted_fvp(req.policy, req.obs, req.weights, req.damping)
    x = torch.stack([conjugate_gradient(fvp, b, iters=req.iters) for b in req.rhs])
    return FisherSolution(x, fvp)


def _weights(req: FisherSolve) -> torch.Tensor:
    if req.weights is None:  # the mean KL
        return torch.full((req.obs.shape[0],), 1.0 / req.obs.shape[0], dtype=req.obs.dtype)
    return req.weights


def _closed_form(req: FisherSolve):
    from safemeta.policies.batched import closed_form_operator

    return closed_form_operator(req.policy, req.obs, _weights(req), req.damping)


def _operator(req: FisherSolve):
    from safemeta.policies.batched import fisher_operator

    op = _closed_form(req) if req.operator == "closed-form" else None
    return (
        op if op is not None else fisher_operator(req.policy, req.obs, _weights(req), req.damping)
    )


def solve_batched(reqs: Sequence[FisherSolve]) -> list[FisherSolution]:
    """Solve many requests together: requests with the same number of parameters, right-hand
    sides, iterations and dtype share one :func:`batched_conjugate_gradient`."""
    from safemeta.policies.batched import BatchedFisher, batched_conjugate_gradient

    out: list[FisherSolution | None] = [None] * len(reqs)
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(reqs):
        key = (tuple(r.rhs.shape), int(r.iters), r.rhs.dtype)
        groups.setdefault(key, []).append(i)
    for (_, iters, _), idx in groups.items():
        ops = [_operator(reqs[i]) for i in idx]
        rhs = torch.stack([reqs[i].rhs.detach() for i in idx])
        x = batched_conjugate_gradient(BatchedFisher(ops), rhs, iters=iters)
        for j, i in enumerate(idx):
            out[i] = FisherSolution(x[j], ops[j])
    return out  # type: ignore[return-value]


# --- drivers -----------------------------------------------------------------------------------


def run_serial(gen: StepGenerator, solve: Callable[[FisherSolve], FisherSolution] = solve_serial):
    """Run one task's step generator to its result, solving each request by ``solve``."""
    try:
        req = next(gen)
        while True:
            req = gen.send(solve(req))
    except StopIteration as stop:
        return stop.value


def run_batched(
    gens: Sequence[StepGenerator],
    clocks: Sequence[TaskClock] | None = None,
    solve: Callable[[Sequence[FisherSolve]], list[FisherSolution]] = solve_batched,
) -> list:
    """Run K step generators in lockstep, each round's requests solved together by ``solve``;
    returns their results in order. ``clocks`` (one per generator) are advanced as the
    :class:`TaskClock` docstring says."""
    results: list = [None] * len(gens)
    pending: dict[int, FisherSolve] = {}

    def advance(k: int, value) -> None:
        clock = clocks[k] if clocks is not None else None
        if clock is not None:
            clock.start()
        try:
            pending[k] = next(gens[k]) if value is None else gens[k].send(value)
        except StopIteration as stop:
            results[k] = stop.value
        finally:
            if clock is not None:
                clock.stop()

    for k in range(len(gens)):
        advance(k, None)
    while pending:
        keys = sorted(pending)
        reqs = [pending.pop(k) for k in keys]
        t = time.perf_counter()
        sols = solve(reqs)
        share = (time.perf_counter() - t) / len(keys)
        for k, sol in zip(keys, sols):
            if clocks is not None:
                clocks[k].add(share)
            advance(k, sol)
    return results


def serial_rule(step_generator: Callable[..., StepGenerator], name: str | None = None):
    """The per-task entry point ``rule(policy, data, constraints, config=None, state=None)`` of
    a rule from its step generator: the generator run to its result by :func:`run_serial`.

    ``name``: the entry point's name (default: the generator's without ``_gen``); it is given
    the generator's module, so that the module attribute of that name pickles by reference."""
    name = name or step_generator.__name__.removesuffix("_gen")

    def serial(policy, data, constraints, config=None, state=None):
        return run_serial(step_generator(policy, data, constraints, config, state))

    serial.__name__ = serial.__qualname__ = name
    serial.__module__ = step_generator.__module__
    serial.__doc__ = (
        f"One step of the rule on one task: :func:`{step_generator.__name__}` run to its "
        "result, each Fisher solve by the per-task reference kernels (``safemeta.adaptation."
        "batched.run_serial``). Returns ``(new_policy, info)``; ``policy`` (π_k) is left "
        f"unchanged.\n\n{inspect.cleandoc(step_generator.__doc__ or '')}"
    )
    return serial


def batched_rule(step_generator: Callable[..., StepGenerator]):
    """The batched entry point of a rule from its step generator
    ``step_generator(policy, data, constraints, config, state, clock)``."""

    def batched(policies, datas, constraints, config, states):
        clocks = [TaskClock() for _ in policies]
        gens = [
            step_generator(p, d, constraints, config, s, c)
            for p, d, s, c in zip(policies, datas, states, clocks)
        ]
        return run_batched(gens, clocks)

    batched.__name__ = f"{step_generator.__name__}_batched"
    batched.__doc__ = (
        f"``{step_generator.__name__}`` on every task at once (see "
        "``safemeta.adaptation.batched``); returns [(new_policy, info), ...]."
    )
    return batched


__all__ = [
    "OPERATORS",
    "FisherSolution",
    "FisherSolve",
    "StepGenerator",
    "TaskClock",
    "batched_rule",
    "run_batched",
    "run_serial",
    "serial_rule",
    "solve_batched",
    "solve_serial",
]
