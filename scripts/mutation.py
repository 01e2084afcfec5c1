"""Mutation testing of the safety-critical code with mutmut 3, file by file (``make mutation``).

    python scripts/mutation.py [FILE ...] [--max-children N] [--json OUT] [--keep] [--list]

For every FILE (default: every module of ``src/safemeta/adaptation/``, its ``dual/`` package
included, ``src/safemeta/meta/``, ``src/safemeta/rollouts/estimate.py`` and ``split.py``) a
scratch copy of the repository's ``src/``, ``tests/`` and ``pyproject.toml`` is made under
``mutants-work/<file>/`` (git-ignored), with the ``[tool.mutmut]`` section of ``pyproject.toml``
narrowed to that file (``only_mutate``) and to a fast test selection for it
(``pytest_add_cli_args_test_selection``, the table ``TESTS`` below); ``mutmut run`` there
mutates the file (mutmut copies the tree again into ``mutants/``), runs the covering tests of
every mutant, and the script prints killed / total per file: killed includes timeouts, as in
mutmut's own score; "no tests" mutants (code no selected test runs) count as not killed.
Per-mutant outcomes go to the JSON (``--json``, default ``mutants-work/mutation.json``), so
surviving mutants can be read with ``mutmut show NAME`` in the scratch directory (kept with
``--keep``).

A full run is slow on 2 cores (minutes to an hour per file): pass the files you changed.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "mutants-work"
TARGET_DIRS = ("src/safemeta/adaptation", "src/safemeta/adaptation/dual", "src/safemeta/meta")
TARGET_FILES = ("src/safemeta/rollouts/estimate.py", "src/safemeta/rollouts/split.py")
#: The modules of rule ``dual`` (the package that was ``adaptation/dual.py``).
DUAL = tuple(
    f"src/safemeta/adaptation/dual/{m}.py"
    for m in (
        "config",
        "state",
        "natural",
        "tilt",
        "candidate",
        "plug_in",
        "high_confidence",
        "importance_data",
        "step",
    )
)
#: Files that must reach the issue-10 target (≥ 80% of mutants killed).
TARGETED = (
    *DUAL,
    "src/safemeta/rollouts/split.py",
    "src/safemeta/adaptation/dual_math.py",
    "src/safemeta/meta/safe_meta_dual.py",
    "src/safemeta/meta/calibration.py",
    "src/safemeta/meta/evaluator.py",
    "src/safemeta/meta/verdicts.py",  # with fallback.py: parts of evaluator.py before issue 18
    "src/safemeta/meta/fallback.py",
)
TARGET_SCORE = 0.8

_A, _M = "tests/adaptation/", "tests/meta/"
#: The fast test selection of each file (globs; missing ones are skipped).
_DUAL_TESTS = [
    _A + "test_dual_step.py",
    _A + "test_batched.py",
    _A + "test_sample_dual_vs_tabular.py",
    _A + "test_certificate*.py",
    _A + "test_importance*.py",
    _A + "test_dual_high_confidence.py",
    _A + "test_dual_previous_batch.py",
    _A + "test_dual_fixed_natural.py",
    _A + "test_dual_config.py",
    _M + "test_dual_step_certificate.py",
]
TESTS: dict[str, list[str]] = {
    **dict.fromkeys(DUAL, _DUAL_TESTS),
    "src/safemeta/rollouts/split.py": _DUAL_TESTS,
    "src/safemeta/adaptation/dual_math.py": [
        _A + "test_dual_math.py",
        _A + "test_sample_dual_vs_tabular.py",
        _A + "test_dual_step.py",
        _M + "test_dual_step_certificate.py",
    ],
    "src/safemeta/adaptation/certificate.py": [
        _A + "test_certificate*.py",
        _A + "test_importance*.py",
        _A + "test_dual_high_confidence.py",
        _A + "test_dual_step.py",
        _M + "test_dual_step_certificate.py",
    ],
    "src/safemeta/adaptation/base.py": [_A + "*.py", _M + "test_dual_step_certificate.py"],
    "src/safemeta/meta/safe_meta_dual.py": [
        _M + "test_safe_meta_dual.py",
        _M + "test_evaluator.py",
    ],
    "src/safemeta/meta/calibration.py": [_M + "test_calibration.py", _M + "test_safe_meta_dual.py"],
    "src/safemeta/meta/evaluator.py": [_M + "test_evaluator.py"],
    "src/safemeta/meta/verdicts.py": [_M + "test_evaluator.py", _M + "test_evaluator_decide.py"],
    "src/safemeta/meta/fallback.py": [_M + "test_evaluator.py", "tests/deploy/test_fallback.py"],
    "src/safemeta/meta/safety_warnings.py": [_M + "test_safety_warnings.py"],
    "src/safemeta/meta/base.py": [_M + "*.py"],
    "src/safemeta/rollouts/estimate.py": ["tests/rollouts/test_rollouts_estimate.py"],
    "src/safemeta/adaptation/batched.py": [_A + "test_batched.py"],
    "src/safemeta/policies/batched.py": [_A + "test_batched.py"],
}
_BASELINE_RULE_TESTS = [_A + "test_baseline_rules.py"]
_BASELINE_LEARNER_TESTS = [_M + "test_learners.py", _M + "test_maml.py", _M + "test_meta_cpo.py"]


def targets() -> list[str]:
    files = [
        str(p.relative_to(ROOT))
        for d in TARGET_DIRS
        for p in sorted((ROOT / d).glob("*.py"))
        if p.name != "__init__.py"
    ]
    return files + list(TARGET_FILES)


def tests_for(file: str) -> list[str]:
    if file in TESTS:
        pats = TESTS[file]
    elif file.startswith("src/safemeta/adaptation/"):
        pats = _BASELINE_RULE_TESTS
    elif file.startswith("src/safemeta/meta/"):
        pats = _BASELINE_LEARNER_TESTS
    else:
        pats = []
    out: list[str] = []
    for pat in pats:
        for hit in sorted(glob.glob(str(ROOT / pat))):
            rel = str(Path(hit).relative_to(ROOT))
            if rel not in out and not rel.endswith("conftest.py"):
                out.append(rel)
    return out


def _toml_list(items) -> str:
    return "[" + ", ".join(json.dumps(str(x)) for x in items) + "]"


def _pyproject_for(file: str, tests: list[str]) -> str:
    """The repository's pyproject.toml with its [tool.mutmut] section replaced."""
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    text = re.sub(r"(?ms)^\[tool\.mutmut\]\n.*?(?=^\[|\Z)", "", text)
    section = (
        "[tool.mutmut]\n"
        'source_paths = ["src"]\n'
        f"only_mutate = {_toml_list([file])}\n"
        f"pytest_add_cli_args_test_selection = {_toml_list(tests)}\n"
        'pytest_add_cli_args = ["-x", "-p", "no:cacheprovider", "-p", "no:randomly", "-q"]\n'
        "use_git_change_detection = false\n"
        "timeout_multiplier = 5.0\n"
        "timeout_constant = 10.0\n"
    )
    return text.rstrip() + "\n\n" + section


def _slug(file: str) -> str:
    return file.replace("src/safemeta/", "").replace("/", "__").removesuffix(".py")


def _results(work: Path, file: str) -> dict:
    """Per-mutant exit codes from mutmut's .meta file, and the counts."""
    meta = work / "mutants" / (file + ".meta")
    if not meta.exists():
        return {"error": f"mutmut wrote no results ({meta.name} missing); see the log"}
    data = json.loads(meta.read_text())
    codes = data.get("exit_code_by_key", {})
    status = {}
    for name, code in codes.items():
        if code in (1, 3):
            status[name] = "killed"
        elif code in (36, 24, -24, 152, 255):
            status[name] = "timeout"
        elif code == 0:
            status[name] = "survived"
        elif code in (5, 33):
            status[name] = "no tests"
        elif code is None:
            status[name] = "not checked"
        elif code == 34:
            status[name] = "skipped"
        else:
            status[name] = f"suspicious ({code})"
    counted = {k: v for k, v in status.items() if v not in ("skipped",)}
    killed = sum(v in ("killed", "timeout") for v in counted.values())
    total = len(counted)
    return {
        "killed": killed,
        "total": total,
        "score": killed / total if total else None,
        "survived": sorted(k for k, v in status.items() if v == "survived"),
        "no_tests": sorted(k for k, v in status.items() if v == "no tests"),
        "other": {
            k: v
            for k, v in status.items()
            if v not in ("killed", "timeout", "survived", "no tests")
        },
    }


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson interval of a proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _all_mutant_names(work: Path, file: str, mutmut: str, env: dict, log) -> list[str]:
    """Generate the mutants (and mutmut's test statistics) without running any: a run filtered on
    a name that matches nothing stops right after, leaving the names in the .meta file."""
    subprocess.run(
        [mutmut, "run", "--max-children", "1", "__no_such_mutant__"],
        cwd=work,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    meta = work / "mutants" / (file + ".meta")
    if not meta.exists():
        return []
    return sorted(json.loads(meta.read_text()).get("exit_code_by_key", {}))


def run_file(
    file: str,
    max_children: int,
    keep: bool,
    sample: int = 0,
    seed: int = 0,
    functions: tuple[str, ...] = (),
) -> dict:
    tests = tests_for(file)
    work = WORK / _slug(file)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    shutil.copytree(ROOT / "src", work / "src", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(
        ROOT / "tests", work / "tests", ignore=shutil.ignore_patterns("__pycache__", ".hypothesis")
    )
    (work / "pyproject.toml").write_text(_pyproject_for(file, tests), encoding="utf-8")
    if not tests:
        return {"file": file, "tests": [], "error": "no test selection for this file"}
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")
    mutmut = shutil.which("mutmut", path=str(Path(sys.executable).parent)) or "mutmut"
    t0 = time.perf_counter()
    log = work / "mutmut.log"
    names: list[str] = []
    every: list[str] = []
    with open(log, "w", encoding="utf-8") as fh:
        if sample or functions:
            import random

            every = _all_mutant_names(work, file, mutmut, env, fh)
            if functions:  # mutmut names a mutant of f as ...x_<f>__mutmut_<i>
                every = [n for n in every if any(f"x_{f}__mutmut_" in n for f in functions)]
            names = every
            if sample:
                names = sorted(random.Random(seed).sample(every, min(sample, len(every))))
        proc = subprocess.run(
            [mutmut, "run", "--max-children", str(max_children), *names],
            cwd=work,
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
    res = _results(work, file)
    if (
        "error" not in res
        and proc.returncode != 0
        and "failed to collect stats" in log.read_text(encoding="utf-8", errors="replace")
    ):
        res = {"error": "mutmut's clean run failed: a selected test fails on the unmutated code"}
    if (sample or functions) and "error" not in res:
        # counts over the sampled mutants only, with a 95% interval for the whole file
        meta = json.loads((work / "mutants" / (file + ".meta")).read_text())["exit_code_by_key"]
        picked = {k: meta.get(k) for k in names}
        killed = sum(c in (1, 3, 36, 24, -24, 152, 255) for c in picked.values())
        res.update(
            {
                "functions": list(functions),
                "mutants_in_file": len(every),
                "sampled": len(names),
                "killed": killed,
                "total": len(names),
                "score": killed / len(names) if names else None,
                "interval95": _wilson(killed, len(names)),
                "survived": sorted(k for k, c in picked.items() if c == 0),
                "no_tests": sorted(k for k, c in picked.items() if c in (5, 33)),
                "other": {k: c for k, c in picked.items() if c not in (0, 1, 3, 5, 33)},
            }
        )
    out = {
        "file": file,
        "tests": tests,
        "seconds": round(time.perf_counter() - t0, 1),
        "mutmut_exit": proc.returncode,
        **res,
    }
    if not keep and "error" not in out:
        shutil.rmtree(work / "mutants", ignore_errors=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="*", help="files to mutate (default: every target)")
    ap.add_argument("--max-children", type=int, default=2, help="parallel mutant runs (2)")
    ap.add_argument("--json", default=str(WORK / "mutation.json"), help="results JSON")
    ap.add_argument("--keep", action="store_true", help="keep each scratch mutants/ directory")
    ap.add_argument("--list", action="store_true", help="print the files and their tests only")
    ap.add_argument(
        "--sample",
        type=int,
        default=0,
        metavar="N",
        help="run only N mutants per file, drawn at random (seed --seed); the score is then an "
        "estimate with a 95%% interval",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of --sample")
    ap.add_argument(
        "--functions",
        default="",
        metavar="F,G,...",
        help="mutate only these functions of the file (names as in the source, comma-separated; "
        "e.g. the code a change added)",
    )
    args = ap.parse_args(argv)
    files = [str(Path(f)) for f in args.files] or targets()
    for f in files:
        if not (ROOT / f).is_file():
            print(f"mutation: no such file {f}", file=sys.stderr)
            return 2
    if args.list:
        for f in files:
            print(f, " ".join(tests_for(f)))
        return 0
    WORK.mkdir(exist_ok=True)
    previous = {}
    if Path(args.json).exists():  # keep the other files' results of earlier runs
        try:
            previous = {r["file"]: r for r in json.loads(Path(args.json).read_text())["files"]}
        except (ValueError, KeyError, TypeError):
            previous = {}
    results = dict(previous)
    for f in files:
        print(f"mutation: {f} ({', '.join(tests_for(f)) or 'no tests'}) ...", flush=True)
        funcs = tuple(x for x in args.functions.split(",") if x)
        r = run_file(f, args.max_children, args.keep, args.sample, args.seed, funcs)
        results[f] = r
        Path(args.json).write_text(json.dumps({"files": list(results.values())}, indent=1))
        if "error" in r:
            print(f"  {r['error']}", flush=True)
        else:
            if "sampled" in r:
                lo, hi = r["interval95"]
                only = f" (only {', '.join(r['functions'])})" if r.get("functions") else ""
                print(
                    f"  {r['sampled']} of {r['mutants_in_file']} mutants{only}: "
                    f"95% interval {100 * lo:.0f}-{100 * hi:.0f}%",
                    flush=True,
                )
            print(
                f"  {r['killed']}/{r['total']} killed ({100 * (r['score'] or 0):.1f}%), "
                f"{len(r['survived'])} survived, {len(r['no_tests'])} without tests, "
                f"{r['seconds']:.0f} s",
                flush=True,
            )
    print()
    print(f"{'file':<44} {'killed/total':>13} {'score':>7}  target")
    worst = 0
    for f, r in sorted(results.items()):
        if "error" in r:
            print(f"{f:<44} {'—':>13} {'—':>7}  {r['error']}")
            continue
        score = r["score"] or 0.0
        goal = ""
        if f in TARGETED:
            goal = "met" if score >= TARGET_SCORE else f"NOT met (< {TARGET_SCORE:.0%})"
            worst |= score < TARGET_SCORE
        note = f"  (a sample of {r['mutants_in_file']})" if "sampled" in r else ""
        if r.get("functions"):
            note = f"  (only {', '.join(r['functions'])})"
        print(f"{f:<44} {r['killed']:>6}/{r['total']:<6} {100 * score:>6.1f}%  {goal}{note}")
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
