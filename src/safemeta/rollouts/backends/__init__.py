"""Sampler back-ends behind one protocol (:class:`~safemeta.rollouts.SamplerBackend`).

- ``local``: :class:`~safemeta.rollouts.Sampler`, in-process and vectorised (the default);
- ``process``: :class:`ProcessSampler`, persistent worker processes on this machine;
- ``ray``: :class:`RaySampler`, Ray actors on a local or remote cluster (the ``ray`` extra).

The same (seed, tasks, policies) gives the same batches, bit for bit, on every back-end (on one
machine: matrix-product kernels may round differently on other CPUs), and the sampler state
(``state_dict``: seed and call counter) means the same everywhere, so a run can be resumed on
another back-end. See :mod:`safemeta.rollouts.backends._core` for how, and ``docs/ray.md``.

Typical use::

    sampler = make_sampler(family, episodes_per_task=10, seed=0, backend="process", workers=2)
    try:
        batches = sampler.sample(tasks, policy)
    finally:
        sampler.close()
"""

from __future__ import annotations

import os

from safemeta.errors import UserError
from safemeta.rollouts.backends._core import DistributedSampler, WorkerError, split_tasks

BACKENDS = ("local", "process", "ray")


def default_workers() -> int:
    """The default number of workers: the CPUs this process may use (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def make_sampler(
    family,
    episodes_per_task: int,
    seed: int = 0,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
):
    """A sampler of ``backend`` for ``family`` (close it when done).

    Args:
        family: the task family.
        episodes_per_task: E, episodes per task per call.
        seed: the sampler seed.
        backend: ``"local"``, ``"process"`` or ``"ray"``.
        workers: worker processes / actors (``None``: :func:`default_workers`); ignored by
            ``local``.
        address: Ray only: ``None`` starts a private local cluster, ``"auto"`` or
            ``"HOST:PORT"`` connects to a running one.

    Raises:
        UserError: an unknown back-end, bad ``workers``, or an ``address`` without Ray.
        MissingExtraError: ``backend="ray"`` without Ray installed (names the extra).
    """
    if backend not in BACKENDS:
        raise UserError(
            f"unknown sampler back-end {backend!r}; choose one of {', '.join(BACKENDS)}"
        )
    if address is not None and backend != "ray":
        raise UserError(
            f"an address ({address!r}) is only used by the ray back-end; pass backend='ray' "
            "(--backend ray) or drop the address"
        )
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise UserError(f"workers must be a positive integer, got {workers!r}")
    if backend == "local":
        from safemeta.rollouts.sampler import Sampler

        return Sampler(family, episodes_per_task, seed=seed)
    n = default_workers() if workers is None else workers
    if backend == "process":
        from safemeta.rollouts.backends.process import ProcessSampler

        return ProcessSampler(family, episodes_per_task, seed, workers=n)
    from safemeta.rollouts.backends.ray_backend import RaySampler

    return RaySampler(family, episodes_per_task, seed, workers=n, address=address)


def __getattr__(name: str):
    # ProcessSampler and RaySampler are imported on first use (Ray is optional).
    if name == "ProcessSampler":
        from safemeta.rollouts.backends.process import ProcessSampler

        return ProcessSampler
    if name == "RaySampler":
        from safemeta.rollouts.backends.ray_backend import RaySampler

        return RaySampler
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BACKENDS",
    "DistributedSampler",
    "ProcessSampler",
    "RaySampler",
    "WorkerError",
    "default_workers",
    "make_sampler",
    "split_tasks",
]
