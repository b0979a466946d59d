r"""The exact backend as an autograd function: certified forward, implicit-gradient backward.

At the solution the active rows S hold with equality, so (z, λ_S) solves
K [z; λ_S] = [−p; h_S],  K = [[Q, G_Sᵀ], [G_S, 0]].  Implicit
differentiation of that system (valid where strict complementarity holds,
i.e. away from the measure-zero set of weakly active rows) gives, for
incoming gradients (v, v_λ) and  [a; b] = K⁻¹ [v; v_λ,S]:

    ∂/∂p = −a,   ∂/∂Q = −½(a zᵀ + z aᵀ),   ∂/∂h_S = b,
    ∂/∂G_S = −(λ_S aᵀ + b zᵀ),   rows off S get zero.

K⁻¹ is applied in closed form with the whitened pseudo-inverse of the final
active set (:func:`~safe_torchrl.safety._qp._active_solution._kkt_solve`), so
there is no graph through the iterations.  The objective only sees the
symmetric part of Q, so Q is symmetrised and its gradient is symmetric.  On
CPU in float64 both passes go through the compiled kernel when it is
available (:mod:`~safe_torchrl.safety._qp._native`).
"""

from __future__ import annotations

import torch

from safe_torchrl.safety import native
from safe_torchrl.safety._qp._active_solution import _kkt_solve
from safe_torchrl.safety._qp._checks import _reduce, _value_flags
from safe_torchrl.safety._qp._exact import _solve_exact
from safe_torchrl.safety._qp._native import _native_backward, _native_forward
from safe_torchrl.safety._qp._problem import _on_rows, _Problem
from safe_torchrl.safety._qp._tolerances import default_tol


class _ExactQPFunction(torch.autograd.Function):
    """Forward: certified exact solve.  Backward: implicit differentiation of the
    KKT system on the final active set (closed form: the module docstring has the formulas)."""

    @staticmethod
    def forward(ctx, Q, p, G, h, opts):
        batch, n, m = opts["batch"], opts["n"], opts["m"]
        ctx.native = (Q.device.type == "cpu" and Q.dtype == torch.float64 and m <= native.MAX_ROWS
                      and native.available())
        if ctx.native:
            return _native_forward(ctx, Q, p, G, h, opts)
        finite, diagonal = _value_flags(Q, p, G, h)
        if not finite:
            raise ValueError("QP inputs contain NaN or inf (in Q, p, G or h)")
        P = _Problem.build(Q, p, G, h, batch, n, m, diagonal)
        out_dtype = opts["out_dtype"]
        tol = opts["tol"] if opts["tol"] is not None else default_tol(out_dtype, P.dtype)
        act, z, lam_s, Np, res = _solve_exact(P, tol, opts["max_iter"], out_dtype)
        b = P.b
        if any(ctx.needs_input_grad[:4]):
            ctx.W = P.W
            ctx.save_for_backward(act.rows, act.occ, Np, act.H, z, lam_s)
        ctx.meta = (batch, n, m, b, Q.shape, p.shape, G.shape, h.shape)
        lam, active = _on_rows(act, lam_s, m)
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
        if ctx.native:
            return _native_backward(ctx, gz, glam)
        rows, occ, Np, H, z, lam_s = ctx.saved_tensors
        W = ctx.W
        batch, n, m, b, Qshape, pshape, Gshape, hshape = ctx.meta
        dt, dev = z.dtype, z.device
        v = gz.reshape(b, n).T if gz is not None else torch.zeros(n, b, dtype=dt, device=dev)
        vl = glam.reshape(b, m).T.gather(0, rows) * occ if glam is not None else None
        a, bS = _kkt_solve(W, Np, H, occ, v, vl)  # [a; b] = K⁻¹ [v; v_λ]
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
