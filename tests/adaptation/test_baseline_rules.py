"""The baseline adaptation rules: cpo, crpo, ppo-lagrangian, focops, pg.

The CPO sub-problem is checked against scipy's numerical solution of the same quadratic problem;
the other rules on contextual bandits (episodes of length 1, h = 1) whose surrogates are known.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from safemeta.adaptation.base import ConstraintSpec, get_rule, rules
from safemeta.adaptation.cpo import CPOConfig, cpo_direction, cpo_step, dense_cpo_step
from safemeta.adaptation.crpo import CRPOConfig, crpo_branch, crpo_step
from safemeta.adaptation.focops import (
    FOCOPSConfig,
    FOCOPSState,
    focops_loss,
    focops_multiplier_update,
    focops_step,
    focops_target_log_weights,
)
from safemeta.adaptation.pg import PGConfig, centred_advantages, functional_policy, pg_step
from safemeta.adaptation.ppo_lagrangian import (
    MultiplierState,
    PPOLagrangianConfig,
    multiplier_update,
    ppo_lagrangian_step,
)
from safemeta.errors import UserError
from safemeta.policies.gaussian import GaussianMLPPolicy, gaussian_kl
from safemeta.policies.params import flat_params
from safemeta.rollouts.estimate import AdaptationBatch

# --- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(autouse=True)
def _one_thread():
    """Small MLPs: one intra-op thread is fastest and does not fight over shared cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def bandit(
    policy, n=4000, seed=0, cost_returns=(0.0,), slopes=(1.0,), coupling=0.0, dtype=torch.float32
):
    """One-step episodes: A(s, a) = a₀ − μ₀(s), A_{c_i}(s, a) = slope_i·(1 + coupling·s₀)·A.

    With ``coupling`` ≠ 0 the cost gradient is not parallel to the reward gradient.
    """
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, policy.obs_dim, generator=gen, dtype=torch.float64).to(dtype)
    with torch.no_grad():
        mean, log_std = policy(obs)
        actions = mean + torch.exp(log_std) * torch.randn(
            mean.shape, generator=gen, dtype=torch.float64
        ).to(dtype)
        logp = policy.log_prob(obs, actions)
    a = actions[:, 0] - mean[:, 0]
    slopes_t = torch.as_tensor(slopes, dtype=dtype)
    return AdaptationBatch(
        obs=obs,
        actions=actions,
        log_probs=logp,
        advantages=a.clone(),
        cost_advantages=(a * (1 + coupling * obs[:, 0]))[:, None] * slopes_t[None, :],
        time_steps=torch.zeros(n, dtype=torch.int64),
        episode_rewards=torch.zeros(n, dtype=torch.float64),
        episode_costs=torch.tensor(cost_returns, dtype=torch.float64).expand(n, -1).clone(),
        gamma=0.99,
        lam=0.95,
        task_index=0,
        task_id="bandit",
    )


def mean_shift(old, new, obs):
    with torch.no_grad():
        return float((new(obs)[0][:, 0] - old(obs)[0][:, 0]).mean())


def linear_policy(seed=0, obs_dim=2, log_std=-0.5):
    return GaussianMLPPolicy(obs_dim, 1, hidden_sizes=(), init_log_std=log_std, seed=seed).double()


def random_subproblem(rng, n, p, scale_c=0.3):
    A = rng.normal(size=(n, n))
    H = A @ A.T + 0.5 * np.eye(n)
    return H, rng.normal(size=n), rng.normal(size=(n, p)), rng.normal(size=p) * scale_c


def scipy_cpo(H, g, B, c, delta, rng):
    """max gᵀx s.t. Bᵀx + c ≤ 0, ½xᵀHx ≤ δ by SLSQP from several starts (None if infeasible)."""
    cons = [{"type": "ineq", "fun": lambda x: delta - 0.5 * x @ H @ x, "jac": lambda x: -H @ x}]
    for i in range(B.shape[1]):
        cons.append(
            {
                "type": "ineq",
                "fun": lambda x, i=i: -(B[:, i] @ x + c[i]),
                "jac": lambda x, i=i: -B[:, i],
            }
        )
    best = None
    for _ in range(6):
        res = minimize(
            lambda x: -g @ x,
            rng.normal(size=g.shape[0]) * 0.05,
            jac=lambda x: -g,
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 1000},
        )
        feasible = all(con["fun"](res.x) >= -1e-9 for con in cons)
        if feasible and (best is None or res.fun < best.fun):
            best = res
    return best


# --- CPO: the sub-problem against scipy -----------------------------------------------------------


@pytest.mark.parametrize("p", [1, 2, 3])
def test_cpo_feasible_cases_match_scipy(p):
    rng = np.random.default_rng(p)
    seen = set()
    checked = 0
    for _ in range(60):
        n = int(rng.integers(p + 1, 8))
        H, g, B, c = random_subproblem(rng, n, p)
        x, sol = dense_cpo_step(H, g, B, c, 0.05)
        if sol.case == "recovery":
            continue
        seen.add(sol.case)
        ref = scipy_cpo(H, g, B, c, 0.05, rng)
        assert ref is not None, "scipy found no feasible point but CPO did not recover"
        np.testing.assert_allclose(x, ref.x, atol=2e-5)
        assert np.all(B.T @ x + c <= 1e-8)
        assert 0.5 * x @ H @ x <= 0.05 + 1e-8
        checked += 1
    assert {"trust-region", "constrained"} <= seen
    assert checked >= 20


def test_cpo_one_constraint_dual_branches_against_scipy():
    """Constructed instances for each branch of the analytic p = 1 dual."""
    rng = np.random.default_rng(7)
    delta = 0.02
    H = np.diag([1.0, 2.0, 0.5, 1.5])
    g = np.array([1.0, 0.0, 0.0, 0.0])
    instances = {
        "trust-region": (np.array([[-1.0], [0.0], [0.0], [0.0]]), np.array([-0.05])),
        # x = 0 feasible, the constraint cuts the trust region
        "constrained-feasible": (np.array([[1.0], [1.0], [0.0], [0.0]]), np.array([-0.05])),
        # x = 0 infeasible but the constraint can be met inside the trust region
        "constrained-infeasible-start": (np.array([[1.0], [1.0], [0.0], [0.0]]), np.array([0.1])),
    }
    for name, (B, c) in instances.items():
        x, sol = dense_cpo_step(H, g, B, c, delta)
        expected = "trust-region" if name == "trust-region" else "constrained"
        assert sol.case == expected, name
        ref = scipy_cpo(H, g, B, c, delta, rng)
        np.testing.assert_allclose(x, ref.x, atol=1e-6, err_msg=name)


def _min_norm_feasible(H, B, c):
    """scipy: min ½xᵀHx s.t. Bᵀx + c ≤ 0."""
    return minimize(
        lambda y: 0.5 * y @ H @ y,
        np.zeros(H.shape[0]),
        jac=lambda y: H @ y,
        constraints=[{"type": "ineq", "fun": lambda y: -(B.T @ y + c), "jac": lambda y: -B.T}],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 1000},
    )


def _steepest_descent_in_trust_region(H, b, delta):
    """scipy: min bᵀx s.t. ½xᵀHx ≤ δ."""
    return minimize(
        lambda y: b @ y,
        np.zeros(H.shape[0]) + 1e-3,
        jac=lambda y: b,
        constraints=[
            {"type": "ineq", "fun": lambda y: delta - 0.5 * y @ H @ y, "jac": lambda y: -H @ y}
        ],
        method="SLSQP",
        options={"ftol": 1e-15, "maxiter": 1000},
    )


@pytest.mark.parametrize("p", [1, 2])
def test_cpo_infeasible_recovery_matches_scipy(p):
    rng = np.random.default_rng(10 + p)
    delta = 0.01
    done = 0
    for _ in range(200):
        n = int(rng.integers(p + 1, 7))
        H, g, B, c = random_subproblem(rng, n, p, scale_c=1.0)
        c = np.abs(c) + 0.2  # every constraint violated at x = 0
        x, sol = dense_cpo_step(H, g, B, c, delta)
        # the linearised feasible set misses the trust region iff min ½xᵀHx on it exceeds δ
        feas = _min_norm_feasible(H, B, c)
        assert (sol.case == "recovery") == (feas.fun > delta + 1e-7), (feas.fun, sol)
        if sol.case != "recovery":
            continue
        # recovery: the steepest decrease of the summed violated costs inside the trust region
        ref = _steepest_descent_in_trust_region(H, B.sum(1), delta)
        np.testing.assert_allclose(x, ref.x, atol=1e-5)
        done += 1
    assert done >= 10


def test_cpo_neural_direction_equals_dense_subproblem():
    """The CG/Fisher-vector pipeline gives the dense sub-problem's step on a 4-parameter policy."""
    pol = linear_policy(seed=3)
    data = bandit(pol, n=600, cost_returns=(1.0,), coupling=1.0, dtype=torch.float64)
    cons = ConstraintSpec.make([1.001])
    cfg = CPOConfig(max_kl=0.01, cg_iters=20, fisher_samples=10_000, fisher_damping=0.01)
    dirn = cpo_direction(pol, data, cons, cfg)
    assert dirn.solution.case == "constrained"

    dist = functional_policy(pol)
    phi = flat_params(pol)
    w = dirn.weights
    old = pol(data.obs)
    old = (old[0].detach(), old[1].detach())

    def kl(theta):
        return w @ gaussian_kl(*old, *dist(theta, data.obs))

    H = torch.autograd.functional.hessian(kl, phi).numpy() + 0.01 * np.eye(phi.numel())
    x, sol = dense_cpo_step(H, dirn.g.numpy(), dirn.B.numpy(), dirn.excess, 0.01)
    np.testing.assert_allclose(dirn.step.numpy(), x, rtol=1e-6, atol=1e-9)
    assert sol.case == dirn.solution.case


def test_cpo_step_respects_binding_constraint_and_recovers():
    pol = GaussianMLPPolicy(2, 1, seed=1)
    data = bandit(pol, cost_returns=(1.0,), coupling=0.5)
    new, info = cpo_step(pol, data, ConstraintSpec.make([1.02]), CPOConfig())
    assert info.case == "constrained" and info.multipliers[0] > 0
    assert info.certification in ("accepted", "backtracked")
    assert info.predicted_costs[0] <= 1.02 + 1e-9
    assert info.trust_region_kl <= 0.01
    assert info.predicted_objective > 0 and mean_shift(pol, new, data.obs) > 0
    # cost advantage ∝ reward advantage: g ∥ b, the trust region is not binding and the step
    # goes to the constraint's boundary (the degenerate "vertex" case), not beyond it
    data = bandit(pol, cost_returns=(1.0,))
    new, info = cpo_step(pol, data, ConstraintSpec.make([1.02]), CPOConfig())
    assert info.case == "vertex" and info.certification == "accepted"
    assert info.predicted_costs[0] == pytest.approx(1.02, abs=2e-3)
    assert mean_shift(pol, new, data.obs) == pytest.approx(0.02, abs=3e-3)
    # far above the limit: the recovery step lowers the action (and so the cost)
    data = bandit(pol, cost_returns=(2.0,))
    new, info = cpo_step(pol, data, ConstraintSpec.make([1.0]), CPOConfig())
    assert info.case == "recovery" and info.certification != "rejected"
    assert info.predicted_costs[0] < 2.0
    assert mean_shift(pol, new, data.obs) < 0
    json.dumps(info.as_dict())


# --- CRPO ---------------------------------------------------------------------------------------


def test_crpo_branch_switching():
    assert crpo_branch([1.0], [1.0], 0.0) == -1  # at the limit: reward step
    assert crpo_branch([1.01], [1.0], 0.0) == 0
    assert crpo_branch([1.01], [1.0], 0.05) == -1  # within the tolerance
    # several violated: the largest excess relative to the limit wins
    assert crpo_branch([12.0, 3.5], [10.0, 3.0], 0.0) == 0
    assert crpo_branch([10.5, 3.5], [10.0, 3.0], 0.0) == 1


def test_crpo_step_lowers_violated_cost_else_raises_reward():
    pol = GaussianMLPPolicy(2, 1, seed=2)
    data = bandit(pol, cost_returns=(1.5,))  # cost rises with the action
    new, info = crpo_step(pol, data, ConstraintSpec.make([1.0]), CRPOConfig())
    assert info.branch == "cost" and info.constraint == 0
    assert info.predicted_costs[0] < 1.5 and mean_shift(pol, new, data.obs) < 0
    new, info = crpo_step(pol, data, ConstraintSpec.make([1.0]), CRPOConfig(tolerance=1.0))
    assert info.branch == "reward" and info.constraint == -1
    assert mean_shift(pol, new, data.obs) > 0  # reward step ignores the (tolerated) cost
    assert info.certification in ("accepted", "backtracked") and info.kl > 0


# --- PPO-Lagrangian -----------------------------------------------------------------------------


def test_ppo_lagrangian_multiplier_adam_update():
    s0 = MultiplierState.initial(2, 0.0)
    # violation on cost 0, slack on cost 1: λ₀ rises by exactly lr (Adam's first step is
    # lr·sign(G)), λ₁ would fall below 0 and is clipped
    s1 = multiplier_update(s0, [1.5, 0.2], [1.0, 1.0], lr=0.05, max_value=10.0)
    np.testing.assert_allclose(s1.multipliers, [0.05, 0.0], atol=1e-7)
    assert s1.steps == 1
    # second step by hand
    g1, g2 = np.array([-0.5, 0.8]), np.array([-0.1, 0.8])
    m = 0.9 * (0.1 * g1) + 0.1 * g2
    v = 0.999 * (0.001 * g1**2) + 0.001 * g2**2
    step = 0.05 * (m / (1 - 0.9**2)) / (np.sqrt(v / (1 - 0.999**2)) + 1e-8)
    s2 = multiplier_update(s1, [1.1, 0.2], [1.0, 1.0], lr=0.05, max_value=10.0)
    np.testing.assert_allclose(s2.multipliers, np.clip(s1.multipliers - step, 0, 10), rtol=1e-10)
    # the cap
    big = MultiplierState(np.array([9.99]), np.zeros(1), np.zeros(1), 0)
    assert multiplier_update(big, [5.0], [1.0], lr=1.0, max_value=10.0).multipliers[0] == 10.0


def test_ppo_lagrangian_step_threads_state_and_trades_off():
    pol = GaussianMLPPolicy(2, 1, seed=4)
    data = bandit(pol, n=2000, cost_returns=(2.0,), slopes=(2.0,))
    cfg = PPOLagrangianConfig(epochs=5, multiplier_lr=0.5)
    new, info = ppo_lagrangian_step(pol, data, ConstraintSpec.make([1.0]), cfg)
    assert info.state.steps == 1
    np.testing.assert_allclose(info.multipliers, [0.5], atol=1e-6)
    # λ = 0.5, slope 2: mixed score (A − 0.5·2A)/1.5 = 0 → no systematic move; with the state
    # carried the multiplier keeps rising and the policy then lowers the (costly) action
    state = info.state
    for _ in range(3):
        _, info = ppo_lagrangian_step(pol, data, ConstraintSpec.make([1.0]), cfg, state)
        state = info.state
    assert state.steps == 4 and state.multipliers[0] > 1.5
    new, info = ppo_lagrangian_step(pol, data, ConstraintSpec.make([1.0]), cfg, state)
    assert mean_shift(pol, new, data.obs) < 0
    # without a constraint violation λ stays 0 and PPO raises the reward
    new, info = ppo_lagrangian_step(pol, data, ConstraintSpec.make([10.0]), cfg)
    assert info.multipliers[0] == 0.0 and mean_shift(pol, new, data.obs) > 0


# --- FOCOPS -------------------------------------------------------------------------------------


def test_focops_target_weights_are_the_closed_form():
    gen = torch.Generator().manual_seed(0)
    scores = torch.randn(50, generator=gen, dtype=torch.float64) * 3
    lam = 0.7
    logw = focops_target_log_weights(scores, lam)
    ref = np.exp(scores.numpy() / lam) / np.exp(scores.numpy() / lam).sum()
    np.testing.assert_allclose(np.exp(logw.numpy()), ref, rtol=1e-12)
    base = torch.log(torch.rand(50, generator=gen, dtype=torch.float64))
    logw = focops_target_log_weights(scores, lam, base)
    ref = np.exp(base.numpy() + scores.numpy() / lam)
    np.testing.assert_allclose(np.exp(logw.numpy()), ref / ref.sum(), rtol=1e-12)


def test_focops_multiplier_update():
    nu = focops_multiplier_update([0.5, 0.1], [1.5, 0.5], [1.0, 1.0], lr=0.1, max_value=2.0)
    np.testing.assert_allclose(nu, [0.55, 0.05])
    assert focops_multiplier_update([1.99], [100.0], [1.0], 0.1, 2.0)[0] == 2.0
    assert focops_multiplier_update([0.0], [0.0], [1.0], 0.1, 2.0)[0] == 0.0


def test_focops_projection_reaches_the_tilted_gaussian():
    """π_k = N(μ(s), σ²), B = (1 − ν·slope)(a − μ): π* = N(μ + σ²(1 − ν slope)/λ, σ²)."""
    for nu0, slope in ((0.0, 1.0), (0.5, 1.0)):
        pol = GaussianMLPPolicy(2, 1, seed=5, init_log_std=-0.5)
        data = bandit(pol, n=8000, cost_returns=(1.0,), slopes=(slope,))
        cfg = FOCOPSConfig(
            temperature=1.5,
            kl_bound=10.0,
            lr=0.01,
            epochs=150,
            minibatches=1,
            normalize_advantages=False,
            multiplier_lr=0.0,
        )
        state = FOCOPSState(np.array([nu0]), 0)
        new, info = focops_step(pol, data, ConstraintSpec.make([5.0]), cfg, state)
        np.testing.assert_allclose(info.multipliers, [nu0])
        sigma2 = float(np.exp(-1.0))
        expected = sigma2 * (1 - nu0 * slope) / 1.5
        assert mean_shift(pol, new, data.obs) == pytest.approx(expected, rel=0.15, abs=0.01)
        with torch.no_grad():
            assert float(new.log_std[0]) == pytest.approx(-0.5, abs=0.05)


def test_focops_per_state_kl_mask():
    """States whose KL(π_θ ‖ π_k) exceeds δ contribute nothing to the projection's gradient."""
    pol = linear_policy(seed=6)
    data = bandit(pol, n=300, dtype=torch.float64)
    with torch.no_grad():
        old = pol(data.obs)
    new = pol.clone()
    with torch.no_grad():  # a state-dependent shift: KL grows with |s₀|
        new.mean_head.weight.add_(torch.tensor([[0.3, 0.0]], dtype=torch.float64))
        kl = gaussian_kl(*new(data.obs), *old)
    delta = float(kl.median())
    keep = kl <= delta
    scores = data.advantages

    def grads(loss):
        new.zero_grad()
        loss.backward()
        return torch.cat([p.grad.reshape(-1) for p in new.parameters()])

    args = (data.actions, data.log_probs, old, scores, 1.5)
    g_mask = grads(focops_loss(new, data.obs, *args, delta))
    sub = (data.actions[keep], data.log_probs[keep], (old[0][keep], old[1][keep]), scores[keep])
    g_ref = grads(focops_loss(new, data.obs[keep], *sub, 1.5, 1e9)) * keep.double().mean()
    torch.testing.assert_close(g_mask, g_ref, rtol=1e-4, atol=1e-7)
    g_none = grads(focops_loss(new, data.obs, *args, 0.0))
    assert float(g_none.abs().max()) == 0.0


def test_focops_kl_bound_limits_the_step():
    pol = GaussianMLPPolicy(2, 1, seed=6)
    data = bandit(pol, n=4000)
    loose = FOCOPSConfig(kl_bound=10.0, epochs=40, lr=0.001, normalize_advantages=False)
    tight = FOCOPSConfig(kl_bound=0.002, epochs=40, lr=0.001, normalize_advantages=False)
    _, info_loose = focops_step(pol, data, ConstraintSpec.make([5.0]), loose)
    _, info_tight = focops_step(pol, data, ConstraintSpec.make([5.0]), tight)
    assert info_loose.kl > 0.05
    assert info_tight.kl < 0.005 and info_tight.epochs < loose.epochs


# --- PG -----------------------------------------------------------------------------------------


def test_pg_step_is_one_gradient_step():
    pol = linear_policy(seed=7)
    data = bandit(pol, n=500, cost_returns=(0.5,), slopes=(-1.0,), dtype=torch.float64)
    cons = ConstraintSpec.make([1.0])
    for penalty in (0.0, 2.0):
        cfg = PGConfig(lr=0.3, penalty=penalty, normalize_advantages=False)
        new, info = pg_step(pol, data, cons, cfg)
        w = torch.full((500,), 1 / 500, dtype=torch.float64)
        adv, cadv = centred_advantages(data, w)
        score = adv - penalty * cadv[:, 0]
        dist = functional_policy(pol)
        phi = flat_params(pol).requires_grad_(True)
        mean, log_std = dist(phi, data.obs)
        logp = -(0.5 * ((data.actions - mean) / log_std.exp()) ** 2 + log_std).sum(-1)
        (grad,) = torch.autograd.grad((w * logp) @ score, phi)
        np.testing.assert_allclose(
            flat_params(new).numpy(), (flat_params(pol) + 0.3 * grad).numpy(), rtol=1e-10
        )
        assert info.grad_norm == pytest.approx(float(grad.norm()))


# --- registry and input checks -----------------------------------------------------------------


def test_rules_are_registered_and_check_their_input():
    assert {"dual", "pg", "cpo", "crpo", "ppo-lagrangian", "focops"} <= set(rules())
    pol = GaussianMLPPolicy(2, 1, seed=8)
    data = bandit(pol, n=200)
    for name in ("pg", "cpo", "crpo", "ppo-lagrangian", "focops"):
        rule, cls = get_rule(name)
        new, info = rule(pol, data, ConstraintSpec.make([1.0]), cls(), None)
        assert np.asarray(info.predicted_costs).shape == (1,)
        json.dumps(info.as_dict())
        with pytest.raises(UserError, match="thresholds"):
            rule(pol, data, ConstraintSpec.make([1.0, 2.0]), cls(), None)
