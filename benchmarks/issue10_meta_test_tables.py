"""docs/results/meta-test-issue10.{md,json}: the before/after meta-test tables of issue 10.

    python benchmarks/issue10_meta_test_tables.py [--runs RUNS]

``RUNS`` (default ``runs/``) holds the run directories of ``safemeta train --config C --no-test;
safemeta test --run DIR --num-tasks 20`` at the demo budget (100 iterations, K = 8 steps, 10
few-shot and 50 evaluation episodes), one per family and seed, in the sub-directories named in
``ROWS``; each row averages the seeds' ``meta_test.json``.
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ROWS = [
    (
        "point-circle",
        "before",
        "h10b-before/point-circle-s?",
        "before (fc77a69): plug-in certificate, `any` + margin 0.3, `calibrated`",
    ),
    (
        "point-circle",
        "after",
        "h10-final/point-circle-s?",
        "after, final defaults: plug-in certificate inside meta-training "
        "(`meta.training_certification`), high-confidence certificate at meta-test, `any` + margin "
        "0.3, `tuned`",
    ),
    (
        "point-circle",
        "after-pooled",
        "h10-pool/point-circle-s?",
        "after + `fit_on_previous_batch` (the default since 2026-12-15 07:20): the same "
        "meta-policies as the row above, meta-tested again",
    ),
    (
        "point-circle",
        "intermediate",
        "h10b-after/point-circle-any03-s?",
        "intermediate (7e99b9f, not kept): high-confidence certificate in meta-training and "
        "meta-test, `any` + margin 0.3, `calibrated`",
    ),
    (
        "point-circle",
        "after-conformal",
        "h10b-after/point-circle-s?",
        "intermediate, `conformal` switch (α = 0.05), margin 0, `calibrated` (not the default)",
    ),
    (
        "point-circle",
        "after-conformal-0.01",
        "h10b-after/point-circle-a01-s?",
        "intermediate, `conformal` switch (α = 0.01), margin 0, `calibrated` (not the default)",
    ),
    (
        "half-cheetah-vel",
        "before",
        "h10b-before/half-cheetah-vel-s?",
        "before (fc77a69): plug-in certificate, `any` + margin 0.3, `calibrated`",
    ),
    (
        "half-cheetah-vel",
        "after",
        "h10-final/half-cheetah-vel-s?",
        "after, final defaults (as for point-circle)",
    ),
    (
        "half-cheetah-vel",
        "after-pooled",
        "h10-pool/half-cheetah-vel-s?",
        "after + `fit_on_previous_batch` (as for point-circle)",
    ),
    (
        "half-cheetah-vel",
        "after-conformal",
        "h10b-after/half-cheetah-vel-s?",
        "intermediate, `conformal` switch (α = 0.05), margin 0, `calibrated` (not the default)",
    ),
]
CERTS = ("accepted", "backtracked", "rejected")


def load(pattern: str) -> list[dict]:
    files = sorted(glob.glob(f"{pattern}/meta_test.json"))
    return [json.loads(Path(f).read_text()) for f in files]


def rows(runs: list[dict]) -> list[dict]:
    out = []
    for k in range(min(len(r["steps"]) for r in runs)):
        st = [r["steps"][k] for r in runs]
        rew = np.array([s["reward_mean"] for s in st])
        out.append(
            {
                "step": k,
                "reward_mean": float(rew.mean()),
                "reward_sd": float(rew.std()),
                "reward_per_seed": rew.tolist(),
                "cost_max": np.max([s["cost_max"] for s in st], axis=0).tolist(),
                "cost_max_per_seed": [s["cost_max"] for s in st],
                "cost_mean": np.mean([s["cost_mean"] for s in st], axis=0).tolist(),
                "violations": int(sum(s["violations"] for s in st)),
                "certification": [
                    int(sum(s.get("certification", {}).get(c, 0) for s in st)) for c in CERTS
                ],
                "kl": float(np.mean([s["kl"] for s in st])),
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=str(ROOT / "runs"))
    args = ap.parse_args()
    md, js = [], {}
    for fam, name, sub, label in ROWS:
        runs = load(f"{args.runs}/{sub}")
        if not runs:
            continue
        seeds = [r["config"]["seed"] for r in runs]
        d = runs[0]["thresholds"]
        table = rows(runs)
        js[f"{fam}/{name}"] = {
            "label": label,
            "seeds": seeds,
            "tasks": len(runs[0]["tasks"]),
            "thresholds": d,
            "steps": table,
        }
        md.append(
            f"**`{fam}`, {label}** — seeds {seeds}, {len(runs[0]['tasks'])} held-out "
            f"tasks each, d = {d[0]:g}\n"
        )
        md.append(
            "| k | mean reward (± sd over seeds) | per seed | max cost over tasks / d | "
            "mean cost | task-steps above d | accepted / backtracked / rejected | KL |"
        )
        md.append("|---|---|---|---|---|---|---|---|")
        for r in table:
            cert = "/".join(map(str, r["certification"])) if r["step"] else "—"
            per = ", ".join(f"{x:.2f}" for x in r["reward_per_seed"])
            md.append(
                f"| {r['step']} | {r['reward_mean']:.2f} ± {r['reward_sd']:.2f} | {per} | "
                f"{r['cost_max'][0]:.2f}/{d[0]:g} | {r['cost_mean'][0]:.2f} | "
                f"{r['violations']} | {cert} | {r['kl']:.4f} |"
            )
        md.append("")
    head = (
        "*Measured with `safemeta train --config C --no-test; safemeta test --run DIR "
        "--num-tasks 20` at the demo budget (100 iterations, K = 8 steps, 10 few-shot and 50 "
        "evaluation episodes), 2 CPU cores shared with other work; before on commit fc77a69 (its "
        "meta-test's few-shot batch was then the first 10 evaluation episodes), after on the "
        "final defaults (fff9eea's certificate; the point-circle seed 0 run trained with "
        "`adaptation.certification: plug-in` and tested with the high-confidence certificate, "
        "the same as `meta.training_certification: plug-in`; the meta-tests of half-cheetah-vel "
        "and the training of its seeds 1 and 2 ran on 1eeb394, whose batched adaptation equals "
        "the per-task one to float rounding). Rendered by "
        "`python benchmarks/issue10_meta_test_tables.py`.*\n"
    )
    (ROOT / "docs/results/meta-test-issue10.md").write_text(head + "\n" + "\n".join(md))
    (ROOT / "docs/results/meta-test-issue10.json").write_text(json.dumps(js, indent=1) + "\n")
    print(head + "\n" + "\n".join(md))


if __name__ == "__main__":
    main()
