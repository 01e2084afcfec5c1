"""Candidate selection: the natural candidate or the tilt, as ``candidate_selection`` says."""

from __future__ import annotations

from safemeta.adaptation.dual.config import DualConfig, resolved_selection
from safemeta.adaptation.dual.natural import natural_candidate, natural_moments_gen
from safemeta.adaptation.dual.tilt import tilt_candidate_gen

_selection = resolved_selection  # the earlier private name


def propose_gen(
    policy,
    data,
    jc,
    limits,
    cfg: DualConfig,
    nu,
    h,
    *,
    allow_infeasible_start=False,
    moments=None,
    out=None,
):
    """The candidate on ``data`` with limits ``limits``: :func:`natural_candidate` or the tilt
    (:func:`~safemeta.adaptation.dual.tilt.tilt_candidate_gen`), as a step generator (Fisher
    solves yielded; see ``safemeta.adaptation.batched``). ``moments``: the natural
    candidate's, if known; ``out``: a clone of ``policy`` the natural candidate may overwrite
    instead of cloning again."""
    if resolved_selection(cfg) == "natural":
        if moments is None:
            moments = yield from natural_moments_gen(policy, data, cfg, nu, h)
        return natural_candidate(policy, data, jc, limits, cfg, nu, h, moments=moments, out=out)
    return (
        yield from tilt_candidate_gen(
            policy, data, jc, limits, cfg, nu, h, allow_infeasible_start=allow_infeasible_start
        )
    )


_propose_gen = propose_gen  # the earlier private name
