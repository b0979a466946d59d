"""Tolerances of the exact solver, its compute precision and the certificate thresholds.

All tolerances are relative:

* a row counts as violated when its distance in the whitened space exceeds
  ``_feas_tol · (‖ẑ₀‖∞ + max_i |h_i|/‖ĝ_i‖)``, ``_feas_tol = 64·eps``;
* a row counts as linearly dependent on other rows when the sine of its angle
  to their span is below ``_dep_tol = eps^(2/3)`` (the active-set method; the
  Gram-based enumeration, which squares the condition number, uses
  ``100·√eps`` instead);
* an answer is certified when :func:`~safe_torchrl.safety.qp.kkt_residual`
  is at most :func:`default_tol` (exact backend) or ``_QPTH_TOL`` (qpth).
"""

from __future__ import annotations

from typing import Optional

import torch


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
    """Default certificate threshold on :func:`~safe_torchrl.safety.qp.kkt_residual` for outputs of ``dtype``.

    1e-9 in float64.  For lower precision solved in float64 the certificate is
    evaluated on the *rounded* answer, whose residual is a few eps: 100·eps
    (1.2e-5 in float32).  Native float32 arithmetic (MPS only): 2e-4.
    """
    compute_dtype = compute_dtype or _compute_dtype(dtype, torch.device("cpu"))
    if compute_dtype != torch.float64:
        return 2e-4
    return max(1e-9, 100.0 * _eps(dtype))


#: Threshold for the qpth backend: an interior-point method stops short of full
#: precision even when its answer is right; this still flags answers that are wrong.
_QPTH_TOL = 1e-6
