"""Value critics V(s_t) for the reward and every cost, fitted on one task's batch.

A critic fits k targets at once (the reward-to-go and the p costs-to-go) on the alive steps of a
time-major batch and predicts them for every step. Both critics see a time feature τ = t/H, since
the horizon end is terminal (the value of a state depends on the steps left).

- :class:`LinearFeatureCritic` (default): ridge regression on
  φ(s, t) = [s, s², τ, τ², τ³, 1] (s clipped to ±``obs_clip``), solved in closed form in float64 —
  the linear feature baseline of MAML (Finn et al., 2017) and ProMP (Rothfuss et al., 2019).
  Deterministic, fresh for every batch, ~1 ms for thousands of steps.
- :class:`MLPCritic`: a small tanh MLP on [s, τ, τ², τ³] trained with a few epochs of Adam on
  standardised targets; it keeps its weights across fits (warm start) when reused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch
from torch import nn


@runtime_checkable
class Critic(Protocol):
    """Fits and predicts k value functions on time-major data.

    ``obs`` is ``(T, E, obs_dim)``; row t is time step t. ``mask`` ``(T, E)`` selects the alive
    steps to fit on; ``targets`` is ``(T, E, k)``. ``predict`` returns ``(T, E, k)`` float64.
    """

    def fit(self, obs: torch.Tensor, mask: torch.Tensor, targets: torch.Tensor) -> None: ...

    def predict(self, obs: torch.Tensor) -> torch.Tensor: ...


def _time_features(T: int, horizon: int | None) -> torch.Tensor:
    """``(T, 3)`` float64: τ, τ², τ³ with τ = t / H (H = ``horizon`` or T)."""
    tau = torch.arange(T, dtype=torch.float64) / float(horizon or T)
    return torch.stack([tau, tau**2, tau**3], dim=1)


class LinearFeatureCritic:
    """Ridge regression of the targets on φ(s, t) = [s, s², τ, τ², τ³, 1] (closed form).

    Solves (Φᵀ M Φ + reg·I) w = Φᵀ M G in float64 with M the alive mask (all in torch, so one
    thread pool does the work).

    Args:
        reg_coeff: ridge coefficient added to the diagonal of ΦᵀMΦ; multiplied by 10 (up to 5
            times) if the solve fails or is not finite, as in MAML's baseline.
        obs_clip: observations are clipped to ``[-obs_clip, obs_clip]`` before the features.
        horizon: H for τ = t/H (default: the batch's T).
    """

    def __init__(self, reg_coeff: float = 1e-5, obs_clip: float = 10.0, horizon: int | None = None):
        self.reg_coeff = float(reg_coeff)
        self.obs_clip = float(obs_clip)
        self.horizon = horizon
        self.coef: torch.Tensor | None = None  # (F, k)
        self._last: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """φ for every step, ``(T, E, 2·obs_dim + 4)`` float64."""
        o = obs.detach().to(torch.float64).clamp(-self.obs_clip, self.obs_clip)
        T, E, _ = o.shape
        tf = _time_features(T, self.horizon)[:, None, :].expand(T, E, 3)
        return torch.cat([o, o * o, tf, torch.ones(T, E, 1, dtype=torch.float64)], dim=2)

    def fit(self, obs: torch.Tensor, mask: torch.Tensor, targets: torch.Tensor) -> None:
        T, E = mask.shape
        phi = self.features(obs)
        self._last = (obs, phi)  # the next predict(obs) right after fit(obs, ...) reuses them
        X = phi.reshape(T * E, -1)
        m = (mask.detach().reshape(T * E, 1) > 0).to(torch.float64)
        Y = targets.detach().to(torch.float64).reshape(T * E, -1) * m
        Xm = X * m
        A = Xm.T @ X
        b = Xm.T @ Y
        eye = torch.eye(A.shape[0], dtype=torch.float64)
        reg = self.reg_coeff
        coef = None
        for _ in range(6):
            coef, info = torch.linalg.solve_ex(A + reg * eye, b)
            if int(info) == 0 and bool(torch.isfinite(coef).all()):
                break
            coef = None
            reg *= 10.0
        self.coef = torch.zeros_like(b) if coef is None else coef

    def predict(self, obs: torch.Tensor) -> torch.Tensor:
        if self.coef is None:
            raise RuntimeError("fit the critic before predicting")
        last_obs, phi = self._last
        self._last = (None, None)  # used once: a critic kept afterwards holds no features
        if obs is not last_obs:
            phi = self.features(obs)
        return phi @ self.coef


class MLPCritic:
    """A tanh MLP value network on [s, τ, τ², τ³], k outputs, trained by Adam on the alive steps.

    Targets are standardised per output with the statistics of the current fit. Built on the
    first ``fit``; later fits continue from the current weights (reuse one instance per task
    stream for a warm start, or pass ``"mlp"`` to :func:`make_critic` for a fresh one).

    Args:
        hidden_sizes: hidden widths. epochs: passes over the data per fit. lr: Adam step size.
        batch_size: minibatch size. seed: seeds initialisation and minibatch order.
        horizon: H for τ = t/H (default: the batch's T).
    """

    def __init__(
        self,
        hidden_sizes: Sequence[int] = (64, 64),
        epochs: int = 10,
        lr: float = 3e-3,
        batch_size: int = 256,
        seed: int = 0,
        horizon: int | None = None,
    ):
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.epochs, self.lr, self.batch_size = int(epochs), float(lr), int(batch_size)
        self.horizon = horizon
        self._gen = torch.Generator().manual_seed(int(seed))
        self.net: nn.Sequential | None = None
        self._opt: torch.optim.Optimizer | None = None
        self._y_mean = self._y_std = None

    def _inputs(self, obs: torch.Tensor) -> torch.Tensor:
        T, E, _ = obs.shape
        tf = _time_features(T, self.horizon).to(torch.float32)
        return torch.cat([obs.to(torch.float32), tf[:, None, :].expand(T, E, 3)], dim=2)

    def _build(self, n_in: int, n_out: int) -> None:
        layers: list[nn.Module] = []
        width = n_in
        for h in self.hidden_sizes:
            layers += [_init_linear(width, h, math.sqrt(2.0), self._gen), nn.Tanh()]
            width = h
        layers.append(_init_linear(width, n_out, 1.0, self._gen))
        self.net = nn.Sequential(*layers)
        self._opt = torch.optim.Adam(self.net.parameters(), lr=self.lr)

    def fit(self, obs: torch.Tensor, mask: torch.Tensor, targets: torch.Tensor) -> None:
        alive = mask > 0
        x = self._inputs(obs)[alive]
        y = targets.to(torch.float64)[alive]
        self._y_mean = y.mean(0)
        self._y_std = y.std(0, correction=0).clamp_min(1e-6)
        y = ((y - self._y_mean) / self._y_std).to(torch.float32)
        if self.net is None:
            self._build(x.shape[1], y.shape[1])
        n = x.shape[0]
        with torch.enable_grad():
            for _ in range(self.epochs):
                perm = torch.randperm(n, generator=self._gen)
                for start in range(0, n, self.batch_size):
                    idx = perm[start : start + self.batch_size]
                    loss = (self.net(x[idx]) - y[idx]).pow(2).mean()
                    self._opt.zero_grad(set_to_none=True)
                    loss.backward()
                    self._opt.step()

    def predict(self, obs: torch.Tensor) -> torch.Tensor:
        if self.net is None:
            raise RuntimeError("fit the critic before predicting")
        with torch.no_grad():
            out = self.net(self._inputs(obs)).to(torch.float64)
        return out * self._y_std + self._y_mean


def _init_linear(n_in: int, n_out: int, gain: float, gen: torch.Generator) -> nn.Linear:
    layer = torch.nn.utils.skip_init(nn.Linear, n_in, n_out)
    with torch.no_grad():
        nn.init.orthogonal_(layer.weight, gain=gain, generator=gen)
        layer.bias.zero_()
    return layer


CRITICS = {"linear": LinearFeatureCritic, "mlp": MLPCritic}


def make_critic(critic: str | Critic = "linear", **kwargs) -> Critic:
    """A fresh critic by name (``"linear"`` or ``"mlp"``, with keyword options), or ``critic``
    itself if it already is one."""
    if isinstance(critic, str):
        if critic not in CRITICS:
            from safemeta.errors import UserError

            raise UserError(f"unknown critic '{critic}'; choose one of {sorted(CRITICS)}")
        return CRITICS[critic](**kwargs)
    if kwargs:
        raise ValueError("critic options apply only when the critic is given by name")
    if not isinstance(critic, Critic):
        raise TypeError(
            f"a critic needs fit(obs, mask, targets) and predict(obs); got {type(critic)}"
        )
    return critic
