r"""Exhaustive active-set enumeration: every subset of ≤ n rows, solved in closed form.

With unit whitened rows, their Gram matrix C = Ĝ Ĝᵀ and r = Ĝẑ₀ − h, the
subset S has the multipliers and row slacks

    λ_S = C_SS⁻¹ r_S,        v = r − C_{:,S} λ_S,

computed for all subsets of all elements at once with one batched Cholesky
of the Gram blocks (index tables from :mod:`~safe_torchrl.safety._qp._subsets`).
Subsets with (nearly) linearly dependent rows are skipped: by Carathéodory an
optimal multiplier supported on linearly independent rows always exists, so
repeated, dependent or all-zero rows never hide the optimum.  The subset with
the smallest scaled violation of primal and dual feasibility,
max(max_i v_i, max_s −λ_s), wins; it is optimal when that violation is ~0.

This path takes fewer torch calls than the iterative method, so it is used
for small batches, and it is the fallback for elements that method does not
certify (:mod:`~safe_torchrl.safety._qp._exact`).
"""

from __future__ import annotations

import math

import torch

from safe_torchrl.safety._qp._problem import _ActiveSet, _Problem
from safe_torchrl.safety._qp._subsets import _ENUM_CHUNK_ELEMS, _subset_tables
from safe_torchrl.safety._qp._tolerances import _eps, _feas_tol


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
    """Exhaustive active-set enumeration (the module docstring has the math).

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
