"""What the process and Ray back-ends share: the worker's rollout and the driver's bookkeeping.

A call of ``sample(tasks, policies)`` on K tasks is split into contiguous *parts*, one per
worker (tasks ``[a, b)``). The driver derives the call seed exactly as the local
:class:`~safemeta.rollouts.sampler.Sampler` does, serialises the distinct policies once, and each
worker runs whole episodes of its tasks (:class:`RolloutWorker`) and returns its slice of the
batch buffers. The driver reassembles one :class:`EpisodeBatch` per task.

Bit-for-bit equality with the local sampler, for the same (sampler seed, call counter or
``seed=``, tasks, policies), rests on four things:

- **Environments**: the worker builds one ``family.make_env(task_p, E, int_seed(make_seed,
  "task", p))`` per task at call position p and resets it with ``int_seed(reset_seed, "concat",
  p)``; this is what the default ``make_batch_env`` (:class:`~safemeta.tasks.ConcatVecEnv`)
  does, and every built-in family's native batch environment follows the same per-task seeding.
- **Noise**: task p's action noise comes from ``int_seed(call_seed, "noise", p)``, as locally.
- **Policy forwards**: a CPU matrix product does not give the same bits for a row when the number
  of rows (or the memory alignment) changes, so each worker keeps the local sampler's full-size
  buffers ``(T, K·E, ...)`` and runs the same forward (one policy, the stacked actor, or per
  policy group) on all ``K·E`` rows, other workers' rows being zeros it ignores. The policy cost
  per worker is therefore that of the whole call; the environment steps, which dominate on
  MuJoCo tasks, are split.
- **Finished episodes**: the local loop keeps computing actions (stored, masked out) for
  finished copies until every copy of the call has finished. A worker stops when its own copies
  have finished; the driver then computes the missing actions of its finished copies (their
  observations are zeros) with the same full-size forward, up to the last step of the slowest
  worker (:meth:`DistributedSampler._fill_tail`).

Transfer: policies travel as one pickle per call with their tensors as numpy arrays (raw bytes;
``torch``'s own tensor pickling writes a zip archive per tensor), and a worker returns numpy
arrays cut after its last live step.

Errors: an exception in a worker is sent back and re-raised by the driver (the same type and
attributes; for :class:`EnvironmentSignalError` the earliest one in the local sampler's order).
A worker that dies is reported with a warning, replaced, and its part retried once; a second
death raises :class:`WorkerError`. The batches do not depend on how the tasks are split, so a
back-end may run a call on fewer workers than it was built with (the Ray back-end does after
losing a node; :meth:`DistributedSampler._live_workers`) and still return the same batches.
"""

from __future__ import annotations

import collections
import os
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from safemeta.errors import EnvironmentSignalError, UserError
from safemeta.rollouts.backends._wire import (  # noqa: F401 - the names of this module before the split
    _NUMPY_DTYPES,
    _Pickler,
    _tensor_from_numpy,
    dumps,
    loads,
)
from safemeta.rollouts.batch import EpisodeBatch, with_family_cost_bounds
from safemeta.rollouts.sampler import (
    Sampler,
    _action_noise,
    _buffers,
    _num_threads,
    _SignalCheck,
    actor_draws,
    begin_call,
    forward,
    run_episodes,
)
from safemeta.seeding import int_seed


class WorkerError(RuntimeError):
    """A sampling worker died twice on the same part of a call (its tasks are named)."""


def split_tasks(num_tasks: int, workers: int) -> list[tuple[int, int]]:
    """Contiguous parts ``[a, b)`` of ``range(num_tasks)`` for at most ``workers`` workers,
    sizes differing by at most one (empty parts are dropped)."""
    w = max(1, min(int(workers), int(num_tasks)))
    base, extra = divmod(int(num_tasks), w)
    parts, a = [], 0
    for i in range(w):
        b = a + base + (1 if i < extra else 0)
        parts.append((a, b))
        a = b
    return parts


# --- the worker side -------------------------------------------------------------------------
class RolloutWorker:
    """Owns the environments of the tasks it is given and runs whole episodes on them.

    Args:
        family: the task family (a copy, unpickled in the worker).
        episodes_per_task: E, unless a request names its own (``episodes_per_task``).
        sampler_seed: the driver sampler's seed (gives the environments' construction seeds),
            unless a request names its own ``make_seed``: samplers that share the workers
            (:meth:`DistributedSampler.share`) send theirs.

    The environments of the last two calls are kept (the two sample calls of a meta-iteration,
    or the two samplers of a meta-test, then find theirs again); older ones are closed.
    """

    def __init__(self, family, episodes_per_task: int, sampler_seed: int):
        self.family = family
        self.E = int(episodes_per_task)
        self.make_seed = int_seed(int(sampler_seed), "make_batch_env")
        self.horizon = int(family.horizon)
        self.num_costs = int(family.num_costs)
        self.cost_names = tuple(getattr(family, "cost_names", ())) or tuple(
            f"cost{i}" for i in range(self.num_costs)
        )
        self._envs: dict[Any, Any] = {}
        self._recent: collections.deque = collections.deque(maxlen=2)  # keys of recent calls
        self.pid = os.getpid()

    def _env(self, position: int, task, E: int, make_seed: int):
        """The environment of ``task`` at call position ``position`` with E copies, built with
        ``make_seed`` (cached while in use)."""
        try:
            key = (position, task, E, make_seed)
            hash(key)
        except TypeError:
            key = (position, id(task), E, make_seed)
        env = self._envs.get(key)
        if env is None:
            env = self.family.make_env(task, E, int_seed(make_seed, "task", position))
            if env.num_envs != E:
                raise ValueError(
                    f"make_env built {env.num_envs} copies for task {position}, expected {E}"
                )
            self._envs[key] = env
        return key, env

    def _evict(self, keep: set) -> None:
        """Close the environments of neither this call (``keep``) nor the previous one."""
        self._recent.append(set(keep))
        keep = set().union(*self._recent)
        for key in [k for k in self._envs if k not in keep]:
            self._envs.pop(key).close()

    def close(self) -> None:
        self._recent.clear()
        for key in list(self._envs):
            self._envs.pop(key).close()

    def run(self, request: dict[str, Any], policies: Sequence[Any]) -> dict[str, Any]:
        """One part of a call; ``request`` as built by :meth:`DistributedSampler._requests`.

        Returns the part's buffers (rows of tasks ``[a, b)``): ``obs`` ``(T, n, obs_dim)``,
        ``actions``, ``log_probs``, ``rewards``, ``costs``, ``mask``, ``n = (b - a)·E``, plus
        ``last_step`` (the last step index the part's copies were alive at, in local-loop
        terms) and timings.
        """
        with _num_threads(1):
            return self._run(request, policies)

    def _run(self, req: dict[str, Any], unique: Sequence[Any]) -> dict[str, Any]:
        t_start = time.perf_counter()
        a, b, K = int(req["a"]), int(req["b"]), int(req["num_tasks"])
        tasks, ids = list(req["tasks"]), list(req["task_ids"])
        call_seed, deterministic = int(req["call_seed"]), bool(req["deterministic"])
        E = int(req.get("episodes_per_task", self.E))
        make_seed = int(req.get("make_seed", self.make_seed))
        T, p = self.horizon, self.num_costs
        fam = self.family
        obs_dim, act_dim = int(fam.obs_dim), int(fam.act_dim)
        N, r0, r1 = K * E, a * E, b * E
        n = r1 - r0
        plist = [unique[j] for j in req["policy_index"]]
        stacked, groups = Sampler._actors(plist, E)

        keys, envs = [], []
        for pos, task in zip(range(a, b), tasks):
            key, env = self._env(pos, task, E, make_seed)
            keys.append(key)
            envs.append(env)
        self._evict(set(keys))

        # Full-size buffers, as in the local sampler (see the module docstring).
        buffers = _buffers(T, N, n, obs_dim, act_dim, p)
        obs_buf, act_buf, logp_buf, rew_buf, cost_buf, mask_buf = buffers
        noise = _action_noise(T, N, E, act_dim, call_seed, range(a, b), deterministic)
        reset_seed = int_seed(call_seed, "reset")

        def reset() -> np.ndarray:
            return np.concatenate(
                [
                    np.asarray(env.reset(seed=int_seed(reset_seed, "concat", pos)))
                    for pos, env in zip(range(a, b), envs)
                ]
            )

        def step(actions: np.ndarray):
            outs = [env.step(actions[k * E : (k + 1) * E].copy()) for k, env in enumerate(envs)]
            return tuple(np.concatenate([np.asarray(o[j]) for o in outs]) for j in range(5))

        loop = run_episodes(
            reset,
            step,
            lambda t: forward(stacked, groups, obs_buf[t], noise[t], act_buf[t], logp_buf[t], K, E),
            buffers,
            slice(r0, r1),
            _PartCheck(ids, E, self.cost_names, offset=a),
        )
        last_step = loop.last_step
        L = last_step + 1  # steps after L are zeros (the driver fills finished copies' actions)
        return {
            "a": a,
            "b": b,
            "obs": obs_buf.numpy()[:L, r0:r1].copy(),
            "actions": act_buf.numpy()[:L, r0:r1].copy(),
            "log_probs": logp_buf.numpy()[:L, r0:r1].copy(),
            "rewards": rew_buf.numpy()[:L].copy(),
            "costs": cost_buf.numpy()[:L].copy(),
            "mask": mask_buf.numpy()[:L].copy(),
            "last_step": last_step,
            "policy_seconds": loop.policy_seconds,
            "env_seconds": loop.env_seconds,
            "worker_seconds": time.perf_counter() - t_start,
            "pid": self.pid,
        }


class _PartCheck(_SignalCheck):
    """The local sampler's signal check, reporting task positions of the whole call."""

    def __init__(self, task_ids, E, cost_names, offset: int):
        super().__init__(task_ids, E, cost_names)
        self.offset = int(offset)

    def __call__(self, values, alive, step, signal) -> None:
        try:
            super().__call__(values, alive, step, signal)
        except EnvironmentSignalError as err:
            local = err.task_index
            if self.offset:
                err.task_index = local + self.offset
                err.args = (
                    str(err).replace(
                        f"(task {local} of the call", f"(task {err.task_index} of the call"
                    ),
                )
            raise


# --- the driver side -------------------------------------------------------------------------
class DistributedSampler(Sampler):
    """Base of the process and Ray back-ends: the local sampler's seeding and validation, with
    the rollouts done by workers (see the module docstring). Subclasses implement
    :meth:`_start`, :meth:`_run_parts` and :meth:`_shutdown`.

    Attributes:
        workers: the number of workers.
        startup_seconds: wall time of starting the workers (and, for Ray, the cluster).
        restarts: workers replaced after dying.
        last_timings: as the local sampler's, plus ``transfer_seconds`` (driver wall time not
            spent in the slowest worker: serialisation and messages) and ``workers_used``.
    """

    backend = "distributed"

    def __init__(self, family, episodes_per_task: int, seed: int = 0, *, workers: int = 2):
        super().__init__(family, episodes_per_task, seed, env_cache_size=0, torch_threads=None)
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
            raise UserError(f"workers must be a positive integer, got {workers!r}")
        self.workers = int(workers)
        self.restarts = 0
        self.startup_seconds = 0.0
        self._closed = False

    # --- subclass hooks ---------------------------------------------------------------------
    def _live_workers(self) -> int:
        """How many workers the next call is split across (the Ray back-end runs with fewer
        after losing a node, and more again once replacements start)."""
        return self.workers

    def _run_parts(self, requests: list[dict[str, Any]], policies: bytes) -> list[Any]:
        """Run ``requests[w]`` on worker w; returns per part a result dict or a
        ``("error", exception, traceback_text)`` tuple. Handles worker deaths."""
        raise NotImplementedError

    def _shutdown(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Stop the workers (idempotent)."""
        if not self._closed:
            self._closed = True
            self._shutdown()

    def share(self, episodes_per_task: int, seed: int = 0) -> SharedSampler:
        """Another sampler (its own E, seed and call counter) on **these** workers: its batches
        equal those of a separate sampler made with the same arguments, without starting more
        workers (the meta-test's few-shot and evaluation samplers share one pool). Close it
        before or with this one; closing it leaves the workers running."""
        return SharedSampler(self, episodes_per_task, seed)

    def __del__(self):  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

    def _worker_died(self, worker: int, what: str, part: tuple[int, int], tasks) -> None:
        ids = [getattr(t, "task_id", "") or f"task{i}" for i, t in zip(range(*part), tasks)]
        warnings.warn(
            f"sampling worker {worker} {what} while running tasks {part[0]}..{part[1] - 1} "
            f"({', '.join(ids)}); replaced it and retrying those tasks once",
            RuntimeWarning,
            stacklevel=3,
        )

    # --- sampling ---------------------------------------------------------------------------
    def sample(
        self,
        tasks: Sequence[Any],
        policies: Any,
        *,
        deterministic: bool = False,
        seed: int | None = None,
    ) -> list[EpisodeBatch]:
        """As :meth:`Sampler.sample`, with the rollouts run by the workers (same batches).

        Raises:
            WorkerError: a worker died twice on the same tasks.
            EnvironmentSignalError, UserError: as the local sampler.
        """
        if self._closed:
            raise UserError("this sampler is closed; make a new one")
        t_start = time.perf_counter()
        tasks = list(tasks)
        K, E = len(tasks), self.episodes_per_task
        if K == 0:
            raise UserError("sample() needs at least one task")
        plist = self._policy_list(policies, K)
        call_seed = self._call_seed(seed)
        begin_call(plist, call_seed)  # before pickling: the workers' copies carry the call's draws
        unique, index = _dedupe(plist)
        payload = dumps(unique)
        ids = [getattr(t, "task_id", "") or f"task{i}" for i, t in enumerate(tasks)]
        requests = [
            {
                "a": a,
                "b": b,
                "num_tasks": K,
                "tasks": tasks[a:b],
                "task_ids": ids[a:b],
                "call_seed": call_seed,
                "deterministic": bool(deterministic),
                "policy_index": index,
                "episodes_per_task": E,
                "make_seed": int_seed(self.seed, "make_batch_env"),
            }
            for a, b in split_tasks(K, self._live_workers())
        ]
        results = self._run_parts(requests, payload)
        _raise_first_error(results)

        T = self.horizon
        last = max(r["last_step"] for r in results)
        tail = self._fill_tail(results, plist, call_seed, deterministic, last)
        batches: list[EpisodeBatch] = []
        for r in results:
            for i in range(r["a"], r["b"]):
                rows = slice((i - r["a"]) * E, (i - r["a"] + 1) * E)
                fields = {key: _padded(r[key], rows, T) for key in _FIELDS}
                if r["last_step"] < last:  # finished copies' actions, as the local loop's
                    steps = slice(r["last_step"] + 1, last + 1)
                    fields["actions"][steps] = tail[0][steps, i * E : (i + 1) * E]
                    fields["log_probs"][steps] = tail[1][steps, i * E : (i + 1) * E]
                batches.append(
                    EpisodeBatch(
                        **fields,
                        task_index=i,
                        task_id=ids[i],
                        gamma=self.gamma,
                        task=tasks[i],
                        actor_draws=actor_draws(plist, i, E),
                    )
                )
        total = time.perf_counter() - t_start
        agent_steps = float(sum(float(r["mask"].sum()) for r in results))
        slowest = max(r["worker_seconds"] for r in results)
        self.last_timings = {
            "sampling_seconds": total,
            "policy_seconds": max(r["policy_seconds"] for r in results),
            "env_seconds": max(r["env_seconds"] for r in results),
            "transfer_seconds": max(total - slowest, 0.0),
            "agent_steps": agent_steps,
            "agent_steps_per_second": agent_steps / total if total > 0 else float("inf"),
            "workers_used": float(len(results)),
        }
        return with_family_cost_bounds(batches, self.family)

    def _fill_tail(self, results, plist, call_seed: int, deterministic: bool, last: int):
        """Actions ``(T, K·E, act_dim)`` and log-probs ``(T, K·E)`` of finished copies for the
        steps after their part's last step, up to ``last`` (the slowest part's), or ``None``.

        The local loop runs until every copy of the call has finished, acting (masked out)
        for finished copies, whose observation rows stay zero; this recomputes those steps
        with the same full-size forward, for the parts that stopped earlier.
        """
        late = [r for r in results if r["last_step"] < last]
        if not late:
            return None
        K, E = len(plist), self.episodes_per_task
        T, N = self.horizon, K * E
        obs_dim, act_dim = int(self.family.obs_dim), int(self.family.act_dim)
        first = min(r["last_step"] for r in late) + 1
        blocks = [i for r in late for i in range(r["a"], r["b"])]
        with _num_threads(1), torch.no_grad():
            stacked, groups = Sampler._actors(plist, E)
            obs_buf, act_buf, logp_buf, *_ = _buffers(T, N, 0, obs_dim, act_dim, 0)
            noise = _action_noise(T, N, E, act_dim, call_seed, blocks, deterministic)
            for t in range(first, last + 1):
                forward(stacked, groups, obs_buf[t], noise[t], act_buf[t], logp_buf[t], K, E)
        return act_buf, logp_buf


class SharedSampler(DistributedSampler):
    """A sampler on the workers of another one (see :meth:`DistributedSampler.share`)."""

    def __init__(self, owner: DistributedSampler, episodes_per_task: int, seed: int = 0):
        super().__init__(owner.family, episodes_per_task, seed, workers=owner.workers)
        self.owner = owner
        self.backend = owner.backend

    def _check_owner(self) -> None:
        if self.owner._closed:
            raise UserError(
                "the sampler whose workers this one shares is closed; share a running one"
            )

    def _live_workers(self) -> int:
        self._check_owner()
        return self.owner._live_workers()

    def _run_parts(self, requests: list[dict[str, Any]], policies: bytes) -> list[Any]:
        self._check_owner()
        return self.owner._run_parts(requests, policies)

    def _shutdown(self) -> None:
        pass  # the workers are the owner's


_FIELDS = ("obs", "actions", "log_probs", "rewards", "costs", "mask")


def _padded(part: np.ndarray, rows: slice, T: int) -> torch.Tensor:
    """``part[:, rows]`` (``(L, E, ...)``, L ≤ T steps) as a new ``(T, E, ...)`` tensor, zeros
    after step L."""
    src = part[:, rows]  # may be read-only (Ray's zero-copy arrays): copied, never wrapped
    out = torch.zeros((T, *src.shape[1:]), dtype=_TORCH_DTYPES[src.dtype.str])
    out.numpy()[: src.shape[0]] = src
    return out


_TORCH_DTYPES = {
    np.dtype(np.float32).str: torch.float32,
    np.dtype(np.float64).str: torch.float64,
}


def _dedupe(plist: list[Any]) -> tuple[list[Any], list[int]]:
    """Distinct policies (by identity) and each task's index into them."""
    seen: dict[int, int] = {}
    unique: list[Any] = []
    index = []
    for pol in plist:
        if id(pol) not in seen:
            seen[id(pol)] = len(unique)
            unique.append(pol)
        index.append(seen[id(pol)])
    return unique, index


_SIGNAL_ORDER = {"observation": 3, "reward": 1, "cost": 2}


def _raise_first_error(results: list[Any]) -> None:
    """Re-raise a worker's exception: the earliest signal error in the local loop's order
    (step, then reward < cost < next observation, then task), else the first error."""
    errors = [r for r in results if isinstance(r, tuple) and r and r[0] == "error"]
    if not errors:
        return
    signals = [e[1] for e in errors if isinstance(e[1], EnvironmentSignalError)]
    if signals:

        def order(err):
            step = getattr(err, "step", 0)
            sig = 0 if step == 0 else _SIGNAL_ORDER.get(getattr(err, "signal", ""), 4)
            return (step, sig, getattr(err, "task_index", 0))

        raise min(signals, key=order)
    exc, text = errors[0][1], errors[0][2]
    if isinstance(exc, BaseException):
        if not isinstance(exc, (UserError, EnvironmentSignalError)) and text:
            if hasattr(exc, "add_note"):  # Python >= 3.11
                exc.add_note(f"in a sampling worker:\n{text}")
        raise exc
    raise RuntimeError(f"a sampling worker failed: {exc}\n{text}")
