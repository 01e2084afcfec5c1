"""The ``process`` back-end: persistent worker processes on this machine.

``workers`` processes are started once (``forkserver`` where available, else ``spawn``; never
``fork``, which would copy the driver's torch thread pools), each with one torch thread. A call
splits its K tasks into contiguous parts, one per worker; each worker owns the environments of
its part (kept between the calls of one meta-iteration, which sample the same tasks), receives
the distinct policies of the call once (pickled parameters and architecture), runs whole
episodes and sends back its slice of the batches. Batches equal the local sampler's bit for bit
(see :mod:`safemeta.rollouts.backends._core`).

Messages are plain pickles over a pipe between this process and its own children. A worker
ignores SIGINT (Ctrl-C is the driver's to handle: it saves a checkpoint and closes the workers)
and exits when the driver goes away (end of file on its pipe). A worker that dies during a call
is reported with a warning, restarted, and its part retried once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
import weakref
from multiprocessing.connection import wait
from typing import Any

from safemeta.errors import UserError
from safemeta.rollouts.backends._core import (
    DistributedSampler,
    RolloutWorker,
    WorkerError,
    dumps,
    loads,
)

#: Seconds to wait for a new worker to report that it is ready (imports torch, unpickles the
#: family).
START_TIMEOUT = 300.0


def _worker_main(conn, family_bytes: bytes, episodes_per_task: int, sampler_seed: int) -> None:
    """The loop of a worker process: ``("sample", request, policies)`` → result or error."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import torch

    torch.set_num_threads(1)
    try:
        worker = RolloutWorker(loads(family_bytes), episodes_per_task, sampler_seed)
    except BaseException as exc:  # noqa: BLE001 - reported to the driver
        conn.send_bytes(_pack_error(exc))
        return
    conn.send_bytes(dumps(("ready", os.getpid())))
    try:
        while True:
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):
                break  # the driver is gone
            msg = loads(data)
            if msg[0] == "close":
                break
            _, request, policies = msg
            try:
                out = dumps(("ok", worker.run(request, loads(policies))))
            except BaseException as exc:  # noqa: BLE001 - reported to the driver
                out = _pack_error(exc)
            try:
                conn.send_bytes(out)
            except (BrokenPipeError, OSError):
                break
    finally:
        worker.close()


def _pack_error(exc: BaseException) -> bytes:
    text = traceback.format_exc()
    try:
        return dumps(("error", exc, text))
    except Exception:  # noqa: BLE001 - an exception that does not pickle
        return dumps(("error", RuntimeError(f"{type(exc).__name__}: {exc}"), text))


def _terminate(procs: list, conns: list) -> None:
    """Stop worker processes: ask politely, then terminate, then kill."""
    for conn in conns:
        if conn is not None:
            try:
                conn.send_bytes(dumps(("close",)))
            except (OSError, ValueError):
                pass
    deadline = time.monotonic() + 3.0
    for proc in procs:
        if proc is not None:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.terminate()
                proc.join(1.0)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
    for conn in conns:
        if conn is not None:
            conn.close()


class ProcessSampler(DistributedSampler):
    """Sampling in ``workers`` persistent worker processes (a ``SamplerBackend``).

    Args:
        family: the task family; it is pickled to the workers, so its class must be importable
            there (any family from ``safemeta.tasks`` or a module on ``sys.path``).
        episodes_per_task: E.
        seed: the sampler seed (same meaning and state as the local sampler's).
        workers: the number of worker processes (at most one is used per task of a call).
        start_method: ``"forkserver"`` (default where available) or ``"spawn"``.

    Attributes:
        startup_seconds: wall time of starting the workers.
        restarts: workers replaced after dying.
    """

    backend = "process"

    def __init__(
        self,
        family,
        episodes_per_task: int,
        seed: int = 0,
        *,
        workers: int = 2,
        start_method: str | None = None,
    ):
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        super().__init__(family, episodes_per_task, seed, workers=workers)
        methods = mp.get_all_start_methods()
        method = start_method or ("forkserver" if "forkserver" in methods else "spawn")
        if method not in ("forkserver", "spawn") or method not in methods:
            raise UserError(
                f"start_method must be 'forkserver' or 'spawn' (available here: {methods}), "
                f"got {method!r}"
            )
        self.start_method = method
        self._ctx = mp.get_context(method)
        if method == "forkserver":
            self._ctx.set_forkserver_preload(["safemeta.rollouts.backends._core"])
        try:
            self._family_bytes = dumps(family)
        except Exception as exc:  # noqa: BLE001 - any pickling failure
            raise UserError(
                f"the task family '{getattr(family, 'name', family)}' cannot be sent to worker "
                f"processes ({type(exc).__name__}: {exc}); define its class in an importable "
                "module, or use the local back-end"
            ) from exc
        self._procs = [None] * self.workers
        self._conns = [None] * self.workers
        self._finalizer = weakref.finalize(self, _terminate, self._procs, self._conns)
        t0 = time.perf_counter()
        try:
            for w in range(self.workers):
                self._launch(w)
            for w in range(self.workers):
                self._await_ready(w)
        except BaseException:
            self.close()
            raise
        self.startup_seconds = time.perf_counter() - t0

    # --- workers ----------------------------------------------------------------------------
    def worker_pids(self) -> list[int | None]:
        """The process ids of the workers (for monitoring and tests)."""
        return [None if p is None else p.pid for p in self._procs]

    def _launch(self, w: int) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=_worker_main,
            args=(child, self._family_bytes, self.episodes_per_task, self.seed),
            name=f"safemeta-sampler-{w}",
            daemon=True,
        )
        proc.start()
        child.close()  # so that the worker's death shows as end of file here
        self._procs[w], self._conns[w] = proc, parent

    def _await_ready(self, w: int) -> None:
        msg = self._receive(w, timeout=START_TIMEOUT)
        if msg is None:
            proc = self._procs[w]
            raise WorkerError(
                f"sampling worker {w} did not start (exit code {proc.exitcode}); "
                "see its messages above"
            )
        if msg[0] == "error":
            exc = msg[1]
            raise UserError(
                f"a sampling worker could not load the task family: {type(exc).__name__}: {exc}"
            ) from exc

    def _receive(self, w: int, timeout: float | None = None):
        """The next message of worker w, or ``None`` if it died (or timed out starting)."""
        conn, proc = self._conns[w], self._procs[w]
        ready = wait([conn, proc.sentinel], timeout)
        if conn in ready:
            try:
                return loads(conn.recv_bytes())
            except (EOFError, OSError):
                pass
        elif not ready:  # timed out
            proc.kill()
        proc.join(5.0)
        return None

    def _send(self, w: int, request: dict[str, Any], policies: bytes) -> bool:
        try:
            self._conns[w].send_bytes(dumps(("sample", request, policies)))
            return True
        except (BrokenPipeError, OSError, ValueError):
            return False

    def _restart(self, w: int) -> None:
        old_proc, old_conn = self._procs[w], self._conns[w]
        if old_conn is not None:
            old_conn.close()
        if old_proc is not None:
            if old_proc.is_alive():
                old_proc.kill()
            old_proc.join(5.0)
        self._launch(w)
        self._await_ready(w)
        self.restarts += 1

    def _describe_death(self, w: int) -> str:
        proc = self._procs[w]
        code = proc.exitcode
        if code is not None and code < 0:
            try:
                how = f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"was killed by signal {-code}"
        else:
            how = f"exited with code {code}"
        return f"(pid {proc.pid}) {how}"

    def _run_parts(self, requests: list[dict[str, Any]], policies: bytes) -> list[Any]:
        sent = [self._send(w, req, policies) for w, req in enumerate(requests)]
        results: list[Any] = [None] * len(requests)
        failed = []
        for w in range(len(requests)):
            msg = self._receive(w) if sent[w] else None
            if msg is None:
                failed.append(w)
            else:
                results[w] = msg[1] if msg[0] == "ok" else msg
        for w in failed:
            req = requests[w]
            part = (req["a"], req["b"])
            self._worker_died(w, self._describe_death(w), part, req["tasks"])
            self._restart(w)
            msg = self._receive(w) if self._send(w, req, policies) else None
            if msg is None:
                raise WorkerError(
                    f"sampling worker {w} {self._describe_death(w)} twice while running tasks "
                    f"{part[0]}..{part[1] - 1} ({', '.join(req['task_ids'])}); an environment "
                    "of these tasks may crash its process (check its memory use and native "
                    "code), or run with --backend local to see the error"
                )
            results[w] = msg[1] if msg[0] == "ok" else msg
        return results

    def _shutdown(self) -> None:
        if getattr(self, "_finalizer", None) is not None:
            self._finalizer()
