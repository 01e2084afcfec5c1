"""End-to-end runs of the command line, and its error handling (exit code 2, one line)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from safemeta.cli import main

TINY = """
tasks: point-circle
task_overrides: {horizon: 60}
iterations: 3
tasks_per_iteration: 3
episodes_per_task: 4
checkpoint: {every: 2, keep: 2}
test: {num_tasks: 3, steps: 2, explore_episodes: 4, eval_episodes: 6}
"""


@pytest.fixture()
def tiny_config(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


def test_train_then_test_writes_run_directory(tmp_path, tiny_config, capsys):
    run = tmp_path / "run"
    assert main(["train", "--config", str(tiny_config), "--out", str(run), "--no-test"]) == 0
    assert (run / "config.yaml").is_file()
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [0, 1, 2]
    m = json.loads(lines[0])
    for key in (
        "branch",
        "meta_cost_per_task",
        "adapted_reward_mean",
        "unsafe_sample_fraction",
        "sampling_seconds",
        "estimation_seconds",
        "update_seconds",
    ):
        assert key in m
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "ckpt-000001.pt",
        "ckpt-000002.pt",
    ]
    assert main(["test", "--run", str(run), "--steps", "2"]) == 0
    result = json.loads((run / "meta_test.json").read_text())
    assert result["algo"] == "safe-meta-dual"
    assert len(result["tasks"]) == 3 and len(result["thresholds"]) == 1
    assert [s["step"] for s in result["steps"]] == [0, 1, 2]
    for s in result["steps"]:
        assert set(s) >= {
            "step",
            "reward_mean",
            "reward_std",
            "cost_mean",
            "cost_max",
            "violations",
            "kl",
        }
        assert 0 <= s["violations"] <= 3
    out = capsys.readouterr().out
    assert "max cost / threshold" in out
    # another few-shot budget for the same run: recorded in the result and its config
    other = tmp_path / "e7.json"
    assert main(["test", "--run", str(run), "--steps", "1", "--explore-episodes", "7",
                 "--out", str(other)]) == 0  # fmt: skip
    r7 = json.loads(other.read_text())
    assert r7["explore_episodes"] == 7 and r7["config"]["test"]["explore_episodes"] == 7
    assert r7["config"]["test"]["steps"] == 1
    assert result["explore_episodes"] != 7


def test_same_seed_same_metrics(tmp_path, tiny_config):
    runs = []
    for name in ("a", "b"):
        run = tmp_path / name
        assert main(["train", "--config", str(tiny_config), "--out", str(run), "--no-test"]) == 0
        runs.append(
            [
                {k: v for k, v in json.loads(x).items() if not k.endswith("_seconds")}
                for x in (run / "metrics.jsonl").read_text().splitlines()
            ]
        )
    assert runs[0] == runs[1]


def test_resume_continues_and_matches_uninterrupted(tmp_path, tiny_config):
    full = tmp_path / "full"
    assert main(["train", "--config", str(tiny_config), "--out", str(full), "--no-test"]) == 0
    part = tmp_path / "part"
    cfg2 = tmp_path / "two.yaml"
    cfg2.write_text(TINY.replace("iterations: 3", "iterations: 2"))
    assert main(["train", "--config", str(cfg2), "--out", str(part), "--no-test"]) == 0
    # continue the 2-iteration run to 3 iterations
    text = (part / "config.yaml").read_text().replace("iterations: 2", "iterations: 3")
    (part / "config.yaml").write_text(text)
    assert main(["train", "--resume", str(part), "--no-test"]) == 0

    def strip(run):
        return [
            {k: v for k, v in json.loads(x).items() if not k.endswith("_seconds")}
            for x in (run / "metrics.jsonl").read_text().splitlines()
        ]

    assert strip(part) == strip(full)


@pytest.mark.parametrize(
    "argv,message",
    [
        (["train", "--tasks", "no-such-family", "--iterations", "0"], "unknown task family"),
        (["train", "--algo", "nope", "--iterations", "0"], "algo"),
        (["test", "--run", "/nonexistent/run"], "not a run directory"),
        (["verify-tabular", "--steps", "0"], "positive integer"),
    ],
)
def test_user_errors_exit_2_with_one_line(argv, message, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "safemeta", *argv],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "yaml_text,message",
    [
        ("bogus: 1\n", "unknown config key 'bogus'"),
        ("meta: {max_kll: 0.1}\n", "did you mean 'meta.max_kl'"),
        ("iterations: -1\n", "'iterations' must be >= 0"),
        ("iterations: ten\n", "'iterations' must be an integer"),
        ("meta: {meta_cost_margin: 1.5}\n", "meta.meta_cost_margin"),
        ("adaptation: {violation_allowance: -0.1}\n", "adaptation.violation_allowance"),
        ("adaptation: {projection: nope}\n", "adaptation.projection"),
    ],
)
def test_bad_config_is_rejected_by_name(tmp_path, yaml_text, message, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text + "iterations: 0\n" if "iterations" not in yaml_text else yaml_text)
    rc = main(["train", "--config", str(path), "--out", str(tmp_path / "r"), "--no-test"])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_list_shows_navigation_families(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in ("point-circle", "car-circle-hazard", "point-button"):
        assert name in out
