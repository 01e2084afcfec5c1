"""Flat views of a module's parameters θ and of gradients, for trust-region steps.

The order of the flat vector is that of ``module.parameters()`` (the same for every call on the
same module), over all parameters; a parameter that an output does not depend on gets a zero
gradient in :func:`flat_grad`.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

Params = nn.Module | Iterable[torch.Tensor]


def _as_list(params: Params) -> list[torch.Tensor]:
    return list(params.parameters()) if isinstance(params, nn.Module) else list(params)


def num_params(params: Params) -> int:
    """Total number of scalar parameters."""
    return sum(p.numel() for p in _as_list(params))


def flat_params(params: Params) -> torch.Tensor:
    """θ as a detached 1-D tensor of length :func:`num_params` (a copy, not a view)."""
    return torch.cat([p.detach().reshape(-1) for p in _as_list(params)])


def set_flat_params(params: Params, flat: torch.Tensor) -> None:
    """Copy the 1-D tensor ``flat`` into the parameters, in place (no autograd history)."""
    plist = _as_list(params)
    total = sum(p.numel() for p in plist)
    if flat.dim() != 1 or flat.numel() != total:
        raise ValueError(
            f"expected a 1-D tensor of {total} parameters, got shape {tuple(flat.shape)}"
        )
    offset = 0
    with torch.no_grad():
        for p in plist:
            n = p.numel()
            p.copy_(flat[offset : offset + n].view_as(p))
            offset += n


def flat_grad(
    output: torch.Tensor,
    params: Params,
    retain_graph: bool = False,
    create_graph: bool = False,
) -> torch.Tensor:
    """∂ output / ∂θ as a 1-D tensor (``output`` a scalar); zeros for unused parameters.

    With ``create_graph=True`` the result is itself differentiable (double backprop, as in the
    Fisher-vector product).
    """
    plist = _as_list(params)
    grads = torch.autograd.grad(
        output,
        plist,
        retain_graph=retain_graph or create_graph,
        create_graph=create_graph,
        allow_unused=True,
    )
    return torch.cat(
        [(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, plist)]
    )


def log_ratio_bounds(new, old) -> tuple[float, float] | None:
    """Bounds on log π_new(a|s) − log π_old(a|s) over every state and action, from the policy
    class's ``log_ratio_bounds`` (tables have them); None where the class cannot bound it (a
    Gaussian's ratio is unbounded in the action)."""
    fn = getattr(new, "log_ratio_bounds", None)
    if fn is None or type(new) is not type(old):
        return None
    return fn(old)
