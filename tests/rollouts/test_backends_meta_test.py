"""Meta-test on the sampler back-ends: ``meta_test`` / ``run_meta_test`` / ``safemeta test`` with
``--backend process`` give the same result as locally (every non-timing key), because the
batches are bit-identical; the back-end comes from the run's config or from the flags.

The Ray version of the equality is in ``test_backends.py`` (it shares that module's cluster).
"""

from __future__ import annotations

import json

import pytest

from safemeta.cli import main
from safemeta.config import from_dict
from safemeta.errors import UserError
from safemeta.experiments.config import SamplerConfig, TrainConfig
from safemeta.experiments.run import _test_sampler, build
from safemeta.meta.evaluator import meta_test
from safemeta.rollouts import Sampler

TINY = """
tasks: point-circle
task_overrides: {horizon: 40}
iterations: 1
tasks_per_iteration: 3
episodes_per_task: 4
policy: {hidden_sizes: [16]}
test: {num_tasks: 3, steps: 2, explore_episodes: 4, eval_episodes: 5}
"""


def strip_timings(obj):
    """``obj`` without the keys that measure time or say where it ran."""
    if isinstance(obj, dict):
        return {
            k: strip_timings(v)
            for k, v in obj.items()
            if not k.endswith("_seconds") and k not in ("sampler_backend", "config")
        }
    if isinstance(obj, list):
        return [strip_timings(v) for v in obj]
    return obj


def _learner(algo="safe-meta-dual"):
    config = from_dict(
        TrainConfig,
        {
            "algo": algo,
            "tasks": "point-circle",
            "task_overrides": {"horizon": 30},
            "tasks_per_iteration": 2,
            "episodes_per_task": 4,
            "policy": {"hidden_sizes": [16]},
        },
    )
    family, learner, sampler = build(config)
    try:
        learner.iteration(family.sample_train(2, seed=0), 0)  # a meta-policy that has moved
    finally:
        sampler.close()
    return family, learner


@pytest.mark.parametrize("algo", ["safe-meta-dual", "meta-cpo"])
def test_meta_test_on_process_backend_equals_local(algo):
    family, learner = _learner(algo)
    tasks = family.sample_test(3, seed=1)
    kw = dict(steps=2, explore_episodes=4, eval_episodes=5, seed=17)
    local = meta_test(learner, family, tasks, **kw)
    proc = meta_test(learner, family, tasks, backend="process", workers=2, **kw)
    assert local["sampler_backend"] == "local" and proc["sampler_backend"] == "process"
    assert strip_timings(proc) == strip_timings(local)
    if algo == "meta-cpo":  # (the dual certificate may reject steps from 4 episodes)
        assert local["steps"][1]["kl"] > 0  # adapted policies, sampled on the workers
    # an open sampler may be passed in (and is left open); the same seed, the same result
    with Sampler(family, 5, seed=17) as sampler:
        given = meta_test(learner, family, tasks, sampler=sampler, **kw)
        assert sampler.calls == 3  # one call per π_k, k = 0..2
    assert strip_timings(given) == strip_timings(local)


def test_meta_test_rejects_a_sampler_with_other_episode_counts():
    family, learner = _learner()
    with Sampler(family, 2, seed=0) as sampler:
        with pytest.raises(UserError, match=r"runs 2 episodes per task.*needs .* = 5"):
            meta_test(
                learner,
                family,
                family.sample_test(2, seed=0),
                steps=1,
                explore_episodes=4,
                eval_episodes=5,
                seed=0,
                sampler=sampler,
            )


def test_test_sampler_takes_the_config_then_the_flags():
    ray_cfg = SamplerConfig(backend="ray", workers=4, address="auto")
    assert _test_sampler(ray_cfg, None, None, None) == {
        "backend": "ray",
        "workers": 4,
        "address": "auto",
    }
    assert _test_sampler(ray_cfg, "process", None, None) == {
        "backend": "process",
        "workers": 4,
        "address": None,
    }
    local = SamplerConfig()
    assert _test_sampler(local, None, 2, None)["backend"] == "local"
    assert _test_sampler(local, None, None, "10.0.0.5:6379") == {
        "backend": "ray",
        "workers": None,
        "address": "10.0.0.5:6379",
    }
    with pytest.raises(UserError, match="sampler.address"):
        _test_sampler(local, "process", None, "auto")


def test_cli_test_with_backend_process_equals_local(tmp_path, capsys):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    run = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--out", str(run), "--no-test"]) == 0
    assert main(["test", "--run", str(run)]) == 0
    local = json.loads((run / "meta_test.json").read_text())
    assert local["sampler_backend"] == "local"
    assert main(["test", "--run", str(run), "--backend", "process", "--workers", "2"]) == 0
    proc = json.loads((run / "meta_test.json").read_text())
    assert proc["sampler_backend"] == "process"
    assert strip_timings(proc) == strip_timings(local)
    # the back-end of the run's config is the default
    text = (run / "config.yaml").read_text()
    assert "backend: local" in text
    (run / "config.yaml").write_text(text.replace("backend: local", "backend: process"))
    assert main(["test", "--run", str(run), "--workers", "2"]) == 0
    again = json.loads((run / "meta_test.json").read_text())
    assert again["sampler_backend"] == "process"
    assert strip_timings(again) == strip_timings(local)
    capsys.readouterr()
    # bad flags: one line, exit 2
    assert main(["test", "--run", str(run), "--backend", "local", "--address", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sampler.address" in err[0], err
