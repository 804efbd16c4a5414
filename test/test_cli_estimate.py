"""shape-estimate reaches what the library and the node can do, under the node's names.

The branch and bound's affine camera certifies the Sec. 6.1 problem of Chandraker & Kriegman
(m = 20 exemplars, N = 100 points, 0.5 % noise, as bench/bench_bilinear.py builds it) through
the command line; the command line builds the very solver the Python API builds (same
settings), and on a smaller problem of the same protocol both give the same certificate and
estimate. Shape# through a camera gives what shape_estimator.perspective.CameraShapeSharp
gives with the same settings. (The m = 20 problem is solved once, about 5 s on 2 cores.)
"""
import json

import numpy as np
import pytest

from shape_estimator.bilinear.solver import BilinearBnB
from shape_estimator.bilinear.synthetic import sec61_scene
from shape_estimator.camera import Intrinsics
from shape_estimator.cli import estimate as cli
from shape_estimator.models import load_model
from shape_estimator.perspective import CameraShapeSharp
from shape_estimator.shape_star import ShapeStar
from shape_estimator.synth import SceneConfig, generate_scene

TIME_LIMIT_S = 120.0          # as the benchmark's target run: the certificate, not the clock, ends the search
EPSILON = 1e-3


def write_problem(tmp_path, keypoints, basis, name='problem.json', **extra) -> str:
    path = tmp_path / name
    path.write_text(json.dumps({'keypoints': np.asarray(keypoints).tolist(),
                                'basis': np.asarray(basis).tolist(), **extra}))
    return str(path)


def run_cli(tmp_path, arguments) -> dict:
    output = tmp_path / 'result.json'
    assert cli.main([*arguments, '--output', str(output)]) == 0
    return json.loads(output.read_text())


def affine_arguments(path, norm='l2'):
    return ['--input', path, '--solver', f'bnb_{norm}', '--camera', 'affine',
            '--gap-tolerance', str(EPSILON), '--certify-time-limit-s', str(TIME_LIMIT_S)]


def api_solver(exemplars, norm='l2'):
    return BilinearBnB(exemplars, norm=norm, orthographic=False, epsilon=EPSILON, time_limit_s=TIME_LIMIT_S)


def test_affine_branch_and_bound_certifies_the_sec61_problem(tmp_path):
    scene = sec61_scene(20, 100, 0.5, np.random.default_rng(2008))   # the benchmark's first target problem
    path = write_problem(tmp_path, scene.keypoints, scene.exemplars)
    arguments = affine_arguments(path)
    built = cli.build_solver(cli.parse_args(arguments), json.loads(open(path).read()))
    assert isinstance(built, BilinearBnB) and built.norm == 'l2' and not built.orthographic
    assert built.settings == api_solver(scene.exemplars).settings
    result = run_cli(tmp_path, arguments)
    certificate = result['certificate']
    assert certificate['certified'] is True, certificate['reason']
    assert certificate['relative_gap'] <= EPSILON
    assert certificate['lower_bound'] <= result['objective']
    assert 'affine L2 bilinear fit' in certificate['reason']
    # the estimate is the scene's: exemplar weights alpha = coefficients / their sum
    alpha = np.array(result['coefficients']) / np.sum(result['coefficients'])
    assert np.max(np.abs(alpha - scene.alpha)) < 0.02


@pytest.mark.parametrize('norm', ['l1', 'l2'])
def test_affine_branch_and_bound_on_the_command_line_is_the_api(tmp_path, norm):
    scene = sec61_scene(5, 30, 0.5, np.random.default_rng(61))
    result = run_cli(tmp_path, affine_arguments(write_problem(tmp_path, scene.keypoints, scene.exemplars), norm))
    estimate = api_solver(scene.exemplars, norm).solve(scene.keypoints)
    assert result['certificate']['certified'] is estimate.certificate.certified is True
    assert result['certificate']['solver_status'] == estimate.certificate.solver_status
    for key in ('rotation', 'translation', 'coefficients'):
        np.testing.assert_allclose(result[key], getattr(estimate, key), rtol=1e-3, atol=1e-3 * np.abs(
            getattr(estimate, key)).max())
    # both objectives lie within the certified gap of the same global optimum
    assert abs(result['objective'] - estimate.objective) <= EPSILON * max(result['objective'], estimate.objective)


def test_orthographic_is_the_default_camera(tmp_path):
    scene = sec61_scene(4, 30, 0.5, np.random.default_rng(3), orthographic=True)
    path = write_problem(tmp_path, scene.keypoints, scene.exemplars)
    args = cli.parse_args(['--input', path, '--solver', 'bnb_l2'])
    assert cli.build_solver(args, json.loads(open(path).read())).orthographic


@pytest.fixture(scope='module')
def car_view():
    car = load_model('config/models/car.yaml')
    scene = generate_scene(car, SceneConfig(camera='perspective', noise_px=1.0, outlier_rate=0.2), 4)
    return car, scene


def test_shape_sharp_through_a_camera_is_camera_shape_sharp(tmp_path, car_view):
    car, scene = car_view
    intrinsics = Intrinsics(1000.0, 1000.0, 640.0, 360.0)
    path = write_problem(tmp_path, scene.keypoints, car.shapes, weights=scene.weights.tolist())
    result = run_cli(tmp_path, ['--input', path, '--solver', 'shape_sharp', '--noise-bound', '10',
                                '--shape-prior', '0.5', '--certify-evaluations', '0', '--no-sdp-fallback',
                                '--fx', '1000', '--fy', '1000', '--cx', '640', '--cy', '360'])
    found = CameraShapeSharp(car.shapes, noise_bound=10.0, intrinsics=intrinsics, shape_prior=0.5,
                             certify_evaluations=0, sdp_fallback=False).solve(scene.keypoints, scene.weights)
    assert result['solver'] == 'shape_sharp' and result['metric'] is True
    for key in ('rotation', 'position', 'coefficients'):
        np.testing.assert_allclose(result[key], getattr(found, key), atol=1e-9)
    assert result['inliers'] == [bool(v) for v in found.weak.inliers]
    assert result['certificate']['certified'] is False          # no search, no SDP: nothing proven
    assert abs(sum(result['coefficients']) - 1) < 1e-9
    # without intrinsics: weak perspective, image-plane pose
    weak = run_cli(tmp_path, ['--input', path, '--solver', 'shape_sharp', '--noise-bound', '10',
                              '--shape-prior', '1', '--certify-evaluations', '0', '--no-sdp-fallback'])
    assert weak['metric'] is False


def test_certificate_options_reach_the_solver(tmp_path, car_view):
    car, scene = car_view
    path = write_problem(tmp_path, scene.keypoints, car.shapes)
    data = json.loads(open(path).read())
    star = cli.build_solver(cli.parse_args(['--input', path, '--certify-evaluations', '7', '--no-sdp-fallback',
                                            '--certify-time-limit-s', '2.5', '--gap-tolerance', '1e-4']), data)
    assert isinstance(star, ShapeStar)
    assert (star.certify_evaluations, star.sdp_fallback, star.time_limit_s, star.gap_tolerance) == (7, False, 2.5, 1e-4)
    library = cli.build_solver(cli.parse_args(['--input', path]), data)        # the library's defaults
    reference = ShapeStar(car.shapes)
    assert (library.certify_evaluations, library.sdp_fallback, library.time_limit_s) == (
        reference.certify_evaluations, reference.sdp_fallback, reference.time_limit_s)
    sharp = cli.build_solver(cli.parse_args(['--input', path, '--solver', 'shape_sharp', '--noise-bound', '5',
                                             '--certify-evaluations', '0']), data)
    assert sharp.certifier.certify_evaluations == 0 and sharp.noise_bound == 5.0


@pytest.mark.parametrize('arguments, field', [
    (['--solver', 'shape_star', '--camera', 'affine'], 'camera'),
    (['--solver', 'altern', '--certify-evaluations', '3'], 'certify_evaluations'),
    (['--solver', 'bnb_l2', '--no-sdp-fallback'], 'sdp_fallback'),
    (['--solver', 'shape_star', '--shape-prior', '1'], 'shape_prior'),
    (['--solver', 'shape_star', '--fx', '1000'], 'fx'),
    (['--solver', 'shape_sharp', '--noise-bound', '5', '--fx', '1000'], 'fy'),
    (['--solver', 'robust_altern'], 'noise_bound'),
    (['--solver', 'bnb_l1', '--gap-tolerance', '2'], 'gap_tolerance'),
])
def test_options_for_another_solver_or_bad_values_are_refused(tmp_path, capsys, arguments, field):
    scene = sec61_scene(3, 12, 0.5, np.random.default_rng(1))
    path = write_problem(tmp_path, scene.keypoints, scene.exemplars)
    assert cli.main(['--input', path, *arguments]) == 2
    assert capsys.readouterr().err.startswith(f'error: {field}:')


def test_options_keep_the_node_parameter_names_and_help_names_defaults():
    from shape_estimator.node import PARAMETERS
    actions = [action for action in cli.make_parser()._actions if action.dest not in ('help', 'input', 'output')]
    shared = {'solver', 'noise_bound', 'gap_tolerance', 'certify_time_limit_s', 'certify_evaluations',
              'sdp_fallback', 'shape_prior', 'fx', 'fy', 'cx', 'cy'}
    assert shared <= set(PARAMETERS)
    assert shared <= {action.dest for action in actions}
    for action in actions:
        assert action.dest in shared | {'camera'}, f'--{action.dest}: a new option not named like a node parameter'
        assert 'default' in (action.help or ''), f'--{action.dest}: --help does not name its default'
