"""Fuzzing: randomly malformed keypoint messages of each input type, every one answered by an
ERROR status, no crash.

In process (the bulk, no DDS): >= 1000 messages per input type through the same path as the
node (msg_adapters.keypoints -> EstimationPipeline -> msg_adapters.estimates, serialized as
DDS would). Over DDS: a few hundred to live node processes, with valid frames in between that
must still be estimated.

Every generated message carries at least one defect (chosen at random, listed in DEFECTS_*),
on top of random sizes, layouts and values (NaN, Inf, huge and negative coordinates).
"""
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Point32, PolygonStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from msg_adapters import estimates
from msg_adapters.keypoints import DEFAULT_MAX_DETECTIONS, frame_from_message
from shape_estimator.detections import DetectionError
from shape_estimator.models import BasisModel
from shape_estimator.pipeline import EstimationPipeline, PipelineConfig

ERROR = DiagnosticStatus.ERROR
CATEGORIES = ['toy', 'toy5']
N = 12                                    # keypoints of both test models
IN_PROCESS_MESSAGES = 1000                # per input type
OVER_DDS_MESSAGES = 120                   # per input type
UINT32_MAX = 2 ** 32 - 1


def toy_model(seed, num_shapes, name):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(N, 3))
    return BasisModel(name=name, units='m', keypoint_names=tuple(f'k{i}' for i in range(N)),
                      shapes=base[None] + 0.3 * rng.normal(size=(num_shapes, N, 3)))


MODELS = {'toy': toy_model(0, 3, 'toy'), 'toy5': toy_model(1, 5, 'toy5')}


# ------------------------------------------------------------------ random content
def random_values(rng, count):
    """Pixel-like values with random NaN, Inf, huge and negative entries."""
    values = rng.uniform(-200.0, 2000.0, size=count)
    special = rng.random(count)
    values[special < 0.05] = np.nan
    values[(special >= 0.05) & (special < 0.08)] = np.inf * rng.choice([-1, 1])
    values[(special >= 0.08) & (special < 0.12)] = rng.uniform(-1e30, 1e30)
    return values


def keypoint_block(rng, n, defect):
    """(n, 3) rows (u, v, score) of one detection, carrying ``defect`` when it is a value defect."""
    rows = np.column_stack([rng.uniform(-100, 1400, n), rng.uniform(-100, 800, n), rng.uniform(0.1, 1.0, n)])
    if rng.random() < 0.5:
        mask = rng.random((n, 3)) < 0.1
        rows[mask] = random_values(rng, int(mask.sum()))
    i = rng.integers(n)
    if defect == 'inf_coordinate':
        rows[i, rng.integers(2)] = np.inf * rng.choice([-1, 1])
        rows[i, 2] = rng.uniform(0.1, 1.0)
    elif defect == 'nan_score':
        rows[i, 2] = np.nan
    elif defect == 'inf_score':
        rows[i, 2] = np.inf
    elif defect == 'huge_coordinate':
        rows[i, rng.integers(2)] = rng.choice([-1, 1]) * 10 ** rng.uniform(5.5, 30)
        rows[i, 2] = rng.uniform(0.1, 1.0)
    elif defect == 'too_few_visible':
        rows[:, 2] = np.where(rng.random(n) < 0.5, -rng.random(n), 0.0)
        keep = rng.choice(n, size=rng.integers(0, 4), replace=False)        # fewer than the 4 needed at K = 3
        rows[keep, 2] = rng.uniform(0.1, 1.0, len(keep))
        rows[keep, :2] = rng.uniform(0, 500, (len(keep), 2))
        nan_rows = rng.random(n) < 0.3
        rows[nan_rows & ~np.isin(np.arange(n), keep), 0] = np.nan
    elif defect == 'one_point':
        rows[:, :2] = rng.uniform(-500, 500, 2)
        rows[:, 2] = rng.uniform(0.1, 1.0, n)
    return rows


def clean_block(rng):
    """A well-formed detection of random pixels (garbage for the solver, which must cope)."""
    return np.column_stack([rng.uniform(0, 1280, N), rng.uniform(0, 720, N), rng.uniform(0.1, 1.0, N)])


VALUE_DEFECTS = ('inf_coordinate', 'nan_score', 'inf_score', 'huge_coordinate', 'too_few_visible', 'one_point')


def keypoint_count(rng, defect):
    """N for one detection: wrong (1 .. 10,000, never 12) for 'wrong_count', else the model's."""
    if defect != 'wrong_count':
        return N
    if rng.random() < 0.05:
        return 10000
    return int(rng.choice([rng.integers(1, N), rng.integers(N + 1, 40), rng.integers(40, 1000)]))


# ------------------------------------------------------------------ Float32MultiArray
DEFECTS_FLOAT = ('dims', 'width', 'stride', 'data_length', 'too_many_detections', 'zero_keypoints',
                 'wrong_count') + VALUE_DEFECTS


def fuzz_float32_multi_array(rng):
    defect = str(rng.choice(DEFECTS_FLOAT))
    detections = int(rng.integers(1, 5))
    n = keypoint_count(rng, defect)
    blocks = [keypoint_block(rng, n, defect if defect in VALUE_DEFECTS else '') for _ in range(detections)]
    if n == N and rng.random() < 0.1:
        blocks.insert(int(rng.integers(len(blocks) + 1)), clean_block(rng))
        detections += 1
    block = np.concatenate(blocks).ravel()
    sizes = [detections, n, 3]
    if defect == 'dims':
        sizes = [int(s) for s in rng.integers(0, 20, size=rng.choice([0, 1, 2, 4, 5, 6]))]
    elif defect == 'width':
        sizes[2] = int(rng.choice([0, 1, 2, 4, 7, UINT32_MAX]))
    elif defect == 'too_many_detections':
        sizes[0] = int(rng.integers(DEFAULT_MAX_DETECTIONS + 1, UINT32_MAX))
    elif defect == 'zero_keypoints':
        sizes[1] = 0
    strides = [int(np.prod(sizes[i:])) % (UINT32_MAX + 1) for i in range(len(sizes))]
    if defect == 'stride':
        axis = rng.integers(3)
        strides[axis] = int((strides[axis] + rng.integers(1, 1000)) % (UINT32_MAX + 1))
    offset = int(rng.choice([0, 0, 0, rng.integers(1, 10)]))
    data = np.concatenate([random_values(rng, offset), block]) if offset else block
    if defect == 'data_length':
        change = int(rng.integers(1, 50)) * int(rng.choice([-1, 1]))
        data = data[:max(len(data) + change, 0)] if change < 0 else np.concatenate([data, random_values(rng, change)])
        if len(data) == offset + int(np.prod(sizes)):
            data = np.concatenate([data, [1.0]])
    message = Float32MultiArray()
    message.layout.dim = [MultiArrayDimension(label=str(rng.integers(100)), size=s, stride=t)
                          for s, t in zip(sizes, strides)]
    message.layout.data_offset = offset
    message.data = data.astype(np.float32)
    return defect, message


# ------------------------------------------------------------------ PointCloud2
DEFECTS_CLOUD = ('missing_field', 'field_type', 'field_count', 'field_offset', 'duplicate_field', 'data_length',
                 'row_step', 'too_many_detections', 'unknown_category', 'mixed_category', 'wrong_count') + VALUE_DEFECTS
CLOUD_FIELDS = [('u', PointField.FLOAT32), ('v', PointField.FLOAT32), ('score', PointField.FLOAT32),
                ('detection', PointField.UINT32), ('category', PointField.UINT32)]


def fuzz_point_cloud2(rng):
    defect = str(rng.choice(DEFECTS_CLOUD))
    big_endian = bool(rng.random() < 0.3)
    order = '>' if big_endian else '<'
    detections = int(rng.integers(DEFAULT_MAX_DETECTIONS + 1, 60)) if defect == 'too_many_detections' else int(rng.integers(1, 4))
    ids = rng.choice(10 ** 6, size=detections, replace=False)
    rows, id_column, category_column = [], [], []
    for detection_id in ids:
        n = keypoint_count(rng, defect)
        rows.append(keypoint_block(rng, n, defect if defect in VALUE_DEFECTS else ''))
        id_column.append(np.full(n, detection_id))
        category = rng.integers(len(CATEGORIES), 1000) if defect == 'unknown_category' else rng.integers(len(CATEGORIES))
        categories = np.full(n, category)
        if defect == 'mixed_category':
            categories[rng.integers(n)] = (category + 1) % len(CATEGORIES)
        category_column.append(categories)
    if rng.random() < 0.1:
        rows.append(clean_block(rng))
        id_column.append(np.full(N, 10 ** 6 + 1))
        category_column.append(np.zeros(N))
    values = np.concatenate(rows)
    extra = int(rng.choice([0, 0, 4, 12]))
    dtype = np.dtype({'names': ['u', 'v', 'score', 'detection', 'category'],
                      'formats': [order + 'f4'] * 3 + [order + 'u4'] * 2,
                      'offsets': [0, 4, 8, 12, 16], 'itemsize': 20 + extra})
    points = np.zeros(len(values), dtype=dtype)
    points['u'], points['v'], points['score'] = values[:, 0], values[:, 1], values[:, 2]
    points['detection'] = np.concatenate(id_column)
    points['category'] = np.concatenate(category_column)
    fields = [PointField(name=name, offset=offset, datatype=datatype, count=1)
              for (name, datatype), offset in zip(CLOUD_FIELDS, (0, 4, 8, 12, 16))]
    which = int(rng.integers(len(fields)))
    if defect == 'missing_field':
        del fields[which]
    elif defect == 'field_type':
        fields[which].datatype = int(rng.choice([t for t in range(0, 12) if t != fields[which].datatype]))
    elif defect == 'field_count':
        fields[which].count = int(rng.choice([0, 2, 3, UINT32_MAX]))
    elif defect == 'field_offset':
        fields[which].offset = int(rng.choice([dtype.itemsize - 2, dtype.itemsize, UINT32_MAX - 2,
                                               fields[which].offset + rng.choice([-2, 2]) if which else 2]))
    elif defect == 'duplicate_field':
        fields.insert(int(rng.integers(len(fields) + 1)), PointField(name=fields[which].name, offset=0,
                                                                      datatype=PointField.FLOAT32, count=1))
    if rng.random() < 0.2:
        fields.append(PointField(name='x', offset=0, datatype=PointField.FLOAT64, count=1))   # ignored extras
    data = points.tobytes()
    row_step = len(points) * dtype.itemsize
    if defect == 'data_length':
        change = int(rng.integers(1, 64))
        data = data[:-change] if rng.random() < 0.5 else data + bytes(rng.integers(0, 256, change, dtype=np.uint8))
    elif defect == 'row_step':
        row_step = int(rng.integers(0, row_step))
    message = PointCloud2(height=1, width=len(points), fields=fields, is_bigendian=big_endian,
                          point_step=dtype.itemsize, row_step=row_step, data=data, is_dense=bool(rng.random() < 0.5))
    message.header.frame_id = 'fuzz'
    message.header.stamp.sec = int(rng.integers(0, 2 ** 31))
    return defect, message


# ------------------------------------------------------------------ PolygonStamped
DEFECTS_POLYGON = ('empty', 'wrong_count') + VALUE_DEFECTS


def fuzz_polygon_stamped(rng):
    defect = str(rng.choice(DEFECTS_POLYGON))
    message = PolygonStamped()
    message.header.frame_id = 'fuzz'
    if defect != 'empty':
        rows = keypoint_block(rng, keypoint_count(rng, defect), defect if defect in VALUE_DEFECTS else '')
        message.polygon.points = [Point32(x=float(u), y=float(v), z=float(s))
                                  for u, v, s in rows.astype(np.float32)]
    return defect, message


FUZZERS = {'float32_multi_array': fuzz_float32_multi_array, 'point_cloud2': fuzz_point_cloud2,
           'polygon_stamped': fuzz_polygon_stamped}
DEFECTS = {'float32_multi_array': DEFECTS_FLOAT, 'point_cloud2': DEFECTS_CLOUD, 'polygon_stamped': DEFECTS_POLYGON}


def through_cdr(message):
    return deserialize_message(serialize_message(message), type(message))


def answer_in_process(input_type, message, pipeline):
    """What the node publishes on ~/certificates for one message (its callback + worker path)."""
    try:
        frame = frame_from_message(input_type, message, CATEGORIES, 'toy')
    except DetectionError as error:
        return estimates.rejected_frame_message(str(error), 0, '', '/fuzz', input_type)
    return estimates.certificates_message(pipeline.process(frame), 0, '/fuzz')


@pytest.mark.parametrize('input_type', list(FUZZERS))
def test_fuzzed_messages_in_process_each_get_an_error(input_type):
    rng = np.random.default_rng(sum(map(ord, input_type)))
    pipeline = EstimationPipeline(MODELS, PipelineConfig(solver='altern'))
    seen_defects = set()
    for i in range(IN_PROCESS_MESSAGES):
        defect, message = FUZZERS[input_type](rng)
        seen_defects.add(defect)
        answer = through_cdr(answer_in_process(input_type, through_cdr(message), pipeline))
        levels = [status.level for status in answer.status]
        assert ERROR in levels, (i, defect, [s.message for s in answer.status])
        for status in answer.status:
            if status.level == ERROR:
                assert status.message, (i, defect)
    assert seen_defects == set(DEFECTS[input_type])


# ------------------------------------------------------------------ over DDS to live nodes
@pytest.mark.ros
@pytest.mark.parametrize('input_type', list(FUZZERS))
def test_fuzzed_messages_over_dds_the_node_keeps_serving(input_type, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    from msg_adapters.keypoints import INPUT_TYPES, float32_multi_array_from_frame, point_cloud2_from_frame, \
        polygon_stamped_from_frame
    from ros_testing import NodeProcess, TestPeer
    from shape_estimator.detections import Detection, Frame
    from shape_estimator.models import save_model
    from shape_estimator.synth import SceneConfig, generate_scene

    files = []
    for name, model in MODELS.items():
        save_model(model, tmp_path / f'{name}.yaml')
        files.append(str(tmp_path / f'{name}.yaml'))
    name = f'fuzz_{input_type}'
    node = NodeProcess(dict(input_type=input_type, input_qos='reliable', categories=CATEGORIES, model_files=files,
                            default_category='toy', noise_bound=3.0, log_throttle_s=1.0),
                       remaps=[('__node', name), ('keypoints', f'/{name}/keypoints')]).start()
    peer = TestPeer(f'{name}_peer')
    try:
        certificates = peer.subscribe(DiagnosticArray, f'/{name}/certificates')
        publisher = peer.publisher(INPUT_TYPES[input_type], f'/{name}/keypoints')
        peer.wait_for_subscribers(publisher, timeout_s=60.0)
        peer.wait_for_publishers(f'/{name}/certificates', timeout_s=60.0)
        scene = generate_scene(MODELS['toy'], SceneConfig(camera='weak'), 3)
        valid_frame = Frame(1, 'cam', [Detection.create('toy', scene.keypoints, scene.weights, 0)])
        valid = {'float32_multi_array': lambda: float32_multi_array_from_frame(valid_frame),
                 'point_cloud2': lambda: point_cloud2_from_frame(valid_frame, CATEGORIES),
                 'polygon_stamped': lambda: polygon_stamped_from_frame(valid_frame)}[input_type]()
        rng = np.random.default_rng(7 + len(input_type))

        def answer(message):
            count = len(certificates)
            publisher.publish(message)
            try:
                return certificates.wait_for(count + 1, 60.0)[count]
            except TimeoutError as error:
                raise AssertionError(f'{error}; node log:\n{node.log()}') from None

        for i in range(OVER_DDS_MESSAGES):
            defect, message = FUZZERS[input_type](rng)
            reply = answer(message)
            assert ERROR in [s.level for s in reply.status], (i, defect, [s.message for s in reply.status])
            if i % 40 == 39:     # the node still estimates valid frames
                reply = answer(valid)
                assert [s.level for s in reply.status] == [DiagnosticStatus.OK], [s.message for s in reply.status]
        assert node.running()
    finally:
        peer.close()
        code = node.stop()
        log = node.log()
        node.close()
    assert code == 0 and 'Traceback' not in log, log
