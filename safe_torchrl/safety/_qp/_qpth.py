r"""Backend ``"qpth"``: qpth's interior-point answer, with multipliers recovered and certified.

``qpth.qp.QPFunction`` is called in float64 on the flattened, fully expanded
batch, so qpth's own broadcasting (which averages instead of summing
gradients) is never used.  qpth's multipliers are not returned, so they are
recovered for its answer: over every subset S of ≤ n near-active rows the
least-squares multiplier of whitened stationarity,

    λ_S = (Ĝ_S Ĝ_Sᵀ)⁻¹ Ĝ_S (ẑ₀ − ẑ),

is computed in closed form through a QR of the subset's rows, and the subset
with λ_S ≥ 0 and the smallest stationarity residual wins.  The answer is then
certified by :func:`~safe_torchrl.safety.qp.kkt_residual`; answers that fail
are reported (``ok=False``) and, with ``repair=True``, replaced by the exact
solver's in :func:`~safe_torchrl.safety.qp.solve_qp_full`.
"""

from __future__ import annotations

import math

import torch

from safe_torchrl.safety._qp._checks import _value_flags
from safe_torchrl.safety._qp._kkt import kkt_residual
from safe_torchrl.safety._qp._problem import _Problem
from safe_torchrl.safety._qp._subsets import _ENUM_CHUNK_ELEMS, _combos
from safe_torchrl.safety._qp._tolerances import _dep_tol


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
