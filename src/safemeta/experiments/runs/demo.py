"""``safemeta demo``: meta-train and meta-test on one family, print a table, write report.md."""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path
from typing import Any

from safemeta.errors import UserError

DEMO_MARKER = ".safemeta-demo"


def demo_config(family: str | None, quick: bool, seed: int | None, config_file=None):
    """The demo's config: defaults < the demo budget < ``config_file`` < ``--tasks``/``--seed``."""
    from safemeta.config import load_yaml, merge
    from safemeta.experiments.runs.build import resolve_config
    from safemeta.experiments.runs.config import demo_overrides

    data = merge(demo_overrides(quick), load_yaml(config_file) if config_file else {})
    flags = {k: v for k, v in (("tasks", family), ("seed", seed)) if v is not None}
    data = merge(data, flags)
    if "tasks" not in data and "task_family" not in data:
        data["tasks"] = "point-circle"
    return resolve_config(None, data)


def run_demo(
    tasks: str | None = None,
    quick: bool = False,
    seed: int | None = None,
    config_file=None,
    *,
    out: str | None = None,
    sampler: dict[str, Any] | None = None,
) -> int:
    """Meta-train and meta-test the demo's config (:func:`demo_config`) into ``out`` (default
    ``runs/demo-FAMILY[-quick]``), print the meta-test table and what it shows, write
    ``report.md``; ``sampler``: ``sampler:`` config keys in place of the config's. Returns 0.

    ``out`` may hold a previous demo's output (it is replaced), nothing else.
    """
    from safemeta import tasks as task_api
    from safemeta.experiments.runs.meta_test import format_meta_test_table, run_meta_test
    from safemeta.experiments.runs.report import plot_meta_test, write_demo_report
    from safemeta.experiments.runs.train import train

    config = demo_config(tasks, quick, seed, config_file)
    if sampler:
        import dataclasses

        from safemeta.config import from_dict
        from safemeta.experiments.runs.config import SamplerConfig

        config = dataclasses.replace(
            config, sampler=from_dict(SamplerConfig, sampler, prefix="sampler.")
        )
    out = Path(out or f"runs/demo-{config.tasks}{'-quick' if quick else ''}")
    if out.exists() and any(out.iterdir()):
        if not (out / DEMO_MARKER).exists():
            raise UserError(
                f"'{out}' exists and is not a previous demo output; choose another --out"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / DEMO_MARKER).write_text("written by safemeta demo; safe to delete\n")
    print(
        f"safemeta demo: meta-training {config.algo} on {config.tasks} for "
        f"{config.iterations} iterations ({config.tasks_per_iteration} tasks x "
        f"{config.episodes_per_task} episodes each), then meta-testing on "
        f"{config.test.num_tasks} held-out tasks ...",
        flush=True,
    )
    t0 = time.perf_counter()
    train(config, out)
    train_seconds = time.perf_counter() - t0
    result = run_meta_test(out)
    table = format_meta_test_table(result)
    family = task_api.make(config.tasks, **config.task_overrides)
    try:
        figures = plot_meta_test({config.algo: [result]}, out, list(family.cost_names))
    except UserError as exc:  # matplotlib missing: the table and JSON still stand
        print(f"(no plots: {exc})", file=sys.stderr)
        figures = []
    report = write_demo_report(out, result, table, family.info(), train_seconds, figures)
    print()
    print(table)
    print()
    viol = [s["step"] for s in result["steps"] if s["violations"] > 0]
    first, last = result["steps"][0]["reward_mean"], result["steps"][-1]["reward_mean"]
    if viol:
        print(f"anytime safety: VIOLATED at adaptation steps {viol}")
    else:
        print(
            f"anytime safety: no test task exceeded its threshold at any step "
            f"k = 0..{len(result['steps']) - 1}"
        )
    print(f"reward: {first:.3f} at step 0 -> {last:.3f} at step {len(result['steps']) - 1}")
    print(f"meta-training {train_seconds:.0f} s, meta-test {result['wall_seconds']:.0f} s")
    print(f"report: {report}")
    return 0
