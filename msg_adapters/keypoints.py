"""Keypoint messages <-> shape_estimator.detections.Frame.

Inputs (``INPUT_TYPES``), all in pixels, score <= 0 or a NaN coordinate = missing keypoint:
- 'float32_multi_array': std_msgs/Float32MultiArray, layout.dim = [detections D, keypoints N, 3]
  with row-major strides (dim[0].stride = D*N*3, dim[1].stride = N*3, dim[2].stride = 3),
  data_offset honoured, data (u, v, score) per keypoint; labels are free text. No header: the
  frame's stamp is None and its frame id ''. All detections are of ``default_category``.
- 'point_cloud2': sensor_msgs/PointCloud2, one point per keypoint, with FLOAT32 fields u, v,
  score and UINT32 fields detection, category (count 1 each; other fields are ignored).
  Points of one detection are its keypoints in model order; detections are reported in
  ascending detection id, with index = the id; category indexes the ``categories`` parameter.
  Header stamp and frame id are carried through.
- 'polygon_stamped': geometry_msgs/PolygonStamped, one detection of ``default_category``,
  point (x, y, z) = (u, v, score).

A message that cannot be read as a whole raises DetectionError naming the field; a detection
that can be delimited but is invalid on its own (a category index out of range, points that
disagree on the category) becomes a rejected Detection, so that the others are still solved.
The reverse conversions (Frame -> message) serve tools and tests.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point32, PolygonStamped
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float32MultiArray, Header, MultiArrayDimension

from shape_estimator.detections import Detection, DetectionError, Frame

INPUT_TYPES = {
    'float32_multi_array': Float32MultiArray,
    'point_cloud2': PointCloud2,
    'polygon_stamped': PolygonStamped,
}
# Protects the node's memory from absurd messages; far above any detector's output.
DEFAULT_MAX_DETECTIONS = 32
DEFAULT_MAX_KEYPOINTS = 100_000

POINT_FIELD_TYPES = {  # datatype constant -> (name, numpy kind, size in bytes)
    PointField.INT8: ('INT8', 'i1', 1), PointField.UINT8: ('UINT8', 'u1', 1),
    PointField.INT16: ('INT16', 'i2', 2), PointField.UINT16: ('UINT16', 'u2', 2),
    PointField.INT32: ('INT32', 'i4', 4), PointField.UINT32: ('UINT32', 'u4', 4),
    PointField.FLOAT32: ('FLOAT32', 'f4', 4), PointField.FLOAT64: ('FLOAT64', 'f8', 8),
}
# The fields the estimator reads from a PointCloud2 and the type each must have.
KEYPOINT_CLOUD_FIELDS = (('u', PointField.FLOAT32), ('v', PointField.FLOAT32), ('score', PointField.FLOAT32),
                         ('detection', PointField.UINT32), ('category', PointField.UINT32))


def message_type(input_type: str):
    """The ROS message class for an input_type, or DetectionError('input_type', ...)."""
    if input_type not in INPUT_TYPES:
        raise DetectionError('input_type', f'unknown input type {input_type!r}; choose one of {", ".join(INPUT_TYPES)}')
    return INPUT_TYPES[input_type]


def frame_from_message(input_type: str, message, categories, default_category: str,
                       max_detections: int = DEFAULT_MAX_DETECTIONS,
                       max_keypoints: int = DEFAULT_MAX_KEYPOINTS) -> Frame:
    """Dispatch on input_type (see the module docstring)."""
    message_type(input_type)
    if input_type == 'float32_multi_array':
        return frame_from_float32_multi_array(message, default_category, max_detections, max_keypoints)
    if input_type == 'point_cloud2':
        return frame_from_point_cloud2(message, categories, max_detections, max_keypoints)
    return frame_from_polygon_stamped(message, default_category, max_keypoints)


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def header_for(frame: Frame) -> Header:
    return Header(stamp=ns_to_stamp(frame.stamp_ns or 0), frame_id=frame.frame_id)


def _check_limits(detections: int, keypoints: int, max_detections: int, max_keypoints: int) -> None:
    if detections > max_detections:
        raise DetectionError('detections', f'{detections} detections in one message; max_detections is {max_detections}')
    if keypoints > max_keypoints:
        raise DetectionError('keypoints', f'{keypoints} keypoints in one message; the limit is {max_keypoints}')


# ---------------------------------------------------------------- Float32MultiArray
def frame_from_float32_multi_array(message: Float32MultiArray, category: str,
                                   max_detections: int = DEFAULT_MAX_DETECTIONS,
                                   max_keypoints: int = DEFAULT_MAX_KEYPOINTS) -> Frame:
    dims = message.layout.dim
    if len(dims) != 3:
        raise DetectionError('layout.dim', f'has {len(dims)} entries; expected 3: [detections, keypoints, 3]')
    num_detections, num_keypoints, width = (int(d.size) for d in dims)
    if width != 3:
        raise DetectionError('layout.dim[2].size', f'is {width}; expected 3 (u, v, score)')
    expected_strides = (num_detections * num_keypoints * 3, num_keypoints * 3, 3)
    for axis, (dim, expected) in enumerate(zip(dims, expected_strides)):
        if int(dim.stride) != expected:
            raise DetectionError(f'layout.dim[{axis}].stride', f'is {dim.stride}; row-major layout needs {expected}')
    if num_detections > 0 and num_keypoints == 0:
        raise DetectionError('layout.dim[1].size', 'is 0: detections without keypoints')
    _check_limits(num_detections, num_detections * num_keypoints, max_detections, max_keypoints)
    offset = int(message.layout.data_offset)
    values_needed = offset + expected_strides[0]
    if len(message.data) != values_needed:
        raise DetectionError('data', f'has {len(message.data)} values; the layout needs data_offset {offset} + '
                             f'{num_detections} x {num_keypoints} x 3 = {values_needed}')
    values = np.asarray(message.data, dtype=np.float32)[offset:].astype(float)
    values = values.reshape(num_detections, num_keypoints, 3)
    detections = [Detection.create(category, values[d, :, :2], values[d, :, 2], d) for d in range(num_detections)]
    return Frame(None, '', detections)


def float32_multi_array_from_frame(frame: Frame) -> Float32MultiArray:
    """All detections must have the same number of keypoints; missing ones keep their values."""
    counts = {d.num_keypoints for d in frame.detections}
    if len(counts) > 1:
        raise DetectionError('detections', f'Float32MultiArray needs one keypoint count, got {sorted(counts)}')
    num_keypoints = counts.pop() if counts else 0
    num_detections = len(frame.detections)
    values = np.zeros((num_detections, num_keypoints, 3), dtype=np.float32)
    for d, detection in enumerate(frame.detections):
        values[d, :, :2] = detection.keypoints
        values[d, :, 2] = detection.scores
    message = Float32MultiArray()
    message.layout.dim = [
        MultiArrayDimension(label='detections', size=num_detections, stride=num_detections * num_keypoints * 3),
        MultiArrayDimension(label='keypoints', size=num_keypoints, stride=num_keypoints * 3),
        MultiArrayDimension(label='u_v_score', size=3, stride=3),
    ]
    message.data = values.ravel()
    return message


# ---------------------------------------------------------------- PointCloud2
def _cloud_points(message: PointCloud2) -> np.ndarray:
    """The points as a numpy structured array of the five keypoint fields."""
    fields = {}
    for point_field in message.fields:
        if point_field.name in fields:
            raise DetectionError('fields', f'field {point_field.name!r} appears twice')
        fields[point_field.name] = point_field
    point_step, row_step = int(message.point_step), int(message.row_step)
    height, width = int(message.height), int(message.width)
    names, formats, offsets = [], [], []
    order = '>' if message.is_bigendian else '<'
    for name, datatype in KEYPOINT_CLOUD_FIELDS:
        if name not in fields:
            raise DetectionError('fields', f'missing field {name!r}; needed: {", ".join(n for n, _ in KEYPOINT_CLOUD_FIELDS)}')
        point_field = fields[name]
        if point_field.datatype != datatype:
            got = POINT_FIELD_TYPES.get(point_field.datatype, (f'unknown datatype {point_field.datatype}',))[0]
            raise DetectionError(f'fields.{name}', f'has type {got}; expected {POINT_FIELD_TYPES[datatype][0]}')
        if point_field.count != 1:
            raise DetectionError(f'fields.{name}', f'has count {point_field.count}; expected 1')
        _, kind, size = POINT_FIELD_TYPES[datatype]
        if point_field.offset + size > point_step:
            raise DetectionError(f'fields.{name}', f'offset {point_field.offset} + {size} bytes exceeds point_step {point_step}')
        names.append(name)
        formats.append(order + kind)
        offsets.append(int(point_field.offset))
    spans = sorted(zip(offsets, names))
    for (offset_a, name_a), (offset_b, name_b) in zip(spans, spans[1:]):
        if offset_b < offset_a + 4:   # every keypoint field is 4 bytes wide
            raise DetectionError(f'fields.{name_b}', f'offset {offset_b} overlaps field {name_a!r} at offset {offset_a}')
    if width * point_step > row_step:
        raise DetectionError('row_step', f'is {row_step}; width {width} x point_step {point_step} = {width * point_step} needed')
    if len(message.data) != height * row_step:
        raise DetectionError('data', f'has {len(message.data)} bytes; height {height} x row_step {row_step} = '
                             f'{height * row_step} expected')
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': point_step})
    raw = np.frombuffer(message.data, dtype=np.uint8).reshape(height, row_step)[:, :width * point_step]
    return np.ascontiguousarray(raw).view(dtype).reshape(-1)


def frame_from_point_cloud2(message: PointCloud2, categories, max_detections: int = DEFAULT_MAX_DETECTIONS,
                            max_keypoints: int = DEFAULT_MAX_KEYPOINTS) -> Frame:
    total = int(message.height) * int(message.width)
    if total > max_keypoints:
        raise DetectionError('keypoints', f'{total} points in one message; the limit is {max_keypoints}')
    points = _cloud_points(message)
    ids = points['detection']
    order = np.argsort(ids, kind='stable')
    unique_ids, starts = np.unique(ids[order], return_index=True)
    _check_limits(len(unique_ids), total, max_detections, max_keypoints)
    categories = list(categories)
    detections = []
    for detection_id, group in zip(unique_ids, np.split(order, starts[1:]) if total else []):
        index = int(detection_id)
        category_ids = np.unique(points['category'][group])
        if len(category_ids) != 1:
            detections.append(Detection.rejected('', index, f'its points disagree on the category '
                                                 f'(indices {", ".join(str(int(c)) for c in category_ids[:5])})'))
            continue
        category_index = int(category_ids[0])
        if category_index >= len(categories):
            detections.append(Detection.rejected(f'#{category_index}', index,
                                                 f'category index {category_index} is not in categories '
                                                 f'({len(categories)} entries: {", ".join(categories)})'))
            continue
        selected = points[group]
        keypoints = np.column_stack([selected['u'], selected['v']]).astype(float)
        detections.append(Detection.create(categories[category_index], keypoints,
                                           selected['score'].astype(float), index))
    return Frame(stamp_to_ns(message.header.stamp), message.header.frame_id, detections)


def point_cloud2_from_frame(frame: Frame, categories) -> PointCloud2:
    """One point per keypoint (fields u, v, score, detection, category), detection = index."""
    categories = list(categories)
    dtype = np.dtype([('u', '<f4'), ('v', '<f4'), ('score', '<f4'), ('detection', '<u4'), ('category', '<u4')])
    rows = []
    for detection in frame.detections:
        if detection.category not in categories:
            raise DetectionError('category', f'{detection.category!r} is not in categories {categories}')
        block = np.zeros(detection.num_keypoints, dtype=dtype)
        block['u'], block['v'] = detection.keypoints[:, 0], detection.keypoints[:, 1]
        block['score'] = detection.scores
        block['detection'] = detection.index
        block['category'] = categories.index(detection.category)
        rows.append(block)
    points = np.concatenate(rows) if rows else np.zeros(0, dtype=dtype)
    return PointCloud2(
        header=header_for(frame), height=1, width=len(points),
        fields=[PointField(name=name, offset=dtype.fields[name][1], datatype=datatype, count=1)
                for name, datatype in KEYPOINT_CLOUD_FIELDS],
        is_bigendian=False, point_step=dtype.itemsize, row_step=dtype.itemsize * len(points),
        data=points.tobytes(), is_dense=False)


# ---------------------------------------------------------------- PolygonStamped
def frame_from_polygon_stamped(message: PolygonStamped, category: str,
                               max_keypoints: int = DEFAULT_MAX_KEYPOINTS) -> Frame:
    points = message.polygon.points
    if len(points) == 0:
        raise DetectionError('polygon.points', 'is empty; expected one point (u, v, score) per keypoint')
    _check_limits(1, len(points), 1, max_keypoints)
    values = np.array([(p.x, p.y, p.z) for p in points], dtype=float)
    detection = Detection.create(category, values[:, :2], values[:, 2], 0)
    return Frame(stamp_to_ns(message.header.stamp), message.header.frame_id, [detection])


def polygon_stamped_from_frame(frame: Frame) -> PolygonStamped:
    if frame.num_detections != 1:
        raise DetectionError('detections', f'PolygonStamped carries exactly one detection, got {frame.num_detections}')
    detection = frame.detections[0]
    message = PolygonStamped(header=header_for(frame))
    message.polygon.points = [Point32(x=float(u), y=float(v), z=float(s))
                              for (u, v), s in zip(detection.keypoints, detection.scores)]
    return message
