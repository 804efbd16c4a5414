"""EstimationPipeline against synthetic ground truth (shape_estimator.synth), its input checks,
score weighting, solver re-use and model loading."""
from pathlib import Path

import numpy as np
import pytest

from shape_estimator.camera import Intrinsics
from shape_estimator.detections import Detection, Frame
from shape_estimator.models import BasisModel, save_model
from shape_estimator.pipeline import EstimationPipeline, PipelineConfig, load_models
from shape_estimator.problem import ProblemError
from shape_estimator.resources import ResourceError, resolve_share_path
from shape_estimator.rotations import rotation_angle_deg
from shape_estimator.synth import SceneConfig, generate_scene

REPO = Path(__file__).resolve().parent.parent


def toy_model(seed=0, num_shapes=3, num_points=12, name='toy') -> BasisModel:
    """Exemplar shapes of about 2 m extent (a small K keeps Shape* fast)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(num_points, 3))
    shapes = base[None] + 0.3 * rng.normal(size=(num_shapes, num_points, 3))
    return BasisModel(name=name, units='m', keypoint_names=tuple(f'k{i}' for i in range(num_points)), shapes=shapes,
                      edges=((0, 1), (1, 2)))


TOY = toy_model()
MODELS = {'toy': TOY, 'other': toy_model(1, num_shapes=2, num_points=8, name='other')}


def detection_from_scene(scene, category='toy', index=0, missing_as_nan=True):
    keypoints = scene.keypoints.copy()
    if missing_as_nan:
        keypoints[scene.weights == 0] = np.nan
    return Detection.create(category, keypoints, scene.weights.copy(), index)


def solve_one(pipeline, detection):
    return pipeline.process(Frame(None, '', [detection])).results[0]


@pytest.mark.parametrize('solver', ['shape_star', 'shape_sharp'])
def test_weak_perspective_scene_pose_and_coefficients(solver):
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver=solver, noise_bound=3.0))
    for seed in range(3):
        scene = generate_scene(TOY.shapes, SceneConfig(camera='weak', noise_px=0.0, missing_rate=0.25), seed)
        result = solve_one(pipeline, detection_from_scene(scene))
        assert result.ok and result.certified, result.error
        assert rotation_angle_deg(result.rotation, scene.truth.rotation) < 1e-3
        # No intrinsics: position = (t_u, t_v, 0) pixels, eq. (15).
        np.testing.assert_allclose(result.position[:2], scene.truth.translation, atol=1e-4)
        assert result.position[2] == 0.0 and not result.metric and result.units == 'px'
        np.testing.assert_allclose(result.coefficients, scene.truth.metric_coefficients, atol=1e-5)
        assert result.scale == pytest.approx(scene.truth.scale, rel=1e-6)
        assert result.visible == 9 and result.solver == solver
        # Reconstructed keypoints project (weak perspective: x, y) onto the observations.
        seen = scene.weights > 0
        np.testing.assert_allclose(result.keypoints_camera[seen, :2], scene.keypoints[seen], atol=1e-4)


def test_weak_perspective_coefficient_output_keeps_the_scale():
    scene = generate_scene(TOY.shapes, SceneConfig(camera='weak'), 5)
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='shape_star', coefficient_output='weak_perspective'))
    result = solve_one(pipeline, detection_from_scene(scene))
    np.testing.assert_allclose(result.coefficients, scene.truth.coefficients, rtol=1e-5)


def test_outliers_are_rejected_by_the_default_solver():
    pipeline = EstimationPipeline(MODELS, PipelineConfig(noise_bound=2.0))
    assert pipeline.config.solver == 'shape_sharp'
    scene = generate_scene(TOY.shapes, SceneConfig(camera='weak', noise_px=0.3, outlier_rate=0.2), 2)
    result = solve_one(pipeline, detection_from_scene(scene))
    assert result.ok and result.inliers == int(np.count_nonzero(scene.truth.inliers))
    np.testing.assert_array_equal(result.estimate.inliers, scene.truth.inliers)
    assert rotation_angle_deg(result.rotation, scene.truth.rotation) < 1.0


@pytest.mark.parametrize('seed', range(3))
def test_perspective_scene_gives_a_metric_pose(seed):
    config = SceneConfig(camera='perspective', depth=25.0, fx=900.0, fy=900.0, noise_px=0.2)
    scene = generate_scene(TOY, config, seed)
    intrinsics = config.intrinsics
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='shape_sharp', noise_bound=3.0, intrinsics=intrinsics))
    result = solve_one(pipeline, detection_from_scene(scene))
    assert result.ok and result.metric and result.units == 'm' and result.perspective.refined
    truth = scene.truth
    assert rotation_angle_deg(result.rotation, truth.rotation) < 2.0
    # The shape's size and its depth trade off under weak perspective: a few percent.
    assert np.linalg.norm(result.position - truth.position) < 0.03 * config.depth
    assert result.depth == pytest.approx(truth.position[2], rel=0.03)
    # The refined pose explains the pixels better than the weak-perspective start.
    assert result.perspective.reprojection_rms_px < 1.0
    assert np.abs(np.sum(result.coefficients) - 1.0) < 1e-9


def test_metric_position_converts_model_units_to_metres():
    in_cm = BasisModel(name='toy_cm', units='cm', keypoint_names=TOY.keypoint_names, shapes=TOY.shapes * 100.0)
    config = SceneConfig(camera='perspective', depth=25.0, fx=900.0, fy=900.0)
    scene = generate_scene(TOY, config, 4)
    results = [solve_one(EstimationPipeline({'toy': model}, PipelineConfig(solver='shape_star',
                                                                           intrinsics=config.intrinsics)),
                         detection_from_scene(scene)) for model in (TOY, in_cm)]
    np.testing.assert_allclose(results[1].position, results[0].position, rtol=1e-4)
    assert results[1].units == 'm'


def test_score_to_weight_mappings_and_threshold():
    scores = np.array([0.9, 0.5, 0.2, 0.0, -1.0, 0.7, 0.8, 0.6, 0.95, 0.45, 0.35, 0.75])
    keypoints = np.arange(24.0).reshape(12, 2)
    keypoints[5] = [np.nan, 3.0]
    detection = Detection.create('toy', keypoints, scores, 0)
    expected_used = (scores > 0.3) & ~np.isnan(keypoints[:, 0])
    for mapping, expected in (('binary', np.ones(12)), ('linear', scores), ('squared', scores ** 2)):
        pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='altern', score_threshold=0.3,
                                                             score_to_weight=mapping))
        points, weights = pipeline.weights_for(detection)
        np.testing.assert_allclose(weights, np.where(expected_used, expected, 0.0))
        assert np.all(points[~expected_used] == 0.0) and np.all(np.isfinite(points))


def rejection(pipeline, detection):
    result = solve_one(pipeline, detection)
    assert not result.ok and result.estimate is None and result.position is None
    return result.error


def test_bad_detections_are_rejected_with_the_reason():
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='altern', max_pixel_coordinate=1e4))
    good = detection_from_scene(generate_scene(TOY.shapes, SceneConfig(), 0))
    assert solve_one(pipeline, good).ok

    def variant(keypoints=None, scores=None, category='toy'):
        return Detection.create(category, good.keypoints if keypoints is None else keypoints,
                                good.scores if scores is None else scores, 3)

    assert rejection(pipeline, variant(category='truck')) == "category: unknown category 'truck'; known: other, toy"
    many = np.ones((10000, 2))
    assert rejection(pipeline, variant(many, np.ones(10000))) == \
        "keypoints: 10000 keypoints, but the model of 'toy' has 12"
    infinite = good.keypoints.copy()
    infinite[4, 1] = np.inf
    assert rejection(pipeline, variant(infinite)) == 'keypoints: keypoint 4 has an infinite coordinate'
    huge = good.keypoints.copy()
    huge[2] = [-3e4, 10.0]
    assert 'keypoint 2 at (-30000, 10) px is beyond max_pixel_coordinate 10000' in rejection(pipeline, variant(huge))
    nan_score = good.scores.copy()
    nan_score[7] = np.nan
    assert rejection(pipeline, variant(scores=nan_score)) == 'scores: score of keypoint 7 is nan'
    few = good.scores.copy()
    few[:6] = 0.0
    assert solve_one(pipeline, variant(scores=few)).ok          # 6 >= max(3, ceil((3 + 5) / 2)) = 4
    strict = pipeline.reconfigured(min_visible_keypoints=8)
    assert rejection(strict, variant(scores=few)) == "keypoints: 6 visible keypoints with score > 0, 8 needed for 'toy'"
    one_point = np.tile(good.keypoints[:1], (12, 1))
    assert 'all visible keypoints are at one point' in rejection(pipeline, variant(one_point))
    assert rejection(pipeline, Detection.rejected('#9', 2, 'category index 9 is not in categories')) == \
        'detection: category index 9 is not in categories'


def test_frame_results_keep_input_order_and_mix_outcomes():
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='shape_star'))
    scenes = [generate_scene(TOY.shapes, SceneConfig(), seed) for seed in range(2)]
    frame = Frame(123, 'cam', [detection_from_scene(scenes[0], index=0),
                               Detection.create('toy', np.full((12, 2), np.nan), np.zeros(12), 1),
                               detection_from_scene(scenes[1], index=2)])
    result = pipeline.process(frame)
    assert (result.stamp_ns, result.frame_id) == (123, 'cam')
    assert [r.index for r in result.results] == [0, 1, 2]
    assert [r.ok for r in result.results] == [True, False, True]
    assert result.process_ms >= sum(r.solve_ms for r in result.results)


def test_a_solver_failure_becomes_an_error_result():
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='altern'))

    class Broken:
        def solve(self, keypoints, weights=None):
            raise FloatingPointError('division by zero in the broken solver')

    model, key, _ = pipeline._solvers['toy']
    pipeline._solvers['toy'] = (model, key, Broken())
    scene = generate_scene(TOY.shapes, SceneConfig(), 0)
    assert rejection(pipeline, detection_from_scene(scene)) == \
        'altern failed: FloatingPointError: division by zero in the broken solver'


def test_solvers_are_built_once_and_reused_when_their_options_do_not_change():
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='shape_star'))
    same = pipeline.reconfigured(score_threshold=0.5, score_to_weight='linear')
    assert same.solver_for('toy') is pipeline.solver_for('toy')
    changed = pipeline.reconfigured(gap_tolerance=1e-4)
    assert changed.solver_for('toy') is not pipeline.solver_for('toy')
    assert changed.solver_for('toy').gap_tolerance == 1e-4
    metric = pipeline.reconfigured(intrinsics=Intrinsics(500.0, 550.0, 0.0, 0.0))
    assert metric.solver_for('toy').sy == pytest.approx(1.1)
    budget = pipeline.reconfigured(certify_evaluations=7)
    assert budget.solver_for('toy').certify_evaluations == 7
    assert pipeline.solver_for('toy').certify_evaluations == PipelineConfig().certify_evaluations


@pytest.mark.parametrize('changes, field', [
    (dict(solver='magic'), 'solver'), (dict(noise_bound=0.0), 'noise_bound'), (dict(alpha=-1.0), 'alpha'),
    (dict(gap_tolerance=1.0), 'gap_tolerance'), (dict(score_threshold=float('nan')), 'score_threshold'),
    (dict(score_to_weight='cubic'), 'score_to_weight'), (dict(min_visible_keypoints=-1), 'min_visible_keypoints'),
    (dict(coefficient_output='raw'), 'coefficient_output'), (dict(max_pixel_coordinate=0.0), 'max_pixel_coordinate'),
    (dict(solver_options=(('eps', 5.0),)), 'eps'), (dict(certify_evaluations=-1), 'certify_evaluations'),
    (dict(certify_evaluations=2.5), 'certify_evaluations'),
])
def test_invalid_settings_are_refused_naming_the_field(changes, field):
    config = PipelineConfig(solver='shape_star', **{k: v for k, v in changes.items() if k != 'solver'})
    if 'solver' in changes:
        config = PipelineConfig(solver=changes['solver'])
    with pytest.raises(ProblemError) as info:
        EstimationPipeline(MODELS, config)
    assert info.value.field == field


def test_options_a_solver_does_not_take_are_refused():
    with pytest.raises(ProblemError, match='solver: altern does not take these options'):
        EstimationPipeline(MODELS, PipelineConfig(solver='altern', solver_options=(('eps', 1e-3),)))


def test_load_models_from_the_share_directory_and_errors(tmp_path):
    models = load_models(['car', 'human'], ['config/models/car.yaml', 'config/models/human.yaml'])
    assert models['car'].units == 'm' and models['car'].num_keypoints >= 20 and models['human'].num_shapes >= 2
    save_model(TOY, tmp_path / 'toy.yaml')
    assert load_models(['toy'], [str(tmp_path / 'toy.yaml')])['toy'] == TOY
    with pytest.raises(ProblemError, match='model_files: 1 files for 2 categories'):
        load_models(['a', 'b'], ['config/models/car.yaml'])
    with pytest.raises(ProblemError, match='categories: listed more than once: car'):
        load_models(['car', 'car'], ['config/models/car.yaml'] * 2)
    with pytest.raises(ProblemError, match="model of 'bus' \\(config/models/bus.yaml\\): config/models/bus.yaml: not found"):
        load_models(['bus'], ['config/models/bus.yaml'])
    (tmp_path / 'broken.yaml').write_text('name: broken\nunits: m\n')
    with pytest.raises(ProblemError, match="model of 'broken'.*broken.yaml"):
        load_models(['broken'], [str(tmp_path / 'broken.yaml')])
    with pytest.raises(ProblemError, match='categories: is empty'):
        load_models([], [])


def test_resolve_share_path(tmp_path, monkeypatch):
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    monkeypatch.setattr('sys.prefix', str(tmp_path))          # nothing installed there
    assert resolve_share_path('config/params.yaml') == REPO / 'config' / 'params.yaml'
    installed = tmp_path / 'share' / 'shape_estimator' / 'config'
    installed.mkdir(parents=True)
    (installed / 'params.yaml').write_text('installed')
    assert resolve_share_path('config/params.yaml') == installed / 'params.yaml'
    absolute = tmp_path / 'x.yaml'
    absolute.write_text('x')
    assert resolve_share_path(str(absolute)) == absolute
    with pytest.raises(ResourceError, match='no such file'):
        resolve_share_path(str(tmp_path / 'missing.yaml'))
    with pytest.raises(ResourceError, match='not found in the package share directories; tried'):
        resolve_share_path('config/nothing.yaml')
    with pytest.raises(ResourceError, match='empty path'):
        resolve_share_path('')


def test_branch_and_bound_with_a_lasso_term_is_refused_by_the_settings():
    with pytest.raises(ProblemError, match='alpha: bnb_l1 has no lasso term'):
        PipelineConfig(solver='bnb_l1', alpha=0.1).validate()
    assert PipelineConfig(solver='bnb_l1', alpha=0.0).validate().alpha == 0.0
