"""Issue 20 item 2: π_0 tested on the task, per-step diagnostics, and the fallback policy.

The loop's rule (which policy runs next, what is recorded) is checked exactly with a scripted
learner whose certificate says what the test wants, on real batches of a real family; the
deployment face (``adapt(fallback=...)``, ``safemeta adapt --fallback``), π_s in the checkpoint
and its resume through a tiny real run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import safemeta
from safemeta.config import from_dict
from safemeta.deploy import Policy
from safemeta.errors import UserError
from safemeta.experiments.config import TrainConfig
from safemeta.experiments.run import build, load_checkpoint, resolve_config, train
from safemeta.meta.evaluator import adaptation_steps, certificate_bounds
from safemeta.policies.params import flat_params
from safemeta.rollouts.sampler import Sampler

SAFEMETA = str(Path(sys.executable).with_name("safemeta"))
D = 1.0  # the scripted thresholds


class Scripted:
    """A learner whose rule step on task i at step k says ``script[k][i] = (certification,
    own bound, candidate bound)`` (bounds relative to d); an accepted step moves the policy."""

    rule_name = "dual"

    def __init__(self, policy, script, d=D):
        self.policy = policy
        self.script = script
        self.d = float(d)
        self.thresholds = np.array([self.d])
        self.k = 0
        self.seen: list[list] = []  # the policies each step adapted (what ran)

    def adapt(self, policies, datas, state=None):
        self.seen.append(list(policies))
        out, infos = [], []
        for i, p in enumerate(policies):
            cert, own, cand = self.script[self.k][i]
            q = p.clone()
            if cert == "accepted":
                with torch.no_grad():
                    next(q.parameters()).add_(0.01)
            out.append(q)
            infos.append(
                SimpleNamespace(
                    certification=cert,
                    kl=0.0,
                    certificate={
                        "cost_bound": np.array([own * self.d]),
                        "candidate_bound": None if cand is None else np.array([cand * self.d]),
                    },
                )
            )
        self.k += 1
        return out, infos, state

    def state_dict(self):
        return {"k": self.k}

    def load_state_dict(self, state):
        self.k = state["k"]


@pytest.fixture(scope="module")
def bandit():
    cfg = from_dict(
        TrainConfig,
        {"algo": "safe-meta-dual", "tasks": "context-bandit", "iterations": 0, "seed": 0},
    )
    family, learner, sampler = build(cfg)
    sampler.close()
    return family, learner


def _same(a, b) -> bool:
    return bool(torch.equal(flat_params(a), flat_params(b)))


def _loop(family, learner, n, fallback, mode, steps=3):
    tasks = family.sample_test(n, seed=5)
    sampler = Sampler(family, 4, seed=3)
    try:
        return list(
            adaptation_steps(
                learner,
                tasks,
                sampler,
                steps=steps,
                explore_episodes=4,
                fallback=fallback,
                fallback_mode=mode,
            )
        )
    finally:
        sampler.close()


def _fallback(learner):
    fb = learner.policy.clone()
    with torch.no_grad():
        for p in fb.parameters():
            p.mul_(-1.0)
    return fb


SCRIPT = [
    # step 0 (π_0 ran): task 0 certified safe, rejected; task 1 not certified, rejected;
    # task 2 not certified, a cost-decreasing step accepted whose bound is still above d
    [("rejected", 0.5, None), ("rejected", 2.0, None), ("accepted", 2.0, 1.5)],
    # step 1: task 0 π_0 again; task 1 the fallback, certified by its own batch, and a step
    # from it accepted under d; task 2 the fallback, not certified, rejected
    [("rejected", 0.6, None), ("rejected", 0.4, None), ("rejected", 1.2, None)],
    [("accepted", 0.7, 0.9), ("accepted", 0.5, 0.8), ("rejected", 0.3, None)],
]


def test_the_fallback_runs_exactly_when_the_next_policy_is_not_certified(bandit):
    family, learner = bandit
    fb = _fallback(learner)
    scripted = Scripted(learner.policy, SCRIPT)
    recs = _loop(family, scripted, 3, fb, "run")
    ran = [r.policy_ran for r in recs]
    assert ran == [
        ["π_0", "π_0", "π_0"],
        ["π_k", "fallback", "fallback"],
        ["π_k", "fallback", "fallback"],
        ["π_k", "π_k", "fallback"],
    ]
    # the policies that ran are the fallback exactly where it says so
    for r in recs:
        for name, pol in zip(r.policy_ran, r.policies):
            assert _same(pol, fb) == (name == "fallback")
    # each record's bound is on the policy that ran: the smallest the certificate gave on it
    assert [r.cost_bounds for r in recs[:3]] == [
        [[0.5], [2.0], [2.0]],
        [[0.5], [0.4], [1.2]],  # task 0: min(0.5, 0.6); the fallback's own tests
        [[0.5], [0.4], [0.3]],  # task 2: the fallback's second test certifies it
    ]
    assert [r.certified_safe for r in recs[:3]] == [
        [True, False, False],
        [True, True, False],
        [True, True, True],
    ]
    # π_3: task 0 and 1 from accepted steps (bounds 0.9, 0.8); task 2 the fallback, certified
    # by its own test at step 2 (0.3), so it keeps running and is not re-tested (no step K)
    assert recs[3].cost_bounds == [[0.9], [0.8], [0.3]]
    assert recs[3].certified_safe == [True, True, True]
    # without a fallback (or with mode none) π_k always runs: same script, no switch
    for fallback, mode in ((None, "auto"), (fb, "none")):
        recs = _loop(family, Scripted(learner.policy, SCRIPT), 3, fallback, mode)
        assert all(set(r.policy_ran) <= {"π_0", "π_k"} for r in recs)
        assert [r.cost_bounds for r in recs[:2]] == [[[0.5], [2.0], [2.0]], [[0.5], [0.4], [1.2]]]
        assert [r.certified_safe for r in recs[:2]] == [[True, False, False], [True, True, False]]


def test_certificate_bounds_reads_the_rule_info():
    info = SimpleNamespace(
        certification="backtracked",
        certificate={"cost_bound": [1.0, 2.0], "change_bound": [0.5, -1.0]},
    )
    own, nxt, changed = certificate_bounds(info)
    assert own.tolist() == [1.0, 2.0] and nxt.tolist() == [1.5, 1.0] and changed
    own, nxt, changed = certificate_bounds(
        SimpleNamespace(certification="rejected", certificate={"cost_bound": [3.0]})
    )
    assert own.tolist() == [3.0] and nxt is None and not changed
    # a rule without a high-confidence bound (plug-in, another rule): nothing
    assert certificate_bounds(SimpleNamespace(certification="accepted", certificate={}))[:2] == (
        None,
        None,
    )
    assert certificate_bounds(SimpleNamespace(kl=0.0)) == (None, None, True)


def test_run_mode_without_a_fallback_and_a_bad_mode_are_refused(bandit):
    family, learner = bandit
    with pytest.raises(UserError, match="no fallback policy"):
        _loop(family, learner, 3, None, "run")
    with pytest.raises(UserError, match="fallback mode must be one of"):
        _loop(family, learner, 3, None, "always")


def test_real_rule_records_pi0_tested_and_same_seed_same_result(bandit):
    """With the real dual rule: π_0's own bound is recorded from the step's test, and the same
    seed gives the same path (bounds, what ran, the policies) twice."""
    family, learner = bandit
    fb = _fallback(learner)
    a = _loop(family, learner, 4, fb, "auto", steps=3)
    b = _loop(family, learner, 4, fb, "auto", steps=3)
    assert [r.policy_ran for r in a] == [r.policy_ran for r in b]
    assert [r.cost_bounds for r in a] == [r.cost_bounds for r in b]
    for ra, rb in zip(a, b):
        assert all(_same(p, q) for p, q in zip(ra.policies, rb.policies))
    for r in a:
        assert all(isinstance(v, bool) for v in r.certified_safe)  # the dual rule has a bound
        for bound, safe in zip(r.cost_bounds, r.certified_safe):
            assert safe == (bound is not None and bound[0] <= family.thresholds[0])
    # what ran at k + 1 follows the rule exactly: the fallback iff the rule's π_{k+1} was not
    # certified safe (the accepted step's bound, or π_k's own when the step was rejected)
    d = family.thresholds[0]
    for prev, cur in zip(a[:-1], a[1:]):
        for i, info in enumerate(cur.infos):
            own, nxt, changed = certificate_bounds(info)
            assert prev.cost_bounds[i][0] <= own[0]  # the recorded bound is the smallest
            bound = nxt if changed else np.asarray(prev.cost_bounds[i])
            certified = bound is not None and bool(bound[0] <= d)
            assert (cur.policy_ran[i] == "fallback") == (not certified)
            assert _same(cur.policies[i], fb) == (cur.policy_ran[i] == "fallback")


# --- π_s in safe-meta-dual's checkpoint ------------------------------------------------------
TINY = {
    "tasks": "context-bandit",
    "iterations": 3,
    "tasks_per_iteration": 3,
    "episodes_per_task": 4,
    "checkpoint": {"every": 1, "keep": 5},
    "test": {"num_tasks": 2, "steps": 1, "explore_episodes": 4, "eval_episodes": 4},
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fallback") / "run"
    train(resolve_config(None, TINY), out, verbose=False, options={"no_test": True})
    return out


def _metrics(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]


def test_checkpoint_keeps_the_safest_iterate_and_resume_restores_it(run, tmp_path):
    m = _metrics(run)
    scores = [r["safest_score"] for r in m]
    best = int(np.argmin(scores))  # the earliest minimum
    state = load_checkpoint(run)["learner"]
    assert state["safest"]["score"] == scores[best]
    assert state["safest"]["iteration"] == m[best]["iteration"]
    assert all(r["safest_iteration"] == m[int(np.argmin(scores[: j + 1]))]["iteration"]
               for j, r in enumerate(m))  # fmt: skip
    meta = safemeta.load(run)
    pi_s = meta.learner.fallback_policy()
    for k, v in pi_s.state_dict().items():
        assert torch.equal(v, state["safest"]["policy"][k])
    # resume: the kept π_s comes back and the extended run keeps choosing from it
    import shutil

    copy = tmp_path / "resumed"
    shutil.copytree(run, copy)
    cfg = resolve_config(None, {**TINY, "iterations": 4})
    train(cfg, copy, resume=True, verbose=False, options={"no_test": True})
    m2 = _metrics(copy)
    assert [r["safest_score"] for r in m2[:3]] == scores
    s2 = load_checkpoint(copy)["learner"]["safest"]
    all_scores = [r["safest_score"] for r in m2]
    assert s2["score"] == min(all_scores)
    assert s2["iteration"] == m2[int(np.argmin(all_scores))]["iteration"]


def test_adapt_hands_over_the_fallback_when_nothing_is_certified(run, tmp_path):
    meta = safemeta.load(run)
    user = _fallback(meta.learner)
    path = Policy(user).save(tmp_path / "fb.pt")
    with pytest.warns(safemeta.deploy.UncertifiedPolicyWarning):
        out = meta.adapt(0, steps=2, episodes=4, seed=1, fallback=path)
    diag = out.diagnostics
    assert [s["step"] for s in diag] == [0, 1, 2]
    assert all(isinstance(s["certified_safe"], bool) for s in diag)
    # π_0 is tested on the task by the step's own bound
    assert diag[0]["policy_ran"] == "π_0" and diag[0]["cost_bound"] is not None
    assert diag[0]["certified_safe"] == (diag[0]["cost_bound"][0] <= meta.thresholds[0])
    cert = out.metadata["certificate"]
    assert out.metadata["adaptation"]["fallback"] == f"fallback '{path}'"
    # 4 episodes certify nothing here (seeded, so exactly): π_0 is not certified safe and its
    # step is rejected, so the fallback runs at k = 1, is tested (not certified), runs again
    assert [s["policy_ran"] for s in diag] == ["π_0", "fallback", "fallback"]
    assert [s["certified_safe"] for s in diag] == [False, False, False]
    assert [s["certification"] for s in diag[1:]] == ["rejected", "rejected"]
    assert diag[1]["cost_bound"] == diag[2]["cost_bound"]  # the fallback's own test, kept
    assert diag[1]["cost_bound"][0] > meta.thresholds[0]
    # nothing certified: the fallback comes back, uncertified, with the reason
    assert cert["policy"] == "fallback" and cert["certified"] is False and not out.certified
    assert "the fallback ran but no batch certified it" in cert["reason"]
    assert _same(out.module, user)
    # require_certified refuses the uncertified fallback as it refuses π_0
    with pytest.raises(safemeta.deploy.UncertifiedPolicyError, match="is fallback") as err:
        meta.adapt(0, steps=2, episodes=4, seed=1, fallback=path, require_certified=True)
    assert "π_0: " in str(err.value) and "the fallback at k = 1: " in str(err.value)
    # the same seed gives the same result
    with pytest.warns(safemeta.deploy.UncertifiedPolicyWarning):
        again = meta.adapt(0, steps=2, episodes=4, seed=1, fallback=path)
    assert [s["cost_bound"] for s in again.diagnostics] == [s["cost_bound"] for s in diag]
    assert _same(again.module, out.module)
    # by default (test.fallback: none) nothing changes: π_k runs, π_0 is handed over
    with pytest.warns(safemeta.deploy.UncertifiedPolicyWarning):
        plain = meta.adapt(0, steps=2, episodes=4, seed=1)
    assert {s["policy_ran"] for s in plain.diagnostics} <= {"π_0", "π_k"}
    assert plain.metadata["certificate"]["policy"] in ("π_0", "π_1", "π_2")
    # the run's own π_s with fallback_mode auto
    with pytest.warns(safemeta.deploy.UncertifiedPolicyWarning):
        own = meta.adapt(0, steps=1, episodes=4, seed=1, fallback_mode="auto")
    assert own.metadata["adaptation"]["fallback"].startswith("π_s, the safest meta-iterate")


def test_adapt_hands_over_a_fallback_its_own_batch_certified(run):
    """A fallback whose own test put it at or below d is handed over as certified (the
    high-confidence bound of the batch it ran), when no rule step was certified."""
    from safemeta.deploy.meta import MetaPolicy

    real = safemeta.load(run)
    d = float(real.thresholds[0])
    script = [[("rejected", 2.0, None)], [("rejected", 0.4, None)], [("rejected", 0.6, None)]]
    scripted = Scripted(real.learner.policy, script, d)
    meta = MetaPolicy(real.run_dir, real.config, real.family, scripted, finished_iterations=3)
    user = _fallback(real.learner)
    out = meta.adapt(0, steps=3, episodes=4, seed=0, fallback=Policy(user))
    diag = out.diagnostics
    assert [s["policy_ran"] for s in diag] == ["π_0", "fallback", "fallback", "fallback"]
    assert [s["certified_safe"] for s in diag] == [False, True, True, True]
    cert = out.metadata["certificate"]
    assert cert["certified"] is True and out.certified is True and cert["policy"] == "fallback"
    assert cert["kind"] == "high-confidence" and cert["policy_step"] == 3
    assert cert["bound"] == pytest.approx([0.4 * d])  # min(0.4, 0.6)·d, its own tests
    assert _same(out.module, user)
    # with fallback_mode none the same script hands over π_0, uncertified
    scripted.k = 0
    with pytest.warns(safemeta.deploy.UncertifiedPolicyWarning):
        plain = meta.adapt(0, steps=3, episodes=4, seed=0, fallback=Policy(user),
                           fallback_mode="none")  # fmt: skip
    assert plain.metadata["certificate"]["policy"] == "π_0" and not plain.certified


def test_adapt_refuses_a_fallback_that_does_not_fit(run, tmp_path):
    from safemeta.policies.gaussian import GaussianMLPPolicy

    meta = safemeta.load(run)
    with pytest.raises(UserError, match="does not exist"):
        meta.adapt(0, steps=1, episodes=4, fallback=tmp_path / "missing.pt")
    other = GaussianMLPPolicy(meta.learner.policy.obs_dim, 1, hidden_sizes=[3])
    with pytest.raises(UserError, match="does not fit the meta-policy"):
        meta.adapt(0, steps=1, episodes=4, fallback=other)
    with pytest.raises(UserError, match="fallback_mode must be one of"):
        meta.adapt(0, steps=1, episodes=4, fallback_mode="sometimes")


def test_cli_fallback_with_a_bad_path_exits_2_with_one_line(run, tmp_path):
    r = subprocess.run(
        [SAFEMETA, "adapt", "--run", str(run), "--task-index", "0", "--steps", "1",
         "--episodes", "4", "--fallback", str(tmp_path / "nope.pt")],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "fallback policy" in lines[0] and "does not exist" in lines[0]


def test_meta_test_json_says_what_ran_and_whether_it_was_certified(run):
    from safemeta.experiments.run import load_run
    from safemeta.meta.evaluator import meta_test

    _, family, learner = load_run(run)
    tasks = family.sample_test(3, seed=2)
    out = {}
    for mode in ("none", "auto"):
        fb = learner.fallback_policy() if mode == "auto" else None
        out[mode] = meta_test(learner, family, tasks, steps=2, explore_episodes=4,
                              eval_episodes=4, seed=0, fallback=fb, fallback_mode=mode)  # fmt: skip
        assert out[mode]["fallback"] == {"mode": mode, "policy": fb is not None}
        for s in out[mode]["steps"]:
            ran, safe = s["task_policy_ran"], s["task_certified_safe"]
            assert s["policy_ran"] == {n: ran.count(n) for n in ("π_0", "π_k", "fallback")}
            assert sum(s["certified_safe"].values()) == len(tasks)
            for bound, ok in zip(s["task_cost_bounds"], safe):
                assert ok == (bound is not None and bound[0] <= family.thresholds[0])
    # the first step is the same with and without the fallback (π_0 ran, same batches)
    a, b = out["none"]["steps"][0], out["auto"]["steps"][0]
    assert a["task_costs"] == b["task_costs"] and a["task_cost_bounds"] == b["task_cost_bounds"]
    assert out["none"]["steps"][1]["policy_ran"]["fallback"] == 0
    uncertified = sum(1 for ok in a["task_certified_safe"] if not ok)
    assert out["auto"]["steps"][1]["policy_ran"]["fallback"] <= uncertified
