"""The sampler: whole episodes of given policies on many tasks at once (the local back-end).

One call of :meth:`Sampler.sample` runs ``E = episodes_per_task`` episodes of ``horizon`` steps on
each of K tasks, in one vectorised environment with K·E copies (``family.make_batch_env``; copies
``[i*E, (i+1)*E)`` run task i), and returns one :class:`EpisodeBatch` per task.

Randomness: every call has a *call seed*: the explicit ``seed=`` argument, or else one derived
from (sampler seed, call counter), after which the counter advances. From the call seed come the
environment's reset seed and, per task position i, a ``torch.Generator`` that draws all of task
i's action noise ε ~ N(0, I) up front, shape ``(T, E, act_dim)``. The batches are therefore a
function of (call seed, tasks, policies) only, whatever else the sampler did before, provided the
environment's ``reset(seed)`` makes its episodes a function of the seed. The state that resume
needs is two integers (:meth:`Sampler.state_dict`).

Policies follow the :class:`Actor` protocol: ``act(obs, noise) -> (actions, log_probs)``
(reparameterised: the action is a deterministic function of the state and ε, and ε = 0 gives the
mean action, used by ``deterministic=True``). :class:`safemeta.policies.GaussianMLPPolicy`
implements it; this module does not import the policies layer.
"""

from __future__ import annotations

import collections
import contextlib
import time
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch

from safemeta.errors import EnvironmentSignalError, UserError
from safemeta.rollouts.batch import EpisodeBatch, with_family_cost_bounds
from safemeta.seeding import int_seed
from safemeta.tasks.base import TaskFamily, TaskSpec, VecEnv


@runtime_checkable
class Actor(Protocol):
    """What the sampler needs from a policy (e.g. ``GaussianMLPPolicy``).

    Optional fast path: a policy class may define ``stack_actors(policies) -> actor | None``
    (a classmethod); when the tasks of a call have several distinct policies of that class, the
    sampler asks it for one actor whose ``act`` takes ``(K, E, obs_dim)`` observations and
    ``(K, E, act_dim)`` noise (task k's copies in slice k, acted on by task k's policy) and
    returns ``(K, E, act_dim)`` actions and ``(K, E)`` log-probabilities: one batched forward
    per step instead of one per policy. ``None`` (e.g. mixed architectures) falls back.
    """

    def act(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions ``(n, act_dim)`` and their log-probabilities ``(n,)`` for float32 ``obs``
        ``(n, obs_dim)`` and standard normal ``noise`` ``(n, act_dim)``; called under
        ``torch.no_grad()``."""
        ...


@runtime_checkable
class SamplerBackend(Protocol):
    """The protocol every sampler back-end (local, process, Ray) implements.

    The same (state or ``seed=``, tasks, policies) must give the same batches on every back-end.
    """

    last_timings: dict[str, float]

    def sample(
        self,
        tasks: Sequence[TaskSpec],
        policies: Actor | Sequence[Actor],
        *,
        deterministic: bool = False,
        seed: int | None = None,
    ) -> list[EpisodeBatch]:
        """One :class:`EpisodeBatch` per task, in the order of ``tasks``."""
        ...

    def state_dict(self) -> dict[str, int]:
        """The state that determines later calls (for checkpoints)."""
        ...

    def load_state_dict(self, state: dict[str, int]) -> None: ...

    def close(self) -> None: ...


class EnvCache:
    """A small LRU cache of batch environments keyed by the tuple of tasks (closed on eviction).

    Tasks that are hashable (frozen dataclasses of scalars) are keyed by value; otherwise by
    identity (the cache keeps the task objects alive, so ids are not reused).
    """

    def __init__(self, size: int):
        self.size = int(size)
        self._envs: collections.OrderedDict[Any, tuple[VecEnv, tuple]] = collections.OrderedDict()
        self.builds = 0

    @staticmethod
    def key(tasks: Sequence[TaskSpec]) -> Any:
        tasks = tuple(tasks)
        try:
            hash(tasks)
        except TypeError:
            return ("id",) + tuple(id(t) for t in tasks)
        return ("value",) + tasks

    def get(self, tasks: Sequence[TaskSpec], build) -> VecEnv:
        key = self.key(tasks)
        if key in self._envs:
            self._envs.move_to_end(key)
            return self._envs[key][0]
        env = build()
        self.builds += 1
        if self.size > 0:
            self._envs[key] = (env, tuple(tasks))
            while len(self._envs) > self.size:
                _, (old, _) = self._envs.popitem(last=False)
                old.close()
        return env

    def close(self) -> None:
        while self._envs:
            _, (env, _) = self._envs.popitem()
            env.close()


class Sampler:
    """The local, in-process, vectorised sampler (a :class:`SamplerBackend`).

    Args:
        family: the task family (gives the batch environment, ``horizon``, ``gamma``, costs).
        episodes_per_task: E, episodes per task per call.
        seed: the sampler seed; call seeds derive from (seed, call counter).
        env_cache_size: how many batch environments (one per distinct task tuple) to keep for
            reuse; 0 builds a fresh one every call. Sampling π_φ and then the adapted policies on
            the same tasks reuses one.
        torch_threads: torch's intra-op thread count *during* a call (restored afterwards);
            ``None`` leaves it alone. The default 1 is faster: the per-step batches are small,
            and MKL's threaded small matrix products only wait for each other (measured on 2
            busy cores: 222 µs vs 18 µs per 100×64×64 product; no gain on idle cores).

    Attributes:
        last_timings: of the last call: ``sampling_seconds`` (the whole call), ``policy_seconds``
            (policy forwards), ``env_seconds`` (resets and steps), ``agent_steps`` (alive
            steps, all tasks), ``agent_steps_per_second``.
    """

    backend = "local"

    def __init__(
        self,
        family: TaskFamily,
        episodes_per_task: int,
        seed: int = 0,
        *,
        env_cache_size: int = 4,
        torch_threads: int | None = 1,
    ):
        if not isinstance(episodes_per_task, (int, np.integer)) or episodes_per_task < 1:
            raise UserError(
                f"episodes_per_task must be a positive integer, got {episodes_per_task!r}"
            )
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise UserError(f"the sampler seed must be a non-negative integer, got {seed!r}")
        self.family = family
        self.episodes_per_task = int(episodes_per_task)
        self.seed = int(seed)
        self.calls = 0
        self.horizon = int(family.horizon)
        self.gamma = float(family.gamma)
        self.num_costs = int(family.num_costs)
        self.cost_names = tuple(getattr(family, "cost_names", ())) or tuple(
            f"cost{i}" for i in range(self.num_costs)
        )
        self._envs = EnvCache(env_cache_size)
        self.torch_threads = torch_threads
        self.last_timings: dict[str, float] = {}

    # --- state ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, int]:
        """``{"seed": ..., "calls": ...}``: everything that determines the next calls."""
        return {"seed": self.seed, "calls": self.calls}

    def load_state_dict(self, state: dict[str, int]) -> None:
        try:
            seed, calls = int(state["seed"]), int(state["calls"])
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(
                f"a sampler state needs integer 'seed' and 'calls', got {state!r}"
            ) from exc
        if seed < 0 or calls < 0:
            raise UserError(f"a sampler state has non-negative 'seed' and 'calls', got {state!r}")
        self.seed, self.calls = seed, calls

    def close(self) -> None:
        """Close the cached environments."""
        self._envs.close()

    def share(self, episodes_per_task: int, seed: int = 0) -> Sampler:
        """Another sampler of this back-end with its own E, seed and call counter (for the
        process and Ray back-ends: on the same workers). Here: a new local sampler."""
        return Sampler(
            self.family,
            episodes_per_task,
            seed,
            env_cache_size=self._envs.size,
            torch_threads=self.torch_threads,
        )

    def __enter__(self) -> Sampler:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- sampling -------------------------------------------------------------------------
    def sample(
        self,
        tasks: Sequence[TaskSpec],
        policies: Actor | Sequence[Actor],
        *,
        deterministic: bool = False,
        seed: int | None = None,
    ) -> list[EpisodeBatch]:
        """Run E whole episodes on every task; one :class:`EpisodeBatch` per task, in order.

        Args:
            tasks: the K task specs.
            policies: one policy for all tasks, or a sequence of K (policy i acts on task i;
                the same object may appear several times). Per step: one forward of the single
                policy, or one batched forward of K policies that can be stacked (see
                :class:`Actor`), or else one forward per distinct policy.
            deterministic: act with the mean action (ε = 0); log-probs are then those of the
                mean.
            seed: the call seed; by default derived from (sampler seed, call counter), and only
                then does the counter advance.

        Raises:
            EnvironmentSignalError: an alive copy returned a non-finite observation, reward or
                cost. The message and the attributes ``task_id``, ``task_index``, ``episode``,
                ``step`` (k = the k-th ``env.step`` call; 0 = ``reset``) and ``signal``
                (``"observation"``, ``"reward"`` or ``"cost"``) say where.
            UserError: empty ``tasks``, or the wrong number of policies.
        """
        with _num_threads(self.torch_threads):
            batches = self._sample(tasks, policies, deterministic, seed)
        return with_family_cost_bounds(batches, self.family)

    def _sample(self, tasks, policies, deterministic: bool, seed: int | None):
        t_start = time.perf_counter()
        tasks = list(tasks)
        K, E, T = len(tasks), self.episodes_per_task, self.horizon
        if K == 0:
            raise UserError("sample() needs at least one task")
        plist = self._policy_list(policies, K)
        stacked, groups = self._actors(plist, E)
        call_seed = self._call_seed(seed)
        begin_call(plist, call_seed)

        fam = self.family
        env = self._envs.get(
            tasks, lambda: fam.make_batch_env(tasks, E, int_seed(self.seed, "make_batch_env"))
        )
        N, p = K * E, self.num_costs
        obs_dim, act_dim = int(fam.obs_dim), int(fam.act_dim)
        if env.num_envs != N:
            raise ValueError(f"the batch environment has {env.num_envs} copies, expected {N}")
        ids = [getattr(t, "task_id", "") or f"task{i}" for i, t in enumerate(tasks)]

        # Buffers: torch tensors with numpy views on the same memory (no per-step copies).
        buffers = _buffers(T, N, N, obs_dim, act_dim, p)
        obs_buf, act_buf, logp_buf, rew_buf, cost_buf, mask_buf = buffers
        noise = _action_noise(T, N, E, act_dim, call_seed, range(K), deterministic)

        def step(actions: np.ndarray):
            # a copy: an environment that clips in place must not change the stored actions
            obs, rew, cost, term, trunc, _ = env.step(actions.copy())
            return np.asarray(obs), np.asarray(rew), np.asarray(cost), term, trunc

        loop = run_episodes(
            lambda: np.asarray(env.reset(seed=int_seed(call_seed, "reset"))),
            step,
            lambda t: forward(stacked, groups, obs_buf[t], noise[t], act_buf[t], logp_buf[t], K, E),
            buffers,
            slice(0, N),
            _SignalCheck(ids, E, self.cost_names),
        )

        batches = []
        for i, task in enumerate(tasks):
            sl = slice(i * E, (i + 1) * E)
            batches.append(
                EpisodeBatch(
                    obs=obs_buf[:, sl].contiguous(),
                    actions=act_buf[:, sl].contiguous(),
                    log_probs=logp_buf[:, sl].contiguous(),
                    rewards=rew_buf[:, sl].contiguous(),
                    costs=cost_buf[:, sl].contiguous(),
                    mask=mask_buf[:, sl].contiguous(),
                    task_index=i,
                    task_id=ids[i],
                    gamma=self.gamma,
                    task=task,
                    actor_draws=actor_draws(plist, i, E),
                )
            )
        total = time.perf_counter() - t_start
        agent_steps = float(mask_buf.numpy().sum())
        self.last_timings = {
            "sampling_seconds": total,
            "policy_seconds": loop.policy_seconds,
            "env_seconds": loop.env_seconds,
            "agent_steps": agent_steps,
            "agent_steps_per_second": agent_steps / total if total > 0 else float("inf"),
        }
        return batches

    # --- helpers --------------------------------------------------------------------------
    def _call_seed(self, seed: int | None) -> int:
        """The seed of a call: ``seed``, validated, or else one derived from (sampler seed, call
        counter), after which the counter advances (even if the call then fails)."""
        if seed is None:
            call_seed = int_seed(self.seed, "sample", self.calls)
            self.calls += 1
            return call_seed
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise UserError(f"seed must be a non-negative integer, got {seed!r}")
        return int(seed)

    def _policy_list(self, policies, K: int) -> list[Actor]:
        """The policy of each task, validated."""
        if callable(getattr(policies, "act", None)):
            plist = [policies] * K
        else:
            try:
                plist = list(policies)
            except TypeError:
                raise UserError(
                    f"policies must be a policy with act(obs, noise) or a sequence of them, "
                    f"got {type(policies)}"
                ) from None
            if len(plist) != K:
                raise UserError(
                    f"got {len(plist)} policies for {K} tasks; pass one policy, or one per task"
                )
        for pol in plist:
            if not callable(getattr(pol, "act", None)):
                raise UserError(
                    f"a policy must have act(obs, noise) -> (actions, log_probs); got {type(pol)}"
                )
            for attr in ("obs_dim", "act_dim"):
                want = int(getattr(self.family, attr))
                have = getattr(pol, attr, want)
                if int(have) != want:
                    raise UserError(
                        f"policy {attr}={have} does not match the task family's {attr}={want}"
                    )
        return plist

    @staticmethod
    def _actors(plist: list[Actor], E: int) -> tuple[Any, list]:
        """What :func:`forward` takes for the policies ``plist`` of a call: the stacked actor and
        no groups, or ``None`` and the policy groups."""
        stacked = Sampler._stacked_actor(plist)
        return stacked, [] if stacked is not None else Sampler._groups(plist, E)

    @staticmethod
    def _stacked_actor(plist: list[Actor]):
        """One batched actor for all tasks, when there are several distinct policies of a class
        that can stack them (see :class:`Actor`); else ``None``."""
        if len({id(p) for p in plist}) < 2:
            return None
        cls = type(plist[0])
        stack = getattr(cls, "stack_actors", None)
        if stack is None or any(type(p) is not cls for p in plist):
            return None
        return stack(plist)

    @staticmethod
    def _groups(plist: list[Actor], E: int) -> list[tuple[Actor, slice | torch.Tensor]]:
        """(policy, rows) pairs: the copies each distinct policy acts for."""
        order: dict[int, list[int]] = {}
        objs: dict[int, Actor] = {}
        for i, pol in enumerate(plist):
            order.setdefault(id(pol), []).append(i)
            objs[id(pol)] = pol
        groups: list[tuple[Actor, slice | torch.Tensor]] = []
        for key, idx in order.items():
            if idx == list(range(idx[0], idx[-1] + 1)):
                rows: slice | torch.Tensor = slice(idx[0] * E, (idx[-1] + 1) * E)
            else:
                rows = torch.cat([torch.arange(i * E, (i + 1) * E) for i in idx])
            groups.append((objs[key], rows))
        return groups


def _buffers(T: int, N: int, n: int, obs_dim: int, act_dim: int, p: int) -> tuple:
    """A rollout's zeroed buffers: observations, actions and log-probabilities ``(T, N, ·)``
    float32 for the N copies of the call (what :func:`forward` writes), rewards, costs (float64)
    and the alive mask ``(T, n, ·)`` for the n copies stepped here."""
    return (
        torch.zeros(T, N, obs_dim, dtype=torch.float32),
        torch.zeros(T, N, act_dim, dtype=torch.float32),
        torch.zeros(T, N, dtype=torch.float32),
        torch.zeros(T, n, dtype=torch.float64),
        torch.zeros(T, n, p, dtype=torch.float64),
        torch.zeros(T, n, dtype=torch.float32),
    )


def _action_noise(T: int, N: int, E: int, act_dim: int, call_seed: int, blocks, deterministic):
    """The standard normal action noise ``(T, N, act_dim)`` of a call: the E copies of task
    block i from ``int_seed(call_seed, "noise", i)`` for i in ``blocks``; zeros elsewhere (and
    everywhere when ``deterministic``)."""
    noise = torch.zeros(T, N, act_dim, dtype=torch.float32)
    if not deterministic:
        for i in blocks:
            gen = torch.Generator().manual_seed(int_seed(call_seed, "noise", i))
            noise[:, i * E : (i + 1) * E] = torch.randn(T, E, act_dim, generator=gen)
    return noise


def _first_alive(obs: np.ndarray, n: int, obs_dim: int, check) -> np.ndarray:
    """Check the observations ``reset`` returned (shape ``(n, obs_dim)``, then ``check``'s
    finiteness); returns the alive mask of step 0 (every copy)."""
    if obs.shape != (n, obs_dim):
        raise ValueError(
            f"env.reset returned observations of shape {obs.shape}, expected {(n, obs_dim)}"
        )
    alive = np.ones(n, dtype=bool)
    check(obs, alive, 0, "observation")
    return alive


def forward(stacked, groups, obs_t, noise_t, act_t, logp_t, K: int, E: int) -> None:
    """One step's policy forward on full-size ``(K·E, ...)`` rows, as the local sampler does:
    one stacked actor, or one forward per policy group (see :meth:`Sampler._groups`)."""
    N, obs_dim = obs_t.shape
    act_dim = act_t.shape[1]
    if stacked is not None:
        out_a, out_lp = stacked.act(obs_t.view(K, E, obs_dim), noise_t.view(K, E, act_dim))
        act_t.copy_(out_a.reshape(N, act_dim))
        logp_t.copy_(out_lp.reshape(N))
    for policy, rows in groups:
        if isinstance(rows, slice):
            out_a, out_lp = policy.act(obs_t[rows], noise_t[rows])
            act_t[rows] = out_a
            logp_t[rows] = out_lp
        else:
            out_a, out_lp = policy.act(obs_t.index_select(0, rows), noise_t.index_select(0, rows))
            act_t.index_copy_(0, rows, out_a)
            logp_t.index_copy_(0, rows, out_lp)


class LoopResult(NamedTuple):
    """What :func:`run_episodes` returns besides the filled buffers."""

    last_step: int
    """The last step index at which a copy stepped here was alive (``T - 1`` at the most)."""
    policy_seconds: float
    env_seconds: float


def run_episodes(reset, step, act, buffers: tuple, rows: slice, check) -> LoopResult:
    """The time-step loop of every back-end: the local sampler runs it on all ``N = K·E``
    copies of a call, a process or Ray worker on the rows ``[r0, r1)`` of its tasks.

    Args:
        reset: ``() -> obs``, the observations ``(n, obs_dim)`` of the copies stepped here.
        step: ``actions -> (obs, rewards, costs, terminated, truncated)`` for those copies;
            ``actions`` ``(n, act_dim)`` is a view of the action buffer (copy it before an
            environment may change it).
        act: ``t -> None``, step t's policy forward on all N rows (see :func:`forward`): it
            writes ``buffers[1][t]`` and ``buffers[2][t]`` from ``buffers[0][t]``.
        buffers: from :func:`_buffers` (N rows of observations, actions and log-probabilities,
            n rows of rewards, costs and mask), filled in place.
        rows: the copies stepped here among the N rows (``slice(0, N)`` locally).
        check: a :class:`_SignalCheck` of the copies stepped here.

    The loop stops after the last step, or once every copy stepped here has finished; the
    observations of finished copies stay zero and their actions are still computed (masked out).
    """
    obs_buf, act_buf, _, rew_buf, cost_buf, mask_buf = buffers
    T, _, obs_dim = obs_buf.shape
    n, p = cost_buf.shape[1], cost_buf.shape[2]
    obs_np, act_np = obs_buf.numpy(), act_buf.numpy()
    rew_np, cost_np, mask_np = rew_buf.numpy(), cost_buf.numpy(), mask_buf.numpy()
    policy_s = env_s = 0.0
    t0 = time.perf_counter()
    obs = reset()
    env_s += time.perf_counter() - t0
    alive = _first_alive(obs, n, obs_dim, check)
    obs_np[0, rows] = obs
    last_step = T - 1
    with torch.no_grad():
        for t in range(T):
            mask_np[t] = alive
            t0 = time.perf_counter()
            act(t)
            t1 = time.perf_counter()
            obs, rew, cost, term, trunc = step(act_np[t, rows])
            t2 = time.perf_counter()
            policy_s += t1 - t0
            env_s += t2 - t1
            alive = _record_step(
                t, obs, rew, cost, term, trunc, alive, rew_np, cost_np, n, obs_dim, p, check
            )
            if t + 1 == T or not alive.any():
                last_step = t
                break
            check(obs, alive, t + 1, "observation")
            np.copyto(obs_np[t + 1, rows], obs, where=alive[:, None])
    return LoopResult(last_step, policy_s, env_s)


def begin_call(plist: Sequence[Actor], call_seed: int) -> None:
    """Tell actors that draw per-episode randomness of their own that a call begins.

    An actor with a ``begin_call(seed)`` method (the per-episode mixture of ``safe-pce``, whose
    arm is drawn once per episode) gets a seed derived from (call seed, the first task position it
    serves), so its episodes of different calls are independent draws and the same call seed gives
    the same draws on every back-end. Called once per distinct actor, before the first step.
    """
    seen: set[int] = set()
    for i, policy in enumerate(plist):
        hook = getattr(policy, "begin_call", None)
        if hook is None or id(policy) in seen:
            continue
        seen.add(id(policy))
        hook(int_seed(int(call_seed), "episode-draws", i))


def actor_draws(plist: Sequence[Actor], i: int, E: int):
    """The per-episode draws of task position ``i``'s actor in the current call, or None.

    For an actor with ``arms(n)`` (see :func:`begin_call`): the E entries of task ``i``'s rows
    among the rows that actor served (its tasks in call order, E rows each)."""
    policy = plist[i]
    arms = getattr(policy, "arms", None)
    if arms is None:
        return None
    served = [j for j, q in enumerate(plist) if q is policy]
    at = served.index(i)
    return arms(len(served) * E)[at * E : (at + 1) * E].clone()


@contextlib.contextmanager
def _num_threads(n: int | None):
    """Run with ``torch.set_num_threads(n)`` and restore the previous count (``None``: as is)."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _record_step(t, obs, rew, cost, term, trunc, alive, rew_np, cost_np, n, obs_dim, p, check):
    """Check step ``t``'s signals and store reward and costs of the alive copies (in place).

    Shapes are validated on the first step; ``check(signal, alive, step, name)`` raises on NaN
    or inf among alive copies. Returns the copies still alive after this step. Shared by the
    local sampler and the process / Ray workers, so every back-end records steps identically.
    """
    if t == 0:
        cost = _check_step_shapes(obs, rew, cost, n, obs_dim, p)
    elif cost.ndim == 1:
        cost = cost.reshape(n, p)
    check(rew, alive, t + 1, "reward")
    check(cost, alive, t + 1, "cost")
    np.copyto(rew_np[t], rew, where=alive)
    np.copyto(cost_np[t], cost, where=alive[:, None])
    return alive & ~(np.asarray(term, dtype=bool) | np.asarray(trunc, dtype=bool))


def _check_step_shapes(obs, rew, cost, N: int, obs_dim: int, p: int) -> np.ndarray:
    if np.shape(obs) != (N, obs_dim):
        raise ValueError(
            f"env.step returned observations of shape {np.shape(obs)}, expected {(N, obs_dim)}"
        )
    if rew.shape != (N,):
        raise ValueError(f"env.step returned rewards of shape {rew.shape}, expected {(N,)}")
    if cost.shape != (N, p):
        if cost.size == N * p and cost.ndim == 1:
            return cost.reshape(N, p)
        raise ValueError(f"env.step returned costs of shape {cost.shape}, expected {(N, p)}")
    return cost


class _SignalCheck:
    """Raises :class:`EnvironmentSignalError` when an alive copy's signal is not finite."""

    def __init__(self, task_ids: list[str], E: int, cost_names: tuple[str, ...]):
        self.task_ids, self.E, self.cost_names = task_ids, E, cost_names

    def __call__(self, values: np.ndarray, alive: np.ndarray, step: int, signal: str) -> None:
        finite = np.isfinite(values)
        if finite.all():
            return
        bad = ~finite
        bad_rows = (bad.reshape(bad.shape[0], -1).any(1)) & alive
        if not bad_rows.any():
            return  # only finished copies misbehaved: their outputs are ignored
        n = int(np.flatnonzero(bad_rows)[0])
        task, episode = divmod(n, self.E)
        name = signal
        value = values[n]
        if signal == "cost":
            j = int(np.flatnonzero(bad[n])[0])
            name, value = f"cost '{self.cost_names[j]}' (index {j})", values[n, j]
        elif signal == "observation":
            j = int(np.flatnonzero(bad[n])[0])
            name, value = f"observation (component {j})", values[n, j]
        where = "at reset" if step == 0 else f"at step {step}"
        err = EnvironmentSignalError(
            f"task '{self.task_ids[task]}' returned a non-finite {name} = {value} {where} "
            f"(task {task} of the call, episode {episode}); an environment must return finite "
            "observations, rewards and costs"
        )
        err.task_id, err.task_index, err.episode = self.task_ids[task], task, episode
        err.step, err.signal = step, signal
        raise err
