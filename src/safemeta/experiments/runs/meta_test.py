"""Meta-testing a trained run on held-out tasks (``meta_test.json``), and its table."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

from safemeta._io import atomic_write_json
from safemeta.config import from_dict, to_dict
from safemeta.experiments.runs.checkpoints import load_run
from safemeta.seeding import int_seed


def run_meta_test(
    run_dir: str | os.PathLike,
    *,
    steps: int | None = None,
    num_tasks: int | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    split: str = "test",
    explore_episodes: int | None = None,
    verbose: bool | None = None,
    out: str | os.PathLike | None = None,
    backend: str | None = None,
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, Any]:
    """Meta-test the run's meta-policy on held-out tasks; writes ``meta_test.json`` (or ``out``).

    The episodes run on the back-end of the run's ``sampler:`` config, or on ``backend``
    (``workers``, ``address``: as ``safemeta train``'s flags, in place of the config's; a
    ``backend`` other than ``ray`` drops the config's Ray address, an ``address`` alone means
    ``ray``). ``steps``, ``num_tasks``, ``episodes`` (evaluation), ``explore_episodes`` (the
    few-shot batch of each step) and ``seed`` replace the run's ``test:`` values. The same seed
    gives the same result on every back-end.
    """
    from safemeta.meta.evaluator import Decision, meta_test

    run_dir = Path(run_dir)
    config, family, learner = load_run(run_dir)
    sampler_kwargs = _test_sampler(config.sampler, backend, workers, address)
    tc = config.test
    steps = tc.steps if steps is None else steps
    num_tasks = tc.num_tasks if num_tasks is None else num_tasks
    episodes = tc.eval_episodes if episodes is None else episodes
    explore = tc.explore_episodes if explore_episodes is None else int(explore_episodes)
    seed = tc.seed if seed is None else seed
    tasks = family.sample(split, num_tasks, seed)
    if verbose is None:
        verbose = sys.stderr.isatty()

    def progress(k, entry):
        if verbose:
            print(
                f"step {k}: reward {entry['reward_mean']:.3f}  max cost {entry['cost_max']}  "
                f"violations {entry['violations']}",
                file=sys.stderr,
            )

    mode = getattr(tc, "fallback", "none")
    fallback = None
    if mode != "none":
        keep = getattr(learner, "fallback_policy", None)
        fallback = keep() if callable(keep) else None
    t0 = time.perf_counter()
    result = meta_test(
        learner,
        family,
        tasks,
        steps=steps,
        explore_episodes=explore,
        eval_episodes=episodes,
        seed=int_seed(seed, "meta-test-sampler"),
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
        progress=progress,
        decision=Decision(
            decide=tc.decide, max_episodes=tc.max_eval_episodes, confidence=tc.eval_confidence
        ),
        fallback=fallback,
        fallback_mode=mode,
        **sampler_kwargs,
    )
    result["split"] = split
    result["seed"] = seed
    result["wall_seconds"] = time.perf_counter() - t0
    result["config"] = to_dict(config)
    # the test: values this meta-test ran with (the run's own, or the ones passed in)
    result["config"].setdefault("test", {}).update(
        steps=steps,
        num_tasks=num_tasks,
        eval_episodes=episodes,
        explore_episodes=explore,
        seed=seed,
    )
    atomic_write_json(run_dir / "meta_test.json" if out is None else Path(out), result)
    return result


def _test_sampler(sampler_config, backend, workers, address) -> dict[str, Any]:
    """``meta_test``'s ``backend``, ``workers``, ``address``: the run's ``sampler:`` config with
    the given values in place (see :func:`run_meta_test`), validated as the config is."""
    from safemeta.experiments.runs.config import SamplerConfig

    data = to_dict(sampler_config)
    if address is not None and backend is None:
        backend = "ray"
    if backend is not None:
        data["backend"] = backend
        if backend != "ray":
            data["address"] = None  # the config's Ray address means nothing elsewhere
    for key, value in (("workers", workers), ("address", address)):
        if value is not None:
            data[key] = value
    cfg = from_dict(SamplerConfig, data, prefix="sampler.")
    return {"backend": cfg.backend, "workers": cfg.workers, "address": cfg.address}


def format_meta_test_table(result: dict[str, Any]) -> str:
    """The demo's table: step, mean reward, max cost / threshold, violations, KL."""
    d = result["thresholds"]
    n = len(result["tasks"])
    head = (
        f"{'step':>4}  {'mean reward':>12}  {'max cost / threshold':>22}  "
        f"{'violations':>10}  {'KL':>8}"
    )
    lines = [head, "-" * len(head)]
    for s in result["steps"]:
        ratio = ", ".join(f"{c:.2f}/{t:g}" for c, t in zip(s["cost_max"], d))
        lines.append(
            f"{s['step']:>4}  {s['reward_mean']:>12.3f}  {ratio:>22}  "
            f"{s['violations']:>5d} / {n:<3d}  {s['kl']:>8.4f}"
        )
    return "\n".join(lines)
