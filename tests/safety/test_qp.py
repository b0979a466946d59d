"""Tests for safe_torchrl.safety.qp: the certified batched QP solver.

Reference answers come from cvxpy + Clarabel; the problem families are those of
:mod:`safe_torchrl.testing.qp_problems`.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_torchrl.safety import native
from safe_torchrl.safety._qp import _exact as qp_exact  # _ENUM_DIRECT_MAX picks the torch method
from safe_torchrl.safety.qp import QPSolution, kkt_residual, solve_qp, solve_qp_full
from safe_torchrl.testing.qp_problems import cvx_solve, generic_problems, hocbf_problems, reference

cp = pytest.importorskip("cvxpy")

F64 = torch.float64


# --------------------------------------------------------------------------
# problem generators and reference solver
# --------------------------------------------------------------------------


def rel_err(z, z_ref):
    scale = z_ref.abs().amax(-1).clamp_min(1.0)
    return ((z.double() - z_ref).abs().amax(-1) / scale).max().item()


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(params=["native", "enumerate", "active_set"])
def path(request, monkeypatch):
    """Run a test through every exact code path: the compiled CPU kernel, and the torch
    implementation's small-batch enumeration and dual active set."""
    if request.param == "native":
        if not native.available():
            pytest.skip(native.status())
        yield request.param
        return
    monkeypatch.setattr(qp_exact, "_ENUM_DIRECT_MAX", 1 << 30 if request.param == "enumerate" else 0)
    with native.disabled():
        yield request.param


# --------------------------------------------------------------------------
# accuracy against the reference
# --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 1e-4)])
@pytest.mark.parametrize("n,n_barrier", [(3, 5), (4, 8)])
def test_hocbf_matches_cvxpy(path, dtype, tol, n, n_barrier):
    Q, p, G, h = hocbf_problems(40, n, n_barrier, dtype, seed=n)
    sol = solve_qp_full(Q, p, G, h)
    assert sol.z.dtype == dtype and bool(sol.ok.all())
    assert rel_err(sol.z, reference(Q, p, G, h, 40)) < tol
    # the sample really mixes active and inactive rows
    n_act = sol.active.sum(-1)
    assert n_act.min() == 0 or n_act.float().mean() < n
    assert (n_act > 0).any() and (sol.active.sum(0) < 40).all()


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 1e-4)])
@pytest.mark.parametrize("n,m", [(2, 6), (3, 9), (4, 12), (3, 16)])
def test_generic_matches_cvxpy(path, dtype, tol, n, m):
    Q, p, G, h = generic_problems(30, n, m, dtype, seed=10 * n + m, tight=dtype == torch.float64)
    sol = solve_qp_full(Q, p, G, h)
    assert bool(sol.ok.all())
    assert rel_err(sol.z, reference(Q, p, G, h, 30)) < tol


def test_kkt_certificate_on_many_problems():
    """Every one of 10 000 random problems is certified (the benchmark runs ≥ 1e5)."""
    for n, nb in ((3, 5), (4, 8)):
        Q, p, G, h = hocbf_problems(3000, n, nb, seed=100 + n)
        sol = solve_qp_full(Q, p, G, h)
        assert bool(sol.ok.all()) and sol.kkt_residual.max() < 1e-12
        # internal certificate == public certificate on the returned (z, lam)
        public = kkt_residual(Q, p, G, h, sol.z, sol.lam)
        assert torch.allclose(public, sol.kkt_residual, rtol=0.5, atol=1e-15)
        assert (sol.lam >= 0).all() and (sol.lam[~sol.active] == 0).all()
    for n, m in ((3, 9), (4, 12)):
        Q, p, G, h = generic_problems(2000, n, m, seed=200 + n)
        sol = solve_qp_full(Q, p, G, h)
        assert bool(sol.ok.all()) and sol.kkt_residual.max() < 1e-12


def test_float32_certificate_on_many_problems():
    Q, p, G, h = hocbf_problems(3000, 3, 5, torch.float32, seed=7)
    sol = solve_qp_full(Q, p, G, h)
    assert sol.z.dtype == torch.float32 and bool(sol.ok.all())
    assert kkt_residual(Q, p, G, h, sol.z, sol.lam).max() < 1e-5


def test_paths_agree():
    """The compiled kernel, enumeration and the dual active-set method give the same answers."""
    Q, p, G, h = generic_problems(400, 3, 10, seed=5, tight=False)  # unique multipliers
    answers = []
    old = qp_exact._ENUM_DIRECT_MAX
    try:
        with native.disabled():
            for limit in (0, 1 << 30):  # torch: dual active set, then enumeration
                qp_exact._ENUM_DIRECT_MAX = limit
                answers.append(solve_qp_full(Q, p, G, h))
    finally:
        qp_exact._ENUM_DIRECT_MAX = old
    if native.available():
        answers.append(solve_qp_full(Q, p, G, h))
    a = answers[0]
    for b in answers[1:]:
        assert torch.allclose(a.z, b.z, atol=1e-10) and torch.allclose(a.lam, b.lam, atol=1e-7)
        assert torch.equal(a.active, b.active) and torch.equal(a.ok, b.ok)


# --------------------------------------------------------------------------
# structure: padding, repeated rows, inactive constraints
# --------------------------------------------------------------------------


def test_inert_and_repeated_rows(path):
    Q, p, G, h = hocbf_problems(64, 3, 5, seed=3)
    base = solve_qp_full(Q, p, G, h)
    B, m, n = G.shape
    g = torch.Generator().manual_seed(0)
    # append 3 inert padding rows and 2 exact copies of every row, then shuffle
    G2 = torch.cat([G, torch.zeros(B, 3, n, dtype=F64), G, G], 1)
    h2 = torch.cat([h, torch.rand(B, 3, generator=g, dtype=F64) + 0.5, h, h], 1)
    perm = torch.randperm(G2.shape[1], generator=g)
    sol = solve_qp_full(Q, p, G2[:, perm], h2[:, perm])
    assert bool(sol.ok.all())
    assert torch.allclose(sol.z, base.z, atol=1e-10)
    # multipliers of a group of copies add up to the original multiplier
    lam = torch.zeros(B, G2.shape[1], dtype=F64).index_copy(1, perm, sol.lam)
    total = lam[:, :m] + lam[:, m + 3 : 2 * m + 3] + lam[:, 2 * m + 3 :]
    assert torch.allclose(total, base.lam, atol=1e-8)
    assert (lam[:, m : m + 3] == 0).all()


def test_inactive_constraints_return_unconstrained_optimum(path):
    Q, p, G, _ = generic_problems(50, 3, 9, seed=4)
    z_free = -torch.linalg.solve(Q, p.unsqueeze(-1)).squeeze(-1)
    h = (G @ z_free.unsqueeze(-1)).squeeze(-1) + 0.1 + torch.rand(50, 9, dtype=F64)
    sol = solve_qp_full(Q, p, G, h)
    assert torch.allclose(sol.z, z_free, rtol=1e-12, atol=1e-12)
    assert (sol.lam == 0).all() and not sol.active.any() and bool(sol.ok.all())


def test_no_rows_and_empty_batch():
    Q, p, _, _ = generic_problems(4, 3, 1, seed=1)
    sol = solve_qp_full(Q, p, torch.zeros(4, 0, 3, dtype=F64), torch.zeros(4, 0, dtype=F64))
    assert sol.lam.shape == (4, 0) and torch.allclose(sol.z, -torch.linalg.solve(Q, p.unsqueeze(-1)).squeeze(-1))
    sol = solve_qp_full(torch.eye(3, dtype=F64), torch.zeros(0, 3, dtype=F64), torch.zeros(0, 5, 3, dtype=F64),
                        torch.zeros(0, 5, dtype=F64))
    assert sol.z.shape == (0, 3) and sol.ok.shape == (0,)


def test_degenerate_vertex_is_certified():
    """More than n rows through the optimum (Carathéodory: a subset suffices)."""
    z_star = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    g = torch.Generator().manual_seed(2)
    G = torch.randn(8, 3, generator=g, dtype=F64)
    h = G @ z_star  # all 8 rows pass through z_star
    p = -(torch.eye(3, dtype=F64) @ (z_star + 5 * G.mean(0)))  # pulls z0 outside
    sol = solve_qp_full(torch.eye(3, dtype=F64), p, G, h)
    ref = torch.tensor(cvx_solve(np.eye(3), p.numpy(), G.numpy(), h.numpy()))
    assert bool(sol.ok) and torch.allclose(sol.z, ref, atol=1e-6)
    assert int(sol.active.sum()) <= 3


def test_infeasible_is_flagged_not_nan(path):
    G = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]], dtype=F64)
    h = torch.tensor([[-1.0, -1.0, 1.0], [1.0, 1.0, -1.0]], dtype=F64)  # x ≤ −1 & x ≥ 1; 0 ≤ −1
    with pytest.warns(RuntimeWarning, match="2 of 2"):
        z = solve_qp(torch.eye(2, dtype=F64), torch.zeros(2, 2, dtype=F64), G, h)
    assert torch.isfinite(z).all()
    sol = solve_qp_full(torch.eye(2, dtype=F64), torch.zeros(2, 2, dtype=F64), G, h)
    assert not sol.ok.any() and torch.isfinite(sol.kkt_residual).all()


# --------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------


def _nondegenerate(B, n, m, seed):
    """Random problems with every row clearly active or clearly inactive."""
    Q, p, G, h = generic_problems(4 * B, n, m, seed=seed, tight=False)
    sol = solve_qp_full(Q, p, G, h)
    slack = (G @ sol.z.unsqueeze(-1)).squeeze(-1) - h
    good = ((sol.lam > 1e-3) | (slack < -1e-3)).all(-1) & (sol.active.sum(-1) > 0)
    idx = good.nonzero().squeeze(-1)[:B]
    assert idx.numel() == B
    return Q[idx], p[idx], G[idx], h[idx]


@pytest.mark.parametrize("n,m", [(2, 5), (3, 6), (4, 7)])
def test_gradcheck(path, n, m):
    Q, p, G, h = _nondegenerate(2, n, m, seed=n)
    inputs = [t.clone().requires_grad_() for t in (Q, p, G, h)]

    def f(Q, p, G, h):
        sol = solve_qp_full(Q, p, G, h)
        return sol.z, sol.lam

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_broadcast_shared_Q():
    Q = torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=F64))
    g = torch.Generator().manual_seed(1)
    p = torch.randn(2, 3, 3, generator=g, dtype=F64)
    G = torch.randn(5, 3, generator=g, dtype=F64)
    h = torch.rand(3, 5, generator=g, dtype=F64) - 0.2
    inputs = [t.clone().requires_grad_() for t in (Q, p, G, h)]
    assert torch.autograd.gradcheck(lambda *a: solve_qp(*a), inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradients_agree_with_qpth():
    Q, p, G, h = _nondegenerate(8, 3, 7, seed=11)
    w = torch.randn(8, 3, dtype=F64)
    grads = []
    for backend in ("exact", "qpth"):
        ins = [t.clone().requires_grad_() for t in (Q, p, G, h)]
        sol = solve_qp_full(*ins, backend=backend)
        assert bool(sol.ok.all())
        (sol.z * w).sum().backward()
        grads.append([t.grad for t in ins])
    for ge, gq in zip(*grads):
        assert torch.allclose(ge, gq, atol=1e-4, rtol=1e-3)


def test_rows_off_active_set_get_zero_gradient():
    Q, p, G, h = _nondegenerate(4, 3, 8, seed=3)
    G.requires_grad_()
    h.requires_grad_()
    sol = solve_qp_full(Q, p, G, h)
    sol.z.sum().backward()
    inactive = ~sol.active
    assert (G.grad[inactive] == 0).all() and (h.grad[inactive] == 0).all()
    assert (h.grad[sol.active] != 0).any()


# --------------------------------------------------------------------------
# qpth backend
# --------------------------------------------------------------------------


def test_qpth_backend_matches_exact_on_normal_problems():
    Q, p, G, h = hocbf_problems(16, 3, 5, seed=9)
    ex = solve_qp_full(Q, p, G, h)
    qs = solve_qp_full(Q, p, G, h, backend="qpth")
    assert bool(qs.ok.all())
    assert torch.allclose(qs.z, ex.z, atol=1e-5) and torch.allclose(qs.lam, ex.lam, atol=1e-3)


def test_qpth_wrong_answers_are_flagged_and_repaired():
    """Inert padding rows (0·z ≤ 1) make qpth's interior point return wrong answers."""
    Q, p, G, h = hocbf_problems(16, 3, 5, seed=12)
    B, m, n = G.shape
    Gp = torch.cat([G, torch.zeros(B, 3, n, dtype=F64)], 1)
    hp = torch.cat([h, torch.ones(B, 3, dtype=F64)], 1)
    ex = solve_qp_full(Q, p, Gp, hp)
    qs = solve_qp_full(Q, p, Gp, hp, backend="qpth")
    wrong = (qs.z - ex.z).abs().amax(-1) > 1e-4
    assert wrong.any(), "construction no longer breaks qpth"
    assert not qs.ok[wrong].any()  # every wrong answer is flagged
    with pytest.warns(RuntimeWarning, match="failed the KKT check"):
        solve_qp(Q, p, Gp, hp, backend="qpth")
    fixed = solve_qp_full(Q, p, Gp, hp, backend="qpth", repair=True)
    assert bool(fixed.ok.all()) and torch.allclose(fixed.z, ex.z, atol=1e-6)
    # repaired elements stay differentiable
    pr = p.clone().requires_grad_()
    solve_qp(Q, pr, Gp, hp, backend="qpth", repair=True).sum().backward()
    assert torch.isfinite(pr.grad).all()


# --------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------


def _good():
    return hocbf_problems(4, 3, 5, seed=0)


@pytest.mark.parametrize("which", range(4))
def test_nan_and_inf_rejected(which):
    args = list(_good())
    for bad in (float("nan"), float("inf")):
        a = [t.clone() for t in args]
        a[which].view(-1)[0] = bad
        with pytest.raises(ValueError, match="NaN or inf"):
            solve_qp(*a)


def test_shape_errors_name_the_argument():
    Q, p, G, h = _good()
    with pytest.raises(ValueError, match=r"p must have shape \[\*B, n\] with n=3"):
        solve_qp(Q, p[..., :2], G, h)
    with pytest.raises(ValueError, match=r"G must have shape \[\*B, m, n\]"):
        solve_qp(Q, p, G[..., :2], h)
    with pytest.raises(ValueError, match=r"h must have shape \[\*B, m\] with m=9"):
        solve_qp(Q, p, G, h[..., :4])
    with pytest.raises(ValueError, match=r"Q must have shape \[\*B, n, n\]"):
        solve_qp(Q[:2], p, G, h)
    with pytest.raises(ValueError, match="batch dimensions do not broadcast"):
        solve_qp(Q, p[:3], G, h)


@pytest.mark.parametrize("kind", ["diagonal", "shared", "batched"])
def test_non_spd_Q_rejected(kind):
    _, p, G, h = _good()
    if kind == "diagonal":
        Q = torch.diag(torch.tensor([1.0, -1.0, 2.0], dtype=F64))
    elif kind == "shared":
        Q = torch.tensor([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    else:
        Q = torch.eye(3, dtype=F64).repeat(4, 1, 1)
        Q[2] = torch.tensor([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="Q must be symmetric positive definite"):
        solve_qp(Q, p, G, h)


def test_backend_errors():
    Q, p, G, h = _good()
    with pytest.raises(ValueError, match="unknown backend"):
        solve_qp(Q, p, G, h, backend="osqp")
    n = 5
    Q5, p5 = torch.eye(n, dtype=F64), torch.zeros(2, n, dtype=F64)
    G5, h5 = torch.randn(2, 6, n, dtype=F64), torch.ones(2, 6, dtype=F64)
    with pytest.raises(ValueError, match="exact backend supports n ≤ 4; use backend='qpth'"):
        solve_qp(Q5, p5, G5, h5)
    assert solve_qp(Q5, p5, G5, h5, backend="qpth").shape == (2, n)


# --------------------------------------------------------------------------
# dtypes, broadcasting, devices
# --------------------------------------------------------------------------


def test_broadcast_batch_shapes_match_explicit_expansion():
    g = torch.Generator().manual_seed(8)
    Q = torch.diag(torch.tensor([1.0, 1.0, 1e3], dtype=F64))  # shared
    p = torch.randn(2, 5, 3, generator=g, dtype=F64)
    G = torch.randn(5, 9, 3, generator=g, dtype=F64)  # broadcast over the leading 2
    h = torch.rand(9, generator=g, dtype=F64) - 0.3  # fully shared
    for dtype in (torch.float64, torch.float32):
        args = [t.to(dtype) for t in (Q, p, G, h)]
        sol = solve_qp_full(*args)
        assert sol.z.shape == (2, 5, 3) and sol.lam.shape == (2, 5, 9) and sol.ok.shape == (2, 5)
        assert sol.z.dtype == dtype and sol.lam.dtype == dtype
        flat = solve_qp_full(Q.expand(10, 3, 3).to(dtype), p.reshape(10, 3).to(dtype),
                             G.expand(2, 5, 9, 3).reshape(10, 9, 3).to(dtype), h.expand(10, 9).to(dtype))
        assert torch.allclose(sol.z.reshape(10, 3), flat.z, atol=1e-6 if dtype == torch.float32 else 1e-12)


def test_broadcast_gradient_is_sum_over_batch():
    Q, p, G, h = hocbf_problems(6, 3, 5, seed=2)
    Gs = G[0].clone().requires_grad_()  # one G for the whole batch
    solve_qp(Q, p, Gs, h).sum().backward()
    total = torch.zeros_like(Gs)
    for i in range(6):
        Gi = G[0].clone().requires_grad_()
        solve_qp(Q, p[i], Gi, h[i]).sum().backward()
        total += Gi.grad
    assert torch.allclose(Gs.grad, total, atol=1e-10)


def test_mixed_dtypes_promote():
    Q, p, G, h = hocbf_problems(3, 3, 5, seed=1)
    z = solve_qp(Q.float(), p, G.float(), h)
    assert z.dtype == torch.float64


def test_non_symmetric_Q_uses_symmetric_part():
    Q, p, G, h = generic_problems(5, 3, 6, seed=3)
    skew = torch.randn(5, 3, 3, dtype=F64)
    skew = skew - skew.mT
    assert torch.allclose(solve_qp(Q + skew, p, G, h), solve_qp(Q, p, G, h), atol=1e-12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    Q, p, G, h = hocbf_problems(512, 3, 5, seed=4)
    cpu = solve_qp_full(Q, p, G, h)
    gpu = solve_qp_full(*(t.cuda() for t in (Q, p, G, h)))
    assert bool(gpu.ok.all()) and torch.allclose(gpu.z.cpu(), cpu.z, atol=1e-10)


# --------------------------------------------------------------------------
# property-based: random shapes, always certified and self-consistent
# --------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 4),
    m=st.integers(0, 12),
    B=st.integers(1, 40),
    seed=st.integers(0, 2**31 - 1),
    tight=st.booleans(),
)
def test_random_problems_certified(n, m, B, seed, tight):
    Q, p, G, h = generic_problems(B, n, m, seed=seed, tight=tight)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # solve_qp must not warn on feasible problems
        z = solve_qp(Q, p, G, h)
    sol = solve_qp_full(Q, p, G, h)
    assert isinstance(sol, QPSolution)
    assert torch.equal(z, sol.z) and bool(sol.ok.all())
    assert (sol.active.sum(-1) <= n).all()
    assert (kkt_residual(Q, p, G, h, sol.z, sol.lam) < 1e-10).all()
    if B:  # optimality: no feasible point of a random direction is better
        obj = lambda z: 0.5 * (z.unsqueeze(-2) @ Q @ z.unsqueeze(-1)).squeeze((-1, -2)) + (p * z).sum(-1)  # noqa: E731
        step = 1e-3 * torch.randn(B, n, dtype=F64, generator=torch.Generator().manual_seed(seed))
        zt = sol.z + step
        feas = ((G @ zt.unsqueeze(-1)).squeeze(-1) <= h).all(-1)
        assert (obj(zt)[feas] >= obj(sol.z)[feas] - 1e-12).all()
