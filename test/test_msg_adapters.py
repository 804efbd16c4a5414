"""Pure message conversions (no DDS): keypoint messages <-> frames, results -> messages,
CameraInfo -> intrinsics."""

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Point32, PolygonStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
from std_msgs.msg import Float32MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker

from msg_adapters import estimates
from msg_adapters.camera_info import camera_info_from_intrinsics, intrinsics_from_camera_info
from msg_adapters.keypoints import (float32_multi_array_from_frame, frame_from_float32_multi_array,
                                    frame_from_message, frame_from_point_cloud2, frame_from_polygon_stamped,
                                    point_cloud2_from_frame, polygon_stamped_from_frame)
from shape_estimator.camera import Intrinsics
from shape_estimator.certificate import Certificate
from shape_estimator.detections import Detection, DetectionError, Frame
from shape_estimator.estimate import Estimate
from shape_estimator.pipeline import DetectionResult, FrameResult
from shape_estimator.problem import ProblemError

CATEGORIES = ['car', 'human', 'bike']


def random_detection(rng, n, index, category='car', missing=()):
    keypoints = rng.uniform(-50, 700, size=(n, 2)).astype(np.float32).astype(float)
    scores = rng.uniform(0.05, 1.0, size=n).astype(np.float32).astype(float)
    for i in missing:
        keypoints[i] = np.nan
        scores[i] = 0.0
    return Detection.create(category, keypoints, scores, index)


def assert_same_detections(got, expected):
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert (a.category, a.index, a.rejection) == (b.category, b.index, '')
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.scores, b.scores)


def through_cdr(message):
    """Serialize and deserialize, as DDS would."""
    return deserialize_message(serialize_message(message), type(message))


# ---------------------------------------------------------------- Float32MultiArray
def test_float32_multi_array_round_trip_keeps_every_value_and_missing_marks():
    rng = np.random.default_rng(0)
    frame = Frame(None, '', [random_detection(rng, 7, d, missing=(2, 5) if d == 1 else ()) for d in range(3)])
    message = through_cdr(float32_multi_array_from_frame(frame))
    assert [d.size for d in message.layout.dim] == [3, 7, 3]
    assert [d.stride for d in message.layout.dim] == [63, 21, 3]
    parsed = frame_from_float32_multi_array(message, 'car')
    assert parsed.stamp_ns is None and parsed.frame_id == ''
    assert_same_detections(parsed.detections, frame.detections)
    assert parsed.detections[1].visible.tolist() == [True, True, False, True, True, False, True]


def test_float32_multi_array_honours_data_offset():
    message = Float32MultiArray()
    message.layout.dim = [MultiArrayDimension(size=1, stride=6), MultiArrayDimension(size=2, stride=6),
                          MultiArrayDimension(size=3, stride=3)]
    message.layout.data_offset = 2
    message.data = [99.0, 99.0, 1.0, 2.0, 0.5, 3.0, 4.0, 0.25]
    detection = frame_from_float32_multi_array(message, 'human').detections[0]
    assert detection.category == 'human'
    np.testing.assert_array_equal(detection.keypoints, [[1, 2], [3, 4]])
    np.testing.assert_array_equal(detection.scores, [0.5, 0.25])


def layout(sizes, strides=None, data=None):
    message = Float32MultiArray()
    strides = strides or [int(np.prod(sizes[i:])) for i in range(len(sizes))]
    message.layout.dim = [MultiArrayDimension(label=f'd{i}', size=s, stride=t) for i, (s, t) in enumerate(zip(sizes, strides))]
    message.data = np.zeros(int(np.prod(sizes)) if data is None else data, dtype=np.float32)
    return message


@pytest.mark.parametrize('message, field, words', [
    (Float32MultiArray(), 'layout.dim', 'has 0 entries'),
    (layout([2, 5]), 'layout.dim', 'has 2 entries'),
    (layout([1, 5, 2]), 'layout.dim[2].size', 'is 2'),
    (layout([2, 5, 3], strides=[30, 3, 3]), 'layout.dim[1].stride', 'needs 15'),
    (layout([2, 5, 3], strides=[15, 15, 3]), 'layout.dim[0].stride', 'needs 30'),
    (layout([2, 5, 3], data=29), 'data', 'has 29 values'),
    (layout([2, 5, 3], data=31), 'data', 'has 31 values'),
    (layout([2, 0, 3]), 'layout.dim[1].size', 'without keypoints'),
    (layout([33, 2, 3]), 'detections', 'max_detections is 32'),
])
def test_float32_multi_array_layout_errors_name_the_field(message, field, words):
    with pytest.raises(DetectionError) as info:
        frame_from_float32_multi_array(message, 'car')
    assert info.value.field == field and words in str(info.value)


def test_float32_multi_array_without_detections_is_an_empty_frame():
    assert frame_from_float32_multi_array(layout([0, 26, 3]), 'car').detections == []


# ---------------------------------------------------------------- PointCloud2
def test_point_cloud2_round_trip_with_categories_header_and_order():
    rng = np.random.default_rng(1)
    detections = [random_detection(rng, 5, 7, 'bike'), random_detection(rng, 9, 2, 'car', missing=(0,)),
                  random_detection(rng, 4, 40, 'human')]
    frame = Frame(1_700_000_000_123_456_789, 'camera_optical', detections)
    message = through_cdr(point_cloud2_from_frame(frame, CATEGORIES))
    parsed = frame_from_point_cloud2(message, CATEGORIES)
    assert parsed.stamp_ns == frame.stamp_ns and parsed.frame_id == 'camera_optical'
    # Detections come back in ascending id, with index = id.
    assert_same_detections(parsed.detections, sorted(detections, key=lambda d: d.index))


def cloud(points: np.ndarray, fields, big_endian=False, height=1, row_padding=0):
    """A PointCloud2 from a structured array; ``fields`` = [(name, offset, datatype, count)]."""
    width = len(points) // height
    point_step = points.dtype.itemsize
    rows = points.tobytes()
    if row_padding:
        row_bytes = width * point_step
        rows = b''.join(rows[r * row_bytes:(r + 1) * row_bytes] + b'\0' * row_padding for r in range(height))
    return PointCloud2(height=height, width=width, is_bigendian=big_endian, point_step=point_step,
                       row_step=width * point_step + row_padding, data=rows,
                       fields=[PointField(name=n, offset=o, datatype=t, count=c) for n, o, t, c in fields])


STANDARD_FIELDS = [('u', 0, PointField.FLOAT32, 1), ('v', 4, PointField.FLOAT32, 1),
                   ('score', 8, PointField.FLOAT32, 1), ('detection', 12, PointField.UINT32, 1),
                   ('category', 16, PointField.UINT32, 1)]


def keypoint_points(values, order='<', extra=0):
    names = ['u', 'v', 'score', 'detection', 'category']
    dtype = np.dtype({'names': names, 'formats': [order + 'f4'] * 3 + [order + 'u4'] * 2,
                      'offsets': [0, 4, 8, 12, 16], 'itemsize': 20 + extra})
    points = np.zeros(len(values), dtype=dtype)
    for i, row in enumerate(values):
        points[i] = tuple(row)
    return points


def test_point_cloud2_big_endian_padded_rows_and_extra_bytes():
    values = [(10.5, 20.25, 0.5, 3, 1), (11.0, 21.0, 0.75, 3, 1), (12.0, 22.0, 1.0, 3, 1), (13.0, 23.0, 0.0, 3, 1)]
    message = cloud(keypoint_points(values, '>', extra=4), STANDARD_FIELDS, big_endian=True, height=2, row_padding=8)
    detection = frame_from_point_cloud2(message, CATEGORIES).detections[0]
    assert detection.category == 'human' and detection.index == 3
    np.testing.assert_array_equal(detection.keypoints, [[10.5, 20.25], [11, 21], [12, 22], [13, 23]])
    np.testing.assert_array_equal(detection.scores, [0.5, 0.75, 1.0, 0.0])


def test_point_cloud2_bad_detection_is_rejected_alone():
    values = [(1, 1, 1, 0, 0)] * 3 + [(1, 1, 1, 1, 7)] * 3 + [(1, 1, 1, 2, 0), (1, 1, 1, 2, 1)]
    detections = frame_from_point_cloud2(cloud(keypoint_points(values), STANDARD_FIELDS), CATEGORIES).detections
    assert [d.index for d in detections] == [0, 1, 2]
    assert detections[0].rejection == '' and detections[0].category == 'car'
    assert 'category index 7 is not in categories (3 entries' in detections[1].rejection
    assert 'disagree on the category' in detections[2].rejection


@pytest.mark.parametrize('fields, field, words', [
    (STANDARD_FIELDS[:4], 'fields', "missing field 'category'"),
    ([('u', 0, PointField.FLOAT64, 1)] + STANDARD_FIELDS[1:], 'fields.u', 'has type FLOAT64; expected FLOAT32'),
    (STANDARD_FIELDS[:3] + [('detection', 12, PointField.FLOAT32, 1), STANDARD_FIELDS[4]], 'fields.detection',
     'expected UINT32'),
    (STANDARD_FIELDS[:2] + [('score', 8, 99, 1)] + STANDARD_FIELDS[3:], 'fields.score', 'unknown datatype 99'),
    (STANDARD_FIELDS[:2] + [('score', 8, PointField.FLOAT32, 2)] + STANDARD_FIELDS[3:], 'fields.score', 'count 2'),
    (STANDARD_FIELDS[:4] + [('category', 18, PointField.UINT32, 1)], 'fields.category', 'exceeds point_step'),
    (STANDARD_FIELDS[:1] + [('v', 2, PointField.FLOAT32, 1)] + STANDARD_FIELDS[2:], 'fields.v', 'overlaps'),
    (STANDARD_FIELDS + [('u', 0, PointField.FLOAT32, 1)], 'fields', 'appears twice'),
])
def test_point_cloud2_field_errors_name_the_field(fields, field, words):
    message = cloud(keypoint_points([(1, 2, 1, 0, 0)] * 4), fields)
    with pytest.raises(DetectionError) as info:
        frame_from_point_cloud2(message, CATEGORIES)
    assert info.value.field == field and words in str(info.value)


def test_point_cloud2_size_errors():
    message = cloud(keypoint_points([(1, 2, 1, 0, 0)] * 4), STANDARD_FIELDS)
    message.data = message.data[:-1]
    with pytest.raises(DetectionError, match='data: has 79 bytes; height 1 x row_step 80'):
        frame_from_point_cloud2(message, CATEGORIES)
    message = cloud(keypoint_points([(1, 2, 1, 0, 0)] * 4), STANDARD_FIELDS)
    message.row_step = 60
    with pytest.raises(DetectionError, match='row_step: is 60'):
        frame_from_point_cloud2(message, CATEGORIES)
    many = cloud(keypoint_points([(1, 2, 1, d, 0) for d in range(40)]), STANDARD_FIELDS)
    with pytest.raises(DetectionError, match='40 detections in one message; max_detections is 32'):
        frame_from_point_cloud2(many, CATEGORIES)
    with pytest.raises(DetectionError, match='4 points in one message; the limit is 3'):
        frame_from_point_cloud2(message, CATEGORIES, max_keypoints=3)


# ---------------------------------------------------------------- PolygonStamped
def test_polygon_stamped_round_trip_and_empty_polygon():
    rng = np.random.default_rng(2)
    frame = Frame(42_000_000_017, 'cam', [random_detection(rng, 6, 0, 'human')])
    parsed = frame_from_polygon_stamped(through_cdr(polygon_stamped_from_frame(frame)), 'human')
    assert (parsed.stamp_ns, parsed.frame_id) == (42_000_000_017, 'cam')
    assert_same_detections(parsed.detections, frame.detections)
    with pytest.raises(DetectionError, match='polygon.points: is empty'):
        frame_from_polygon_stamped(PolygonStamped(), 'car')


def test_dispatch_by_input_type():
    message = PolygonStamped()
    message.polygon.points = [Point32(x=1.0, y=2.0, z=0.5)] * 3
    assert frame_from_message('polygon_stamped', message, CATEGORIES, 'bike').detections[0].category == 'bike'
    with pytest.raises(DetectionError, match="input_type: unknown input type 'image'"):
        frame_from_message('image', message, CATEGORIES, 'car')


# ---------------------------------------------------------------- results -> messages
def make_result(index, certified=True, error='', k=3, category='car'):
    if error:
        return DetectionResult(index=index, category=category, solver='shape_star', error=error, solve_ms=1.5)
    certificate = Certificate(certified, 0.99, 0.004 if not certified else 1e-5, 1e6, 1, 1e-3,
                              reason='why: certified' if certified else 'why: gap too large')
    estimate = Estimate(np.eye(3), np.array([300.0, 200.0]), np.arange(1.0, k + 1), 1.0, certificate, 'shape_star',
                        iterations=4)
    keypoints = np.arange(12.0).reshape(4, 3) + index
    return DetectionResult(index=index, category=category, solver='shape_star', estimate=estimate,
                           position=np.array([1.0, 2.0, 20.0 + index]), quaternion=np.array([0.0, 0.0, 0.6, 0.8]),
                           keypoints_camera=keypoints, coefficients=np.arange(1.0, k + 1) / 6, scale=6.0,
                           metric=True, units='m', visible=4, inliers=3, solve_ms=12.5)


FRAME = FrameResult(5_000_000_001, 'cam', [make_result(0), make_result(1, certified=False, k=2, category='human'),
                                           make_result(2, error='keypoints: 4 visible keypoints, 9 needed')])


def test_certificates_levels_messages_and_values_in_input_order():
    message = estimates.certificates_message(FRAME, 0, '/shape_estimator')
    assert (message.header.stamp.sec, message.header.stamp.nanosec, message.header.frame_id) == (5, 1, 'cam')
    levels = [status.level for status in message.status]
    assert levels == [DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR]
    assert [status.name for status in message.status] == [f'/shape_estimator: detection {i}' for i in range(3)]
    assert message.status[1].message == 'why: gap too large'
    assert message.status[2].message == 'keypoints: 4 visible keypoints, 9 needed'
    values = estimates.status_values(message.status[0])
    assert values['certified'] == 'true' and float(values['relative_gap']) == 1e-5
    assert float(values['lower_bound']) == 0.99 and float(values['objective']) == 1.0
    assert (values['inliers'], values['solver'], values['category'], values['solve_ms']) == ('3', 'shape_star', 'car',
                                                                                              '12.5')
    assert estimates.status_values(message.status[2])['certified'] == 'false'


def test_header_falls_back_to_the_given_stamp():
    frame = FrameResult(None, '', [])
    assert estimates.poses_message(frame, 7_000_000_003).header.stamp.nanosec == 3


def test_poses_of_estimated_detections_only_no_nan():
    message = estimates.poses_message(FRAME, 0)
    assert len(message.poses) == 2                    # the rejected detection 2 has no pose
    assert (message.poses[1].position.z, message.poses[1].orientation.z) == (21.0, 0.6)
    certificates = estimates.certificates_message(FRAME, 0, '/n')
    assert [estimates.status_values(s).get('pose_index') for s in certificates.status] == ['0', '1', None]


def test_coefficients_rows_of_estimated_detections_padded_with_zero():
    message = estimates.coefficients_message(FRAME, 3)
    assert [(d.size, d.stride) for d in message.layout.dim] == [(2, 6), (3, 3)]
    rows = np.array(message.data).reshape(2, 3)
    np.testing.assert_allclose(rows[0], [1 / 6, 2 / 6, 3 / 6])
    np.testing.assert_allclose(rows[1], [1 / 6, 2 / 6, 0.0])
    # the same coefficients in the stamped certificates
    values = estimates.status_values(estimates.certificates_message(FRAME, 0, '/n').status[1])
    np.testing.assert_allclose([float(c) for c in values['coefficients'].split()], [1 / 6, 2 / 6])


def test_markers_spheres_and_edges():
    message = estimates.markers_message(FRAME, 0, {'car': ((0, 1), (1, 3)), 'human': ()}, 0.1)
    kinds = [(m.ns, m.id, m.type, m.action) for m in message.markers]
    assert kinds[0][3] == Marker.DELETEALL
    assert kinds[1:] == [('shape_estimator/keypoints', 0, Marker.SPHERE_LIST, Marker.ADD),
                         ('shape_estimator/edges', 0, Marker.LINE_LIST, Marker.ADD),
                         ('shape_estimator/keypoints', 1, Marker.SPHERE_LIST, Marker.ADD)]
    spheres, lines = message.markers[1], message.markers[2]
    assert [(p.x, p.y, p.z) for p in spheres.points] == [tuple(row) for row in FRAME.results[0].keypoints_camera]
    assert [(p.x, p.y, p.z) for p in lines.points] == [tuple(FRAME.results[0].keypoints_camera[i]) for i in (0, 1, 1, 3)]
    assert spheres.scale.x == 0.1 and spheres.color.g > 0.5 and message.markers[3].color.r == 1.0


def test_rejected_frame_and_health_messages():
    message = estimates.rejected_frame_message('layout.dim: has 0 entries', 9, 'cam', '/n', 'float32_multi_array')
    assert [s.level for s in message.status] == [DiagnosticStatus.ERROR]
    assert message.status[0].message == 'rejected message: layout.dim: has 0 entries'
    health = estimates.health_message('/n: health', DiagnosticStatus.WARN, 'dropping', {'input_rate_hz': 50.0,
                                      'frames_dropped': 3, 'metric': False, 'latency_p50_ms': float('nan')}, 10)
    assert estimates.status_values(health.status[0]) == {'input_rate_hz': '50.0', 'frames_dropped': '3',
                                                         'metric': 'false', 'latency_p50_ms': 'nan'}


# ---------------------------------------------------------------- CameraInfo
def test_camera_info_uses_p_then_k():
    intrinsics = Intrinsics(600.0, 610.0, 320.0, 240.0)
    assert intrinsics_from_camera_info(through_cdr(camera_info_from_intrinsics(intrinsics))) == intrinsics
    message = CameraInfo()
    message.k = [500.0, 0.0, 300.0, 0.0, 505.0, 200.0, 0.0, 0.0, 1.0]
    message.p = [450.0, 0.0, 310.0, 0.0, 0.0, 455.0, 210.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert intrinsics_from_camera_info(message) == Intrinsics(450.0, 455.0, 310.0, 210.0)
    message.p = [0.0] * 12
    assert intrinsics_from_camera_info(message) == Intrinsics(500.0, 505.0, 300.0, 200.0)
    message.d = [0.1, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(ProblemError, match='D is nonzero'):
        intrinsics_from_camera_info(message)
    with pytest.raises(ProblemError, match='uncalibrated camera'):
        intrinsics_from_camera_info(CameraInfo())
    message.k = [-500.0, 0.0, 300.0, 0.0, 505.0, 200.0, 0.0, 0.0, 1.0]
    message.d = []
    with pytest.raises(ProblemError, match='camera_info: fx: focal length must be > 0'):
        intrinsics_from_camera_info(message)


# ---------------------------------------------------------------- node parameters: code, YAML and docs agree
def test_default_params_file_and_docs_match_the_declared_parameters():
    import re
    from pathlib import Path

    import yaml

    from shape_estimator.node import PARAMETERS
    repo = Path(__file__).resolve().parent.parent
    values = yaml.safe_load((repo / 'config' / 'params.yaml').read_text())['/**']['ros__parameters']
    assert values == {name: default for name, (default, _) in PARAMETERS.items()}
    table = (repo / 'docs' / 'node.md').read_text().split('\n## Parameters', 1)[1].split('\n## ', 1)[0]
    documented = {name for row in re.findall(r'^\| (`[^|]+`) \|', table, re.M) for name in re.findall(r'`(\w+)`', row)}
    assert documented == set(PARAMETERS)
    for name, (_, descriptor) in PARAMETERS.items():
        assert descriptor.description, name


def test_a_suspect_estimate_is_warn_with_its_reason_and_a_trusted_one_ok_even_uncertified():
    """shape_sharp's own assessment decides OK/WARN; the certificate is reported beside it."""
    from dataclasses import replace
    trusted = replace(make_result(0, certified=False), solver='shape_sharp', suspect='')
    suspect = replace(make_result(1, certified=False), solver='shape_sharp', suspect='5 inliers, 6 needed')
    message = estimates.certificates_message(FrameResult(1, 'cam', [trusted, suspect]), 0, '/n')
    assert [status.level for status in message.status] == [DiagnosticStatus.OK, DiagnosticStatus.WARN]
    assert message.status[0].message == 'why: gap too large'
    assert message.status[1].message == 'suspect: 5 inliers, 6 needed; why: gap too large'
    values = [estimates.status_values(status) for status in message.status]
    assert [v['suspect'] for v in values] == ['', '5 inliers, 6 needed'] and values[1]['certified'] == 'false'
    assert 'suspect' not in estimates.status_values(estimates.certificates_message(FRAME, 0, '/n').status[0])
