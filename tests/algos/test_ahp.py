"""AHP (SPEC 4.2, u1): weights by both methods and the consistency ratio, against independent computations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from algos.common.ahp import (
    RANDOM_INDEX,
    AHPResult,
    ahp_weights,
    check_comparison_matrix,
    consistency,
    eigenvector_weights,
    geometric_mean_weights,
    principal_eigenpair,
    random_index,
)
from algos.ds_ahp_sac import SPEC_COMPARISON_MATRIX
from suite.errors import ConfigError

# Written out here again, from SPEC 4.2, so the test does not trust the module's copy.
SPEC_MATRIX = [
    [1, 3, 1 / 5, 1 / 7],
    [1 / 3, 1, 1 / 7, 1 / 9],
    [5, 7, 1, 1 / 3],
    [7, 9, 3, 1],
]


def _geometric_mean_by_loop(matrix) -> list[float]:
    n = len(matrix)
    products = []
    for row in matrix:
        product = 1.0
        for value in row:
            product *= value
        products.append(product ** (1.0 / n))
    total = sum(products)
    return [value / total for value in products]


def _power_iteration(matrix, iterations: int = 500) -> tuple[float, np.ndarray]:
    """lambda_max and its eigenvector (sum 1) by power iteration, independent of numpy.linalg.eig."""
    array = np.array(matrix, dtype=np.float64)
    vector = np.ones(len(array)) / len(array)
    for _ in range(iterations):
        product = array @ vector
        vector = product / product.sum()
    lambda_max = float(np.mean((array @ vector) / vector))
    return lambda_max, vector


def _consistent_matrix(priorities) -> np.ndarray:
    """a_ij = w_i / w_j: perfectly consistent (lambda_max = n, CR = 0)."""
    priorities = np.asarray(priorities, dtype=np.float64)
    return priorities[:, None] / priorities[None, :]


def test_spec_matrix_in_the_algorithm_is_the_spec_matrix():
    np.testing.assert_allclose(
        np.array(SPEC_COMPARISON_MATRIX), np.array(SPEC_MATRIX), rtol=0, atol=0
    )


def test_spec_matrix_weights_and_consistency_against_independent_computations():
    result = ahp_weights(SPEC_MATRIX)
    assert isinstance(result, AHPResult) and result.method == "geometric-mean"
    np.testing.assert_allclose(result.weights, _geometric_mean_by_loop(SPEC_MATRIX), rtol=1e-12)
    assert result.weights.sum() == pytest.approx(1.0, abs=1e-12)

    lambda_power, vector_power = _power_iteration(SPEC_MATRIX)
    eigenvalues = np.linalg.eigvals(np.array(SPEC_MATRIX))
    lambda_numpy = float(eigenvalues[np.argmax(np.abs(eigenvalues))].real)  # largest modulus
    assert result.lambda_max == pytest.approx(lambda_power, rel=1e-10)
    assert result.lambda_max == pytest.approx(lambda_numpy, rel=1e-10)
    n = 4
    ci = (lambda_power - n) / (n - 1)
    assert result.ci == pytest.approx(ci, rel=1e-9)
    assert result.cr == pytest.approx(ci / 0.90, rel=1e-9)  # RI(4) = 0.90 (SPEC 4.2)
    assert 0.0 < result.cr < 0.1  # the study's matrix is acceptable but not perfectly consistent
    np.testing.assert_allclose(eigenvector_weights(SPEC_MATRIX), vector_power, rtol=1e-9)

    # Tier D is the most urgent, then C, A, B, as the judgements say.
    assert list(np.argsort(-result.weights)) == [3, 2, 0, 1]


def test_eigenvector_method_result():
    result = ahp_weights(SPEC_MATRIX, method="eigenvector")
    _, vector_power = _power_iteration(SPEC_MATRIX)
    np.testing.assert_allclose(result.weights, vector_power, rtol=1e-9)
    assert result.method == "eigenvector"
    with pytest.raises(ConfigError, match="unknown AHP method"):
        ahp_weights(SPEC_MATRIX, method="arithmetic")


def test_the_two_methods_agree_closely_on_a_near_consistent_matrix_and_exactly_on_a_consistent_one():
    gm, ev = geometric_mean_weights(SPEC_MATRIX), eigenvector_weights(SPEC_MATRIX)
    assert np.max(np.abs(gm - ev)) < 2e-3  # CR = 0.06: close, not equal
    assert np.max(np.abs(gm - ev)) > 1e-6

    priorities = np.array([0.1, 0.05, 0.3, 0.55])
    matrix = _consistent_matrix(priorities)
    np.testing.assert_allclose(geometric_mean_weights(matrix), priorities, rtol=1e-12)
    np.testing.assert_allclose(eigenvector_weights(matrix), priorities, rtol=1e-10)
    lambda_max, ci, cr = consistency(matrix)
    assert lambda_max == pytest.approx(4.0, abs=1e-10)
    assert ci == pytest.approx(0.0, abs=1e-10) and cr == pytest.approx(0.0, abs=1e-10)


def test_lambda_max_is_at_least_n_for_positive_reciprocal_matrices():
    rng = np.random.default_rng(0)
    scale = np.array([1 / 9, 1 / 7, 1 / 5, 1 / 3, 1, 3, 5, 7, 9])
    for n in range(3, 8):
        matrix = np.ones((n, n))
        for i, j in itertools.combinations(range(n), 2):
            matrix[i, j] = rng.choice(scale)
            matrix[j, i] = 1.0 / matrix[i, j]
        lambda_max, vector = principal_eigenpair(matrix)
        assert lambda_max >= n - 1e-9
        assert np.all(vector > 0)
        assert lambda_max == pytest.approx(_power_iteration(matrix)[0], rel=1e-8)


def test_a_perturbed_matrix_with_the_same_ordering_keeps_the_ordering_of_weights():
    base = ahp_weights(SPEC_MATRIX).weights
    # The study's matrix sweep (SPEC 5, `matrix`): same ordering of judgements, other strengths.
    perturbed = [
        [1, 2, 1 / 4, 1 / 6],
        [1 / 2, 1, 1 / 6, 1 / 8],
        [4, 6, 1, 1 / 2],
        [6, 8, 2, 1],
    ]
    result = ahp_weights(perturbed)
    assert result.cr < 0.1
    assert list(np.argsort(result.weights)) == list(np.argsort(base))
    assert not np.allclose(result.weights, base)


def test_random_index_table():
    assert random_index(4) == 0.90
    assert all(n in RANDOM_INDEX for n in range(1, 11))
    assert random_index(1) == random_index(2) == 0.0
    assert all(RANDOM_INDEX[n] > 0 for n in range(3, 11))
    with pytest.raises(ConfigError, match="no random index"):
        random_index(30)


def test_small_matrices_have_cr_zero():
    assert ahp_weights([[1.0]]).cr == 0.0
    result = ahp_weights([[1.0, 4.0], [0.25, 1.0]])
    assert result.cr == 0.0
    np.testing.assert_allclose(result.weights, [0.8, 0.2], rtol=1e-12)


def test_a_non_reciprocal_matrix_is_refused_with_its_cr():
    matrix = [row[:] for row in SPEC_MATRIX]
    matrix[0][1] = 2.0  # a_10 is still 1/3
    with pytest.raises(ConfigError, match=r"not reciprocal.*a\[0\]\[1\] = 2.*CR is \d\.\d{4}"):
        ahp_weights(matrix)


def test_a_matrix_without_a_unit_diagonal_is_refused():
    matrix = [row[:] for row in SPEC_MATRIX]
    matrix[2][2] = 2.0
    with pytest.raises(ConfigError, match=r"unit diagonal.*\(2, 2\).*CR is"):
        ahp_weights(matrix)


@pytest.mark.parametrize("bad", [0.0, -3.0])
def test_a_non_positive_matrix_is_refused(bad):
    matrix = [row[:] for row in SPEC_MATRIX]
    matrix[0][1] = bad
    with pytest.raises(ConfigError, match=r"must be positive.*\(0, 1\).*CR is undefined"):
        ahp_weights(matrix)


@pytest.mark.parametrize(
    "bad", [[[1, 2, 3], [0.5, 1, 2]], [1, 2, 3], [[1, math.nan], [1, 1]], "abc"]
)
def test_a_non_square_or_non_numeric_matrix_is_refused(bad):
    with pytest.raises(ConfigError, match="comparison matrix.*CR is undefined"):
        ahp_weights(bad)


def test_an_inconsistent_matrix_is_refused_with_its_cr():
    # Reciprocal, but circular: A > B, B > C, C > A, strongly.
    matrix = [
        [1, 9, 1 / 9, 1],
        [1 / 9, 1, 9, 1],
        [9, 1 / 9, 1, 1],
        [1, 1, 1, 1],
    ]
    lambda_power, _ = _power_iteration(matrix, iterations=5000)
    cr = (lambda_power - 4) / 3 / 0.90
    assert cr >= 0.1
    with pytest.raises(ConfigError, match=rf"too inconsistent: CR = {cr:.4f} >= 0\.1"):
        ahp_weights(matrix)


def test_the_cr_threshold_is_strict_and_configurable():
    cr = ahp_weights(SPEC_MATRIX).cr
    with pytest.raises(ConfigError, match="too inconsistent"):
        ahp_weights(SPEC_MATRIX, max_cr=cr)  # CR >= threshold is refused
    assert ahp_weights(SPEC_MATRIX, max_cr=cr + 1e-9).cr == cr


def test_entries_rounded_to_a_few_digits_still_count_as_reciprocal():
    rounded = [[round(value, 3) for value in row] for row in SPEC_MATRIX]  # 1/7 -> 0.143
    check_comparison_matrix(rounded)
    with pytest.raises(ConfigError, match="not reciprocal"):
        check_comparison_matrix(rounded, tolerance=1e-6)


def test_result_weights_are_read_only():
    result = ahp_weights(SPEC_MATRIX)
    with pytest.raises(ValueError):
        result.weights[0] = 1.0
