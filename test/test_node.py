"""Integration: the node as its own process, real DDS on loopback, a test publisher and
subscribers. Ground truth from shape_estimator.synth; each input type; OK / WARN / ERROR;
parameter changes through the parameter service; malformed messages; clean shutdown."""
import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PolygonStamped, PoseArray
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_msgs.msg import Float32MultiArray, Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.camera_info import camera_info_from_intrinsics
from msg_adapters.estimates import status_values
from msg_adapters.keypoints import float32_multi_array_from_frame, point_cloud2_from_frame, polygon_stamped_from_frame
from ros_testing import (REPO_ROOT, TIMEOUT_S, Estimator, NodeProcess, TestPeer, alive, children, cmdline, descendants,
                         toy_model, wait_until)
from shape_estimator.detections import Detection, Frame
from shape_estimator.models import load_model, save_model
from shape_estimator.rotations import rotation_angle_deg
from shape_estimator.synth import SceneConfig, generate_scene

pytestmark = pytest.mark.ros
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
CAR = load_model(REPO_ROOT / 'config' / 'models' / 'car.yaml')


TOY = toy_model(0)
TOY4 = toy_model(1, num_shapes=4, name='toy4')


@pytest.fixture(scope='module')
def model_files(tmp_path_factory):
    directory = tmp_path_factory.mktemp('models')
    save_model(TOY, directory / 'toy.yaml')
    save_model(TOY4, directory / 'toy4.yaml')
    (directory / 'broken.yaml').write_text('name: broken\nunits: m\nkeypoints: [a, b, c]\nshapes: [[[0, 0]]]\n')
    return {'toy': str(directory / 'toy.yaml'), 'toy4': str(directory / 'toy4.yaml'),
            'broken': str(directory / 'broken.yaml'), 'car': str(REPO_ROOT / 'config' / 'models' / 'car.yaml')}


@pytest.fixture(scope='module')
def peer():
    participant = TestPeer('test_node_peer')
    yield participant
    participant.close()


def weak_scene(model, seed, **overrides):
    return generate_scene(model, SceneConfig(camera='weak', **overrides), seed)


def detection(scene, category, index=0):
    keypoints = scene.keypoints.copy()
    keypoints[scene.weights == 0] = np.nan
    return Detection.create(category, keypoints, scene.weights.copy(), index)


def coefficient_rows(message):
    dims = message.layout.dim
    return np.array(message.data).reshape(dims[0].size, dims[1].size)


def pose_of(message, i):
    pose = message.poses[i]
    position = np.array([pose.position.x, pose.position.y, pose.position.z])
    quaternion = [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
    return position, quaternion


def assert_matches_weak_truth(poses, coefficients, row, scene, atol_px=1e-3):
    position, quaternion = pose_of(poses, row)
    np.testing.assert_allclose(position, [*scene.truth.translation, 0.0], atol=atol_px)
    assert rotation_angle_deg(Rotation.from_quat(quaternion).as_matrix(), scene.truth.rotation) < 1e-2
    k = len(scene.truth.metric_coefficients)
    np.testing.assert_allclose(coefficient_rows(coefficients)[row, :k], scene.truth.metric_coefficients, atol=1e-4)


def assert_node_stops_cleanly(estimator, sig):
    code = estimator.process.stop(sig, timeout_s=20.0)
    log = estimator.process.log()
    assert code == 0, log
    assert 'worker stopped, node destroyed, shutting down' in log and 'Traceback' not in log, log


def send_until(estimator, message, applied, timeout_s=TIMEOUT_S):
    """Send ``message`` until its answer satisfies ``applied`` (a parameter change applies once
    the solvers are rebuilt, off the executor: a few ms, about a second for a new relaxation)."""
    deadline = time.monotonic() + timeout_s
    while True:
        answer = estimator.send(message)
        if applied(answer) or time.monotonic() > deadline:
            return answer
        time.sleep(0.1)


# ------------------------------------------------------------------ Float32MultiArray, default solver
@pytest.fixture(scope='module')
def float_node(peer, model_files):
    estimator = Estimator(peer, 'estimator_float', Float32MultiArray, dict(
        categories=['toy', 'car'], model_files=[model_files['toy'], model_files['car']], default_category='toy',
        noise_bound=3.0, tracking=False))            # independent random views, not one object's stream
    yield estimator
    estimator.process.close()


def test_float32_clean_frames_match_the_truth_and_are_certified(float_node):
    assert float_node.get('solver') == {'solver': 'shape_sharp'}       # the default
    scenes = [weak_scene(TOY, seed, missing_rate=0.2) for seed in (10, 11)]
    message = float32_multi_array_from_frame(Frame(None, '', [detection(s, 'toy', i) for i, s in enumerate(scenes)]))
    before_ns = time.time_ns()
    certificates, poses, coefficients, markers = float_node.send(message)
    assert [s.level for s in certificates.status] == [OK, OK], [s.message for s in certificates.status]
    for row, scene in enumerate(scenes):
        assert_matches_weak_truth(poses, coefficients, row, scene)
        values = status_values(certificates.status[row])
        assert values['certified'] == 'true' and values['solver'] == 'shape_sharp' and values['category'] == 'toy'
        assert float(values['relative_gap']) <= 1e-3 and values['inliers'] == '10'
        assert float(values['lower_bound']) <= float(values['objective']) + 1e-9
    # No header in the input: the node's clock at reception.
    stamp_ns = poses.header.stamp.sec * 10 ** 9 + poses.header.stamp.nanosec
    assert before_ns - 1e9 < stamp_ns < time.time_ns() and poses.header == certificates.header == markers.markers[1].header
    # layout [detections, K] with K = the largest loaded model (car, 12): toy rows padded with 0.
    assert [(d.label, d.size) for d in coefficients.layout.dim] == [('detections', 2), ('coefficients', CAR.num_shapes)]
    assert np.all(coefficient_rows(coefficients)[:, TOY.num_shapes:] == 0)
    spheres = [m for m in markers.markers if m.type == Marker.SPHERE_LIST]
    assert [len(m.points) for m in spheres] == [TOY.num_keypoints] * 2


def test_float32_malformed_messages_get_errors_and_the_node_keeps_serving(float_node):
    def raw(sizes, strides, count, fill=1.0):
        message = Float32MultiArray()
        message.layout.dim = [MultiArrayDimension(label='', size=a, stride=b) for a, b in zip(sizes, strides)]
        message.data = np.full(count, fill, dtype=np.float32)
        return message

    n = TOY.num_keypoints
    whole_message_errors = {
        'layout sizes disagree with the data': (raw([1, n, 3], [3 * n, 3 * n, 3], 3 * n - 1), 'data: has 35 values'),
        'empty': (Float32MultiArray(), 'layout.dim: has 0 entries'),
        'strides': (raw([1, n, 3], [3 * n, 3, 3], 3 * n), 'layout.dim[1].stride: is 3'),
    }
    for name, (message, words) in whole_message_errors.items():
        certificates, *_ = float_node.send(message, estimated=False)
        assert [s.level for s in certificates.status] == [ERROR], name
        assert words in certificates.status[0].message, (name, certificates.status[0].message)
    scene = weak_scene(TOY, 12)
    good = detection(scene, 'toy')
    nan_scores = Detection.create('toy', good.keypoints, np.where(np.arange(n) == 3, np.nan, 1.0), 0)
    all_nan = Detection.create('toy', np.full((n, 2), np.nan), np.ones(n), 0)
    huge = Detection.create('toy', np.where(np.arange(n)[:, None] == 0, -1e9, good.keypoints), good.scores, 0)
    many = Detection.create('toy', np.ones((10000, 2)), np.ones(10000), 0)
    detection_errors = {
        'NaN score': (nan_scores, 'score of keypoint 3 is nan'),
        'NaN coordinates everywhere': (all_nan, '0 visible keypoints'),
        'huge negative coordinate': (huge, 'keypoint 0 at (-1e+09'),
        '10,000 keypoints': (many, '10000 keypoints, but the model of \'toy\' has 12'),
    }
    for name, (bad, words) in detection_errors.items():
        certificates, poses, coefficients, _ = float_node.send(float32_multi_array_from_frame(Frame(None, '', [bad])))
        assert [s.level for s in certificates.status] == [ERROR], name
        assert words in certificates.status[0].message, (name, certificates.status[0].message)
        assert len(poses.poses) == 0 and coefficient_rows(coefficients).shape == (0, CAR.num_shapes)
    # A frame mixing good and bad detections keeps the order; the good ones are still estimated.
    other = weak_scene(TOY, 13)
    mixed = Frame(None, '', [detection(scene, 'toy', 0), Detection.create('toy', all_nan.keypoints, all_nan.scores, 1),
                             detection(other, 'toy', 2)])
    certificates, poses, coefficients, _ = float_node.send(float32_multi_array_from_frame(mixed))
    assert [s.level for s in certificates.status] == [OK, ERROR, OK]
    # Poses and coefficient rows of the estimated detections only; pose_index names the slot.
    assert [status_values(s).get('pose_index') for s in certificates.status] == ['0', None, '1']
    assert_matches_weak_truth(poses, coefficients, 0, scene)
    assert_matches_weak_truth(poses, coefficients, 1, other)
    assert len(poses.poses) == 2
    assert float_node.process.running()


def test_parameter_changes_take_effect_and_bad_ones_are_refused(float_node, model_files):
    scene = weak_scene(TOY, 14)
    message = float32_multi_array_from_frame(Frame(None, '', [detection(scene, 'toy')]))
    # WARN: estimated but not certified (Shape*, whose status is its certificate, with a gap
    # tolerance no solver meets), once the solvers are rebuilt.
    assert [r.successful for r in float_node.set(solver='shape_star', gap_tolerance=1e-12)] == [True, True]
    certificates, poses, coefficients, _ = send_until(float_node, message, lambda a: a[0].status[0].level == WARN)
    assert [s.level for s in certificates.status] == [WARN]
    assert 'exceeds' in certificates.status[0].message and status_values(certificates.status[0])['certified'] == 'false'
    assert_matches_weak_truth(poses, coefficients, 0, scene)
    # A local solver: WARN, and the certificate says so.
    assert [r.successful for r in float_node.set(solver='altern', gap_tolerance=1e-3)] == [True, True]
    certificates, *_ = send_until(float_node, message,
                                  lambda a: status_values(a[0].status[0])['solver'] == 'altern')
    assert status_values(certificates.status[0])['solver'] == 'altern' and certificates.status[0].level == WARN
    refused = {
        'solver': ('magic', 'unknown solver'),
        'noise_bound': (-1.0, ''),                         # out of the declared range
        'score_to_weight': ('cubic', 'unknown mapping'),
        'default_category': ('truck', "'truck' is not in categories"),
        'model_files': ([model_files['broken'], model_files['car']], 'broken.yaml'),
        'categories': (['toy'], '2 files for 1 categories'),
        'alpha': (1.0, 'alpha'),                           # with bnb_l1 (set atomically below)
        'input_type': ('point_cloud2', ''),                # read-only
    }
    for name, (value, words) in refused.items():
        if name == 'alpha':
            result, = float_node.set(atomically=True, solver='bnb_l1', alpha=value)
        else:
            result, = float_node.set(**{name: value})
        assert not result.successful, name
        assert words in result.reason, (name, result.reason)
    assert float_node.get('solver', 'noise_bound', 'input_type') == {'solver': 'altern', 'noise_bound': 3.0,
                                                                     'input_type': 'float32_multi_array'}
    # A model change (both lists at once): the new model is loaded and used from the next frame.
    result, = float_node.set(atomically=True, categories=['toy4', 'car'],
                             model_files=[model_files['toy4'], model_files['car']],
                             default_category='toy4', solver='shape_sharp')
    assert result.successful, result.reason
    scene4 = weak_scene(TOY4, 15)
    certificates, poses, coefficients, _ = send_until(
        float_node, float32_multi_array_from_frame(Frame(None, '', [detection(scene4, 'toy4')])),
        lambda a: a[0].status[0].level == OK)
    assert certificates.status[0].level == OK and certificates.status[0].hardware_id == 'toy4'
    assert_matches_weak_truth(poses, coefficients, 0, scene4)
    result, = float_node.set(atomically=True, categories=['toy', 'car'],
                             model_files=[model_files['toy'], model_files['car']],
                             default_category='toy')
    assert result.successful, result.reason


def test_float32_node_stops_cleanly_on_sigint(float_node):
    assert_node_stops_cleanly(float_node, signal.SIGINT)


# ------------------------------------------------------------------ PointCloud2, metric from parameters
@pytest.fixture(scope='module')
def cloud_node(peer, model_files):
    intrinsics = SceneConfig(camera='perspective', fx=900.0, fy=900.0).intrinsics
    estimator = Estimator(peer, 'estimator_cloud', PointCloud2, dict(
        input_type='point_cloud2', categories=['car', 'toy'], model_files=[model_files['car'], model_files['toy']],
        noise_bound=3.0, fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy))
    yield estimator
    estimator.process.close()


def test_point_cloud2_metric_poses_header_and_unknown_category(cloud_node):
    config = SceneConfig(camera='perspective', depth=25.0, fx=900.0, fy=900.0, noise_px=0.2)
    scenes = [generate_scene(TOY, config, seed) for seed in (20, 21)]
    frame = Frame(1_234_567_890_000_000_123, 'camera_optical_frame',
                  [detection(scenes[0], 'toy', 4), detection(scenes[1], 'toy', 9)])
    message = point_cloud2_from_frame(frame, ['car', 'toy'])
    # A third detection (id 6) whose category index (5) is not in categories.
    unknown = point_cloud2_from_frame(Frame(0, '', [detection(scenes[0], 'car', 6)]), ['x', 'y', 'z', 'w', 'v', 'car'])
    message.data = bytes(message.data) + bytes(unknown.data)
    message.width += unknown.width
    message.row_step += unknown.row_step
    certificates, poses, coefficients, markers = cloud_node.send(message)
    assert [s.level for s in certificates.status] == [OK, ERROR, OK]            # ascending detection id
    assert [status_values(s)['index'] for s in certificates.status] == ['4', '6', '9']
    assert 'category index 5 is not in categories (2 entries: car, toy)' in certificates.status[1].message
    assert (poses.header.stamp.sec, poses.header.stamp.nanosec) == (1_234_567_890, 123)
    assert poses.header.frame_id == certificates.header.frame_id == 'camera_optical_frame'
    for slot, (row, scene) in enumerate(((0, scenes[0]), (2, scenes[1]))):
        position, quaternion = pose_of(poses, slot)
        assert np.linalg.norm(position - scene.truth.position) < 0.03 * config.depth
        assert rotation_angle_deg(Rotation.from_quat(quaternion).as_matrix(), scene.truth.rotation) < 2.0
        values = status_values(certificates.status[row])
        assert values['metric'] == 'true' and values['perspective_refined'] == 'true'
        assert float(values['depth']) == pytest.approx(scene.truth.position[2], rel=0.03)
        np.testing.assert_allclose(np.sum(coefficient_rows(coefficients)[slot]), 1.0, atol=1e-9)
    assert len(poses.poses) == 2 and 'pose_index' not in status_values(certificates.status[1])


def test_point_cloud2_car_detection_with_a_local_solver(cloud_node):
    # The shipped car model (K = 12) through the fast local solver; the pose is image-accurate.
    assert [r.successful for r in cloud_node.set(solver='altern')] == [True]
    config = SceneConfig(camera='perspective', depth=30.0, fx=900.0, fy=900.0, rotation='road')
    scene = generate_scene(CAR, config, 22)
    certificates, poses, coefficients, markers = send_until(
        cloud_node, point_cloud2_from_frame(Frame(5, 'cam', [detection(scene, 'car')]), ['car', 'toy']),
        lambda a: status_values(a[0].status[0])['solver'] == 'altern')
    assert certificates.status[0].level == WARN, certificates.status[0].message
    position, quaternion = pose_of(poses, 0)
    assert np.linalg.norm(position - scene.truth.position) < 0.05 * config.depth
    assert rotation_angle_deg(Rotation.from_quat(quaternion).as_matrix(), scene.truth.rotation) < 3.0
    edges = [m for m in markers.markers if m.type == Marker.LINE_LIST]
    assert len(edges) == 1 and len(edges[0].points) == 2 * len(CAR.edges)
    assert_node_stops_cleanly(cloud_node, signal.SIGTERM)


# ------------------------------------------------------------------ PolygonStamped, intrinsics from CameraInfo
@pytest.fixture(scope='module')
def polygon_node(peer, model_files):
    estimator = Estimator(peer, 'estimator_polygon', PolygonStamped, dict(
        input_type='polygon_stamped', categories=['toy'], model_files=[model_files['toy']], default_category='toy',
        noise_bound=3.0, use_camera_info=True))
    yield estimator
    estimator.process.close()


def test_polygon_stamped_waits_for_camera_info_then_metric(polygon_node):
    weak = weak_scene(TOY, 30)
    certificates, poses, coefficients, _ = polygon_node.send(polygon_stamped_from_frame(
        Frame(77, 'cam', [detection(weak, 'toy')])))
    # No CameraInfo yet: no pose in pixels published as if it were metric.
    assert certificates.status[0].level == ERROR and 'no CameraInfo' in certificates.status[0].message
    assert len(poses.poses) == 0
    config = SceneConfig(camera='perspective', depth=20.0, fx=800.0, fy=820.0, cx=300.0, cy=250.0)
    polygon_node.camera_info.publish(camera_info_from_intrinsics(config.intrinsics, 1280, 720, 'cam'))
    scene = generate_scene(TOY, config, 31)
    message = polygon_stamped_from_frame(Frame(78, 'cam', [detection(scene, 'toy')]))
    deadline = time.monotonic() + TIMEOUT_S
    while True:   # CameraInfo and keypoints travel on different topics: wait until it applied
        certificates, poses, *_ = polygon_node.send(message)
        if status_values(certificates.status[0]).get('metric') == 'true' or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert status_values(certificates.status[0])['metric'] == 'true'
    position, quaternion = pose_of(poses, 0)
    assert np.linalg.norm(position - scene.truth.position) < 0.03 * config.depth
    assert rotation_angle_deg(Rotation.from_quat(quaternion).as_matrix(), scene.truth.rotation) < 2.0
    # An empty polygon is rejected as a whole; the node keeps serving.
    certificates, *_ = polygon_node.send(PolygonStamped(), estimated=False)
    assert certificates.status[0].level == ERROR and 'polygon.points: is empty' in certificates.status[0].message
    certificates, *_ = polygon_node.send(message)
    assert certificates.status[0].level == OK


# ------------------------------------------------------------------ solver processes
@pytest.fixture(scope='module')
def process_node(peer, model_files):
    estimator = Estimator(peer, 'estimator_processes', PolygonStamped, dict(
        input_type='polygon_stamped', categories=['toy'], model_files=[model_files['toy']], default_category='toy',
        noise_bound=3.0, solver_processes=2, queue_depth=10, tracking=False))   # independent random views
    yield estimator
    estimator.process.close()


def test_solver_processes_answer_a_burst_in_order_and_take_parameter_changes(process_node):
    assert len(children(process_node.process.pid)) >= 2     # the workers (the spawn helper may add one)
    scenes = [weak_scene(TOY, 40 + i) for i in range(6)]
    before = len(process_node.certificates)
    for stamp, scene in enumerate(scenes, start=1):   # a burst: both workers busy, frames queued
        process_node.input.publish(polygon_stamped_from_frame(Frame(stamp * 10 ** 9, 'cam', [detection(scene, 'toy')])))
    try:
        certificates = process_node.certificates.wait_for(before + len(scenes), TIMEOUT_S)[before:]
        poses = process_node.poses.wait_for(before + len(scenes), TIMEOUT_S)[before:]
        coefficients = process_node.coefficients.wait_for(before + len(scenes), TIMEOUT_S)[before:]
    except TimeoutError as error:
        raise AssertionError(f'{error}; node log:\n{process_node.process.log()}') from None
    assert [c.header.stamp.sec for c in certificates] == [1, 2, 3, 4, 5, 6]     # published in order
    for certificate, pose, coefficient, scene in zip(certificates, poses, coefficients, scenes):
        assert certificate.status[0].level == OK, certificate.status[0].message
        assert status_values(certificate.status[0])['certified'] == 'true'
        assert_matches_weak_truth(pose, coefficient, 0, scene)
    # A parameter change reaches the workers from the next frame.
    assert [r.successful for r in process_node.set(solver='shape_star', gap_tolerance=1e-12)] == [True, True]
    certificates, poses, coefficients, _ = send_until(
        process_node, polygon_stamped_from_frame(Frame(7 * 10 ** 9, 'cam', [detection(scenes[0], 'toy')])),
        lambda a: a[0].status[0].level == WARN)
    assert certificates.status[0].level == WARN and 'exceeds' in certificates.status[0].message
    assert_matches_weak_truth(poses, coefficients, 0, scenes[0])


def test_solver_processes_stop_with_the_node(process_node):
    below = descendants(process_node.process.pid)
    assert_node_stops_cleanly(process_node, signal.SIGINT)
    # the workers and multiprocessing's resource tracker exit with the node (give them a moment)
    assert wait_until(lambda: not alive(below), 10.0), [cmdline(pid) for pid in alive(below)]


# ------------------------------------------------------------------ start-up errors
@pytest.mark.parametrize('parameters, words', [
    (dict(model_files=['config/models/car.yaml', 'nothere.yaml']), "model_files: model of 'human' (nothere.yaml)"),
    (dict(input_type='image'), "input_type: unknown input type 'image'"),
    (dict(noise_bound=-5.0), 'Parameter noise_bound out of range'),
    (dict(default_category='truck'), "default_category: 'truck' is not in categories"),
])
def test_invalid_configuration_exits_with_code_1_naming_the_problem(parameters, words):
    node = NodeProcess(parameters).start()
    try:
        code = node.wait(TIMEOUT_S)
        log = node.log()
    finally:
        node.close()
    assert code == 1 and 'cannot start: ' in log and words in log and 'Traceback' not in log, log
