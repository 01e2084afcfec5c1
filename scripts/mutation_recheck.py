"""Re-run the surviving mutants of a ``scripts/mutation.py --keep`` run against new tests.

    python scripts/mutation_recheck.py mutants-work/<file>/mutants mutants-work/mutation.json \
        tests/adaptation/test_new.py [more test files] [--json OUT]

Copy the new test files into ``<scratch>/tests/`` first (the mutated tree runs its own copy).
Each survivor is activated in this one process through mutmut's trampoline
(``set_mutant_under_test``) and the given tests run with ``pytest -x``; a failing run kills it.
Much faster than a new ``mutmut run`` for a handful of test files; it checks only the files given.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scratch", type=Path, help="the mutated tree (mutants-work/<file>/mutants)")
    ap.add_argument("results", type=Path, help="scripts/mutation.py's JSON (its survivors)")
    ap.add_argument("tests", nargs="+", help="test files, relative to the scratch tree")
    ap.add_argument("--json", type=Path, help="write {mutant: pytest exit code} here")
    args = ap.parse_args(argv)
    survivors = [m for f in json.loads(args.results.read_text())["files"] for m in f["survived"]]
    os.chdir(args.scratch)
    sys.path.insert(0, "src")
    import pytest
    from mutmut.mutation import trampoline

    cli = ["-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly", "-o", "addopts=", *args.tests]
    trampoline.set_mutant_under_test("")
    if pytest.main(cli) != 0:
        print("the tests fail without a mutant: fix them first", file=sys.stderr)
        return 2
    codes = {}
    for name in survivors:
        trampoline.set_mutant_under_test(name)
        codes[name] = int(pytest.main(cli))
    trampoline.set_mutant_under_test("")
    killed = sum(1 for c in codes.values() if c != 0)
    print(f"killed by {', '.join(args.tests)}: {killed} of {len(survivors)} survivors")
    if args.json:
        args.json.write_text(json.dumps(codes, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
