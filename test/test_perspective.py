"""Shape# through the camera (shape_estimator.perspective) against ground truth and independent
checks: the perspective refinement, the reflection twins of (nearly) planar point sets, a view
where only perspective tells the flip apart, inlier re-admission, the weak-perspective
correction of the keypoints, the minimal-sample hypotheses, the certificate against an
independent Shape* solve, and the suspicion behind the OK/WARN status."""
from __future__ import annotations

import numpy as np
import pytest

from shape_estimator.camera import Intrinsics
from shape_estimator.models import BasisModel, load_model
from shape_estimator.perspective import (CameraShapeSharp, Hypothesis, ImageModel, coefficient_variance, consensus_pose,
                                         consensus_weak_perspective, metric_shape, perspective_residuals, planarity,
                                         reflection_twins, refine, shape_information, truncated_cost,
                                         weak_perspective_keypoints)
from shape_estimator.problem import ShapeProblem
from shape_estimator.resources import resolve_share_path
from shape_estimator.rotations import exp_so3, random_rotation, rotation_angle_deg
from shape_estimator.shape_star import ShapeStar
from shape_estimator.synth import SceneConfig, generate_scene, road_rotation

INTRINSICS = Intrinsics(1000.0, 1000.0, 640.0, 360.0)
PINHOLE = ImageModel(INTRINSICS)
CAR = load_model(resolve_share_path('config/models/car.yaml'))


def pinhole(points_camera):
    """The pinhole image, written here from its definition (not from the module)."""
    return np.column_stack([1000.0 * points_camera[:, 0] / points_camera[:, 2] + 640.0,
                            1000.0 * points_camera[:, 1] / points_camera[:, 2] + 360.0])


def toy_basis(seed=0, num_shapes=3, num_points=12):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(num_points, 3))
    return base[None] + 0.3 * rng.normal(size=(num_shapes, num_points, 3))


def car_view(seed, depth=12.0, noise_px=1.0, outlier_rate=0.0, missing_rate=0.2, camera='perspective'):
    config = SceneConfig(camera=camera, rotation='road', depth=depth, noise_px=noise_px, outlier_rate=outlier_rate,
                         missing_rate=missing_rate, fx=1000.0, fy=1000.0)
    return generate_scene(CAR, config, seed)


def test_coefficient_variance_is_that_of_a_uniform_draw_on_the_simplex():
    rng = np.random.default_rng(0)
    for K in (2, 5, 12):
        draws = rng.dirichlet(np.ones(K), 400_000)
        assert coefficient_variance(K) == pytest.approx(draws.var(axis=0).mean(), rel=0.01)


def test_residuals_are_the_pinhole_image():
    rng = np.random.default_rng(1)
    shape = rng.normal(size=(10, 3))
    rotation, position = random_rotation(rng), np.array([0.3, -0.2, 9.0])
    keypoints = rng.uniform(0, 1000, size=(10, 2))
    expected = pinhole(shape @ rotation.T + position) - keypoints
    np.testing.assert_allclose(perspective_residuals(rotation, position, shape, keypoints, PINHOLE), expected)
    behind = perspective_residuals(rotation, np.array([0.0, 0.0, -9.0]), shape, keypoints, PINHOLE)
    assert np.all(np.isinf(behind))


@pytest.mark.parametrize('seed', range(3))
def test_refine_recovers_pose_and_shape_on_the_simplex(seed):
    rng = np.random.default_rng(seed)
    basis = CAR.shapes
    truth = rng.dirichlet(np.ones(len(basis)))
    rotation = road_rotation(rng.uniform(0, 2 * np.pi), np.radians(10.0), 0.0)
    position = np.array([0.5, 1.0, 9.0])
    keypoints = pinhole(metric_shape(basis, truth) @ rotation.T + position)
    start = refine(exp_so3([0.05, -0.04, 0.03]) @ rotation, position + [0.2, -0.1, 0.8],
                   np.full(len(basis), 1.0 / len(basis)), keypoints, np.ones(basis.shape[1]), basis, PINHOLE,
                   fit_shape=True, iterations=60)
    assert rotation_angle_deg(start.rotation, rotation) < 1e-3
    np.testing.assert_allclose(start.position, position, atol=1e-4)
    assert np.all(start.coefficients >= 0) and start.coefficients.sum() == pytest.approx(1.0, abs=1e-12)
    # The shape, not necessarily the coefficients (the car's exemplars are nearly dependent).
    assert np.max(np.abs(metric_shape(basis, start.coefficients) - metric_shape(basis, truth))) < 1e-3
    assert np.max(np.abs(start.residuals)) < 1e-4


def test_weak_image_model_is_eq_10():
    rng = np.random.default_rng(2)
    shape, rotation = rng.normal(size=(8, 3)), random_rotation(rng)
    scale, translation = 40.0, np.array([300.0, 200.0])
    keypoints = scale * shape @ rotation[:2].T + translation
    position = np.array([translation[0] / scale, translation[1] / scale, 1.0 / scale])
    residuals = perspective_residuals(rotation, position, shape, keypoints, ImageModel.weak_perspective())
    assert np.max(np.abs(residuals)) < 1e-9


def test_reflection_twin_of_a_planar_set_has_the_same_weak_image():
    rng = np.random.default_rng(3)
    plane = np.column_stack([rng.uniform(-2, 2, 9), rng.uniform(-1, 1, 9), np.zeros(9)])
    tilt = exp_so3([0.3, -0.2, 0.1])
    points = plane @ tilt.T + [0.1, 0.2, 0.3]                      # a tilted plane, off the origin
    rotation = random_rotation(rng)
    (twin,) = reflection_twins(rotation, points)
    assert np.allclose(twin @ twin.T, np.eye(3)) and np.linalg.det(twin) == pytest.approx(1.0)
    assert rotation_angle_deg(twin, rotation) > 1.0
    centred = points - points.mean(axis=0)
    np.testing.assert_allclose(centred @ twin[:2].T, centred @ rotation[:2].T, atol=1e-12)
    assert planarity(points) < 1e-12


def planar_basis():
    """Two planar exemplars (a flat, plate-like object): every subset is planar."""
    rng = np.random.default_rng(4)
    plane = np.column_stack([rng.uniform(-1.5, 1.5, 12), rng.uniform(-1.0, 1.0, 12), np.zeros(12)])
    return np.stack([plane, plane * [1.1, 0.9, 0.0]])


def test_only_perspective_tells_the_flip_apart():
    basis = planar_basis()
    coefficients = np.array([0.5, 0.5])
    shape = metric_shape(basis, coefficients)
    rotation = exp_so3([0.6, 0.4, 0.0]) @ np.diag([1.0, -1.0, -1.0])    # the plane tilted 40 degrees
    position = np.array([0.2, -0.1, 5.0])                               # close: strong perspective
    keypoints = pinhole(shape @ rotation.T + position)
    (twin,) = reflection_twins(rotation, shape)
    centroid = shape.mean(axis=0)
    twin_position = position + (rotation - twin) @ centroid
    # Weak perspective cannot tell them apart (the twin keeps the centroid's image and the scale) ...
    weak = ImageModel.weak_perspective()
    weak_position = np.array([3.0, -2.0, 0.02])
    weak_keypoints = perspective_residuals(rotation, weak_position, shape, np.zeros((12, 2)), weak)
    weak_twin = weak_position + (rotation - twin) @ centroid
    weak_twin[2] = weak_position[2]
    assert np.max(np.abs(perspective_residuals(twin, weak_twin, shape, weak_keypoints, weak))) < 1e-9
    # ... perspective can: the twin misses the pinhole image by pixels, the truth by none.
    twin_residuals = perspective_residuals(twin, twin_position, shape, keypoints, PINHOLE)
    assert np.sqrt(np.mean(np.sum(twin_residuals ** 2, axis=1))) > 1.0
    solver = CameraShapeSharp(basis, noise_bound=10.0, intrinsics=INTRINSICS)
    found = solver.solve(keypoints, np.ones(12))
    assert rotation_angle_deg(found.rotation, rotation) < 0.1
    np.testing.assert_allclose(found.position, position, atol=1e-3)


@pytest.mark.parametrize('seed', range(3))
def test_a_flipped_near_planar_start_is_repaired_by_its_twin(seed):
    """The failure mode of weak-perspective GNC on the car: a nearly planar kept set and the
    rotation in its reflection basin (on those keypoints as good as the truth). Started there,
    the twin hypothesis finds the truth, which all visible keypoints prefer."""
    scene = car_view(5 + seed, depth=10.0, camera='weak')
    truth = scene.truth
    visible = scene.weights > 0
    shape = truth.shape
    # the 6 visible keypoints nearest to a plane (the kind of subset GNC keeps)
    centred = shape[visible] - shape[visible].mean(axis=0)
    normal = np.linalg.svd(centred)[2][-1]
    flat = np.flatnonzero(visible)[np.argsort(np.abs(centred @ normal))[:6]]
    keep = np.zeros_like(visible)
    keep[flat] = True
    (flipped,) = reflection_twins(truth.rotation, shape[flat])
    assert rotation_angle_deg(flipped, truth.rotation) > 30.0
    weak = ImageModel.weak_perspective()
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, certify_evaluations=0, sdp_fallback=False)
    position = np.array([*(truth.translation / truth.scale), 1.0 / truth.scale])
    start = position + (truth.rotation - flipped) @ shape[flat].mean(axis=0)
    start[2] = position[2]
    posed = solver._robust_fit('start', flipped, start, truth.metric_coefficients, scene.keypoints, keep,
                               weak, fit_shape=False)
    assert rotation_angle_deg(posed.fit.rotation, truth.rotation) > 30.0
    flipped_cost = truncated_cost(posed.fit.residual_norms_sq(), visible, 100.0)     # on every visible keypoint
    twins = solver._with_twins(posed, scene.keypoints, visible, weak)[1:]
    best = min(twins, key=lambda fit: fit.cost)
    assert rotation_angle_deg(best.fit.rotation, truth.rotation) < 2.0
    assert best.cost < flipped_cost


def test_inliers_are_readmitted_after_the_shape_is_fitted():
    """Close to the camera, the mean car misses true inliers by more than the noise bound; the
    pose-and-shape fit with re-admission recovers every one of them."""
    scene = car_view(2, depth=8.0, noise_px=0.5, missing_rate=0.0)
    truth, visible = scene.truth, scene.weights > 0
    solver = CameraShapeSharp(CAR.shapes, noise_bound=4.0, intrinsics=INTRINSICS)
    mean = solver.mean_coefficients
    residuals = perspective_residuals(truth.rotation, truth.position, metric_shape(CAR.shapes, mean),
                                      scene.keypoints, PINHOLE)
    first = visible & (np.sum(residuals ** 2, axis=1) < 16.0)
    assert np.count_nonzero(first) < np.count_nonzero(truth.inliers)        # the mean shape alone misses some
    fit = solver._robust_fit('truth', truth.rotation, truth.position, mean, scene.keypoints, visible, PINHOLE,
                             fit_shape=True)
    np.testing.assert_array_equal(fit.inliers, truth.inliers)


def test_weak_perspective_keypoints_satisfy_eq_10():
    scene = car_view(7, depth=9.0, noise_px=0.0, missing_rate=0.0)
    truth = scene.truth
    mask = np.ones(len(scene.keypoints), dtype=bool)
    corrected, reference = weak_perspective_keypoints(truth.rotation, truth.position, truth.shape, scene.keypoints,
                                                      PINHOLE, mask)
    scale = 1000.0 / reference
    translation = 1000.0 * truth.position[:2] / reference + [640.0, 360.0]
    np.testing.assert_allclose(corrected, scale * truth.shape @ truth.rotation[:2].T + translation, atol=1e-9)
    assert reference == pytest.approx(np.mean((truth.shape @ truth.rotation.T + truth.position)[:, 2]))


def test_minimal_sample_hypotheses_find_the_pose_among_outliers():
    scene = car_view(11, depth=15.0, noise_px=0.0, outlier_rate=0.5, missing_rate=0.0)
    truth = scene.truth
    found = consensus_pose(truth.shape, scene.keypoints, INTRINSICS, 5.0, 500)
    assert found is not None and rotation_angle_deg(found[0], truth.rotation) < 1e-3
    weak = car_view(11, depth=15.0, noise_px=0.0, outlier_rate=0.5, missing_rate=0.0, camera='weak')
    ((rotation, scale, translation),) = consensus_weak_perspective(weak.truth.shape, weak.keypoints, 5.0)
    assert rotation_angle_deg(rotation, weak.truth.rotation) < 1e-6
    assert scale == pytest.approx(weak.truth.scale) and np.allclose(translation, weak.truth.translation)


@pytest.mark.parametrize('camera', ['weak', 'perspective'])
def test_car_views_with_outliers_end_at_the_truth(camera):
    intrinsics = INTRINSICS if camera == 'perspective' else None
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=intrinsics, certify_evaluations=0,
                              sdp_fallback=False)
    for seed in range(6):
        scene = car_view(100 + seed, depth=15.0, noise_px=1.5, outlier_rate=0.5, camera=camera)
        found = solver.solve(scene.keypoints, scene.weights)
        assert rotation_angle_deg(found.rotation, scene.truth.rotation) < 5.0
        assert not found.suspect
        np.testing.assert_array_equal(found.weak.inliers, scene.truth.inliers)
        assert not found.weak.certificate.certified and 'not searched' in found.weak.certificate.reason


def test_the_shape_prior_beats_the_mean_shape_and_no_prior():
    """The estimated shape is closer to the truth than the category mean, and the prior helps."""
    errors = {1.0: [], 0.0: [], 'mean': []}
    solvers = {weight: CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=INTRINSICS, shape_prior=weight,
                                        certify_evaluations=0, sdp_fallback=False) for weight in (1.0, 0.0)}
    for seed in range(30):
        scene = car_view(200 + seed, depth=12.0, noise_px=1.5, outlier_rate=0.3)
        true_shape = scene.truth.shape
        for weight, solver in solvers.items():
            found = solver.solve(scene.keypoints, scene.weights)
            errors[weight].append(np.mean(np.linalg.norm(metric_shape(CAR.shapes, found.coefficients) - true_shape,
                                                         axis=1)))
        errors['mean'].append(np.mean(np.linalg.norm(CAR.shapes.mean(axis=0) - true_shape, axis=1)))
    medians = {key: float(np.median(value)) for key, value in errors.items()}
    assert medians[1.0] < 0.8 * medians['mean'] and medians[1.0] < medians[0.0], medians


def test_certificate_agrees_with_an_independent_shape_star_solve():
    """Every certificate the solver reports is checked here against Shape* (SCS path) solving
    the same corrected problem (with the estimate's shape prior) independently, and against a
    search of that problem that uses no relaxation (test/global_minimum.py): the lower bound
    never exceeds either optimum, and 'certified' means the weak form is that problem's optimum
    within the gap and the published rotation lies within 2 degrees of it."""
    from global_minimum import brute_force_minimum
    basis = toy_basis()
    model = BasisModel(name='toy', units='m', keypoint_names=tuple(f'k{i}' for i in range(12)), shapes=basis)
    certified = 0
    for seed, noise, prior in ((0, 0.0, 1.0), (1, 0.0, 1.0), (2, 0.5, 0.0), (3, 0.5, 1.0), (4, 0.5, 0.0),
                               (5, 1.0, 1.0)):
        scene = generate_scene(model, SceneConfig(camera='perspective', depth=20.0, noise_px=noise), seed)
        solver = CameraShapeSharp(basis, noise_bound=3.0, intrinsics=scene.config.intrinsics, shape_prior=prior)
        found = solver.solve(scene.keypoints, scene.weights)
        certificate, weak = found.weak.certificate, found.weak
        corrected, _ = weak_perspective_keypoints(found.rotation, found.position, metric_shape(basis, found.coefficients),
                                                  scene.keypoints, ImageModel(scene.config.intrinsics), weak.inliers)
        problem = ShapeProblem.create(corrected, basis, weak.inliers.astype(float), 0.0, 1.0, 1.0,
                                      prior_weight=found.prior_weight / found.scale ** 2,
                                      prior_mean=np.full(len(basis), found.scale / len(basis)))
        assert (problem.prior_weight > 0) == (prior > 0)
        assert weak.objective == pytest.approx(problem.objective(weak.rotation, weak.translation, weak.coefficients),
                                               rel=1e-9, abs=1e-9)
        independent = ShapeStar(basis, certify_candidates=False).solve_problem(problem)
        assert independent.certificate.certified
        searched, _ = brute_force_minimum(problem, np.random.default_rng(seed), starts=400,
                                          extra_rotations=[found.rotation])
        assert certificate.lower_bound <= independent.objective * (1 + 1e-6) + 1e-9     # a valid bound
        assert certificate.lower_bound <= searched * (1 + 1e-6) + 1e-9
        assert weak.objective >= independent.objective * (1 - 1e-3) - 1e-9              # nothing beats the optimum
        if certificate.certified:
            certified += 1
            assert weak.objective <= independent.objective * (1 + 2e-3) + 1e-9          # it is that optimum
            assert weak.objective <= searched * (1 + 2e-3) + 1e-9
            assert rotation_angle_deg(weak.rotation, found.rotation) <= 2.0
            assert rotation_angle_deg(independent.rotation, found.rotation) <= 2.1
        if noise == 0.0:
            assert certificate.certified, certificate.reason       # exact fits keep their exact shape
    assert certified >= 4


def test_car_frames_are_certified_with_the_shape_prior_and_checked_without_the_relaxation():
    """The car (12 nearly collinear exemplars, about 20 visible keypoints) through a camera:
    with the shape prior in the certified problem, the certificate search certifies nearly
    every view within 150 spectra, and no fewer than without it (shape_prior 0; on stream
    frames, farther and with fewer inliers, the difference is large: docs/certificate.md). Each
    certified problem is checked by a search that uses no relaxation (test/global_minimum.py)."""
    from global_minimum import brute_force_minimum
    solvers = {prior: CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=INTRINSICS, certify_evaluations=150,
                                       sdp_fallback=False, shape_prior=prior) for prior in (1.0, 0.0)}
    certified = {1.0: 0, 0.0: 0}
    views = [car_view(400 + seed, depth=10.0 + seed, outlier_rate=0.2) for seed in range(8)]
    for index, scene in enumerate(views):
        for prior, solver in solvers.items():
            found = solver.solve(scene.keypoints, scene.weights)
            weak, certificate = found.weak, found.weak.certificate
            certified[prior] += certificate.certified
            if not certificate.certified or index % 2:    # the search below for half of them (time)
                continue
            corrected, _ = weak_perspective_keypoints(found.rotation, found.position,
                                                      metric_shape(CAR.shapes, found.coefficients), scene.keypoints,
                                                      PINHOLE, weak.inliers)
            problem = ShapeProblem.create(corrected, CAR.shapes, weak.inliers.astype(float), 0.0, 1.0, 1.0,
                                          prior_weight=found.prior_weight / found.scale ** 2,
                                          prior_mean=np.full(len(CAR.shapes), found.scale / len(CAR.shapes)))
            assert weak.objective == pytest.approx(problem.objective(weak.rotation, weak.translation,
                                                                     weak.coefficients), rel=1e-6)
            searched, _ = brute_force_minimum(problem, np.random.default_rng(index), starts=300,
                                              extra_rotations=[found.rotation])
            assert certificate.lower_bound <= searched * (1 + 1e-6)
            assert weak.objective <= searched * (1 + 2e-3)
    # measured: 8 of 8 with the prior, 6 of 8 without
    assert certified[1.0] >= 7 and certified[1.0] >= certified[0.0], certified


def test_too_few_inliers_are_suspect():
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=INTRINSICS, certify_evaluations=0,
                              sdp_fallback=False)
    scene = car_view(300, depth=15.0, missing_rate=0.0)
    keypoints, weights = scene.keypoints.copy(), scene.weights.copy()
    weights[9:] = 0.0                          # 9 visible keypoints (the least eq. (11) takes) ...
    keypoints[5:9] = [[20.0, 20.0], [1200.0, 30.0], [30.0, 700.0], [1250.0, 690.0]]   # ... 4 of them outliers
    found = solver.solve(keypoints, weights)
    assert found.suspect.startswith('5 inliers')
    clean = solver.solve(scene.keypoints, scene.weights)
    assert clean.suspect == '' and rotation_angle_deg(clean.rotation, scene.truth.rotation) < 2.0


def test_shape_information_is_the_curvature_of_the_data_term_with_the_pose_reoptimized():
    scene = car_view(17, depth=10.0, noise_px=0.0, missing_rate=0.0)
    truth = scene.truth
    weights = np.ones(len(scene.keypoints))
    fit = refine(truth.rotation, truth.position, truth.metric_coefficients, scene.keypoints, weights, CAR.shapes,
                 PINHOLE, fit_shape=False)
    information, gradient = shape_information(fit, weights, CAR.shapes, PINHOLE)
    np.testing.assert_allclose(gradient, 0.0, atol=1e-6)                    # an exact fit: no slope
    rng = np.random.default_rng(0)
    for _ in range(3):
        direction = rng.normal(size=len(CAR.shapes))
        direction -= direction.mean()                                      # stays on sum c = 1
        direction *= 1e-3 / np.linalg.norm(direction)
        moved = truth.metric_coefficients + direction
        again = refine(truth.rotation, truth.position, moved, scene.keypoints, weights, CAR.shapes, PINHOLE,
                       fit_shape=False, iterations=50)
        data = float(np.sum(again.residual_norms_sq()))                    # D(c + d), pose re-optimized
        assert data == pytest.approx(direction @ information @ direction, rel=0.05)


def test_extra_hypotheses_are_explored_and_compared():
    scene = car_view(18, depth=12.0, noise_px=1.0, outlier_rate=0.3)
    truth = scene.truth
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=INTRINSICS, certify_evaluations=0,
                              sdp_fallback=False)
    plain = solver.solve(scene.keypoints, scene.weights)
    hinted = solver.solve(scene.keypoints, scene.weights,
                          hypotheses=[Hypothesis('track', truth.rotation, truth.position, truth.metric_coefficients)])
    assert hinted.cost <= plain.cost + 1e-9
    assert rotation_angle_deg(hinted.rotation, truth.rotation) < 2.0
    wrong = Hypothesis('track', exp_so3([0.0, 0.0, np.pi]) @ truth.rotation, truth.position, truth.metric_coefficients)
    misled = solver.solve(scene.keypoints, scene.weights, hypotheses=[wrong])
    assert rotation_angle_deg(misled.rotation, truth.rotation) < 2.0      # a wrong hint loses on the cost


def test_a_start_that_converges_to_an_explored_pose_is_not_fitted_again(monkeypatch):
    """Starts whose pose fits land on one explored pose are that pose once: the shape fit
    runs once for all of them, and the estimate is the one a single start gives."""
    scene = car_view(21, depth=12.0, noise_px=1.0, outlier_rate=0.4)
    truth = scene.truth
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=INTRINSICS, certify_evaluations=0,
                              sdp_fallback=False, decisive_support=1000, trusted_support=1)   # every consensus runs
    twins = []
    original = solver._with_twins
    monkeypatch.setattr(solver, '_with_twins', lambda fit, *rest: twins.append(fit) or original(fit, *rest))
    near = [Hypothesis(f'track {i}', exp_so3(np.array([0.01 * i, -0.01 * i, 0.005 * i])) @ truth.rotation,
                       truth.position * (1.0 + 0.01 * i), solver.mean_coefficients) for i in range(3)]
    several = solver.solve(scene.keypoints, scene.weights, hypotheses=near)
    explored = len(twins)
    twins.clear()
    one = solver.solve(scene.keypoints, scene.weights, hypotheses=near[:1])
    assert explored == len(twins)                 # the 2 other starts (0.6 and 1.2 deg off) added none
    assert rotation_angle_deg(several.rotation, truth.rotation) < 2.0
    np.testing.assert_allclose(several.rotation, one.rotation, atol=1e-12)
    np.testing.assert_allclose(several.coefficients, one.coefficients, atol=1e-12)
    # A start in another basin (the car turned around) is explored on its own.
    twins.clear()
    solver.solve(scene.keypoints, scene.weights,
                 hypotheses=near[:1] + [Hypothesis('turned', exp_so3([0.0, 0.0, np.pi]) @ truth.rotation,
                                                   truth.position, solver.mean_coefficients)])
    assert len(twins) == explored + 1


def test_keypoints_no_hypothesis_fits_are_an_error_that_says_so():
    rng = np.random.default_rng(5)
    solver = CameraShapeSharp(CAR.shapes, noise_bound=10.0, intrinsics=INTRINSICS, certify_evaluations=0,
                              sdp_fallback=False)
    from shape_estimator.problem import ProblemError
    with pytest.raises(ProblemError, match='no pose hypothesis keeps 4 keypoints within the noise bound'):
        solver.solve(rng.uniform([0, 0], [1280, 720], size=(26, 2)), np.ones(26))   # nothing but outliers


def test_bad_options_name_the_option():
    from shape_estimator.problem import ProblemError
    with pytest.raises(ProblemError, match='shape_prior'):
        CameraShapeSharp(CAR.shapes, noise_bound=10.0, shape_prior=-1.0)
    with pytest.raises(ProblemError, match='noise_bound'):
        CameraShapeSharp(CAR.shapes, noise_bound=0.0)


@pytest.mark.parametrize('weak', [False, True])
def test_image_jacobian_matches_finite_differences(weak):
    """image_jacobian against central differences of the projected pixels, in the rotation's
    tangent (R <- exp([omega]_x) R), the position and the coefficients."""
    from shape_estimator.perspective import image_jacobian
    rng = np.random.default_rng(3)
    image = ImageModel.weak_perspective() if weak else ImageModel(Intrinsics(1000.0, 980.0, 640.0, 360.0))
    basis = rng.normal(size=(4, 7, 3))
    coefficients = rng.dirichlet(np.ones(4))
    rotation = exp_so3(rng.normal(size=3))
    position = np.array([0.4, -0.3, 9.0]) if not weak else np.array([320.0, 240.0, 80.0])

    def pixels(omega, p, c):
        return perspective_residuals(exp_so3(omega) @ rotation, p, metric_shape(basis, c), np.zeros((7, 2)),
                                     image).ravel()
    x0 = np.concatenate([np.zeros(3), position, coefficients])
    numeric = np.zeros((14, 10))
    for j in range(10):
        step = np.zeros(10)
        step[j] = 1e-6 * max(1.0, abs(x0[j]))
        plus, minus = x0 + step, x0 - step
        numeric[:, j] = (pixels(plus[:3], plus[3:6], plus[6:]) - pixels(minus[:3], minus[3:6], minus[6:])) / (2 * step[j])
    analytic = image_jacobian(rotation, position, coefficients, basis, image)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6 * np.max(np.abs(numeric)))
    np.testing.assert_array_equal(image_jacobian(rotation, position, coefficients, basis, image, with_shape=False),
                                  analytic[:, :6])
