"""The exact backend's torch solve: pick a method, certify, and let each method back up the other.

Small batches (``b · K ≤ _ENUM_DIRECT_MAX``, K the number of subsets of ≤ n
rows) are enumerated, larger ones use the dual active-set method.  Elements
the first method does not certify are solved again by the other one, and the
answer with the smaller certificate is kept.  Inputs below float64 are solved
in float64 (:func:`~safe_torchrl.safety._qp._tolerances._compute_dtype`) and
the certificate is evaluated on the answer rounded to the output dtype.
"""

from __future__ import annotations

from typing import Optional

import torch

from safe_torchrl.safety._qp._active_set import _dual_active_set
from safe_torchrl.safety._qp._active_solution import _finish
from safe_torchrl.safety._qp._enumeration import _enumerate
from safe_torchrl.safety._qp._kkt import _residual
from safe_torchrl.safety._qp._problem import _ActiveSet, _Problem
from safe_torchrl.safety._qp._subsets import _n_subsets


#: Batches with ``batch * n_subsets`` at most this use enumeration directly
#: (fewer torch ops than the iterative method, so lower latency at tiny B).
_ENUM_DIRECT_MAX = 4096

#: Work budget (batch elements × subsets) of the enumeration fallback for
#: elements the active-set method did not certify; beyond it the remaining
#: elements keep their uncertified answer (``ok=False``).  Only infeasible
#: problems reach it in practice (e.g. m=32, n=4: 41 449 subsets each).
_FALLBACK_BUDGET = 1 << 19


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
