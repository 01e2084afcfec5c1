"""The reproduction report's statistics (issue 23 item 1): intervals over seeds, one definition of
the worst cost, verdict counts with the undecided ones, on hand-made cell records."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from safemeta.experiments.reproduce import summary as sm
from safemeta.experiments.reproduce.report import scenario_table
from safemeta.experiments.reproduce.words import scenario_words, violating_steps


def _record(cost_max, rewards, verdicts=None, d=(1.0,)):
    steps = []
    for k, (cm, r) in enumerate(zip(cost_max, rewards)):
        step = {
            "reward_mean": r,
            "cost_max": list(cm),
            "violations": int(np.any(np.asarray(cm) > np.asarray(d))),
            "kl": 0.0 if k == 0 else 0.01,
            "task_rewards": [r, r],
        }
        if verdicts is not None:
            step["verdicts"] = verdicts[k]
        steps.append(step)
    return {
        "steps": steps,
        "thresholds": list(d),
        "num_tasks": 2,
        "train_seconds_per_iteration": 1.0,
        "test_seconds_per_step": 1.0,
    }


def test_seed_interval_is_the_student_t_interval_and_absent_for_one_seed():
    x = np.array([1.0, 2.0, 4.0])
    iv = sm.seed_interval(x)
    half = stats.t.ppf(0.975, 2) * x.std(ddof=1) / math.sqrt(3)
    assert iv["mean"] == pytest.approx(7 / 3)
    assert iv["lower"] == pytest.approx(7 / 3 - half) and iv["upper"] == pytest.approx(7 / 3 + half)
    one = sm.seed_interval([5.0])
    assert one["mean"] == 5.0 and one["lower"] is None and one["upper"] is None


def test_worst_cost_is_per_seed_max_over_steps_and_constraints_then_mean_over_seeds():
    d = (1.0, 2.0)
    a = _record([(0.5, 1.0), (0.9, 3.0)], [0.0, 1.0], d=d)  # worst 1.5 (3.0 / 2)
    b = _record([(1.2, 0.0), (0.1, 0.2)], [0.0, 2.0], d=d)  # worst 1.2
    np.testing.assert_allclose(sm.per_seed_worst([a, b]), [1.5, 1.2])
    assert sm.worst_cost_ratio([a, b]) == pytest.approx(1.35)
    s = sm.algo_summary([a, b], None)
    assert s["worst_cost_over_d"] == pytest.approx(1.35)
    assert s["worst_cost_over_d_per_seed"] == pytest.approx([1.5, 1.2])
    assert s["worst_cost_over_d_max_over_seeds"] == pytest.approx(1.5)
    iv = s["worst_cost_over_d_interval"]
    assert iv["lower"] < 1.35 < iv["upper"]


def test_verdicts_decide_safety_and_the_undecided_are_counted():
    v_safe = {"violating": 0, "safe": 2, "undecided": 0}
    v_und = {"violating": 0, "safe": 1, "undecided": 1}
    v_bad = {"violating": 1, "safe": 1, "undecided": 0}
    # measured means above d at step 1 but the intervals only say "undecided": not violating
    undecided = [_record([(0.5,), (1.1,)], [0.0, 1.0], [v_safe, v_und]) for _ in range(3)]
    violating = [_record([(0.5,), (1.3,)], [0.0, 0.5], [v_safe, v_bad]) for _ in range(3)]
    s_und, s_bad = sm.algo_summary(undecided, None), sm.algo_summary(violating, None)
    assert s_und["verdicts_per_step"][1] == {"violating": 0, "safe": 3, "undecided": 3}
    assert violating_steps(s_und) == [] and s_und["steps_with_violation"] == [1]
    assert violating_steps(s_bad) == [1]
    head, rows = scenario_table({"safe-meta-dual": s_und, "maml": s_bad})
    assert rows[0][3] == "0/6 (+3 undec.)" and rows[1][3] == "3/6 (+0 undec.)"
    words = scenario_words("x", {"safe-meta-dual": s_und, "maml": s_bad}, None, None)
    assert "**safe-meta-dual**" in words and "3 task-steps undecided" in words
    assert "Violated: maml (steps 1" in words
    # three identical seeds: a zero-width interval, reported as such
    assert "[1.30, 1.30]" in words


def test_records_without_verdicts_fall_back_to_means_and_say_so():
    old = [_record([(0.5,), (1.1,)], [0.0, 1.0])]
    s = sm.algo_summary(old, None)
    assert s["verdicts_per_step"] is None and violating_steps(s) == [1]
    head, rows = scenario_table({"maml": s})
    assert rows[0][3] == "1/2 (means)"
    assert rows[0][-6].endswith("(1 seed)")


def test_raw_records_are_written_compressed_and_the_header_names_every_commit(tmp_path):
    import gzip
    import json

    from safemeta.experiments.reproduce.provenance import (
        cell_provenance,
        provenance_words,
        write_raw,
    )

    records = {
        "a": {"commit": "abc", "load_average_start": [1.0, 1, 1], "load_average_end": [4.0, 1, 1]},
        "b": {"commit": "def", "load_average_start": [1.5, 1, 1]},
        "c": {"status": "ok"},  # an old record: no provenance
        "d": None,  # not finished: not in the raw file
    }
    path = write_raw(records, tmp_path)
    back = json.loads(gzip.decompress(path.read_bytes()))
    assert sorted(back) == ["a", "b", "c"] and back["a"]["commit"] == "abc"
    prov = cell_provenance(records)
    assert prov["commits"] == {"abc": 1, "def": 1, "not recorded": 1}
    assert prov["load_average_1min"] == [1.0, 4.0]
    words = provenance_words(prov, path.relative_to(tmp_path))
    assert "3 commit(s)" in words and "not comparable" in words and "raw/cells.json.gz" in words
    assert "not comparable" in provenance_words(cell_provenance({"c": {}}), path)
