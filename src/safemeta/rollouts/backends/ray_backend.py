"""The ``ray`` back-end: Ray actors that each own the environments of some tasks.

Needs the ``ray`` extra (``pip install 'safemeta[ray]'``). ``workers`` actors (one CPU each) are
created once; the task family is put in the object store once and given to every actor. Per
call, the distinct policies of the call are put in the object store **once** (one pickled blob
of parameters and architecture) and each actor receives a reference to it with its contiguous
part of the tasks: **one remote call per actor per sample call**, each running whole episodes
(a remote call costs milliseconds, a step microseconds). Batches equal the local sampler's bit
for bit on the same hardware (see :mod:`safemeta.rollouts.backends._core`).

Cluster: with ``address=None`` a private local cluster is started (``num_cpus = workers``,
dashboard off, every service bound to the loopback address 127.0.0.1) and shut down by
:meth:`RaySampler.close`; with ``address="auto"`` or ``"HOST:PORT"`` the sampler connects to a
running cluster (``ray start --head``) and leaves it running. If Ray is already initialised in
this process the sampler uses that connection.

Faults: an actor that dies is reported with a warning, replaced by a fresh actor, and its part
retried once; the other actors' results of the call are kept. When the cluster has no free CPU
for the replacement (a node was removed, taking its actors with it), the part is retried on a
surviving actor instead and the sampler goes on with fewer actors; the replacement stays
requested (pending), and joins the next call that starts after Ray has placed it (e.g. when a
node joins the cluster). The batches do not depend on the number of actors, so the results are
those of an uninterrupted run.
"""

from __future__ import annotations

import os
import time
import traceback
from typing import Any

from safemeta.errors import UserError, require
from safemeta.rollouts.backends._core import (
    DistributedSampler,
    RolloutWorker,
    WorkerError,
    loads,
)

#: Seconds to wait for new actors to be scheduled and ready.
START_TIMEOUT = 300.0
#: While waiting for a replacement actor: seconds between checks that the cluster still has a
#: free CPU for it (if not, the dead actor's part goes to a surviving actor).
ROOM_CHECK_SECONDS = 0.5


def _ray():
    return require("ray", "ray", "the Ray sampler back-end (--backend ray)")


def init_ray(address: str | None, num_cpus: int):
    """Connect to ``address`` or start a private local cluster; returns the ``ray`` module.

    A local cluster is bound to 127.0.0.1: Ray binds to the machine's network address unless
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (read when ray is imported) says that the cluster is
    single-machine, so that variable is set before the import (and Ray's constant after it, if
    Ray was imported earlier).
    """
    if address is None:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        ray = _ray()
        try:
            from ray._private import ray_constants

            ray_constants.ENABLE_RAY_CLUSTER = False
        except (ImportError, AttributeError):  # pragma: no cover - other Ray layouts
            pass
        ray.init(
            address="local",
            num_cpus=int(num_cpus),
            include_dashboard=False,
            dashboard_host="127.0.0.1",
            configure_logging=False,
        )
    else:
        ray = _ray()
        try:
            ray.init(address=address, configure_logging=False)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise UserError(
                f"could not connect to the Ray cluster at '{address}' ({exc}); start one with "
                "`ray start --head --port 6379` and pass --address HOST:6379, or leave "
                "--address out for a local cluster"
            ) from exc
    return ray


class _RayWorker:
    """The actor: a :class:`RolloutWorker` in a Ray worker process (one torch thread)."""

    def __init__(self, family, episodes_per_task: int, sampler_seed: int):
        import torch

        torch.set_num_threads(1)
        self.worker = RolloutWorker(family, episodes_per_task, sampler_seed)

    def ready(self) -> int:
        return os.getpid()

    def run(self, request: dict[str, Any], policies: bytes):
        try:
            return ("ok", self.worker.run(request, loads(policies)))
        except Exception as exc:  # noqa: BLE001 - reported to the driver
            return ("error", exc, traceback.format_exc())


class RaySampler(DistributedSampler):
    """Sampling in ``workers`` Ray actors (a ``SamplerBackend``).

    Args:
        family: the task family (serialised with Ray's cloudpickle; the actors need
            ``safemeta`` and the family's module importable).
        episodes_per_task: E.
        seed: the sampler seed (same meaning and state as the local sampler's).
        workers: the number of actors, one CPU each (the cluster must have that many CPUs).
        address: ``None`` (a private local cluster), ``"auto"`` or ``"HOST:PORT"``.

    Attributes:
        startup_seconds: wall time of starting the cluster (if any) and the actors.
        cluster_seconds: the part of it spent starting or connecting to the cluster.
        restarts: actors replaced after dying.
        lost_workers: actors that died without a replacement being placed (their parts ran on
            surviving actors); :attr:`live_workers` is how many the next call uses.
    """

    backend = "ray"

    def __init__(
        self,
        family,
        episodes_per_task: int,
        seed: int = 0,
        *,
        workers: int = 2,
        address: str | None = None,
    ):
        self._actors: list[Any] = []
        self._pending: list[tuple[Any, Any]] = []  # (actor, its ready() reference)
        self._owns_cluster = False
        self.lost_workers = 0
        super().__init__(family, episodes_per_task, seed, workers=workers)
        t0 = time.perf_counter()
        ray = _ray()
        if not ray.is_initialized():
            init_ray(address, self.workers)
            self._owns_cluster = address is None
        self.cluster_seconds = time.perf_counter() - t0
        self.address = ray.get_runtime_context().gcs_address
        try:
            cpus = float(ray.cluster_resources().get("CPU", 0.0))
            if cpus < self.workers:
                raise UserError(
                    f"the Ray cluster at {self.address} has {cpus:g} CPUs, fewer than "
                    f"workers={self.workers} (each actor takes one); lower --workers or add nodes"
                )
            self._exc = ray.exceptions
            self._actor_cls = ray.remote(num_cpus=1, max_restarts=0)(_RayWorker)
            try:
                self._family_ref = ray.put(family)
            except Exception as exc:  # noqa: BLE001 - any serialisation failure
                raise UserError(
                    f"the task family '{getattr(family, 'name', family)}' cannot be sent to Ray "
                    f"actors ({type(exc).__name__}: {exc})"
                ) from exc
            self._actors = [self._new_actor() for _ in range(self.workers)]
            self._await(self._actors)
        except BaseException:
            self.close()
            raise
        self.startup_seconds = time.perf_counter() - t0

    def _new_actor(self):
        return self._actor_cls.remote(self._family_ref, self.episodes_per_task, self.seed)

    def _await(self, actors: list[Any]) -> None:
        ray = _ray()
        try:
            ray.get([a.ready.remote() for a in actors], timeout=START_TIMEOUT)
        except self._exc.GetTimeoutError as exc:
            raise WorkerError(
                f"Ray sampling actors were not ready after {START_TIMEOUT:g} s (is the cluster "
                "short of CPUs?)"
            ) from exc
        except self._exc.RayActorError as exc:
            raise UserError(f"a Ray sampling actor could not start: {exc}") from exc

    def _dead_errors(self) -> tuple[type[BaseException], ...]:
        exc = self._exc
        return tuple(
            getattr(exc, name)
            for name in ("RayActorError", "WorkerCrashedError", "ObjectLostError")
            if hasattr(exc, name)
        )

    @property
    def live_workers(self) -> int:
        """The actors the next call is split across (fewer than ``workers`` after a loss)."""
        return len(self._actors)

    def _live_workers(self) -> int:
        self._promote_pending()
        return max(1, len(self._actors))

    def _promote_pending(self) -> None:
        """Actors requested after a loss that Ray has placed since join the pool."""
        if not self._pending:
            return
        ray = _ray()
        refs = [ref for _, ref in self._pending]
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        ready = set(ready)
        still = []
        for actor, ref in self._pending:
            if ref not in ready:
                still.append((actor, ref))
                continue
            try:
                ray.get(ref)
            except Exception:  # noqa: BLE001 - it died before it started: forget it
                continue
            if len(self._actors) < self.workers:
                self._actors.append(actor)
                self.restarts += 1
            else:  # pragma: no cover - more pending than lost
                ray.kill(actor, no_restart=True)
        self._pending = still

    def _cluster_cpus(self) -> float:
        try:
            return float(_ray().cluster_resources().get("CPU", 0.0))
        except Exception:  # noqa: BLE001 - the GCS is busy: assume no room
            return 0.0

    def _run_parts(self, requests: list[dict[str, Any]], policies: bytes) -> list[Any]:
        ray = _ray()
        ref = ray.put(policies)  # once per call, read by every actor
        futures = [self._actors[w].run.remote(req, ref) for w, req in enumerate(requests)]
        dead = self._dead_errors()
        results: list[Any] = [None] * len(requests)
        failed = []
        for w, fut in enumerate(futures):
            try:
                results[w] = _unpack(ray.get(fut))
            except dead as exc:
                failed.append((w, exc))
        if not failed:
            return results
        dead_slots = {w for w, _ in failed}
        for w in dead_slots:
            try:
                ray.kill(self._actors[w], no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
        pool = [a for i, a in enumerate(self._actors) if i not in dead_slots]  # live actors
        retries = []
        lost = set()
        for n, (w, exc) in enumerate(failed):
            req = requests[w]
            part = (req["a"], req["b"])
            actor = self._replacement(len(pool))
            if actor is not None:
                self._worker_died(w, f"(Ray actor) died ({type(exc).__name__})", part, req["tasks"])
                self._actors[w] = actor
                pool.append(actor)
                self.restarts += 1
            elif pool:
                actor = pool[n % len(pool)]
                self._worker_lost(w, exc, part, req["tasks"], len(pool))
                lost.add(w)
            else:
                raise WorkerError(
                    f"Ray sampling actor {w} died ({type(exc).__name__}) while running tasks "
                    f"{part[0]}..{part[1] - 1} ({', '.join(req['task_ids'])}), no actor survives "
                    "and the cluster has no free CPU for a new one; add nodes or CPUs, or run "
                    "with --backend local"
                ) from exc
            retries.append((w, actor, actor.run.remote(req, ref)))
        for w, _, fut in retries:
            try:
                results[w] = _unpack(ray.get(fut))
            except dead as exc2:
                req = requests[w]
                raise WorkerError(
                    f"Ray sampling actor {w} died twice while running tasks {req['a']}.."
                    f"{req['b'] - 1} ({', '.join(req['task_ids'])}): {type(exc2).__name__}; "
                    "run with --backend local to see the error"
                ) from exc2
        if lost:
            self._actors = [a for i, a in enumerate(self._actors) if i not in lost]
            self.lost_workers += len(lost)
        return results

    def _replacement(self, live: int):
        """A new, ready actor if the cluster has a CPU for it besides ``live`` actors and the
        pending ones; else ``None`` (the request stays pending: see the module docstring)."""
        ray = _ray()
        if self._cluster_cpus() < live + len(self._pending) + 1:
            self._pending.append(self._request_actor())
            return None
        actor, ready = self._request_actor()
        deadline = time.monotonic() + START_TIMEOUT
        while time.monotonic() < deadline:
            done, _ = ray.wait([ready], timeout=ROOM_CHECK_SECONDS)
            if done:
                try:
                    ray.get(ready)
                except self._exc.RayActorError as exc:
                    raise UserError(f"a Ray sampling actor could not start: {exc}") from exc
                return actor
            if self._cluster_cpus() < live + len(self._pending) + 1:
                break  # the cluster shrank meanwhile (e.g. the dead actor's node is gone)
        self._pending.append((actor, ready))
        return None

    def _request_actor(self) -> tuple[Any, Any]:
        actor = self._new_actor()
        return actor, actor.ready.remote()

    def _worker_lost(self, w: int, exc, part: tuple[int, int], tasks, survivors: int) -> None:
        import warnings

        ids = [getattr(t, "task_id", "") or f"task{i}" for i, t in zip(range(*part), tasks)]
        warnings.warn(
            f"sampling worker {w} (Ray actor) died ({type(exc).__name__}) while running tasks "
            f"{part[0]}..{part[1] - 1} ({', '.join(ids)}) and the cluster has no free CPU for "
            f"a replacement (was a node removed?); retrying those tasks once on a surviving "
            f"actor and going on with {survivors} of {self.workers} actors until a replacement "
            "can be placed",
            RuntimeWarning,
            stacklevel=3,
        )

    def worker_pids(self) -> list[int]:
        """The process ids of the actors (for monitoring and tests)."""
        ray = _ray()
        return list(ray.get([a.ready.remote() for a in self._actors]))

    def _shutdown(self) -> None:
        try:
            import ray
        except ImportError:  # pragma: no cover
            return
        for actor in self._actors + [a for a, _ in self._pending]:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # noqa: BLE001
                pass
        self._actors = []
        self._pending = []
        if self._owns_cluster and ray.is_initialized():
            ray.shutdown()


def _unpack(out):
    return out[1] if isinstance(out, tuple) and out and out[0] == "ok" else out
