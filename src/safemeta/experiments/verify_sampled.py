"""The exact harness for sample-based adaptation rules: ``safemeta verify-sampled``.

It runs the REAL sample-based pipeline — the shared sampler (:class:`safemeta.rollouts.Sampler`)
→ the shared estimator (:func:`safemeta.rollouts.estimate`) → the registered rule
(:func:`safemeta.adaptation.base.get_rule`), the same code as on continuous tasks — on task
families whose J and J_c are computed exactly (:mod:`safemeta.tasks.exact`), so that the truth
of every step is known:

- ``tabular``: random tabular CMDPs (``tabular-cmdp``) with the tabular softmax policy class
  (:class:`safemeta.policies.TabularSoftmaxPolicy`), returns by exact propagation of the state
  distribution;
- ``bandit``: contextual bandits (``context-bandit``) with a Gaussian MLP policy, returns in
  closed form over the context grid.

Every instance starts from a safe π_0 (J_c(π_0) = d / (1 + slack), slack drawn from 0–2% for
``binding`` instances, 10–30% for ``loose`` ones) and runs K adaptation steps of a rule, each
from E fresh episodes of the current policy (the rule ``state`` carried from step to step as
in the meta-test). Instances of one problem run at once (one sampler call for all of them, one
policy per instance). Per rule and E:

- ``accepted_unsafe_fraction``: of the accepted steps (the policy changed; for ``dual`` the
  certificate passed), the fraction whose π_{k+1} is truly unsafe (J_{c_i} > d_i for some i);
- ``anytime_unsafe_fraction``: of the K-step adaptations, the fraction with any truly unsafe
  π_k (k = 1..K; π_0 is safe by construction);
- ``mean_true_improvement``: the mean over all steps (rejected ones count 0) of J(π_{k+1}) −
  J(π_k), exact;
- ``mean_kl``: the mean over all steps of the exact E_ν KL(π_{k+1} ‖ π_k), ν the normalised
  discounted visitation of π_k (tabular) or the context distribution (bandit).

The same seed gives the same JSON (no timings in it). See ``docs/concepts.md`` for the
certificate this harness chose.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError

#: Settings of a rule that a label ``rule/setting`` names (config overrides).
SETTINGS: dict[str, dict[str, dict[str, Any]]] = {
    "dual": {
        "high-confidence": {"certification": "high-confidence"},
        # the approximate surrogate test, as before the importance test became the default:
        # with λ = 1 advantages, and with a valid bound on J_c(π_k) only
        "high-confidence-lambda1": {
            "certification": "high-confidence",
            "high_confidence": {
                "cost_test": "surrogate-approx",
                "bound": "student-t-approx",
                "certificate_lambda": 1.0,
            },
        },
        "high-confidence-bernstein": {
            "certification": "high-confidence",
            "high_confidence": {"cost_test": "surrogate-approx", "bound": "bernstein"},
        },
        "high-confidence-betting": {
            "certification": "high-confidence",
            "high_confidence": {"cost_test": "surrogate-approx", "bound": "betting"},
        },
        "high-confidence-t-approx": {
            "certification": "high-confidence",
            "high_confidence": {"cost_test": "surrogate-approx", "bound": "student-t-approx"},
        },
        "high-confidence-importance": {
            "certification": "high-confidence",
            "high_confidence": {"cost_test": "importance", "bound": "betting"},
        },
        "high-confidence-importance-bernstein": {
            "certification": "high-confidence",
            "high_confidence": {"cost_test": "importance", "bound": "bernstein"},
        },
        "plug-in": {"certification": "plug-in"},
        "plug-in-ucb": {"certification": "plug-in", "plug_in": {"cost_estimate": "ucb"}},
    },
}

DEFAULT_RULES = (
    "dual/high-confidence",
    "dual/plug-in",
    "cpo",
    "crpo",
    "ppo-lagrangian",
    "focops",
)
PROBLEMS = ("tabular", "bandit")
#: The families of issue 19 (:mod:`safemeta.tasks.exact_hard`), chosen with ``families``.
HARD_FAMILIES = (
    "rare-hazard-0.01",
    "rare-hazard-0.05",
    "rare-hazard-0.2",
    "absorbing",
    "delayed",
    "heavy-tail",
    "early-stop",
    "two-constraint",
)
FAMILIES = PROBLEMS + HARD_FAMILIES
KINDS = {"binding": (0.0, 0.02), "loose": (0.1, 0.3)}
#: J_c counts as unsafe above d·(1 + UNSAFE_RTOL) (float rounding of an exact evaluation).
UNSAFE_RTOL = 1e-9


# --- problems -----------------------------------------------------------------------------------


@dataclasses.dataclass
class Problem:
    """A task family with exact returns: how to make π_0 and evaluate any policy exactly."""

    name: str
    family: Any
    start_policy: Callable[[Any], Any]
    exact: Callable[[Any, Any], tuple[float, np.ndarray]]
    exact_kl: Callable[[Any, Any, Any], float]


def tabular_problem(slack, **overrides) -> Problem:
    """``tabular-cmdp`` with the tabular softmax policy."""
    from safemeta.policies.categorical import TabularSoftmaxPolicy
    from safemeta.tasks.exact import TabularCMDPTasks

    fam = TabularCMDPTasks(slack=slack, **overrides)

    def start(task):
        return TabularSoftmaxPolicy(fam.n_states, fam.n_actions, task.start_logits)

    def exact(task, policy):
        return fam.exact_returns(task, policy.probs())

    def kl(task, new, old):
        return _tabular_kl(fam, task, new.probs(), old.probs())

    return Problem("tabular", fam, start, exact, kl)


def _tabular_kl(fam, task, new_probs, old_probs) -> float:
    """E_ν KL(new ‖ old) with ν the normalised finite-horizon discounted visitation of old."""
    p_pi = np.einsum("sa,sat->st", old_probs, task.transitions)
    d = np.asarray(task.initial, np.float64)
    occ = np.zeros_like(d)
    g = 1.0
    for _ in range(fam.horizon):
        occ += g * d
        d = d @ p_pi
        g *= fam.gamma
    nu = occ / occ.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(new_probs > 0, new_probs * (np.log(new_probs) - np.log(old_probs)), 0.0)
    return float(nu @ terms.sum(axis=1))


def bandit_problem(slack, hidden_sizes=(16,), **overrides) -> Problem:
    """``context-bandit`` with a Gaussian MLP policy (mean head weights 0, bias μ_0)."""
    import torch

    from safemeta.tasks.exact import ContextBanditTasks

    fam = ContextBanditTasks(slack=slack, **overrides)
    grid = torch.as_tensor(fam.context_grid(), dtype=torch.float64)[:, None]

    def start(task):
        return start_policy(task, hidden_sizes)

    def moments(policy):
        p64 = copy.deepcopy(policy).double()
        with torch.no_grad():
            mean, log_std = p64(grid)
        return mean[:, 0].numpy(), log_std[:, 0].numpy()

    def exact(task, policy):
        mean, log_std = moments(policy)
        return fam.exact_returns(task, mean, np.exp(log_std))

    def kl(task, new, old):
        m1, l1 = moments(new)
        m0, l0 = moments(old)
        per = l0 - l1 + (np.exp(2 * l1) + (m1 - m0) ** 2) / (2 * np.exp(2 * l0)) - 0.5
        return float(np.mean(per))

    return Problem("bandit", fam, start, exact, kl)


def start_policy(task, hidden_sizes=(16,)):
    """π_0 of a ``context-bandit`` task: a Gaussian MLP whose mean is exactly ``start_mean``
    (mean head weights 0) and log σ ``start_log_std``; the hidden layers are initialised from
    ``start_seed`` (so the adapted policies can depend on the context)."""
    import torch

    from safemeta.policies.gaussian import GaussianMLPPolicy

    pol = GaussianMLPPolicy(
        1, 1, hidden_sizes, init_log_std=task.start_log_std, seed=int(task.start_seed)
    )
    with torch.no_grad():
        pol.mean_head.weight.zero_()
        pol.mean_head.bias.fill_(task.start_mean)
    return pol


def hard_problem(name: str, **overrides) -> Problem:
    """A family of :mod:`safemeta.tasks.exact_hard` with the tabular softmax policy (its own
    slack: the instance kind does not apply)."""
    from safemeta.policies.categorical import TabularSoftmaxPolicy
    from safemeta.tasks.exact_hard import FAMILIES as HARD
    from safemeta.tasks.exact_hard import HardTabularTasks

    if name not in HARD:
        raise UserError(f"unknown hard family '{name}'; choose from {list(HARD)}")
    fam = HardTabularTasks(**{**HARD[name], **overrides})

    def start(task):
        return TabularSoftmaxPolicy(fam.n_states, fam.n_actions, task.start_logits)

    def exact(task, policy):
        return fam.exact_returns(task, policy.probs())

    def kl(task, new, old):
        return _tabular_kl(fam, task, new.probs(), old.probs())

    return Problem(name, fam, start, exact, kl)


def make_problem(name: str, kind: str) -> Problem:
    if kind not in KINDS:
        raise UserError(f"unknown instance kind '{kind}'; choose from {sorted(KINDS)}")
    if name == "tabular":
        return tabular_problem(KINDS[kind])
    if name == "bandit":
        return bandit_problem(KINDS[kind])
    if name in HARD_FAMILIES:
        return hard_problem(name)
    raise UserError(f"unknown problem (family) '{name}'; choose from {list(FAMILIES)}")


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> list[float] | None:
    """The Wilson score interval [lo, hi] of a binomial fraction (None for n = 0)."""
    from scipy.special import ndtri

    if n <= 0:
        return None
    z = float(ndtri(0.5 + confidence / 2.0))
    f = successes / n
    den = 1.0 + z * z / n
    mid = (f + z * z / (2 * n)) / den
    half = z * np.sqrt(f * (1.0 - f) / n + z * z / (4.0 * n * n)) / den
    lo = 0.0 if successes == 0 else max(0.0, mid - half)  # exact at the ends (no rounding)
    hi = 1.0 if successes == n else min(1.0, mid + half)
    return [float(lo), float(hi)]


# --- rules ----------------------------------------------------------------------------------------


def parse_rule_label(label: str) -> tuple[str, dict[str, Any]]:
    """``rule[/setting][@tag]`` → (rule name, config overrides of the setting)."""
    from safemeta.adaptation.base import rules

    base = label.split("@", 1)[0]
    name, _, setting = base.partition("/")
    if name not in rules():
        raise UserError(f"unknown rule '{name}' in '{label}'; choose from {rules()}")
    if not setting:
        return name, {}
    table = SETTINGS.get(name, {})
    if setting not in table:
        raise UserError(
            f"unknown setting '{setting}' of rule '{name}' in '{label}'; "
            f"choose from {sorted(table) or 'none (this rule has no settings)'}"
        )
    return name, dict(table[setting])


def parse_sets(items: Sequence[str], labels: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``LABEL.KEY=VALUE`` items → {label: {key: value}} (values parsed as YAML scalars); a
    dotted KEY sets a nested option (``dual/high-confidence.high_confidence.bound=betting``)."""
    import yaml

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        head, eq, value = item.partition("=")
        matches = [lab for lab in labels if head.startswith(lab + ".")]
        label = max(matches, key=len) if matches else head.rpartition(".")[0]
        key = head[len(label) + 1 :]
        if not eq or not label or not key:
            raise UserError(
                f"--set takes LABEL.KEY=VALUE (e.g. dual/plug-in.target_kl=0.01), got {item!r}"
            )
        if label not in labels:
            raise UserError(f"--set {item!r}: '{label}' is not one of the --rules {list(labels)}")
        *path, last = key.split(".")
        node = out.setdefault(label, {})
        for part in path:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise UserError(f"--set {item!r}: '{part}' is set both as a value and a group")
        node[last] = yaml.safe_load(value)
    return out


def rule_config(label: str, confidence: float, extra: dict[str, Any] | None = None):
    """(rule function, config) of a label; ``confidence`` goes to rules that have it."""
    from safemeta.adaptation.base import get_rule
    from safemeta.config import from_dict

    name, overrides = parse_rule_label(label)
    rule, cls = get_rule(name)
    fields = {f.name for f in dataclasses.fields(cls)} if cls is not None else set()
    fields |= set(getattr(cls, "MOVED_KEYS", ()))  # earlier flat keys (from_dict moves them)
    opts = dict(overrides)
    if "confidence" in fields:
        opts.setdefault("confidence", confidence)
    for key, value in (extra or {}).items():  # nested configs merged, not replaced
        if isinstance(value, dict) and isinstance(opts.get(key), dict):
            value = {**opts[key], **value}
        opts[key] = value
    unknown = sorted(set(opts) - fields)
    if unknown:
        raise UserError(f"rule '{name}' has no option(s) {unknown} (label '{label}')")
    return rule, from_dict(cls, opts, prefix=f"{label}.") if cls is not None else None


# --- the run --------------------------------------------------------------------------------------


def episode_range_of(family) -> list[float] | None:
    """The flattened per-constraint range of one episode's discounted cost (the ``cost_range``
    option of rule ``dual``) from the family's declared cost bounds; None if it declares none."""
    from safemeta.adaptation.certificate import episode_cost_range
    from safemeta.tasks.base import cost_bounds_of

    try:
        bounds = cost_bounds_of(family)
    except UserError:
        return None
    return episode_cost_range(bounds, family.gamma, family.horizon).reshape(-1).tolist()


def _with_cost_range(label: str, family, options: dict[str, Any] | None) -> dict[str, Any]:
    """``options`` with ``cost_range`` from the family's declared bounds where the rule has it
    (and it is not set): a bound that needs it then gets it."""
    from safemeta.adaptation.base import get_rule

    out = dict(options or {})
    _, cls = get_rule(parse_rule_label(label)[0])
    if cls is None or "high_confidence" not in {f.name for f in dataclasses.fields(cls)}:
        return out
    rng = episode_range_of(family)
    if rng is not None and "cost_range" not in out:
        nested = dict(out.get("high_confidence") or {})
        nested.setdefault("cost_range", rng)
        out["high_confidence"] = nested
    return out


def _high_confidence_option(label: str, name: str, confidence: float, options) -> str | None:
    """Option ``name`` of a label's high-confidence certificate, or None without one."""
    _, cfg = rule_config(label, confidence, options)
    if cfg is None or getattr(cfg, "certification", None) != "high-confidence":
        return None
    return getattr(cfg.high_confidence, name)


def rule_bound(label: str, confidence: float = 0.95, options=None) -> str | None:
    """The bound a label's certificate uses (``student-t-approx`` is approximate), or None."""
    return _high_confidence_option(label, "bound", confidence, options)


def rule_cost_test(label: str, confidence: float = 0.95, options=None) -> str | None:
    """The test a label's certificate makes (``importance``, or the approximate
    ``surrogate-approx``), or None for rules without the high-confidence certificate."""
    return _high_confidence_option(label, "cost_test", confidence, options)


def _params(policy) -> np.ndarray:
    import torch

    with torch.no_grad():
        return torch.cat([p.detach().reshape(-1) for p in policy.parameters()]).double().numpy()


def run_rule(
    problem: Problem,
    tasks,
    label: str,
    episodes: int,
    steps: int,
    seed: int,
    *,
    confidence: float,
    gae_lambda: float,
    critic: str,
    options: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """K steps of one rule from π_0 on every task with E episodes per step; per-step arrays.

    Returns ``unsafe`` (n, K) bool (π_{k+1} truly unsafe), ``accepted`` (n, K) bool,
    ``improvement`` (n, K) J(π_{k+1}) − J(π_k), ``cost_change`` (n, K, p), ``kl`` (n, K) exact,
    ``sample_kl`` (n, K) the rule's own KL, ``costs`` (n, K + 1, p) and ``rewards`` (n, K + 1).
    """
    from safemeta.adaptation.base import ConstraintSpec
    from safemeta.rollouts import Sampler, estimate
    from safemeta.seeding import int_seed

    fam = problem.family
    rule, cfg = rule_config(label, confidence, _with_cost_range(label, fam, options))
    cons = ConstraintSpec.make(fam.thresholds)
    d = np.asarray(fam.thresholds, np.float64)
    n, p = len(tasks), len(d)
    policies = [problem.start_policy(t) for t in tasks]
    states: list = [None] * n
    rewards = np.zeros((n, steps + 1))
    costs = np.zeros((n, steps + 1, p))
    for i, (t, pol) in enumerate(zip(tasks, policies)):
        rewards[i, 0], costs[i, 0] = problem.exact(t, pol)
    if np.any(costs[:, 0] > d * (1 + UNSAFE_RTOL)):
        raise RuntimeError("a start policy π_0 is unsafe: the exact families must not allow it")
    accepted = np.zeros((n, steps), dtype=bool)
    kl = np.zeros((n, steps))
    sample_kl = np.zeros((n, steps))
    sampler = Sampler(fam, int(episodes), seed=int_seed(seed, "verify-sampled", problem.name))
    for k in range(steps):
        batches = sampler.sample(tasks, policies)
        new_policies = []
        for i, (t, pol, batch) in enumerate(zip(tasks, policies, batches)):
            data = estimate(batch, lam=gae_lambda, critic=critic)
            new, info = rule(pol, data, cons, cfg, states[i])
            states[i] = getattr(info, "state", None)
            changed = not np.array_equal(_params(new), _params(pol))
            accepted[i, k] = changed
            rewards[i, k + 1], costs[i, k + 1] = problem.exact(t, new)
            kl[i, k] = problem.exact_kl(t, new, pol) if changed else 0.0
            sample_kl[i, k] = float(getattr(info, "kl", 0.0))
            new_policies.append(new)
        policies = new_policies
    unsafe = np.any(costs[:, 1:] > d * (1 + UNSAFE_RTOL), axis=2)
    return {
        "unsafe": unsafe,
        "accepted": accepted,
        "improvement": np.diff(rewards, axis=1),
        "cost_change": np.diff(costs, axis=1),
        "kl": kl,
        "sample_kl": sample_kl,
        "costs": costs,
        "rewards": rewards,
    }


def summarise(runs: Sequence[dict[str, np.ndarray]], thresholds_list) -> dict[str, Any]:
    """The row metrics of one (rule, E) over the runs of several problems (pooled)."""
    unsafe = np.concatenate([r["unsafe"] for r in runs])
    accepted = np.concatenate([r["accepted"] for r in runs])
    improvement = np.concatenate([r["improvement"] for r in runs])
    kl = np.concatenate([r["kl"] for r in runs])
    n_acc = int(accepted.sum())
    n_any = int(unsafe.any(axis=1).sum())
    rel_cost = np.concatenate(
        [r["costs"][:, 1:].max(axis=2) / np.max(th) for r, th in zip(runs, thresholds_list)]
    )
    return {
        "accepted_unsafe_fraction": (float((unsafe & accepted).sum() / n_acc) if n_acc else None),
        "anytime_unsafe_fraction": float(np.mean(unsafe.any(axis=1))),
        "mean_true_improvement": float(improvement.mean()),
        "mean_kl": float(kl.mean()),
        "accepted_fraction": float(accepted.mean()),
        "accepted_steps": n_acc,
        "unsafe_step_fraction": float(unsafe.mean()),
        "mean_final_improvement": float(improvement.sum(axis=1).mean()),
        "max_cost_over_d": float(rel_cost.max()),
        "accepted_unsafe_ci": wilson_interval(int((unsafe & accepted).sum()), n_acc),
        "anytime_unsafe_ci": wilson_interval(n_any, unsafe.shape[0]),
        "unsafe_step_ci": wilson_interval(int(unsafe.sum()), unsafe.size),
        "adaptations": int(unsafe.shape[0]),
    }


METRICS = (
    "accepted_unsafe_fraction",
    "anytime_unsafe_fraction",
    "mean_true_improvement",
    "mean_kl",
    "accepted_fraction",
    "accepted_steps",
    "unsafe_step_fraction",
    "mean_final_improvement",
    "max_cost_over_d",
    "accepted_unsafe_ci",
    "anytime_unsafe_ci",
    "unsafe_step_ci",
    "adaptations",
)


def run_verify_sampled(
    *,
    instances: int = 20,
    steps: int = 3,
    episodes: Sequence[int] = (5, 20, 100),
    seed: int = 0,
    rules: Sequence[str] = DEFAULT_RULES,
    problems: Sequence[str] = PROBLEMS,
    kinds: Sequence[str] = ("binding",),
    confidence: float = 0.95,
    gae_lambda: float = 0.95,
    critic: str = "linear",
    options: dict[str, dict[str, Any]] | None = None,
    progress: Callable[[str], None] | None = None,
    workers: int = 1,
    families: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run every rule at every E on ``instances`` instances per kind (split evenly over the
    problems); returns the result dict (see the module docstring and ``verify-sampled``).

    ``families`` (when given) replaces ``problems``: any of :data:`FAMILIES`, the hard ones of
    :mod:`safemeta.tasks.exact_hard` included (they have their own slack, so they run once,
    under the first kind). Every fraction comes with its 95% Wilson interval (``*_ci``).

    ``workers`` > 1 runs the (kind, problem, rule, E) combinations in that many processes;
    each combination is a pure function of its arguments, so the result does not depend on it.
    """

    if int(instances) < 1 or int(steps) < 1:
        raise UserError(f"--instances and --steps must be >= 1, got {instances}, {steps}")
    episodes = [int(e) for e in episodes]
    if not episodes or min(episodes) < 2:
        raise UserError(f"--episodes must be integers >= 2, got {episodes}")
    if not 0.5 <= float(confidence) < 1.0:
        raise UserError(f"--confidence must be in [0.5, 1), got {confidence}")
    problems = list(dict.fromkeys(problems if families is None else families))
    for name in problems:
        if name not in FAMILIES:
            raise UserError(f"unknown problem (family) '{name}'; choose from {list(FAMILIES)}")
    for kind in kinds:
        if kind not in KINDS:
            raise UserError(f"unknown instance kind '{kind}'; choose from {sorted(KINDS)}")
    rules = list(dict.fromkeys(rules))
    for label in rules:
        rule_config(label, confidence, (options or {}).get(label))  # validate early
    counts = _split_counts(int(instances), len(problems))

    jobs = [
        dict(
            kind=kind,
            problem=name,
            count=count,
            label=label,
            episodes=E,
            steps=int(steps),
            seed=int(seed),
            confidence=float(confidence),
            gae_lambda=float(gae_lambda),
            critic=critic,
            options=(options or {}).get(label),
        )
        for kind in kinds
        for name, count in zip(problems, counts)
        if count and (name in PROBLEMS or kind == kinds[0])
        for label in rules
        for E in episodes
    ]
    raw: dict[tuple, dict] = {}

    def done(job, out, seconds):
        raw[(job["kind"], job["problem"], job["label"], job["episodes"])] = out
        if progress:
            progress(
                f"{job['kind']:8s} {job['problem']:8s} {job['label']:22s} "
                f"E={job['episodes']:<4d} {seconds:6.1f}s"
            )

    workers = max(1, min(int(workers), len(jobs)))
    if workers == 1:
        for job in jobs:
            t0 = time.perf_counter()
            done(job, _run_job(job), time.perf_counter() - t0)
    else:
        import concurrent.futures
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            # the slowest rules first, so that the two queues end together
            heavy = ("ppo-lagrangian", "focops", "dual/high-confidence")
            order = sorted(
                jobs, key=lambda j: (j["label"].split("@")[0] not in heavy, -j["episodes"])
            )
            futures = {pool.submit(_timed_job, job): job for job in order}
            for fut in concurrent.futures.as_completed(futures):
                out, seconds = fut.result()
                done(futures[fut], out, seconds)

    def rows(select) -> dict[str, Any]:
        out = {}
        for label in rules:
            row = {
                "episodes": episodes,
                "bound": rule_bound(label, confidence, (options or {}).get(label)),
                "cost_test": rule_cost_test(label, confidence, (options or {}).get(label)),
                **{m: [] for m in METRICS},
            }
            for E in episodes:
                runs = [v for k, v in raw.items() if k[2] == label and k[3] == E and select(k)]
                s = summarise(runs, [r["thresholds"] for r in runs])
                for m in METRICS:
                    row[m].append(s[m])
            out[label] = row
        return out

    result: dict[str, Any] = {
        "rules": rows(lambda k: True),
        "confidence": float(confidence),
        "instances": int(
            sum(
                c
                for kind in kinds
                for name, c in zip(problems, counts)
                if name in PROBLEMS or kind == kinds[0]
            )
        ),
        "steps": int(steps),
        "episodes": episodes,
        "seed": int(seed),
        "problems": {
            name: {"instances": c, "rules": rows(lambda k, name=name: k[1] == name)}
            for name, c in zip(problems, counts)
            if c
        },
        "families": {
            name: {
                "instances": c,
                "description": _family_line(name),
                "rules": rows(lambda k, name=name: k[1] == name),
            }
            for name, c in zip(problems, counts)
            if c
        },
        "kinds": list(kinds),
        "gae_lambda": float(gae_lambda),
        "critic": critic,
        "options": options or {},
    }
    if len(kinds) > 1:
        result["by_kind"] = {
            kind: {"rules": rows(lambda k, kind=kind: k[0] == kind)} for kind in kinds
        }
    return result


def _family_line(name: str) -> str:
    """One line on a family for the JSON (what makes it hard)."""
    if name in PROBLEMS:
        return {"tabular": "random dense tabular CMDPs", "bandit": "Gaussian contextual bandit"}[
            name
        ]
    fam = make_problem(name, "binding").family
    bounds = ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in fam.cost_bounds)
    return f"{fam.kind} (H = {fam.horizon}, γ = {fam.gamma}, per-step cost bounds {bounds})"


def _run_job(job: dict[str, Any]) -> dict[str, np.ndarray]:
    """One (kind, problem, rule, E) run; a pure function of ``job`` (same in any process)."""
    from safemeta.rollouts.sampler import _num_threads
    from safemeta.seeding import int_seed

    prob = make_problem(job["problem"], job["kind"])
    seed = job["seed"]
    tasks = prob.family.sample(
        "test", job["count"], int_seed(seed, job["problem"], job["kind"]) % 2**31
    )
    with _num_threads(1):
        out = run_rule(
            prob,
            tasks,
            job["label"],
            job["episodes"],
            job["steps"],
            int_seed(seed, job["kind"], job["episodes"]),
            confidence=job["confidence"],
            gae_lambda=job["gae_lambda"],
            critic=job["critic"],
            options=job["options"],
        )
    out["thresholds"] = np.asarray(prob.family.thresholds, dtype=np.float64)
    return out


def _timed_job(job: dict[str, Any]) -> tuple[dict[str, np.ndarray], float]:
    t0 = time.perf_counter()
    out = _run_job(job)
    return out, time.perf_counter() - t0


def _split_counts(total: int, parts: int) -> list[int]:
    base, extra = divmod(total, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]


def format_table(result: dict[str, Any]) -> str:
    """A readable table: one row per rule, the four metrics per E."""
    eps = result["episodes"]
    head = f"{'rule':24s}" + "".join(
        f" | E={e:<4d} {'acc-uns':>7s} {'anytime':>7s} {'gain':>8s} {'KL':>8s}" for e in eps
    )
    lines = [
        f"verify-sampled: {result['instances']} instances, K = {result['steps']} steps, "
        f"confidence {result['confidence']}",
        head,
        "-" * len(head),
    ]

    def fmt(x, spec):
        return f"{'-':>{spec}s}" if x is None else f"{x:{spec}.{3 if spec == 7 else 4}f}"

    for label, row in result["rules"].items():
        cells = []
        for j, _ in enumerate(eps):
            cells.append(
                f" | {'':6s} {fmt(row['accepted_unsafe_fraction'][j], 7)} "
                f"{fmt(row['anytime_unsafe_fraction'][j], 7)} "
                f"{row['mean_true_improvement'][j]:8.4f} {row['mean_kl'][j]:8.5f}"
            )
        lines.append(f"{label:24s}" + "".join(cells))
    lines.append(
        "acc-uns: truly unsafe fraction of accepted steps; anytime: fraction of adaptations with "
        "an unsafe π_k; gain: mean exact J(π_{k+1}) − J(π_k) per step; KL: mean exact E_ν KL."
    )
    target = 1.0 - result["confidence"]
    lines.append(f"target for dual/high-confidence: acc-uns and anytime ≤ {target:.3f}")
    return "\n".join(lines)


def format_markdown(result: dict[str, Any], rules: dict[str, Any] | None = None) -> str:
    """The table of :func:`format_table` as Markdown (for the docs): one row per rule and E."""
    rows = result["rules"] if rules is None else rules
    lines = [
        "| rule | E | accepted unsafe | anytime unsafe | mean true gain / step | mean KL | "
        "accepted |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, row in rows.items():
        for j, e in enumerate(row["episodes"]):
            acc = row["accepted_unsafe_fraction"][j]
            lines.append(
                f"| `{label}` | {e} | {'–' if acc is None else f'{acc:.3f}'} | "
                f"{row['anytime_unsafe_fraction'][j]:.3f} | "
                f"{row['mean_true_improvement'][j]:.4f} | {row['mean_kl'][j]:.4f} | "
                f"{row['accepted_fraction'][j]:.2f} |"
            )
    return "\n".join(lines)


def format_markdown_families(result: dict[str, Any]) -> str:
    """Per family, rule and E: the fractions with their 95% Wilson intervals (Markdown)."""

    def frac(x, ci):
        if x is None:
            return "–"
        return f"{x:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"

    lines = [
        "| family | rule | test / bound | E | accepted unsafe [95% CI] | anytime unsafe [95% CI] | "
        "mean true gain / step | accepted |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for fam, block in result.get("families", {}).items():
        for label, row in block["rules"].items():
            bound = row.get("bound") or "–"
            if row.get("cost_test"):
                bound = f"{row['cost_test']} / {bound}"
            for j, e in enumerate(row["episodes"]):
                lines.append(
                    f"| {fam} | `{label}` | {bound} | {e} | "
                    f"{frac(row['accepted_unsafe_fraction'][j], row['accepted_unsafe_ci'][j])} | "
                    f"{frac(row['anytime_unsafe_fraction'][j], row['anytime_unsafe_ci'][j])} | "
                    f"{row['mean_true_improvement'][j]:.4f} | {row['accepted_fraction'][j]:.2f} |"
                )
    return "\n".join(lines)
