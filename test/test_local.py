"""Local solvers (no certificate): the NNLS coefficient step, the rotation step, Altern,
refine (never increases the objective) and multistart; the 'altern' registry entry."""
import numpy as np
import pytest
from scipy.optimize import minimize, nnls

from bench.common import sec71_problem
from shape_estimator import NormalizedProblem, ProblemError, ShapeProblem
from shape_estimator.local import (altern, mean_shape_coefficients, multistart, project_rotation, refine,
                                   solve_coefficients)
from shape_estimator.rotations import exp_so3, random_rotation, rotation_angle_deg
from shape_estimator.solvers import make_solver


def _normalized(synthetic, alpha=0.0, weights=None):
    problem = ShapeProblem.create(synthetic.keypoints, synthetic.basis, weights, alpha=alpha)
    return NormalizedProblem.from_problem(problem)


def _is_rotation(matrix):
    return np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-10) and np.linalg.det(matrix) == pytest.approx(1.0)


def test_coefficient_step_is_nnls():
    rng = np.random.default_rng(0)
    active = 0
    for _ in range(5):
        synthetic = sec71_problem(5, rng, num_keypoints=30, noise_sigma=0.3)
        normalized = _normalized(synthetic, weights=rng.uniform(0.1, 2.0, 30))
        rotation = random_rotation(rng)   # a wrong rotation makes some coefficients hit 0
        columns = np.einsum('knd,ed->kne', normalized.basis, normalized.projection @ rotation)
        sqrt_w = np.sqrt(normalized.weights)[None, :, None]
        design = (columns * sqrt_w).reshape(5, -1).T
        target = (normalized.keypoints * sqrt_w[0]).ravel()
        expected, _ = nnls(design, target)
        active += np.any(expected == 0.0)
        np.testing.assert_allclose(solve_coefficients(normalized, rotation), expected, atol=1e-8)
    assert active >= 2   # the nonnegativity constraint was exercised


def test_coefficient_step_with_lasso_and_box():
    rng = np.random.default_rng(1)
    synthetic = sec71_problem(4, rng, num_keypoints=25, noise_sigma=0.05, coefficient_scale=2.0)
    normalized = _normalized(synthetic, alpha=0.5)
    rotation = synthetic.rotation
    upper = 0.6
    found = solve_coefficients(normalized, rotation, upper=upper)
    reference = minimize(lambda c: normalized.objective(rotation, c), np.full(4, 0.3), method='L-BFGS-B',
                         bounds=[(0.0, upper)] * 4, options=dict(ftol=1e-15, gtol=1e-12))
    assert np.all(found >= 0) and np.all(found <= upper + 1e-12)
    assert normalized.objective(rotation, found) <= reference.fun + 1e-10
    np.testing.assert_allclose(found, reference.x, atol=1e-5)


def test_coefficient_step_and_refine_with_a_shape_prior():
    """With the ridge lambda ||c - c_bar||^2: the coefficient step against NNLS on the problem
    with the prior's rows appended (written out here), and refine ends at a point where no
    small step in the rotation or the coefficients lowers f_n."""
    rng = np.random.default_rng(2)
    synthetic = sec71_problem(5, rng, num_keypoints=12, noise_sigma=0.5)
    problem = ShapeProblem.create(synthetic.keypoints, synthetic.basis, prior_weight=50.0,
                                  prior_mean=np.full(5, 0.4))
    normalized = NormalizedProblem.from_problem(problem)
    rotation = random_rotation(rng)
    columns = np.einsum('knd,ed->kne', normalized.basis, normalized.projection @ rotation)
    design = np.vstack([columns.reshape(5, -1).T, np.diag(np.sqrt(normalized.prior_weight))])
    target = np.concatenate([normalized.keypoints.ravel(), np.sqrt(normalized.prior_weight) * normalized.prior_mean])
    expected, _ = nnls(design, target)
    np.testing.assert_allclose(solve_coefficients(normalized, rotation), expected, atol=1e-8)
    local = refine(normalized, expected, rotation, max_iterations=200)
    value = normalized.objective(local.rotation, local.coefficients)
    assert value == pytest.approx(local.objective, rel=1e-12)
    for step in rng.normal(size=(20, 8)) * 1e-4:
        moved = np.clip(local.coefficients + step[3:], 0.0, None)
        assert normalized.objective(exp_so3(step[:3]) @ local.rotation, moved) >= value - 1e-12 * value


def test_rotation_step_recovers_the_truth_without_noise():
    rng = np.random.default_rng(2)
    synthetic = sec71_problem(3, rng, noise_sigma=0.0)
    normalized = _normalized(synthetic)
    rotation = project_rotation(normalized, normalized.to_normalized_coefficients(synthetic.coefficients))
    assert _is_rotation(rotation)
    assert rotation_angle_deg(rotation, synthetic.rotation) < 1e-6


def test_altern_reduces_the_objective_and_finds_the_truth_without_noise():
    rng = np.random.default_rng(3)
    reached = 0
    for _ in range(5):
        synthetic = sec71_problem(5, rng, noise_sigma=0.0)
        normalized = _normalized(synthetic)
        start_c = mean_shape_coefficients(normalized)
        start_value = normalized.objective(project_rotation(normalized, start_c), start_c)
        solution = altern(normalized)
        assert solution.objective <= start_value
        assert solution.objective == pytest.approx(normalized.objective(solution.rotation, solution.coefficients))
        assert _is_rotation(solution.rotation) and np.all(solution.coefficients >= 0)
        reached += solution.objective < 1e-8
    assert reached >= 1, 'Altern never reached the noise-free optimum from the mean shape'


def test_altern_stops_at_a_fixed_point():
    """After Altern returns, one more alternation (c by NNLS, then R) barely changes f_n."""
    rng = np.random.default_rng(13)
    for _ in range(3):
        normalized = _normalized(sec71_problem(5, rng))
        solution = altern(normalized)
        c = solve_coefficients(normalized, solution.rotation)
        next_value = normalized.objective(project_rotation(normalized, c), c)
        assert solution.objective - next_value <= 1e-6 * solution.objective, (
            f'Altern stopped after {solution.iterations} iteration(s) at f_n = {solution.objective:.6e}; '
            f'one more alternation gives {next_value:.6e}')


def test_refine_never_increases_the_objective_and_respects_the_box():
    rng = np.random.default_rng(4)
    for trial in range(20):
        synthetic = sec71_problem(4, rng, num_keypoints=40, noise_sigma=0.2 * (trial % 3))
        normalized = _normalized(synthetic, alpha=0.1 * (trial % 2))
        upper = (np.inf, 1.0, 0.3)[trial % 3]
        start_c, start_R = rng.uniform(0, 1.5, 4), random_rotation(rng)
        start_value = normalized.objective(start_R, np.clip(start_c, 0, upper))
        solution = refine(normalized, start_c, start_R, upper=upper)
        assert solution.objective <= start_value
        assert solution.objective == pytest.approx(normalized.objective(solution.rotation, solution.coefficients),
                                                   rel=1e-12)
        assert np.all(solution.coefficients >= 0) and np.all(solution.coefficients <= upper)
        assert _is_rotation(solution.rotation)
        again = refine(normalized, solution.coefficients, solution.rotation, upper=upper)
        assert again.objective <= solution.objective


def test_refine_from_near_the_truth_converges_to_it():
    rng = np.random.default_rng(5)
    synthetic = sec71_problem(5, rng, noise_sigma=0.0)
    normalized = _normalized(synthetic)
    truth_n = normalized.to_normalized_coefficients(synthetic.coefficients)
    start_R = random_rotation(np.random.default_rng(6))
    start_R = synthetic.rotation @ _partial_rotation(start_R, 0.05)
    solution = refine(normalized, truth_n + 0.02, start_R)
    assert solution.objective < 1e-16
    np.testing.assert_allclose(normalized.to_caller_coefficients(solution.coefficients), synthetic.coefficients,
                               atol=1e-7)
    assert rotation_angle_deg(solution.rotation, synthetic.rotation) < 1e-5


def _partial_rotation(rotation, fraction):
    """A rotation a fraction of the way from identity towards ``rotation`` (a small perturbation)."""
    angle = np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    axis /= np.linalg.norm(axis)
    return exp_so3(axis * angle * fraction)


def test_multistart_is_no_worse_than_its_mean_shape_start_and_finds_noise_free_optima():
    rng = np.random.default_rng(7)
    normalized = _normalized(sec71_problem(5, rng, noise_sigma=0.5))
    best = multistart(normalized, 8, np.random.default_rng(8))
    single = altern(normalized, max_iterations=50)
    assert best.objective <= refine(normalized, single.coefficients, single.rotation).objective + 1e-15
    for _ in range(3):
        synthetic = sec71_problem(5, rng, noise_sigma=0.0)
        normalized = _normalized(synthetic)
        best = multistart(normalized, 10, rng)
        assert best.objective < 1e-20
        assert rotation_angle_deg(best.rotation, synthetic.rotation) < 1e-6


def test_altern_solver_returns_an_uncertified_estimate_in_caller_units():
    rng = np.random.default_rng(9)
    synthetic = sec71_problem(5, rng, translation=(40.0, -7.0))
    solver = make_solver('altern', synthetic.basis)
    estimate = solver.solve(synthetic.keypoints)
    problem = ShapeProblem.create(synthetic.keypoints, synthetic.basis)
    assert estimate.objective == pytest.approx(
        problem.objective(estimate.rotation, estimate.translation, estimate.coefficients), rel=1e-12)
    assert not estimate.certificate.certified and estimate.certificate.lower_bound == -np.inf
    assert estimate.solver == 'altern'
    truth = problem.objective(synthetic.rotation, synthetic.translation, synthetic.coefficients)
    # this seed's mean-shape start lies in the basin of the truth
    assert estimate.objective <= truth
    assert rotation_angle_deg(estimate.rotation, synthetic.rotation) < 0.5
    np.testing.assert_allclose(estimate.translation, synthetic.translation, atol=0.05)


def test_unknown_solver_name_names_the_field():
    with pytest.raises(ProblemError) as raised:
        make_solver('no_such_solver', np.random.default_rng(0).normal(size=(2, 6, 3)))
    assert raised.value.field == 'solver'
    assert 'shape_star' in str(raised.value)


def test_box_quadratic_minimum_is_exact():
    """Against the best of all 3^n choices of free / at lower / at upper (each solved exactly)."""
    import itertools
    from shape_estimator.local import box_quadratic_minimum
    rng = np.random.default_rng(5)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        factor = rng.normal(size=(n + 2, n))
        gram, gradient = factor.T @ factor + 1e-3 * np.eye(n), 3.0 * rng.normal(size=n)
        lower = np.where(rng.random(n) < 0.8, -rng.random(n), -np.inf)
        upper = np.where(rng.random(n) < 0.8, rng.random(n), np.inf)
        lower[rng.random(n) < 0.2] = 0.0          # variables that start on their bound, as c_k = 0
        found = box_quadratic_minimum(gram, gradient, lower, upper)
        assert np.all(found >= lower) and np.all(found <= upper)

        def value(x):
            return 0.5 * x @ gram @ x + gradient @ x
        best = np.inf
        for pattern in itertools.product((0, 1, 2), repeat=n):
            pattern = np.array(pattern)
            point = np.where(pattern == 1, lower, np.where(pattern == 2, upper, 0.0))
            fixed = pattern > 0
            if not np.all(np.isfinite(point[fixed])):
                continue
            free = ~fixed
            if np.any(free):
                point[free] = np.linalg.solve(gram[np.ix_(free, free)],
                                              -(gradient[free] + gram[np.ix_(free, fixed)] @ point[fixed]))
            if np.all(point >= lower - 1e-12) and np.all(point <= upper + 1e-12):
                best = min(best, value(point))
        assert value(found) <= best + 1e-12 * max(1.0, abs(best))
