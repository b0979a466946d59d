"""Whitening: the change of variables that turns the QP into a Euclidean projection.

With Q = L Lᵀ (Cholesky) put ẑ = Lᵀ z, Ĝ = G L⁻ᵀ and ẑ₀ = −L⁻¹ p.  Then

    ½ zᵀ Q z + pᵀ z = ½ ‖ẑ − ẑ₀‖² + const,      G z ≤ h  ⇔  Ĝ ẑ ≤ h,

so the QP is the projection of ẑ₀ onto the polytope {ẑ : Ĝ ẑ ≤ h}.  Diagonal
Q (L⁻¹ = diag(Q_ii^−½)) and one Q shared by the whole batch are detected and
whitened with one multiply or one small GEMM; a batch of distinct Q is
factorised by an unrolled Cholesky over the batch.  A Q that is not
symmetric positive definite (a failed or nearly singular factorisation) is
rejected here.
"""

from __future__ import annotations

import torch

from safe_torchrl.safety._qp._tolerances import _eps


def _chol_inv_batched(A: torch.Tensor):
    """Unrolled Cholesky of A [n, n, b]; returns (L⁻¹ [n, n, b], min pivot/diag [b]).

    torch.linalg makes one LAPACK call per matrix, whose overhead for 3×3 / 4×4
    matrices costs far more than these few element-wise ops over the batch.
    """
    n = A.shape[0]
    tiny = torch.finfo(A.dtype).tiny
    L = [[None] * n for _ in range(n)]
    ratio = None
    for j in range(n):
        d = A[j, j] - sum((L[j][k] ** 2 for k in range(j)), torch.zeros_like(A[j, j]))
        rj = d / A[j, j].abs().clamp_min(tiny)
        ratio = rj if ratio is None else torch.minimum(ratio, rj)
        L[j][j] = d.clamp_min(tiny).sqrt()
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), torch.zeros_like(d))) / L[j][j]
    Li = [[torch.zeros_like(A[0, 0]) for _ in range(n)] for _ in range(n)]
    for j in range(n):
        Li[j][j] = 1.0 / L[j][j]
        for i in range(j + 1, n):
            Li[i][j] = -sum(L[i][k] * Li[k][j] for k in range(j, i)) / L[i][i]
    return torch.stack([torch.stack(row) for row in Li]), ratio


class _Whitening:
    """Maps between z and ẑ = Lᵀz for Q = L Lᵀ, on batch-last tensors [n, ..., b].

    Stores ``s`` (diagonal Q, L⁻¹ = diag(s)) or ``Linv``; either has no batch
    axis (one Q shared by the whole batch) or a trailing batch axis ``b``.
    """

    def __init__(self, Qw: torch.Tensor, diagonal: bool, shared: bool):
        self.diagonal, self.shared = diagonal, shared
        n = Qw.shape[0]
        eps, tiny = _eps(Qw.dtype), torch.finfo(Qw.dtype).tiny
        self.s = self.Linv = None
        if diagonal:
            d = torch.diagonal(Qw, dim1=0, dim2=1).T if not shared else torch.diagonal(Qw)
            bad = (d <= 0).any()
            self.s = d.clamp_min(tiny).rsqrt()  # [n] or [n, b]
        elif shared:
            L, info = torch.linalg.cholesky_ex(Qw)
            d = torch.diagonal(L) ** 2
            bad = (info != 0) | (d <= 8 * n * eps * torch.diagonal(Qw).abs()).any()
            self.Linv = torch.linalg.solve_triangular(L, torch.eye(n, dtype=Qw.dtype, device=Qw.device), upper=False)
        else:
            self.Linv, ratio = _chol_inv_batched(Qw)
            bad = (ratio <= 8 * n * eps).any()
        if bool(bad):
            raise ValueError("Q must be symmetric positive definite (Cholesky factorisation failed)")

    def _view(self, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        """Reshape a per-coordinate factor [n] / [n, b] to broadcast against X [n, ..., b]."""
        if self.shared:
            return t.view((t.shape[0],) + (1,) * (X.dim() - 1))
        return t.view((t.shape[0],) + (1,) * (X.dim() - 2) + (t.shape[-1],))

    def _apply(self, Li: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        if self.shared:  # one small GEMM
            return (Li @ X.reshape(X.shape[0], -1)).reshape(X.shape)
        n = X.shape[0]
        shape = (1,) * (X.dim() - 2) + (X.shape[-1],)
        return torch.stack([sum(Li[k, l].view(shape) * X[l] for l in range(n)) for k in range(n)])

    def inv_l(self, X: torch.Tensor) -> torch.Tensor:
        """L⁻¹ X (acting on the leading axis)."""
        return X * self._view(self.s, X) if self.diagonal else self._apply(self.Linv, X)

    def inv_lt(self, X: torch.Tensor) -> torch.Tensor:
        """L⁻ᵀ X (acting on the leading axis)."""
        return X * self._view(self.s, X) if self.diagonal else self._apply(self.Linv.transpose(0, 1), X)

    def select(self, idx: torch.Tensor) -> "_Whitening":
        if self.shared:
            return self
        sub = object.__new__(_Whitening)
        sub.diagonal, sub.shared = self.diagonal, self.shared
        sub.s = self.s[..., idx] if self.s is not None else None
        sub.Linv = self.Linv[..., idx] if self.Linv is not None else None
        return sub
