"""The pure helpers of ``safe-pce`` (:mod:`safemeta.meta.safe_pce`, whose names these are): the
cover's closeness matrix, the best-iterate bookkeeping and the weights of π_out.
"""

from __future__ import annotations

import numpy as np


def close_matrix(family, tasks, radius: float) -> np.ndarray:
    """A_ij = 1[task_distance(M_i, M_j) ≤ ε], ``(N, N)`` bool: the family's ``task_distance``,
    or (when it has none or keeps the default) the parameter distance, vectorised."""
    from safemeta.tasks.base import TaskFamily, default_task_distance, task_parameters

    own = getattr(type(family), "task_distance", None)
    if own is None or own is TaskFamily.task_distance:
        own_obj = getattr(getattr(family, "_obj", None), "task_distance", None)
        if not callable(own_obj):
            params = [task_parameters(t) for t in tasks]
            if len({p.shape for p in params}) == 1:
                x = np.stack(params)
                if x.shape[1] == 0:
                    return np.ones((len(tasks), len(tasks)), dtype=bool)
                out = np.zeros((len(tasks), len(tasks)), dtype=bool)
                for i in range(len(tasks)):  # row by row: N² × dim floats at most once
                    out[i] = np.max(np.abs(x - x[i]), axis=1) <= radius
                return out
            dist = default_task_distance
        else:
            dist = own_obj
    else:
        dist = family.task_distance
    return np.array([[dist(a, b) <= radius for b in tasks] for a in tasks], dtype=bool)


def _better(best: dict, policy, reward: float, margins: np.ndarray, need) -> dict:
    """The better of ``best`` and (policy, reward, margins): an iterate with every margin ≥
    ``need`` beats one without; among those that meet it, the higher reward; among those that
    do not, the larger smallest shortfall min(margins − need)."""
    short = float(np.min(np.asarray(margins) - need))
    ok = short >= 0
    if best:
        if best["ok"] and not ok:
            return best
        if best["ok"] == ok and (
            (ok and reward <= best["reward"]) or (not ok and short <= best["short"])
        ):
            return best
    return {
        "ok": bool(ok),
        "reward": float(reward),
        "short": short,
        "params": {k: v.detach().clone() for k, v in policy.state_dict().items()},
    }


def _restore(template, best: dict):
    out = template.clone()
    if best:
        out.load_state_dict(best["params"])
    return out


def _best_state(best: dict) -> dict:
    return dict(best) if best else {}


def _best_from_state(state: dict) -> dict:
    return dict(state) if state else {}


def output_weights(log) -> dict[str, float]:
    """π_out = (1/K) Σ_k π_k as weights (spec §6.9): candidate i gets Σ α_k / K over the
    episodes it ran; π_s (key ``"safe"``) the rest."""
    K = len(log)
    out: dict[str, float] = {}
    for cand, alpha in log:
        if cand is not None and alpha > 0:
            out[str(cand)] = out.get(str(cand), 0.0) + alpha / K
    out["safe"] = 1.0 - sum(out.values()) if K else 1.0
    return out
