"""What the node publishes, driven over loopback DDS (issue 15, defects 4 to 7): no NaN in any
per-frame message when one detection is rejected (RViz drops a message with a NaN), the
correspondence of poses to detections, frame ids, coefficients that can be matched to their
frame, and the CameraInfo: latched publishers are received, and without one no pose in pixels
is published as if it were metric."""
import math
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PolygonStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float32MultiArray

from msg_adapters.camera_info import camera_info_from_intrinsics
from msg_adapters.estimates import status_values
from msg_adapters.keypoints import float32_multi_array_from_frame, polygon_stamped_from_frame
from ros_testing import TIMEOUT_S, Estimator, toy_model, wait_until
from shape_estimator.detections import Detection, Frame
from shape_estimator.synth import SceneConfig, generate_scene

pytestmark = pytest.mark.ros
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
TOY = toy_model(0)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def toy_parameters(toy_file, **overrides):
    return dict(categories=['toy'], model_files=[toy_file], default_category='toy', noise_bound=3.0,
                solver_processes=0, **overrides)


def good(seed, index):
    scene = generate_scene(TOY, SceneConfig(camera='weak'), seed)
    return Detection.create('toy', scene.keypoints, scene.weights, index)


def rejected(index):
    return Detection.create('toy', np.full((TOY.num_keypoints, 2), np.nan), np.ones(TOY.num_keypoints), index)


def floats_in(message, path='') -> list:
    """(path, value) of every float field of a ROS message, recursively (arrays included)."""
    found = []
    if isinstance(message, float):
        return [(path, message)]
    if isinstance(message, (list, tuple, np.ndarray)) or type(message).__name__ == 'array':
        for i, item in enumerate(message):
            found += floats_in(item, f'{path}[{i}]')
        return found
    if hasattr(message, 'get_fields_and_field_types'):
        for name in message.get_fields_and_field_types():
            found += floats_in(getattr(message, name), f'{path}.{name}')
    return found


def assert_no_nan(message, what):
    bad = [(path, value) for path, value in floats_in(message) if not math.isfinite(value)]
    assert not bad, f'{what}: {bad[:5]}'
    for status in getattr(message, 'status', []):
        text = [(kv.key, kv.value) for kv in status.values if kv.value in ('nan', '-nan')]
        assert not text, f'{what}: {status.name}: {text}'


@pytest.fixture(scope='module')
def float_node(peer, toy_file):
    estimator = Estimator(peer, 'outputs_float', Float32MultiArray, toy_parameters(toy_file, frame_id='cam_param'))
    yield estimator
    estimator.process.close()


def test_a_rejected_detection_puts_no_nan_in_any_message(float_node):
    frame = Frame(None, '', [good(1, 0), rejected(1), good(2, 2)])
    certificates, poses, coefficients, markers = float_node.send(float32_multi_array_from_frame(frame))
    assert [s.level for s in certificates.status] == [OK, ERROR, OK]
    for message, what in ((certificates, 'certificates'), (poses, 'poses'), (coefficients, 'coefficients'),
                          (markers, 'markers')):
        assert_no_nan(message, what)
    # Only estimated detections have a pose (and a coefficient row); each estimated status
    # names its slot, a rejected one has none.
    assert len(poses.poses) == 2 and [d.size for d in coefficients.layout.dim] == [2, TOY.num_shapes]
    slots = [status_values(s).get('pose_index') for s in certificates.status]
    assert slots == ['0', None, '1'], slots
    assert [status_values(s)['index'] for s in certificates.status] == ['0', '1', '2']


def test_header_less_input_gets_the_frame_id_parameter_and_coefficients_carry_a_stamp(float_node):
    frame = Frame(None, '', [good(3, 0), good(4, 1)])
    certificates, poses, coefficients, markers = float_node.send(float32_multi_array_from_frame(frame))
    assert poses.header.frame_id == certificates.header.frame_id == 'cam_param'
    assert all(m.header.frame_id == 'cam_param' for m in markers.markers)
    # The coefficients of each detection, with the frame's header (the certificates'), equal
    # the rows of the header-less ~/coefficients message.
    rows = np.array(coefficients.data).reshape(2, -1)
    for row, status in zip(rows, certificates.status):
        values = status_values(status)
        np.testing.assert_allclose([float(c) for c in values['coefficients'].split()], row, rtol=1e-12)
    assert (poses.header.stamp.sec, poses.header.stamp.nanosec) == (certificates.header.stamp.sec,
                                                                     certificates.header.stamp.nanosec)


def test_frame_id_comes_from_the_latched_camera_info(peer, toy_file):
    """A CameraInfo published reliable + transient-local before the node starts is received;
    its frame id and intrinsics are used; then a sensor-data publisher updates it."""
    name = 'outputs_latched'
    config = SceneConfig(camera='perspective', depth=20.0, fx=800.0, fy=820.0, cx=300.0, cy=250.0)
    latched = peer.publisher(CameraInfo, f'/{name}/camera_info', LATCHED)
    latched.publish(camera_info_from_intrinsics(config.intrinsics, 1280, 720, 'camera_from_info'))
    estimator = Estimator(peer, name, PolygonStamped, toy_parameters(
        toy_file, input_type='polygon_stamped', use_camera_info=True, frame_id='cam_param'),
        camera_info_qos=qos_profile_sensor_data)
    try:
        scene = generate_scene(TOY, config, 31)
        detection = Detection.create('toy', scene.keypoints, scene.weights, 0)
        # The input's own header frame id wins; an empty one falls back to the CameraInfo's.
        certificates, poses, *_ = estimator.send(polygon_stamped_from_frame(Frame(5, '', [detection])))
        assert status_values(certificates.status[0])['metric'] == 'true', certificates.status[0].message
        assert poses.header.frame_id == 'camera_from_info'
        assert np.linalg.norm(np.array([poses.poses[0].position.x, poses.poses[0].position.y,
                                        poses.poses[0].position.z]) - scene.truth.position) < 0.03 * config.depth
        certificates, poses, *_ = estimator.send(polygon_stamped_from_frame(Frame(6, 'own_frame', [detection])))
        assert poses.header.frame_id == 'own_frame'
        # A best-effort (sensor data) CameraInfo publisher is heard too.
        estimator.camera_info.publish(camera_info_from_intrinsics(config.intrinsics, 1280, 720, 'camera_2'))
        assert wait_until(lambda: estimator.send(polygon_stamped_from_frame(Frame(7, '', [detection])))[1]
                          .header.frame_id == 'camera_2', TIMEOUT_S, 0.2)
        # The latched publisher was seen and got its own subscription (which the best-effort
        # publisher, beside it, does not match: an incompatible QoS is logged in this mixed case).
        assert 'has a latched publisher' in estimator.process.log()
    finally:
        estimator.process.close()
        peer.node.destroy_publisher(latched)


def test_without_camera_info_no_pose_is_published_as_metric(peer, toy_file):
    estimator = Estimator(peer, 'outputs_no_info', PolygonStamped, toy_parameters(
        toy_file, input_type='polygon_stamped', use_camera_info=True, diagnostics_period_s=0.5), health=True)
    try:
        scene = generate_scene(TOY, SceneConfig(camera='weak'), 40)
        message = polygon_stamped_from_frame(Frame(9, 'cam', [Detection.create('toy', scene.keypoints,
                                                                                scene.weights, 0)]))
        certificates, poses, coefficients, markers = estimator.send(message)
        assert [s.level for s in certificates.status] == [ERROR]
        assert 'camera_info' in certificates.status[0].message, certificates.status[0].message
        assert len(poses.poses) == 0 and len(coefficients.data) == 0
        assert [m.action for m in markers.markers] == [markers.markers[0].DELETEALL]
        assert wait_until(lambda: any('camera_info' in s.message and s.level >= WARN
                                      for s in estimator.health_reports()), 5.0), \
            [s.message for s in estimator.health_reports()]
        values = status_values(estimator.health_reports()[-1])
        assert values['metric'] == 'false' and values['camera_info_received'] == 'false'
        # With a CameraInfo, metric poses.
        config = SceneConfig(camera='perspective', depth=20.0, fx=800.0, fy=820.0, cx=300.0, cy=250.0)
        estimator.camera_info.publish(camera_info_from_intrinsics(config.intrinsics, 1280, 720, 'cam'))
        perspective = generate_scene(TOY, config, 41)
        message = polygon_stamped_from_frame(Frame(10, 'cam', [Detection.create('toy', perspective.keypoints,
                                                                                 perspective.weights, 0)]))
        assert wait_until(lambda: status_values(estimator.send(message)[0].status[0]).get('metric') == 'true',
                          TIMEOUT_S, 0.2)
        # A reliable volatile camera driver (this test's publisher) meets one compatible
        # subscription: neither side logs an incompatible QoS, and no latched one is made.
        log = estimator.process.log()
        assert 'incompatible QoS' not in log and 'has a latched publisher' not in log, log
    finally:
        estimator.process.close()


def test_intrinsics_parameters_serve_until_the_first_camera_info(peer, toy_file):
    """use_camera_info with fx..cy given (the demo's set-up): the frames before the first
    CameraInfo are metric with the parameters' intrinsics, not rejected."""
    config = SceneConfig(camera='perspective', depth=20.0, fx=800.0, fy=820.0, cx=300.0, cy=250.0)
    estimator = Estimator(peer, 'outputs_param_intrinsics', PolygonStamped, toy_parameters(
        toy_file, input_type='polygon_stamped', use_camera_info=True, fx=800.0, fy=820.0, cx=300.0, cy=250.0))
    try:
        scene = generate_scene(TOY, config, 42)
        message = polygon_stamped_from_frame(Frame(11, 'cam', [Detection.create('toy', scene.keypoints,
                                                                                 scene.weights, 0)]))
        certificates, poses, _, _ = estimator.send(message)
        assert certificates.status[0].level != ERROR, certificates.status[0].message
        values = status_values(certificates.status[0])
        assert values['metric'] == 'true'
        assert abs(poses.poses[0].position.z - scene.truth.position[2]) < 0.05 * scene.truth.position[2]
    finally:
        estimator.process.close()


@pytest.mark.parametrize('tracking', [True, False])
def test_a_stream_of_one_object_keeps_one_track_id(peer, toy_file, tracking):
    """Frames of one object 0.1 s apart: with tracking every estimate after the first names the
    same track (status value track_id); without, none does."""
    config = SceneConfig(camera='perspective', depth=20.0, fx=800.0, fy=800.0, cx=300.0, cy=250.0, noise_px=0.0)
    estimator = Estimator(peer, f'outputs_tracks_{int(tracking)}', PolygonStamped, toy_parameters(
        toy_file, input_type='polygon_stamped', fx=800.0, fy=800.0, cx=300.0, cy=250.0, tracking=tracking))
    try:
        scene = generate_scene(TOY, config, 43)
        rng = np.random.default_rng(0)
        track_ids = []
        for frame_number in range(6):
            keypoints = scene.keypoints + rng.normal(0.0, 0.5, size=scene.keypoints.shape)
            message = polygon_stamped_from_frame(Frame(1_000_000_000 + frame_number * 100_000_000, 'cam',
                                                       [Detection.create('toy', keypoints, scene.weights, 0)]))
            certificates = estimator.send(message)[0]
            values = status_values(certificates.status[0])
            assert values['metric'] == 'true', certificates.status[0].message
            track_ids.append(values.get('track_id'))
        if tracking:
            assert track_ids[0] is not None and len(set(track_ids)) == 1, track_ids
        else:
            assert track_ids == [None] * 6
    finally:
        estimator.process.close()


def test_background_certificates_name_the_frame_and_track_they_prove(peer, toy_file):
    """background_certify_evaluations: certificates come on ~/certified beside the estimates,
    each with the stamp of a frame that was sent and the track id its estimate had. Each is
    checked against an independent computation: Shape* (its SCS path) solving the problem the
    certificate is of (the frame's inlier keypoints corrected to weak perspective at the pose
    and shape the entry gives) has an optimum no lower bound may exceed and, when certified, the
    entry's objective is that optimum; its rotation is within 2 deg of the published estimate of
    that frame. Later estimates of the track carry the newest certified frame's stamp. (No shape
    prior here, shape_prior 0, so that the entry's pose, shape and inliers define the certified
    problem; the prior's certificates are checked in test_perspective.py.)"""
    from shape_estimator_msgs.msg import ShapeEstimateArray
    from msg_adapters.keypoints import stamp_to_ns
    from scipy.spatial.transform import Rotation
    from shape_estimator.perspective import ImageModel, metric_shape, weak_perspective_keypoints
    from shape_estimator.problem import ShapeProblem
    from shape_estimator.shape_star import ShapeStar
    config = SceneConfig(camera='perspective', depth=20.0, fx=800.0, fy=800.0, cx=300.0, cy=250.0, noise_px=0.5)
    estimator = Estimator(peer, 'outputs_background', PolygonStamped, toy_parameters(
        toy_file, input_type='polygon_stamped', fx=800.0, fy=800.0, cx=300.0, cy=250.0,
        background_certify_evaluations=50, diagnostics_period_s=0.5, shape_prior=0.0), health=True)
    try:
        certified = peer.subscribe(ShapeEstimateArray, '/outputs_background/certified')
        estimates = peer.subscribe(ShapeEstimateArray, '/outputs_background/estimates')
        peer.wait_for_publishers('/outputs_background/certified')
        scene = generate_scene(TOY, config, 44)
        rng = np.random.default_rng(44)
        published, keypoints_sent = {}, {}

        def send(frame_number):
            stamp = 2_000_000_000 + frame_number * 100_000_000
            keypoints = scene.keypoints + rng.normal(scale=0.5, size=scene.keypoints.shape)   # fresh noise
            message = polygon_stamped_from_frame(Frame(stamp, 'cam', [Detection.create('toy', keypoints,
                                                                                        scene.weights, 0)]))
            certificates, poses, _, _ = estimator.send(message)
            values = status_values(certificates.status[0])
            pose = poses.poses[0].orientation
            published[stamp] = (values.get('track_id'), Rotation.from_quat([pose.x, pose.y, pose.z, pose.w]))
            keypoints_sent[stamp] = keypoints.astype(np.float32).astype(float)   # as PolygonStamped carries them
            return stamp
        for frame_number in range(6):
            send(frame_number)
            time.sleep(0.1)
        messages = certified.wait_for(1, TIMEOUT_S)
        assert messages
        image = ImageModel(config.intrinsics)
        newest_certified = 0
        for array in messages:
            stamp = stamp_to_ns(array.header.stamp)
            assert stamp in published and array.header.frame_id == 'cam'
            (entry,) = array.estimates
            track_id, rotation = published[stamp]
            assert track_id and entry.track_id == track_id
            proof = entry.certificate
            orientation, position = entry.pose.orientation, entry.pose.position
            mine = Rotation.from_quat([orientation.x, orientation.y, orientation.z, orientation.w])
            assert np.degrees((mine * rotation.inv()).magnitude()) < 2.0
            inliers = np.asarray(entry.inliers, dtype=bool)
            corrected, _ = weak_perspective_keypoints(
                mine.as_matrix(), np.array([position.x, position.y, position.z]),
                metric_shape(TOY.shapes, np.asarray(entry.coefficients)), keypoints_sent[stamp], image, inliers)
            problem = ShapeProblem.create(corrected, TOY.shapes, inliers.astype(float), 0.0, 1.0, 1.0)
            independent = ShapeStar(TOY.shapes, certify_candidates=False).solve_problem(problem)
            assert independent.certificate.certified
            assert proof.lower_bound <= independent.objective * (1 + 1e-6) + 1e-9      # a valid bound
            assert proof.objective >= independent.objective * (1 - 1e-3) - 1e-9       # nothing beats the optimum
            if proof.certified:
                assert proof.relative_gap <= proof.gap_tolerance
                assert proof.objective <= independent.objective * (1 + 2e-3) + 1e-9   # it is that optimum
                newest_certified = max(newest_certified, stamp)
        assert newest_certified, [m.estimates[0].certificate.reason for m in messages]
        assert wait_until(lambda: any(status_values(s).get('background_certified', '0') != '0'
                                      for s in estimator.health_reports()), 10.0)
        later = send(20)
        entry = next(m for m in estimates.wait_for(7, TIMEOUT_S) if stamp_to_ns(m.header.stamp) == later).estimates[0]
        carried = stamp_to_ns(entry.track_certified_stamp)
        assert carried == (later if entry.certificate.certified else newest_certified) or carried > newest_certified
        assert carried in published                   # always the stamp of a frame of the track
        # The frames' poses at their track's fused shape come with them once the track has one
        # (the first frame's has none; frame 20, 1.5 s after the others, starts a new track).
        by_stamp = {stamp_to_ns(m.header.stamp): m.estimates[0] for m in estimates.wait_for(7, TIMEOUT_S)}
        first_six = [by_stamp[stamp] for stamp in sorted(published)[:6]]
        assert not first_six[0].fused_pose_valid and first_six[-1].fused_pose_valid, \
            [e.fused_pose_valid for e in first_six]
        for entry in first_six:
            assert entry.fused_pose_valid == (len(entry.fused_coefficients) == TOY.num_shapes)
            if entry.fused_pose_valid:
                fused_position = entry.fused_pose.position
                assert np.linalg.norm(np.array([fused_position.x, fused_position.y, fused_position.z])
                                      - scene.truth.position) < 0.03 * config.depth
    finally:
        estimator.process.close()


def test_a_slow_background_certifier_never_holds_up_the_estimates(peer, toy_file):
    """The certifier takes 3 s a job (debug_certify_delay_s): every frame is still answered at
    once, at most one job per track waits, and the certificate comes after its frame's estimate."""
    from shape_estimator_msgs.msg import ShapeEstimateArray
    from msg_adapters.keypoints import stamp_to_ns
    config = SceneConfig(camera='perspective', depth=20.0, fx=800.0, fy=800.0, cx=300.0, cy=250.0, noise_px=0.0)
    estimator = Estimator(peer, 'outputs_slow_certifier', PolygonStamped, toy_parameters(
        toy_file, input_type='polygon_stamped', fx=800.0, fy=800.0, cx=300.0, cy=250.0,
        background_certify_evaluations=50, debug_certify_delay_s=3.0, diagnostics_period_s=0.2), health=True)
    try:
        certified = peer.subscribe(ShapeEstimateArray, '/outputs_slow_certifier/certified')
        peer.wait_for_publishers('/outputs_slow_certifier/certified')
        scene = generate_scene(TOY, config, 45)
        answers, sent = [], {}
        for frame_number in range(10):
            stamp = 3_000_000_000 + frame_number * 100_000_000
            message = polygon_stamped_from_frame(Frame(stamp, 'cam', [Detection.create('toy', scene.keypoints,
                                                                                        scene.weights, 0)]))
            sent[stamp] = time.monotonic()
            estimator.send(message)
            answers.append(time.monotonic() - sent[stamp])
            time.sleep(0.1)
        first_sent = min(sent.values())
        # Every estimate came within a fraction of the certifier's 3 s, the first certificate after it.
        assert max(answers) < 1.5, answers
        assert len(certified) == 0 or certified.arrivals[0] - first_sent >= 3.0
        messages = certified.wait_for(1, TIMEOUT_S)
        assert stamp_to_ns(messages[0].header.stamp) in sent
        assert certified.arrivals[0] - sent[stamp_to_ns(messages[0].header.stamp)] >= 3.0
        waiting = [int(status_values(s).get('background_jobs_waiting', '0')) for s in estimator.health_reports()]
        assert waiting and max(waiting) <= 1          # one track: the newest frame replaces the older job
    finally:
        estimator.process.close()
