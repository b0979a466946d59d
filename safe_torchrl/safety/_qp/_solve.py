"""The public entry points: validate, dispatch to a backend, repair, warn.

:func:`solve_qp_full` checks the inputs' contract, converts them to their
promoted dtype, handles the degenerate cases (no rows: one inert row is
added; an empty batch: nothing is solved), runs the exact backend through
its autograd function or the qpth backend, and with ``repair=True`` replaces
qpth's uncertified answers by the exact solver's.  :func:`solve_qp` returns
the minimiser only and always warns about uncertified answers.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple, Optional

import torch

from safe_torchrl.safety._qp._autograd import _ExactQPFunction
from safe_torchrl.safety._qp._checks import _check_shapes
from safe_torchrl.safety._qp._qpth import _solve_qpth
from safe_torchrl.safety._qp._tolerances import _QPTH_TOL, _compute_dtype


#: Largest number of variables the exact backend accepts.
MAX_EXACT_N = 4


class QPSolution(NamedTuple):
    """Result of :func:`solve_qp_full`.

    Attributes:
        z: ``[*B, n]`` minimiser (differentiable in Q, p, G, h).
        lam: ``[*B, m]`` KKT multipliers of ``G z <= h``: non-negative, zero off
            the active set (differentiable for the exact backend).
        active: ``[*B, m]`` bool, rows of the certified active set (the
            support of ``lam``; at most n linearly independent rows — of a
            group of repeated rows only one is listed).
        kkt_residual: ``[*B]`` scaled KKT violation, see :func:`~safe_torchrl.safety.qp.kkt_residual`.
        ok: ``[*B]`` bool, ``kkt_residual <= tol``: the answer is certified.
    """

    z: torch.Tensor
    lam: torch.Tensor
    active: torch.Tensor
    kkt_residual: torch.Tensor
    ok: torch.Tensor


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
        tol: certificate threshold on :func:`~safe_torchrl.safety.qp.kkt_residual` (default
            :func:`~safe_torchrl.safety.qp.default_tol`: 1e-9 for float64 outputs, 1.2e-5 for float32;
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
