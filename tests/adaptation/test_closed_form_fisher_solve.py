"""The natural candidate's Fisher solve by the closed-form operator (issue 22, ``fisher_solve``).

``FisherSolve(operator="closed-form")`` is solved in the per-task driver too by the policy
class's hand-written Fisher operator and one conjugate gradient over all right-hand sides in
lockstep, instead of autograd double backprop per product and one conjugate gradient per
right-hand side. Checked here:

- the solutions x = (F + λI)⁻¹b against an explicit dense Fisher matrix (the Hessian of the
  weighted KL by ``torch.autograd.functional.hessian``) on tiny policies, in float64 with as
  many CG iterations as parameters (exact up to rounding): relative error ≤ 1e-8;
- against the reference solve with the rules' 10 iterations (the same Krylov iterates, the
  same matrix summed in another order), on the tiny policies: ≤ 1e-9 relative in float64,
  ≤ 1e-3 in float32 (measured ≤ 3e-13 and ≤ 1e-5);
- the moments of the natural candidate (v = F⁻¹g, W = F⁻¹B, q, r, S) on point-circle against
  float64, and whole ``dual`` steps with ``fisher_solve: closed-form`` against ``reference`` on
  the exact families;
- classes without a closed form fall back to the reference, bit for bit.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch.func import functional_call

from safemeta.adaptation.batched import FisherSolve, run_serial, solve_serial
from safemeta.policies.batched import closed_form_operator
from safemeta.policies.categorical import TabularSoftmaxPolicy
from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.policies.params import flat_params


def _dense_fisher(policy, obs, weights) -> torch.Tensor:
    """∇²_θ Σ_n w_n KL(π_θk(.|s_n) ‖ π_θ(.|s_n)) at θ_k, as a dense (P, P) matrix."""
    names = [n for n, _ in policy.named_parameters()]
    shapes = [p.shape for _, p in policy.named_parameters()]
    sizes = [p.numel() for _, p in policy.named_parameters()]
    with torch.no_grad():
        old = policy(obs)

    def kl(theta):
        params = {n: t.view(s) for n, t, s in zip(names, torch.split(theta, sizes), shapes)}
        new = functional_call(policy, params, (obs,))
        return weights @ policy.dist_kl(old, new).to(weights.dtype)

    return torch.autograd.functional.hessian(kl, flat_params(policy))


def _tiny(kind: str, seed: int = 0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    if kind == "table":
        pol = TabularSoftmaxPolicy(4, 3, logits=torch.randn(4, 3, generator=g).numpy())
        obs = torch.eye(4)[torch.randint(0, 4, (30,), generator=g)]
    else:
        activation, state_dependent = kind.split("/")
        pol = GaussianMLPPolicy(
            3,
            2,
            (4,),
            activation=activation,
            state_dependent_std=state_dependent == "state",
            seed=seed,
        )
        obs = torch.randn(30, 3, generator=g)
    pol = pol.to(dtype)
    w = torch.rand(obs.shape[0], generator=g, dtype=dtype)
    return pol, obs.to(dtype), w / w.sum(), g


KINDS = ["tanh/free", "relu/free", "elu/state", "gelu/state", "table"]


@pytest.mark.parametrize("kind", KINDS)
def test_closed_form_solve_equals_the_dense_fisher_solve(kind):
    pol, obs, w, g = _tiny(kind)
    P = flat_params(pol).numel()
    damping = 0.01
    H = _dense_fisher(pol, obs, w) + damping * torch.eye(P, dtype=torch.float64)
    # large right-hand sides: CG's absolute stopping rule ‖r‖² ≤ 1e-10 is then a relative
    # residual of ~1e-10, and with as many iterations as parameters (a few more for rounding)
    # CG is exact
    rhs = 1e4 * torch.randn(3, P, generator=g, dtype=torch.float64)
    req = FisherSolve(pol, obs, w, damping, rhs, iters=P + 5, operator="closed-form")
    sol = solve_serial(req)
    expect = torch.linalg.solve(H, rhs.T).T
    rel = torch.linalg.norm(sol.x - expect, dim=1) / torch.linalg.norm(expect, dim=1)
    assert float(rel.max()) <= 1e-8, rel
    # the operator handed back for the step's quadratic forms is the same damped matrix
    v = rhs[0]
    torch.testing.assert_close(sol.fvp(v), H @ v, rtol=1e-10, atol=1e-12)
    assert isinstance(sol.fvp(v), torch.Tensor) and sol.fvp(v).shape == (P,)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-3)])
def test_closed_form_solve_equals_the_reference_solve(kind, dtype, tol):
    """The rules' 10 iterations (not converged): the same iterates as the autograd reference."""
    pol, obs, w, g = _tiny(kind, seed=1, dtype=dtype)
    P = flat_params(pol).numel()
    rhs = torch.randn(2, P, generator=g, dtype=dtype)
    ref = solve_serial(FisherSolve(pol, obs, w, 0.01, rhs, 10))
    new = solve_serial(FisherSolve(pol, obs, w, 0.01, rhs, 10, operator="closed-form"))
    rel = torch.linalg.norm(new.x - ref.x, dim=1) / torch.linalg.norm(ref.x, dim=1)
    assert float(rel.max()) <= tol, rel


def test_the_mean_kl_request_uses_uniform_weights():
    pol, obs, _, g = _tiny("tanh/free")
    P = flat_params(pol).numel()
    rhs = 1e4 * torch.randn(1, P, generator=g, dtype=torch.float64)
    uniform = torch.full((obs.shape[0],), 1.0 / obs.shape[0], dtype=torch.float64)
    a = solve_serial(FisherSolve(pol, obs, None, 0.1, rhs, P + 5, operator="closed-form"))
    H = _dense_fisher(pol, obs, uniform) + 0.1 * torch.eye(P, dtype=torch.float64)
    torch.testing.assert_close(a.x[0], torch.linalg.solve(H, rhs[0]), rtol=1e-8, atol=1e-10)


def test_a_class_without_a_closed_form_gets_the_reference_bit_for_bit():
    class Subclassed(GaussianMLPPolicy):  # not the exact class: no hand-written operator
        pass

    pol = Subclassed(3, 2, (4,), seed=0)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(20, 3, generator=g)
    w = torch.full((20,), 0.05)
    assert closed_form_operator(pol, obs, w, 0.01) is None
    rhs = torch.randn(2, flat_params(pol).numel(), generator=g)
    ref = solve_serial(FisherSolve(pol, obs, w, 0.01, rhs, 10))
    new = solve_serial(FisherSolve(pol, obs, w, 0.01, rhs, 10, operator="closed-form"))
    assert torch.equal(new.x, ref.x)


def test_an_unknown_operator_is_refused():
    pol, obs, w, g = _tiny("tanh/free")
    with pytest.raises(ValueError, match="operator"):
        FisherSolve(pol, obs, w, 0.01, torch.zeros(1, 3), 10, operator="dense")


# --- the natural candidate and the dual step ----------------------------------------------------


def _point_circle_batch(episodes=10):
    from safemeta import tasks as task_api
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    family = task_api.make("safety-point-circle")
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    tasks = family.sample_test(1, seed=0)
    with Sampler(family, episodes, seed=0) as sampler:
        data = estimate(sampler.sample(tasks, policy)[0])
    return family, policy, data


def _as_float64(req: FisherSolve) -> FisherSolve:
    import copy

    return FisherSolve(
        copy.deepcopy(req.policy).double(),
        req.obs.double(),
        req.weights.double(),
        req.damping,
        req.rhs.double(),
        req.iters,
    )


def test_natural_moments_closed_form_equal_the_reference():
    """v = F⁻¹g and W = F⁻¹B of the natural candidate (float32, 10 CG iterations on 556
    states of point-circle) against the same 10 iterations in float64: the closed form is within
    1e-2 (measured 1.6e-3 and 1.3e-3), and so are q = gᵀv, r = Bᵀv, S = BᵀW. The float32
    reference is farther (measured 1.2e-3 and 2.8e-2: autograd's float32 rounding, amplified by
    CG, is the larger error; checked to 0.2 only, it depends on the machine's rounding). The
    gradients g, B are the same bits."""
    from safemeta.adaptation.base import horizon_factor, visitation_weights
    from safemeta.adaptation.dual import DualConfig, natural_moments_gen

    _, policy, data = _point_circle_batch()
    moments, requests = {}, {}
    for solve in ("closed-form", "reference"):
        cfg = DualConfig(fisher_solve=solve)
        nu, h = visitation_weights(data, cfg.visitation), horizon_factor(data)

        def capture(req, solve=solve):
            requests[solve] = req
            return solve_serial(req)

        moments[solve] = run_serial(natural_moments_gen(policy, data, cfg, nu, h), capture)
    assert requests["closed-form"].operator == "closed-form"
    assert requests["reference"].operator == "reference"
    exact = solve_serial(_as_float64(requests["reference"])).x  # 10 iterations, float64
    a, b = moments["closed-form"], moments["reference"]
    assert torch.equal(a.g, b.g) and torch.equal(a.B, b.B)  # the gradients are untouched
    for m, tol in ((a, 1e-2), (b, 0.2)):
        x = torch.cat([m.v[:, None], m.W], 1).T.double()
        rel = torch.linalg.norm(x - exact, dim=1) / torch.linalg.norm(exact, dim=1)
        assert float(rel.max()) <= tol, rel
    g, B = a.g.double(), a.B.double()
    v, W = exact[0], exact[1:].T
    assert a.q == pytest.approx(float(g @ v), rel=1e-2)
    r, S = (B.T @ v).numpy(), (B.T @ W).numpy()
    np.testing.assert_allclose(a.r, r, rtol=1e-2, atol=1e-2 * np.abs(r).max())
    np.testing.assert_allclose(a.S, S, rtol=1e-2, atol=1e-2 * np.abs(S).max())
    # the remembered operator is the closed-form one: xᵀFx as the reference computes it
    x = a.v / torch.linalg.norm(a.v)
    assert float(x @ a.fvp(x)) == pytest.approx(float(x @ b.fvp(x)), rel=1e-4)


@pytest.mark.parametrize("problem", ["bandit", "tabular"])
def test_dual_step_with_the_closed_form_solve_stays_close_to_the_reference(problem):
    """One whole step on the exact families of ``verify-sampled`` (a Gaussian MLP on the
    context bandit, a table on the tabular CMDP) with limits every candidate meets: the same
    decision on every task, and the step θ' − θ within 1e-3 of its length (measured: ≤ 2e-5 and
    ≤ 7e-7). Not on point-circle: there the float32 step itself moves by 1–20 % of its length when
    θ is scaled by 1 + 1e-7 (10 CG steps on an ill-conditioned Fisher), so the comparison is
    made on the solve, against float64, above."""
    from safemeta.adaptation.base import ConstraintSpec
    from safemeta.adaptation.dual import DualConfig, dual_step
    from safemeta.experiments.verify_sampled import make_problem
    from safemeta.rollouts import Sampler, estimate

    prob = make_problem(problem, "loose")
    fam = prob.family
    tasks = fam.sample_test(3, seed=0)
    policies = [prob.start_policy(t) for t in tasks]
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, np.float64) + 1e3)
    with Sampler(fam, 100, seed=0) as sampler:
        datas = [estimate(b) for b in sampler.sample(tasks, policies)]
    outcomes = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for pol, data in zip(policies, datas):
            out = {
                solve: dual_step(pol, data, cons, DualConfig(fisher_solve=solve))
                for solve in ("closed-form", "reference")
            }
            (pa, ia), (pb, ib) = out["closed-form"], out["reference"]
            assert ia.certification == ib.certification
            outcomes.append(ia.certification)
            theta = flat_params(pol)
            ref = flat_params(pb) - theta
            gap = float(torch.linalg.norm(flat_params(pa) - theta - ref))
            assert gap <= 1e-3 * float(torch.linalg.norm(ref)) + 1e-9, gap
    assert "rejected" not in outcomes, outcomes  # steps were taken
