"""The synthetic scene generator, checked against independent projections, and Shape* on the
shipped car model."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from shape_estimator.cli import synth as synth_cli
from shape_estimator.models import load_model
from shape_estimator.local import multistart
from shape_estimator.problem import NormalizedProblem, ProblemError, ShapeProblem
from shape_estimator.rotations import rotation_angle_deg
from shape_estimator.shape_star import ShapeStar
from shape_estimator.synth import LEVEL_VIEW, SceneConfig, generate_scene, road_rotation

REPOSITORY = Path(__file__).resolve().parent.parent
CAR = load_model(REPOSITORY / 'config' / 'models' / 'car.yaml')


def pinhole(points_camera, fx, fy, cx, cy):
    """Written out here on purpose: an independent check of the generator's projection."""
    x, y, z = np.asarray(points_camera).T
    return np.column_stack([fx * x / z + cx, fy * y / z + cy])


def assert_rotation(matrix):
    assert np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(matrix), 1.0)


# ------------------------------------------------------------------------------ projection
def test_weak_perspective_scene_matches_eq_9():
    config = SceneConfig(camera='weak', depth=20.0, fx=900.0)
    scene = generate_scene(CAR, config, np.random.default_rng(4))
    truth = scene.truth
    assert_rotation(truth.rotation)
    shape = np.tensordot(truth.metric_coefficients, CAR.shapes, axes=1)
    assert np.allclose(truth.shape, shape)
    assert truth.scale == 900.0 / 20.0
    expected = truth.scale * (shape @ truth.rotation.T)[:, :2] + truth.translation
    assert np.allclose(scene.keypoints, expected, atol=1e-9)
    # the truth's eq. (11) coefficients reproduce the keypoints with s_x = s_y = 1
    problem = ShapeProblem.create(scene.keypoints, scene.basis, scene.weights)
    assert problem.objective(truth.rotation, truth.translation, truth.coefficients) < 1e-15
    assert np.isclose(truth.coefficients.sum(), truth.scale)     # Dirichlet: sum of metric coefficients 1
    # the origin is imaged near the principal point (lateral jitter 25 % of the half image)
    assert np.all(np.abs(truth.translation - [640.0, 360.0]) <= [160.0, 90.0])


def test_perspective_scene_matches_pinhole_projection():
    config = SceneConfig(camera='perspective', fx=1100.0, fy=1000.0, cx=600.0, cy=350.0, depth=12.0,
                         rotation='road')
    scene = generate_scene(CAR, config, 11)
    truth = scene.truth
    assert truth.position[2] == 12.0
    camera_points = truth.shape @ truth.rotation.T + truth.position
    assert np.all(camera_points[:, 2] > 0)
    assert np.allclose(scene.keypoints, pinhole(camera_points, 1100.0, 1000.0, 600.0, 350.0), atol=1e-9)
    assert truth.intrinsics == dict(fx=1100.0, fy=1000.0, cx=600.0, cy=350.0, width=1280, height=720)
    assert np.isclose(truth.scale, 1100.0 / camera_points[:, 2].mean())


def test_weak_perspective_truth_of_a_far_perspective_scene():
    """The truth's weak-perspective scale and translation describe a distant object's image."""
    config = SceneConfig(camera='perspective', depth=300.0, fx=20000.0, fy=20000.0, rotation='road')
    scene = generate_scene(CAR, config, 5)
    truth = scene.truth
    weak = truth.scale * (truth.shape @ truth.rotation.T)[:, :2] + truth.translation
    extent = np.ptp(scene.keypoints, axis=0).max()
    assert extent > 200                                          # a few hundred pixels wide
    assert np.abs(weak - scene.keypoints).max() < 0.02 * extent  # depth/extent ~ 60: weak perspective holds


def test_too_close_object_is_refused():
    with pytest.raises(ProblemError, match='depth'):
        generate_scene(CAR, SceneConfig(camera='perspective', depth=1.0), 0)


# ------------------------------------------------------------------------------ rotations
def test_road_rotation_keeps_up_up():
    level = road_rotation(0.0, 0.0, 0.0)
    assert np.array_equal(level, LEVEL_VIEW)
    assert_rotation(LEVEL_VIEW)
    assert np.allclose(level @ [0, 0, 1], [0, -1, 0])        # model up -> image up (camera -y)
    assert np.allclose(level @ [1, 0, 0], [0, 0, 1])         # yaw 0: the car points away from the camera
    elevation = np.radians(20.0)
    view = road_rotation(0.7, elevation, 0.0)
    optical_axis = view.T @ [0, 0, 1]                        # in the model frame
    assert np.isclose(optical_axis[2], -np.sin(elevation))   # looking down
    rng = np.random.default_rng(0)
    for seed in range(50):
        scene = generate_scene(CAR, SceneConfig(rotation='road'), rng)
        up_in_camera = scene.truth.rotation @ [0, 0, 1]
        assert up_in_camera[1] < -np.cos(np.radians(26.0))   # within elevation + roll of image-up
        # the roof is above the wheels in the image (image v grows downwards)
        roof = scene.keypoints[CAR.keypoint_index('left_windshield_top')][1]
        wheel = scene.keypoints[CAR.keypoint_index('left_front_wheel')][1]
        assert roof < wheel


def test_uniform_rotation_covers_so3():
    rotations = np.array([generate_scene(CAR, SceneConfig(), seed).truth.rotation for seed in range(400)])
    for rotation in rotations[:20]:
        assert_rotation(rotation)
    assert np.abs(rotations.mean(axis=0)).max() < 0.1      # the Haar mean is zero
    ups = rotations @ [0, 0, 1]
    assert ups[:, 1].min() < -0.9 and ups[:, 1].max() > 0.9  # up points every way


# ------------------------------------------------------------------------------ coefficients
def test_coefficient_draws():
    dirichlet = generate_scene(CAR, SceneConfig(), 1).truth.metric_coefficients
    assert np.all(dirichlet >= 0) and np.isclose(dirichlet.sum(), 1.0) and np.count_nonzero(dirichlet) == 12
    uniform = np.array([generate_scene(CAR, SceneConfig(coefficients='uniform'), s).truth.metric_coefficients
                        for s in range(50)])
    assert uniform.min() >= 0 and uniform.max() <= 1 and abs(uniform.mean() - 0.5) < 0.05
    sparse = generate_scene(CAR, SceneConfig(active_shapes=2), 3).truth.metric_coefficients
    assert np.count_nonzero(sparse) == 2 and np.isclose(sparse.sum(), 1.0)
    one = generate_scene(CAR, SceneConfig(active_shapes=1), 3).truth
    assert np.count_nonzero(one.metric_coefficients) == 1
    assert np.allclose(one.shape, CAR.shapes[np.flatnonzero(one.metric_coefficients)[0]])


def test_section_7_1_protocol_on_a_random_basis():
    """Sec. 7.1: B ~ N(0, 1), c ~ U[0, 1], t = 0, s = 1, noise 0.01."""
    rng = np.random.default_rng(8)
    basis = rng.normal(size=(5, 100, 3))
    config = SceneConfig(weak_scale=1.0, translation_px=(0.0, 0.0), coefficients='uniform', noise_px=0.01)
    scene = generate_scene(basis, config, rng)
    truth = scene.truth
    assert np.array_equal(truth.coefficients, truth.metric_coefficients)
    clean = (np.tensordot(truth.coefficients, basis, axes=1) @ truth.rotation.T)[:, :2]
    residual = scene.keypoints - clean
    assert 0.008 < residual.std() < 0.012 and abs(residual.mean()) < 0.003
    assert scene.keypoint_names[:2] == ('kp0', 'kp1')


# ------------------------------------------------------------------------------ corruption
def test_noise_outliers_and_missing_keypoints():
    rng = np.random.default_rng(2)
    basis = rng.normal(size=(2, 2000, 3))
    config = SceneConfig(weak_scale=50.0, noise_px=2.0, outlier_rate=0.3, missing_rate=0.1)
    scene = generate_scene(basis, config, 9)
    truth = scene.truth
    missing = scene.weights == 0
    assert missing.sum() == 200 and np.all(scene.keypoints[missing] == 0)
    assert set(np.unique(scene.weights)) == {0.0, 1.0}
    assert truth.outliers.sum() == round(0.3 * 1800) and not np.any(truth.outliers & missing)
    assert np.array_equal(truth.inliers, ~missing & ~truth.outliers)
    clean = truth.scale * (truth.shape @ truth.rotation.T)[:, :2] + truth.translation
    noise = scene.keypoints[truth.inliers] - clean[truth.inliers]
    assert abs(noise.std() - 2.0) < 0.1 and abs(noise.mean()) < 0.1
    outliers = scene.keypoints[truth.outliers]
    assert outliers.min() >= 0 and np.all(outliers.max(axis=0) <= [1280, 720])
    assert np.median(np.linalg.norm(outliers - clean[truth.outliers], axis=1)) > 50   # far from the truth

    boxed = generate_scene(basis, SceneConfig(weak_scale=50.0, outlier_rate=0.5, outlier_region='bbox'), 9)
    boxed_clean = boxed.truth.scale * (boxed.truth.shape @ boxed.truth.rotation.T)[:, :2] + boxed.truth.translation
    low, high = boxed_clean.min(axis=0), boxed_clean.max(axis=0)
    points = boxed.keypoints[boxed.truth.outliers]
    assert np.all(points >= low) and np.all(points <= high)


def test_same_seed_same_scene_and_noise_does_not_change_the_pose():
    config = SceneConfig(noise_px=1.0, outlier_rate=0.2, missing_rate=0.1, rotation='road')
    a, b = generate_scene(CAR, config, 42), generate_scene(CAR, config, np.random.default_rng(42))
    assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.truth.rotation, b.truth.rotation)
    assert json.dumps(a.to_json()) == json.dumps(b.to_json())
    c = generate_scene(CAR, config, 43)
    assert not np.allclose(a.keypoints, c.keypoints)
    quiet = generate_scene(CAR, SceneConfig(noise_px=3.0, outlier_rate=0.2, missing_rate=0.1, rotation='road'), 42)
    assert np.array_equal(quiet.truth.rotation, a.truth.rotation)
    assert np.array_equal(quiet.truth.metric_coefficients, a.truth.metric_coefficients)
    assert np.array_equal(quiet.truth.inliers, a.truth.inliers)


def test_too_many_missing_keypoints_is_refused():
    with pytest.raises(ProblemError, match=r'^missing_rate: 18 of 26 keypoints missing'):
        generate_scene(CAR, SceneConfig(missing_rate=0.7), 0)


@pytest.mark.parametrize('field, value', [('camera', 'fisheye'), ('rotation', 'spin'), ('coefficients', 'gauss'),
                                          ('outlier_region', 'moon'), ('fx', 0.0), ('depth', -1.0),
                                          ('noise_px', -1.0), ('outlier_rate', 1.0), ('missing_rate', -0.1),
                                          ('image_width', 0), ('road_elevation_deg', (30.0, 10.0)),
                                          ('weak_scale', float('nan')), ('active_shapes', -1)])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ProblemError) as caught:
        SceneConfig(**{field: value})
    assert caught.value.field == field


# ------------------------------------------------------------------------------ JSON and CLI
def test_json_is_a_valid_problem_with_truth():
    scene = generate_scene(CAR, SceneConfig(camera='perspective', noise_px=1.0, outlier_rate=0.3), 0)
    data = json.loads(json.dumps(scene.to_json()))
    assert {'keypoints', 'basis', 'weights', 'alpha', 'truth', 'scene'} <= set(data)
    problem = ShapeProblem.create(data['keypoints'], data['basis'], data['weights'], data['alpha'])
    assert problem.basis.shape == (12, 26, 3)
    truth = data['truth']
    assert np.allclose(truth['rotation'], scene.truth.rotation) and truth['position'][2] == 15.0
    assert sum(truth['inliers']) == 26 - round(0.3 * 26)
    assert data['scene']['keypoint_names'] == list(CAR.keypoint_names)
    assert 'truth' not in scene.to_json(include_truth=False)


def test_cli_writes_scene_and_truth(tmp_path, capsys):
    scene_path, truth_path = tmp_path / 'scene.json', tmp_path / 'truth.json'
    args = ['--model', str(REPOSITORY / 'config' / 'models' / 'car.yaml'), '--seed', '0', '--outliers', '0.3',
            '--noise-px', '1', '--camera', 'perspective', '--output', str(scene_path)]
    assert synth_cli.main(args) == 0
    with_truth = json.loads(scene_path.read_text())
    assert synth_cli.main(args + ['--truth', str(truth_path)]) == 0
    blind, truth = json.loads(scene_path.read_text()), json.loads(truth_path.read_text())
    assert 'truth' not in blind and truth == with_truth['truth']
    assert blind['keypoints'] == with_truth['keypoints']
    expected = generate_scene(CAR, SceneConfig(camera='perspective', noise_px=1.0, outlier_rate=0.3), 0)
    assert np.allclose(blind['keypoints'], expected.keypoints)
    assert synth_cli.main(['--model', str(tmp_path / 'none.yaml')]) == 2
    assert 'none.yaml: file: no such file' in capsys.readouterr().err
    assert synth_cli.main(args + ['--missing', '0.9']) == 2
    assert 'missing_rate' in capsys.readouterr().err


# ------------------------------------------------------------------------------ Shape* on the car model
# Exemplar vehicles are highly correlated (singular values of the stacked car shapes span
# 40 to 0.04), so individual coefficients are poorly identifiable while the 3D shape is well
# determined: the tests measure the shape error (mean 3D keypoint distance over the shape's mean
# distance to its centroid) and check the coefficients only through their sum, the scale.
# Measured (seeds 0-3, uniform rotations, weak perspective, s = 66.7 px/m, 26 keypoints):
# noise-free: rotation error < 1e-4 deg, shape error < 1e-5; 1 px noise: rotation 0.20-0.71 deg,
# shape error 0.006-0.011, scale within 1.2 %, the largest coefficient error 0.15-0.22.
# SCS needs about 10^5 iterations on this basis before the Shape* relaxation certifies (tight:
# relative gap 2.3e-4, eigenvalue ratio 1.7e9 on the noisy seed 0, 680 s on a loaded 2-core
# machine); with the default 20000 iterations it stops at 'solved (inaccurate)'. The dual
# certificate search of dual_certificate.py stalls from its default start (the least-norm
# point of the face's affine set) but certifies these views from the trivial certificate
# f >= 0 (relaxation.objective_gram_dual) in 57-147 spectra, 0.25-0.56 s (seeds 0-7, 1 px).
# Noise-free, the optimum is 0: the trivial bound certifies the exact fit (test below).
# The SCS route on the car runs on request only: SHAPE_ESTIMATOR_SLOW_TESTS=1.
SLOW_TESTS = os.environ.get('SHAPE_ESTIMATOR_SLOW_TESTS') == '1'


def relative_shape_error(estimated, true) -> float:
    return float(np.mean(np.linalg.norm(estimated - true, axis=1))
                 / np.mean(np.linalg.norm(true - true.mean(axis=0), axis=1)))


def check_recovery(estimate, scene, rotation_deg, shape_error):
    truth = scene.truth
    assert rotation_angle_deg(estimate.rotation, truth.rotation) < rotation_deg
    # eq. (11) coefficients carry the weak-perspective scale: the metric shape is S(c) / s
    assert relative_shape_error(estimate.shape(CAR.shapes) / truth.scale, truth.shape) < shape_error
    assert abs(estimate.coefficients.sum() / truth.scale - 1.0) < max(shape_error, 1e-6) * 2


@pytest.fixture(scope='module')
def time_limited_shape_star():
    return ShapeStar(CAR.shapes, time_limit_s=3.0)


@pytest.mark.parametrize('noise_px, rotation_deg, shape_error', [(0.0, 1e-3, 1e-4), (1.0, 1.0, 0.02)])
def test_shape_star_recovers_car_pose_and_shape(time_limited_shape_star, noise_px, rotation_deg, shape_error):
    scene = generate_scene(CAR, SceneConfig(camera='weak', noise_px=noise_px), 2)
    estimate = time_limited_shape_star.solve(scene.keypoints, scene.weights)
    check_recovery(estimate, scene, rotation_deg, shape_error)
    # whatever SCS reached, the lower bound is valid: at most the objective at the true pose
    truth = scene.truth
    problem = ShapeProblem.create(scene.keypoints, scene.basis, scene.weights)
    true_objective = problem.objective(truth.rotation, truth.translation, truth.coefficients)
    assert not estimate.certificate.coefficient_bound_active
    assert estimate.certificate.lower_bound <= true_objective + 1e-9
    assert estimate.objective <= true_objective + 1e-9          # at least as good as the truth
    if estimate.certificate.certified:
        assert estimate.certificate.relative_gap <= estimate.certificate.gap_tolerance


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_shape_star_certifies_noise_free_car_views(seed):
    """An exact fit is certified by the trivial bound 0 (every term of eq. (11) is >= 0; the
    gap is measured against 1e-6 f_0, certificate.ABSOLUTE_GAP_FLOOR), with the pose and shape."""
    scene = generate_scene(CAR, SceneConfig(camera='weak', noise_px=0.0), seed)
    estimate = ShapeStar(CAR.shapes).solve(scene.keypoints, scene.weights)
    certificate = estimate.certificate
    assert certificate.certified, certificate.to_dict()
    assert certificate.relative_gap <= 1e-3 and certificate.lower_bound == 0.0
    truth = scene.truth
    problem = ShapeProblem.create(scene.keypoints, scene.basis, scene.weights)
    true_objective = problem.objective(truth.rotation, truth.translation, truth.coefficients)
    assert estimate.objective <= max(true_objective, 1e-9 * float(np.sum(scene.keypoints ** 2)))
    check_recovery(estimate, scene, 1e-3, 1e-4)


@pytest.mark.parametrize('seed', [0, 3])
def test_shape_star_certifies_noisy_car_views_by_the_fast_path(seed):
    """1 px noise: the dual certificate search (no SDP) certifies the candidate; the bound it
    reports is below every feasible objective we can find independently (the truth's, a
    multistart's), and the pose and shape are recovered."""
    scene = generate_scene(CAR, SceneConfig(camera='weak', noise_px=1.0), seed)
    estimate = ShapeStar(CAR.shapes, sdp_fallback=False).solve(scene.keypoints, scene.weights)
    certificate = estimate.certificate
    assert certificate.certified, certificate.to_dict()
    assert certificate.solver_status.startswith('dual certificate of a local candidate'), certificate.solver_status
    assert certificate.relative_gap <= 1e-3 and not certificate.coefficient_bound_active
    truth = scene.truth
    problem = ShapeProblem.create(scene.keypoints, scene.basis, scene.weights)
    true_objective = problem.objective(truth.rotation, truth.translation, truth.coefficients)
    assert certificate.lower_bound <= estimate.objective <= true_objective
    normalized = NormalizedProblem.from_problem(problem)
    best = multistart(normalized, 8, np.random.default_rng(seed))
    assert certificate.lower_bound <= best.objective * normalized.objective_scale * (1 + 1e-9)
    # certified within 1e-3: no local search does better than the estimate by more than that
    assert estimate.objective <= best.objective * normalized.objective_scale * (1 + 1e-3)
    check_recovery(estimate, scene, 1.0, 0.02)


@pytest.mark.skipif(not SLOW_TESTS, reason='about 10 minutes per solve: set SHAPE_ESTIMATOR_SLOW_TESTS=1')
@pytest.mark.parametrize('noise_px, rotation_deg, shape_error', [(1.0, 1.0, 0.02)])
def test_shape_star_certifies_on_the_car_model_by_scs(noise_px, rotation_deg, shape_error):
    solver = ShapeStar(CAR.shapes, max_iters=200000, certify_candidates=False)
    scene = generate_scene(CAR, SceneConfig(camera='weak', noise_px=noise_px), 0)
    estimate = solver.solve(scene.keypoints, scene.weights)
    certificate = estimate.certificate
    assert certificate.certified, certificate.to_dict()
    assert certificate.relative_gap <= 1e-3 and not certificate.coefficient_bound_active
    check_recovery(estimate, scene, rotation_deg, shape_error)
