"""Flat parameter vectors and flat gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from safemeta.policies import GaussianMLPPolicy, flat_grad, flat_params, num_params, set_flat_params


def test_num_params_and_round_trip():
    pol = GaussianMLPPolicy(3, 2, hidden_sizes=(4,))
    n = (3 * 4 + 4) + (4 * 2 + 2) + 2
    assert num_params(pol) == n
    theta = flat_params(pol)
    assert theta.shape == (n,) and not theta.requires_grad
    new = torch.arange(n, dtype=torch.float32)
    set_flat_params(pol, new)
    assert torch.equal(flat_params(pol), new)
    offset = 0
    for p in pol.parameters():  # the order of parameters()
        assert torch.equal(p.reshape(-1), new[offset : offset + p.numel()])
        offset += p.numel()
    theta[0] = 1e6  # flat_params is a copy
    assert flat_params(pol)[0] == 0
    with pytest.raises(ValueError, match="parameters"):
        set_flat_params(pol, torch.zeros(n + 1))


def test_flat_grad_matches_autograd_and_zero_for_unused():
    lin, unused = nn.Linear(3, 2), nn.Parameter(torch.ones(4))
    params = [*lin.parameters(), unused]
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    out = lin(x).pow(2).sum()
    g = flat_grad(out, params, retain_graph=True)
    gw, gb = torch.autograd.grad(out, [lin.weight, lin.bias])
    assert torch.allclose(g, torch.cat([gw.reshape(-1), gb, torch.zeros(4)]))


def test_flat_grad_create_graph_gives_second_derivatives():
    w = nn.Parameter(torch.tensor([1.0, 2.0]))
    f = (w**3).sum()
    g = flat_grad(f, [w], create_graph=True)  # 3 w²
    h = flat_grad(g[0], [w])  # d(3 w0²)/dw = [6 w0, 0]
    assert torch.allclose(g, torch.tensor([3.0, 12.0]))
    assert torch.allclose(h, torch.tensor([6.0, 0.0]))
