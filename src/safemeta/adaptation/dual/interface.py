"""The interface of a certificate of rule ``dual``: a strategy that turns π_k and one task's
estimated batch into the certified step π_{k+1}.

A certificate owns how the candidate is chosen relative to its test (on the same batch, or on
other episodes than the ones it is tested on) and the test itself; the rule's entry point
:func:`~safemeta.adaptation.dual.step.dual_step_gen` only validates the input and calls the
certificate named by ``certification``.
"""

from __future__ import annotations

import abc
import time


class Certificate(abc.ABC):
    """One way to certify a ``dual`` step (registered by ``name`` in
    :data:`safemeta.adaptation.dual.step.CERTIFICATES`)."""

    name: str = ""

    @abc.abstractmethod
    def certify(self, policy, data, constraints, cfg, state=None, clock=time.perf_counter):
        """A step generator (``safemeta.adaptation.batched``: Fisher solves yielded) whose
        value is ``(new_policy, DualStepInfo)``; ``state`` is the previous step's
        :class:`~safemeta.adaptation.dual.state.DualState` or None."""
