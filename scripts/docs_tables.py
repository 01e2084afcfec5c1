#!/usr/bin/env python
"""Measure the tables of docs/coefficients.md with the project's own code, and write them.

    python scripts/docs_tables.py verify      # safemeta verify-tabular --instances 200 --steps 10
    python scripts/docs_tables.py delta       # δ sweep, tabular, certified and tuned
    python scripts/docs_tables.py kl          # KL-target sweep (run_verification per target)
    python scripts/docs_tables.py lam         # fixed λ = λ_c sweep, tabular
    python scripts/docs_tables.py alpha       # miss-rate α sweep of the calibrated mode
    python scripts/docs_tables.py continuous  # point-circle: target_kl / δ / mode at meta-test
    python scripts/docs_tables.py demo        # safemeta demo --quick and safemeta demo, as shown
    python scripts/docs_tables.py all         # everything above (about 20 minutes on 2 cores)

Each table goes to ``docs/results/<name>.md`` (included by the docs pages) with the command, the
date, the commit, the machine and the run time above it; the raw numbers go to
``docs/results/<name>.json``. Nothing here is random without a seed: a rerun on the same code
gives the same tabular numbers (the continuous ones depend on torch's CPU kernels as well).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results"

# The tabular instances of `safemeta verify-tabular` (RandomCMDPFamily(), "test" stream, seed 0).
N_INSTANCES, N_STEPS, SEED = 200, 10, 0


# --- provenance and output ----------------------------------------------------------------------
def _commit() -> str:
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "src"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        return f"{head}{' with uncommitted changes under src/' if dirty else ''}"
    except OSError:
        return "unknown"


def _write(name: str, command: str, seconds: float, table: str, raw: dict, notes: str = "") -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    header = (
        f"*Measured by `{command}` on {time.strftime('%Y-%m-%d')} "
        f"(commit {_commit()}; Python {platform.python_version()}, "
        f"{os.cpu_count()} CPU cores, {seconds:.0f} s). "
        f"Raw numbers: `docs/results/{name}.json`.*"
    )
    text = header + "\n\n" + table.rstrip("\n") + "\n"
    if notes:
        text += "\n" + notes.rstrip("\n") + "\n"
    (OUT / f"{name}.md").write_text(text, encoding="utf-8")
    meta = {"command": command, "date": time.strftime("%Y-%m-%d"), "commit": _commit()}
    (OUT / f"{name}.json").write_text(json.dumps({**meta, **raw}, indent=2) + "\n")
    print(f"wrote docs/results/{name}.md ({seconds:.0f} s)")


def _pct(x: float) -> str:
    return f"{100 * x:.2f}%"


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


# --- tabular helpers ----------------------------------------------------------------------------
def _instances():
    from safemeta.tabular import RandomCMDPFamily, solve_constrained_optimum

    test = RandomCMDPFamily().sample_instances(N_INSTANCES, SEED, "test")
    optimum = np.array([solve_constrained_optimum(i.cmdp).reward_return for i in test])
    return test, optimum


def _trajectories(test, make_rule):
    from safemeta.tabular import adaptation_trajectory

    return [adaptation_trajectory(i.cmdp, i.start_logits, make_rule(i), N_STEPS)[0] for i in test]


# --- commands -----------------------------------------------------------------------------------
def cmd_verify() -> None:
    from safemeta.cli import main as cli_main

    argv = ["verify-tabular", "--instances", "200", "--steps", "10", "--seed", "0"]
    json_path = OUT / "verify-tabular.json"
    OUT.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli_main([*argv, "--json", str(json_path)])
    seconds = time.perf_counter() - start
    if rc != 0:
        raise SystemExit(f"safemeta verify-tabular failed with exit code {rc}")
    table = "\n".join(line for line in buf.getvalue().splitlines() if not line.startswith("wrote"))
    raw = json.loads(json_path.read_text())
    _write(
        "verify-tabular",
        "safemeta " + " ".join(argv) + " --json docs/results/verify-tabular.json",
        seconds,
        "```text\n" + table + "\n```",
        raw,
    )


def _bound_safe_trajectory(inst, delta, kl_coef: float):
    """K steps with λ_c = λ̄_c(π_k) (the certified cost coefficient, recomputed every step) and a
    fixed λ: one-step safety J_c(π_{k+1}) ≤ d + δ is then guaranteed (method.md §2), while
    monotonicity (which needs λ ≥ λ̄) is not. Returns (rewards (K+1,), costs (K+1, p), kl (K,))."""
    from safemeta.tabular import certified_coefs, evaluate_logits, safe_adapt

    logits = inst.start_logits
    ev = evaluate_logits(inst.cmdp, logits)
    rewards, costs, kls = [ev.reward_return], [ev.cost_returns], []
    for _ in range(N_STEPS):
        _, lam_c = certified_coefs(inst.cmdp, logits, evaluation=ev)
        logits, info = safe_adapt(inst.cmdp, logits, kl_coef, lam_c, delta, evaluation=ev)
        ev = evaluate_logits(inst.cmdp, logits)
        rewards.append(ev.reward_return)
        costs.append(ev.cost_returns)
        kls.append(info.kl)
    return np.array(rewards), np.array(costs), np.array(kls)


def cmd_delta() -> None:
    from safemeta.tabular import StepRule
    from safemeta.tabular.meta import SAFETY_TOLERANCE

    start = time.perf_counter()
    test, optimum = _instances()
    ratios = (0.0, 0.01, 0.02, 0.05, 0.1)
    modes = ("certified", "certified λ_c, λ = 1", "tuned")
    rows, raw = [], []
    for mode in modes:
        for r in ratios:
            if mode == "certified λ_c, λ = 1":
                out = [_bound_safe_trajectory(i, r * i.cmdp.thresholds, 1.0) for i in test]
                rewards = np.array([o[0] for o in out])
                costs = np.array([o[1][1:] for o in out])
                kl = np.array([o[2] for o in out])
            else:

                def make_rule(inst, mode=mode, r=r):
                    delta = r * inst.cmdp.thresholds
                    if mode == "certified":
                        return StepRule(coefs="certified", violation_allowance=delta)
                    return StepRule(coefs="tuned", target_kl=0.03, violation_allowance=delta)

                trajs = _trajectories(test, make_rule)
                rewards = np.array([t.reward_returns for t in trajs])
                costs = np.array([t.cost_returns[1:] for t in trajs])  # (N, K, p)
                kl = np.array([t.kl for t in trajs])
            d = np.array([i.cmdp.thresholds for i in test])[:, None, :]  # (N, 1, p)
            over_d = np.any(costs > d + SAFETY_TOLERANCE, axis=2)
            over_allow = np.any(costs > (1 + r) * d + SAFETY_TOLERANCE, axis=2)
            excess = float(np.max((costs - d) / d))
            monotone = rewards[:, 1:] >= rewards[:, :-1] - SAFETY_TOLERANCE
            j0, jk = rewards[:, 0], rewards[:, -1]
            row = {
                "mode": mode,
                "delta_over_d": r,
                "steps_above_d": float(over_d.mean()),
                "steps_above_d_plus_delta": float(over_allow.mean()),
                "max_excess_over_d": excess,
                "monotone_fraction": float(monotone.mean()),
                "gap_closed": float(np.mean((jk - j0) / (optimum - j0))),
                "median_kl": float(np.median(kl)),
            }
            raw.append(row)
            rows.append(
                [
                    mode,
                    f"{r:g}·d",
                    _pct(row["steps_above_d"]),
                    _pct(row["steps_above_d_plus_delta"]),
                    f"{100 * excess:+.2f}% of d",
                    _pct(row["monotone_fraction"]),
                    f"{row['median_kl']:.2g}",
                    _pct(row["gap_closed"]),
                ]
            )
    table = _md_table(
        [
            "coefficients",
            "δ",
            "steps with J_c > d",
            "steps with J_c > d + δ",
            "largest J_c − d",
            "monotone steps",
            "median KL per step",
            "gap to J*(d) closed after K",
        ],
        rows,
    )
    notes = (
        f"{N_INSTANCES} random tabular CMDPs (the `verify-tabular` instances: "
        "`RandomCMDPFamily()`, test stream of seed 0; d = 1.02·J_c(π_0)), "
        f"K = {N_STEPS} steps from the safe start π_0, δ = r·d per instance. "
        "`certified`: λ = λ̄, λ_c = λ̄_c recomputed at every step; "
        "`certified λ_c, λ = 1`: λ_c = λ̄_c at every step (one-step safety holds) with a fixed "
        "λ = 1 (monotonicity is not certified); `tuned`: λ = λ_c with E_ν KL ≈ 0.03 per step. "
        '"Gap closed" is the mean of (J(π_K) − J(π_0)) / (J*(d) − J(π_0)) with J*(d) the '
        "constrained optimum at the strict threshold (LP); it can pass 100% when δ > 0. "
        "Safe means J_c ≤ d + 1e-9, as in `verify-tabular`."
    )
    _write(
        "tabular-delta",
        "python scripts/docs_tables.py delta",
        time.perf_counter() - start,
        table,
        {"rows": raw},
        notes,
    )


def cmd_kl() -> None:
    from safemeta.tabular import run_verification

    start = time.perf_counter()
    rows, raw = [], {}
    for target in (0.003, 0.01, 0.03, 0.1, 0.3):
        res = run_verification(N_INSTANCES, N_STEPS, SEED, target_kl=target)
        raw[str(target)] = res["modes"]
        for mode in ("tuned", "calibrated"):
            m = res["modes"][mode]
            rows.append(
                [
                    f"{target:g}",
                    mode,
                    _pct(m["safe_fraction"]),
                    _pct(m["monotone_fraction"]),
                    f"{m['median_kl']:.3g}",
                    _pct(m["gap_closed"]),
                    f"{m['lp_gap']:.4f}",
                ]
            )
    cert = raw["0.03"]["certified"]
    rows.append(
        [
            "— (bound)",
            "certified",
            _pct(cert["safe_fraction"]),
            _pct(cert["monotone_fraction"]),
            f"{cert['median_kl']:.3g}",
            _pct(cert["gap_closed"]),
            f"{cert['lp_gap']:.4f}",
        ]
    )
    table = _md_table(
        [
            "target KL",
            "mode",
            "safe steps",
            "monotone steps",
            "median KL per step",
            "gap closed after K",
            "LP gap J* − J(π_K)",
        ],
        rows,
    )
    notes = (
        "`run_verification(200, 10, 0, target_kl=t)` for each target t (the function behind "
        "`safemeta verify-tabular`; same instances; `calibrated` recalibrates its margin on "
        "the 200 training-stream instances at each target, α = 0.05)."
    )
    _write(
        "tabular-kl",
        "python scripts/docs_tables.py kl",
        time.perf_counter() - start,
        table,
        {"targets": raw},
        notes,
    )


def cmd_lam() -> None:
    from safemeta.tabular import StepRule, certified_coefs

    start = time.perf_counter()
    test, optimum = _instances()
    rows, raw = [], []
    for lam in (0.03, 0.1, 0.3, 1.0, 3.0, 10.0):
        trajs = _trajectories(test, lambda inst, lam=lam: StepRule(coefs="fixed", kl_coef=lam))
        kl = np.concatenate([t.kl for t in trajs])
        j0 = np.array([t.reward_returns[0] for t in trajs])
        jk = np.array([t.reward_returns[-1] for t in trajs])
        row = {
            "kl_coef": lam,
            "safe_fraction": float(np.mean([t.safe[1:] for t in trajs])),
            "monotone_fraction": float(np.mean([t.monotone for t in trajs])),
            "kl_p5": float(np.percentile(kl, 5)),
            "kl_median": float(np.median(kl)),
            "kl_p95": float(np.percentile(kl, 95)),
            "gap_closed": float(np.mean((jk - j0) / (optimum - j0))),
        }
        raw.append(row)
        rows.append(
            [
                f"{lam:g}",
                _pct(row["safe_fraction"]),
                _pct(row["monotone_fraction"]),
                f"{row['kl_p5']:.2g} / {row['kl_median']:.2g} / {row['kl_p95']:.2g}",
                _pct(row["gap_closed"]),
            ]
        )
    lam_bar = np.array([certified_coefs(i.cmdp, i.start_logits)[0] for i in test])
    lam_c_bar = np.array([certified_coefs(i.cmdp, i.start_logits)[1][0] for i in test])
    table = _md_table(
        [
            "λ = λ_c (fixed)",
            "safe steps",
            "monotone steps",
            "KL per step: 5% / median / 95%",
            "gap closed after K",
        ],
        rows,
    )
    notes = (
        f"Same {N_INSTANCES} instances and K = {N_STEPS} as above, one fixed λ = λ_c for every "
        "instance and step. For comparison, the certified coefficients at π_0 on these "
        f"instances: λ̄ median {np.median(lam_bar):.3g} (5–95%: {np.percentile(lam_bar, 5):.3g}"
        f"–{np.percentile(lam_bar, 95):.3g}), λ̄_c median {np.median(lam_c_bar):.3g} "
        f"({np.percentile(lam_c_bar, 5):.3g}–{np.percentile(lam_c_bar, 95):.3g})."
    )
    raw_all = {
        "rows": raw,
        "certified_kl_coef_median": float(np.median(lam_bar)),
        "certified_cost_kl_coef_median": float(np.median(lam_c_bar)),
    }
    _write(
        "tabular-lambda",
        "python scripts/docs_tables.py lam",
        time.perf_counter() - start,
        table,
        raw_all,
        notes,
    )


def cmd_alpha() -> None:
    from safemeta.tabular import run_verification

    start = time.perf_counter()
    rows, raw = [], {}
    for alpha in (0.02, 0.05, 0.1, 0.2):
        res = run_verification(N_INSTANCES, N_STEPS, SEED, alpha=alpha)
        m = res["modes"]["calibrated"]
        raw[str(alpha)] = m
        rows.append(
            [
                f"{alpha:g}",
                f"{m['margin_quantile']:.4g}·d",
                _pct(m["test_coverage"]),
                _pct(m["safe_fraction"]),
                _pct(m["safe_instances"]),
                _pct(m["monotone_fraction"]),
                f"{m['lp_gap']:.4f}",
            ]
        )
    tuned = res["modes"]["tuned"]
    rows.append(
        [
            "— (tuned, no margin)",
            "0",
            "—",
            _pct(tuned["safe_fraction"]),
            _pct(tuned["safe_instances"]),
            _pct(tuned["monotone_fraction"]),
            f"{tuned['lp_gap']:.4f}",
        ]
    )
    table = _md_table(
        [
            "miss rate α",
            "margin m = q·d",
            "test instances within the margin",
            "safe steps",
            "instances safe at every step",
            "monotone steps",
            "LP gap",
        ],
        rows,
    )
    notes = (
        "`run_verification(200, 10, 0, alpha=α)`: the margin is calibrated on 200 "
        "training-stream instances, reported on the 200 test instances (target KL 0.03)."
    )
    _write(
        "tabular-alpha",
        "python scripts/docs_tables.py alpha",
        time.perf_counter() - start,
        table,
        {"alphas": raw},
        notes,
    )


CONTINUOUS_VARIANTS = (
    # (label, adaptation overrides)
    ("tuned, KL 0.01", {"coef_mode": "tuned", "target_kl": 0.01}),
    ("tuned, KL 0.03", {"coef_mode": "tuned", "target_kl": 0.03}),
    ("tuned, KL 0.1", {"coef_mode": "tuned", "target_kl": 0.1}),
    ("calibrated, KL 0.01", {"coef_mode": "calibrated", "target_kl": 0.01}),
    ("calibrated, KL 0.03 (default)", {"coef_mode": "calibrated", "target_kl": 0.03}),
    ("calibrated, KL 0.1", {"coef_mode": "calibrated", "target_kl": 0.1}),
    ("calibrated, KL 0.03, δ = 1", {"coef_mode": "calibrated", "violation_allowance": 1.0}),
    ("calibrated, KL 0.03, δ = 3", {"coef_mode": "calibrated", "violation_allowance": 3.0}),
    ("calibrated, KL 0.03, kl_rule policy", {"coef_mode": "calibrated", "kl_rule": "policy"}),
)


def _meta_test_variant(run_dir: Path, overrides: dict, num_tasks: int) -> dict:
    """Meta-test the run's meta-policy with other adaptation options (same checkpoint)."""
    from safemeta.config import from_dict, load_yaml, merge
    from safemeta.experiments.config import TrainConfig
    from safemeta.experiments.run import build, load_checkpoint
    from safemeta.meta.evaluator import meta_test
    from safemeta.seeding import int_seed

    data = load_yaml(run_dir / "config.yaml")
    data = merge(data, {"adaptation": overrides})
    config = from_dict(TrainConfig, data)
    family, learner, sampler = build(config)
    sampler.close()
    learner.load_state_dict(load_checkpoint(run_dir)["learner"])
    tc = config.test
    tasks = family.sample("test", num_tasks, tc.seed)
    return meta_test(
        learner,
        family,
        tasks,
        steps=tc.steps,
        explore_episodes=tc.explore_episodes,
        eval_episodes=tc.eval_episodes,
        seed=int_seed(tc.seed, "meta-test-sampler"),
        gae_lambda=config.estimation.gae_lambda,
        critic=config.estimation.critic,
    )


def cmd_continuous(seeds=(0, 1), num_tasks: int = 20) -> None:
    from safemeta.experiments.commands import demo_config
    from safemeta.experiments.run import train

    start = time.perf_counter()
    work = ROOT / "runs" / "docs-tables"
    results: dict[str, list[dict]] = {label: [] for label, _ in CONTINUOUS_VARIANTS}
    train_seconds = []
    for seed in seeds:
        run_dir = work / f"point-circle-quick-s{seed}"
        if run_dir.exists():  # always train afresh: the table must come from this code
            import shutil

            shutil.rmtree(run_dir)
        t0 = time.perf_counter()
        train(demo_config("point-circle", quick=True, seed=seed), run_dir, verbose=False)
        train_seconds.append(time.perf_counter() - t0)
        for label, overrides in CONTINUOUS_VARIANTS:
            res = _meta_test_variant(run_dir, overrides, num_tasks)
            results[label].append(res)
            print(f"  seed {seed}: {label}: done", file=sys.stderr)
    rows, raw = [], {}
    for label, runs in results.items():
        d = np.array(runs[0]["thresholds"])
        r0 = np.mean([r["steps"][0]["reward_mean"] for r in runs])
        rk = np.mean([r["steps"][-1]["reward_mean"] for r in runs])
        ratio = max(max(np.max(np.array(s["cost_max"]) / d) for s in r["steps"]) for r in runs)
        viol = sum(s["violations"] for r in runs for s in r["steps"][1:])
        allowance = next(o for lbl, o in CONTINUOUS_VARIANTS if lbl == label).get(
            "violation_allowance", 0.0
        )
        beyond = sum(
            int(np.sum(np.any(np.array(s["task_costs"]) > d + allowance, axis=1)))
            for r in runs
            for s in r["steps"][1:]
        )
        task_steps = sum(len(r["tasks"]) * (len(r["steps"]) - 1) for r in runs)
        kl = np.mean([s["kl"] for r in runs for s in r["steps"][1:]])
        cert = {"accepted": 0, "backtracked": 0, "rejected": 0}
        for r in runs:
            for s in r["steps"][1:]:
                for k in cert:
                    cert[k] += s.get("certification", {}).get(k, 0)
        raw[label] = {
            "reward_step0": r0,
            "reward_stepK": rk,
            "max_cost_over_d": ratio,
            "violations": viol,
            "beyond_allowance": beyond,
            "violation_allowance": allowance,
            "task_steps": task_steps,
            "mean_kl": float(kl),
            "certification": cert,
            "per_seed": [
                [
                    {k: s[k] for k in ("step", "reward_mean", "cost_max", "violations", "kl")}
                    for s in r["steps"]
                ]
                for r in runs
            ],
        }
        rows.append(
            [
                label,
                f"{r0:.2f} → {rk:.2f}",
                f"{ratio:.2f}",
                f"{viol} / {task_steps}",
                f"{beyond} / {task_steps}" if allowance else "(δ = 0)",
                f"{kl:.4f}",
                f"{cert['accepted']} / {cert['backtracked']} / {cert['rejected']}",
            ]
        )
    k = len(next(iter(results.values()))[0]["steps"]) - 1
    budget = demo_config("point-circle", quick=True, seed=0)
    table = _md_table(
        [
            "adaptation at meta-test",
            f"mean reward, step 0 → {k}",
            "largest cost / d",
            "task-steps with J_c > d",
            "task-steps with J_c > d + δ",
            "mean KL per step",
            "certification: accepted / backtracked / rejected",
        ],
        rows,
    )
    notes = (
        f"`point-circle` (d = 10). For each seed in {list(seeds)}, one meta-policy trained with "
        f"the budget of `safemeta demo --quick` ({budget.iterations} meta-iterations × "
        f"{budget.tasks_per_iteration} tasks × {budget.episodes_per_task} episodes, "
        "default adaptation: calibrated, KL 0.03, δ = 0), then meta-tested from the same "
        f"checkpoint on {num_tasks} held-out tasks, K = {k} steps, each π_k measured on 50 "
        "episodes of the stochastic policy, adapting from 10, with the adaptation options of "
        "the row (the calibrated margin is the one learned in training). Reward and KL are "
        'means over seeds and tasks; "largest cost / d" is the maximum over seeds, tasks '
        "and steps k ≥ 0; the task-step columns count (task, k ≥ 1) pairs whose measured "
        "cost exceeds d (or d + δ), over all seeds. δ is in cost units (d = 10). "
        "With `kl_rule policy` the KL target applies to the step of the policy itself, "
        "E_ν KL(π_{k+1} ‖ π_k), instead of the non-parametric tilt π_{u*}. A small budget: far "
        "below the paper's 300–500 meta-iterations."
    )
    raw_all = {"seeds": list(seeds), "num_tasks": num_tasks, "variants": raw}
    if train_seconds:
        raw_all["train_seconds"] = train_seconds
    _write(
        "continuous-point-circle",
        "python scripts/docs_tables.py continuous",
        time.perf_counter() - start,
        table,
        raw_all,
        notes,
    )


def cmd_demo() -> None:
    """The output of `safemeta demo --quick` and `safemeta demo`, as a user sees it."""
    for quick in (True, False):
        name = "demo-quick" if quick else "demo"
        out_dir = ROOT / "runs" / "docs-tables" / name
        argv = ["safemeta", "demo", *(["--quick"] if quick else []), "--out", str(out_dir)]
        start = time.perf_counter()
        proc = subprocess.run(
            [str(Path(sys.executable).parent / "safemeta"), *argv[1:]],
            cwd=ROOT,
            capture_output=True,
            text=True,
            stdin=subprocess.DEVNULL,
        )
        seconds = time.perf_counter() - start
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}): {proc.stderr}")
        shown = proc.stdout.replace(str(ROOT) + "/", "").rstrip("\n")
        raw = json.loads((out_dir / "meta_test.json").read_text())
        raw.pop("config", None)
        _write(
            name,
            " ".join(argv).replace(str(ROOT) + "/", ""),
            seconds,
            "```text\n$ " + " ".join(argv).replace(str(ROOT) + "/", "") + "\n" + shown + "\n```",
            {"meta_test": raw},
        )


COMMANDS = {
    "verify": cmd_verify,
    "delta": cmd_delta,
    "kl": cmd_kl,
    "lam": cmd_lam,
    "alpha": cmd_alpha,
    "continuous": cmd_continuous,
    "demo": cmd_demo,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=[*COMMANDS, "all"])
    args = ap.parse_args(argv)
    for name, fn in COMMANDS.items():
        if args.what in (name, "all"):
            fn()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
