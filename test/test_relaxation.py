"""The moment relaxation's data-independent structure (Prop. 9 reduced, its Stiefel variant
over the two rows of R weak perspective sees, Prop. 6 full), its objective vector, and the
lower bound that must be valid for any dual vector."""
from math import comb

import numpy as np
import pytest
import scs

from shape_estimator import NormalizedProblem, ShapeProblem
from shape_estimator.local import multistart
from shape_estimator.relaxation import MomentRelaxation, so3_constraints
from shape_estimator.rotations import random_rotation


def _problem(num_shapes, seed, num_points=15, alpha=0.2, sx=1.2, sy=0.9, prior_weight=0.0):
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(num_shapes, num_points, 3))
    keypoints = rng.normal(size=(num_points, 2)) * 30.0 + 100.0
    weights = rng.uniform(0.2, 3.0, size=num_points)
    weights[0] = 0.0
    problem = ShapeProblem.create(keypoints, basis, weights, alpha=alpha, sx=sx, sy=sy, prior_weight=prior_weight,
                                  prior_mean=rng.uniform(0.5, 2.0, num_shapes))
    return NormalizedProblem.from_problem(problem)


VARIANTS = {'reduced': dict(), 'stiefel': dict(stiefel=True), 'full': dict(full=True)}


def _relaxation(num_shapes, variant):
    return MomentRelaxation(num_shapes, **VARIANTS[variant])


def _rotation_variables(rotation, variant):
    """vec(R) column-major (Prop. 9), or its first two rows only (the Stiefel variant)."""
    r = rotation.reshape(9, order='F')
    return r[[j for j in range(9) if j % 3 != 2]] if variant == 'stiefel' else r


def _reduced_basis_vector(coefficients, rotation, variant='reduced'):
    """m2(x) = [1, c, r, c (x) r] of Prop. 9 (r of the variant)."""
    r = _rotation_variables(rotation, variant)
    return np.concatenate([[1.0], coefficients, r, np.kron(coefficients, r)])


def _svec_blocks(relaxation, vector):
    """The conic slack s = b - A y split into the equality block and the PSD matrices."""
    slack = relaxation.b - relaxation.A @ vector
    equalities, matrices = relaxation.split_dual(slack)   # same svec layout for slacks and duals
    return equalities, matrices


@pytest.mark.parametrize('num_shapes', [1, 2, 3, 5, 10])
def test_reduced_sizes_match_prop_9(num_shapes):
    relaxation = MomentRelaxation(num_shapes)
    assert relaxation.num_moments == 55 * (1 + num_shapes + num_shapes * (num_shapes + 1) // 2)
    assert relaxation.psd_sizes == [10 * num_shapes + 10] + [10] * (2 * num_shapes)
    assert len(relaxation.multiplier_basis) == comb(num_shapes + 2, 2)          # N'_lambda
    assert relaxation.num_equalities == 15 * comb(num_shapes + 2, 2) + 1
    assert relaxation.A.shape == (relaxation.num_equalities
                                  + sum(n * (n + 1) // 2 for n in relaxation.psd_sizes), relaxation.num_moments)


@pytest.mark.parametrize('num_shapes', [1, 2, 5, 10])
def test_stiefel_sizes(num_shapes):
    """Basis [1, c, r', c (x) r'] over the 6 entries r' of the first two rows of R: 7K + 7;
    moments c^a r'^b with |a|, |b| <= 2: 28 (1 + K + K(K+1)/2); 3 Stiefel equalities."""
    relaxation = MomentRelaxation(num_shapes, stiefel=True)
    assert relaxation.num_moments == 28 * (1 + num_shapes + num_shapes * (num_shapes + 1) // 2)
    assert relaxation.psd_sizes == [7 * num_shapes + 7] + [7] * (2 * num_shapes)
    assert relaxation.num_equalities == 3 * comb(num_shapes + 2, 2) + 1


@pytest.mark.parametrize('num_shapes', [1, 2, 5])
def test_full_sizes_match_prop_6(num_shapes):
    relaxation = MomentRelaxation(num_shapes, full=True)
    variables = num_shapes + 9
    assert relaxation.num_moments == comb(variables + 4, 4)                      # all monomials of degree <= 4
    assert relaxation.psd_sizes == [comb(num_shapes + 11, 2)] + [num_shapes + 10] * (2 * num_shapes)
    assert relaxation.num_equalities == 15 * comb(num_shapes + 11, 2) + 1


def test_equalities_have_full_row_rank_at_k5():
    relaxation = MomentRelaxation(5)
    rows = relaxation.A[:relaxation.num_equalities].toarray()
    assert rows.shape[0] == 316
    assert np.linalg.matrix_rank(rows) == 316


def test_so3_constraints_vanish_exactly_on_rotations():
    rng = np.random.default_rng(0)
    rotation = random_rotation(rng)
    x = np.concatenate([rng.uniform(size=2), rotation.reshape(9, order='F')])
    for poly in so3_constraints(2):
        value = sum(coef * np.prod(x[list(m)]) for coef, m in poly)
        assert abs(value) < 1e-14
    reflection = rotation @ np.diag([1.0, 1.0, -1.0])   # orthogonal, det -1: violates h_7..15
    x[2:] = reflection.reshape(9, order='F')
    assert max(abs(sum(coef * np.prod(x[list(m)]) for coef, m in poly)) for poly in so3_constraints(2)) > 0.1


@pytest.mark.parametrize('variant', sorted(VARIANTS))
@pytest.mark.parametrize('num_shapes', [1, 3, 5])
@pytest.mark.parametrize('prior_weight', [0.0, 40.0])
def test_objective_vector_reproduces_f_on_rank_one_moments(num_shapes, variant, prior_weight):
    relaxation = _relaxation(num_shapes, variant)
    rng = np.random.default_rng(num_shapes)
    normalized = _problem(num_shapes, seed=num_shapes, prior_weight=prior_weight)
    assert (normalized.prior_weight is not None) == (prior_weight > 0)
    q = relaxation.objective_vector(normalized)
    for _ in range(5):
        coefficients, rotation = rng.uniform(0, 2.0, num_shapes), random_rotation(rng)
        expected = normalized.objective(rotation, coefficients)
        value = q @ relaxation.moment_vector(coefficients, rotation)
        assert value == pytest.approx(expected, rel=1e-12, abs=1e-14 * abs(q).max())


@pytest.mark.parametrize('variant', sorted(VARIANTS))
@pytest.mark.parametrize('num_shapes', [1, 3, 5])
def test_objective_gram_dual_is_the_trivial_certificate(num_shapes, variant):
    """Y_M = the Gram matrix of eq. (12)'s residuals (and of the shape prior's): dual feasible
    up to round-off, value 0, PSD without the lasso term, and m(x)^T Y_M m(x) = f_n(x) at
    random points."""
    relaxation = _relaxation(num_shapes, variant)
    rng = np.random.default_rng(10 + num_shapes)
    for alpha, prior_weight in ((0.0, 0.0), (0.2, 0.0), (0.0, 40.0)):
        normalized = _problem(num_shapes, seed=num_shapes, alpha=alpha, prior_weight=prior_weight)
        q = relaxation.objective_vector(normalized)
        dual = relaxation.objective_gram_dual(normalized)
        assert np.abs(relaxation.A.T @ dual + q).max() <= 1e-12 * np.abs(q).max()
        assert -relaxation.b @ dual == 0.0
        _, matrices = relaxation.split_dual(dual)
        assert all(np.all(Y == 0.0) for Y in matrices[1:])
        gram = matrices[0]
        smallest = np.linalg.eigvalsh(gram)[0]
        if alpha == 0.0:
            assert smallest >= -1e-12 * np.abs(gram).max()
            # the valid bound of the trivial certificate is 0 (up to round-off)
            assert abs(relaxation.valid_lower_bound(q, dual)) <= 1e-9 * q[0]
        else:
            assert smallest < 0.0     # the lasso entries on (1, c_k) break the PSD property
        for _ in range(3):
            coefficients, rotation = rng.uniform(0, 2.0, num_shapes), random_rotation(rng)
            moments = relaxation.moment_vector(coefficients, rotation)
            basis_vector = moments[[relaxation.index[m] for m in relaxation.moment_basis]]
            assert basis_vector @ gram @ basis_vector == pytest.approx(normalized.objective(rotation, coefficients),
                                                                        rel=1e-10)


@pytest.mark.parametrize('variant', ['reduced', 'stiefel'])
@pytest.mark.parametrize('num_shapes', [1, 4])
def test_rank_one_moments_are_feasible_and_the_blocks_are_the_right_outer_products(num_shapes, variant):
    """For 0 <= c <= 1 and R in SO(3): the equalities hold, M = m2 m2^T, and the localizing
    matrices are c_k [1, r][1, r]^T and (1 - c_k^2) [1, r][1, r]^T."""
    relaxation = _relaxation(num_shapes, variant)
    rng = np.random.default_rng(7)
    coefficients, rotation = rng.uniform(0, 1, num_shapes), random_rotation(rng)
    y = relaxation.moment_vector(coefficients, rotation)
    equalities, matrices = _svec_blocks(relaxation, y)
    np.testing.assert_allclose(equalities, 0.0, atol=1e-13)
    m2 = _reduced_basis_vector(coefficients, rotation, variant)
    np.testing.assert_allclose(matrices[0], np.outer(m2, m2), atol=1e-13)
    np.testing.assert_allclose(relaxation.moment_matrix(y), np.outer(m2, m2), atol=1e-13)
    b1 = np.concatenate([[1.0], _rotation_variables(rotation, variant)])
    for k in range(num_shapes):
        np.testing.assert_allclose(matrices[1 + k], coefficients[k] * np.outer(b1, b1), atol=1e-13)
        np.testing.assert_allclose(matrices[1 + num_shapes + k], (1 - coefficients[k] ** 2) * np.outer(b1, b1),
                                   atol=1e-13)
    # the trace bounds are reached when every c_k = 1 (tr M) or c_k = 1 (tr L(c_k))
    y_top = relaxation.moment_vector(np.ones(num_shapes), rotation)
    _, top = _svec_blocks(relaxation, y_top)
    assert np.trace(top[0]) == pytest.approx(relaxation.moment_trace_bound, rel=1e-12)
    assert np.trace(top[1]) == pytest.approx(relaxation.localizing_trace_bound, rel=1e-12)
    assert np.trace(matrices[0]) <= relaxation.moment_trace_bound
    # rounding's projection recovers the rotation from its entries (Prop. 7, proj_h)
    np.testing.assert_allclose(relaxation.rotation_from_entries(_rotation_variables(rotation, variant)), rotation,
                               atol=1e-12)


def test_full_rank_one_moments_are_feasible_within_trace_bounds():
    relaxation = MomentRelaxation(2, full=True)
    rng = np.random.default_rng(8)
    for _ in range(5):
        y = relaxation.moment_vector(rng.uniform(0, 1, 2), random_rotation(rng))
        equalities, matrices = _svec_blocks(relaxation, y)
        np.testing.assert_allclose(equalities, 0.0, atol=1e-13)
        assert min(np.linalg.eigvalsh(m)[0] for m in matrices) > -1e-12
        assert np.trace(matrices[0]) <= relaxation.moment_trace_bound + 1e-12
        assert max(np.trace(m) for m in matrices[1:]) <= relaxation.localizing_trace_bound + 1e-12


@pytest.mark.parametrize('variant', sorted(VARIANTS))
def test_lower_bound_is_valid_for_arbitrary_dual_vectors(variant):
    """valid_lower_bound(q, d) <= q . m(x) for feasible points x and ANY d (random, huge, zero)."""
    num_shapes = 2
    relaxation = _relaxation(num_shapes, variant)
    rng = np.random.default_rng(9)
    q = relaxation.objective_vector(_problem(num_shapes, seed=10))
    points = [(rng.uniform(0, 1, num_shapes), random_rotation(rng)) for _ in range(30)]
    points += [(np.ones(num_shapes), random_rotation(rng)), (np.zeros(num_shapes), np.eye(3))]
    values = np.array([q @ relaxation.moment_vector(c, R) for c, R in points])
    duals = [np.zeros(relaxation.A.shape[0])]
    duals += [rng.normal(size=relaxation.A.shape[0]) * scale for scale in (1e-3, 1.0, 100.0)]
    for dual in duals:
        bound = relaxation.valid_lower_bound(q, dual)
        assert np.isfinite(bound)
        assert bound <= values.min() + 1e-10 * abs(bound), (bound, values.min())


@pytest.fixture(scope='module', params=sorted(VARIANTS))
def converged(request):
    """A K = 2 problem solved accurately by SCS, and the best point a local multistart finds in
    the box 0 <= c_n <= 1 (an upper bound on the relaxation's value)."""
    relaxation = _relaxation(2, request.param)
    normalized = _problem(2, seed=11, num_points=30, alpha=0.0)
    q = relaxation.objective_vector(normalized)
    solver = scs.SCS(dict(A=relaxation.A, b=relaxation.b, c=q), relaxation.cone,
                     eps_abs=1e-9, eps_rel=1e-9, max_iters=50000, verbose=False)
    solution = solver.solve()
    best = multistart(normalized, 10, np.random.default_rng(0), upper=1.0)
    return relaxation, q, solution, best


def test_lower_bound_from_a_converged_dual_is_tight(converged):
    relaxation, q, solution, best = converged
    sdp_value = float(q @ solution['x'])
    bound = relaxation.valid_lower_bound(q, solution['y'])
    assert bound <= sdp_value + 1e-9
    assert sdp_value - bound <= 1e-6 * abs(sdp_value), (sdp_value, bound)
    assert bound <= best.objective + 1e-12
    # the relaxation is tight here: the local optimum is the SDP value
    assert best.objective - bound <= 1e-6 * abs(best.objective)


def test_lower_bound_stays_valid_for_perturbed_duals(converged):
    """Inexact duals near the optimum (what an early-stopped solver returns) must still give
    bounds below the best known feasible objective, degrading gracefully."""
    relaxation, q, solution, best = converged
    rng = np.random.default_rng(12)
    previous_loss = 0.0
    for scale in (1e-8, 1e-6, 1e-4, 1e-2):
        bounds = [relaxation.valid_lower_bound(q, solution['y'] + scale * rng.normal(size=len(solution['y'])))
                  for _ in range(3)]
        assert max(bounds) <= best.objective + 1e-12, (scale, bounds, best.objective)
        loss = best.objective - min(bounds)
        assert loss >= previous_loss - 1e-9
        previous_loss = loss
    assert best.objective - relaxation.valid_lower_bound(q, solution['y'] + 1e-8) < 1e-4 * abs(best.objective)
