"""Markdown tables of issue 13's three suites (adaptation, algorithms, scaling) from their JSON.

    python benchmarks/issue13_tables.py DIR [--out FILE]

``DIR`` holds the files written by (F = point-circle, half-cheetah-vel)

    safemeta bench --suite adaptation --tasks F --json DIR/adaptation-F.json
    safemeta bench --suite algorithms --tasks point-circle --json DIR/algorithms-point-circle.json
    safemeta bench --suite scaling --json DIR/scaling.json

(missing files are skipped). The same script renders the "before" and the "after" tables, so
that they are comparable line by line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _load(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def _load_avg(d) -> str:
    m = d.get("machine", {})
    before = m.get("load_average_before")
    return f"load average {before[0]:.1f}" if before else ""


def adaptation_table(results: dict[str, dict]) -> list[str]:
    targets = {"point-circle": 0.30, "half-cheetah-vel": 0.10}
    lines = [
        "| family | sampling s | estimation s | rule s | of it: dual / projection / "
        "certification s | total s | outside sampling | target | met |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for fam, d in results.items():
        a = d["adaptation"]
        m = a["median"]
        t = targets.get(fam, 0.10)
        share = a["fraction_outside_sampling"]
        lines.append(
            f"| {fam} | {m['sampling_seconds']:.3f} | {m['estimation_seconds']:.3f} | "
            f"{m['rule_seconds']:.3f} | {m.get('dual_seconds', 0):.3f} / "
            f"{m.get('projection_seconds', 0):.3f} / {m.get('certification_seconds', 0):.3f} | "
            f"{m['total_seconds']:.3f} | {100 * share:.0f}% | ≤ {100 * t:.0f}% | "
            f"{'yes' if share <= t else 'no'} |"
        )
    return lines


def algorithms_table(d: dict) -> list[str]:
    meta, step = d["meta_iteration_seconds"], d["adaptation_step_seconds"]
    lines = ["| algorithm | s per meta-iteration |", "|---|---|"]
    lines += [f"| {algo} | {v:.3f} |" for algo, v in meta.items()]
    lines += ["", "| rule | s per adaptation step (all tasks) |", "|---|---|"]
    lines += [f"| {rule} | {v:.3f} |" for rule, v in step.items()]
    r = d["ratios"]
    lines += [
        "",
        "| ratio | measured | issue 13 target | met |",
        "|---|---|---|---|",
    ]
    for name, target in (("safe-meta-dual/meta-cpo", 0.3), ("dual/cpo", 0.3)):
        lines.append(
            f"| {name} | {r[name]:.3f} | ≤ {target} | {'yes' if r[name] <= target else 'no'} |"
        )
    lines.append(f"| safe-meta-dual/maml | {r['safe-meta-dual/maml']:.3f} | (≤ 1.0) | |")
    return lines


def scaling_tables(d: dict) -> list[str]:
    lines = [
        "| back-end | family | env-steps/s, 1 worker | 2 workers | 2 vs 1 | 2 vs local | "
        "s per call, K = 2 / 4 / 8 |",
        "|---|---|---|---|---|---|---|",
    ]
    for backend, entry in d["backends"].items():
        if not entry.get("available"):
            lines.append(f"| {backend} | (skipped) | | | | | |")
            continue
        for fam, rates in entry["env_steps_per_second"].items():
            sp = entry.get("speedup_2_workers", {}).get(fam)
            spl = entry.get("speedup_vs_local", {}).get(fam)
            byk = entry["seconds_by_tasks"].get(fam, {})
            ks = " / ".join(f"{byk[k]:.2f}" for k in ("2", "4", "8") if k in byk)
            two = rates.get("2")
            lines.append(
                f"| {backend} | {fam} | {rates['1']:,.0f} | "
                f"{'' if two is None else f'{two:,.0f}'} | "
                f"{'' if sp is None else f'{sp:.2f}'} | {'' if spl is None else f'{spl:.2f}'} | "
                f"{ks} |"
            )
    meta = d.get("meta_iteration")
    if not meta:
        return lines
    st = meta["settings"]
    ks, es = st["task_counts"], st["episodes"]
    lines += [
        "",
        f"{st['algo']} on {st['tasks']}, one meta-iteration (median of {st['repeats']} after a "
        "warm-up; wall s, CPU s, peak resident MiB):",
        "",
        "| back-end | E | "
        + " | ".join(f"K = {k}" for k in ks)
        + " | exponent in K (wall) | (CPU) | endpoints 10→100 |",
        "|---|---|" + "---|" * len(ks) + "---|---|---|",
    ]
    for backend, entry in meta["backends"].items():
        for E in es:
            cells = []
            for K in ks:
                p = entry["points"].get(f"K={K},E={E}", {})
                if p.get("iteration_seconds") is None:
                    cells.append("error")
                    continue
                cells.append(
                    f"{p['iteration_seconds']:.2f} s, {p.get('cpu_seconds', float('nan')):.2f} "
                    f"CPU s, {p['peak_rss_mb']:,.0f} MiB"
                )
            e = str(E)
            cpu = entry.get("cpu_exponent_tasks", {}).get(e, float("nan"))
            lines.append(
                f"| {backend} | {E} | "
                + " | ".join(cells)
                + f" | {entry['exponent_tasks'][e]:.3f} | {cpu:.3f} | "
                f"{entry['exponent_tasks_endpoints'][e]:.3f} |"
            )
    t = meta["target"]
    lines += [
        "",
        f"Target (exponent ≤ 1.05 from 10 to 100 tasks): {'met' if t['met'] else 'NOT met'}, "
        f"largest exponent {t['max_exponent']:.3f} (on CPU time "
        f"{t.get('max_cpu_exponent', float('nan')):.3f}). Exponent in E (10 → 40, wall): "
        + "; ".join(
            f"{b}: " + ", ".join(f"K={k} {v:.2f}" for k, v in entry["exponent_episodes"].items())
            for b, entry in meta["backends"].items()
        )
        + ".",
    ]
    return lines


def render(directory: Path) -> str:
    out = []
    adapt = {}
    for fam in ("point-circle", "half-cheetah-vel"):
        d = _load(directory / f"adaptation-{fam}.json")
        if d:
            adapt[fam] = d
    if adapt:
        first = next(iter(adapt.values()))
        out += [
            f"### bench --suite adaptation ({first.get('date', '')}, "
            + ", ".join(f"{f}: {_load_avg(d)}" for f, d in adapt.items() if _load_avg(d))
            + ")",
            "",
            *adaptation_table(adapt),
            "",
        ]
    d = _load(directory / "algorithms-point-circle.json")
    if d:
        out += [
            f"### bench --suite algorithms --tasks point-circle ({d.get('date', '')})",
            "",
            *algorithms_table(d),
            "",
        ]
    d = _load(directory / "scaling.json")
    if d:
        out += [f"### bench --suite scaling ({_load_avg(d)})", "", *scaling_tables(d), ""]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("directory")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    text = render(Path(args.directory))
    if args.out:
        Path(args.out).write_text(text + "\n")
        print(f"wrote {args.out}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
