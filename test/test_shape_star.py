"""Shape* (Yang & Carlone 2020, Sec. 5): the Sec. 7.1 protocol, reduced against full
relaxation, soundness of the certificate's lower bound, weights, missing keypoints and
weak-perspective scales. Ground truth comes from the generator; the independent reference
for optimality is the best of many local-solver starts (shape_estimator.local.multistart)."""
import json
import zlib

import numpy as np
import pytest

from bench.common import SyntheticProblem, sec71_problem
from shape_estimator import NormalizedProblem, ShapeProblem, ShapeStar
from shape_estimator.certificate import ABSOLUTE_GAP_FLOOR
from shape_estimator.local import multistart, refine
from shape_estimator.rotations import rotation_angle_deg

GAP_TOLERANCE = 1e-3          # issue 2: certified with relative gap <= 1e-3
COEFFICIENT_TOLERANCE = 5e-3  # max |c_hat - c|
ROTATION_TOLERANCE_DEG = 0.2
# (relaxation, K) -> trials. Table 1 uses 20 runs; the default is the Stiefel variant of the
# basis reduction, 'reduced' is Prop. 9 verbatim (about 3x slower).
SEC71_TRIALS = {('stiefel', 5): 20, ('stiefel', 10): 10, ('reduced', 5): 10, ('reduced', 10): 4}


def _caller_problem(keypoints, basis, weights=None, alpha=0.0, sx=1.0, sy=1.0):
    return ShapeProblem.create(keypoints, basis, weights, alpha=alpha, sx=sx, sy=sy)


def _best_local_objective(problem: ShapeProblem, starts=30, seed=0) -> float:
    """Objective (caller units) of the best of ``starts`` Altern + refine runs, c >= 0 unbounded."""
    normalized = NormalizedProblem.from_problem(problem)
    best = multistart(normalized, starts, np.random.default_rng(seed), upper=np.inf)
    coefficients = normalized.to_caller_coefficients(best.coefficients)
    return problem.objective(best.rotation, problem.optimal_translation(best.rotation, coefficients), coefficients)


def _truth_objective(problem: ShapeProblem, synthetic: SyntheticProblem) -> float:
    return problem.objective(synthetic.rotation, synthetic.translation, synthetic.coefficients)


def _check_estimate(estimate, problem: ShapeProblem, gap_tolerance=GAP_TOLERANCE):
    """Internal consistency of an Estimate and its Certificate, in caller units."""
    R = estimate.rotation
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.all(estimate.coefficients >= 0)
    assert estimate.objective == pytest.approx(
        problem.objective(R, estimate.translation, estimate.coefficients), rel=1e-10, abs=1e-14)
    np.testing.assert_allclose(estimate.translation, problem.optimal_translation(R, estimate.coefficients),
                               rtol=1e-10, atol=1e-10)
    cert = estimate.certificate
    assert cert.gap_tolerance == gap_tolerance
    assert cert.lower_bound <= estimate.objective * (1 + 1e-9) + 1e-15, (cert.lower_bound, estimate.objective)
    # eq. (24) recomputed from the reported caller-unit numbers (floor: 1e-6 of the zero-shape energy)
    w = problem.weights
    zero_shape_energy = float(np.sum(w * np.sum((problem.keypoints - w @ problem.keypoints / w.sum()) ** 2, axis=1)))
    denominator = max(estimate.objective, ABSOLUTE_GAP_FLOOR * zero_shape_energy)
    if np.isfinite(cert.lower_bound):
        expected_gap = max(estimate.objective - cert.lower_bound, 0.0) / denominator
        assert cert.relative_gap == pytest.approx(expected_gap, rel=1e-6, abs=1e-9)
    assert cert.certified == (cert.relative_gap <= gap_tolerance)
    if cert.coefficient_bound_active:   # the relaxation says nothing about eq. (11): only the trivial bound
        assert cert.lower_bound == 0.0
    assert np.all(estimate.coefficients <= cert.coefficient_bound * (1 + 1e-9))
    result = json.loads(json.dumps(estimate.to_dict()))
    assert {'rotation', 'translation', 'coefficients', 'objective', 'certificate', 'solve_time_s', 'solver'} <= set(result)
    assert {'certified', 'lower_bound', 'relative_gap', 'eig_ratio'} <= set(result['certificate'])


def _errors(estimate, synthetic):
    return (float(np.max(np.abs(estimate.coefficients - synthetic.coefficients))),
            rotation_angle_deg(estimate.rotation, synthetic.rotation))


# ---------------------------------------------------------------------------- Sec. 7.1 protocol
def _optimum_near_truth(problem: ShapeProblem, synthetic: SyntheticProblem):
    """Refine from the ground truth: the local optimum of eq. (11) in the truth's basin, i.e.
    what a perfect solver returns when the estimator is not fooled by noise. Returns
    (rotation, coefficients, objective) in caller units."""
    normalized = NormalizedProblem.from_problem(problem)
    local = refine(normalized, normalized.to_normalized_coefficients(synthetic.coefficients), synthetic.rotation)
    coefficients = normalized.to_caller_coefficients(local.coefficients)
    objective = problem.objective(local.rotation, problem.optimal_translation(local.rotation, coefficients),
                                  coefficients)
    return local.rotation, coefficients, objective


@pytest.mark.parametrize('relaxation, num_shapes', sorted(SEC71_TRIALS))
def test_sec71_protocol_is_certified_and_accurate(relaxation, num_shapes):
    rng = np.random.default_rng(7100 + num_shapes)
    rows = []
    for trial in range(SEC71_TRIALS[relaxation, num_shapes]):
        synthetic = sec71_problem(num_shapes, rng)
        problem = _caller_problem(synthetic.keypoints, synthetic.basis)
        estimate = ShapeStar(synthetic.basis, relaxation=relaxation).solve(synthetic.keypoints)
        _check_estimate(estimate, problem)
        coefficient_error, rotation_error = _errors(estimate, synthetic)
        near_rotation, _, near_objective = _optimum_near_truth(problem, synthetic)
        cert = estimate.certificate
        rows.append(dict(trial=trial, certified=cert.certified, gap=cert.relative_gap, c_err=coefficient_error,
                         R_err=rotation_error, objective=estimate.objective, lower_bound=cert.lower_bound,
                         truth=_truth_objective(problem, synthetic), status=cert.solver_status,
                         bound_active=cert.coefficient_bound_active, near_objective=near_objective,
                         near_R_err=rotation_angle_deg(near_rotation, synthetic.rotation),
                         to_near_deg=rotation_angle_deg(near_rotation, estimate.rotation)))
    worst_gap = max(row['gap'] for row in rows)
    summary = (f'{relaxation} K = {num_shapes}, {len(rows)} trials: worst gap {worst_gap:.2e}, median gap '
               f'{np.median([row["gap"] for row in rows]):.2e}, worst c error {max(r["c_err"] for r in rows):.2e}, '
               f'worst R error {max(r["R_err"] for r in rows):.3f} deg, mean R error '
               f'{np.mean([r["R_err"] for r in rows]):.3f} deg')
    print(summary)   # shown with pytest -s
    failing = [row for row in rows if not (row['certified'] and row['gap'] <= GAP_TOLERANCE)]
    assert not failing, f'{summary}; not certified: ' + '; '.join(
        f'trial {r["trial"]} gap {r["gap"]:.2e} status {r["status"]!r} bound active {r["bound_active"]}'
        for r in failing)
    assert max(row['c_err'] for row in rows) <= COEFFICIENT_TOLERANCE, summary
    for row in rows:
        # The ground truth is feasible: the optimum and the bound lie below its objective, and
        # the estimate is no worse than the optimum in the truth's basin (and is that point).
        assert row['objective'] <= row['truth'] * (1 + 1e-9), (summary, row)
        assert row['lower_bound'] <= row['truth'], (summary, row)
        assert row['objective'] <= row['near_objective'] * (1 + 1e-9), (summary, row)
        assert row['to_near_deg'] < 0.01, (summary, row)
        # Rotation error <= 0.2 deg, unless the exact optimum itself is that far from the truth
        # (a property of the noise draw, not of the solver: seen once in 20 trials at K = 5).
        assert row['R_err'] <= ROTATION_TOLERANCE_DEG or row['near_R_err'] > ROTATION_TOLERANCE_DEG, (summary, row)
    assert np.mean([row['R_err'] for row in rows]) <= ROTATION_TOLERANCE_DEG / 2, summary


def test_reduced_stiefel_and_full_relaxations_agree_at_k5():
    rng = np.random.default_rng(7105)
    for trial in range(2):
        synthetic = sec71_problem(5, rng)
        problem = _caller_problem(synthetic.keypoints, synthetic.basis)
        estimates = {name: ShapeStar(synthetic.basis, relaxation=name).solve(synthetic.keypoints)
                     for name in ('reduced', 'stiefel', 'full')}
        reduced = estimates['reduced']
        for name, estimate in estimates.items():
            _check_estimate(estimate, problem)
            assert rotation_angle_deg(reduced.rotation, estimate.rotation) < 1e-3, name
            np.testing.assert_allclose(reduced.coefficients, estimate.coefficients, atol=1e-5, err_msg=name)
            assert reduced.objective == pytest.approx(estimate.objective, rel=1e-8), name
            # Each valid bound is below the common optimum and within the gap tolerance of it.
            assert abs(estimate.certificate.lower_bound - reduced.certificate.lower_bound) <= \
                GAP_TOLERANCE * reduced.objective, (
                    f'trial {trial}: reduced bound {reduced.certificate.lower_bound:.8e} (gap '
                    f'{reduced.certificate.relative_gap:.2e}), {name} bound {estimate.certificate.lower_bound:.8e} '
                    f'(gap {estimate.certificate.relative_gap:.2e}), objective {reduced.objective:.8e}')
            assert estimate.certificate.certified, (trial, name, estimate.certificate.reason)


# ---------------------------------------------------------------------------- soundness
def _assert_sound(estimate, problem, label, truth=None, starts=30):
    """The bound is below every feasible objective we can find; 'certified' means no start did better."""
    _check_estimate(estimate, problem, estimate.certificate.gap_tolerance)
    best = min(_best_local_objective(problem, starts), estimate.objective)
    if truth is not None:
        best = min(best, truth)
    cert = estimate.certificate
    assert cert.lower_bound <= best * (1 + 1e-9) + 1e-15, (
        f'{label}: lower bound {cert.lower_bound:.8e} exceeds a feasible objective {best:.8e} '
        f'(certified {cert.certified}, bound active {cert.coefficient_bound_active}, reason {cert.reason!r})')
    if cert.certified:
        assert estimate.objective - best <= cert.gap_tolerance * estimate.objective, (
            f'{label}: certified at {estimate.objective:.8e} but a local start reached {best:.8e}')
    return best


def _assert_scs_stopped_early(estimate, label):
    """certify_candidates=False: the estimate comes from SCS, which hit its budget."""
    status = estimate.certificate.solver_status
    assert not status.startswith(('dual certificate', 'exact fit')), (label, status)
    assert 'reached' in status or 'inaccurate' in status, (label, status)


@pytest.mark.parametrize('max_iters', [5, 20, 50])
def test_lower_bound_is_valid_when_scs_stops_early(max_iters):
    rng = np.random.default_rng(7200 + max_iters)
    for trial in range(2):
        synthetic = sec71_problem(5, rng)
        problem = _caller_problem(synthetic.keypoints, synthetic.basis)
        # SCS only: the dual-certificate fast path would certify these before SCS runs.
        estimate = ShapeStar(synthetic.basis, max_iters=max_iters, certify_candidates=False).solve(synthetic.keypoints)
        label = f'max_iters={max_iters} trial {trial}'
        _assert_scs_stopped_early(estimate, label)
        _assert_sound(estimate, problem, label, truth=_truth_objective(problem, synthetic))


def test_lower_bound_is_valid_under_a_time_limit():
    rng = np.random.default_rng(7250)
    synthetic = sec71_problem(10, rng)
    problem = _caller_problem(synthetic.keypoints, synthetic.basis)
    estimate = ShapeStar(synthetic.basis, time_limit_s=0.02, certify_candidates=False).solve(synthetic.keypoints)
    _assert_scs_stopped_early(estimate, 'time_limit_s=0.02')
    _assert_sound(estimate, problem, 'time_limit_s=0.02', truth=_truth_objective(problem, synthetic))


def _dominant_coefficient_problem(rng, num_shapes=5, dominant=5.0):
    """Sec. 7.1 with c = [dominant, 0.05, ...]: the normalized coefficient of the first shape
    exceeds the Sec. 5.1 bound of 1."""
    base = sec71_problem(num_shapes, rng)
    coefficients = np.full(num_shapes, 0.05)
    coefficients[0] = dominant
    keypoints = (np.tensordot(coefficients, base.basis, axes=1) @ base.rotation[:2].T
                 + 0.01 * rng.normal(size=(base.basis.shape[1], 2)))
    return SyntheticProblem(keypoints, base.basis, coefficients, base.rotation, np.zeros(2))


SCALED_CASES = [
    ('c x 3', lambda rng: sec71_problem(5, rng, coefficient_scale=3.0), {}),
    ('dominant c, default expansions', _dominant_coefficient_problem, {}),
    ('dominant c, no expansion', _dominant_coefficient_problem, dict(max_bound_expansions=0)),
    ('dominant c, box 0.5', _dominant_coefficient_problem, dict(coefficient_bound=0.5, max_bound_expansions=1)),
]


@pytest.mark.parametrize('name, make, options', SCALED_CASES, ids=[case[0] for case in SCALED_CASES])
def test_coefficients_beyond_the_normalization_bound(name, make, options):
    """Certified only with the box inactive and no local start better; otherwise honestly not
    certified. The lower bound must stay below every feasible objective of eq. (11)."""
    rng = np.random.default_rng([7300, zlib.crc32(name.encode())])
    exceeded = 0
    for trial in range(3):
        synthetic = make(rng)
        problem = _caller_problem(synthetic.keypoints, synthetic.basis)
        normalized = NormalizedProblem.from_problem(problem, options.get('coefficient_bound', 1.0))
        exceeded += np.max(normalized.to_normalized_coefficients(synthetic.coefficients)) > 1.0
        estimate = ShapeStar(synthetic.basis, **options).solve(synthetic.keypoints)
        cert = estimate.certificate
        truth = _truth_objective(problem, synthetic)
        label = f'{name} trial {trial}'
        if cert.coefficient_bound_active:
            assert not cert.certified, label
        else:   # the reported box really contains the estimate's neighbourhood optimum
            assert np.all(estimate.coefficients < cert.coefficient_bound), label
        _assert_sound(estimate, problem, label, truth=truth)
        if cert.certified:
            coefficient_error, rotation_error = _errors(estimate, synthetic)
            assert estimate.objective <= truth * (1 + 1e-9), label
            assert rotation_error <= ROTATION_TOLERANCE_DEG, (label, rotation_error)
            assert coefficient_error <= COEFFICIENT_TOLERANCE * max(1.0, np.max(synthetic.coefficients)), label
    if name.startswith('dominant'):
        assert exceeded >= 2   # the case does what it says: the true coefficient leaves the box


HARD_CASES = [
    ('noise sigma 1', dict(noise_sigma=1.0)),
    ('40% outliers', dict(outliers=0.4)),
    ('planar basis', dict(planar=True, noise_sigma=0.05)),
    ('pure noise keypoints', dict(pure_noise=True)),
    ('6 keypoints', dict(num_keypoints=6, noise_sigma=0.05)),
]


@pytest.mark.parametrize('certify_candidates', [True, False], ids=['fast path', 'scs only'])
@pytest.mark.parametrize('name, setup', HARD_CASES, ids=[case[0] for case in HARD_CASES])
def test_certificate_is_sound_where_the_relaxation_may_not_be_tight(name, setup, certify_candidates):
    rng = np.random.default_rng([7400, zlib.crc32(name.encode())])
    for trial, num_shapes in enumerate((3, 5)):
        basis = rng.normal(size=(num_shapes, setup.get('num_keypoints', 100), 3))
        if setup.get('planar'):
            basis[:, :, 2] = 0.0   # weak perspective cannot tell a planar shape from its mirror image
        synthetic = sec71_problem(num_shapes, rng, basis=basis, noise_sigma=setup.get('noise_sigma', 0.01))
        keypoints = synthetic.keypoints.copy()
        if setup.get('outliers'):
            replaced = rng.random(len(keypoints)) < setup['outliers']
            keypoints[replaced] = rng.uniform(-5.0, 5.0, size=(np.count_nonzero(replaced), 2))
        if setup.get('pure_noise'):
            keypoints = rng.normal(size=keypoints.shape)
        problem = _caller_problem(keypoints, basis)
        estimate = ShapeStar(basis, certify_candidates=certify_candidates).solve(keypoints)
        if not certify_candidates:
            assert not estimate.certificate.solver_status.startswith(('dual certificate', 'exact fit'))
        _assert_sound(estimate, problem, f'{name} K={num_shapes} certify_candidates={certify_candidates}',
                      starts=40)


# ---------------------------------------------------------------------------- weights and scales
def test_missing_keypoints_are_ignored():
    rng = np.random.default_rng(7500)
    synthetic = sec71_problem(5, rng)
    weights = np.ones(100)
    hidden = rng.choice(100, size=30, replace=False)
    weights[hidden] = 0.0
    keypoints = synthetic.keypoints.copy()
    keypoints[hidden] += 1e3 * rng.normal(size=(30, 2))   # garbage where nothing was detected
    problem = _caller_problem(keypoints, synthetic.basis, weights)
    estimate = ShapeStar(synthetic.basis).solve(keypoints, weights)
    _check_estimate(estimate, problem)
    assert estimate.certificate.certified, estimate.certificate.reason
    coefficient_error, rotation_error = _errors(estimate, synthetic)
    assert coefficient_error <= COEFFICIENT_TOLERANCE and rotation_error <= ROTATION_TOLERANCE_DEG
    visible = weights > 0
    subset = ShapeStar(synthetic.basis[:, visible]).solve(keypoints[visible])
    assert rotation_angle_deg(subset.rotation, estimate.rotation) < 1e-3
    np.testing.assert_allclose(subset.coefficients, estimate.coefficients, atol=1e-6)
    assert subset.objective == pytest.approx(estimate.objective, rel=1e-6)
    assert estimate.objective <= _truth_objective(problem, synthetic) * (1 + 1e-9)


def test_heterogeneous_weights():
    rng = np.random.default_rng(7600)
    basis = rng.normal(size=(5, 100, 3))
    weights = rng.uniform(0.25, 4.0, size=100)
    truth = sec71_problem(5, rng, basis=basis, noise_sigma=0.0)
    keypoints = truth.keypoints + 0.01 / np.sqrt(weights)[:, None] * rng.normal(size=(100, 2))
    synthetic = SyntheticProblem(keypoints, basis, truth.coefficients, truth.rotation, truth.translation)
    problem = _caller_problem(keypoints, basis, weights)
    solver = ShapeStar(basis)
    estimate = solver.solve(keypoints, weights)
    _check_estimate(estimate, problem)
    assert estimate.certificate.certified, estimate.certificate.reason
    coefficient_error, rotation_error = _errors(estimate, synthetic)
    assert coefficient_error <= COEFFICIENT_TOLERANCE and rotation_error <= ROTATION_TOLERANCE_DEG
    assert estimate.objective <= _truth_objective(problem, synthetic) * (1 + 1e-9)
    # eq. (11) is linear in the weights: scaling them scales the objective and the bound only
    scaled = solver.solve(keypoints, 7.0 * weights)
    assert scaled.objective == pytest.approx(7.0 * estimate.objective, rel=1e-6)
    assert scaled.certificate.lower_bound == pytest.approx(7.0 * estimate.certificate.lower_bound, rel=1e-6)
    assert rotation_angle_deg(scaled.rotation, estimate.rotation) < 1e-3
    # the weights matter: ignoring them gives a point that is worse for the weighted objective
    unweighted = solver.solve(keypoints)
    assert problem.objective(unweighted.rotation, problem.optimal_translation(unweighted.rotation,
                             unweighted.coefficients), unweighted.coefficients) >= estimate.objective


def test_weak_perspective_scales_and_translation():
    rng = np.random.default_rng(7700)
    sx, sy, translation = 1.3, 0.8, (320.0, 240.0)
    synthetic = sec71_problem(5, rng, sx=sx, sy=sy, translation=translation)
    problem = _caller_problem(synthetic.keypoints, synthetic.basis, sx=sx, sy=sy)
    estimate = ShapeStar(synthetic.basis, sx=sx, sy=sy).solve(synthetic.keypoints)
    _check_estimate(estimate, problem)
    assert estimate.certificate.certified, estimate.certificate.reason
    coefficient_error, rotation_error = _errors(estimate, synthetic)
    assert coefficient_error <= COEFFICIENT_TOLERANCE and rotation_error <= ROTATION_TOLERANCE_DEG
    np.testing.assert_allclose(estimate.translation, translation, atol=0.01)
    assert estimate.objective <= _truth_objective(problem, synthetic) * (1 + 1e-9)
    _assert_sound(estimate, problem, 'sx, sy', truth=_truth_objective(problem, synthetic), starts=10)


def test_pixel_units_scale_the_objective_and_bound():
    """Keypoints in 'pixels' (x 100) with s_x = s_y = 100: the same pose and shape, objective x 1e4."""
    rng = np.random.default_rng(7800)
    synthetic = sec71_problem(5, rng)
    metric = ShapeStar(synthetic.basis).solve(synthetic.keypoints)
    pixels = ShapeStar(synthetic.basis, sx=100.0, sy=100.0).solve(100.0 * synthetic.keypoints)
    _check_estimate(pixels, _caller_problem(100.0 * synthetic.keypoints, synthetic.basis, sx=100.0, sy=100.0))
    assert rotation_angle_deg(metric.rotation, pixels.rotation) < 1e-3
    np.testing.assert_allclose(metric.coefficients, pixels.coefficients, atol=1e-6)
    assert pixels.objective == pytest.approx(1e4 * metric.objective, rel=1e-6)
    assert pixels.certificate.lower_bound == pytest.approx(1e4 * metric.certificate.lower_bound, rel=1e-6)


def test_solver_is_reusable_across_problems():
    """The structure is built once per K; one instance solves many problems with one basis."""
    rng = np.random.default_rng(7900)
    basis = rng.normal(size=(5, 100, 3))
    solver = ShapeStar(basis)
    for _ in range(3):
        synthetic = sec71_problem(5, rng, basis=basis)
        estimate = solver.solve(synthetic.keypoints)
        assert estimate.certificate.certified, estimate.certificate.reason
        coefficient_error, rotation_error = _errors(estimate, synthetic)
        assert coefficient_error <= COEFFICIENT_TOLERANCE and rotation_error <= ROTATION_TOLERANCE_DEG
    assert ShapeStar(rng.normal(size=(5, 50, 3))).relaxation is solver.relaxation
