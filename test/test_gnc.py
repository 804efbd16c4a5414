"""Tests of Shape# (GNC-TLS, Algorithm 1 of Yang & Carlone 2020) and of its baselines.

Written from the paper and issue 4, independently of the implementation: the weight update
eq. (A40) is checked against a numerical minimization of eq. (A38), the surrogate eq. (A33)
against its limits, the accuracy against ground truth on the protocol of issue 4 and the
certificate against an independent Shape* solve on the reported inliers.
"""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from bench.bench_shape_sharp import (NOISE_BOUND, outlier_problem, recall_precision, shape_error,
                                     with_box_outliers)
from bench.common import sec71_problem
from shape_estimator.gnc import RobustAltern, ShapeSharp, gnc_weights, initial_mu, tls_objective
from shape_estimator.problem import ProblemError, ShapeProblem
from shape_estimator.rotations import rotation_angle_deg
from shape_estimator.shape_star import ShapeStar
from shape_estimator.solvers import Altern, make_solver

CBAR = 0.05
MU_GRID = (1e-4, 1e-2, 0.1, 0.5, 1.0, 3.0, 10.0, 1e3)


def outlier_process(w, mu, cbar_sq):
    """Phi of eq. (A36)."""
    return mu * (1.0 - w) / (mu + w) * cbar_sq


def surrogate_a33(r_sq, mu, cbar_sq):
    """rho^mu of eq. (A33), written from the paper (not from the implementation)."""
    r_sq = np.asarray(r_sq, float)
    middle = 2.0 * np.sqrt(cbar_sq * r_sq * mu * (mu + 1.0)) - mu * (cbar_sq + r_sq)
    return np.where(r_sq <= mu / (mu + 1.0) * cbar_sq, r_sq,
                    np.where(r_sq >= (mu + 1.0) / mu * cbar_sq, cbar_sq, middle))


def surrogate_by_duality(r_sq, mu, cbar_sq):
    """min_w w r^2 + Phi(w) with the implementation's w (Theorem A2: equals eq. (A33))."""
    w = gnc_weights(np.asarray(r_sq, float), cbar_sq, mu)
    return w * r_sq + outlier_process(w, mu, cbar_sq)


# ---------------------------------------------------------------- weight update, eq. (A40)
def residual_grid(mu):
    """Residuals^2 spread over all three branches of eq. (A40), including both thresholds."""
    cbar_sq = CBAR ** 2
    lower, upper = mu / (mu + 1.0) * cbar_sq, (mu + 1.0) / mu * cbar_sq
    values = np.concatenate([np.geomspace(1e-6, 1e6, 60) * cbar_sq,
                             [0.0, lower, upper, 0.999 * lower, 1.001 * lower, 0.999 * upper,
                              1.001 * upper, np.sqrt(lower * upper)]])
    return np.sort(values)


@pytest.mark.parametrize('mu', MU_GRID)
def test_weight_update_minimizes_eq_a38_numerically(mu):
    cbar_sq = CBAR ** 2
    r_sq = residual_grid(mu)
    weights = gnc_weights(r_sq, cbar_sq, mu)
    for value, w in zip(r_sq, weights):
        def cost(x):
            return x * value + outlier_process(x, mu, cbar_sq)
        inner = minimize_scalar(cost, bounds=(0.0, 1.0), method='bounded', options={'xatol': 1e-12})
        candidates = [(cost(0.0), 0.0), (cost(1.0), 1.0), (inner.fun, inner.x)]
        best_cost, best_w = min(candidates)
        # eq. (A38) is strictly convex in w (Phi'' > 0): the minimizer is unique.
        assert abs(w - best_w) <= 1e-5, (mu, value, w, best_w)
        assert cost(w) <= best_cost + 1e-12 * max(cbar_sq, value), (mu, value)
    assert np.all((weights >= 0.0) & (weights <= 1.0))


@pytest.mark.parametrize('mu', MU_GRID)
def test_black_rangarajan_duality_gives_surrogate_a33(mu):
    """Theorem A2: min_w [w r^2 + Phi(w)] is the surrogate of eq. (A33)."""
    cbar_sq = CBAR ** 2
    r_sq = residual_grid(mu)
    np.testing.assert_allclose(surrogate_by_duality(r_sq, mu, cbar_sq), surrogate_a33(r_sq, mu, cbar_sq),
                               rtol=1e-9, atol=1e-15)


def test_weights_are_continuous_and_nonincreasing_in_the_residual():
    cbar_sq = CBAR ** 2
    r_sq = np.geomspace(1e-4, 1e4, 20001) * cbar_sq
    for mu in MU_GRID:
        weights = gnc_weights(r_sq, cbar_sq, mu)
        assert np.all(np.diff(weights) <= 1e-15), mu
        # no jump where the branches of eq. (A40) meet: 1 at the lower threshold, 0 at the upper
        lower, upper = mu / (mu + 1.0) * cbar_sq, (mu + 1.0) / mu * cbar_sq
        near = gnc_weights(np.array([lower * (1 - 1e-9), lower * (1 + 1e-9),
                                     upper * (1 - 1e-9), upper * (1 + 1e-9)]), cbar_sq, mu)
        np.testing.assert_allclose(near, [1.0, 1.0, 0.0, 0.0], atol=1e-6, err_msg=str(mu))


def test_surrogate_tends_to_tls_as_mu_grows():
    """eq. (A33) with mu -> inf is rho_cbar(r) = min(r^2, cbar^2) (A32); the weights become
    the binary inlier indicator r^2 < cbar^2."""
    cbar_sq = CBAR ** 2
    r_sq = np.concatenate([np.linspace(0.0, 0.98, 50), np.linspace(1.02, 100.0, 50)]) * cbar_sq
    for mu in (1e2, 1e4, 1e6):
        tls = np.minimum(r_sq, cbar_sq)
        error = np.max(np.abs(surrogate_by_duality(r_sq, mu, cbar_sq) - tls))
        assert error <= 2.0 * cbar_sq / mu, mu   # the middle band shrinks like 1 / mu
    weights = gnc_weights(r_sq, cbar_sq, 1e6)
    np.testing.assert_array_equal(weights, (r_sq < cbar_sq).astype(float))
    # tls_objective is eq. (27)'s data term on the visible keypoints.
    prior = np.ones_like(r_sq)
    prior[::7] = 0.0
    assert tls_objective(r_sq, cbar_sq, prior) == pytest.approx(np.sum(tls[prior > 0]), rel=1e-12)


def test_surrogate_is_convex_like_as_mu_vanishes():
    """eq. (A33): rho'' = -2 mu in the middle band, so for mu -> 0 the surrogate is convex over
    any bounded range of residuals (it tends to 2 cbar sqrt(mu) |r|, an L1 cost); for mu = 1
    it is clearly not."""
    cbar_sq = CBAR ** 2
    r = np.linspace(0.0, 50.0 * CBAR, 5001)
    step = r[1] - r[0]

    def curvature(mu):
        rho = surrogate_by_duality(r ** 2, mu, cbar_sq)
        return np.diff(rho, 2) / step ** 2

    for mu in (1e-6, 1e-8):
        assert np.min(curvature(mu)) >= -2.0 * mu - 1e-6, mu
        # and it is nearly the L1 cost 2 cbar sqrt(mu) |r| for cbar <= r <= 50 cbar: the concave
        # part mu (cbar^2 + r^2) is relatively sqrt(mu) (cbar / r + r / cbar) / 2 <= 26 sqrt(mu)
        outer = r >= CBAR
        rho = surrogate_by_duality(r[outer] ** 2, mu, cbar_sq)
        np.testing.assert_allclose(rho, 2.0 * CBAR * np.sqrt(mu) * r[outer], rtol=30.0 * np.sqrt(mu))
    assert np.min(curvature(1.0)) < -1.0


def test_initial_mu_keeps_every_first_residual_in_the_convex_region():
    """mu_0 puts the largest first residual at half the saturation threshold of eq. (A33), so
    no keypoint is rejected (weight 0) at the first iteration."""
    cbar_sq = CBAR ** 2
    rng = np.random.default_rng(3)
    for scale in (2.0, 10.0, 1e3):
        r_sq = (rng.uniform(0.0, scale, size=200) * CBAR) ** 2
        mu = initial_mu(r_sq, cbar_sq)
        saturation = (mu + 1.0) / mu * cbar_sq
        assert saturation == pytest.approx(2.0 * np.max(r_sq), rel=1e-12)
        assert np.all(r_sq < saturation)
        assert np.all(gnc_weights(r_sq, cbar_sq, mu) > 0.0)
        # the smaller mu_0, the flatter the surrogate: -2 mu_0 curvature, mu_0 < cbar^2 / r_max^2
        assert mu < cbar_sq / np.max(r_sq)
    # all residuals well below cbar (r^2 <= cbar^2 / 2): every keypoint starts in the
    # quadratic branch of eq. (A33), i.e. plain least squares, weight 1
    r_sq = (rng.uniform(0.0, 0.99, size=50) * CBAR) ** 2 / 2.0
    np.testing.assert_array_equal(gnc_weights(r_sq, cbar_sq, initial_mu(r_sq, cbar_sq)), 1.0)


# ---------------------------------------------------------------- protocol of issue 4
# (rate, trials): the more outliers, the more trials; Shape# takes ~0.5-1 s per solve at N = 100.
PROTOCOL_TRIALS = {0.0: 4, 0.3: 8, 0.5: 12, 0.7: 16}


@functools.lru_cache(maxsize=None)
def protocol_results(outlier_rate):
    """Shape#, Altern and RobustAltern on the same problems: K = 5, N = 100, sigma = 0.01,
    uniform outliers in the keypoints' bounding box; noise_bound = 5 sigma (see NOISE_BOUND)."""
    rows = []
    for trial in range(PROTOCOL_TRIALS[outlier_rate]):
        rng = np.random.default_rng([4, int(round(100 * outlier_rate)), trial])
        problem, keypoints, true_inliers = outlier_problem(5, outlier_rate, rng)
        row = {'trial': trial}
        for name, solver in (('shape_sharp', ShapeSharp(problem.basis, noise_bound=NOISE_BOUND)),
                             ('robust_altern', RobustAltern(problem.basis, noise_bound=NOISE_BOUND)),
                             ('altern', Altern(problem.basis))):
            estimate = solver.solve(keypoints)
            row[name] = {'rot': rotation_angle_deg(estimate.rotation, problem.rotation),
                         'shape': shape_error(estimate.coefficients, problem.coefficients, problem.basis)}
            if name == 'shape_sharp':
                row[name]['recall'], row[name]['precision'] = recall_precision(estimate.inliers, true_inliers)
                row[name]['certified'] = estimate.certificate.certified
                scored = ShapeProblem.create(keypoints, problem.basis)
                found = np.sum(scored.residuals(estimate.rotation, estimate.translation,
                                                estimate.coefficients) ** 2, axis=1)
                truth = np.sum(scored.residuals(problem.rotation, problem.translation,
                                                problem.coefficients) ** 2, axis=1)
                row[name]['tls'] = tls_objective(found, NOISE_BOUND ** 2, scored.weights)
                row[name]['tls_truth'] = tls_objective(truth, NOISE_BOUND ** 2, scored.weights)
        rows.append(row)
    return rows


# At 70 % outliers GNC sometimes keeps a near-minimal subset that the K-shape model fits
# exactly (the failure mode behind the paper's "empirically robust to 70 %"). Such a trial must
# then be flagged, never certified; most trials must still meet the tolerances.
SUCCESS_RATE_AT_70_PERCENT = 0.75


@pytest.mark.parametrize('outlier_rate', sorted(PROTOCOL_TRIALS))
def test_shape_sharp_accuracy_and_inliers_on_issue_protocol(outlier_rate):
    """Rotation error <= 1 deg, shape error <= 0.05, inlier recall and precision >= 0.95 (issue 4):
    in every trial up to 50 % outliers; at 70 % in at least SUCCESS_RATE_AT_70_PERCENT of the
    trials, with every failing trial reported as not certified."""
    failures, certified_failures = [], []
    rows = protocol_results(outlier_rate)
    for row in rows:
        sharp = row['shape_sharp']
        if not (sharp['rot'] <= 1.0 and sharp['shape'] <= 0.05
                and sharp['recall'] >= 0.95 and sharp['precision'] >= 0.95):
            message = (f"seed [4, {int(round(100 * outlier_rate))}, {row['trial']}]: "
                       f"rot {sharp['rot']:.2f} deg, shape {sharp['shape']:.3f}, recall "
                       f"{sharp['recall']:.2f}, precision {sharp['precision']:.2f}, TLS cost "
                       f"{sharp['tls']:.4f} vs {sharp['tls_truth']:.4f} at the ground truth")
            failures.append(message)
            if sharp['certified']:
                certified_failures.append(message)
    assert not certified_failures, 'wrong estimates reported as certified:\n' + '\n'.join(certified_failures)
    allowed = 0 if outlier_rate < 0.7 else int((1.0 - SUCCESS_RATE_AT_70_PERCENT) * len(rows))
    assert len(failures) <= allowed, (f'{len(failures)} of {len(rows)} trials at {outlier_rate:.0%} '
                                      f'outliers fail (at most {allowed} allowed):\n' + '\n'.join(failures))


@pytest.mark.parametrize('outlier_rate', [0.5, 0.7])
def test_local_baselines_do_measurably_worse_from_50_percent(outlier_rate):
    """Median rotation and shape errors of Altern and RobustAltern at least 3x those of Shape#
    on the same problems (and the baselines above Shape#'s tolerance somewhere)."""
    rows = protocol_results(outlier_rate)
    medians = {name: {metric: float(np.median([row[name][metric] for row in rows]))
                      for metric in ('rot', 'shape')}
               for name in ('shape_sharp', 'robust_altern', 'altern')}
    for baseline in ('robust_altern', 'altern'):
        for metric in ('rot', 'shape'):
            assert medians[baseline][metric] >= 3.0 * medians['shape_sharp'][metric], (baseline, metric, medians)
    # Shape#'s median meets the issue's tolerance while Altern's does not
    assert medians['shape_sharp']['rot'] <= 1.0 and medians['shape_sharp']['shape'] <= 0.05, medians
    assert medians['altern']['rot'] > 1.0 and medians['altern']['shape'] > 0.05, medians


def test_without_outliers_shape_sharp_keeps_every_keypoint_and_is_certified():
    for row in protocol_results(0.0):
        assert row['shape_sharp']['recall'] == 1.0 and row['shape_sharp']['precision'] == 1.0
        assert row['shape_sharp']['certified']


# ---------------------------------------------------------------- certificate and inner solvers
def counting_certifier(solver):
    """Count the Shape* solves a ShapeSharp runs (its certifier), to see which inner solver ran."""
    calls = []
    original = solver.certifier.solve_problem

    def wrapped(problem, *args, **kwargs):
        calls.append(problem)
        return original(problem, *args, **kwargs)

    solver.certifier.solve_problem = wrapped
    return calls


@pytest.fixture(scope='module')
def half_outliers():
    rng = np.random.default_rng(11)
    return outlier_problem(5, 0.5, rng)


def test_reported_certificate_is_shape_star_on_the_final_inliers(half_outliers):
    problem, keypoints, true_inliers = half_outliers
    estimate = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND).solve(keypoints)
    inliers = estimate.inliers
    assert inliers.dtype == bool and inliers.shape == (100,)
    recall, precision = recall_precision(inliers, true_inliers)
    assert recall >= 0.95 and precision >= 0.95

    independent = ShapeStar(problem.basis).solve(keypoints, weights=inliers.astype(float))
    assert independent.certificate.certified and estimate.certificate.certified
    scale = independent.objective
    assert estimate.objective == pytest.approx(independent.objective, rel=1e-6)
    assert estimate.certificate.lower_bound == pytest.approx(independent.certificate.lower_bound,
                                                             abs=1e-5 * scale)
    assert rotation_angle_deg(estimate.rotation, independent.rotation) < 1e-3
    np.testing.assert_allclose(estimate.coefficients, independent.coefficients, rtol=1e-4, atol=1e-6)

    # the objective is eq. (11) with the final 0/1 weights, and the lower bound is valid:
    # no point, the ground truth included, does better on those weights
    final = ShapeProblem.create(keypoints, problem.basis, weights=inliers.astype(float))
    assert estimate.objective == pytest.approx(
        final.objective(estimate.rotation, estimate.translation, estimate.coefficients), rel=1e-9)
    truth_value = final.objective(problem.rotation, final.optimal_translation(problem.rotation, problem.coefficients),
                                  problem.coefficients)
    assert estimate.certificate.lower_bound <= truth_value
    assert estimate.certificate.lower_bound <= estimate.objective * (1 + 1e-9)
    assert estimate.certificate.relative_gap <= estimate.certificate.gap_tolerance


def test_local_inner_solver_is_reported_and_runs_shape_star_only_at_the_end(half_outliers):
    problem, keypoints, _ = half_outliers
    solver = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND, inner_solver='local')
    calls = counting_certifier(solver)
    estimate = solver.solve(keypoints)
    assert estimate.inner_solver == 'local' and estimate.solver == 'shape_sharp'
    assert estimate.iterations > 2
    assert len(calls) == 1          # the final certificate only (first_solver='local')
    np.testing.assert_array_equal(calls[-1].weights, estimate.inliers.astype(float))


def test_shape_star_first_solver_runs_shape_star_at_start_and_end(half_outliers):
    problem, keypoints, _ = half_outliers
    solver = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND, first_solver='shape_star')
    calls = counting_certifier(solver)
    estimate = solver.solve(keypoints)
    assert len(calls) == 2          # the first iteration (all weights 1) and the final certificate
    np.testing.assert_array_equal(calls[0].weights, np.ones(len(keypoints)))
    np.testing.assert_array_equal(calls[-1].weights, estimate.inliers.astype(float))
    assert estimate.certificate.certified and rotation_angle_deg(estimate.rotation, problem.rotation) < 1.0


def small_problem(outlier_rate, seed=7):
    """K = 3, N = 40: small enough for a Shape* solve at every GNC iteration."""
    rng = np.random.default_rng(seed)
    problem = sec71_problem(3, rng, num_keypoints=40)
    keypoints, inliers = with_box_outliers(problem.keypoints, outlier_rate, rng)
    return problem, keypoints, inliers


def test_shape_star_inner_solver_runs_shape_star_every_iteration_and_agrees_with_local():
    problem, keypoints, true_inliers = small_problem(0.3)
    paper = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND, inner_solver='shape_star')
    calls = counting_certifier(paper)
    by_paper = paper.solve(keypoints)
    assert by_paper.inner_solver == 'shape_star'
    assert len(calls) == by_paper.iterations + 1   # every iteration and the final certificate
    by_local = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND).solve(keypoints)
    for estimate in (by_paper, by_local):
        assert rotation_angle_deg(estimate.rotation, problem.rotation) <= 1.0
        assert shape_error(estimate.coefficients, problem.coefficients, problem.basis) <= 0.05
        assert min(recall_precision(estimate.inliers, true_inliers)) >= 0.95
        assert estimate.certificate.certified
    np.testing.assert_array_equal(by_paper.inliers, by_local.inliers)
    assert by_paper.objective == pytest.approx(by_local.objective, rel=1e-6)


def test_shape_star_inner_solver_without_outliers_keeps_all_keypoints():
    problem, keypoints, _ = small_problem(0.0, seed=8)
    estimate = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND, inner_solver='shape_star').solve(keypoints)
    assert np.all(estimate.inliers) and estimate.certificate.certified
    assert rotation_angle_deg(estimate.rotation, problem.rotation) <= 1.0


# ---------------------------------------------------------------- determinism, result contents
def test_deterministic_for_the_same_input(half_outliers):
    problem, keypoints, _ = half_outliers
    first = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND).solve(keypoints)
    second = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND).solve(keypoints.copy())
    for name in ('rotation', 'translation', 'coefficients', 'weights', 'inliers'):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name), err_msg=name)
    assert first.objective == second.objective and first.iterations == second.iterations
    assert first.certificate.lower_bound == second.certificate.lower_bound

    # The same solver object again (Shape* warm-starts SCS from its previous solve): the same
    # discrete decisions, and values equal up to the SCS tolerance.
    reused = ShapeSharp(problem.basis, noise_bound=NOISE_BOUND)
    once, twice = reused.solve(keypoints), reused.solve(keypoints)
    np.testing.assert_array_equal(once.inliers, twice.inliers)
    assert once.iterations == twice.iterations
    assert once.certificate.certified == twice.certificate.certified
    assert rotation_angle_deg(once.rotation, twice.rotation) < 1e-4
    assert twice.objective == pytest.approx(once.objective, rel=1e-6)


def test_result_dictionary_carries_inliers_weights_iterations_and_inner_solver(half_outliers):
    problem, keypoints, _ = half_outliers
    estimate = make_solver('shape_sharp', problem.basis, noise_bound=NOISE_BOUND).solve(keypoints)
    data = json.loads(json.dumps(estimate.to_dict()))
    assert data['solver'] == 'shape_sharp' and data['inner_solver'] == 'local'
    assert data['inliers'] == [bool(v) for v in estimate.inliers]
    assert len(data['weights']) == 100 and all(0.0 <= w <= 1.0 for w in data['weights'])
    assert data['iterations'] == estimate.iterations >= 1
    assert data['certificate']['certified'] is True
    # the inliers are the keypoints whose final GNC weight is above one half
    np.testing.assert_array_equal(estimate.inliers, estimate.weights > 0.5)


def test_shape_sharp_is_exported_at_package_level():
    """Issue 4: `from shape_estimator import ShapeSharp`."""
    from shape_estimator import ShapeSharp as exported
    assert exported is ShapeSharp


def test_command_line_with_shape_sharp_reports_inliers(tmp_path, capsys):
    from shape_estimator.cli import estimate as cli
    problem, keypoints, true_inliers = small_problem(0.3, seed=9)
    path = tmp_path / 'problem.json'
    path.write_text(json.dumps({'keypoints': keypoints.tolist(), 'basis': problem.basis.tolist()}))
    output = tmp_path / 'result.json'
    assert cli.main(['--input', str(path), '--solver', 'shape_sharp', '--noise-bound', str(NOISE_BOUND),
                     '--output', str(output)]) == 0
    result = json.loads(output.read_text())
    assert min(recall_precision(result['inliers'], true_inliers)) >= 0.95
    assert rotation_angle_deg(np.array(result['rotation']), problem.rotation) <= 1.0
    assert cli.main(['--input', str(path), '--solver', 'shape_sharp']) == 2
    assert 'noise_bound' in capsys.readouterr().err


# ---------------------------------------------------------------- missing keypoints, bad input
def test_the_collapse_retry_runs_only_when_the_visible_keypoints_could_escape_the_collapse(monkeypatch):
    """K = 12: 12 or fewer visible keypoints are a collapse even all kept (2 n < K + 5 + 8),
    so after a collapsed first pass graduated() retries only with 13 or more (one pass per
    COLLAPSE_RETRY_BOUND_FACTORS factor)."""
    from shape_estimator import gnc
    rng = np.random.default_rng(12)
    basis = rng.normal(size=(12, 20, 3))
    solver = ShapeSharp(basis, noise_bound=NOISE_BOUND)
    passes = []
    original = solver._gnc_pass

    def first_pass_collapses(problem, noise_sq, weights, state):
        kept, state, iterations, cost = original(problem, noise_sq, weights, state)
        if not passes:
            kept = np.where(np.arange(kept.size) < 3, 1.0, 0.0)      # 3 keypoints kept: a collapse
        passes.append(1)
        return kept, state, iterations, cost
    monkeypatch.setattr(solver, '_gnc_pass', first_pass_collapses)
    keypoints = sec71_problem(12, rng, basis=basis).keypoints
    for visible, expected in ((9, 1), (12, 1), (13, 1 + len(gnc.COLLAPSE_RETRY_BOUND_FACTORS)),
                              (20, 1 + len(gnc.COLLAPSE_RETRY_BOUND_FACTORS))):
        weights = np.where(np.arange(20) < visible, 1.0, 0.0)
        passes.clear()
        solver.graduated(ShapeProblem.create(keypoints, basis, weights))
        assert len(passes) == expected, (visible, len(passes))


def test_missing_keypoints_stay_excluded_and_are_never_inliers():
    rng = np.random.default_rng(21)
    problem, keypoints, true_inliers = outlier_problem(5, 0.3, rng)
    weights = np.ones(100)
    missing = np.concatenate([np.flatnonzero(true_inliers)[:10], np.flatnonzero(~true_inliers)[:5]])
    weights[missing] = 0.0
    # A missing keypoint placed exactly where the true shape projects would be an inlier if it
    # were counted; placed far away it would wreck a fit that used it. Neither may matter.
    exact = problem.keypoints.copy()
    exact[~true_inliers] = keypoints[~true_inliers]
    clean = ShapeProblem.create(exact, problem.basis)
    exact[missing] = exact[missing] - clean.residuals(problem.rotation, problem.translation,
                                                      problem.coefficients)[missing]
    far = exact.copy()
    far[missing] = 1e3
    estimates = [ShapeSharp(problem.basis, noise_bound=NOISE_BOUND).solve(points, weights)
                 for points in (exact, far)]
    for estimate in estimates:
        assert not np.any(estimate.inliers[missing])
        np.testing.assert_array_equal(estimate.weights[missing], 0.0)
        visible = weights > 0
        recall, precision = recall_precision(estimate.inliers[visible], true_inliers[visible])
        assert recall >= 0.95 and precision >= 0.95
        assert rotation_angle_deg(estimate.rotation, problem.rotation) <= 1.0
        assert shape_error(estimate.coefficients, problem.coefficients, problem.basis) <= 0.05
        assert estimate.certificate.certified
    # the coordinates of missing keypoints have no influence at all
    assert rotation_angle_deg(estimates[0].rotation, estimates[1].rotation) < 1e-6
    np.testing.assert_allclose(estimates[0].coefficients, estimates[1].coefficients, rtol=1e-6)
    np.testing.assert_array_equal(estimates[0].inliers, estimates[1].inliers)


@pytest.mark.parametrize('noise_bound', [0.0, -0.05, float('nan'), float('inf')])
def test_bad_noise_bound_is_rejected_by_name(noise_bound):
    basis = np.random.default_rng(0).normal(size=(3, 10, 3))
    for build in (lambda: ShapeSharp(basis, noise_bound=noise_bound),
                  lambda: make_solver('shape_sharp', basis, noise_bound=noise_bound),
                  lambda: RobustAltern(basis, noise_bound=noise_bound)):
        with pytest.raises(ProblemError) as error:
            build()
        assert error.value.field == 'noise_bound'
        assert 'noise_bound' in str(error.value)


@pytest.mark.parametrize('field, options', [
    ('inner_solver', {'inner_solver': 'shape_sharp'}),
    ('inner_solver', {'inner_solver': 'LOCAL'}),
    ('mu_growth', {'mu_growth': 1.0}),
    ('mu_growth', {'mu_growth': 0.5}),
    ('mu_growth', {'mu_growth': float('nan')}),
])
def test_bad_parameters_are_rejected_by_name(field, options):
    basis = np.random.default_rng(0).normal(size=(3, 10, 3))
    with pytest.raises(ProblemError) as error:
        ShapeSharp(basis, noise_bound=CBAR, **options)
    assert error.value.field == field and field in str(error.value)


def test_bad_keypoints_are_rejected_by_name():
    basis = np.random.default_rng(0).normal(size=(3, 10, 3))
    solver = ShapeSharp(basis, noise_bound=CBAR)
    with pytest.raises(ProblemError) as error:
        solver.solve(np.zeros((9, 2)))
    assert error.value.field == 'keypoints'
    with pytest.raises(ProblemError) as error:
        solver.solve(np.random.default_rng(1).normal(size=(10, 2)), weights=np.zeros(10))
    assert error.value.field == 'weights'
