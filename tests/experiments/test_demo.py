"""``safemeta demo``: refuses to overwrite foreign folders; the quick demo runs end to end."""

from __future__ import annotations

import json

import pytest

from safemeta.cli import main


def test_demo_refuses_to_overwrite_a_folder_it_did_not_write(tmp_path, capsys):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "thesis.tex").write_text("do not delete")
    assert main(["demo", "--quick", "--out", str(out)]) == 2
    assert "not a previous demo output" in capsys.readouterr().err
    assert (out / "thesis.tex").exists()


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "max cost / threshold" in text and "anytime safety" in text
    result = json.loads((out / "meta_test.json").read_text())
    assert len(result["tasks"]) >= 10 and len(result["steps"]) >= 6
    for name in ("report.md", "reward.png", "cost.png", "config.yaml", "metrics.jsonl"):
        assert (out / name).is_file()
