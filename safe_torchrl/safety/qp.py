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
2. **Dual active set (Goldfarb–Idnani).**  Start at the unconstrained optimum
   ẑ₀ with an empty active set S.  Repeatedly add the most violated row q
   (violation measured as distance ``(ĝ_qᵀẑ − h_q)/‖ĝ_q‖``).  The step moves ẑ
   along −H ĝ_q (H = projector onto the orthogonal complement of span Ĝ_S)
   while the multipliers of S move along −N⁺ ĝ_q (N⁺ = pseudo-inverse of Ĝ_S,
   one row per active slot).  A *full* step makes q tight and adds it; a
   *partial* step stops when an active multiplier reaches zero and drops that
   row.  The dual objective increases monotonically and S stays linearly
   independent (|S| ≤ n), so the method terminates after a few steps.  N⁺ and
   H are kept up to date with rank-one formulas on [B, n, n] tensors, so one
   step costs a few dozen element-wise torch ops over the whole batch.
3. **Enumeration** (small batches, and the fallback for any element the
   active-set loop did not certify).  Every subset S of ≤ n rows (the index
   table is built once per (m, n, device) and cached) is solved in closed
   form by a modified Gram–Schmidt QR of Ĝ_S:  λ_S = (Ĝ_SĜ_Sᵀ)⁻¹ r_S with
   r = Ĝ ẑ₀ − h.  Subsets with (nearly) linearly dependent rows are skipped —
   by Carathéodory an optimal multiplier supported on linearly independent
   rows always exists, so repeated / dependent / all-zero rows never hide
   the optimum.  The subset with the smallest scaled violation of primal and
   dual feasibility is taken; it is the optimum when that violation is ~0.
4. **Finish.**  From the final active set, z and λ are recomputed in one shot
   (ẑ = ẑ₀ − N⁺ᵀ r_S, λ_S = N⁺ N⁺ᵀ r_S) — not accumulated along the path — and
   certified with :func:`kkt_residual`.  ``ok`` is the certificate:
   ``kkt_residual <= tol``.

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
axis of length 3.  The loop syncs with the host only on CPU (where a sync is
free) to stop early and to compact the batch to the still-running elements.

Tolerances are relative: primal rows are scaled by ``|ĝ_i|·|ẑ| + |h_i|``,
multipliers by the size of ẑ, and all thresholds are multiples of the dtype's
machine epsilon, so the same code works in float32 and float64.
"""

from __future__ import annotations

import itertools
import math
import warnings
from typing import NamedTuple, Optional

import torch

__all__ = ["QPSolution", "solve_qp", "solve_qp_full", "kkt_residual", "MAX_EXACT_N"]

#: Largest number of variables the exact backend accepts.
MAX_EXACT_N = 4

#: Batches with ``batch * n_subsets`` at most this use enumeration directly
#: (fewer torch ops than the iterative method, so lower latency at tiny B).
_ENUM_DIRECT_MAX = 2048

#: Upper bound on elements per enumeration chunk (bounds memory for large m).
_ENUM_CHUNK_ELEMS = 1 << 21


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
    fraction of its norm (sine of the angle to their span) counts as linearly
    dependent."""
    return math.sqrt(_eps(dtype))


def default_tol(dtype: torch.dtype) -> float:
    """Default certificate threshold on :func:`kkt_residual`."""
    return 1e-9 if dtype == torch.float64 else 2e-4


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
        Gh = W.inv_l(Gt)  # rows of G L⁻ᵀ: coordinate k of ĝ_i is (L⁻¹ g_i)_k
        z0 = -W.inv_l(pt)
        gn = sum(Gh[k] * Gh[k] for k in range(n)).sqrt()
        nz = gn > 0
        inv_gn = nz / gn.clamp_min(tiny)
        Gn = Gh * inv_gn
        hn = ht * inv_gn + ht * ~nz
        rn = torch.addcmul(-hn, Gn[0], z0[0])
        for k in range(1, n):
            rn.addcmul_(Gn[k], z0[k])
        hmax = (hn.abs() * nz).amax(0)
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


def _dual_active_set(P: _Problem, max_iter: int, host_checks: bool) -> _ActiveSet:
    """Batched Goldfarb–Idnani dual active-set method (module docstring, step 2).

    State per element, packed batch-last so that one op updates many fields:
    ``T = [ẑ; λ; row; occ]`` ([4n, b]: point, slot multipliers, slot row
    indices, slot occupancy) and ``HN = [H; N⁺]`` ([2n, n, b]); plus the row q
    being added and its multiplier λ_q.  Every element runs the same ops;
    finished ones take a zero step.  With ``host_checks`` (CPU, where a host
    sync is free) the loop stops once all are done and shrinks the batch to
    the running elements whenever half of them have finished.
    """
    n, m, b = P.n, P.m, P.b
    dt, dev = P.dtype, P.Gn.device
    tiny = torch.finfo(dt).tiny
    ftol, dtol2 = _feas_tol(dt), _dep_tol(dt) ** 2
    ar_n = torch.arange(n, device=dev).unsqueeze(1)
    eye = torch.eye(n, dtype=dt, device=dev).unsqueeze(-1)
    Gn, nh = P.Gn, -P.hn
    thr = ftol * (P.z0.abs().amax(0) + P.hmax)  # "violated" threshold on the distance v_i

    # step 0 in closed form: from S = ∅ add the most violated row (full step;
    # no multiplier can hit zero yet).  N⁺ = ĝ_qᵀ/‖ĝ_q‖², H = I − ĝ_qĝ_qᵀ/‖ĝ_q‖².
    best, q = P.rn.max(0)
    gq = Gn.gather(1, q.view(1, 1, b).expand(n, 1, b)).squeeze(1)
    den = (gq * gq).sum(0)
    pick = best > thr
    add = pick & (den > dtol2)
    fail = pick & ~add  # a violated all-zero row: infeasible
    done = ~add
    alpha = add / den.clamp_min(tiny)
    T = torch.zeros(4 * n, b, dtype=dt, device=dev)
    T[:n] = P.z0 - (best * alpha) * gq
    T[n] = best * alpha
    T[2 * n] = q * add
    T[3 * n] = add
    HN = torch.zeros(2 * n, n, b, dtype=dt, device=dev)
    HN[:n] = eye - (alpha * gq).unsqueeze(1) * gq.unsqueeze(0)
    HN[n] = alpha * gq
    q = torch.zeros(b, dtype=torch.long, device=dev)
    lam_q = torch.zeros(b, dtype=dt, device=dev)
    inprog = torch.zeros(b, dtype=torch.bool, device=dev)
    ones = torch.ones(b, dtype=dt, device=dev)

    ids = None  # global indices of the working set (None: all, in order)
    out = None  # full-batch (T, HN, found) once the working set was shrunk

    def write_back(out, ids):
        st = (T, HN, done & ~fail)
        if ids is None:
            return st
        return tuple(o.index_copy_(-1, ids, t) for o, t in zip(out, st))

    for _ in range(1, max_iter):
        if host_checks:
            nrun = int((~done).sum())
            if nrun == 0:
                break
            if 2 * nrun <= done.numel() and done.numel() >= 64:
                out = write_back(out, ids)
                sel = (~done).nonzero().squeeze(-1)
                ids = sel if ids is None else ids[sel]
                T, HN, q, lam_q, inprog = T[:, sel], HN[..., sel], q[sel], lam_q[sel], inprog[sel]
                done, fail, thr, Gn, nh, ones = done[sel], fail[sel], thr[sel], Gn[..., sel], nh[:, sel], ones[sel]
        bb = done.numel()
        z, lam, occ, Np = T[:n], T[n : 2 * n], T[3 * n :], HN[n:]
        # 1. slack (distance) of every row; elements not mid-step pick the worst
        v = (Gn * z.unsqueeze(1)).sum(0) + nh
        best, qn = v.max(0)
        fresh = ~(inprog | done)
        newpick = fresh & (best > thr)
        done = done | (fresh ^ newpick)
        q = torch.where(newpick, qn, q)
        running = ~done
        # 2. directions: primal u = H ĝ_q, dual rr = N⁺ ĝ_q (both from HN at once)
        gq = Gn.gather(1, q.view(1, 1, bb).expand(n, 1, bb)).squeeze(1)
        vq = v.gather(0, q.view(1, bb)).squeeze(0)
        D = (HN * gq.unsqueeze(0)).sum(1)
        u, rr = D[:n], D[n:]
        den = (u * u).sum(0)
        t1 = torch.where(den > dtol2, vq / den, math.inf)  # full step; inf: ĝ_q ∈ span(Ĝ_S)
        t2, j = torch.where(rr > ftol, lam / rr, math.inf).min(0)  # first multiplier to hit 0
        full = t1 <= t2
        t = torch.minimum(t1, t2)
        fin = torch.isfinite(t)
        step = running & fin
        stuck = running & ~fin  # no step possible: infeasible
        fail = fail | stuck
        done = done | stuck
        ts = torch.where(step, t, 0.0)
        # 3. take the step:  ẑ −= t u,  λ_S −= t rr,  λ_q += t
        T[: 2 * n].addcmul_(ts, D, value=-1.0)
        lam_q = lam_q + ts
        add = step & full
        drop = step & ~full
        addf, dropf = add.to(dt), drop.to(dt)
        free = 1.0 - occ
        ek = free * (free.cumsum(0) == 1)  # first free slot
        # 4. rank-one updates: append ĝ_q (H −= uuᵀ/den, N⁺ += (e_k − rr)uᵀ/den) or
        #    remove slot j (ρ = N⁺_j:  H += ρρᵀ/ρ², N⁺_i −= (N⁺_i·ρ/ρ²) ρ)
        alpha = addf / den.clamp_min(tiny)
        rho = Np.gather(0, j.view(1, 1, bb).expand(1, n, bb)).squeeze(0)
        beta = dropf / (rho * rho).sum(0).clamp_min(tiny)
        coef = (Np * rho.unsqueeze(0)).sum(1)
        HN.addcmul_((torch.cat([u, rr - ek]) * -alpha).unsqueeze(1), u.unsqueeze(0))
        HN.addcmul_((torch.cat([rho, -coef]) * beta).unsqueeze(1), rho.unsqueeze(0))
        # 5. slot bookkeeping on [λ; row; occ]: fill slot k on add, clear slot j on drop
        R = T[n:].view(3, n, bb)
        R.addcmul_(ek.unsqueeze(0), (torch.stack([lam_q, q.to(dt), ones]) * addf).unsqueeze(1))
        R.mul_((1.0 - (ar_n == j) * dropf).unsqueeze(0))
        lam_q = lam_q * dropf
        inprog = drop
    T, HN, found = write_back(out, ids)
    return _ActiveSet(T[2 * n : 3 * n].round().long(), T[3 * n :], HN[n:], HN[:n], found)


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


def _enumerate(P: _Problem) -> _ActiveSet:
    """Exhaustive active-set enumeration (module docstring, step 3)."""
    n, b = P.n, P.b
    tiny = torch.finfo(P.dtype).tiny
    Gb = P.Gn.permute(2, 1, 0)  # [b, m, n]
    hb, z0b = P.hn.T, P.z0.T
    hab = hb.abs().unsqueeze(1)
    z0s = z0b.abs().amax(-1, keepdim=True)
    nzb = (P.inv_gn.T > 0).to(P.dtype)

    def score(rows, mask, U, y, lam):
        zS = z0b.unsqueeze(1) - (U * y.unsqueeze(-1)).sum(-2)  # ẑ0 − Uᵀy, [b, k, n]
        zsc = torch.maximum(z0s, zS.abs().amax(-1)).clamp_min(tiny)  # [b, k]
        v = zS @ Gb.mT - hb.unsqueeze(1)  # slack of every row, [b, k, m]
        pv = (v / (nzb.unsqueeze(1) * zsc.unsqueeze(-1) + hab).clamp_min(tiny)).amax(-1)
        dv = (-lam / zsc.unsqueeze(-1)).amax(-1)
        return torch.maximum(pv, dv)

    sc, rows, mask, U, R, _ = _best_over_subsets(Gb, P.rn.T, score, _dep_tol(P.dtype))
    Np = _back_substitute(R, U)  # R N⁺ = U  ->  N⁺ = R⁻¹ U
    H = torch.eye(n, dtype=P.dtype, device=Gb.device) - U.mT @ U
    return _ActiveSet(rows.T, mask.T.to(P.dtype), Np.permute(1, 2, 0), H.permute(1, 2, 0), sc <= _feas_tol(P.dtype))


def _finish(P: _Problem, act: _ActiveSet):
    """Solution on the active set in one shot: ẑ = ẑ0 − N⁺ᵀ r_S, λ_S = N⁺ N⁺ᵀ r_S.

    Returns z [n, b] and λ_S [n, b] in the original scaling, plus the original-
    row pseudo-inverse N⁺ (rows divided by ‖ĝ_i‖) used by the backward pass.
    """
    n = P.n
    rS = P.rn.gather(0, act.rows) * act.occ
    y = (act.Np * rS.unsqueeze(1)).sum(0)
    zh = P.z0 - y
    lam_n = sum(act.Np[:, k] * y[k] for k in range(n))
    inv_s = P.inv_gn.gather(0, act.rows) * act.occ
    lam_s = (lam_n * inv_s).clamp_min(0.0)
    return P.W.inv_lt(zh), lam_s, act.Np * inv_s.unsqueeze(1)


def _residual(P: _Problem, rows: torch.Tensor, z: torch.Tensor, lam_s: torch.Tensor) -> torch.Tensor:
    """:func:`kkt_residual` for slot-supported multipliers, batch-last (fast path)."""
    n = P.n
    tiny = torch.finfo(P.dtype).tiny
    az = z.abs()
    if P.shared:
        Qz, aQz = P.Q @ z, P.Q.abs() @ az
    else:
        Qz = sum(P.Q[:, k] * z[k] for k in range(n))
        aQz = sum(P.Q[:, k].abs() * az[k] for k in range(n))
    GS = P.G.gather(1, rows.unsqueeze(0).expand(n, n, -1))  # [k, slot, b]
    Gtl = (GS * lam_s.unsqueeze(0)).sum(1)
    aGtl = (GS.abs() * lam_s.unsqueeze(0)).sum(1)
    stat = (Qz + P.p + Gtl).abs().amax(0)
    sscale = aQz.amax(0) + P.p.abs().amax(0) + aGtl.amax(0)
    slack = torch.addcmul(-P.h, P.G[0], z[0])
    rscale = torch.addcmul(P.h.abs(), P.G[0].abs(), az[0])
    for k in range(1, n):
        slack.addcmul_(P.G[k], z[k])
        rscale.addcmul_(P.G[k].abs(), az[k])
    rscale = rscale.amax(0).clamp_min(tiny)
    prim = slack.clamp_min(0).amax(0) / rscale
    comp = (lam_s * slack.gather(0, rows)).abs().amax(0) / (lam_s.amax(0).clamp_min(tiny) * rscale)
    return torch.maximum(torch.maximum(stat / sscale.clamp_min(tiny), prim), comp)


def _solve_exact(P: _Problem, tol: float, max_iter: Optional[int]):
    """Active-set solve + certificate + enumeration fallback for uncertified elements."""
    use_enum = P.b * _n_subsets(P.m, P.n) <= _ENUM_DIRECT_MAX
    if use_enum:
        act = _enumerate(P)
    else:
        iters = max_iter or (4 * P.m + 4 * P.n + 8)
        act = _dual_active_set(P, iters, host_checks=P.Gn.device.type == "cpu")
    z, lam_s, Np = _finish(P, act)
    res = _residual(P, act.rows, z, lam_s)
    if not use_enum:
        retry = (~((res <= tol) & act.found)).nonzero().squeeze(-1)
        if retry.numel():
            Ps = P.select(retry)
            sub = _enumerate(Ps)
            z2, lam2, Np2 = _finish(Ps, sub)
            res2 = _residual(Ps, sub.rows, z2, lam2)
            better = (~(res2 >= res[retry])).nonzero().squeeze(-1)  # keep the smaller certificate
            if better.numel():
                idx = retry[better]
                sub = _ActiveSet(*(t[..., better] for t in sub))
                act = act.merge(idx, sub)
                z = z.index_copy(-1, idx, z2[..., better])
                lam_s = lam_s.index_copy(-1, idx, lam2[..., better])
                Np = Np.index_copy(-1, idx, Np2[..., better])
                res = res.index_copy(-1, idx, res2[..., better])
    return act, z, lam_s, Np, res


# --------------------------------------------------------------------------
# KKT certificate (public)
# --------------------------------------------------------------------------


def kkt_residual(Q, p, G, h, z, lam) -> torch.Tensor:
    r"""Scaled KKT violation of (z, λ) for  min ½zᵀQz + pᵀz  s.t.  Gz ≤ h.

    Returns ``[*B]``, the max of four normwise-relative violations:

    * stationarity     ‖Qz + p + Gᵀλ‖∞ / (‖|Q||z|‖∞ + ‖p‖∞ + ‖|G|ᵀ|λ|‖∞)
    * primal           max_i (Gz − h)_i⁺ / s,   s = max_i (|G||z| + |h|)_i
    * dual             max_i (−λ_i)⁺ / ‖λ‖∞
    * complementarity  max_i |λ_i (Gz − h)_i| / (‖λ‖∞ · s)

    Inputs broadcast as in :func:`solve_qp`; Q enters through its symmetric
    part.  0 for an exact solution, O(eps) for a correctly rounded one, NaN if
    anything is NaN (so never certified).
    """
    tiny = torch.finfo(z.dtype).tiny
    Qs = 0.5 * (Q + Q.mT)
    Qz = (Qs @ z.unsqueeze(-1)).squeeze(-1)
    Gtl = (lam.unsqueeze(-2) @ G).squeeze(-2)
    stat = (Qz + p + Gtl).abs().amax(-1)
    sscale = (
        (Qs.abs() @ z.abs().unsqueeze(-1)).squeeze(-1).amax(-1)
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
        finite, diagonal = _value_flags(Q, p, G, h)
        if not finite:
            raise ValueError("QP inputs contain NaN or inf (in Q, p, G or h)")
        P = _Problem.build(Q, p, G, h, batch, n, m, diagonal)
        tol = opts["tol"] if opts["tol"] is not None else default_tol(P.dtype)
        act, z, lam_s, Np, res = _solve_exact(P, tol, opts["max_iter"])
        b = P.b
        if any(ctx.needs_input_grad[:4]):
            ctx.W = P.W
            ctx.save_for_backward(act.rows, act.occ, Np, act.H, z, lam_s)
        ctx.meta = (batch, n, m, b, Q.shape, p.shape, G.shape, h.shape)
        lam = torch.zeros(m, b, dtype=P.dtype, device=z.device).scatter_add_(0, act.rows, lam_s)
        active = torch.zeros(m, b, dtype=torch.bool, device=z.device).scatter_(0, act.rows, act.occ > 0)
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
        rows, occ, Np, H, z, lam_s = ctx.saved_tensors
        W = ctx.W
        batch, n, m, b, Qshape, pshape, Gshape, hshape = ctx.meta
        dt, dev = z.dtype, z.device
        v = gz.reshape(b, n).T if gz is not None else torch.zeros(n, b, dtype=dt, device=dev)
        vh = W.inv_l(v)
        ah = sum(H[:, k] * vh[k] for k in range(n))  # H v̂
        w = vh
        if glam is not None:
            vl = glam.reshape(b, m).T.gather(0, rows) * occ
            ntv = (Np * vl.unsqueeze(1)).sum(0)  # N⁺ᵀ v_λ
            w, ah = vh - ntv, ah + ntv
        bS = sum(Np[:, k] * w[k] for k in range(n)) * occ  # b = N⁺(v̂ − N⁺ᵀ v_λ)
        a = W.inv_lt(ah)  # a = L⁻ᵀ(H v̂ + N⁺ᵀ v_λ)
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
            the exact solver's (needs n ≤ 4).  The exact backend always falls
            back to full enumeration by itself.
        tol: certificate threshold on :func:`kkt_residual` (default
            :func:`default_tol`: 1e-9 in float64, 2e-4 in float32; 1e-6 for qpth).
        max_iter: cap on active-set steps (default 4m + 4n + 8).
        warn: warn (``RuntimeWarning``, with the count) about uncertified answers.

    Returns:
        :class:`QPSolution` ``(z, lam, active, kkt_residual, ok)``.
    """
    batch, n, m, dtype = _check_shapes(Q, p, G, h)
    if backend not in ("exact", "qpth"):
        raise ValueError(f"unknown backend {backend!r}; expected 'exact' or 'qpth'")
    if backend == "exact" and n > MAX_EXACT_N:
        raise ValueError(f"exact backend supports n ≤ {MAX_EXACT_N} (got n={n}); use backend='qpth'")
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
        opts = dict(batch=batch, n=n, m=m, tol=tol, max_iter=max_iter)
        sol = QPSolution(*_ExactQPFunction.apply(Q, p, G, h, opts))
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
