"""Bags written by shape-bag synth and BagWriter: standard rosbag2 (metadata.yaml, CDR) that
rosbags and rclpy read, with the synthesized scenes and their ground truth inside (no DDS)."""
import json
from dataclasses import replace

import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader
from scipy.spatial.transform import Rotation

from msg_adapters.camera_info import intrinsics_from_camera_info
from msg_adapters.keypoints import frame_from_message
from shape_estimator.bag import (SCENE_METADATA_KEY, BagError, BagWriter, bag_info, deserialize, read_messages,
                                 typestore)
from shape_estimator.cli import bag as bag_cli
from shape_estimator.models import BasisModel, save_model
from shape_estimator.synth import SceneConfig, generate_scene

RATES = (0.0, 0.25)
FRAMES_PER_RATE = 3
RATE_HZ = 4.0
START_NS = 1_700_000_000_000_000_000
EXTENSIONS = {'mcap': '.mcap', 'sqlite3': '.db3'}


def small_model(num_points: int = 12) -> BasisModel:
    """A K = 3 model (a box-like object and two variants) that Shape* solves in a fraction of a
    second, so that tests can afford the solver."""
    rng = np.random.default_rng(5)
    base = rng.uniform(-1, 1, size=(num_points, 3)) * [2.0, 0.9, 0.7]
    shapes = np.stack([base * s + rng.normal(scale=0.1, size=base.shape) for s in (1.0, 1.1, 0.9)])
    return BasisModel('box', 'm', tuple(f'k{i}' for i in range(num_points)), shapes)


def write_small_model(directory) -> str:
    path = directory / 'box.yaml'
    save_model(small_model(), path)
    return str(path)


def regenerate_scenes(model, seed, rates, frames_per_rate, detections=1, **scene_options):
    """The scenes shape-bag synth draws: one Generator, rates in order, detections per frame."""
    rng = np.random.default_rng(seed)
    base = SceneConfig(**scene_options)
    return [[generate_scene(model, replace(base, outlier_rate=rate), rng) for _ in range(detections)]
            for rate in rates for _ in range(frames_per_rate)]


@pytest.fixture(scope='module')
def model_file(tmp_path_factory):
    return write_small_model(tmp_path_factory.mktemp('model'))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_synthesized_bag_has_standard_metadata_and_cdr(tmp_path, model_file, storage):
    path = tmp_path / 'bag'
    summary = bag_cli.synthesize(path, model_file=model_file, outlier_rates=RATES, frames_per_rate=FRAMES_PER_RATE,
                                 rate_hz=RATE_HZ, detections_per_frame=2, seed=3, storage=storage,
                                 start_stamp_ns=START_NS, camera='perspective', depth=20.0, noise_px=0.5)
    frames = len(RATES) * FRAMES_PER_RATE
    assert summary['frames'] == frames

    metadata = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert metadata['version'] == 9
    assert metadata['storage_identifier'] == storage
    assert metadata['message_count'] == 5 * frames
    files = metadata['relative_file_paths']
    assert len(files) == 1 and files[0].endswith(EXTENSIONS[storage]) and (path / files[0]).is_file()
    # The first message is the first camera_info, 20 ms before the first frame; the last frame
    # is (frames - 1) periods after the first.
    period_ns = int(1e9 / RATE_HZ)
    assert metadata['starting_time']['nanoseconds_since_epoch'] == START_NS - 20_000_000
    assert metadata['duration']['nanoseconds'] == (frames - 1) * period_ns + 20_000_000
    topics = {entry['topic_metadata']['name']: entry for entry in metadata['topics_with_message_count']}
    expected_types = {'/camera_info': 'sensor_msgs/msg/CameraInfo', '/keypoints': 'sensor_msgs/msg/PointCloud2',
                      '/ground_truth/poses': 'geometry_msgs/msg/PoseArray',
                      '/ground_truth/coefficients': 'std_msgs/msg/Float64MultiArray',
                      '/ground_truth/scenes': 'std_msgs/msg/String'}
    assert {name: entry['topic_metadata']['type'] for name, entry in topics.items()} == expected_types
    for name, entry in topics.items():
        assert entry['message_count'] == frames
        assert entry['topic_metadata']['serialization_format'] == 'cdr'
        assert entry['topic_metadata']['type_description_hash'] == typestore().hash_rihs01(expected_types[name])
    scene = json.loads(metadata['custom_data'][SCENE_METADATA_KEY])
    assert scene['seed'] == 3 and scene['outlier_rates'] == list(RATES) and scene['scene']['depth'] == 20.0

    # rosbags' own reader agrees with metadata.yaml.
    with Reader(path) as reader:
        assert reader.message_count == 5 * frames
        assert {c.topic: c.msgcount for c in reader.connections} == {name: frames for name in expected_types}

    # Every message is CDR that rosbags and rclpy both decode, and the two agree on the wire
    # format: rosbags' re-encoding of its decoded message decodes in rclpy to the same message.
    # (Not byte for byte: CDR alignment padding is left uninitialized by rclpy's encoder.)
    messages = list(read_messages(path))
    assert [m.timestamp_ns for m in messages] == sorted(m.timestamp_ns for m in messages)
    for message in messages:
        by_rosbags = deserialize(message)
        assert by_rosbags.__msgtype__ == message.msgtype
        cls = bag_cli.message_class(message.msgtype)
        decoded = deserialize_message(message.data, cls)
        assert deserialize_message(bytes(typestore().serialize_cdr(by_rosbags, message.msgtype)), cls) == decoded

    # The content is the scenes the generator draws from the seed.
    scenes = regenerate_scenes(small_model(), 3, RATES, FRAMES_PER_RATE, detections=2, camera='perspective',
                               depth=20.0, noise_px=0.5)
    by_topic = {}
    for message in messages:
        by_topic.setdefault(message.topic, []).append(message)
    for number, frame_scenes in enumerate(scenes):
        stamp = START_NS + number * period_ns
        keypoints_message = by_topic['/keypoints'][number]
        assert keypoints_message.timestamp_ns == stamp
        cloud = deserialize_message(keypoints_message.data, bag_cli.message_class(keypoints_message.msgtype))
        frame = frame_from_message('point_cloud2', cloud, ['box'], 'box')
        assert frame.stamp_ns == stamp and frame.frame_id == bag_cli.CAMERA_FRAME_ID
        assert len(frame.detections) == 2
        poses = deserialize(by_topic['/ground_truth/poses'][number])
        coefficients = deserialize(by_topic['/ground_truth/coefficients'][number])
        assert [d.size for d in coefficients.layout.dim] == [2, 3]
        rows = np.asarray(coefficients.data).reshape(2, 3)
        truth = json.loads(deserialize(by_topic['/ground_truth/scenes'][number]).data)
        assert truth['stamp_ns'] == stamp and truth['frame'] == number
        assert truth['outlier_rate'] == RATES[number // FRAMES_PER_RATE]
        assert truth['models'] == {'box': model_file}
        camera_info = deserialize_message(by_topic['/camera_info'][number].data,
                                          bag_cli.message_class('sensor_msgs/msg/CameraInfo'))
        assert by_topic['/camera_info'][number].timestamp_ns == stamp - 20_000_000
        assert intrinsics_from_camera_info(camera_info) == scenes[0][0].config.intrinsics
        for d, scene in enumerate(frame_scenes):
            detection = frame.detections[d]
            # float32 on the wire: within float32 rounding of the generator's pixels.
            np.testing.assert_allclose(detection.keypoints, scene.keypoints, rtol=1e-6, atol=1e-3)
            np.testing.assert_array_equal(detection.scores, scene.weights)
            pose = poses.poses[d]
            np.testing.assert_allclose([pose.position.x, pose.position.y, pose.position.z], scene.truth.position)
            rotation = Rotation.from_quat([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                                           pose.orientation.w]).as_matrix()
            np.testing.assert_allclose(rotation, scene.truth.rotation, atol=1e-12)
            np.testing.assert_allclose(rows[d], scene.truth.metric_coefficients)
            assert abs(rows[d].sum() - 1.0) < 1e-12
            entry = truth['detections'][d]
            assert entry['inliers'] == [bool(v) for v in scene.truth.inliers]
            np.testing.assert_allclose(entry['position'], scene.truth.position)
            np.testing.assert_allclose(entry['translation_px'], scene.truth.translation)


def test_float32_multi_array_bag_is_timed_by_bag_timestamps(tmp_path, model_file):
    path = tmp_path / 'bag'
    bag_cli.synthesize(path, model_file=model_file, input_type='float32_multi_array', outlier_rates=(0.0,),
                       frames_per_rate=3, rate_hz=10.0, seed=1, start_stamp_ns=START_NS, camera='weak')
    info = bag_info(path)
    assert info.topics['/keypoints'].msgtype == 'std_msgs/msg/Float32MultiArray'
    assert '/camera_info' not in info.topics          # weak perspective: no pinhole camera
    keypoints = list(read_messages(path, ['/keypoints']))
    truths = [json.loads(deserialize(m).data) for m in read_messages(path, ['/ground_truth/scenes'])]
    assert [m.timestamp_ns for m in keypoints] == [t['stamp_ns'] for t in truths] == \
        [START_NS + i * 100_000_000 for i in range(3)]
    array = deserialize(keypoints[0])
    assert [d.size for d in array.layout.dim] == [1, 12, 3]
    scene = regenerate_scenes(small_model(), 1, (0.0,), 3, camera='weak')[0][0]
    np.testing.assert_allclose(np.asarray(array.data).reshape(12, 3)[:, :2], scene.keypoints, rtol=1e-6)
    poses = deserialize(next(read_messages(path, ['/ground_truth/poses'])))
    # Weak perspective: the node's image-plane convention (t_u, t_v, 0) in pixels.
    position = poses.poses[0].position
    np.testing.assert_allclose([position.x, position.y, position.z], [*scene.truth.translation, 0.0])
    assert truths[0]['detections'][0]['position'] is None


def test_bag_writer_round_trip_and_errors(tmp_path):
    store = typestore()
    string_type = store.types['std_msgs/msg/String']
    path = tmp_path / 'bag'
    with BagWriter(path, storage='sqlite3') as writer:
        writer.add_topic('/b', 'std_msgs/msg/String')
        for stamp in (30, 10, 20):   # written out of order, read in timestamp order
            writer.write_message('/a', stamp, string_type(data=f'a{stamp}'))
        writer.write('/b', 15, serialize_message(bag_cli.message_class('std_msgs/msg/String')(data='b15')))
        writer.set_custom_data('note', {'k': 1})
        with pytest.raises(BagError, match='/c: not added'):
            writer.write('/c', 1, b'')
        with pytest.raises(BagError, match="/a: already added with type std_msgs/msg/String"):
            writer.add_topic('/a', 'std_msgs/msg/Int32')
        with pytest.raises(BagError, match="/d: unknown message type 'no_msgs/msg/Nothing'"):
            writer.add_topic('/d', 'no_msgs/msg/Nothing')
    got = [(m.topic, m.timestamp_ns, deserialize(m).data) for m in read_messages(path)]
    assert got == [('/a', 10, 'a10'), ('/b', 15, 'b15'), ('/a', 20, 'a20'), ('/a', 30, 'a30')]
    assert [m.timestamp_ns for m in read_messages(path, ['/a'], start_ns=15, stop_ns=30)] == [20]
    info = bag_info(path)
    assert info.custom_json('note') == {'k': 1} and info.storage == 'sqlite3' and info.message_count == 4
    assert (info.start_ns, info.end_ns) == (10, 31)   # rosbag2's end time is the last stamp + 1 ns

    with pytest.raises(BagError, match='already exists'):
        BagWriter(path)
    BagWriter(path, overwrite=True).close()            # a bag is replaced ...
    plain = tmp_path / 'not_a_bag'
    plain.mkdir()
    (plain / 'keep.txt').write_text('x')
    with pytest.raises(BagError, match='not a bag'):
        BagWriter(plain, overwrite=True)               # ... anything else is left alone
    assert (plain / 'keep.txt').is_file()
    with pytest.raises(BagError, match="unknown storage 'zip'"):
        BagWriter(tmp_path / 'other', storage='zip')
    with pytest.raises(BagError, match='no such bag'):
        bag_info(tmp_path / 'missing')
    with pytest.raises(BagError, match='not a rosbag2 bag'):
        list(read_messages(plain))


def test_shape_bag_command_line(tmp_path, model_file, capsys):
    path = tmp_path / 'bag'
    assert bag_cli.main(['synth', '-o', str(path), '--model', model_file, '--outlier-rates', '0,0.5',
                         '--frames-per-rate', '2', '--storage', 'sqlite3']) == 0
    assert 'wrote' in capsys.readouterr().out
    assert bag_cli.main(['info', str(path)]) == 0
    out = capsys.readouterr().out
    assert 'sqlite3' in out and '/keypoints' in out and 'sensor_msgs/msg/PointCloud2' in out
    for arguments, message in ((['--outlier-rates', '0,1.5'], '--outlier-rates: each rate must be in [0, 1)'),
                               (['--rate', '0'], '--rate: must be > 0'),
                               (['--model', str(tmp_path / 'none.yaml')], 'none.yaml'),
                               ([], 'already exists')):
        assert bag_cli.main(['synth', '-o', str(path), '--model', model_file] + arguments) == 2
        error = capsys.readouterr().err
        assert error.startswith('error: ') and message in error and error.count('\n') == 1
    assert bag_cli.main(['info', str(tmp_path / 'nothing')]) == 2
    assert 'no such bag' in capsys.readouterr().err
