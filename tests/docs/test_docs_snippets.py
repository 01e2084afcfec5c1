"""The documentation's code blocks run and stay true (see docs_snippets.py for the rules)."""

from __future__ import annotations

import pytest
from docs_snippets import RUNNABLE, blocks, pages, run_page

PAGES = pages()


def test_there_are_pages():
    assert "getting-started.md" in PAGES and "concepts.md" in PAGES


@pytest.mark.parametrize("page", PAGES)
def test_skips_give_a_reason(page):
    for block in blocks(page):
        if block.directive == "skip":
            assert block.argument, f"{block.where()}: `snippet: skip` needs a reason"
            assert block.lang in RUNNABLE, f"{block.where()}: only python/bash blocks are run"
        if block.directive == "file":
            assert block.argument and "/" not in block.argument, block.where()


@pytest.mark.parametrize(
    "page", [p for p in PAGES if p.startswith("tutorials/") and p != "tutorials/index.md"]
)
def test_every_tutorial_runs_code(page):
    if not any(b.runs for b in blocks(page)):
        pytest.fail(f"{page} runs no code: add an executed snippet (or a test elsewhere)")


@pytest.mark.parametrize("page", PAGES)
def test_page_snippets_run(page, tmp_path):
    run_page(page, tmp_path)
