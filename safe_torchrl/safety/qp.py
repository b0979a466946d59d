r"""Batched, certified, differentiable solver for tiny convex QPs.

For every element of a batch ``*B``::

    minimise   ½ zᵀ Q z + pᵀ z        z ∈ Rⁿ
    subject to G z ≤ h                 m rows

with ``Q [*B, n, n]`` symmetric positive definite (only its symmetric part is
used), ``p [*B, n]``, ``G [*B, m, n]`` and ``h [*B, m]``.  Batch dimensions
broadcast (one ``[n, n]`` Q for the whole batch, say), and the answer is
differentiable in Q, p, G and h.

* :func:`solve_qp` returns the minimiser ``z [*B, n]`` and warns
  (``RuntimeWarning``) about answers that fail the certificate.
* :func:`solve_qp_full` returns a :class:`QPSolution` ``(z, lam, active,
  kkt_residual, ok)``: the minimiser, the multipliers ``lam [*B, m]`` of
  ``G z ≤ h`` (non-negative, zero off the active set), the active rows
  ``active [*B, m]``, the scaled KKT violation ``kkt_residual [*B]``
  (:func:`kkt_residual`) and ``ok [*B]``, the certificate
  ``kkt_residual <= tol`` (default :func:`default_tol`).

Backends: ``backend="exact"`` (n ≤ :data:`MAX_EXACT_N`; a certified
active-set solver in torch on any device, and on CPU through the compiled
kernel of :mod:`safe_torchrl.safety.native`) and ``backend="qpth"`` (qpth's
interior-point method for any n, KKT-checked; ``repair=True`` replaces its
uncertified answers by the exact backend's).  The method and its reasons are
described in ``docs/design/qp_solver.md``; the implementation lives in
:mod:`safe_torchrl.safety._qp`, one concern per module.

Example: the projection of (2, 0) onto the half-plane z₁ ≤ 1:

    >>> import torch
    >>> from safe_torchrl.safety.qp import solve_qp_full
    >>> f64 = dict(dtype=torch.float64)
    >>> Q, p = torch.eye(2, **f64), torch.tensor([-2.0, 0.0], **f64)
    >>> G, h = torch.tensor([[1.0, 0.0]], **f64), torch.tensor([1.0], **f64)
    >>> sol = solve_qp_full(Q, p, G, h)
    >>> sol.z.tolist(), sol.lam.tolist(), sol.active.tolist(), bool(sol.ok)
    ([1.0, 0.0], [1.0], [True], True)
"""

from __future__ import annotations

from safe_torchrl.safety._qp._kkt import kkt_residual
from safe_torchrl.safety._qp._solve import MAX_EXACT_N, QPSolution, solve_qp, solve_qp_full
from safe_torchrl.safety._qp._tolerances import default_tol

__all__ = ["QPSolution", "solve_qp", "solve_qp_full", "kkt_residual", "default_tol", "MAX_EXACT_N"]
