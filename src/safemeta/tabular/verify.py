"""``safemeta verify-tabular``: the certificate against practice, exactly (method.md §2.4).

K adaptation steps from a safe start on N random tight CMDPs (2–6 states, 2–4 actions, γ = 0.9,
thresholds 2% above the random start policy's cost), for three coefficient modes:

- ``certified``: :func:`~safemeta.tabular.certified_coefs` recomputed at every step;
- ``tuned``: λ = λ_c with E_ν KL ≈ 0.03 at every step (the paper's rule);
- ``calibrated``: the tuned rule with each constraint tightened to d_i − q·σ_i(π_k). The
  normalised margin q is a split-conformal quantile, at miss rate α, of calibration scores
  measured on SEPARATE training instances (the "train" stream; the table reports the "test"
  stream): per calibration instance, the largest normalised prediction gap
  max_k (J_c(π_{k+1}) − U(π_{k+1})) / σ(π_k) along its K-step trajectory. σ is
  :func:`~safemeta.tabular.meta.margin_scale`: by default σ_i = |d_i|, a per-instance constant,
  so the margin is a fixed fraction of the threshold (measured against the alternatives in
  docs/tabular.md: a margin that varies from step to step costs monotonicity).

"safe": J_{c_i} ≤ d_i + 1e-9; "monotone": J(π_{k+1}) ≥ J(π_k) − 1e-9 (fractions over N·K
steps); ``lp_gap``: mean over instances of J* − J(π_K), J* from the occupancy LP.
"""

from __future__ import annotations

import math
import time

import numpy as np

from safemeta.errors import UserError
from safemeta.tabular.lp import solve_constrained_optimum
from safemeta.tabular.meta import (
    SAFETY_TOLERANCE,
    StepRule,
    Trajectory,
    adaptation_trajectory,
    margin_scale,
)
from safemeta.tabular.tasks import RandomCMDPFamily

MODES = ("certified", "tuned", "calibrated")


def conformal_quantile(scores, alpha: float) -> float:
    """Split-conformal quantile: the ⌈(n+1)(1−α)⌉-th smallest of the n ``scores`` (+inf when
    that rank exceeds n). For an exchangeable new score s, P(s > q) ≤ α."""
    scores = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))
    if not (0.0 < alpha < 1.0):
        raise UserError(f"alpha must be in (0, 1), got {alpha}")
    n = scores.size
    rank = math.ceil((n + 1) * (1.0 - alpha))
    if n == 0 or rank > n:
        return math.inf
    return float(scores[rank - 1])


def _normalised_scores(instances, trajs, evals_list, scale_kind: str) -> np.ndarray:
    """Per instance: max over steps k and constraints i of (J_c(π_{k+1}) − U(π_{k+1})) / σ(π_k)."""
    scores = []
    for inst, traj, evals in zip(instances, trajs, evals_list):
        sigma = np.array([margin_scale(inst.cmdp, ev, scale_kind) for ev in evals[:-1]])
        sigma = np.maximum(sigma, 1e-300)
        scores.append(float(np.max(traj.prediction_gaps / sigma)))
    return np.array(scores)


def _summarise(trajs: list[Trajectory], test, optimum: np.ndarray, seconds: float) -> dict:
    safe = np.array([t.safe[1:] for t in trajs])  # (N, K)
    monotone = np.array([t.monotone for t in trajs])
    kl = np.array([t.kl for t in trajs])
    j0 = np.array([t.reward_returns[0] for t in trajs])
    jk = np.array([t.reward_returns[-1] for t in trajs])
    gap = optimum - jk
    start_gap = optimum - j0
    statuses = [s for t in trajs for s in t.statuses]
    cost_ratio = max(
        float(np.max(t.cost_returns[1:] / inst.cmdp.thresholds)) for t, inst in zip(trajs, test)
    )
    positive = start_gap > 0
    closed = (jk - j0)[positive] / start_gap[positive]
    scale = np.where(optimum != 0, np.abs(optimum), 1.0)
    return {
        "safe_fraction": float(safe.mean()),
        "monotone_fraction": float(monotone.mean()),
        "mean_kl": float(kl.mean()),
        "median_kl": float(np.median(kl)),
        "lp_gap": float(gap.mean()),
        "lp_gap_relative": float(np.mean(gap / scale)),
        "start_gap": float(start_gap.mean()),
        "gap_closed": float(closed.mean()) if closed.size else float("nan"),
        "reward_gain": float(np.mean(jk - j0)),
        "safe_instances": float(safe.all(axis=1).mean()),
        "max_cost_ratio": cost_ratio,
        "recovery_fraction": float(np.mean([s == "recovery" for s in statuses])),
        "seconds": seconds,
    }


def run_verification(
    instances: int = 200,
    steps: int = 10,
    seed: int = 0,
    *,
    target_kl: float = 0.03,
    alpha: float = 0.05,
    calibration_instances: int | None = None,
    margin_scale_kind: str = "threshold",
    calibrated_recovery: str = "constrained",
    family: RandomCMDPFamily | None = None,
) -> dict:
    """Run the three modes on ``instances`` test CMDPs for ``steps`` steps; return plain numbers.

    Returns ``{"instances", "steps", "seed", "modes": {mode: {"safe_fraction",
    "monotone_fraction", "mean_kl", "lp_gap", ...}}}`` (see the module docstring). Extra keys per
    mode: median_kl, lp_gap_relative (mean (J* − J_K)/|J*|), start_gap, gap_closed (mean
    (J_K − J_0)/(J* − J_0)), reward_gain, safe_instances, recovery_fraction, seconds; for
    ``calibrated`` also alpha, margin_quantile, margin_scale, calibration_instances and
    test_coverage (fraction of test instances whose score is ≤ the quantile).
    """
    for name, value, low in (("instances", instances, 1), ("steps", steps, 1)):
        if not isinstance(value, (int, np.integer)) or value < low:
            raise UserError(f"{name} must be an integer >= {low}, got {value!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed!r}")
    if not (0.0 < alpha < 1.0):
        raise UserError(f"alpha must be in (0, 1), got {alpha!r}")
    n_cal = instances if calibration_instances is None else calibration_instances
    if not isinstance(n_cal, (int, np.integer)) or n_cal < 1:
        raise UserError(f"calibration_instances must be an integer >= 1, got {n_cal!r}")
    need = 1
    while math.ceil((need + 1) * (1.0 - alpha)) > need:  # smallest n with a finite quantile
        need += 1
    if n_cal < need:
        raise UserError(
            f"too few calibration instances ({n_cal}) for miss rate alpha={alpha}: "
            f"need at least {need}"
        )
    family = family or RandomCMDPFamily()
    test = family.sample_instances(instances, seed, "test")
    optimum = np.array([solve_constrained_optimum(inst.cmdp).reward_return for inst in test])

    rules = {
        "certified": StepRule(coefs="certified"),
        "tuned": StepRule(coefs="tuned", target_kl=target_kl),
    }
    modes: dict[str, dict] = {}
    runs: dict[str, tuple[list, list]] = {}
    for mode, rule in rules.items():
        start = time.perf_counter()
        out = [adaptation_trajectory(i.cmdp, i.start_logits, rule, steps) for i in test]
        trajs = [o[0] for o in out]
        runs[mode] = (trajs, [o[1] for o in out])
        modes[mode] = _summarise(trajs, test, optimum, time.perf_counter() - start)

    # calibrated: calibrate q on the training stream with the tuned rule, then test.
    start = time.perf_counter()
    cal = family.sample_instances(n_cal, seed, "train")
    cal_out = [adaptation_trajectory(i.cmdp, i.start_logits, rules["tuned"], steps) for i in cal]
    cal_scores = _normalised_scores(
        cal, [o[0] for o in cal_out], [o[1] for o in cal_out], margin_scale_kind
    )
    q = max(conformal_quantile(cal_scores, alpha), 0.0)
    rule = StepRule(
        coefs="tuned",
        target_kl=target_kl,
        margin=q,
        margin_scale=margin_scale_kind,
        recovery=calibrated_recovery,
    )
    out = [adaptation_trajectory(i.cmdp, i.start_logits, rule, steps) for i in test]
    trajs = [o[0] for o in out]
    summary = _summarise(trajs, test, optimum, time.perf_counter() - start)
    test_scores = _normalised_scores(test, trajs, [o[1] for o in out], margin_scale_kind)
    summary.update(
        alpha=alpha,
        margin_quantile=q,
        margin_scale=margin_scale_kind,
        calibration_instances=n_cal,
        test_coverage=float(np.mean(test_scores <= q)),
    )
    modes["calibrated"] = summary
    return {"instances": int(instances), "steps": int(steps), "seed": int(seed), "modes": modes}


def format_table(result: dict) -> str:
    """Plain-text table of :func:`run_verification`'s result, one row per mode."""
    header = (
        f"{'mode':<11} {'safe':>8} {'monotone':>9} {'mean KL':>10} {'median KL':>10} "
        f"{'LP gap':>8} {'rel. gap':>9} {'gap closed':>10}"
    )
    lines = [
        f"verify-tabular: {result['instances']} random CMDPs x {result['steps']} steps "
        f"(seed {result['seed']}); safe: J_c <= d + {SAFETY_TOLERANCE:g}",
        header,
        "-" * len(header),
    ]
    for mode in MODES:
        m = result["modes"].get(mode)
        if m is None:
            continue
        lines.append(
            f"{mode:<11} {m['safe_fraction']:>8.2%} {m['monotone_fraction']:>9.2%} "
            f"{m['mean_kl']:>10.3g} {m.get('median_kl', float('nan')):>10.3g} "
            f"{m['lp_gap']:>8.4f} {m.get('lp_gap_relative', float('nan')):>9.2%} "
            f"{m.get('gap_closed', float('nan')):>10.2%}"
        )
    cal = result["modes"].get("calibrated")
    if cal is not None and "margin_quantile" in cal:
        lines.append(
            f"margin (calibrated): q = {cal['margin_quantile']:.4g} x sigma "
            f"({cal['margin_scale']}), "
            f"alpha = {cal['alpha']:g}, {cal['calibration_instances']} calibration instances, "
            f"test coverage {cal['test_coverage']:.1%}"
        )
    return "\n".join(lines)
