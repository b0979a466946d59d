r"""The batched dual active-set method (Goldfarb–Idnani) on whitened, unit-norm rows.

It solves the projection  min ½‖ẑ − ẑ₀‖²  s.t.  Ĝ ẑ ≤ h  (see
:mod:`~safe_torchrl.safety._qp._whitening`) for every element of the batch:

* Start at the unconstrained optimum ẑ₀ with an empty active set S.
* Repeatedly add the most violated row q (the largest signed distance
  ĝ_qᵀẑ − h_q).  The step moves ẑ along −H ĝ_q (H = projector onto the
  orthogonal complement of span Ĝ_S) while the multipliers of S move along
  −N⁺ ĝ_q (N⁺ = pseudo-inverse of Ĝ_S, one row per active slot).
* A *full* step makes q tight and adds it to S; a *partial* step stops where
  an active multiplier reaches zero and drops that row.

The dual objective increases monotonically and S stays linearly independent
(|S| ≤ n), so the method terminates.  N⁺ and H are kept up to date with
rank-one formulas on ``[n, n, b]`` tensors:

    add q:     H −= u uᵀ/‖u‖²,   N⁺ += (e_k − N⁺ĝ_q) uᵀ/‖u‖²,   u = H ĝ_q
    drop j:    H += ρ ρᵀ/‖ρ‖²,   N⁺_i −= (N⁺_i·ρ/‖ρ‖²) ρ,       ρ = N⁺_j

so one step is a fixed, short sequence of element-wise torch calls over the
whole batch.  The solution itself is not accumulated along the path: it is
recomputed from the final active set (:mod:`~safe_torchrl.safety._qp._active_solution`).
"""

from __future__ import annotations

import math

import torch

from safe_torchrl.safety._qp._problem import _ActiveSet, _Problem
from safe_torchrl.safety._qp._tolerances import _dep_tol, _feas_tol


def _argmax0(x: torch.Tensor, best: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Index (as float) of the last maximum of x [k, b] along axis 0, best = x.amax(0).

    ``torch.max(dim)`` with indices is much slower than ``amax`` on CPU for a
    short leading axis and long batch; an equality mask (float output) times
    the index weights w [k, 1] and a second amax do the same in three cheap ops.
    """
    if x.shape[-1] <= 256:
        return x.max(0).indices.to(x.dtype)
    return (torch.eq(x, best, out=torch.empty_like(x)) * w).amax(0)


class _GIBuffers:
    """Scratch tensors and views for one working-set size of ``_dual_active_set``.

    Outputs of the per-step ops are written into these (``out=`` / in place), and
    the views into the state are made once: a step is bound by per-call
    overhead, not arithmetic, so every allocation and view call saved counts.
    """

    def __init__(self, T, HN, Gn, n, m, bb):
        dt, dev = T.dtype, T.device
        e = lambda *shape: torch.empty(shape, dtype=dt, device=dev)  # noqa: E731
        self.v, self.vm = e(m, bb), e(m, bb)
        self.D = e(2 * n, bb)
        self.u, self.rr = self.D[:n], self.D[n:]
        self.u_r = self.u.view(1, n, bb)
        self.steps, self.smask = e(n + 1, bb), e(n + 1, bb)
        self.steps_part, self.steps_full = self.steps[:n], self.steps[n]
        self.f1, self.f2, self.f3 = e(bb), e(bb), e(bb)
        self.ej, self.brho, self.coef, self.keep, self.rho = (e(n, bb) for _ in range(5))
        self.EK = torch.zeros(2 * n, bb, dtype=dt, device=dev)  # [0; e_k]: upper half stays zero
        self.ek = self.EK[n:]
        self.A = e(2 * n, bb)
        self.A_c = self.A.view(2 * n, 1, bb)
        self.ek_v, self.keep_v = self.ek.view(1, n, bb), self.keep.view(1, n, bb)
        self.brho_c, self.coef_c = self.brho.view(n, 1, bb), self.coef.view(n, 1, bb)
        self.rho_r, self.rhok = self.rho.view(1, n, bb), self.rho.unbind(0)
        self.one_n = torch.ones(n, bb, dtype=dt, device=dev)
        self.vals = e(3, bb)
        self.vals_c = self.vals.view(3, 1, bb)
        self.zk, self.Gk, self.HNk = T[:n].unbind(0), Gn.unbind(0), HN.unbind(1)
        self.H, self.Np = HN[:n], HN[n:]
        self.NPk, self.NPs = self.Np.unbind(1), self.Np.unbind(0)  # columns / slot rows of N⁺
        self.T2, self.lam, self.occ, self.R = T[: 2 * n], T[n : 2 * n], T[3 * n :], T[n:].view(3, n, bb)
        self.Gflat = Gn.view(n, -1)
        self.arb = torch.arange(bb, dtype=dt, device=dev)


def _dual_active_set(P: _Problem, max_iter: int, host_checks: bool) -> _ActiveSet:
    """Batched Goldfarb–Idnani dual active-set method (the module docstring has the math).

    State per element, packed batch-last so that one op updates many fields:
    ``T = [ẑ; λ; row; occ]`` ([4n, b]: point, slot multipliers, slot row
    indices, slot occupancy) and ``HN = [H; N⁺]`` ([2n, n, b]); the row q being
    added with its multiplier λ_q; 0/1 float flags ``fresh`` (the last step
    was a full one, so a new row is picked) and ``done``.  Every element runs the same ops and finished ones
    take a zero step.  Float masks and arithmetic replace bool tensors and
    ``where``, which are slower on CPU for these short vectors.

    With ``host_checks`` (CPU, where a host sync is free) the loop stops when
    all elements are done, and it shrinks the batch to the running elements
    whenever half of them have finished (down to 512: below that a step costs
    per-call overhead only, whatever the size).  On other devices it checks for the early exit
    every 4 steps only.  Elements still running after ``max_iter`` steps come
    back with ``found=False``.
    """
    n, m, b = P.n, P.m, P.b
    dt, dev = P.dtype, P.Gn.device
    tiny, fmax = torch.finfo(dt).tiny, torch.finfo(dt).max
    ftol, dtol2 = _feas_tol(dt), _dep_tol(dt) ** 2
    w_m = torch.arange(m, dtype=dt, device=dev).unsqueeze(1)
    w_n1 = torch.arange(n + 1, dtype=dt, device=dev).unsqueeze(1)
    w_n = w_n1[:n]
    eye = torch.eye(n, dtype=dt, device=dev).unsqueeze(-1)
    Gn, nh = P.Gn, -P.hn
    thr = ftol * (P.z0.abs().amax(0) + P.hmax)  # "violated" threshold on the distance v_i

    # Step 0 in closed form: from S = ∅ add the most violated row q (a full
    # step: ẑ = ẑ0 − v_q ĝ_q/‖ĝ_q‖², λ = v_q/‖ĝ_q‖², N⁺ = ĝ_qᵀ/‖ĝ_q‖², H = I − ĝ_qĝ_qᵀ/‖ĝ_q‖²).
    best = P.rn.amax(0)
    qf = _argmax0(P.rn, best, w_m)
    gq = Gn.view(n, -1).index_select(1, torch.add(torch.arange(b, device=dev), qf.long(), alpha=b))
    den = (gq * gq).sum(0)
    pick = torch.gt(best, thr, out=torch.empty_like(best))
    add = pick * torch.gt(den, dtol2, out=torch.empty_like(den))
    done = 1.0 - add  # (a violated all-zero row is infeasible: left to the certificate)
    alpha = add / den.clamp_min(tiny)
    zer = torch.zeros(n - 1, b, dtype=dt, device=dev)
    T = torch.cat([P.z0 - (best * alpha) * gq, (best * alpha).unsqueeze(0), zer, (qf * add).unsqueeze(0), zer,
                   add.unsqueeze(0), zer])
    HN = torch.cat([eye - (alpha * gq).unsqueeze(1) * gq.unsqueeze(0), (alpha * gq).unsqueeze(0),
                    torch.zeros(n - 1, n, b, dtype=dt, device=dev)])
    # [λ_q; q; 1]: the values a full step writes into the new slot (λ, row, occ)
    V = torch.stack([torch.zeros(b, dtype=dt, device=dev), qf, torch.ones(b, dtype=dt, device=dev)])
    fresh = add  # elements whose last step was a full one pick a new row next

    ids = None  # global indices of the working set (None: all, in order)
    out = None  # full-batch (T, HN, found) once the working set was shrunk
    bufs = None

    def write_back(out, ids):
        st = (T, HN, done)  # elements not done: found=False
        if ids is None:
            return st
        return tuple(o.index_copy_(-1, ids, t) for o, t in zip(out, st))

    for it in range(1, max_iter):
        if host_checks or it % 4 == 0:  # accelerators: one sync per 4 steps, for the early exit only
            nb = done.numel()
            nrun = nb - int(done.sum())
            if nrun == 0:
                break
            if host_checks and 2 * nrun <= nb and nb >= 512:  # below ~512 a step costs the same at any size
                out = write_back(out, ids)
                sel = (done == 0).nonzero().squeeze(-1)
                ids = sel if ids is None else ids.index_select(0, sel)
                T, HN, V, Gn, nh = (x.index_select(-1, sel) for x in (T, HN, V, Gn, nh))
                fresh, done, thr = (x.index_select(0, sel) for x in (fresh, done, thr))
                bufs = None
        if bufs is None:  # scratch buffers and views into the in-place updated state
            bb = done.numel()
            bufs = _GIBuffers(T, HN, Gn, n, m, bb)
        B_ = bufs
        v, D, u, rr, steps = B_.v, B_.D, B_.u, B_.rr, B_.steps
        lam_q, qf = V[0], V[1]
        # 1. slack (signed distance) of every row; elements not mid-step pick the worst
        torch.addcmul(nh, B_.Gk[0], B_.zk[0], out=v)
        for k in range(1, n):
            v.addcmul_(B_.Gk[k], B_.zk[k])
        best = v.amax(0)
        if bb > 256:  # arg-max via an equality mask (see _argmax0)
            am = torch.eq(v, best, out=B_.vm).mul_(w_m).amax(0)
        else:
            am = v.max(0).indices.to(dt)
        newpick = fresh * torch.gt(best, thr, out=B_.f1)
        done.add_(fresh).sub_(newpick)
        qf.addcmul_(newpick, am.sub_(qf))
        idx = torch.add(B_.arb, qf, alpha=bb).long()
        # 2. directions: primal u = H ĝ_q, dual rr = N⁺ ĝ_q (both from HN at once)
        g = B_.Gflat.index_select(1, idx).unbind(0)
        vq = v.take(idx)
        torch.mul(B_.HNk[0], g[0], out=D)
        for k in range(1, n):
            D.addcmul_(B_.HNk[k], g[k])
        den = u.square().sum(0)
        # 3. step length: first multiplier to hit zero (rows 0..n-1) or the full
        #    step (row n; inf when ĝ_q lies in span Ĝ_S); ties prefer the full step
        torch.div(B_.lam.clamp_min(tiny), rr.sub(ftol).clamp_min_(0.0), out=B_.steps_part)
        torch.div(vq.clamp_min_(tiny), torch.gt(den, dtol2, out=B_.f2).mul_(den), out=B_.steps_full)
        t = steps.amin(0)
        jf = torch.eq(steps, t, out=B_.smask).mul_(w_n1).amax(0)
        # a step is taken by running elements with a finite t; the others are done
        # (no step possible: ĝ_q ∈ span Ĝ_S with no multiplier to release, i.e.
        # infeasible, or a degenerate vertex where v_q is rounding noise: the
        # KKT certificate tells the two apart)
        step = torch.lt(t, math.inf, out=B_.f3).mul_(1.0 - done)
        done = 1.0 - step
        ts = t.clamp_max_(fmax).mul_(step)
        B_.T2.addcmul_(ts, D, value=-1.0)  # ẑ −= t u,  λ_S −= t rr
        lam_q.add_(ts)
        add = torch.eq(jf, n, out=B_.f1).mul_(step)
        drop = step.sub_(add)
        free = 1.0 - B_.occ
        torch.eq(free.cumsum(0), 1.0, out=B_.ek).mul_(free)  # first free slot e_k, written into the lower half of EK
        ej = torch.eq(w_n, jf, out=B_.ej)  # slot that hits zero (one-hot; none for a full step)
        # 4. rank-one updates: append ĝ_q (H −= uuᵀ/den, N⁺ += (e_k − rr)uᵀ/den) or
        #    remove slot j (ρ = N⁺_j:  H += ρρᵀ/ρ², N⁺_i −= (N⁺_i·ρ/ρ²) ρ)
        alpha = add / den.clamp_min_(tiny)
        rho = torch.mul(B_.NPs[0], ej[0], out=B_.rho)
        for k in range(1, n):
            rho.addcmul_(B_.NPs[k], ej[k])
        beta = drop / rho.square().sum(0).clamp_min_(tiny)
        coef = torch.mul(B_.NPk[0], B_.rhok[0], out=B_.coef)
        for k in range(1, n):
            coef.addcmul_(B_.NPk[k], B_.rhok[k])
        torch.sub(D, B_.EK, out=B_.A).mul_(alpha)  # [u; rr − e_k]·α
        torch.mul(rho, beta, out=B_.brho)
        coef.mul_(beta)
        HN.addcmul_(B_.A_c, B_.u_r, value=-1.0)  # (views: [2n, 1, bb] × [1, n, bb] outer products)
        B_.H.addcmul_(B_.brho_c, B_.rho_r)
        B_.Np.addcmul_(B_.coef_c, B_.rho_r, value=-1.0)
        # 5. slot bookkeeping on [λ; row; occ]: fill slot k on add, clear slot j on drop
        torch.mul(V, add, out=B_.vals)
        B_.R.addcmul_(B_.ek_v, B_.vals_c)
        torch.sub(B_.one_n, ej.mul_(drop), out=B_.keep)
        B_.R.mul_(B_.keep_v)
        lam_q.mul_(drop)
        fresh = add.clone()
    T, HN, found = write_back(out, ids)
    return _ActiveSet(T[2 * n : 3 * n].round().long(), T[3 * n :], HN[n:], HN[:n], found > 0.5)
