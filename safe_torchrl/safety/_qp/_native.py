"""The exact backend through the compiled CPU kernel (:mod:`safe_torchrl.safety.native`).

The kernel (``qp_native.c``) runs the whole exact solve per element in C: the
same whitening, the same dual active-set method (with the active rows' QR
recomputed instead of rank-one updates), the same refinement and the same
certificate, split over ``torch.get_num_threads()`` threads.  This module is
the bridge between the autograd function and the kernel: it flattens the
broadcast batch for the kernel, sends every element the kernel does not
certify to the torch implementation as a second opinion, and sums the
kernel's gradients back to the inputs' shapes.
"""

from __future__ import annotations

import math

import torch

from safe_torchrl.safety import native
from safe_torchrl.safety._qp._checks import _reduce, _value_flags
from safe_torchrl.safety._qp._exact import _solve_exact
from safe_torchrl.safety._qp._problem import _on_rows, _Problem
from safe_torchrl.safety._qp._tolerances import default_tol


def _native_forward(ctx, Q, p, G, h, opts):
    """The exact solve through the compiled kernel (:mod:`safe_torchrl.safety.native`).

    Same method and certificate as :func:`_solve_exact`; elements the kernel does not certify
    are solved again by the torch implementation (dual active set, then enumeration) and the
    smaller certificate is kept, so the two paths give the same guarantees.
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
    z, lam, rows, lam_s, res, found, active = native.forward(Qc, shared, pc, Gc, hc, iters,
                                                            out_dtype != torch.float64)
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
