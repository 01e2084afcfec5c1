"""The autograd-free Fisher operators of ``safemeta.policies.batched`` against the autograd
reference ``safemeta.adaptation.cpo.weighted_fvp`` (double backprop), for every activation the
hand-written operator covers, state-dependent and state-independent std, and the generic
``torch.func`` operator; and the batched conjugate gradient against the per-system one."""

from __future__ import annotations

import pytest
import torch

from safemeta.adaptation.cpo import weighted_fvp
from safemeta.policies.batched import (
    BatchedFisher,
    _FuncFisher,
    batched_conjugate_gradient,
    fisher_operator,
)
from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.policies.params import flat_params
from safemeta.policies.trust_region import conjugate_gradient

# torch's forward-mode AD (the torch.func operator's jvp) loads its decompositions through the
# deprecated torch.jit.script on first use: torch's warning, not ours
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")


def _problem(activation, state_dependent, hidden=(8, 6), seed=0):
    g = torch.Generator().manual_seed(seed)
    pol = GaussianMLPPolicy(
        5, 2, hidden, activation=activation, state_dependent_std=state_dependent, seed=seed
    )
    obs = torch.randn(40, 5, generator=g)
    w = torch.rand(40, generator=g)
    return pol, obs, w / w.sum(), g


@pytest.mark.parametrize("state_dependent", [False, True])
@pytest.mark.parametrize("activation", ["tanh", "relu", "elu", "gelu"])
def test_fisher_operator_equals_the_autograd_fvp(activation, state_dependent):
    pol, obs, w, g = _problem(activation, state_dependent)
    P = flat_params(pol).numel()
    V = torch.randn(3, P, generator=g)
    ref = weighted_fvp(pol, obs, w, 0.01)
    for op in (fisher_operator(pol, obs, w, 0.01), _FuncFisher(pol, obs, w, 0.01)):
        out = op.matmat(V)
        for m in range(3):
            torch.testing.assert_close(out[m], ref(V[m]), rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(op(V[0]), ref(V[0]), rtol=1e-4, atol=1e-6)


def test_batched_cg_equals_the_per_system_cg():
    ops, refs, rhs = [], [], []
    for k in range(3):
        pol, obs, w, g = _problem("tanh", False, seed=k)
        ops.append(fisher_operator(pol, obs, w, 0.05))
        refs.append(weighted_fvp(pol, obs, w, 0.05))
        rhs.append(torch.randn(2, flat_params(pol).numel(), generator=g))
    x = batched_conjugate_gradient(BatchedFisher(ops), torch.stack(rhs), iters=10)
    for k in range(3):
        for m in range(2):
            expect = conjugate_gradient(refs[k], rhs[k][m], iters=10)
            torch.testing.assert_close(x[k, m], expect, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("one_hot", [True, False])
def test_tabular_softmax_operator_equals_the_autograd_fvp(one_hot):
    """The hand-written operator of a table (and of the linear-softmax class: observations that
    are not one-hot) against double backprop; ``fisher_operator`` keeps ``torch.func`` for
    tables, ``closed_form_operator`` gives the hand-written one."""
    from safemeta.policies.batched import _TabularSoftmaxFisher, closed_form_operator
    from safemeta.policies.categorical import TabularSoftmaxPolicy

    g = torch.Generator().manual_seed(3)
    pol = TabularSoftmaxPolicy(6, 4, logits=torch.randn(6, 4, generator=g).numpy())
    states = torch.randint(0, 6, (50,), generator=g)
    obs = torch.eye(6)[states] if one_hot else torch.rand(50, 6, generator=g)
    w = torch.rand(50, generator=g)
    w = w / w.sum()
    op = closed_form_operator(pol, obs, w, 0.01)
    assert isinstance(op, _TabularSoftmaxFisher)
    assert isinstance(fisher_operator(pol, obs, w, 0.01), _FuncFisher)
    ref = weighted_fvp(pol, obs, w, 0.01)
    V = torch.randn(3, 24, generator=g)
    out = op.matmat(V)
    for m in range(3):
        torch.testing.assert_close(out[m], ref(V[m]), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(op(V[0]), ref(V[0]), rtol=1e-4, atol=1e-6)


def test_closed_form_operator_is_the_gaussian_operator_or_none():
    from safemeta.policies.batched import _GaussianMLPFisher, closed_form_operator

    pol, obs, w, _ = _problem("tanh", False)
    assert type(closed_form_operator(pol, obs, w, 0.0)) is _GaussianMLPFisher
    assert closed_form_operator(torch.nn.Linear(5, 2), obs, w, 0.0) is None
