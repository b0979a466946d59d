"""A batch of QPs in the solvers' batch-last layout, and the active set a solver returns.

Internally every tensor is *batch-last* (rows as ``[n, m, b]``, points as
``[n, b]``): reductions over the tiny n and m axes become a few fused
multiply-adds over long contiguous vectors, which on CPU is much cheaper
than reducing a trailing axis of length 3.  For the same reason masks are
float 0/1 where they enter arithmetic.

:class:`_Problem` holds the original data (for the certificate and the
refinement) next to the whitened, row-normalised data the solvers work on:
the unconstrained optimum ẑ₀, the unit rows ĝ_i/‖ĝ_i‖ with their right-hand
sides, and the scaled residuals r = Ĝẑ₀ − h.  :class:`_ActiveSet` is what the
two exact methods return: at most n slots holding the active rows, the
pseudo-inverse N⁺ = (Ĝ_S Ĝ_Sᵀ)⁻¹ Ĝ_S of their unit rows and the projector
H = I − N⁺ᵀ Ĝ_S onto the orthogonal complement of their span.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from safe_torchrl.safety._qp._whitening import _Whitening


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


class _ActiveSet(NamedTuple):
    """Final active set per element, batch-last.  At most n *slots*."""

    rows: torch.Tensor  # [n, b] long: row index held by each slot (stale if empty)
    occ: torch.Tensor  # [n, b] float 0/1: slot in use
    Np: torch.Tensor  # [n, n, b]: slot rows of N⁺ = (Ĝ_S Ĝ_Sᵀ)⁻¹ Ĝ_S (zero if empty)
    H: torch.Tensor  # [n, n, b]: I − N⁺ᵀ Ĝ_S, projector onto span(Ĝ_S)^⊥
    found: torch.Tensor  # [b] bool: the solver believes the set is optimal

    def merge(self, idx: torch.Tensor, part: "_ActiveSet") -> "_ActiveSet":
        return _ActiveSet(*(x.index_copy(-1, idx, y) for x, y in zip(self, part)))


def _qmul(P: _Problem, z: torch.Tensor, absolute: bool = False) -> torch.Tensor:
    """Q z (or |Q||z|) for z [n, b]."""
    Q, zz = (P.Q.abs(), z.abs()) if absolute else (P.Q, z)
    if P.shared:
        return Q @ zz
    return sum(Q[:, k] * zz[k] for k in range(P.n))


def _on_rows(act: _ActiveSet, lam_s: torch.Tensor, m: int):
    """Dense multipliers λ [m, b] and active flags [m, b] from the slots of ``act`` (batch-last)."""
    zeros = lam_s.new_zeros(m, lam_s.shape[-1])
    return zeros.scatter_add(0, act.rows, lam_s), zeros.scatter_add(0, act.rows, act.occ) > 0
