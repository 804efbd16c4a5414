"""Bilinear branch and bound (Chandraker & Kriegman 2008): relaxations, bounds, baseline and the
solver against ground truth and independent checks, on the synthetic data of Sec. 6.1 at small
sizes (the full-size runs are in bench/bench_bilinear.py)."""
import numpy as np
import pytest

from shape_estimator import ProblemError, ShapeProblem, ShapeStar
from shape_estimator.bilinear.baseline import linear_regression_svd
from shape_estimator.bilinear.bounds import camera_box
from shape_estimator.bilinear.local import alternate, fit_alpha, orthographic_camera
from shape_estimator.bilinear.model import BilinearProblem
from shape_estimator.bilinear.relaxation import Box, McCormickRelaxation, TighteningRound, orthographic_possible
from shape_estimator.bilinear.solver import BilinearBnB
from shape_estimator.bilinear.synthetic import sec61_errors, sec61_scene
from shape_estimator.rotations import random_rotation, rotation_angle_deg
from shape_estimator.solvers import make_solver

EPSILON = 1e-3


def _problem(scene, norm, weights=None):
    return BilinearProblem.create(ShapeProblem.create(scene.keypoints, scene.exemplars, weights), norm)


def _multistart(problem, rng, starts=12):
    """Best alternation (affine camera) from random cameras: an independent check of the optimum."""
    best = None
    for start in range(starts):
        camera = rng.normal(size=6) * np.abs(problem.normalized_camera(np.ones((2, 3)))).max()
        point = alternate(problem, camera, iterations=200)
        best = point if best is None or point.objective < best.objective else best
    return best


# ---------------------------------------------------------------------- input checks
@pytest.mark.parametrize('options, field', [
    (dict(norm='l3'), 'norm'),
    (dict(alpha=0.1), 'alpha'),
    (dict(epsilon=0.0), 'epsilon'),
    (dict(epsilon=1.5), 'epsilon'),
    (dict(max_nodes=0), 'max_nodes'),
    (dict(time_limit_s=-1.0), 'time_limit_s'),
    (dict(sx=0.0), 'sx'),
])
def test_bad_options_name_their_field(options, field):
    basis = np.random.default_rng(0).uniform(-1, 1, size=(3, 10, 3))
    with pytest.raises(ProblemError) as error:
        BilinearBnB(basis, **options)
    assert error.value.field == field


def test_registry_builds_both_norms_with_pipeline_options():
    basis = np.random.default_rng(0).uniform(-1, 1, size=(3, 10, 3))
    l1 = make_solver('bnb_l1', basis, alpha=0.0, sx=2.0, sy=2.0, noise_bound=5.0)
    l2 = make_solver('bnb_l2', basis, alpha=0.0, sx=1.0, sy=1.0)
    assert (l1.name, l2.name) == ('bnb_l1', 'bnb_l2')


# ---------------------------------------------------------------------- relaxation and bounds
@pytest.mark.parametrize('sequential', [False, True])
@pytest.mark.parametrize('norm', ['l1', 'l2'])
def test_relaxation_bounds_and_tightening_keep_the_true_point(norm, sequential):
    """For random boxes around the true (camera, alpha) the safe bound never exceeds the true
    objective, and tightening with that objective as cutoff never removes the true point
    (Jacobi and Gauss-Seidel tightening)."""
    rng = np.random.default_rng(1)
    for trial in range(3):
        scene = sec61_scene(4, 25, 1.0, rng)
        problem = _problem(scene, norm)
        camera = problem.normalized_camera(scene.camera).ravel()
        value = problem.objective(camera, scene.alpha)
        relaxation = McCormickRelaxation(problem)
        for width in (0.5, 0.05):
            low = camera - width * rng.uniform(0.1, 1.0, size=6)
            high = camera + width * rng.uniform(0.1, 1.0, size=6)
            box = Box(low, high, np.zeros(4), np.ones(4))
            assert relaxation.lower_bound(box, value * 1.5).bound <= value * (1 + 1e-9)
            tightened = relaxation.tighten(box, value * (1 + 1e-9), range(10), sequential=sequential)
            assert tightened is not None
            assert np.all(tightened.camera_lo <= camera + 1e-9) and np.all(camera - 1e-9 <= tightened.camera_hi)
            assert np.all(tightened.alpha_lo <= scene.alpha + 1e-9)
            assert np.all(scene.alpha - 1e-9 <= tightened.alpha_hi)
            # and it does shrink the coefficient box
            assert np.mean(tightened.alpha_hi - tightened.alpha_lo) < 0.9
            assert relaxation.lower_bound(tightened, value * 1.5).bound <= value * (1 + 1e-9)


@pytest.mark.parametrize('norm', ['l1', 'l2'])
def test_shared_rounds_and_dual_tightening_keep_the_true_point(norm):
    """Two threads sharing one TighteningRound (each rebuilding from the other's bounds), then
    the round's multipliers re-evaluated over the shrunk box (dual_tighten), and a second
    shared round warm-started from the first: the true point always stays in the box, the
    re-evaluated multipliers shrink it further, and a mid-round check sees the current box."""
    import threading
    rng = np.random.default_rng(12)
    for trial in range(2):
        scene = sec61_scene(4, 25, 1.0, rng)
        problem = _problem(scene, norm)
        camera = problem.normalized_camera(scene.camera).ravel()
        cutoff = problem.objective(camera, scene.alpha) * (1 + 1e-9)
        relaxations = [McCormickRelaxation(problem) for _ in range(2)]
        box = Box(camera - 0.5, camera + 0.5, np.zeros(4), np.ones(4))
        bases, duals, checked = {}, {}, []

        def contains(b):
            return (np.all(b.camera_lo <= camera + 1e-9) and np.all(camera - 1e-9 <= b.camera_hi)
                    and np.all(b.alpha_lo <= scene.alpha + 1e-9) and np.all(scene.alpha - 1e-9 <= b.alpha_hi))

        for round_ in range(2):
            work = TighteningRound(box, range(10), check_every=5,
                                   check=lambda relaxation, b: checked.append(contains(b)) or False)
            threads = [threading.Thread(target=relaxations[k].tighten, args=(box, cutoff, range(10)),
                                        kwargs=dict(bases=bases, sequential=True, shared=work, duals=duals))
                       for k in range(2)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            shared = work.snapshot()
            assert shared is not None and contains(shared)
            assert 0 < len(duals) <= 20
            again = relaxations[0].dual_tighten(shared, cutoff, duals, passes=2)
            assert again is not None and contains(again)
            width = lambda b: b.camera_width.sum() + (b.alpha_hi - b.alpha_lo).sum()
            assert width(again) <= width(shared) + 1e-12
            box = again
        assert checked and all(checked)
        assert np.mean(box.alpha_hi - box.alpha_lo) < 0.5


def test_relaxation_is_exact_for_a_point_box():
    """With a degenerate camera box the McCormick envelopes are exact: the bound is the convex
    fit of alpha for that camera."""
    scene = sec61_scene(4, 25, 1.0, np.random.default_rng(2))
    for norm in ('l1', 'l2'):
        problem = _problem(scene, norm)
        camera = problem.normalized_camera(scene.camera).ravel()
        _, best = fit_alpha(problem, camera)
        bound = McCormickRelaxation(problem).lower_bound(Box(camera, camera, np.zeros(4), np.ones(4)),
                                                         2 * best).bound
        assert bound == pytest.approx(best, rel=1e-6)


def test_orthographic_pruning_test():
    rotation = random_rotation(np.random.default_rng(3))
    camera = (1.3 * rotation[:2]).ravel()
    assert orthographic_possible(Box(camera - 0.01, camera + 0.01, np.zeros(2), np.ones(2)))
    skewed = camera.copy()
    skewed[3:] *= 1.5                                  # second row 1.5 times longer
    assert not orthographic_possible(Box(skewed - 0.01, skewed + 0.01, np.zeros(2), np.ones(2)))


@pytest.mark.parametrize('norm', ['l1', 'l2'])
def test_camera_box_holds_the_good_cameras(norm):
    """The data box must contain every camera at least as good as U: the true camera (for U =
    its objective) and the local optimum."""
    rng = np.random.default_rng(4)
    for trial in range(3):
        scene = sec61_scene(5, 30, 1.0, rng, outlier_fraction=0.1)
        problem = _problem(scene, norm)
        camera = problem.normalized_camera(scene.camera).ravel()
        value = problem.objective(camera, scene.alpha)
        box = camera_box(problem, value)
        assert box.proven
        assert np.all(box.lower <= camera) and np.all(camera <= box.upper)
        local = alternate(problem, camera)
        assert np.all(box.lower <= local.camera) and np.all(local.camera <= box.upper)


def test_direction_bounds_are_below_the_exact_distance():
    """The batched lower bounds of h(v) = dist(0, conv{X_i v}) used for the camera box are
    below h(v) computed independently (SLSQP over the simplex) and not far from it."""
    from scipy.optimize import minimize
    from shape_estimator.bilinear.bounds import _direction_bounds
    rng = np.random.default_rng(15)
    scene = sec61_scene(5, 30, 1.0, rng)
    problem = _problem(scene, 'l2')
    omega = problem.weights[:, 0]
    vectors = rng.normal(size=(8, 3))
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    bounds = _direction_bounds(problem, vectors, omega)
    for v, bound in zip(vectors, bounds):
        points = problem.exemplars @ v                                   # (m, n)
        gram = (points * omega) @ points.T
        m = len(points)
        result = minimize(lambda a: a @ gram @ a, np.full(m, 1.0 / m), jac=lambda a: 2 * gram @ a,
                          bounds=[(0, 1)] * m, constraints=[{'type': 'eq', 'fun': lambda a: a.sum() - 1}],
                          method='SLSQP', options=dict(ftol=1e-14, maxiter=500))
        exact = np.sqrt(max(result.fun, 0.0))
        assert bound <= exact * (1 + 1e-6) + 1e-12
        assert bound >= 0.9 * exact


# ---------------------------------------------------------------------- baseline
def test_svd_baseline_is_exact_without_noise_and_fixes_sign_and_scale():
    scene = sec61_scene(4, 40, 0.0, np.random.default_rng(5))
    fit = linear_regression_svd(scene.keypoints, scene.exemplars)
    assert fit.alpha.sum() == pytest.approx(1.0)
    assert np.all(fit.alpha >= 0)
    np.testing.assert_allclose(fit.alpha, scene.alpha, atol=1e-8)
    np.testing.assert_allclose(fit.camera, scene.camera, atol=1e-8)
    np.testing.assert_allclose(fit.offset, scene.offset, atol=1e-8)


# ---------------------------------------------------------------------- the solver
@pytest.mark.parametrize('norm', ['l2', 'l1'])
def test_certified_global_optimum_on_sec61_data(norm):
    """Sec. 6.1 at m = 5, N = 30, 0.5 % noise: certified with gap <= epsilon at exit; the L2
    optimum is no worse than SVD's; no multistart local optimum lies below the lower bound,
    and the branch and bound's point is as good as the best of them."""
    rng = np.random.default_rng(6)
    scene = sec61_scene(5, 30, 0.5, rng)
    solver = BilinearBnB(scene.exemplars, norm=norm, orthographic=False, epsilon=EPSILON, time_limit_s=60)
    estimate = solver.solve(scene.keypoints)
    certificate = estimate.certificate
    assert certificate.certified, certificate.reason
    assert certificate.solver_status == 'optimal'
    assert certificate.relative_gap <= EPSILON
    assert certificate.lower_bound <= estimate.objective
    assert (estimate.objective - certificate.lower_bound) <= EPSILON * estimate.objective
    assert np.isnan(certificate.eig_ratio) and certificate.rank == 0
    assert estimate.solver == f'bnb_{norm}'
    problem = _problem(scene, norm)
    scale = problem.objective_scale
    best_local = _multistart(problem, np.random.default_rng(7))
    assert best_local.objective * scale >= certificate.lower_bound * (1 - 1e-9)
    # the ground truth is a feasible point too: never below the lower bound
    truth = problem.caller_objective(scene.camera, scene.alpha, scene.offset)
    assert truth >= certificate.lower_bound * (1 - 1e-9)
    assert estimate.objective <= best_local.objective * scale * (1 + 1e-6)
    if norm == 'l2':
        fit = linear_regression_svd(scene.keypoints, scene.exemplars)
        svd_value = problem.caller_objective(fit.camera, fit.alpha, fit.offset)
        assert estimate.objective <= svd_value


def test_affine_estimate_reproduces_the_image():
    """Noise-free affine data: the estimate (rotation, coefficients, translation) is the
    documented summary of the camera, and the optimum is the truth."""
    scene = sec61_scene(4, 25, 0.0, np.random.default_rng(8))
    estimate = BilinearBnB(scene.exemplars, norm='l2', orthographic=False).solve(scene.keypoints)
    assert estimate.certificate.certified
    assert estimate.objective <= 1e-12 * np.sum(scene.keypoints ** 2)
    rotation = estimate.rotation
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(estimate.translation, scene.offset, atol=1e-6)
    alpha = estimate.coefficients / estimate.coefficients.sum()
    np.testing.assert_allclose(alpha, scene.alpha, atol=1e-6)


def test_l1_is_robust_to_outliers():
    """Sec. 6.1 with 20 % outliers (moved by 10 % of the image size): the L1 optimum has lower
    camera, coefficient and 3D errors than the L2 optimum and than SVD (sum over trials)."""
    rng = np.random.default_rng(9)
    totals = {name: np.zeros(3) for name in ('l1', 'l2', 'svd')}
    for trial in range(3):
        scene = sec61_scene(4, 40, 0.5, rng, outlier_fraction=0.2)
        for norm in ('l1', 'l2'):
            solver = BilinearBnB(scene.exemplars, norm=norm, orthographic=False, time_limit_s=30)
            estimate = solver.solve(scene.keypoints)
            assert estimate.certificate.certified, estimate.certificate.reason   # global optima compared
            fit = solver.last_fit
            errors = sec61_errors(scene, fit.camera, fit.offset, fit.alpha)
            totals[norm] += [errors['camera'], errors['coefficients'], errors['shape_3d']]
        fit = linear_regression_svd(scene.keypoints, scene.exemplars)
        errors = sec61_errors(scene, fit.camera, fit.offset, fit.alpha)
        totals['svd'] += [errors['camera'], errors['coefficients'], errors['shape_3d']]
    assert np.all(totals['l1'] < totals['l2']), totals
    assert np.all(totals['l1'] < totals['svd']), totals


def test_missing_keypoints_are_dropped():
    """Weight 0 removes a keypoint: corrupting it changes nothing. (One worker thread: with two
    the order in which they share the root's LPs varies from run to run, and so does the
    incumbent, within epsilon.)"""
    scene = sec61_scene(3, 24, 0.5, np.random.default_rng(10))
    weights = np.ones(24)
    weights[[2, 11]] = 0.0
    corrupted = scene.keypoints.copy()
    corrupted[[2, 11]] += 1e3
    solver = BilinearBnB(scene.exemplars, norm='l1', orthographic=False, workers=1)
    clean = solver.solve(scene.keypoints, weights)
    dirty = solver.solve(corrupted, weights)
    assert dirty.certificate.certified
    assert dirty.objective == pytest.approx(clean.objective, rel=1e-6)
    np.testing.assert_allclose(dirty.coefficients, clean.coefficients, atol=1e-5)


def test_limits_end_with_an_honest_uncertified_answer():
    scene = sec61_scene(8, 40, 1.0, np.random.default_rng(11))
    solver = BilinearBnB(scene.exemplars, norm='l1', orthographic=False, max_nodes=1, tighten=False)
    estimate = solver.solve(scene.keypoints)
    certificate = estimate.certificate
    assert not certificate.certified
    assert certificate.solver_status == 'node_limit'
    assert certificate.relative_gap > EPSILON
    assert certificate.lower_bound < estimate.objective
    assert 'gap' in certificate.reason


def test_orthographic_l2_agrees_with_shape_star():
    """Weak-perspective data: orthographic L2 solves Shape*'s problem (eq. (11), alpha = 0).
    Shape* has c >= 0 without sum(c) = 1, the bilinear model alpha in the simplex times the
    camera scale s, so c = s alpha: compare the objectives (same function), the rotations, the
    projected shapes and the coefficients up to their scale."""
    rng = np.random.default_rng(12)
    for trial in range(2):
        scene = sec61_scene(3, 20, 0.5, rng, orthographic=True)
        bnb = BilinearBnB(scene.exemplars, norm='l2', orthographic=True, time_limit_s=60).solve(scene.keypoints)
        star = ShapeStar(scene.exemplars).solve(scene.keypoints)
        assert bnb.certificate.certified, bnb.certificate.reason
        assert star.certificate.certified, star.certificate.reason
        problem = ShapeProblem.create(scene.keypoints, scene.exemplars)
        # the same objective function evaluated at both estimates
        assert problem.objective(bnb.rotation, bnb.translation, bnb.coefficients) == pytest.approx(bnb.objective)
        assert bnb.objective == pytest.approx(star.objective, rel=2 * EPSILON)
        assert rotation_angle_deg(bnb.rotation, star.rotation) < 1.0
        projected = [np.tensordot(e.coefficients, scene.exemplars, axes=1) @ e.rotation[:2].T for e in (bnb, star)]
        np.testing.assert_allclose(projected[0], projected[1], atol=0.02 * scene.image_size)
        np.testing.assert_allclose(bnb.coefficients / bnb.coefficients.sum(),
                                   star.coefficients / star.coefficients.sum(), atol=0.02)
        assert bnb.certificate.lower_bound <= star.objective * (1 + 1e-9)


def test_orthographic_l1_certified_below_independent_points():
    """Orthographic L1 on weak-perspective data with outliers: certified, and its lower bound is
    below the L1 objective of two independent orthographic points: Shape*'s estimate and the
    ground truth."""
    scene = sec61_scene(3, 20, 0.5, np.random.default_rng(16), outlier_fraction=0.1, orthographic=True)
    estimate = BilinearBnB(scene.exemplars, norm='l1', orthographic=True, time_limit_s=60).solve(scene.keypoints)
    assert estimate.certificate.certified, estimate.certificate.reason
    rows = estimate.rotation[:2]
    np.testing.assert_allclose(rows @ rows.T, np.eye(2), atol=1e-9)
    problem = _problem(scene, 'l1')
    star = ShapeStar(scene.exemplars).solve(scene.keypoints)
    scale = star.coefficients.sum()
    star_camera, star_alpha = scale * star.rotation[:2], star.coefficients / scale
    star_value = problem.caller_objective(star_camera, star_alpha, problem.caller_offset(star_camera, star_alpha))
    truth = problem.caller_objective(scene.camera, scene.alpha, scene.offset)
    lower = estimate.certificate.lower_bound
    assert lower <= estimate.objective
    assert lower <= star_value * (1 + 1e-9) and lower <= truth * (1 + 1e-9)
    assert estimate.objective <= min(star_value, truth) / (1 - EPSILON)   # U - L <= eps U, L <= both


def test_orthographic_camera_projection():
    rotation = random_rotation(np.random.default_rng(13))
    camera = (2.0 * rotation[:2]).ravel()
    np.testing.assert_allclose(orthographic_camera(camera), camera, atol=1e-12)
    noisy = camera + 0.01 * np.random.default_rng(14).normal(size=6)
    rows = orthographic_camera(noisy).reshape(2, 3)
    assert rows[0] @ rows[1] == pytest.approx(0.0, abs=1e-12)
    assert np.linalg.norm(rows[0]) == pytest.approx(np.linalg.norm(rows[1]))
