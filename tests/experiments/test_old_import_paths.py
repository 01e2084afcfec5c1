"""Modules that moved (issue 18: experiments/ as runs/, commands/, bench/; long modules split)
keep their old import paths: a module moved whole is the very same module object at its old
path; a split module re-exports its former names, which are the new homes' objects."""

from __future__ import annotations

import importlib

import pytest

MOVED = {
    "safemeta.experiments.config": "safemeta.experiments.runs.config",
    "safemeta.experiments.logging": "safemeta.experiments.runs.logging",
    "safemeta.experiments.report": "safemeta.experiments.runs.report",
    "safemeta.experiments.commands_deploy": "safemeta.experiments.commands.deploy",
    "safemeta.experiments.commands_reproduce": "safemeta.experiments.commands.reproduce",
    "safemeta.experiments.bench_envs": "safemeta.experiments.bench.envs",
    "safemeta.experiments.bench_envs_mujoco": "safemeta.experiments.bench.envs_mujoco",
    "safemeta.experiments.bench_algorithms": "safemeta.experiments.bench.algorithms",
    "safemeta.experiments.bench_scaling": "safemeta.experiments.bench.scaling",
}

#: old module -> {name: new home}
SPLIT = {
    "safemeta.experiments.run": {
        "resolve_config": "runs.build",
        "make_family": "runs.build",
        "build": "runs.build",
        "load_checkpoint": "runs.checkpoints",
        "load_run": "runs.checkpoints",
        "load_run_state": "runs.checkpoints",
        "finished_iterations": "runs.checkpoints",
        "IncompleteRunWarning": "runs.checkpoints",
        "warn_if_incomplete": "runs.checkpoints",
        "train": "runs.train",
        "train_options": "runs.train",
        "TRAIN_OPTIONS": "runs.train",
        "run_meta_test": "runs.meta_test",
        "format_meta_test_table": "runs.meta_test",
        "_test_sampler": "runs.meta_test",
    },
    "safemeta.experiments.compare": {
        "compare_algorithms": "runs.compare",
        "ensure_run": "runs.compare",
        "_lock": "runs.compare",
        "SMALL_BUDGET": "runs.compare",
        "compare_rules": "runs.compare_rules",
        "rule_meta_test": "runs.compare_rules",
        "RuleAdapter": "runs.compare_rules",
    },
    "safemeta.experiments.commands": {
        "HelpFormatter": "commands.common",
        "_run_errors": "commands.common",
        "EXIT_WORKER_FAILED": "commands.common",
        "cmd_train": "commands.train",
        "cmd_test": "commands.train",
        "cmd_demo": "commands.train",
        "demo_config": "runs.demo",
        "DEMO_MARKER": "runs.demo",
        "cmd_bench": "commands.bench",
        "cmd_compare": "commands.compare",
    },
    "safemeta.experiments.bench": {
        "run_bench": "bench.core",
        "bench_adaptation": "bench.core",
        "bench_demo": "bench.core",
        "_machine": "bench.core",
    },
    "safemeta.cli": {
        "build_parser": "commands.parser",
        "cmd_list": "commands.listing",
        "cmd_verify_tabular": "commands.verify_tabular",
    },
}


@pytest.mark.parametrize("old", sorted(MOVED))
def test_a_moved_module_is_the_same_module_at_its_old_path(old):
    assert importlib.import_module(old) is importlib.import_module(MOVED[old])


def test_monkeypatching_the_old_path_patches_the_module_that_runs(monkeypatch):
    from safemeta.experiments import config as old
    from safemeta.experiments.runs import config as new

    monkeypatch.setattr(old, "demo_overrides", lambda quick: {"iterations": 7})
    assert new.demo_overrides(True) == {"iterations": 7}


@pytest.mark.parametrize("old", sorted(SPLIT))
def test_a_split_module_keeps_its_names(old):
    mod = importlib.import_module(old)
    for name, home in SPLIT[old].items():
        new = importlib.import_module(f"safemeta.experiments.{home}")
        assert getattr(mod, name) is getattr(new, name), f"{old}.{name}"


def test_the_long_modules_keep_their_names_after_the_split():
    from safemeta.experiments.reproduce import figures as figs
    from safemeta.experiments.reproduce import report, summary, words
    from safemeta.meta import safe_pce, safe_pce_helpers
    from safemeta.rollouts.backends import _core, _wire
    from safemeta.tabular import adapt, meta, problem, trajectory
    from safemeta.tasks import byo, byo_env

    pairs = [
        (report, summary, ("Data", "algo_summary", "PAPER")),
        (report, figs, ("fig_meta_test", "frontier_points", "_COLORS")),
        (report, words, ("scenario_words", "_timing_words")),
        (byo, byo_env, ("GymVecEnv", "_CostSource")),
        (adapt, problem, ("AdaptationProblem", "AdaptInfo", "dual_value", "STATUSES")),
        (meta, trajectory, ("StepRule", "Trajectory", "adaptation_trajectory", "COEF_MODES")),
        (_core, _wire, ("dumps", "loads", "_Pickler")),
        (safe_pce, safe_pce_helpers, ("close_matrix", "output_weights", "_better")),
    ]
    for old, new, names in pairs:
        for name in names:
            assert getattr(old, name) is getattr(new, name), f"{old.__name__}.{name}"


def test_policy_files_load_through_the_registry_not_imports():
    """deploy/policy.py reads an adapted policy's and a mixture's file through the loaders that
    deploy/adapted.py and deploy/mixture.py register (it imports neither: no cycle)."""
    import safemeta.deploy  # noqa: F401 - registers the loaders
    from safemeta.deploy import policy
    from safemeta.deploy.adapted import AdaptedPolicy
    from safemeta.deploy.mixture import MIXTURE_CLASS, MixturePolicy

    assert policy._STATE_LOADERS[MIXTURE_CLASS] == MixturePolicy.from_mixture_state
    assert policy._METADATA_CLASSES["adaptation"] is AdaptedPolicy
    src = open(policy.__file__, encoding="utf-8").read()
    assert "deploy.mixture" not in src and "deploy.meta" not in src
