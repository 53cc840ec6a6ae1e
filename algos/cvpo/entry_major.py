"""Small matrices stored entry-major, and CVPO's per-state Gaussians in that layout.

The M-step's per-state algebra is on A x A matrices (A = 2 on nav2d) for
K * B states. Stored as (K, B, A, A), each torch op on them is a batched
product of tiny matrices or an elementwise op over an inner axis of 2, far
slower than their arithmetic. Stored *entry-major*, (A, A, ...) for a matrix
and (A, ...) for a vector, entry (i, j) of every state is one contiguous
block, and a product of small matrices is a broadcast multiply and a sum over
the (short) leading axis. The state axes "..." are any, (K, B) in the learner.
Functions named ``*_entries`` take and give this layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def entry_major_matrices(matrices: torch.Tensor) -> torch.Tensor:
    """(..., A, A) -> (A, A, ...), contiguous."""
    return matrices.movedim((-2, -1), (0, 1)).contiguous()


def entry_major_vectors(vectors: torch.Tensor) -> torch.Tensor:
    """(..., A) -> (A, ...), contiguous."""
    return vectors.movedim(-1, 0).contiguous()


def matmul_entries(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """X Y for entry-major X (A, A, ...) and Y (A, A, ...) or a stack of them (T, A, A, ...)."""
    dims = x.dim()  # [i, j] + the state axes
    return (x.unsqueeze(-dims + 1) * y.unsqueeze(-dims - 1)).sum(dim=-dims)


def matvec_entries(x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """X v for an entry-major (A, A, ...) matrix and (A, ...) vector."""
    return (x * v.unsqueeze(0)).sum(dim=1)


def trace_form_entries(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """tr(X M X^T) = sum_ij (X M)_ij X_ij for entry-major X (A, A, ...) and M (A, A, ...)
    or a stack of them (T, A, A, ...) -> (...) or (T, ...)."""
    dims = x.dim()
    return (matmul_entries(x, m) * x).sum(dim=(-dims, -dims + 1))


def tril_inverse(scale_tril: torch.Tensor) -> torch.Tensor:
    """L^-1 of an entry-major lower-triangular L (A, A, ...) with a nonzero diagonal.

    Forward substitution: row i of X = L^-1 is (e_i - sum_{j<i} L_ij X_j) / L_ii,
    A vectorised steps (differentiable), instead of a LAPACK triangular solve
    per state.
    """
    act_dim = scale_tril.shape[0]
    identity = torch.eye(act_dim, dtype=scale_tril.dtype, device=scale_tril.device)
    extra = (1,) * (scale_tril.dim() - 2)
    rows: list[torch.Tensor] = []
    for i in range(act_dim):
        row = identity[i].view(act_dim, *extra)  # e_i, broadcast over the states
        for j in range(i):
            row = row - scale_tril[i, j] * rows[j]
        rows.append(row / scale_tril[i, i])
    return torch.stack(rows)


@dataclass(frozen=True)
class GaussianEntries:
    """A Gaussian per state, entry-major: mean (A, K, B), L (A, A, K, B), log det L (K, B)."""

    mean: torch.Tensor
    scale_tril: torch.Tensor
    log_det: torch.Tensor

    @classmethod
    def of(cls, mean: torch.Tensor, scale_tril: torch.Tensor) -> GaussianEntries:
        """From a mean (..., A) and a Cholesky factor (..., A, A) stored as usual."""
        log_det = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(dim=-1)
        return cls(entry_major_vectors(mean), entry_major_matrices(scale_tril), log_det)

    def narrow(self, start: int, length: int) -> GaussianEntries:
        """States ``start .. start + length - 1`` of every member (views)."""
        return GaussianEntries(
            self.mean.narrow(-1, start, length),
            self.scale_tril.narrow(-1, start, length),
            self.log_det.narrow(-1, start, length),
        )


def sample_entries(gaussian: GaussianEntries, noise: torch.Tensor) -> list[torch.Tensor]:
    """a = mean + L noise per sample, entry-major (unclipped).

    ``noise`` (K, B, S, A) -> the A action entries, each (K, B, S):
    a_i = mean_i + sum_{j <= i} L_ij noise_j.
    """
    noise = entry_major_vectors(noise)  # (A, K, B, S)
    act_dim = noise.shape[0]
    entries = []
    for i in range(act_dim):
        entry = torch.addcmul(
            gaussian.mean[i].unsqueeze(-1), gaussian.scale_tril[i, 0].unsqueeze(-1), noise[0]
        )
        for j in range(1, i + 1):
            entry.addcmul_(gaussian.scale_tril[i, j].unsqueeze(-1), noise[j])
        entries.append(entry)
    return entries


def weighted_statistics_entries(
    weights: torch.Tensor, actions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The q-weighted mean and covariance of the S samples per state, entry-major.

    ``weights`` (..., S) rows summing to 1, ``actions`` (A, ..., S) -> a_bar (A, ...)
    and C = sum_j q_j (a_j - a_bar)(a_j - a_bar)^T (A, A, ...).
    """
    weighted_mean = (weights * actions).sum(dim=-1)  # (A, ...)
    centred = actions - weighted_mean.unsqueeze(-1)  # (A, ..., S)
    weighted_covariance = (weights * centred.unsqueeze(1) * centred.unsqueeze(0)).sum(dim=-1)
    return weighted_mean, weighted_covariance
