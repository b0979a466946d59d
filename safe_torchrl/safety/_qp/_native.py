"""The exact backend through the compiled CPU kernel (:mod:`safe_torchrl.safety.native`).

The kernel (``qp_native.c``) runs the whole exact solve per element in C: the
same whitening, the same dual active-set method (with the active rows' QR
recomputed instead of rank-one updates), the same refinement, split over
``torch.get_num_threads()`` threads.  This module is the bridge between the
autograd function and the kernel: it flattens the broadcast batch for the
kernel, and it trusts nothing the kernel says about its own answers.  Of the
kernel's outputs it keeps only the answer itself — z and the multipliers of
the active slots (row index, value) — and recomputes here, in torch, from the
inputs and that answer: the dense multipliers and active flags, the slots'
indices (clamped into range; a row held by two slots fails) and the KKT
certificate (:func:`~safe_torchrl.safety._qp._kkt._residual`, signed form).
Every element whose re-checked certificate fails, or that the kernel did not
finish, is solved again by the torch implementation and the smaller
certificate is kept; ``ok`` is always the re-checked certificate.  A kernel
that returns wrong answers (a bug, a miscompiled or mismatched library, a
patched entry point) can therefore cost time but never make a wrong answer
look certified.  The backward pass runs the kernel's gradient solve on the
certified slots and sums its gradients back to the inputs' shapes; those
gradients, like any native code in the process, are protected by the
library checks of :mod:`safe_torchrl.safety.native`, not re-verified here.
"""

from __future__ import annotations

import math

import torch

from safe_torchrl.safety import native
from safe_torchrl.safety._qp._checks import _reduce, _value_flags
from safe_torchrl.safety._qp._exact import _solve_exact
from safe_torchrl.safety._qp._kkt import _residual
from safe_torchrl.safety._qp._problem import _on_rows, _Problem
from safe_torchrl.safety._qp._tolerances import default_tol


def _recheck(Q, shared, p, G, h, z, rows, lam_s, out_dtype):
    """Certificate of a kernel answer, recomputed in torch from the inputs and the answer alone.

    Q [n, n] (shared) or [b, n, n]; p [b, n], G [b, m, n], h [b, m]; from the kernel z [b, n],
    rows [b, n] (row held by each slot, −1: empty) and lam_s [b, n] (slot multipliers).
    Returns (res [b], lam [b, m], active [b, m], rows [b, n]): the KKT residual of z with the
    multipliers lam (:func:`~safe_torchrl.safety._qp._kkt._residual`, signed form: any sign of
    λ is measured), evaluated like the torch path's on the answer rounded to ``out_dtype``, NaN
    where a row is held by two slots; lam and active scattered from the slots here (an empty
    slot contributes nothing); and the slots' rows with indices outside [−1, m) clamped into it.
    The forward outputs and what the backward pass reads (rows, lam_s on occupied slots, z) are
    thus exactly the answer that was certified.
    """
    b, m, n = G.shape
    dt = z.dtype
    rows = rows.clamp(-1, m - 1)  # an index out of range cannot reach a gather, nor the backward pass
    # batch-last and contiguous, as the torch path's certificate works: the reductions over the
    # slots and rows then run over long contiguous vectors
    rc = torch.clamp(rows.T, min=0, out=torch.empty(n, b, dtype=rows.dtype))
    occ = torch.ge(rows.T, 0, out=torch.empty(n, b, dtype=dt))
    zt = z.T.contiguous()
    lt = torch.mul(lam_s.T, occ, out=torch.empty(n, b, dtype=dt))  # an empty slot contributes nothing
    if out_dtype != dt:  # certify the answer as it is returned
        zt, lt = zt.to(out_dtype).to(dt), lt.to(out_dtype).to(dt)
    counts = torch.zeros(m, b, dtype=dt).scatter_add_(0, rc, occ)
    lam = torch.zeros(m, b, dtype=dt).scatter_add_(0, rc, lt)
    Gt = G.permute(2, 1, 0).contiguous()  # [n, m, b]: coordinate k of row i
    Qs = 0.5 * (Q + Q.mT)
    P = _Problem(n=n, dtype=dt, shared=shared, Q=Qs if shared else Qs.permute(1, 2, 0).contiguous(),
                 p=p.T.contiguous(), G=Gt, h=h.T.contiguous())
    res = _residual(P, Gt.gather(1, rc.unsqueeze(0).expand(n, n, b)), rc, zt, lt, signed=True)
    res = torch.where(counts.amax(0) <= 1, res, math.nan)  # a row held by two slots: malformed
    return res, lam.T, (counts > 0).T, rows


def _native_forward(ctx, Q, p, G, h, opts):
    """The exact solve through the compiled kernel (:mod:`safe_torchrl.safety.native`).

    Same method and certificate as :func:`_solve_exact`.  The certificate is recomputed here
    (:func:`_recheck`); elements that fail it, or that the kernel did not finish, are solved
    again by the torch implementation (dual active set, then enumeration) and the smaller
    certificate is kept, so the two paths give the same guarantees whatever the kernel returns.
    """
    batch, n, m, out_dtype = opts["batch"], opts["n"], opts["m"], opts["out_dtype"]
    b = math.prod(batch)
    tol = opts["tol"] if opts["tol"] is not None else default_tol(out_dtype, Q.dtype)
    iters = opts["max_iter"] or (4 * m + 4 * n + 8)
    shared = math.prod(Q.shape[:-2]) == 1
    Qc = Q.reshape(n, n) if shared else Q.expand(batch + (n, n)).reshape(b, n, n)
    pc = p.expand(batch + (n,)).reshape(b, n)
    Gc = G.expand(batch + (m, n)).reshape(b, m, n)
    hc = h.expand(batch + (m,)).reshape(b, m)
    z, rows, lam_s, found = native.forward(Qc, shared, pc, Gc, hc, iters)
    res, lam, active, rows = _recheck(Qc, shared, pc, Gc, hc, z, rows, lam_s, out_dtype)
    retry = (~((res <= tol) & found)).nonzero().squeeze(-1)
    if retry.numel():
        Qr, pr, Gr, hr = (Qc if shared else Qc[retry]), pc[retry], Gc[retry], hc[retry]
        _, diagonal = _value_flags(Qr, pr, Gr, hr)
        P = _Problem.build(Qr, pr, Gr, hr, (retry.numel(),), n, m, diagonal)
        act, z2, lam2, _, res2 = _solve_exact(P, tol, opts["max_iter"], out_dtype)
        better = (~(res2 >= res[retry])).nonzero().squeeze(-1)  # keep the smaller certificate
        if better.numel():
            idx = retry[better]
            lam2_dense, active2 = _on_rows(act, lam2, m)
            z = z.index_copy(0, idx, z2.T[better])
            rows = rows.index_copy(0, idx, torch.where(act.occ > 0, act.rows, -1).T[better])
            lam_s = lam_s.index_copy(0, idx, lam2.T[better])
            lam = lam.index_copy(0, idx, lam2_dense.T[better])
            active = active.index_copy(0, idx, active2.T[better])
            res = res.index_copy(0, idx, res2[better])
    if any(ctx.needs_input_grad[:4]):
        ctx.save_for_backward(Qc, Gc, rows, z, lam_s)
        ctx.shared = shared
        ctx.set_materialize_grads(False)  # an unused output (often lam) sends None, not zeros
    ctx.meta = (batch, n, m, b, Q.shape, p.shape, G.shape, h.shape)
    outs = (z.reshape(batch + (n,)), lam.reshape(batch + (m,)), active.reshape(batch + (m,)),
            res.reshape(batch), (res <= tol).reshape(batch))
    ctx.mark_non_differentiable(*outs[2:])
    return outs


def _native_backward(ctx, gz, glam):
    Qc, Gc, rows, z, lam_s = ctx.saved_tensors
    batch, n, m, b, Qshape, pshape, Gshape, hshape = ctx.meta
    gz = None if gz is None else gz.reshape(b, n)
    glam = None if glam is None else glam.reshape(b, m)
    need = ctx.needs_input_grad[:4]
    gQ, gp, gG, gh = native.backward(Qc, ctx.shared, Gc, rows, z, lam_s, gz, glam, need)
    out = []
    for g, tail, shape in ((gQ, (n, n), Qshape), (gp, (n,), pshape), (gG, (m, n), Gshape), (gh, (m,), hshape)):
        out.append(None if g is None else _reduce(g.reshape(batch + tail), shape))
    return (*out, None)
