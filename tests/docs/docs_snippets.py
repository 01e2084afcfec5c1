"""The snippet runner of the documentation: extract a page's code blocks and run them, in order.

Rules (written for authors in docs/contributing-docs.md):

- every fenced ```` ```python ```` and ```` ```bash ```` block of a page is executed, top to bottom,
  in one fresh temporary directory per page (the current directory of every block);
- the Python blocks of a page share one namespace (like a notebook); bash blocks run with
  ``bash -euo pipefail``; both see the running interpreter's ``bin`` directory first on
  ``PATH`` (so ``safemeta`` is the installed console script) and ``MPLBACKEND=Agg``;
- a block is not executed when the line just above its fence is ``<!-- snippet: skip REASON -->``
  (the reason is required: e.g. "minutes long");
- a block preceded by ``<!-- snippet: file NAME -->`` is not executed but written to ``NAME`` in
  the page's directory (for YAML configs that later blocks use);
- other languages (``text``, ``yaml`` without a directive, ...) are shown, not run.
"""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"

#: Pages written and tested elsewhere (their owners' tests run them) or only generated.
NOT_RUN_HERE = {
    "tabular.md",  # the tabular engineer's page
    "ray.md",  # the scale-out engineer's page
    "tutorials/own-task-family.md",  # run by tests/tasks/test_byo.py
}

_FENCE = re.compile(r"^(?P<indent>\s*)```(?P<lang>[\w+-]*)\s*$")
_DIRECTIVE = re.compile(r"^\s*<!--\s*snippet:\s*(?P<kind>skip|file)\s*(?P<arg>.*?)\s*-->\s*$")
RUNNABLE = ("python", "bash")


@dataclasses.dataclass(frozen=True)
class Block:
    """One fenced code block of a page."""

    page: str
    line: int  # 1-based line of the opening fence
    lang: str
    code: str
    directive: str | None  # "skip", "file" or None
    argument: str  # the skip reason or the file name

    @property
    def runs(self) -> bool:
        return self.lang in RUNNABLE and self.directive is None

    def where(self) -> str:
        return f"docs/{self.page}:{self.line}"


def blocks(page: str) -> list[Block]:
    """The fenced code blocks of ``docs/<page>``, with the directive above each."""
    lines = (DOCS / page).read_text(encoding="utf-8").splitlines()
    out: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang = m.group("indent"), m.group("lang")
        j = i + 1
        body = []
        while j < len(lines) and lines[j].strip() != "```":
            body.append(lines[j][len(indent) :] if lines[j].startswith(indent) else lines[j])
            j += 1
        prev = _previous_nonblank(lines, i)
        d = _DIRECTIVE.match(prev) if prev is not None else None
        out.append(
            Block(
                page=page,
                line=i + 1,
                lang=lang,
                code="\n".join(body) + "\n",
                directive=d.group("kind") if d else None,
                argument=d.group("arg") if d else "",
            )
        )
        i = j + 1
    return out


def _previous_nonblank(lines: list[str], i: int) -> str | None:
    for k in range(i - 1, -1, -1):
        if lines[k].strip():
            return lines[k]
    return None


def pages() -> list[str]:
    """Every page under docs/ whose snippets this runner owns (paths relative to docs/)."""
    found = sorted(str(p.relative_to(DOCS)).replace(os.sep, "/") for p in DOCS.rglob("*.md"))
    return [p for p in found if p not in NOT_RUN_HERE and not p.startswith("results/")]


def environment() -> dict[str, str]:
    env = dict(os.environ)
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    env["MPLBACKEND"] = "Agg"
    env.pop("COLUMNS", None)
    return env


def run_page(page: str, workdir: Path, timeout: float = 300.0) -> list[Block]:
    """Run every runnable block of ``page`` in ``workdir``; returns the blocks that ran.

    A failing block raises ``AssertionError`` naming the page and line, with the output.
    """
    namespace: dict = {"__name__": "__snippet__"}
    ran = []
    env = environment()
    old_cwd = Path.cwd()
    os.chdir(workdir)
    saved = {key: os.environ.get(key) for key in ("MPLBACKEND", "PATH")}
    os.environ["MPLBACKEND"] = env["MPLBACKEND"]
    os.environ["PATH"] = env["PATH"]  # so that Python snippets find `safemeta` too
    try:
        for block in blocks(page):
            if block.directive == "file":
                (workdir / block.argument).write_text(block.code, encoding="utf-8")
                continue
            if not block.runs:
                continue
            if block.lang == "python":
                try:
                    exec(compile(block.code, block.where(), "exec"), namespace)
                except Exception as exc:
                    raise AssertionError(
                        f"{block.where()}: python snippet failed: {exc!r}"
                    ) from exc
            else:
                proc = subprocess.run(
                    ["bash", "-euo", "pipefail", "-c", block.code],
                    cwd=workdir,
                    env=env,
                    capture_output=True,
                    text=True,
                    timeout=timeout,
                    stdin=subprocess.DEVNULL,
                )
                if proc.returncode != 0:
                    raise AssertionError(
                        f"{block.where()}: bash snippet exited {proc.returncode}\n"
                        f"--- stdout ---\n{proc.stdout[-4000:]}\n"
                        f"--- stderr ---\n{proc.stderr[-4000:]}"
                    )
            ran.append(block)
    finally:
        os.chdir(old_cwd)
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return ran
