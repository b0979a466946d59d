"""The KKT certificate: how far a candidate (z, λ) is from satisfying the optimality conditions.

:func:`kkt_residual` is the public form (inputs ``[*B, ...]`` as for
:func:`~safe_torchrl.safety.qp.solve_qp`, any dense λ); :func:`_residual` is
the same measure on the solvers' batch-last data for slot-supported
multipliers (λ ≥ 0 by construction, so the dual term is zero; with
``signed=True`` it takes any sign and the dual term is included, for answers
that were not computed here, such as the compiled kernel's).  An answer is
certified when the residual is at most the threshold of
:mod:`~safe_torchrl.safety._qp._tolerances`.
"""

from __future__ import annotations

import math

import torch

from safe_torchrl.safety._qp._problem import _Problem, _qmul


def kkt_residual(Q, p, G, h, z, lam) -> torch.Tensor:
    r"""Scaled KKT violation of (z, λ) for  min ½zᵀQz + pᵀz  s.t.  Gz ≤ h.

    Returns ``[*B]``, the max of four normwise-relative violations:

    * stationarity     ‖Qz + p + Gᵀλ‖∞ / (‖|Q||z|‖∞ + ‖Q‖∞ ζ + ‖p‖∞ + ‖|G|ᵀ|λ|‖∞),
      ζ = max(‖z‖∞, ‖h‖∞/‖G‖max)
    * primal           max_i (Gz − h)_i⁺ / s,   s = max_i (|G||z| + |h|)_i
    * dual             max_i (−λ_i)⁺ / ‖λ‖∞
    * complementarity  max_i |λ_i (Gz − h)_i| / (‖λ‖∞ · s)

    Inputs broadcast as in :func:`~safe_torchrl.safety.qp.solve_qp`; Q enters through its symmetric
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


def _residual(P: _Problem, GS: torch.Tensor, rows: torch.Tensor, z: torch.Tensor, lam_s: torch.Tensor,
              signed: bool = False) -> torch.Tensor:
    """:func:`kkt_residual` for slot-supported multipliers, batch-last (fast path).

    Reads P.n, P.dtype, P.shared, P.Q (symmetric part), P.p, P.G and P.h only.  GS [n, slot, b]
    holds the slots' rows, ``rows`` [slot, b] their indices, lam_s [slot, b] their multipliers
    (an empty slot has multiplier 0).  ``signed=False`` relies on λ ≥ 0; ``signed=True`` makes no
    assumption on λ's sign and adds the dual term, so that the value is :func:`kkt_residual`'s
    for any multipliers.
    """
    n = P.n
    tiny = torch.finfo(P.dtype).tiny
    az = z.abs()
    al = lam_s.abs() if signed else lam_s
    ah = P.h.abs()
    Gtl = (GS * lam_s.unsqueeze(0)).sum(1)
    stat = (_qmul(P, z) + P.p + Gtl).abs().amax(0)
    gmax = torch.maximum(P.G.amax((0, 1)), -P.G.amin((0, 1)))  # max |G_ik| without forming |G|
    zref = torch.maximum(az.amax(0), ah.amax(0) / gmax.clamp_min(tiny))
    qnorm = P.Q.abs().sum(1).amax(0)
    sscale = (_qmul(P, z, True).amax(0) + qnorm * zref + P.p.abs().amax(0)
              + (GS.abs() * al.unsqueeze(0)).sum(1).amax(0))
    slack = torch.addcmul(-P.h, P.G[0], z[0])
    rscale = torch.addcmul(ah, P.G[0].abs(), az[0])
    for k in range(1, n):
        slack.addcmul_(P.G[k], z[k])
        rscale.addcmul_(P.G[k].abs(), az[k])
    rscale = rscale.amax(0).clamp_min(tiny)
    prim = slack.amax(0).clamp_min(0) / rscale
    lscale = al.amax(0).clamp_min(tiny)
    comp = (lam_s * slack.gather(0, rows)).abs().amax(0) / (lscale * rscale)
    res = torch.maximum(torch.maximum(stat / sscale.clamp_min(tiny), prim), comp)
    if signed:
        res = torch.maximum(res, (-lam_s).amax(0).clamp_min(0) / lscale)
    return res
