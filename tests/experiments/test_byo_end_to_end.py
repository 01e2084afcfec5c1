"""The bring-your-own tutorial's last step: train and test a user family through the CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from safemeta.cli import main

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

CONFIG = """
task_family:
  factory: "byo_point_1d:make_family"
  kwargs: {kind: cost_fn, name: point-1d-e2e, horizon: 50, threshold: 2.0}
tasks: point-1d-e2e
iterations: 3
tasks_per_iteration: 3
episodes_per_task: 4
test: {num_tasks: 3, steps: 2, explore_episodes: 4, eval_episodes: 8}
"""


def test_own_family_trains_and_tests_from_a_config_file(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    cfg = tmp_path / "point1d.yaml"
    cfg.write_text(CONFIG)
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--algo",
                "safe-meta-dual",
                "--config",
                str(cfg),
                "--out",
                str(run),
                "--no-test",
            ]
        )
        == 0
    )
    assert main(["test", "--run", str(run)]) == 0
    result = json.loads((run / "meta_test.json").read_text())
    assert result["thresholds"] == [2.0]
    assert len(result["steps"]) == 3
    assert "byo_point_1d" in sys.modules
