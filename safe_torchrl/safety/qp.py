r"""Batched, certified, differentiable solver for tiny convex QPs.

Problem, for every element of an arbitrary batch ``*B``::

    minimise   ½ zᵀ Q z + pᵀ z        z ∈ Rⁿ, n ≤ 4 for the exact backend
    subject to G z ≤ h                 m rows (typically 9–32)

This is the shape of a HOCBF safety filter: z = (u, ε) with a slack ε, one
barrier row per neighbour/obstacle, box rows on u and inert padding rows.

Why a dedicated solver
----------------------
Interior-point batch solvers (qpth) need ~20 Newton iterations on (n+2m)-sized
KKT systems and occasionally return wrong answers (padding rows, degenerate
active sets).  With n ≤ 4 the problem is tiny in the *primal* dimension, so an
active-set method is exact after a handful of cheap steps, and the answer can
be certified by checking the KKT conditions.

Method (backend ``"exact"``)
---------------------------
1. **Whitening.**  With Q = L Lᵀ (Cholesky) put ẑ = Lᵀ z, Ĝ = G L⁻ᵀ and
   ẑ₀ = −L⁻¹ p.  The QP becomes the Euclidean projection of ẑ₀ onto the
   polytope {ẑ : Ĝ ẑ ≤ h}:  min ½‖ẑ − ẑ₀‖².  Diagonal or shared (unbatched)
   Q is detected and whitened with one multiply / one GEMM.
2. **Dual active set (Goldfarb–Idnani)** — batches with b·K > 4096 (K =
   number of subsets of ≤ n rows).  Rows are scaled to unit norm.  Start at
   the unconstrained optimum ẑ₀ with an empty active set S; repeatedly add
   the most violated row q (largest signed distance ĝ_qᵀẑ − h_q).  The step
   moves ẑ along −H ĝ_q (H = projector onto the orthogonal complement of
   span Ĝ_S) while the multipliers of S move along −N⁺ ĝ_q (N⁺ = pseudo-
   inverse of Ĝ_S, one row per active slot).  A *full* step makes q tight and
   adds it; a *partial* step stops when an active multiplier reaches zero and
   drops that row.  The dual objective increases monotonically and S stays
   linearly independent (|S| ≤ n), so the method terminates.  N⁺ and H are
   kept up to date with rank-one formulas on [n, n, b] tensors, so one step is
   ~85 element-wise torch calls over the whole batch.
3. **Enumeration** — small batches.  Every subset S of ≤ n rows (index
   tables built once per (m, n, device) and cached) is solved in closed form
   with one batched Cholesky of its Gram block:  λ_S = (Ĝ_SĜ_Sᵀ)⁻¹ r_S,
   r = Ĝẑ₀ − h.  Subsets with (nearly) linearly dependent rows are skipped —
   by Carathéodory an optimal multiplier supported on linearly independent
   rows always exists, so repeated / dependent / all-zero rows never hide the
   optimum.  The subset with the smallest scaled violation of primal and dual
   feasibility wins.
   Each method is the other's fallback: elements the first one does not
   certify are solved again by the other and the better certificate is kept.
4. **Finish.**  From the final active set, z and λ are computed in one shot
   (ẑ = ẑ₀ − N⁺ᵀ r_S, λ_S = N⁺ N⁺ᵀ r_S; not accumulated along the path), then
   refined by one step of iterative refinement on the KKT system of S in the
   original coordinates, and certified with :func:`kkt_residual`.  ``ok`` is
   the certificate ``kkt_residual <= tol`` (:func:`default_tol`: 1e-9 for
   float64 outputs, 1.2e-5 for float32).
5. **Compiled CPU kernel.**  On CPU the whole of steps 1–4 runs per element in
   C (:mod:`safe_torchrl.safety.native`, ``qp_native.c``: the same dual active
   set, with the active rows' QR recomputed instead of rank-one updates, the
   same refinement and certificate), split over ``torch.get_num_threads()``
   threads; the torch implementation here is the GPU path, the fallback where
   no C compiler exists, and the second opinion for every element the kernel
   does not certify.  Both give the same answers to rounding (tests/test_qp*.py
   run every accuracy test through both).
6. **Precision.**  float32 (and lower) inputs are solved in float64 and the
   answer rounded; the certificate is evaluated on the rounded answer.  The
   solver is bound by per-call overhead, not arithmetic, so this is nearly
   free, and it keeps nearly-coplanar vertices exact, which float32
   arithmetic cannot resolve.  (MPS, without float64, computes natively.)

Gradients
---------
At the solution the active rows hold with equality, so (z, λ_S) solves the
linear system  K [z; λ_S] = [−p; h_S],  K = [[Q, G_Sᵀ], [G_S, 0]].
Implicit differentiation (valid where strict complementarity holds, i.e.
away from the measure-zero set of weakly active rows) gives, for incoming
gradients (v, v_λ) and  [a; b] = K⁻¹ [v; v_λ,S]::

    ∂/∂p = −a,   ∂/∂Q = −½(a zᵀ + z aᵀ),   ∂/∂h_S = b,
    ∂/∂G_S = −(λ_S aᵀ + b zᵀ),   rows off S get zero.

With the whitened pseudo-inverse this is  v̂ = L⁻¹v,  b = N⁺(v̂ − N⁺ᵀ v_λ,S),
a = L⁻ᵀ(H v̂ + N⁺ᵀ v_λ,S): a few [B, n, n] element-wise ops, implemented as a
custom autograd function (no graph through the iterations).  The objective
only sees the symmetric part of Q, so Q is symmetrised and its gradient is
symmetric.

Backend ``"qpth"``
------------------
Calls ``qpth.qp.QPFunction`` in float64 on the flattened, fully expanded batch
(so qpth's own broadcasting, which averages instead of summing gradients, is
never used), recovers multipliers for its answer by non-negative least squares
over the near-active rows, and certifies it with the same KKT check.  Wrong
answers are reported (``ok=False``, a warning from :func:`solve_qp`) and, with
``repair=True``, replaced by the exact solver's answer.

Implementation notes
--------------------
Internally every tensor is *batch-last* (e.g. rows as [n, m, b]): reductions
over the tiny n / m axes then become a few fused multiply-adds over long
contiguous vectors, which on CPU is 10–20× cheaper than reducing a trailing
axis of length 3; masks are float 0/1 (bool tensors and ``where`` are several
times slower here).  The loop syncs with the host only on CPU (where a sync is
free) to stop early and to shrink the batch to the still-running elements.
Input validation costs one host sync (finite values, diagonal Q); the
fallback check costs one more.

Tolerances are relative: row violations are measured as distances in the
whitened space against ``64·eps·(‖ẑ₀‖ + max|h_i|/‖ĝ_i‖)``, linear dependence
as the sine between a row and the span of the others (eps^(2/3) in the
active-set method, 100·√eps for the Gram-based enumeration, which squares
the condition number), and the certificate normwise (:func:`kkt_residual`).
"""

from __future__ import annotations

import itertools
import math
import warnings
from typing import NamedTuple, Optional

import torch

from safe_torchrl.safety import native

__all__ = ["QPSolution", "solve_qp", "solve_qp_full", "kkt_residual", "MAX_EXACT_N"]

#: Largest number of variables the exact backend accepts.
MAX_EXACT_N = 4

#: Batches with ``batch * n_subsets`` at most this use enumeration directly
#: (fewer torch ops than the iterative method, so lower latency at tiny B).
_ENUM_DIRECT_MAX = 4096

#: Upper bound on elements per enumeration chunk (bounds memory for large m).
_ENUM_CHUNK_ELEMS = 1 << 21

#: Work budget (batch elements × subsets) of the enumeration fallback for
#: elements the active-set method did not certify; beyond it the remaining
#: elements keep their uncertified answer (``ok=False``).  Only infeasible
#: problems reach it in practice (e.g. m=32, n=4: 41 449 subsets each).
_FALLBACK_BUDGET = 1 << 19


class QPSolution(NamedTuple):
    """Result of :func:`solve_qp_full`.

    Attributes:
        z: ``[*B, n]`` minimiser (differentiable in Q, p, G, h).
        lam: ``[*B, m]`` KKT multipliers of ``G z <= h``: non-negative, zero off
            the active set (differentiable for the exact backend).
        active: ``[*B, m]`` bool, rows of the certified active set (the
            support of ``lam``; at most n linearly independent rows — of a
            group of repeated rows only one is listed).
        kkt_residual: ``[*B]`` scaled KKT violation, see :func:`kkt_residual`.
        ok: ``[*B]`` bool, ``kkt_residual <= tol``: the answer is certified.
    """

    z: torch.Tensor
    lam: torch.Tensor
    active: torch.Tensor
    kkt_residual: torch.Tensor
    ok: torch.Tensor


# --------------------------------------------------------------------------
# tolerances
# --------------------------------------------------------------------------


def _eps(dtype: torch.dtype) -> float:
    return torch.finfo(dtype).eps


def _feas_tol(dtype: torch.dtype) -> float:
    """Relative primal/dual feasibility slack used inside the solvers."""
    return 64.0 * _eps(dtype)


def _dep_tol(dtype: torch.dtype) -> float:
    """A row whose component orthogonal to the other active rows is below this
    fraction of its norm (the sine of the angle to their span) counts as
    linearly dependent.  eps^(2/3): far above the rounding noise of an exact
    duplicate (~n·eps), far below the angle of any vertex that float
    arithmetic can still resolve (3.7e-11 in float64, 2.4e-5 in float32)."""
    return _eps(dtype) ** (2.0 / 3.0)


def _compute_dtype(dtype: torch.dtype, device: torch.device) -> torch.dtype:
    """Arithmetic precision of the exact solver for inputs of ``dtype``.

    Lower-precision inputs are solved in float64 and the answer is rounded: the
    solver is bound by per-op overhead, not arithmetic, so this costs almost
    nothing, and it keeps nearly-coplanar vertices (which float32 arithmetic
    cannot resolve) exact.  Devices without float64 (MPS) use ``dtype``.
    """
    if dtype == torch.float64 or device.type == "mps":
        return dtype
    return torch.float64


def default_tol(dtype: torch.dtype, compute_dtype: Optional[torch.dtype] = None) -> float:
    """Default certificate threshold on :func:`kkt_residual` for outputs of ``dtype``.

    1e-9 in float64.  For lower precision solved in float64 the certificate is
    evaluated on the *rounded* answer, whose residual is a few eps: 100·eps
    (1.2e-5 in float32).  Native float32 arithmetic (MPS only): 2e-4.
    """
    compute_dtype = compute_dtype or _compute_dtype(dtype, torch.device("cpu"))
    if compute_dtype != torch.float64:
        return 2e-4
    return max(1e-9, 100.0 * _eps(dtype))


#: Threshold for the qpth backend (an interior-point method is only accurate
#: to ~1e-8 even when right; this still flags answers that are wrong).
_QPTH_TOL = 1e-6


# --------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------


def _shape_str(shape) -> str:
    return "[" + ", ".join(str(s) for s in shape) + "]"


def _check_shapes(Q, p, G, h):
    """Validate ranks/shapes; return (batch_shape, n, m, dtype)."""
    for name, t in (("Q", Q), ("p", p), ("G", G), ("h", h)):
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if Q.dim() < 2 or Q.shape[-1] != Q.shape[-2]:
        raise ValueError(f"Q must have shape [*B, n, n]; got {_shape_str(Q.shape)}")
    n = Q.shape[-1]
    if n < 1:
        raise ValueError("Q must have n >= 1 variables")
    if p.dim() < 1 or p.shape[-1] != n:
        raise ValueError(
            f"p must have shape [*B, n] with n={n} (from Q {_shape_str(Q.shape)}); got {_shape_str(p.shape)}"
        )
    if G.dim() < 2 or G.shape[-1] != n:
        raise ValueError(
            f"G must have shape [*B, m, n] with n={n} (from Q {_shape_str(Q.shape)}); got {_shape_str(G.shape)}"
        )
    m = G.shape[-2]
    if h.dim() < 1 or h.shape[-1] != m:
        raise ValueError(
            f"h must have shape [*B, m] with m={m} (from G {_shape_str(G.shape)}); got {_shape_str(h.shape)}"
        )
    try:
        batch = torch.broadcast_shapes(Q.shape[:-2], p.shape[:-1], G.shape[:-2], h.shape[:-1])
    except RuntimeError:
        raise ValueError(
            f"batch dimensions do not broadcast: Q {_shape_str(Q.shape[:-2])}, p {_shape_str(p.shape[:-1])}, "
            f"G {_shape_str(G.shape[:-2])}, h {_shape_str(h.shape[:-1])}"
        ) from None
    for name, t in (("p", p), ("G", G), ("h", h)):
        if t.device != Q.device:
            raise ValueError(f"{name} is on {t.device} but Q is on {Q.device}; put all inputs on one device")
    dtype = torch.promote_types(torch.promote_types(Q.dtype, p.dtype), torch.promote_types(G.dtype, h.dtype))
    return tuple(batch), n, m, dtype


def _value_flags(Q, p, G, h):
    """One host sync for the value checks: (all inputs finite, Q is diagonal).

    ``amax(|x|)`` propagates NaN and inf, so one reduction per input plus one
    over the off-diagonal part of Q answer both questions in a single transfer.
    """
    n = Q.shape[-1]
    zero = Q.new_zeros(())
    parts = [Q.abs().amax()] + [t.abs().amax() if t.numel() else zero for t in (p, G, h)]
    off = (Q * (1 - torch.eye(n, dtype=Q.dtype, device=Q.device))).abs().amax() if n > 1 else zero
    vals = torch.stack(parts + [off]).tolist()
    return all(math.isfinite(v) for v in vals), vals[-1] == 0.0


# --------------------------------------------------------------------------
# whitening  (Q = L Lᵀ,  ẑ = Lᵀ z,  Ĝ = G L⁻ᵀ)
# --------------------------------------------------------------------------


def _chol_inv_batched(A: torch.Tensor):
    """Unrolled Cholesky of A [n, n, b]; returns (L⁻¹ [n, n, b], min pivot/diag [b]).

    torch.linalg runs one LAPACK call per matrix, ~100× slower than these few
    element-wise ops over the batch for 3×3 / 4×4 matrices.
    """
    n = A.shape[0]
    tiny = torch.finfo(A.dtype).tiny
    L = [[None] * n for _ in range(n)]
    ratio = None
    for j in range(n):
        d = A[j, j] - sum((L[j][k] ** 2 for k in range(j)), torch.zeros_like(A[j, j]))
        rj = d / A[j, j].abs().clamp_min(tiny)
        ratio = rj if ratio is None else torch.minimum(ratio, rj)
        L[j][j] = d.clamp_min(tiny).sqrt()
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), torch.zeros_like(d))) / L[j][j]
    Li = [[torch.zeros_like(A[0, 0]) for _ in range(n)] for _ in range(n)]
    for j in range(n):
        Li[j][j] = 1.0 / L[j][j]
        for i in range(j + 1, n):
            Li[i][j] = -sum(L[i][k] * Li[k][j] for k in range(j, i)) / L[i][i]
    return torch.stack([torch.stack(row) for row in Li]), ratio


class _Whitening:
    """Maps between z and ẑ = Lᵀz for Q = L Lᵀ, on batch-last tensors [n, ..., b].

    Stores ``s`` (diagonal Q, L⁻¹ = diag(s)) or ``Linv``; either has no batch
    axis (one Q shared by the whole batch) or a trailing batch axis ``b``.
    """

    def __init__(self, Qw: torch.Tensor, diagonal: bool, shared: bool):
        self.diagonal, self.shared = diagonal, shared
        n = Qw.shape[0]
        eps, tiny = _eps(Qw.dtype), torch.finfo(Qw.dtype).tiny
        self.s = self.Linv = None
        if diagonal:
            d = torch.diagonal(Qw, dim1=0, dim2=1).T if not shared else torch.diagonal(Qw)
            bad = (d <= 0).any()
            self.s = d.clamp_min(tiny).rsqrt()  # [n] or [n, b]
        elif shared:
            L, info = torch.linalg.cholesky_ex(Qw)
            d = torch.diagonal(L) ** 2
            bad = (info != 0) | (d <= 8 * n * eps * torch.diagonal(Qw).abs()).any()
            self.Linv = torch.linalg.solve_triangular(L, torch.eye(n, dtype=Qw.dtype, device=Qw.device), upper=False)
        else:
            self.Linv, ratio = _chol_inv_batched(Qw)
            bad = (ratio <= 8 * n * eps).any()
        if bool(bad):
            raise ValueError("Q must be symmetric positive definite (Cholesky factorisation failed)")

    def _view(self, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        """Reshape a per-coordinate factor [n] / [n, b] to broadcast against X [n, ..., b]."""
        if self.shared:
            return t.view((t.shape[0],) + (1,) * (X.dim() - 1))
        return t.view((t.shape[0],) + (1,) * (X.dim() - 2) + (t.shape[-1],))

    def _apply(self, Li: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        if self.shared:  # one small GEMM
            return (Li @ X.reshape(X.shape[0], -1)).reshape(X.shape)
        n = X.shape[0]
        shape = (1,) * (X.dim() - 2) + (X.shape[-1],)
        return torch.stack([sum(Li[k, l].view(shape) * X[l] for l in range(n)) for k in range(n)])

    def inv_l(self, X: torch.Tensor) -> torch.Tensor:
        """L⁻¹ X (acting on the leading axis)."""
        return X * self._view(self.s, X) if self.diagonal else self._apply(self.Linv, X)

    def inv_lt(self, X: torch.Tensor) -> torch.Tensor:
        """L⁻ᵀ X (acting on the leading axis)."""
        return X * self._view(self.s, X) if self.diagonal else self._apply(self.Linv.transpose(0, 1), X)

    def select(self, idx: torch.Tensor) -> "_Whitening":
        if self.shared:
            return self
        sub = object.__new__(_Whitening)
        sub.diagonal, sub.shared = self.diagonal, self.shared
        sub.s = self.s[..., idx] if self.s is not None else None
        sub.Linv = self.Linv[..., idx] if self.Linv is not None else None
        return sub


class _Problem:
    """A flattened batch of QPs in batch-last layout, whitened and row-normalised.

    Original data (for the certificate):  Q ([n, n] shared or [n, n, b]),
    p [n, b], G [n, m, b] (component-major: ``G[k, i]`` is coordinate k of
    row i), h [m, b].  Solver data: the unconstrained optimum ẑ0 [n, b] and the
    whitened rows scaled to unit norm, Gn [n, m, b], hn [m, b]; ``inv_gn``
    [m, b] holds 1/‖ĝ_i‖ (0 for all-zero rows, which keep hn = h and so are
    inert when h ≥ 0 and infeasible when h < 0).
    """

    def __init__(self, **kw):
        self.__dict__.update(kw)

    @classmethod
    def build(cls, Q, p, G, h, batch, n, m, diagonal):
        b = math.prod(batch)
        dt = Q.dtype
        tiny = torch.finfo(dt).tiny
        shared = math.prod(Q.shape[:-2]) == 1
        Qs = 0.5 * (Q + Q.mT)
        if shared:
            Qw = Qs.reshape(n, n)
        else:
            Qw = Qs.expand(batch + (n, n)).reshape(b, n, n).permute(1, 2, 0)
        W = _Whitening(Qw, diagonal, shared)
        pt = p.expand(batch + (n,)).reshape(b, n).T
        Gt = G.expand(batch + (m, n)).reshape(b, m, n).permute(2, 1, 0).contiguous()
        ht = h.expand(batch + (m,)).reshape(b, m).T.contiguous()
        Gh = W.inv_l(Gt)  # coordinate k of the whitened row ĝ_i = L⁻¹ g_i
        z0 = -W.inv_l(pt)
        g2 = Gh[0] * Gh[0]
        for k in range(1, n):
            g2.addcmul_(Gh[k], Gh[k])
        inv_gn = g2.sqrt() / g2.clamp_min(tiny)  # 1/‖ĝ_i‖, and 0 for all-zero rows
        Gn = Gh * inv_gn
        hn_nz = ht * inv_gn
        hn = torch.addcmul(hn_nz, ht, torch.eq(g2, 0.0, out=torch.empty_like(g2)))
        rn = torch.addcmul(-hn, Gn[0], z0[0])
        for k in range(1, n):
            rn.addcmul_(Gn[k], z0[k])
        hmax = hn_nz.abs().amax(0)
        return cls(b=b, n=n, m=m, dtype=dt, W=W, shared=shared, Q=Qw, p=pt, G=Gt, h=ht,
                   z0=z0, Gn=Gn, hn=hn, rn=rn, inv_gn=inv_gn, hmax=hmax)

    def select(self, idx: torch.Tensor) -> "_Problem":
        """Sub-batch ``idx`` (all batch tensors are indexed on their last axis)."""
        kw = dict(self.__dict__)
        kw["b"] = idx.numel()
        kw["W"] = self.W.select(idx)
        for key in ("p", "G", "h", "z0", "Gn", "hn", "rn", "inv_gn", "hmax"):
            kw[key] = self.__dict__[key][..., idx]
        if not self.shared:
            kw["Q"] = self.Q[..., idx]
        return _Problem(**kw)


# --------------------------------------------------------------------------
# exact solvers (on whitened, unit-norm rows)
# --------------------------------------------------------------------------


class _ActiveSet(NamedTuple):
    """Final active set per element, batch-last.  At most n *slots*."""

    rows: torch.Tensor  # [n, b] long: row index held by each slot (stale if empty)
    occ: torch.Tensor  # [n, b] float 0/1: slot in use
    Np: torch.Tensor  # [n, n, b]: slot rows of N⁺ = (Ĝ_S Ĝ_Sᵀ)⁻¹ Ĝ_S (zero if empty)
    H: torch.Tensor  # [n, n, b]: I − N⁺ᵀ Ĝ_S, projector onto span(Ĝ_S)^⊥
    found: torch.Tensor  # [b] bool: the solver believes the set is optimal

    def merge(self, idx: torch.Tensor, part: "_ActiveSet") -> "_ActiveSet":
        return _ActiveSet(*(x.index_copy(-1, idx, y) for x, y in zip(self, part)))


def _argmax0(x: torch.Tensor, best: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Index (as float) of the last maximum of x [k, b] along axis 0, best = x.amax(0).

    ``torch.max(dim)`` with indices is ~10× slower than ``amax`` on CPU for a
    short leading axis and long batch; an equality mask (float output) times
    the index weights w [k, 1] and a second amax do the same in three cheap ops.
    """
    if x.shape[-1] <= 256:
        return x.max(0).indices.to(x.dtype)
    return (torch.eq(x, best, out=torch.empty_like(x)) * w).amax(0)


class _GIBuffers:
    """Scratch tensors and views for one working-set size of ``_dual_active_set``.

    Outputs of the per-step ops are written into these (``out=`` / in place), and
    the views into the state are made once: a step is bound by per-call
    overhead, not arithmetic, so every allocation and view call saved counts.
    """

    def __init__(self, T, HN, Gn, n, m, bb):
        dt, dev = T.dtype, T.device
        e = lambda *shape: torch.empty(shape, dtype=dt, device=dev)  # noqa: E731
        self.v, self.vm = e(m, bb), e(m, bb)
        self.D = e(2 * n, bb)
        self.u, self.rr = self.D[:n], self.D[n:]
        self.u_r = self.u.view(1, n, bb)
        self.steps, self.smask = e(n + 1, bb), e(n + 1, bb)
        self.steps_part, self.steps_full = self.steps[:n], self.steps[n]
        self.f1, self.f2, self.f3 = e(bb), e(bb), e(bb)
        self.ej, self.brho, self.coef, self.keep, self.rho = (e(n, bb) for _ in range(5))
        self.EK = torch.zeros(2 * n, bb, dtype=dt, device=dev)  # [0; e_k]: upper half stays zero
        self.ek = self.EK[n:]
        self.A = e(2 * n, bb)
        self.A_c = self.A.view(2 * n, 1, bb)
        self.ek_v, self.keep_v = self.ek.view(1, n, bb), self.keep.view(1, n, bb)
        self.brho_c, self.coef_c = self.brho.view(n, 1, bb), self.coef.view(n, 1, bb)
        self.rho_r, self.rhok = self.rho.view(1, n, bb), self.rho.unbind(0)
        self.one_n = torch.ones(n, bb, dtype=dt, device=dev)
        self.vals = e(3, bb)
        self.vals_c = self.vals.view(3, 1, bb)
        self.zk, self.Gk, self.HNk = T[:n].unbind(0), Gn.unbind(0), HN.unbind(1)
        self.H, self.Np = HN[:n], HN[n:]
        self.NPk, self.NPs = self.Np.unbind(1), self.Np.unbind(0)  # columns / slot rows of N⁺
        self.T2, self.lam, self.occ, self.R = T[: 2 * n], T[n : 2 * n], T[3 * n :], T[n:].view(3, n, bb)
        self.Gflat = Gn.view(n, -1)
        self.arb = torch.arange(bb, dtype=dt, device=dev)


def _dual_active_set(P: _Problem, max_iter: int, host_checks: bool) -> _ActiveSet:
    """Batched Goldfarb–Idnani dual active-set method (module docstring, step 2).

    State per element, packed batch-last so that one op updates many fields:
    ``T = [ẑ; λ; row; occ]`` ([4n, b]: point, slot multipliers, slot row
    indices, slot occupancy) and ``HN = [H; N⁺]`` ([2n, n, b]); the row q being
    added with its multiplier λ_q; 0/1 float flags ``fresh`` (the last step
    was a full one, so a new row is picked) and ``done``.  Every element runs the same ops and finished ones
    take a zero step.  Float masks and arithmetic replace bool tensors and
    ``where``, which are several times slower on CPU for these short vectors.

    With ``host_checks`` (CPU, where a host sync is free) the loop stops when
    all elements are done, and it shrinks the batch to the running elements
    whenever half of them have finished (down to 512: below that a step costs
    the same at any size).  On other devices it checks for the early exit
    every 4 steps only.  Elements still running after ``max_iter`` steps come
    back with ``found=False``.
    """
    n, m, b = P.n, P.m, P.b
    dt, dev = P.dtype, P.Gn.device
    tiny, fmax = torch.finfo(dt).tiny, torch.finfo(dt).max
    ftol, dtol2 = _feas_tol(dt), _dep_tol(dt) ** 2
    w_m = torch.arange(m, dtype=dt, device=dev).unsqueeze(1)
    w_n1 = torch.arange(n + 1, dtype=dt, device=dev).unsqueeze(1)
    w_n = w_n1[:n]
    eye = torch.eye(n, dtype=dt, device=dev).unsqueeze(-1)
    Gn, nh = P.Gn, -P.hn
    thr = ftol * (P.z0.abs().amax(0) + P.hmax)  # "violated" threshold on the distance v_i

    # Step 0 in closed form: from S = ∅ add the most violated row q (a full
    # step: ẑ = ẑ0 − v_q ĝ_q/‖ĝ_q‖², λ = v_q/‖ĝ_q‖², N⁺ = ĝ_qᵀ/‖ĝ_q‖², H = I − ĝ_qĝ_qᵀ/‖ĝ_q‖²).
    best = P.rn.amax(0)
    qf = _argmax0(P.rn, best, w_m)
    gq = Gn.view(n, -1).index_select(1, torch.add(torch.arange(b, device=dev), qf.long(), alpha=b))
    den = (gq * gq).sum(0)
    pick = torch.gt(best, thr, out=torch.empty_like(best))
    add = pick * torch.gt(den, dtol2, out=torch.empty_like(den))
    done = 1.0 - add  # (a violated all-zero row is infeasible: left to the certificate)
    alpha = add / den.clamp_min(tiny)
    zer = torch.zeros(n - 1, b, dtype=dt, device=dev)
    T = torch.cat([P.z0 - (best * alpha) * gq, (best * alpha).unsqueeze(0), zer, (qf * add).unsqueeze(0), zer,
                   add.unsqueeze(0), zer])
    HN = torch.cat([eye - (alpha * gq).unsqueeze(1) * gq.unsqueeze(0), (alpha * gq).unsqueeze(0),
                    torch.zeros(n - 1, n, b, dtype=dt, device=dev)])
    # [λ_q; q; 1]: the values a full step writes into the new slot (λ, row, occ)
    V = torch.stack([torch.zeros(b, dtype=dt, device=dev), qf, torch.ones(b, dtype=dt, device=dev)])
    fresh = add  # elements whose last step was a full one pick a new row next

    ids = None  # global indices of the working set (None: all, in order)
    out = None  # full-batch (T, HN, found) once the working set was shrunk
    bufs = None

    def write_back(out, ids):
        st = (T, HN, done)  # elements not done: found=False
        if ids is None:
            return st
        return tuple(o.index_copy_(-1, ids, t) for o, t in zip(out, st))

    for it in range(1, max_iter):
        if host_checks or it % 4 == 0:  # accelerators: one sync per 4 steps, for the early exit only
            nb = done.numel()
            nrun = nb - int(done.sum())
            if nrun == 0:
                break
            if host_checks and 2 * nrun <= nb and nb >= 512:  # below ~512 a step costs the same at any size
                out = write_back(out, ids)
                sel = (done == 0).nonzero().squeeze(-1)
                ids = sel if ids is None else ids.index_select(0, sel)
                T, HN, V, Gn, nh = (x.index_select(-1, sel) for x in (T, HN, V, Gn, nh))
                fresh, done, thr = (x.index_select(0, sel) for x in (fresh, done, thr))
                bufs = None
        if bufs is None:  # scratch buffers and views into the in-place updated state
            bb = done.numel()
            bufs = _GIBuffers(T, HN, Gn, n, m, bb)
        B_ = bufs
        v, D, u, rr, steps = B_.v, B_.D, B_.u, B_.rr, B_.steps
        lam_q, qf = V[0], V[1]
        # 1. slack (signed distance) of every row; elements not mid-step pick the worst
        torch.addcmul(nh, B_.Gk[0], B_.zk[0], out=v)
        for k in range(1, n):
            v.addcmul_(B_.Gk[k], B_.zk[k])
        best = v.amax(0)
        if bb > 256:  # arg-max via an equality mask (see _argmax0)
            am = torch.eq(v, best, out=B_.vm).mul_(w_m).amax(0)
        else:
            am = v.max(0).indices.to(dt)
        newpick = fresh * torch.gt(best, thr, out=B_.f1)
        done.add_(fresh).sub_(newpick)
        qf.addcmul_(newpick, am.sub_(qf))
        idx = torch.add(B_.arb, qf, alpha=bb).long()
        # 2. directions: primal u = H ĝ_q, dual rr = N⁺ ĝ_q (both from HN at once)
        g = B_.Gflat.index_select(1, idx).unbind(0)
        vq = v.take(idx)
        torch.mul(B_.HNk[0], g[0], out=D)
        for k in range(1, n):
            D.addcmul_(B_.HNk[k], g[k])
        den = u.square().sum(0)
        # 3. step length: first multiplier to hit zero (rows 0..n-1) or the full
        #    step (row n; inf when ĝ_q lies in span Ĝ_S); ties prefer the full step
        torch.div(B_.lam.clamp_min(tiny), rr.sub(ftol).clamp_min_(0.0), out=B_.steps_part)
        torch.div(vq.clamp_min_(tiny), torch.gt(den, dtol2, out=B_.f2).mul_(den), out=B_.steps_full)
        t = steps.amin(0)
        jf = torch.eq(steps, t, out=B_.smask).mul_(w_n1).amax(0)
        # a step is taken by running elements with a finite t; the others are done
        # (no step possible: ĝ_q ∈ span Ĝ_S with no multiplier to release, i.e.
        # infeasible, or a degenerate vertex where v_q is rounding noise: the
        # KKT certificate tells the two apart)
        step = torch.lt(t, math.inf, out=B_.f3).mul_(1.0 - done)
        done = 1.0 - step
        ts = t.clamp_max_(fmax).mul_(step)
        B_.T2.addcmul_(ts, D, value=-1.0)  # ẑ −= t u,  λ_S −= t rr
        lam_q.add_(ts)
        add = torch.eq(jf, n, out=B_.f1).mul_(step)
        drop = step.sub_(add)
        free = 1.0 - B_.occ
        ek = torch.eq(free.cumsum(0), 1.0, out=B_.ek).mul_(free)  # first free slot (the lower half of EK)
        ej = torch.eq(w_n, jf, out=B_.ej)  # slot that hits zero (one-hot; none for a full step)
        # 4. rank-one updates: append ĝ_q (H −= uuᵀ/den, N⁺ += (e_k − rr)uᵀ/den) or
        #    remove slot j (ρ = N⁺_j:  H += ρρᵀ/ρ², N⁺_i −= (N⁺_i·ρ/ρ²) ρ)
        alpha = add / den.clamp_min_(tiny)
        rho = torch.mul(B_.NPs[0], ej[0], out=B_.rho)
        for k in range(1, n):
            rho.addcmul_(B_.NPs[k], ej[k])
        beta = drop / rho.square().sum(0).clamp_min_(tiny)
        coef = torch.mul(B_.NPk[0], B_.rhok[0], out=B_.coef)
        for k in range(1, n):
            coef.addcmul_(B_.NPk[k], B_.rhok[k])
        torch.sub(D, B_.EK, out=B_.A).mul_(alpha)  # [u; rr − e_k]·α
        torch.mul(rho, beta, out=B_.brho)
        coef.mul_(beta)
        HN.addcmul_(B_.A_c, B_.u_r, value=-1.0)  # (views: [2n, 1, bb] × [1, n, bb] outer products)
        B_.H.addcmul_(B_.brho_c, B_.rho_r)
        B_.Np.addcmul_(B_.coef_c, B_.rho_r, value=-1.0)
        # 5. slot bookkeeping on [λ; row; occ]: fill slot k on add, clear slot j on drop
        torch.mul(V, add, out=B_.vals)
        B_.R.addcmul_(B_.ek_v, B_.vals_c)
        torch.sub(B_.one_n, ej.mul_(drop), out=B_.keep)
        B_.R.mul_(B_.keep_v)
        lam_q.mul_(drop)
        fresh = add.clone()
    T, HN, found = write_back(out, ids)
    return _ActiveSet(T[2 * n : 3 * n].round().long(), T[3 * n :], HN[n:], HN[:n], found > 0.5)


def _slot_qr(GS: torch.Tensor, rS: torch.Tensor, dep_tol: float):
    """Modified Gram–Schmidt QR of slot rows  Ĝ_S = Rᵀ U  (U: orthonormal rows).

    GS [..., k, n] (empty slots are zero rows), rS [..., k].  Returns U, R
    (upper, R[i, j] = u_i·ĝ_j, R[j, j] := 1 for zero / dependent rows),
    y = R⁻ᵀ r_S, and ``dep`` [...]: a non-zero slot row lies (numerically) in
    the span of the earlier ones.  Zero rows give u = 0 and y = 0, so empty
    slots drop out of every formula.
    """
    k = GS.shape[-2]
    U = torch.zeros_like(GS)
    R = torch.zeros(GS.shape[:-1] + (k,), dtype=GS.dtype, device=GS.device)
    y = torch.zeros_like(rS)
    dep = torch.zeros(GS.shape[:-2], dtype=torch.bool, device=GS.device)
    for j in range(k):
        g = GS[..., j, :]
        w, yj = g, rS[..., j]
        if j:
            c = (U[..., :j, :] * g.unsqueeze(-2)).sum(-1)
            R[..., :j, j] = c
            w = g - (c.unsqueeze(-1) * U[..., :j, :]).sum(-2)
            yj = yj - (c * y[..., :j]).sum(-1)
        g2 = (g * g).sum(-1)
        w2 = (w * w).sum(-1)
        small = w2 <= (dep_tol * dep_tol) * g2
        dep = dep | (small & (g2 > 0))
        rjj = torch.where(small, 1.0, w2.sqrt())
        U[..., j, :] = torch.where(small.unsqueeze(-1), 0.0, w / rjj.unsqueeze(-1))
        R[..., j, j] = rjj
        y[..., j] = torch.where(small, 0.0, yj / rjj)
    return U, R, y, dep


def _back_substitute(R: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """Solve R X = Y, R [..., k, k] upper triangular; Y [..., k] or [..., k, n]."""
    k = R.shape[-1]
    vec = Y.dim() == R.dim() - 1
    X = torch.zeros_like(Y)
    for j in range(k - 1, -1, -1):
        acc = Y[..., j] if vec else Y[..., j, :]
        if j + 1 < k:
            rj = R[..., j, j + 1 :]
            acc = acc - ((rj * X[..., j + 1 :]).sum(-1) if vec else (rj.unsqueeze(-1) * X[..., j + 1 :, :]).sum(-2))
        if vec:
            X[..., j] = acc / R[..., j, j]
        else:
            X[..., j, :] = acc / R[..., j, j].unsqueeze(-1)
    return X


_COMBO_CACHE: dict = {}


def _combos(m: int, n: int, device: torch.device):
    """All subsets of ≤ n of m rows, padded to n slots: (rows [K, n], mask [K, n]).

    Built once per (m, n, device) and cached on the device.
    """
    key = (m, n, str(device))
    hit = _COMBO_CACHE.get(key)
    if hit is None:
        rows, mask = [], []
        for k in range(min(n, m) + 1):
            for c in itertools.combinations(range(m), k):
                rows.append(list(c) + [0] * (n - k))
                mask.append([True] * k + [False] * (n - k))
        hit = (
            torch.tensor(rows, dtype=torch.long, device=device).reshape(-1, n),
            torch.tensor(mask, dtype=torch.bool, device=device).reshape(-1, n),
        )
        _COMBO_CACHE[key] = hit
    return hit


def _n_subsets(m: int, n: int) -> int:
    return sum(math.comb(m, k) for k in range(min(n, m) + 1))


def _best_over_subsets(Gb, rhs, score_fn, dep_tol):
    """Evaluate every subset of ≤ n rows in closed form and keep the best one.

    Gb [b, m, n] rows, rhs [b, m]; for subset S: λ_S = (Ĝ_SĜ_Sᵀ)⁻¹ rhs_S via the
    QR of ``_slot_qr``.  ``score_fn(rows, mask, U, y, lam) -> [b, k]`` (lower is
    better; dependent subsets get inf).  Chunked over subsets to bound memory.
    Returns (score, rows [b, n], mask [b, n], U [b, n, n], R [b, n, n], lam [b, n]).
    """
    b, m, n = Gb.shape
    rows_all, mask_all = _combos(m, n, Gb.device)
    K = rows_all.shape[0]
    chunk = max(1, _ENUM_CHUNK_ELEMS // max(1, b * (n * n + m)))
    best = None
    for c0 in range(0, K, chunk):
        rows, mask = rows_all[c0 : c0 + chunk], mask_all[c0 : c0 + chunk]
        fm = mask.to(Gb.dtype)
        U, R, y, dep = _slot_qr(Gb[:, rows] * fm.unsqueeze(-1), rhs[:, rows] * fm, dep_tol)
        lam = _back_substitute(R, y)
        score = score_fn(rows, mask, U, y, lam).masked_fill(dep, math.inf)
        sc, ci = score.min(-1)
        pick = lambda t: t.gather(1, ci.view((b, 1) + (1,) * (t.dim() - 2)).expand((b, 1) + t.shape[2:])).squeeze(1)  # noqa: E731
        cand = (sc, rows[ci], mask[ci], pick(U), pick(R), pick(lam))
        if best is None:
            best = cand
        else:
            better = sc < best[0]
            best = tuple(torch.where(better.view((b,) + (1,) * (x.dim() - 1)), x, y_) for x, y_ in zip(cand, best))
    return best


_TABLE_CACHE: dict = {}


def _subset_tables(m: int, n: int, device, dtype):
    """Index tables for all subsets of ≤ n rows, padded to n slots (cached).

    rows [K, n] (row of each slot, 0 if empty), mask [K, n] (slot used),
    flat [K, n·n] (index of (rows_i, rows_j) in a flattened [m, m] Gram),
    pair [K, n, n] (1 where both slots are used), fill [K, n, n] (identity on
    empty slots, so that padded Gram blocks stay positive definite).
    """
    key = (m, n, str(device), dtype)
    hit = _TABLE_CACHE.get(key)
    if hit is None:
        rows, mask = _combos(m, n, device)
        maskf = mask.to(dtype)
        pair = maskf.unsqueeze(-1) * maskf.unsqueeze(-2)
        fill = torch.diag_embed(1.0 - maskf)
        flat = (rows.unsqueeze(-1) * m + rows.unsqueeze(-2)).reshape(-1, n * n)
        hit = (rows, maskf, flat, pair, fill)
        _TABLE_CACHE[key] = hit
    return hit


def _chol_unrolled(C, n, tiny):
    """Cholesky of the symmetric blocks C[i][j] (tensors of any common shape), n ≤ 4.

    Returns L as nested lists (L[i][j], j ≤ i) and the smallest pivot
    min_j L[j][j] (for unit rows: the sine between a row and the span of the
    previous ones).  Element-wise ops only, so the batch of blocks can be long.
    """
    L = [[None] * n for _ in range(n)]
    piv = None
    for j in range(n):
        d = C[j][j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        ljj = d.clamp_min(tiny).sqrt()
        piv = ljj if piv is None else torch.minimum(piv, ljj)
        L[j][j] = ljj
        for i in range(j + 1, n):
            a = C[i][j]
            for k in range(j):
                a = a - L[i][k] * L[j][k]
            L[i][j] = a / ljj
    return L, piv


def _chol_solve_unrolled(L, y, n):
    """Solve L Lᵀ x = y for the nested-list factor of :func:`_chol_unrolled`; y: list of n tensors."""
    w = []
    for j in range(n):
        a = y[j]
        for k in range(j):
            a = a - L[j][k] * w[k]
        w.append(a / L[j][j])
    x = [None] * n
    for j in range(n - 1, -1, -1):
        a = w[j]
        for k in range(j + 1, n):
            a = a - L[k][j] * x[k]
        x[j] = a / L[j][j]
    return x


def _enumerate(P: _Problem) -> _ActiveSet:
    """Exhaustive active-set enumeration (module docstring, step 3).

    With unit rows and the Gram matrix C = ĜĜᵀ, subset S has multipliers
    λ_S = C_SS⁻¹ r_S and slacks v = r − C_{:,S} λ_S (r = Ĝẑ0 − h).  All
    subsets of all elements are solved at once (batch-last [K, b] tensors):
    by LAPACK when there are few blocks (fewest calls), otherwise by an
    unrolled Cholesky (LAPACK's per-matrix overhead dominates for thousands of
    3×3 blocks).  A pivot below the dependence threshold marks a subset as
    dependent and skips it.  The subset with the smallest violation
    max(max_i v_i, max_s −λ_s), relative to the problem scale, is taken; it is
    optimal when that violation is ~0.
    """
    n, m, b = P.n, P.m, P.b
    dt, dev = P.dtype, P.Gn.device
    tiny = torch.finfo(dt).tiny
    rows_all, mask_all, flat_all, pair_all, fill_all = _subset_tables(m, n, dev, dt)
    K = rows_all.shape[0]
    Gn = P.Gn
    C = (Gn.unsqueeze(2) * Gn.unsqueeze(1)).sum(0)  # [m, m, b] Gram of the unit rows
    Cf = C.view(m * m, b)
    inv_scale = 1.0 / (P.z0.abs().amax(0) + P.hmax).clamp_min(tiny)
    # A Cholesky pivot of the Gram block is the sine between a row and the span
    # of the previous ones, but forming ĜĜᵀ squares the condition number: an
    # exact duplicate gives a pivot of ~√eps, not 0.  Hence a √eps-level
    # threshold here (sets that are more nearly dependent than that are left to
    # the active-set method, which resolves angles down to eps^(2/3)).
    dtol = 100.0 * math.sqrt(_eps(dt))
    chunk = max(1, _ENUM_CHUNK_ELEMS // max(1, b * (n * n + m)))
    best = None
    for c0 in range(0, K, chunk):
        sl = slice(c0, c0 + chunk)
        rows, maskf, k = rows_all[sl], mask_all[sl], rows_all[sl].shape[0]
        Css = (Cf.index_select(0, flat_all[sl].reshape(-1)).view(k, n, n, b) * pair_all[sl].unsqueeze(-1)
               + fill_all[sl].unsqueeze(-1))
        rS = P.rn.index_select(0, rows.reshape(-1)).view(k, n, b) * maskf.unsqueeze(-1)
        if k * b <= 1024:
            Lm, info = torch.linalg.cholesky_ex(Css.permute(3, 0, 1, 2))  # [b, k, n, n]
            piv = torch.diagonal(Lm, dim1=-2, dim2=-1).amin(-1).masked_fill(info != 0, 0.0).T
            lam = torch.cholesky_solve(rS.permute(2, 0, 1).unsqueeze(-1), Lm).squeeze(-1).permute(1, 2, 0)
        else:
            L, piv = _chol_unrolled([list(r.unbind(1)) for r in Css.unbind(1)], n, tiny)
            lam = torch.stack(_chol_solve_unrolled(L, list(rS.unbind(1)), n), 1)  # [k, n, b]
        # slacks of all rows for every subset: v = r − C_{:,S} λ_S, [k, m, b]
        Crows = C.index_select(0, rows.reshape(-1)).view(k, n, m, b)
        v = P.rn.unsqueeze(0) - (lam.unsqueeze(2) * Crows).sum(1)
        viol = torch.maximum(v.amax(1), (-lam).amax(1)) * inv_scale
        sc, ci = viol.masked_fill(piv <= dtol, math.inf).min(0)
        Cc = Css.gather(0, ci.view(1, 1, 1, b).expand(1, n, n, b)).squeeze(0)  # the winner's C_SS
        cand = (sc, ci + c0, Cc)
        if best is None:
            best = cand
        else:
            better = sc < best[0]
            best = tuple(torch.where(better, x, y) for x, y in zip(cand, best))
    sc, ci, Cc = best
    rows, maskf = rows_all[ci].T, mask_all[ci].T  # [n, b]
    # N⁺ = C_SS⁻¹ Ĝ_S and H = I − Ĝ_Sᵀ N⁺ for the chosen subsets only (empty slots: zero rows)
    GS = (Gn.gather(1, rows.unsqueeze(0).expand(n, n, b)) * maskf.unsqueeze(0)).permute(2, 1, 0)  # [b, slot, coord]
    Lc, _ = torch.linalg.cholesky_ex(Cc.permute(2, 0, 1))
    Np = torch.cholesky_solve(GS, Lc)
    H = torch.eye(n, dtype=dt, device=dev) - GS.mT @ Np
    return _ActiveSet(rows, maskf, Np.permute(1, 2, 0), H.permute(1, 2, 0), sc <= _feas_tol(dt))


def _kkt_solve(W: _Whitening, Np: torch.Tensor, H: torch.Tensor, occ: torch.Tensor, v: torch.Tensor, vl):
    """Solve the active-set KKT system  [[Q, G_Sᵀ], [G_S, 0]] [a; b] = [v; v_λ].

    With v̂ = L⁻¹v:  b = N⁺(v̂ − N⁺ᵀv_λ),  a = L⁻ᵀ(H v̂ + N⁺ᵀ v_λ)  (N⁺, H for the
    original rows of S).  Used for iterative refinement and for the backward
    pass.  v [n, b], vl [n_slots, b] or None; returns a [n, b], b [n_slots, b].
    """
    n = v.shape[0]
    vh = W.inv_l(v)
    ah = H[:, 0] * vh[0]
    for k in range(1, n):
        ah.addcmul_(H[:, k], vh[k])
    w = vh
    if vl is not None:
        ntv = (Np * vl.unsqueeze(1)).sum(0)
        w, ah = vh - ntv, ah + ntv
    bS = Np[:, 0] * w[0]
    for k in range(1, n):
        bS.addcmul_(Np[:, k], w[k])
    return W.inv_lt(ah), bS * occ


def _qmul(P: _Problem, z: torch.Tensor, absolute: bool = False) -> torch.Tensor:
    """Q z (or |Q||z|) for z [n, b]."""
    Q, zz = (P.Q.abs(), z.abs()) if absolute else (P.Q, z)
    if P.shared:
        return Q @ zz
    return sum(Q[:, k] * zz[k] for k in range(P.n))


def _finish(P: _Problem, act: _ActiveSet):
    """Solution on the active set, computed in one shot and refined once.

    ẑ = ẑ0 − N⁺ᵀ r_S and λ_S = N⁺ N⁺ᵀ r_S (whitened, unit rows), mapped back to z
    and the original row scaling; then one step of iterative refinement on
    the KKT system of S in the original coordinates (Qz + p + G_Sᵀλ_S = 0,
    G_S z = h_S), which removes the error that whitening and the rank-one
    updates leave behind (a factor of up to cond(Q)·eps).

    Returns z [n, b], λ_S [n, b] (≥ 0), the original-row N⁺ for the backward
    pass, and the original slot rows G_S [n, n_slots, b].
    """
    n = P.n
    occ = act.occ
    rS = P.rn.gather(0, act.rows) * occ
    y = (act.Np * rS.unsqueeze(1)).sum(0)
    lam_n = act.Np[:, 0] * y[0]
    for k in range(1, n):
        lam_n.addcmul_(act.Np[:, k], y[k])
    inv_s = P.inv_gn.gather(0, act.rows) * occ
    Np = act.Np * inv_s.unsqueeze(1)
    z = P.W.inv_lt(P.z0 - y)
    lam_s = lam_n * inv_s
    GS = P.G.gather(1, act.rows.unsqueeze(0).expand(n, n, -1))  # [k, slot, b]
    # refinement: residuals of the equality-constrained KKT system of S
    r1 = _qmul(P, z) + P.p + (GS * lam_s.unsqueeze(0)).sum(1)
    r2 = ((GS * z.unsqueeze(1)).sum(0) - P.h.gather(0, act.rows)) * occ
    dz, dl = _kkt_solve(P.W, Np, act.H, occ, -r1, -r2)
    return z + dz, (lam_s + dl).clamp_min(0.0), Np, GS


def _residual(P: _Problem, GS: torch.Tensor, rows: torch.Tensor, z: torch.Tensor, lam_s: torch.Tensor) -> torch.Tensor:
    """:func:`kkt_residual` for slot-supported multipliers, batch-last (fast path)."""
    n = P.n
    tiny = torch.finfo(P.dtype).tiny
    az = z.abs()
    Gtl = (GS * lam_s.unsqueeze(0)).sum(1)
    stat = (_qmul(P, z) + P.p + Gtl).abs().amax(0)
    zref = torch.maximum(az.amax(0), P.h.abs().amax(0) / P.G.abs().amax(0).amax(0).clamp_min(tiny))
    qnorm = P.Q.abs().sum(1).amax(0)
    sscale = (_qmul(P, z, True).amax(0) + qnorm * zref + P.p.abs().amax(0)
              + (GS.abs() * lam_s.unsqueeze(0)).sum(1).amax(0))
    slack = torch.addcmul(-P.h, P.G[0], z[0])
    rscale = torch.addcmul(P.h.abs(), P.G[0].abs(), az[0])
    for k in range(1, n):
        slack.addcmul_(P.G[k], z[k])
        rscale.addcmul_(P.G[k].abs(), az[k])
    rscale = rscale.amax(0).clamp_min(tiny)
    prim = slack.clamp_min(0).amax(0) / rscale
    comp = (lam_s * slack.gather(0, rows)).abs().amax(0) / (lam_s.amax(0).clamp_min(tiny) * rscale)
    return torch.maximum(torch.maximum(stat / sscale.clamp_min(tiny), prim), comp)


def _solve_exact(P: _Problem, tol: float, max_iter: Optional[int], out_dtype: torch.dtype):
    """Exact solve with certificate; each exact method is the other's fallback.

    Small batches are enumerated (fewest torch ops), larger ones use the dual
    active-set method.  Elements the first method does not certify are solved
    again by the other one (enumeration only within ``_FALLBACK_BUDGET``), and
    the answer with the smaller certificate is kept.  The certificate is
    computed in P.dtype, on the rounded answer when the output dtype is lower.
    """
    K = _n_subsets(P.m, P.n)
    iters = max_iter or (4 * P.m + 4 * P.n + 8)
    host = P.Gn.device.type == "cpu"
    use_enum = P.b * K <= _ENUM_DIRECT_MAX
    if use_enum:
        act = _enumerate(P)
    else:
        act = _dual_active_set(P, iters, host_checks=host)
    z, lam_s, Np, GS = _finish(P, act)
    res = _residual(P, GS, act.rows, z, lam_s)
    retry = (~((res <= tol) & act.found)).nonzero().squeeze(-1)
    if not use_enum:
        retry = retry[: max(1, _FALLBACK_BUDGET // K)]
    if retry.numel():
        Ps = P.select(retry)
        sub = _dual_active_set(Ps, iters, host_checks=host) if use_enum else _enumerate(Ps)
        z2, lam2, Np2, GS2 = _finish(Ps, sub)
        res2 = _residual(Ps, GS2, sub.rows, z2, lam2)
        better = (~(res2 >= res[retry])).nonzero().squeeze(-1)  # keep the smaller certificate
        if better.numel():
            idx = retry[better]
            act = act.merge(idx, _ActiveSet(*(t[..., better] for t in sub)))
            z = z.index_copy(-1, idx, z2[..., better])
            lam_s = lam_s.index_copy(-1, idx, lam2[..., better])
            Np = Np.index_copy(-1, idx, Np2[..., better])
            res = res.index_copy(-1, idx, res2[..., better])
    if out_dtype != P.dtype:
        rnd = lambda t: t.to(out_dtype).to(P.dtype)  # noqa: E731
        res = _residual(P, P.G.gather(1, act.rows.unsqueeze(0).expand(P.n, P.n, -1)), act.rows, rnd(z), rnd(lam_s))
    return act, z, lam_s, Np, res


# --------------------------------------------------------------------------
# KKT certificate (public)
# --------------------------------------------------------------------------


def kkt_residual(Q, p, G, h, z, lam) -> torch.Tensor:
    r"""Scaled KKT violation of (z, λ) for  min ½zᵀQz + pᵀz  s.t.  Gz ≤ h.

    Returns ``[*B]``, the max of four normwise-relative violations:

    * stationarity     ‖Qz + p + Gᵀλ‖∞ / (‖|Q||z|‖∞ + ‖Q‖∞ ζ + ‖p‖∞ + ‖|G|ᵀ|λ|‖∞),
      ζ = max(‖z‖∞, ‖h‖∞/‖G‖max)
    * primal           max_i (Gz − h)_i⁺ / s,   s = max_i (|G||z| + |h|)_i
    * dual             max_i (−λ_i)⁺ / ‖λ‖∞
    * complementarity  max_i |λ_i (Gz − h)_i| / (‖λ‖∞ · s)

    Inputs broadcast as in :func:`solve_qp`; Q enters through its symmetric
    part.  0 for an exact solution, O(eps) for a correctly rounded one, NaN if
    anything is NaN (so never certified).
    """
    tiny = torch.finfo(z.dtype).tiny
    Qs = 0.5 * (Q + Q.mT)
    aQ = Qs.abs()
    Qz = (Qs @ z.unsqueeze(-1)).squeeze(-1)
    Gtl = (lam.unsqueeze(-2) @ G).squeeze(-2)
    stat = (Qz + p + Gtl).abs().amax(-1)
    # |z| is floored by the scale the constraints set, ‖h‖/‖G‖, so that an
    # optimum at z = 0 (p = 0) does not make the relative measure 0/0
    zref = z.abs().amax(-1)
    if G.shape[-2]:
        zref = torch.maximum(zref, h.abs().amax(-1) / G.abs().amax((-2, -1)).clamp_min(tiny))
    sscale = (
        (aQ @ z.abs().unsqueeze(-1)).squeeze(-1).amax(-1)
        + aQ.sum(-1).amax(-1) * zref
        + p.abs().amax(-1)
        + (lam.abs().unsqueeze(-2) @ G.abs()).squeeze(-2).amax(-1)
    )
    stat = stat / sscale.clamp_min(tiny)
    if G.shape[-2] == 0:
        return stat
    slack = (G @ z.unsqueeze(-1)).squeeze(-1) - h
    rscale = ((G.abs() @ z.abs().unsqueeze(-1)).squeeze(-1) + h.abs()).amax(-1).clamp_min(tiny)
    lscale = lam.abs().amax(-1).clamp_min(tiny)
    prim = slack.clamp_min(0).amax(-1) / rscale
    dual = (-lam).clamp_min(0).amax(-1) / lscale
    comp = (lam * slack).abs().amax(-1) / (lscale * rscale)
    res = torch.maximum(torch.maximum(stat, prim), torch.maximum(dual, comp))
    return torch.where(torch.isnan(stat + prim + dual + comp), math.nan, res)


# --------------------------------------------------------------------------
# exact backend: autograd function
# --------------------------------------------------------------------------


def _reduce(g: torch.Tensor, shape) -> torch.Tensor:
    """Sum a gradient computed on the broadcast batch back to an input's shape."""
    if tuple(g.shape) == tuple(shape):
        return g
    extra = g.dim() - len(shape)
    if extra:
        g = g.sum(tuple(range(extra)))
    dims = tuple(i for i, s in enumerate(shape) if s == 1 and g.shape[i] != 1)
    return g.sum(dims, keepdim=True) if dims else g


class _ExactQPFunction(torch.autograd.Function):
    """Forward: certified exact solve.  Backward: implicit differentiation of the
    KKT system on the final active set (closed form, see module docstring)."""

    @staticmethod
    def forward(ctx, Q, p, G, h, opts):
        batch, n, m = opts["batch"], opts["n"], opts["m"]
        ctx.native = (Q.device.type == "cpu" and Q.dtype == torch.float64 and m <= native.MAX_ROWS
                      and native.available())
        if ctx.native:
            return _native_forward(ctx, Q, p, G, h, opts)
        finite, diagonal = _value_flags(Q, p, G, h)
        if not finite:
            raise ValueError("QP inputs contain NaN or inf (in Q, p, G or h)")
        P = _Problem.build(Q, p, G, h, batch, n, m, diagonal)
        out_dtype = opts["out_dtype"]
        tol = opts["tol"] if opts["tol"] is not None else default_tol(out_dtype, P.dtype)
        act, z, lam_s, Np, res = _solve_exact(P, tol, opts["max_iter"], out_dtype)
        b = P.b
        if any(ctx.needs_input_grad[:4]):
            ctx.W = P.W
            ctx.save_for_backward(act.rows, act.occ, Np, act.H, z, lam_s)
        ctx.meta = (batch, n, m, b, Q.shape, p.shape, G.shape, h.shape)
        lam, active = _on_rows(act, lam_s, m)
        outs = (
            z.T.reshape(batch + (n,)),
            lam.T.reshape(batch + (m,)),
            active.T.reshape(batch + (m,)),
            res.reshape(batch),
            (res <= tol).reshape(batch),
        )
        ctx.mark_non_differentiable(*outs[2:])
        return outs

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gz, glam, *_):
        if ctx.native:
            return _native_backward(ctx, gz, glam)
        rows, occ, Np, H, z, lam_s = ctx.saved_tensors
        W = ctx.W
        batch, n, m, b, Qshape, pshape, Gshape, hshape = ctx.meta
        dt, dev = z.dtype, z.device
        v = gz.reshape(b, n).T if gz is not None else torch.zeros(n, b, dtype=dt, device=dev)
        vl = glam.reshape(b, m).T.gather(0, rows) * occ if glam is not None else None
        a, bS = _kkt_solve(W, Np, H, occ, v, vl)  # [a; b] = K⁻¹ [v; v_λ]
        need = ctx.needs_input_grad
        gQ = gp = gG = gh = None
        if need[0]:
            if W.shared:  # sum of the outer products over the batch: one GEMM
                az = a @ z.T
                gQ = (-0.5 * (az + az.T)).reshape(Qshape)
            else:
                outer = (a.unsqueeze(1) * z.unsqueeze(0)).permute(2, 0, 1)
                gQ = _reduce((-0.5 * (outer + outer.mT)).reshape(batch + (n, n)), Qshape)
        if need[1]:
            gp = _reduce((-a).T.reshape(batch + (n,)), pshape)
        if need[2]:
            contrib = -(lam_s.unsqueeze(1) * a.unsqueeze(0) + bS.unsqueeze(1) * z.unsqueeze(0))  # [slot, k, b]
            gGt = torch.zeros(m, n, b, dtype=dt, device=dev).scatter_add_(0, rows.unsqueeze(1).expand(n, n, b), contrib)
            gG = _reduce(gGt.permute(2, 0, 1).reshape(batch + (m, n)), Gshape)
        if need[3]:
            ght = torch.zeros(m, b, dtype=dt, device=dev).scatter_add_(0, rows, bS)
            gh = _reduce(ght.T.reshape(batch + (m,)), hshape)
        return gQ, gp, gG, gh, None


def _on_rows(act: _ActiveSet, lam_s: torch.Tensor, m: int):
    """Dense multipliers λ [m, b] and active flags [m, b] from the slots of ``act`` (batch-last)."""
    zeros = lam_s.new_zeros(m, lam_s.shape[-1])
    return zeros.scatter_add(0, act.rows, lam_s), zeros.scatter_add(0, act.rows, act.occ) > 0


def _native_forward(ctx, Q, p, G, h, opts):
    """The exact solve through the compiled kernel (:mod:`safe_torchrl.safety.native`).

    Same method and certificate as :func:`_solve_exact`; elements the kernel does not certify
    are solved again by the torch implementation (dual active set, then enumeration) and the
    smaller certificate is kept, so the two paths give the same guarantees.
    """
    batch, n, m, out_dtype = opts["batch"], opts["n"], opts["m"], opts["out_dtype"]
    b = math.prod(batch)
    tol = opts["tol"] if opts["tol"] is not None else default_tol(out_dtype, Q.dtype)
    iters = opts["max_iter"] or (4 * m + 4 * n + 8)
    shared = math.prod(Q.shape[:-2]) == 1
    Qc = Q.reshape(n, n) if shared else Q.expand(batch + (n, n)).reshape(b, n, n)
    pc = p.expand(batch + (n,)).reshape(b, n)
    Gc = G.expand(batch + (m, n)).reshape(b, m, n)
    hc = h.expand(batch + (m,)).reshape(b, m)
    z, lam, rows, lam_s, res, found, active = native.forward(Qc, shared, pc, Gc, hc, iters,
                                                            out_dtype != torch.float64)
    retry = (~((res <= tol) & found)).nonzero().squeeze(-1)
    if retry.numel():
        Qr, pr, Gr, hr = (Qc if shared else Qc[retry]), pc[retry], Gc[retry], hc[retry]
        _, diagonal = _value_flags(Qr, pr, Gr, hr)
        P = _Problem.build(Qr, pr, Gr, hr, (retry.numel(),), n, m, diagonal)
        act, z2, lam2, _, res2 = _solve_exact(P, tol, opts["max_iter"], out_dtype)
        better = (~(res2 >= res[retry])).nonzero().squeeze(-1)  # keep the smaller certificate
        if better.numel():
            idx = retry[better]
            lam2_dense, active2 = _on_rows(act, lam2, m)
            z = z.index_copy(0, idx, z2.T[better])
            rows = rows.index_copy(0, idx, torch.where(act.occ > 0, act.rows, -1).T[better])
            lam_s = lam_s.index_copy(0, idx, lam2.T[better])
            lam = lam.index_copy(0, idx, lam2_dense.T[better])
            active = active.index_copy(0, idx, active2.T[better])
            res = res.index_copy(0, idx, res2[better])
    if any(ctx.needs_input_grad[:4]):
        ctx.save_for_backward(Qc, Gc, rows, z, lam_s)
        ctx.shared = shared
        ctx.set_materialize_grads(False)  # an unused output (often lam) sends None, not zeros
    ctx.meta = (batch, n, m, b, Q.shape, p.shape, G.shape, h.shape)
    outs = (z.reshape(batch + (n,)), lam.reshape(batch + (m,)), active.reshape(batch + (m,)),
            res.reshape(batch), (res <= tol).reshape(batch))
    ctx.mark_non_differentiable(*outs[2:])
    return outs


def _native_backward(ctx, gz, glam):
    Qc, Gc, rows, z, lam_s = ctx.saved_tensors
    batch, n, m, b, Qshape, pshape, Gshape, hshape = ctx.meta
    gz = None if gz is None else gz.reshape(b, n)
    glam = None if glam is None else glam.reshape(b, m)
    need = ctx.needs_input_grad[:4]
    gQ, gp, gG, gh = native.backward(Qc, ctx.shared, Gc, rows, z, lam_s, gz, glam, need)
    out = []
    for g, tail, shape in ((gQ, (n, n), Qshape), (gp, (n,), pshape), (gG, (m, n), Gshape), (gh, (m,), hshape)):
        out.append(None if g is None else _reduce(g.reshape(batch + tail), shape))
    return (*out, None)


# --------------------------------------------------------------------------
# qpth backend
# --------------------------------------------------------------------------


def _recover_multipliers(P: _Problem, z: torch.Tensor, act_tol: float):
    """Multipliers for a given (approximate) solution z [n, b], by NNLS over near-active rows.

    Whitened stationarity reads  ẑ − ẑ0 + Ĝ_Sᵀ λ_S = 0.  Over every subset S of
    ≤ n near-active rows (slack ≥ −act_tol·scale) the least-squares multiplier
    λ_S = (Ĝ_SĜ_Sᵀ)⁻¹ Ĝ_S (ẑ0 − ẑ) is computed in closed form, and the subset
    with λ_S ≥ 0 and the smallest stationarity residual wins (Carathéodory: if
    a non-negative multiplier exists, one on independent rows does too).
    Returns dense λ [b, m] (original scaling) and the support [b, m].
    """
    n, m, b = P.n, P.m, P.b
    tiny = torch.finfo(P.dtype).tiny
    Qz = P.Q @ z if P.shared else sum(P.Q[:, k] * z[k] for k in range(n))
    zh = P.z0 + P.W.inv_l(Qz + P.p)  # Lᵀz = L⁻¹(Qz + p) − L⁻¹p
    d = (P.z0 - zh).T  # [b, n]
    Gb = P.Gn.permute(2, 1, 0)
    slack = (Gb @ zh.T.unsqueeze(-1)).squeeze(-1) - P.hn.T
    zsc = torch.maximum(zh.abs().amax(0), P.z0.abs().amax(0)).unsqueeze(-1)
    near = slack >= -act_tol * (zsc + P.hn.T.abs())
    nz = P.inv_gn.T > 0

    def score(rows, mask, U, y, lam):
        resid = (d.unsqueeze(1) - (U * y.unsqueeze(-1)).sum(-2)).abs().amax(-1)
        neg = (-lam).clamp_min(0).amax(-1)
        usable = ((near & nz)[:, rows] | ~mask).all(-1)
        return torch.where(usable, resid + neg, math.inf)

    rhs = (Gb @ d.unsqueeze(-1)).squeeze(-1)
    _, rows, mask, _, _, lam = _best_over_subsets(Gb, rhs, score, _dep_tol(P.dtype))
    lam_n = lam.clamp_min(0) * mask
    inv = P.inv_gn.T.gather(1, rows)
    lam_d = torch.zeros(b, m, dtype=P.dtype, device=Gb.device).scatter_add_(1, rows, lam_n * inv)
    active = torch.zeros(b, m, dtype=torch.bool, device=Gb.device).scatter_(1, rows, mask & (lam_n > tiny))
    return lam_d, active


def _solve_qpth(Q, p, G, h, batch, n, m, tol):
    """qpth's answer (differentiable through qpth), its multipliers and its certificate."""
    from qpth.qp import QPFunction

    b = math.prod(batch)
    finite, diagonal = _value_flags(Q, p, G, h)
    if not finite:
        raise ValueError("QP inputs contain NaN or inf (in Q, p, G or h)")
    f64 = torch.float64
    Qs = 0.5 * (Q + Q.mT)
    flat = lambda t, tail: t.expand(batch + tail).reshape((b,) + tail).to(f64)  # noqa: E731
    Qf, pf, Gf, hf = flat(Qs, (n, n)), flat(p, (n,)), flat(G, (m, n)), flat(h, (m,))
    e = torch.empty(0, dtype=f64, device=Q.device)
    # fully expanded inputs: qpth *averages* gradients of broadcast arguments
    z = QPFunction(verbose=-1)(Qf, pf, Gf, hf, e, e)
    with torch.no_grad():
        Qd, pd, Gd, hd = (t.detach() for t in (Qf, pf, Gf, hf))
        bad = ~torch.isfinite(z).all(-1)
        zd = torch.where(bad.unsqueeze(-1), 0.0, z.detach())
        Qp = Qs.detach().reshape(n, n).to(f64) if math.prod(Q.shape[:-2]) == 1 else Qd
        P = _Problem.build(Qp, pd, Gd, hd, (b,), n, m, diagonal)
        lam, active = _recover_multipliers(P, zd.T, 1e-6)
        res = torch.where(bad, math.inf, kkt_residual(Qd, pd, Gd, hd, zd, lam))
    return z, lam, active, res, res <= tol


# --------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------


def solve_qp_full(
    Q: torch.Tensor,
    p: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    backend: str = "exact",
    repair: bool = False,
    *,
    tol: Optional[float] = None,
    max_iter: Optional[int] = None,
    warn: bool = False,
) -> QPSolution:
    r"""Solve  min ½zᵀQz + pᵀz  s.t.  Gz ≤ h  for a batch and certify the answer.

    Args:
        Q: ``[*B, n, n]`` symmetric positive definite (only its symmetric part
            is used).  p: ``[*B, n]``.  G: ``[*B, m, n]``.  h: ``[*B, m]``.
            Batch dimensions broadcast (e.g. one ``[n, n]`` Q for all).
        backend: ``"exact"`` (n ≤ 4; certified active-set solver) or
            ``"qpth"`` (qpth's interior-point solver, then KKT-checked).
        repair: qpth backend only: replace answers that fail the KKT check by
            the exact solver's (needs n ≤ 4).  The exact backend needs no
            repair: its two methods are each other's fallback.
        tol: certificate threshold on :func:`kkt_residual` (default
            :func:`default_tol`: 1e-9 for float64 outputs, 1.2e-5 for float32;
            1e-6 for qpth).
        max_iter: cap on active-set steps (default 4m + 4n + 8).
        warn: warn (``RuntimeWarning``, with the count) about uncertified answers.

    Returns:
        :class:`QPSolution` ``(z, lam, active, kkt_residual, ok)``.
    """
    batch, n, m, dtype = _check_shapes(Q, p, G, h)
    if backend not in ("exact", "qpth"):
        raise ValueError(f"unknown backend {backend!r}; expected 'exact' or 'qpth'")
    if backend == "exact" and n > MAX_EXACT_N:
        raise ValueError(f"exact backend supports n ≤ {MAX_EXACT_N}; use backend='qpth' (got n={n})")
    if backend == "qpth" and repair and n > MAX_EXACT_N:
        raise ValueError(f"repair=True uses the exact backend, which supports n ≤ {MAX_EXACT_N} (got n={n})")
    Q, p, G, h = (t if t.dtype == dtype else t.to(dtype) for t in (Q, p, G, h))
    m0 = m
    if m == 0:  # one inert row keeps every code path free of empty reductions
        G = torch.cat([G, G.new_zeros(G.shape[:-2] + (1, n))], -2)
        h = torch.cat([h, h.new_ones(h.shape[:-1] + (1,))], -1)
        m = 1
    b = math.prod(batch)
    if b == 0:
        sol = QPSolution(Q.new_zeros(batch + (n,)), Q.new_zeros(batch + (m,)),
                         torch.zeros(batch + (m,), dtype=torch.bool, device=Q.device),
                         Q.new_zeros(batch), torch.ones(batch, dtype=torch.bool, device=Q.device))
    elif backend == "exact":
        cdt = _compute_dtype(dtype, Q.device)
        opts = dict(batch=batch, n=n, m=m, tol=tol, max_iter=max_iter, out_dtype=dtype)
        z, lam, active, res, ok = _ExactQPFunction.apply(*(t.to(cdt) for t in (Q, p, G, h)), opts)
        sol = QPSolution(z.to(dtype), lam.to(dtype), active, res.to(dtype), ok)
    else:
        z, lam, active, res, ok = _solve_qpth(Q, p, G, h, batch, n, m, _QPTH_TOL if tol is None else tol)
        z, lam, res = z.to(dtype), lam.to(dtype), res.to(dtype)
        if repair:
            bad = (~ok).nonzero().squeeze(-1)
            if bad.numel():
                pick = lambda t, tail: t.expand(batch + tail).reshape((b,) + tail)[bad]  # noqa: E731
                ex = solve_qp_full(pick(Q, (n, n)), pick(p, (n,)), pick(G, (m, n)), pick(h, (m,)), "exact")
                z = z.index_copy(0, bad, ex.z)
                lam = lam.index_copy(0, bad, ex.lam.detach())
                active = active.index_copy(0, bad, ex.active)
                res = res.index_copy(0, bad, ex.kkt_residual)
                ok = ok.index_copy(0, bad, ex.ok)
        sol = QPSolution(z.reshape(batch + (n,)), lam.reshape(batch + (m,)), active.reshape(batch + (m,)),
                         res.reshape(batch), ok.reshape(batch))
    if m0 == 0:
        sol = sol._replace(lam=sol.lam[..., :0], active=sol.active[..., :0])
    if warn:
        nbad = int((~sol.ok).sum())
        if nbad:
            warnings.warn(
                f"solve_qp (backend={backend!r}): {nbad} of {sol.ok.numel()} QPs failed the KKT check "
                "(infeasible or numerically degenerate); see solve_qp_full(...).ok",
                RuntimeWarning,
                stacklevel=3,
            )
    return sol


def solve_qp(
    Q: torch.Tensor,
    p: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    backend: str = "exact",
    repair: bool = False,
    *,
    tol: Optional[float] = None,
    max_iter: Optional[int] = None,
) -> torch.Tensor:
    """Batched QP minimiser ``z [*B, n]``, differentiable in Q, p, G, h.

    Same arguments as :func:`solve_qp_full`; warns (``RuntimeWarning``, with
    the count) when some answers fail the KKT certificate.
    """
    return solve_qp_full(Q, p, G, h, backend, repair, tol=tol, max_iter=max_iter, warn=True).z
