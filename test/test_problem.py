"""Problem validation (every bad input names its field), the objective of eq. (11), the
translation recovery of eq. (15) and the normalization of Theorem 4 / Sec. 5.1."""
import re

import numpy as np
import pytest

from shape_estimator import NormalizedProblem, ProblemError, ShapeProblem, ShapeStar
from shape_estimator.problem import minimum_visible_keypoints, validate_basis
from shape_estimator.rotations import random_rotation

K, N = 4, 12


def _valid_inputs(seed=0):
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(K, N, 3))
    keypoints = rng.normal(size=(N, 2)) * 50.0 + 200.0
    weights = rng.uniform(0.5, 2.0, size=N)
    return keypoints, basis, weights


def _with(index, value):
    """Inputs (keypoints, basis, weights) with entry ``index`` replaced by value(original)."""
    inputs = list(_valid_inputs())
    inputs[index] = value(inputs[index])
    return inputs


def _set(array, where, value):
    array = np.array(array, dtype=float)
    array[where] = value
    return array


KEYPOINTS, BASIS, WEIGHTS = 0, 1, 2
# (case name, inputs, field the error must name, regular expression the message must match)
BAD_INPUTS = [
    ('nan keypoint', _with(KEYPOINTS, lambda z: _set(z, (3, 1), np.nan)), 'keypoints', 'NaN or Inf'),
    ('inf keypoint', _with(KEYPOINTS, lambda z: _set(z, (0, 0), np.inf)), 'keypoints', 'NaN or Inf'),
    ('nan basis', _with(BASIS, lambda b: _set(b, (1, 2, 0), np.nan)), 'basis', 'NaN or Inf'),
    ('inf basis', _with(BASIS, lambda b: _set(b, (0, 0, 2), -np.inf)), 'basis', 'NaN or Inf'),
    ('nan weight', _with(WEIGHTS, lambda w: _set(w, 5, np.nan)), 'weights', 'NaN or Inf'),
    ('inf weight', _with(WEIGHTS, lambda w: _set(w, 5, np.inf)), 'weights', 'NaN or Inf'),
    ('fewer keypoints than basis N', _with(KEYPOINTS, lambda z: z[:-1]), 'keypoints', rf'N = {N}'),
    ('more keypoints than basis N', _with(KEYPOINTS, lambda z: np.vstack([z, z[:1]])), 'keypoints', rf'N = {N}'),
    ('K = 0', _with(BASIS, lambda b: b[:0]), 'basis', r'empty|K >= 1'),
    ('too few visible', _with(WEIGHTS, lambda w: _set(w, slice(minimum_visible_keypoints(K) - 1, None), 0.0)),
     'weights', r'nonzero weight'),
    ('all weights zero', _with(WEIGHTS, lambda w: np.zeros_like(w)), 'weights', r'zero'),
    ('negative weight', _with(WEIGHTS, lambda w: _set(w, 2, -0.1)), 'weights', r'>= 0'),
    ('weights of wrong length', _with(WEIGHTS, lambda w: w[:-2]), 'weights', rf'expected {N} weights'),
    ('weights 2-D', _with(WEIGHTS, lambda w: w[:, None]), 'weights', r'dimensions'),
    ('all keypoints at one point', _with(KEYPOINTS, lambda z: np.tile([[310.0, 42.0]], (N, 1))),
     'keypoints', r'one point'),
    ('visible keypoints at one point', _with(KEYPOINTS, lambda z: _set(z, slice(0, N - 1), [5.0, 7.0])),
     'keypoints', r'one point'),   # only the last keypoint differs, and it is hidden below
    ('keypoints with 3 columns', _with(KEYPOINTS, lambda z: np.hstack([z, z[:, :1]])), 'keypoints',
     r'expected shape'),
    ('keypoints 1-D', _with(KEYPOINTS, lambda z: z.ravel()), 'keypoints', r'dimensions'),
    ('basis with 2 columns', _with(BASIS, lambda b: b[:, :, :2]), 'basis', r'\(K, N, 3\)'),
    ('basis 2-D', _with(BASIS, lambda b: b[0]), 'basis', r'dimensions'),
    ('basis shape at one point', _with(BASIS, lambda b: _set(b, 2, [1.0, 2.0, 3.0])), 'basis',
     r'basis shape 2 .*one point'),
    ('empty keypoints', _with(KEYPOINTS, lambda z: np.zeros((0, 2))), 'keypoints', r'empty'),
    ('empty basis', _with(BASIS, lambda b: []), 'basis', r'empty'),
    ('empty weights', _with(WEIGHTS, lambda w: []), 'weights', r'empty'),
    ('non-numeric keypoints', _with(KEYPOINTS, lambda z: [['a', 'b']] * N), 'keypoints', r'numeric'),
]


@pytest.mark.parametrize('name, inputs, field, pattern', BAD_INPUTS, ids=[case[0] for case in BAD_INPUTS])
def test_bad_input_names_the_field(name, inputs, field, pattern):
    keypoints, basis, weights = inputs
    if name == 'visible keypoints at one point':
        weights = _set(weights, N - 1, 0.0)
    with pytest.raises(ProblemError) as raised:
        ShapeProblem.create(keypoints, basis, weights)
    assert raised.value.field == field, f'{name}: error names {raised.value.field!r}: {raised.value}'
    message = str(raised.value)
    assert message.startswith(f'{field}:'), message
    assert re.search(pattern, message), f'{name}: message {message!r} does not match {pattern!r}'
    assert isinstance(raised.value, ValueError)


@pytest.mark.parametrize('option, value, field', [
    ('alpha', -1.0, 'alpha'), ('alpha', np.nan, 'alpha'), ('sx', 0.0, 'sx'), ('sy', -2.0, 'sy'),
    ('sx', np.inf, 'sx')])
def test_bad_scalar_options_name_the_field(option, value, field):
    keypoints, basis, weights = _valid_inputs()
    with pytest.raises(ProblemError) as raised:
        ShapeProblem.create(keypoints, basis, weights, **{option: value})
    assert raised.value.field == field
    assert str(raised.value).startswith(f'{field}:')


def test_shape_star_reports_bad_input_with_the_field():
    keypoints, basis, weights = _valid_inputs()
    solver = ShapeStar(basis)
    with pytest.raises(ProblemError) as raised:
        solver.solve(_set(keypoints, (2, 0), np.nan), weights)
    assert raised.value.field == 'keypoints'
    with pytest.raises(ProblemError) as raised:
        solver.solve(keypoints, np.zeros(N))
    assert raised.value.field == 'weights'
    with pytest.raises(ProblemError) as raised:
        ShapeStar(basis[:, :, :2])
    assert raised.value.field == 'basis'
    for option, value in (('gap_tolerance', 0.0), ('eps', 2.0), ('max_iters', 0), ('coefficient_bound', -1.0),
                          ('alpha', -0.5), ('sy', 0.0)):
        with pytest.raises(ProblemError) as raised:
            ShapeStar(basis, **{option: value})
        assert raised.value.field == option, (option, str(raised.value))


def test_minimum_visible_keypoints_is_the_threshold():
    keypoints, basis, _ = _valid_inputs()
    needed = minimum_visible_keypoints(K)
    assert 2 * needed >= K + 5 and needed >= 3
    weights = np.zeros(N)
    weights[:needed] = 1.0
    problem = ShapeProblem.create(keypoints, basis, weights)   # exactly enough: accepted
    assert np.count_nonzero(problem.weights) == needed
    weights[needed - 1] = 0.0
    with pytest.raises(ProblemError, match='nonzero weight'):
        ShapeProblem.create(keypoints, basis, weights)


def test_validate_basis_returns_float_array():
    basis = validate_basis(np.arange(2 * 4 * 3).reshape(2, 4, 3).tolist())
    assert basis.dtype == float and basis.shape == (2, 4, 3)


def _random_problem(seed, alpha=0.3, sx=1.4, sy=0.7, hidden=3):
    keypoints, basis, weights = _valid_inputs(seed)
    weights[:hidden] = 0.0
    return ShapeProblem.create(keypoints, basis, weights, alpha=alpha, sx=sx, sy=sy)


def test_objective_is_eq_11():
    problem = _random_problem(1)
    rng = np.random.default_rng(1)
    rotation, translation, coefficients = random_rotation(rng), rng.normal(size=2) * 10, rng.uniform(0, 2, K)
    expected = problem.alpha * coefficients.sum()
    projection = np.diag([problem.sx, problem.sy, 1.0])[:2]
    for i in range(N):
        point = sum(coefficients[k] * problem.basis[k, i] for k in range(K))
        residual = problem.keypoints[i] - projection @ rotation @ point - translation
        expected += problem.weights[i] * residual @ residual
    assert problem.objective(rotation, translation, coefficients) == pytest.approx(expected, rel=1e-12)


def test_optimal_translation_matches_brute_force_least_squares():
    """eq. (15) against a least-squares solve over t of the stacked weighted residuals."""
    rng = np.random.default_rng(2)
    for seed in range(5):
        problem = _random_problem(seed)
        rotation, coefficients = random_rotation(rng), rng.uniform(0, 1.5, K)
        residual_at_zero = problem.residuals(rotation, np.zeros(2), coefficients)      # z_i - Pi R S_i
        sqrt_w = np.sqrt(problem.weights)
        design = np.kron(sqrt_w[:, None], np.eye(2))                                    # (2N, 2)
        brute, *_ = np.linalg.lstsq(design, (sqrt_w[:, None] * residual_at_zero).ravel(), rcond=None)
        closed = problem.optimal_translation(rotation, coefficients)
        np.testing.assert_allclose(closed, brute, rtol=1e-10, atol=1e-9)
        best = problem.objective(rotation, closed, coefficients)
        for step in rng.normal(size=(10, 2)) * 1e-3:
            assert problem.objective(rotation, closed + step, coefficients) > best


def test_normalization_round_trip_in_caller_units():
    """f_caller(R, t*(R, c), c) = objective_scale * f_n(c / coefficient_scale, R) (Theorem 4)."""
    rng = np.random.default_rng(3)
    for seed, bound_factor in ((0, 1.0), (1, 2.5), (2, 0.5)):
        problem = _random_problem(seed)
        normalized = NormalizedProblem.from_problem(problem, bound_factor)
        for _ in range(5):
            rotation, coefficients = random_rotation(rng), rng.uniform(0, 3.0, K)
            caller = problem.objective(rotation, problem.optimal_translation(rotation, coefficients), coefficients)
            coefficients_n = normalized.to_normalized_coefficients(coefficients)
            assert normalized.objective_scale * normalized.objective(rotation, coefficients_n) == \
                pytest.approx(caller, rel=1e-12)
            np.testing.assert_allclose(normalized.to_caller_coefficients(coefficients_n), coefficients, rtol=1e-14)


def test_shape_prior_is_in_the_objective_and_survives_normalization():
    """lambda ||c - c_bar||^2 added to eq. (11), written out here; Theorem 4's identity holds
    with it (the prior does not depend on t, so eq. (15) still eliminates t)."""
    rng = np.random.default_rng(7)
    base = _random_problem(4)
    mean = rng.uniform(0.1, 1.0, K)
    problem = ShapeProblem.create(base.keypoints, base.basis, base.weights, base.alpha, base.sx, base.sy,
                                  prior_weight=3.5, prior_mean=mean)
    normalized = NormalizedProblem.from_problem(problem, 1.5)
    for _ in range(5):
        rotation, translation, coefficients = random_rotation(rng), rng.normal(size=2), rng.uniform(0, 2, K)
        assert problem.objective(rotation, translation, coefficients) == pytest.approx(
            base.objective(rotation, translation, coefficients) + 3.5 * np.sum((coefficients - mean) ** 2), rel=1e-12)
        caller = problem.objective(rotation, problem.optimal_translation(rotation, coefficients), coefficients)
        assert normalized.objective_scale * normalized.objective(
            rotation, normalized.to_normalized_coefficients(coefficients)) == pytest.approx(caller, rel=1e-12)


@pytest.mark.parametrize('weight, mean, field', [(-1.0, None, 'prior_weight'), (np.nan, None, 'prior_weight'),
                                                 ('x', None, 'prior_weight'), (1.0, [0.0, 1.0], 'prior_mean'),
                                                 (1.0, [np.inf] * K, 'prior_mean')])
def test_bad_shape_prior_names_the_field(weight, mean, field):
    base = _random_problem(5)
    with pytest.raises(ProblemError) as error:
        ShapeProblem.create(base.keypoints, base.basis, base.weights, prior_weight=weight, prior_mean=mean)
    assert error.value.field == field


def test_normalized_data_is_in_the_unit_circle_and_sphere():
    """Sec. 5.1: visible keypoints centred on their weighted centroid, max radius 1; each basis
    shape centred with max radius ``bound_factor``; weights at most 1."""
    problem = _random_problem(4)
    visible = problem.weights > 0
    for bound_factor in (1.0, 4.0):
        normalized = NormalizedProblem.from_problem(problem, bound_factor)
        np.testing.assert_allclose(normalized.weights @ normalized.keypoints, 0.0, atol=1e-12)
        assert np.max(np.linalg.norm(normalized.keypoints[visible], axis=1)) == pytest.approx(1.0)
        assert np.max(normalized.weights) == pytest.approx(1.0)
        centroid = np.einsum('n,knd->kd', normalized.weights, normalized.basis)
        np.testing.assert_allclose(centroid, 0.0, atol=1e-12)
        # Pi_n D_k: the radius of each scaled basis shape, through the normalized projection's
        # largest scale (1), is the box edge times the keypoint radius.
        radius = np.max(np.linalg.norm(normalized.basis[:, visible], axis=2), axis=1)
        np.testing.assert_allclose(radius, bound_factor, rtol=1e-12)
        assert np.max(np.abs(normalized.projection)) == pytest.approx(1.0)


def test_normalization_rejects_nonpositive_bound_factor():
    with pytest.raises(ProblemError) as raised:
        NormalizedProblem.from_problem(_random_problem(5), 0.0)
    assert raised.value.field == 'coefficient_bound'
