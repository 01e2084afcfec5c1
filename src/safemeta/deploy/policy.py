"""A deployable policy: ``save`` / ``Policy.load`` / ``predict`` / ``export``.

:class:`Policy` wraps one trained or adapted policy network (a
:class:`~safemeta.policies.GaussianMLPPolicy`) with what is needed to act with it outside
safemeta's training loop: the observation and action sizes, the action bounds, and a metadata
mapping (task family, thresholds, cost names, how it was made).

The file written by :meth:`Policy.save` is self-describing: ``torch.save`` of a plain mapping
``{"format": "safemeta-policy-1", "class": "GaussianMLPPolicy", "architecture": {...},
"state_dict": {...}, "spaces": {"obs_dim", "act_dim", "action_low", "action_high"},
"metadata": {...}}``. :meth:`Policy.load` reads it with ``torch.load(weights_only=True)``, which
never executes code from the file, and rebuilds the network from ``architecture`` (no config
file needed).
"""

from __future__ import annotations

import copy
import io
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from safemeta.errors import UserError, require

POLICY_FORMAT = "safemeta-policy-1"

__all__ = ["POLICY_FORMAT", "Policy"]


def _torch():
    return require("torch", "torch", "neural policies")


#: Loaders of the policy files that a subclass writes in its own layout, by the file's ``class``
#: entry: ``loader(state, *, seed, where) -> Policy`` (see :func:`register_state_loader`).
_STATE_LOADERS: dict[str, Callable[..., Policy]] = {}
#: The subclass a plain policy file is read back as by ``Policy.load``, by a metadata key it
#: holds (see :func:`register_metadata_class`); the first key found wins.
_METADATA_CLASSES: dict[str, type[Policy]] = {}


def register_state_loader(class_name: str, loader: Callable[..., Policy]) -> None:
    """Read policy files whose ``class`` entry is ``class_name`` with ``loader``.

    The module of a :class:`Policy` subclass with its own file layout registers it on import
    (``safemeta.deploy`` imports every such module), so that this module imports none of them.
    """
    _STATE_LOADERS[class_name] = loader


def register_metadata_class(key: str, cls: type[Policy]) -> None:
    """Read a plain policy file whose metadata has ``key`` as an instance of ``cls``."""
    _METADATA_CLASSES[key] = cls


def _architecture(module) -> dict[str, Any]:
    """The constructor arguments that rebuild ``module`` (a GaussianMLPPolicy)."""
    name = type(module).__name__
    if name != "GaussianMLPPolicy":
        raise UserError(
            f"saving a {name} policy is not supported; Policy.save handles GaussianMLPPolicy"
        )
    return {
        "obs_dim": int(module.obs_dim),
        "act_dim": int(module.act_dim),
        "hidden_sizes": [int(h) for h in module.hidden_sizes],
        "activation": str(module.activation),
        "init_log_std": float(module.init_log_std),
        "state_dependent_std": bool(module.state_dependent_std),
    }


def _build(cls_name: str, arch: dict[str, Any]):
    from safemeta.policies.gaussian import GaussianMLPPolicy

    if cls_name != "GaussianMLPPolicy":
        raise UserError(
            f"the policy file holds a {cls_name!r} policy; this safemeta reads GaussianMLPPolicy"
        )
    return GaussianMLPPolicy(
        arch["obs_dim"],
        arch["act_dim"],
        hidden_sizes=tuple(arch["hidden_sizes"]),
        activation=arch["activation"],
        init_log_std=arch["init_log_std"],
        state_dependent_std=arch["state_dependent_std"],
    )


def _spaces_state(policy) -> dict[str, Any]:
    """The ``spaces`` entry of a policy file: observation and action sizes, action bounds."""
    return {
        "obs_dim": policy.obs_dim,
        "act_dim": policy.act_dim,
        "action_low": policy.action_low.tolist(),
        "action_high": policy.action_high.tolist(),
    }


def _plain(value: Any) -> Any:
    """``value`` as plain Python (dicts, lists, str, int, float, bool, None), for
    ``torch.load(weights_only=True)`` and JSON; anything else becomes its ``repr``."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    torch = _torch()
    if isinstance(value, torch.Tensor):
        return _plain(value.detach().cpu().tolist())
    return repr(value)


class Policy:
    """A policy ready to act: ``predict``, ``save``, ``load``, ``export``.

    Args:
        module: the policy network (a :class:`~safemeta.policies.GaussianMLPPolicy`; it is
            copied, so later changes to ``module`` do not affect this policy).
        action_low: lower action bounds, shape ``(act_dim,)`` (default −∞).
        action_high: upper action bounds, shape ``(act_dim,)`` (default +∞).
        metadata: what the policy is (task family, thresholds, cost names, ...): plain values.
        seed: seed of the policy's own noise generator, used by stochastic ``predict`` calls
            without ``seed=`` (there is no global RNG).

    Attributes:
        obs_dim, act_dim: the observation and action sizes.
        action_low, action_high: the action bounds (numpy float64).
        metadata: the mapping given (or read from the file).
    """

    def __init__(
        self,
        module,
        *,
        action_low=None,
        action_high=None,
        metadata: dict[str, Any] | None = None,
        seed: int = 0,
    ):
        torch = _torch()
        self.module = copy.deepcopy(module)
        self.module.eval()
        self.obs_dim = int(self.module.obs_dim)
        self.act_dim = int(self.module.act_dim)
        inf = np.full(self.act_dim, np.inf)
        self.action_low = np.broadcast_to(
            np.asarray(-inf if action_low is None else action_low, dtype=np.float64),
            (self.act_dim,),
        ).copy()
        self.action_high = np.broadcast_to(
            np.asarray(inf if action_high is None else action_high, dtype=np.float64),
            (self.act_dim,),
        ).copy()
        self.metadata = _plain(dict(metadata or {}))
        self._generator = torch.Generator().manual_seed(int(seed))

    @property
    def certified(self) -> bool | None:
        """Whether an adaptation step's certificate accepted this policy (``metadata
        ["certified"]``, written by :meth:`~safemeta.deploy.MetaPolicy.adapt`); ``None`` when
        the policy does not say (the meta-policy itself, or a file from an older safemeta)."""
        value = self.metadata.get("certified")
        return None if value is None else bool(value)

    def __repr__(self) -> str:
        what = self.metadata.get("family", "?")
        name = type(self).__name__
        return f"{name}(obs_dim={self.obs_dim}, act_dim={self.act_dim}, family={what!r})"

    # --- acting -------------------------------------------------------------------------------
    def _obs(self, obs: Any):
        torch = _torch()
        arr = np.asarray(obs)
        if arr.dtype == object or arr.dtype.kind not in "fiu":
            raise UserError(
                f"predict() needs a numeric observation array, got dtype {arr.dtype} "
                f"({type(obs).__name__})"
            )
        if arr.ndim not in (1, 2) or arr.shape[-1] != self.obs_dim:
            raise UserError(
                f"predict() needs an observation of shape ({self.obs_dim},) or a batch "
                f"(N, {self.obs_dim}); got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise UserError("predict() got an observation holding NaN or inf")
        single = arr.ndim == 1
        x = torch.as_tensor(np.ascontiguousarray(arr, dtype=np.float32)).reshape(-1, self.obs_dim)
        return x, single

    def predict(self, obs, deterministic: bool = False, seed: int | None = None) -> np.ndarray:
        """The action(s) for ``obs``, clipped to the action bounds, as numpy float32.

        Args:
            obs: one observation ``(obs_dim,)`` or a batch ``(N, obs_dim)``, any numeric dtype
                (float16/32/64, integers); converted to float32.
            deterministic: the mean action μ(s) instead of a sample a = μ(s) + σ(s)·ε.
            seed: the seed of this call's noise ε (same seed, same actions); ``None`` draws from
                the policy's own generator (seeded at construction or load), which advances.

        Returns:
            ``(act_dim,)`` for one observation, ``(N, act_dim)`` for a batch.
        """
        torch = _torch()
        x, single = self._obs(obs)
        if deterministic:
            noise = torch.zeros(x.shape[0], self.act_dim)
        else:
            gen = self._generator if seed is None else torch.Generator().manual_seed(int(seed))
            noise = torch.randn(x.shape[0], self.act_dim, generator=gen)
        with torch.no_grad():
            actions, _ = self.module.act(x, noise)
        out = np.clip(actions.numpy().astype(np.float32), self.action_low, self.action_high)
        out = out.astype(np.float32)
        return out[0] if single else out

    def __call__(self, obs, deterministic: bool = False, seed: int | None = None) -> np.ndarray:
        return self.predict(obs, deterministic=deterministic, seed=seed)

    # --- files --------------------------------------------------------------------------------
    def to_state(self) -> dict[str, Any]:
        """The mapping :meth:`save` writes (plain values and tensors only)."""
        return {
            "format": POLICY_FORMAT,
            "class": type(self.module).__name__,
            "architecture": _architecture(self.module),
            "state_dict": {k: v.detach().clone() for k, v in self.module.state_dict().items()},
            "spaces": _spaces_state(self),
            "metadata": self.metadata,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the policy to ``path`` (atomically); read it back with :meth:`Policy.load`."""
        from safemeta._io import atomic_write_bytes

        torch = _torch()
        buf = io.BytesIO()
        torch.save(self.to_state(), buf)
        path = Path(path)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, *, seed: int = 0) -> Policy:
        """Read a policy written by :meth:`save` (``torch.load(weights_only=True)``).

        A file that carries adaptation diagnostics comes back as an
        :class:`~safemeta.deploy.AdaptedPolicy`. ``seed`` seeds its noise generator.

        Raises:
            UserError: the file does not exist or is not a safemeta policy file.
        """
        torch = _torch()
        path = Path(path)
        if not path.is_file():
            raise UserError(f"policy file '{path}' does not exist")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is a user error
            detail = " ".join(str(exc).split())[:300]
            raise UserError(
                f"'{path}' is not a readable safemeta policy file ({type(exc).__name__}: {detail})"
            ) from exc
        return cls.from_state(state, seed=seed, where=str(path))

    @classmethod
    def from_state(cls, state: Any, *, seed: int = 0, where: str = "the policy") -> Policy:
        """The policy of a :meth:`to_state` mapping."""
        if not isinstance(state, dict) or state.get("format") != POLICY_FORMAT:
            found = state.get("format") if isinstance(state, dict) else type(state).__name__
            hint = (
                " (a training checkpoint: use safemeta.load(RUN_DIR) for the meta-policy)"
                if found == "safemeta-checkpoint-1"
                else ""
            )
            raise UserError(f"{where} is not a {POLICY_FORMAT} file (found {found!r}){hint}")
        loader = _STATE_LOADERS.get(state.get("class"))
        if loader is not None:  # a file a subclass wrote (e.g. safe-pce's per-episode mixture)
            return loader(state, seed=seed, where=where)
        for key in ("class", "architecture", "state_dict", "spaces"):
            if key not in state:
                raise UserError(f"{where} has no '{key}' entry; it is incomplete or corrupted")
        module = _build(state["class"], state["architecture"])
        try:
            module.load_state_dict(state["state_dict"])
        except (RuntimeError, KeyError) as exc:
            raise UserError(f"{where}: the weights do not fit the architecture: {exc}") from exc
        metadata = dict(state.get("metadata") or {})
        target = cls
        if cls is Policy:  # a subclass's file (e.g. an adapted policy's) reads back as it
            target = next((c for key, c in _METADATA_CLASSES.items() if key in metadata), cls)
        spaces = state["spaces"]
        return target._from_parts(
            module,
            action_low=spaces.get("action_low"),
            action_high=spaces.get("action_high"),
            metadata=metadata,
            seed=seed,
        )

    @classmethod
    def _from_parts(cls, module, **kwargs) -> Policy:
        return cls(module, **kwargs)

    # --- export -------------------------------------------------------------------------------
    def export(self, path: str | os.PathLike, format: str = "torchscript") -> Path:
        """Write the deterministic policy obs → action (the clipped mean) for use without safemeta.

        ``format="torchscript"``: a traced TorchScript module (``torch.jit.load(path)``; input
        ``(N, obs_dim)`` of any float dtype, cast to float32 inside the module; output float32
        ``(N, act_dim)``). ``format="onnx"``: an ONNX model with input ``obs`` and output
        ``action`` (batch dimension dynamic); needs the ``onnx`` extra. An ONNX input has one
        fixed type, float32 (``tensor(float)``): feed ``obs.astype(np.float32)`` (onnxruntime
        refuses float64 with ``INVALID_ARGUMENT``). Both compute exactly
        ``predict(obs, deterministic=True)`` (to float rounding).
        """
        torch = _torch()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        wrapper = _MeanActor(self.module, self.action_low, self.action_high).eval()
        for param in wrapper.parameters():
            param.requires_grad_(False)
        example = torch.zeros(2, self.obs_dim)
        if format == "torchscript":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", category=DeprecationWarning)
                warnings.simplefilter("ignore", category=FutureWarning)
                warnings.simplefilter("ignore", category=UserWarning)
                traced = torch.jit.trace(wrapper, example)
                buf = io.BytesIO()
                torch.jit.save(traced, buf)
            from safemeta._io import atomic_write_bytes

            atomic_write_bytes(path, buf.getvalue())
            return path
        if format == "onnx":
            require("onnx", "onnx", "ONNX export")
            require("onnxscript", "onnx", "ONNX export")
            from safemeta._io import atomic_write_bytes

            tmp = path.with_name(f".{path.name}.export.onnx")
            batch = torch.export.Dim("batch", min=1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _quiet(
                    lambda: torch.onnx.export(
                        wrapper,
                        (example,),
                        str(tmp),
                        input_names=["obs"],
                        output_names=["action"],
                        dynamic_shapes={"obs": {0: batch}},
                        dynamo=True,
                        external_data=False,
                        verbose=False,
                    )
                )
            try:
                atomic_write_bytes(path, tmp.read_bytes())
            finally:
                tmp.unlink(missing_ok=True)
            return path
        raise UserError(f"unknown export format {format!r}; choose 'torchscript' or 'onnx'")


def _quiet(fn):
    """Run ``fn`` with stdout and torch's exporter log silenced (it prints its progress)."""
    import contextlib
    import logging

    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return fn()
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _mean_actor_class():
    torch = _torch()

    class MeanActor(torch.nn.Module):
        """obs → clip(μ(obs), low, high): the deterministic policy, for export."""

        def __init__(self, module, low, high):
            super().__init__()
            self.policy = copy.deepcopy(module)
            finite_low = np.where(np.isfinite(low), low, -3.0e38)
            finite_high = np.where(np.isfinite(high), high, 3.0e38)
            self.register_buffer("low", torch.as_tensor(finite_low, dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(finite_high, dtype=torch.float32))

        def forward(self, obs):
            mean, _ = self.policy(obs.to(torch.float32))  # float64 (or any float) in: cast here
            return torch.maximum(torch.minimum(mean, self.high), self.low)

    return MeanActor


def _MeanActor(module, low, high):  # noqa: N802 - a class factory (torch is imported lazily)
    return _mean_actor_class()(module, low, high)
