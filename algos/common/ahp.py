"""The Analytic Hierarchy Process (Saaty): weights and consistency of a pairwise comparison matrix.

Used by DS-AHP-SAC (SPEC 4.2) for u1, the safety-urgency scores of the four
replay tiers. For an n x n positive reciprocal matrix A (a_ij = how much more
important item i is than item j, a_ji = 1 / a_ij, a_ii = 1):

    geometric mean   g_i = (prod_j a_ij)^(1/n),       w_i = g_i / sum_k g_k
    eigenvector      A w = lambda_max w,  w > 0,      w_i normalised to sum 1
    consistency      CI = (lambda_max - n) / (n - 1),  CR = CI / RI(n)

lambda_max is the principal (Perron) eigenvalue of A: real, positive and at
least n, with equality exactly when A is perfectly consistent (a_ij a_jk =
a_ik for all i, j, k), in which case both methods give the same weights.
RI(n) is Saaty's random index, the mean CI of random reciprocal matrices of
size n (:data:`RANDOM_INDEX`). For n <= 2 every reciprocal matrix is
consistent (RI = 0) and CR is 0 by convention. A matrix with CR >= 0.1 is too
inconsistent to use (Saaty's rule, SPEC 4.2).

Everything is computed from the matrix given; no weights or CR are looked up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from suite.errors import ConfigError

# Saaty's random index RI(n) for n = 1..15 (Saaty 1980, "The Analytic Hierarchy
# Process", table 1.7 extended): the average consistency index of randomly
# generated reciprocal matrices with entries from the 1/9..9 scale.
RANDOM_INDEX: dict[int, float] = {
    1: 0.0,
    2: 0.0,
    3: 0.58,
    4: 0.90,
    5: 1.12,
    6: 1.24,
    7: 1.32,
    8: 1.41,
    9: 1.45,
    10: 1.49,
    11: 1.51,
    12: 1.48,
    13: 1.56,
    14: 1.57,
    15: 1.59,
}

MAX_CONSISTENCY_RATIO = 0.1  # Saaty's acceptance threshold: CR must be below it

# [ours] Entries given to a few digits (1/3 written 0.333) must still count as
# reciprocal: a_ij * a_ji and a_ii may differ from 1 by this much, relatively.
RECIPROCAL_TOLERANCE = 1e-2

METHODS = ("geometric-mean", "eigenvector")

Matrix = Sequence[Sequence[float]] | np.ndarray


@dataclass(frozen=True)
class AHPResult:
    """The weights of a comparison matrix and its consistency."""

    weights: np.ndarray  # (n,) positive, sum 1, by ``method``
    lambda_max: float  # principal eigenvalue of the matrix
    ci: float  # consistency index (lambda_max - n) / (n - 1)
    cr: float  # consistency ratio CI / RI(n); 0 for n <= 2
    method: str  # "geometric-mean" or "eigenvector"

    def __post_init__(self) -> None:
        weights = np.array(self.weights, dtype=np.float64)  # a private copy, read-only
        weights.setflags(write=False)
        object.__setattr__(self, "weights", weights)


def as_matrix(matrix: Matrix) -> np.ndarray:
    """``matrix`` as a float64 (n, n) array; anything that is not square and finite is refused."""
    try:
        array = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"comparison matrix is not a numeric table: {error}") from None
    if array.ndim != 2 or array.shape[0] != array.shape[1] or array.shape[0] == 0:
        raise ConfigError(
            f"comparison matrix must be square (n x n, n >= 1), got shape {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ConfigError("comparison matrix has non-finite entries")
    return array


def geometric_mean_weights(matrix: Matrix) -> np.ndarray:
    """w_i = (prod_j a_ij)^(1/n) / sum_k (prod_j a_kj)^(1/n), (n,).

    Computed in log space, exp(mean_j log a_ij), so that large matrices
    neither overflow nor underflow. Entries must be positive.
    """
    array = as_matrix(matrix)
    row_geometric_means = np.exp(np.log(array).mean(axis=1))  # (n,)
    return row_geometric_means / row_geometric_means.sum()


def principal_eigenpair(matrix: Matrix) -> tuple[float, np.ndarray]:
    """lambda_max and its eigenvector normalised to sum 1, (n,).

    By Perron-Frobenius a positive matrix has a simple real eigenvalue of
    largest modulus with a strictly positive eigenvector; ``numpy.linalg.eig``
    returns it among complex pairs, so it is picked by the largest real part
    and the (real) vector's sign is fixed by normalising it to sum 1.
    """
    array = as_matrix(matrix)
    eigenvalues, eigenvectors = np.linalg.eig(array)
    index = int(np.argmax(eigenvalues.real))
    vector = eigenvectors[:, index].real  # (n,)
    return float(eigenvalues[index].real), vector / vector.sum()


def eigenvector_weights(matrix: Matrix) -> np.ndarray:
    """The principal right eigenvector, normalised to sum 1, (n,)."""
    return principal_eigenpair(matrix)[1]


def random_index(n: int) -> float:
    """Saaty's RI(n); sizes beyond the table are refused."""
    if n not in RANDOM_INDEX:
        raise ConfigError(
            f"no random index for a {n} x {n} comparison matrix; sizes 1..{max(RANDOM_INDEX)} are supported"
        )
    return RANDOM_INDEX[n]


def consistency(matrix: Matrix) -> tuple[float, float, float]:
    """(lambda_max, CI, CR) of ``matrix``. CR = 0 for n <= 2, where RI = 0."""
    array = as_matrix(matrix)
    n = array.shape[0]
    lambda_max, _ = principal_eigenpair(array)
    if n <= 2:
        return lambda_max, 0.0, 0.0
    ci = (lambda_max - n) / (n - 1)
    return lambda_max, ci, ci / random_index(n)


def check_comparison_matrix(
    matrix: Matrix, *, tolerance: float = RECIPROCAL_TOLERANCE
) -> np.ndarray:
    """The matrix as an array if it is a square, positive, reciprocal matrix with a unit diagonal.

    Otherwise a :class:`ConfigError` names the first problem found (the
    consistency ratio is not checked here; see :func:`ahp_weights`).
    """
    array = as_matrix(matrix)
    if np.any(array <= 0):
        row, column = np.argwhere(array <= 0)[0]
        raise ConfigError(
            f"comparison matrix must be positive; entry ({row}, {column}) is {array[row, column]:g}"
        )
    diagonal_error = np.abs(np.diag(array) - 1.0)
    if np.any(diagonal_error > tolerance):
        index = int(np.argmax(diagonal_error))
        raise ConfigError(
            f"comparison matrix needs a unit diagonal; entry ({index}, {index}) is {array[index, index]:g}"
        )
    reciprocal_error = np.abs(array * array.T - 1.0)  # a_ij * a_ji - 1, symmetric
    if np.any(reciprocal_error > tolerance):
        row, column = np.unravel_index(int(np.argmax(reciprocal_error)), array.shape)
        raise ConfigError(
            f"comparison matrix is not reciprocal: a[{row}][{column}] = {array[row, column]:g} but "
            f"a[{column}][{row}] = {array[column, row]:g}, not {1.0 / array[row, column]:g} "
            f"(tolerance {tolerance:g} on a_ij * a_ji = 1)"
        )
    return array


def ahp_weights(
    matrix: Matrix,
    *,
    method: str = "geometric-mean",
    max_cr: float = MAX_CONSISTENCY_RATIO,
    tolerance: float = RECIPROCAL_TOLERANCE,
) -> AHPResult:
    """Validate ``matrix``, compute its weights by ``method`` and its consistency.

    A matrix that is not square, positive and reciprocal with a unit diagonal,
    or whose CR is ``max_cr`` or more, is refused with a :class:`ConfigError`
    whose message names the problem and gives the CR (where it can be computed).
    """
    if method not in METHODS:
        raise ConfigError(f"unknown AHP method {method!r}; choose one of {', '.join(METHODS)}")
    try:
        array = as_matrix(matrix)
    except ConfigError as error:
        raise ConfigError(f"{error}; its CR is undefined") from None
    try:
        check_comparison_matrix(array, tolerance=tolerance)
    except ConfigError as error:
        raise ConfigError(f"{error}{_cr_note(array)}") from None
    lambda_max, ci, cr = consistency(array)
    if cr >= max_cr:
        raise ConfigError(
            f"comparison matrix is too inconsistent: CR = {cr:.4f} >= {max_cr:g} "
            f"(lambda_max = {lambda_max:.4f}, CI = {ci:.4f}, RI = {random_index(array.shape[0]):.2f}); "
            "revise the pairwise judgements so that a_ij * a_jk is closer to a_ik"
        )
    weights = (
        geometric_mean_weights(array) if method == "geometric-mean" else eigenvector_weights(array)
    )
    return AHPResult(weights=weights, lambda_max=lambda_max, ci=ci, cr=cr, method=method)


def _cr_note(array: np.ndarray) -> str:
    """'; its CR is x' for a refused matrix where the CR is defined (positive entries)."""
    if np.any(array <= 0):
        return "; its CR is undefined (it needs a positive matrix)"
    if array.shape[0] not in RANDOM_INDEX:
        return f"; its CR is undefined (no random index for n = {array.shape[0]})"
    _, _, cr = consistency(array)
    return f"; its CR is {cr:.4f}"
