"""The exact backend's compiled CPU kernel (safe_torchrl.safety.native).

Accuracy against cvxpy, gradcheck, inert/repeated rows and infeasibility run through the kernel
in tests/safety/test_qp.py (the ``path`` fixture); here: what is particular to the kernel — it is
built and used where a C compiler exists, it agrees with the torch implementation answer by
answer and gradient by gradient, its thread split changes nothing, uncertified answers fall
back to torch, and building it is safe from a fresh cache and from parallel processes. What the
kernel is not trusted with (its cache, its library file, its answers, its stack) is tested in
tests/safety/test_kernel_trust.py.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys

import pytest
import torch

from safe_torchrl.safety import native, solve_qp_full
from safe_torchrl.testing.qp_problems import generic_problems, hocbf_problems

F64 = torch.float64
needs_kernel = pytest.mark.skipif(not native.available(), reason=native.status())


def test_kernel_is_used_where_a_compiler_exists():
    if shutil.which(os.environ.get("CC", "cc")) is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler on this machine: the torch implementation is used")
    assert native.available(), native.status()
    assert native.status().startswith("native")
    with native.disabled():
        assert not native.available() and "disabled" in native.status()
    assert native.available()


def _both(Q, p, G, h, grads=True):
    """Solutions (and gradients of a random linear loss) from the kernel and from torch."""
    out = []
    w = None
    for use_native in (True, False):
        ins = [t.clone().requires_grad_(grads) for t in (Q, p, G, h)]
        if use_native:
            sol = solve_qp_full(*ins)
        else:
            with native.disabled():
                sol = solve_qp_full(*ins)
        if grads:
            if w is None:
                g = torch.Generator().manual_seed(1)
                w = (torch.randn(sol.z.shape, generator=g, dtype=sol.z.dtype),
                     torch.randn(sol.lam.shape, generator=g, dtype=sol.lam.dtype))
            ((sol.z * w[0]).sum() + (sol.lam * w[1]).sum()).backward()
        out.append((sol, [t.grad for t in ins] if grads else None))
    return out


@needs_kernel
@pytest.mark.parametrize("n,m", [(1, 3), (2, 9), (3, 9), (4, 14), (3, 32)])
def test_kernel_matches_torch_answer_by_answer(n, m):
    Q, p, G, h = generic_problems(2000, n, m, seed=10 * n + m, tight=False)
    (a, ga), (b, gb) = _both(Q, p, G, h)
    assert torch.equal(a.ok, b.ok) and bool(a.ok.all())
    assert torch.equal(a.active, b.active)
    scale = 1 + b.z.abs().amax(-1, keepdim=True)
    assert ((a.z - b.z).abs() / scale).max() < 1e-11
    assert ((a.lam - b.lam).abs() / (1 + b.lam.abs().amax(-1, keepdim=True))).max() < 1e-9
    for x, y in zip(ga, gb):
        assert ((x - y).abs() / (1 + y.abs().amax())).max() < 1e-8


@needs_kernel
def test_kernel_matches_torch_on_hocbf_problems_in_float32():
    Q, p, G, h = hocbf_problems(3000, 3, 5, torch.float32, seed=4)
    (a, _), (b, _) = _both(Q, p, G, h, grads=False)
    assert a.z.dtype == torch.float32 and bool(a.ok.all()) and torch.equal(a.ok, b.ok)
    assert (a.z - b.z).abs().max() <= 1e-6


@needs_kernel
def test_infeasible_and_padded_problems_are_flagged_identically():
    Q, p, G, h = generic_problems(500, 3, 9, seed=3, tight=False)
    h = h.clone()
    h[::3] -= 3.0  # many of these become infeasible
    G = torch.cat([G, torch.zeros(500, 2, 3, dtype=F64), G[:, :2]], 1)  # inert rows and repeats
    h = torch.cat([h, torch.ones(500, 2, dtype=F64), h[:, :2]], 1)
    (a, _), (b, _) = _both(Q, p, G, h, grads=False)
    assert torch.equal(a.ok, b.ok) and 0 < int((~a.ok).sum()) < 500
    assert torch.isfinite(a.z).all()
    good = a.ok
    assert torch.allclose(a.z[good], b.z[good], atol=1e-10)


@needs_kernel
def test_thread_split_changes_nothing():
    Q, p, G, h = hocbf_problems(5000, 3, 5, seed=11)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = solve_qp_full(Q, p, G, h)
        torch.set_num_threads(3)  # uneven split of 5000 elements
        three = solve_qp_full(Q, p, G, h)
    finally:
        torch.set_num_threads(old)
    for x, y in zip(one, three):
        assert torch.equal(x, y)


@needs_kernel
def test_uncertified_kernel_answers_fall_back_to_torch(monkeypatch):
    """With one active-set step allowed the kernel cannot finish problems with ≥ 2 active rows;
    those are solved again by the torch implementation and still certified."""
    Q, p, G, h = hocbf_problems(400, 3, 5, seed=2)
    calls = []
    real = native.forward

    def spy(*args):
        out = real(*args)
        calls.append(int((~out[3]).sum()))  # (z, rows, lam_s, found)
        return out

    monkeypatch.setattr(native, "forward", spy)
    sol = solve_qp_full(Q, p, G, h, max_iter=1)
    assert calls and calls[0] > 0  # the kernel gave up on some
    ref = solve_qp_full(Q, p, G, h)
    assert bool(sol.ok.all()) and torch.allclose(sol.z, ref.z, atol=1e-10)


@needs_kernel
def test_kernel_rejects_bad_values_like_torch():
    Q, p, G, h = hocbf_problems(8, 3, 5)
    p = p.clone()
    p[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        solve_qp_full(Q, p, G, h)
    bad_Q = torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match="positive definite"):
        solve_qp_full(bad_Q, p.nan_to_num(), G, h)


def _python(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True,
                          text=True, timeout=240)


def test_fresh_cache_parallel_builds_and_opt_out(tmp_path, monkeypatch):
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    code = ("from safe_torchrl.safety import native, solve_qp_full; import torch;"
            "s = solve_qp_full(torch.eye(2, dtype=torch.float64), torch.tensor([[-2.0, 0.0]], dtype=torch.float64),"
            " torch.tensor([[[1.0, 0.0]]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64));"
            "print(native.status(), s.z.tolist())")
    env = {"SAFE_TORCHRL_CACHE": str(tmp_path / "cache")}
    procs = [subprocess.Popen([sys.executable, "-c", code], env={**os.environ, **env}, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=240) for p in procs]
    for (out, err), p in zip(outs, procs):
        assert p.returncode == 0, err
        assert out.startswith("native") and "[[1.0, 0.0]]" in out
    cache = tmp_path / "cache"
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700  # created private
    # one complete kernel and the record of its digest, the lock, no temporary left behind
    names = sorted(p.name for p in cache.iterdir())
    assert len(names) == 3 and names[0] == ".lock", names
    so, side = names[1], names[2]
    assert so.startswith("qp_native-") and so.endswith(".so") and side == so + ".sha256"
    assert all(so in out for out, _ in outs)  # status() names the library in use
    # the opt-out and a broken compiler, in this process (both are read when the kernel is first wanted)
    Q, p, G, h = (torch.eye(2, dtype=torch.float64), torch.tensor([[-2.0, 0.0]], dtype=torch.float64),
                  torch.tensor([[[1.0, 0.0]]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64))
    with monkeypatch.context() as m:
        m.setenv("SAFE_TORCHRL_NATIVE", "0")
        assert native.status().startswith("torch (native kernel disabled by SAFE_TORCHRL_NATIVE=0)")
        assert solve_qp_full(Q, p, G, h).z.tolist() == [[1.0, 0.0]]
    with monkeypatch.context() as m:
        m.setenv("SAFE_TORCHRL_CACHE", str(tmp_path / "other"))
        m.setenv("CC", "/nonexistent/cc")
        for name, value in (("_lib", None), ("_where", None), ("_tried", False), ("_reason", None)):
            m.setattr(native, name, value)
        assert native.status().startswith("torch (native kernel unavailable")
        assert solve_qp_full(Q, p, G, h).z.tolist() == [[1.0, 0.0]]


@needs_kernel
def test_many_rows_go_to_the_torch_implementation(monkeypatch):
    Q, p, G, h = generic_problems(16, 2, 12, seed=1, tight=False)
    ref = solve_qp_full(Q, p, G, h)
    called = []
    monkeypatch.setattr(native, "forward", lambda *a: called.append(1))  # must not be reached
    monkeypatch.setattr(native, "MAX_ROWS", 8)
    sol = solve_qp_full(Q, p, G, h)
    assert not called and bool(sol.ok.all()) and torch.allclose(sol.z, ref.z, atol=1e-10)


@needs_kernel
def test_strided_views_are_read_correctly_forward_and_backward():
    """The kernel reads raw memory: a Q that is a strided view must give what a copy gives."""
    Q, p, G, h = generic_problems(50, 3, 6, seed=0, tight=False)
    big = torch.zeros(6, 6, dtype=F64)
    big[::2, ::2] = Q[0]

    def run(view: bool):
        src = big.clone().requires_grad_()
        q = src[::2, ::2] if view else src[::2, ::2].contiguous()
        Gt = G.transpose(-1, -2).contiguous().transpose(-1, -2)  # non-contiguous G
        sol = solve_qp_full(q, p, Gt, h)
        sol.z.sum().backward()
        return sol.z, src.grad

    (za, ga), (zb, gb) = run(True), run(False)
    assert torch.equal(za, zb) and torch.equal(ga, gb)


@pytest.mark.parametrize("bad", [float("inf"), float("nan")])
def test_a_non_finite_incoming_gradient_stays_on_its_own_problems(bad):
    """An upstream inf or NaN reaches the gradients of its own problem only, as any torch op's would, and
    the backward pass completes (its torch fallback must not be handed a non-finite right-hand side)."""
    Q, p, G, h = generic_problems(64, 3, 6, seed=3, tight=False)
    p = p.clone().requires_grad_()
    z = solve_qp_full(Q, p, G, h).z
    upstream = torch.ones_like(z)
    upstream[5, 1] = bad
    z.backward(upstream)
    finite = p.grad.isfinite().all(-1)
    assert not finite[5] and finite[torch.arange(64) != 5].all()
    p_ok = p.detach().clone().requires_grad_()
    solve_qp_full(Q, p_ok, G, h).z.backward(torch.ones_like(z))
    keep = torch.arange(64) != 5
    torch.testing.assert_close(p.grad[keep], p_ok.grad[keep])
