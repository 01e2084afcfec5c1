"""Run directories: meta-training with checkpoints and metrics, resuming, and meta-testing.

A run directory holds

- ``config.yaml``   the resolved configuration (every key, defaults filled in);
- ``metrics.jsonl`` one JSON line per meta-iteration (timings under keys ending in ``_seconds``);
- ``checkpoints/``  ``ckpt-<iteration>.pt`` (the last ``checkpoint.keep``), written atomically;
  loaded with ``torch.load(weights_only=True)``, which never executes code from the file;
- ``meta_test.json`` the meta-test result (``safemeta test``), see :func:`run_meta_test`.
"""

from __future__ import annotations

import io
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from safemeta._io import append_jsonl, atomic_write_bytes, atomic_write_json, atomic_write_text
from safemeta.config import dump_yaml, from_dict, load_yaml, merge, to_dict
from safemeta.errors import UserError, require
from safemeta.experiments.config import TrainConfig
from safemeta.seeding import int_seed


def _torch():
    return require("torch", "torch", "neural policies and meta-training")


def resolve_config(
    config_file: str | None = None, overrides: dict[str, Any] | None = None
) -> TrainConfig:
    """TrainConfig from an optional YAML file and command-line overrides (validated)."""
    data: dict[str, Any] = load_yaml(config_file) if config_file else {}
    data = merge(data, overrides or {})
    return from_dict(TrainConfig, data)


def build(config: TrainConfig):
    """(family, learner, sampler) for ``config``; the meta-policy is freshly initialised."""
    torch = _torch()
    from safemeta import tasks
    from safemeta.meta.base import get_learner
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.sampler import Sampler

    torch.set_num_threads(config.torch_threads)
    if config.task_family:
        from safemeta.tasks.byo import load_family_from_spec

        load_family_from_spec({**config.task_family, "register": True, "overwrite": True})
    family = tasks.make(config.tasks, **config.task_overrides)
    policy = GaussianMLPPolicy(
        family.obs_dim,
        family.act_dim,
        hidden_sizes=tuple(config.policy.hidden_sizes),
        activation=config.policy.activation,
        init_log_std=config.policy.init_log_std,
        seed=int_seed(config.seed, "policy") % (2**31),
    )
    sampler = Sampler(family, config.episodes_per_task, seed=int_seed(config.seed, "sampler"))
    learner = get_learner(config.algo)(
        family,
        policy,
        sampler,
        config.adaptation,
        config.meta,
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
    )
    return family, learner, sampler


# --- checkpoints --------------------------------------------------------------------------------
def _ckpt_dir(run_dir: Path) -> Path:
    return run_dir / "checkpoints"


def save_checkpoint(run_dir: Path, iteration: int, learner, sampler, keep: int) -> Path:
    torch = _torch()
    state = {
        "format": "safemeta-checkpoint-1",
        "iteration": int(iteration),
        "learner": learner.state_dict(),
        "sampler": sampler.state_dict(),
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    path = _ckpt_dir(run_dir) / f"ckpt-{iteration:06d}.pt"
    atomic_write_bytes(path, buf.getvalue())
    for old in sorted(_ckpt_dir(run_dir).glob("ckpt-*.pt"))[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(run_dir: Path) -> dict[str, Any] | None:
    """The newest readable checkpoint; a corrupted newest one is skipped with a warning."""
    torch = _torch()
    for path in sorted(_ckpt_dir(run_dir).glob("ckpt-*.pt"), reverse=True):
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            if state.get("format") != "safemeta-checkpoint-1":
                raise ValueError("unknown format")
            return state
        except Exception as exc:  # noqa: BLE001 - any unreadable file is skipped
            warnings.warn(
                f"checkpoint {path.name} is unreadable ({exc}); using the previous one",
                stacklevel=2,
            )
    return None


# --- training ---------------------------------------------------------------------------------
def _progress_line(m: dict[str, Any]) -> str:
    return (
        f"iter {m['iteration']:4d}  {m['branch']:<10}  meta R {m['meta_reward_mean']:8.3f}  "
        f"adapted R {m['adapted_reward_mean']:8.3f}  max cost "
        f"{np.round(m['meta_cost_max'], 2).tolist()}  {m['iteration_seconds']:.1f}s"
    )


def train(
    config: TrainConfig,
    out_dir: str | os.PathLike,
    *,
    resume: bool = False,
    verbose: bool | None = None,
) -> Path:
    """Meta-train per ``config`` into ``out_dir``; with ``resume`` continue from its checkpoint."""
    run_dir = Path(out_dir)
    if verbose is None:
        verbose = sys.stderr.isatty()
    if resume:
        if not (run_dir / "config.yaml").is_file():
            raise UserError(f"cannot resume: '{run_dir}' has no config.yaml (not a run directory)")
    elif (run_dir / "metrics.jsonl").exists():
        raise UserError(
            f"'{run_dir}' already holds a run; pass --resume to continue it or choose another --out"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    if not resume:
        atomic_write_text(run_dir / "config.yaml", dump_yaml(config))
    family, learner, sampler = build(config)
    start = 0
    metrics_path = run_dir / "metrics.jsonl"
    if resume:
        state = load_checkpoint(run_dir)
        if state is not None:
            learner.load_state_dict(state["learner"])
            sampler.load_state_dict(state["sampler"])
            start = int(state["iteration"]) + 1
        _truncate_metrics(metrics_path, start)
    bar = _ProgressBar(config.iterations, start, "meta-training") if verbose else None
    try:
        for it in range(start, config.iterations):
            tasks = family.sample_train(
                config.tasks_per_iteration, seed=int_seed(config.seed, "iteration", it)
            )
            metrics = learner.iteration(tasks, it)
            append_jsonl(metrics_path, metrics)
            if bar is not None:
                bar.advance(_progress_line(metrics))
            last = it == config.iterations - 1
            if (it + 1) % config.checkpoint.every == 0 or last:
                save_checkpoint(run_dir, it, learner, sampler, config.checkpoint.keep)
    except KeyboardInterrupt:
        done = _count_lines(metrics_path) - 1
        if done >= start:
            save_checkpoint(run_dir, done, learner, sampler, config.checkpoint.keep)
        print(
            f"interrupted: saved a checkpoint in {run_dir}; resume with --resume", file=sys.stderr
        )
        raise
    finally:
        if bar is not None:
            bar.close()
        sampler.close()
    if config.iterations == 0:
        save_checkpoint(run_dir, -1, learner, sampler, config.checkpoint.keep)
    return run_dir


class _ProgressBar:
    """A rich progress bar on stderr (only used when stderr is a terminal)."""

    def __init__(self, total: int, done: int, label: str):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self.progress.start()
        self.task = self.progress.add_task(label, total=total, completed=done)
        self.label = label

    def advance(self, line: str) -> None:
        self.progress.console.print(line, highlight=False)
        self.progress.advance(self.task)

    def close(self) -> None:
        self.progress.stop()


def _count_lines(path: Path) -> int:
    if not path.exists():
        return 0
    with open(path, encoding="utf-8") as f:
        return sum(1 for _ in f)


def _truncate_metrics(path: Path, keep_iterations: int) -> None:
    """Keep the metrics of iterations < keep_iterations (a killed run may have written more)."""
    if not path.exists():
        return
    kept = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                m = json.loads(line)
            except json.JSONDecodeError:
                break  # a half-written last line
            if m.get("iteration", 0) < keep_iterations:
                kept.append(line if line.endswith("\n") else line + "\n")
    atomic_write_text(path, "".join(kept))


def load_run(run_dir: str | os.PathLike):
    """(config, family, learner) of a run directory, with the newest checkpoint loaded."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise UserError(f"'{run_dir}' is not a run directory (no config.yaml); train one first")
    config = from_dict(TrainConfig, load_yaml(run_dir / "config.yaml"))
    family, learner, sampler = build(config)
    sampler.close()
    state = load_checkpoint(run_dir)
    if state is None:
        raise UserError(f"'{run_dir}' has no readable checkpoint; resume training first")
    learner.load_state_dict(state["learner"])
    return config, family, learner


def run_meta_test(
    run_dir: str | os.PathLike,
    *,
    steps: int | None = None,
    num_tasks: int | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    split: str = "test",
    verbose: bool | None = None,
) -> dict[str, Any]:
    """Meta-test the run's meta-policy on held-out tasks; writes ``meta_test.json``."""
    from safemeta.meta.evaluator import meta_test

    run_dir = Path(run_dir)
    config, family, learner = load_run(run_dir)
    tc = config.test
    steps = tc.steps if steps is None else steps
    num_tasks = tc.num_tasks if num_tasks is None else num_tasks
    episodes = tc.eval_episodes if episodes is None else episodes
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

    t0 = time.perf_counter()
    result = meta_test(
        learner,
        family,
        tasks,
        steps=steps,
        explore_episodes=tc.explore_episodes,
        eval_episodes=episodes,
        seed=int_seed(seed, "meta-test-sampler"),
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
        progress=progress,
    )
    result["split"] = split
    result["seed"] = seed
    result["wall_seconds"] = time.perf_counter() - t0
    result["config"] = to_dict(config)
    atomic_write_json(run_dir / "meta_test.json", result)
    return result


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
