r"""The solution on a given active set, and solves with that set's KKT matrix.

At the solution the active rows S hold with equality, so (z, λ_S) solves

    K [z; λ_S] = [−p; h_S],      K = [[Q, G_Sᵀ], [G_S, 0]].

From the final active set of either exact method, z and λ are computed in one
shot in the whitened space (ẑ = ẑ₀ − N⁺ᵀ r_S, λ_S = N⁺ N⁺ᵀ r_S), mapped back,
and refined by one step of iterative refinement on K in the original
coordinates.  Solves with K use the whitened pseudo-inverse:  v̂ = L⁻¹v,
b = N⁺(v̂ − N⁺ᵀ v_λ),  a = L⁻ᵀ(H v̂ + N⁺ᵀ v_λ)  for  K [a; b] = [v; v_λ]; the
backward pass uses the same solve.
"""

from __future__ import annotations

import torch

from safe_torchrl.safety._qp._problem import _ActiveSet, _Problem, _qmul
from safe_torchrl.safety._qp._whitening import _Whitening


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
