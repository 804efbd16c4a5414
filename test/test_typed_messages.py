"""The typed output shape_estimator_msgs/ShapeEstimateArray (msg_adapters.typed).

- Without DDS: real pipeline results -> message -> CDR -> back, every value equal to the
  DetectionResult's (and to what the offline evaluation takes from it); no NaN anywhere; the
  rosbags definitions (from the .msg text) hash like rosidl's; a bag with the typed topic
  evaluates through shape-eval to the same report as one with the old topics.
- Over loopback DDS (marked ros): a subscriber in another process receives every field; the
  node publishes ~/estimates, a recording of it replays through shape-eval.

Run as a script (``python test/test_typed_messages.py TOPIC OUT.json``) it is that other
process: it waits for one ShapeEstimateArray on TOPIC and writes every field to OUT.json.
"""
import csv
import dataclasses
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rclpy.serialization import deserialize_message, serialize_message
from shape_estimator_msgs.msg import ShapeCertificate, ShapeEstimate, ShapeEstimateArray

from msg_adapters import estimates as estimate_messages
from msg_adapters import typed
from msg_adapters.keypoints import frame_from_message, message_type
from ros_testing import NodeProcess, TestPeer, node_environment, ros_environment, wait_until
from shape_estimator.bag import BagWriter, bag_info, deserialize, read_messages, typestore
from shape_estimator.cli import bag as bag_cli
from shape_estimator.cli import evaluate as evaluate_cli
from shape_estimator.detections import Detection, Frame
from shape_estimator.evaluation import estimated_frame
from shape_estimator.pipeline import EstimationPipeline, PipelineConfig
from shape_estimator.synth import SceneConfig, generate_scene
from test_bag import small_model, write_small_model
from test_evaluation import write_node_outputs

DOMAIN_RANGE = (100, 129)
NODE = '/shape_estimator'
TIMEOUT_S = 60.0


# ---------------------------------------------------------------------------- helpers
def plain(message):
    """Every field of an rclpy or rosbags message as JSON-able Python values (constants left out)."""
    if hasattr(message, 'get_fields_and_field_types'):
        return {name: plain(getattr(message, name)) for name in message.get_fields_and_field_types()}
    if dataclasses.is_dataclass(message):
        return {f.name: plain(getattr(message, f.name)) for f in dataclasses.fields(message)}
    if isinstance(message, (list, tuple)) or hasattr(message, 'tolist') or type(message).__name__ == 'array':
        values = message.tolist() if hasattr(message, 'tolist') else list(message)
        return [plain(v) for v in values] if isinstance(values, list) else values
    if isinstance(message, (bool, np.bool_)):
        return bool(message)
    if isinstance(message, (int, np.integer)):
        return int(message)
    if isinstance(message, (float, np.floating)):
        return float(message)
    return message


def floats_of(value):
    if isinstance(value, dict):
        for item in value.values():
            yield from floats_of(item)
    elif isinstance(value, list):
        for item in value:
            yield from floats_of(item)
    elif isinstance(value, float):
        yield value


def scenes_and_pipelines():
    """Real pipeline frames: Shape# with intrinsics (metric, inliers, certificate), a
    non-certifying solver without intrinsics in the weak-perspective convention, and a
    rejected detection beside a good one."""
    model = small_model()
    rng = np.random.default_rng(3)
    perspective = SceneConfig(camera='perspective', outlier_rate=0.2, depth=15.0, noise_px=0.5)
    weak = SceneConfig(camera='weak', noise_px=0.5)
    sharp = EstimationPipeline({'box': model}, PipelineConfig(solver='shape_sharp', noise_bound=5.0,
                                                              intrinsics=perspective.intrinsics))
    altern = EstimationPipeline({'box': model}, PipelineConfig(solver='altern', coefficient_output='weak_perspective'))
    frames = []
    for config, pipeline in ((perspective, sharp), (weak, altern)):
        scene = generate_scene(model, config, rng)
        detections = [Detection.create('box', scene.keypoints, scene.weights, 0),
                      Detection.create('box', scene.keypoints[:5], scene.weights[:5], 1)]   # rejected: 5 of 12
        frames.append((pipeline, pipeline.process(Frame(1_700_000_000_123_456_789, 'camera_optical_frame',
                                                        detections))))
    return frames


@pytest.fixture(scope='module')
def frames():
    return scenes_and_pipelines()


def through_cdr(message):
    return deserialize_message(serialize_message(message), type(message))


# ---------------------------------------------------------------------------- without DDS
def test_round_trip_keeps_every_value_of_the_pipeline_results(frames):
    for pipeline, frame in frames:
        convention = pipeline.config.coefficient_output
        message = through_cdr(typed.estimates_message(frame, stamp_ns=0, coefficient_output=convention))
        assert typed.stamp_ns_of(message.header) == frame.stamp_ns
        assert message.header.frame_id == frame.frame_id
        assert message.process_time == pytest.approx(frame.process_ms / 1e3, rel=1e-12)
        assert len(message.estimates) == len(frame.results)
        for entry, result in zip(message.estimates, frame.results):
            assert (entry.index, entry.category, entry.solver, entry.track_id) == (result.index, result.category,
                                                                                   result.solver, '')
            assert entry.solve_time == pytest.approx(result.solve_ms / 1e3, rel=1e-12)
            assert entry.coefficient_convention == convention
            if not result.ok:
                assert entry.level == ShapeEstimate.ERROR and entry.message == result.error
                assert entry.certificate.reason == result.error and not entry.certificate.certified
                assert (entry.pose.orientation.w, entry.scale, len(entry.coefficients)) == (1.0, 0.0, 0)
                assert (entry.certificate.lower_bound, entry.certificate.relative_gap) == (-math.inf, math.inf)
                continue
            estimate, certificate = result.estimate, result.estimate.certificate
            expected_level = ShapeEstimate.OK if result.trusted else ShapeEstimate.WARN
            assert entry.level == expected_level
            assert entry.message == estimate_messages.status_message(result)
            position, orientation = entry.pose.position, entry.pose.orientation
            np.testing.assert_array_equal([position.x, position.y, position.z], result.position)
            np.testing.assert_array_equal([orientation.x, orientation.y, orientation.z, orientation.w],
                                          result.quaternion)
            np.testing.assert_array_equal(np.asarray(entry.coefficients), result.coefficients)
            np.testing.assert_array_equal([[p.x, p.y, p.z] for p in entry.keypoints], result.keypoints_camera)
            assert (entry.scale, entry.metric, entry.units) == (result.scale, result.metric, result.units)
            assert (entry.visible_keypoints, entry.inlier_keypoints, entry.iterations) == (
                result.visible, result.inliers, estimate.iterations)
            if estimate.inliers is None:
                assert len(entry.inliers) == 0
            else:
                assert list(entry.inliers) == [bool(v) for v in estimate.inliers]
            if result.perspective is None:
                assert (entry.perspective_refined, entry.reprojection_rms) == (False, 0.0)
            else:
                assert entry.perspective_refined == result.perspective.refined
                assert entry.reprojection_rms == result.perspective.reprojection_rms_px
            got = entry.certificate
            assert got.certified == result.certified
            assert (got.objective, got.lower_bound, got.relative_gap, got.gap_tolerance, got.reason) == (
                estimate.objective, certificate.lower_bound, certificate.relative_gap, certificate.gap_tolerance,
                certificate.reason)
    # The cases the test means to cover are there.
    sharp, altern = (frame.results[0] for _, frame in frames)
    assert sharp.metric and sharp.estimate.inliers is not None and sharp.perspective is not None
    assert not altern.metric and not altern.certified and altern.estimate.inliers is None
    assert altern.estimate.certificate.lower_bound == -math.inf
    assert all(not frame.results[1].ok for _, frame in frames)


def test_track_id_fused_shape_and_fused_pose_travel_with_the_estimate(frames):
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from shape_estimator.pipeline import fused_pose_fields
    turn = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    for pipeline, frame in frames:
        model = pipeline.models[frame.results[0].category]
        results = [replace(r, track_id=f'car-{i}', fused_coefficients=(None if not r.ok else r.coefficients * 0 + 0.5),
                           **({} if not r.ok else fused_pose_fields(r, (turn @ r.rotation, r.position + 0.25), model)))
                   for i, r in enumerate(frame.results)]
        data = serialize_message(typed.estimates_message(replace(frame, results=results), stamp_ns=0,
                                                         coefficient_output=pipeline.config.coefficient_output))
        message = deserialize_message(data, ShapeEstimateArray)
        for i, (entry, result) in enumerate(zip(message.estimates, results)):
            assert entry.track_id == f'car-{i}'
            assert list(entry.fused_coefficients) == ([] if not result.ok else [0.5] * len(result.coefficients))
            # The pose at the fused shape: metric estimates only (an image-plane pose has none).
            assert entry.fused_pose_valid == (result.ok and result.metric)
        # Read back, by rclpy and by rosbags (the bag tools' reader) from the same CDR.
        for read in (message, typestore().deserialize_cdr(data, typed.FRAME_MSGTYPE)):
            for got, result in zip(typed.estimated_frame_from_message(read).detections, results):
                if result.ok and result.metric:
                    np.testing.assert_allclose(got.fused_rotation, turn @ result.rotation, atol=1e-12)
                    np.testing.assert_allclose(got.fused_position, result.position + 0.25, atol=1e-12)
                else:
                    assert got.fused_rotation is None and got.fused_position is None
    assert any(r.metric for _, frame in frames for r in frame.results if r.ok)


def test_track_certified_stamp_is_the_newest_certified_frame_of_the_track(frames):
    from dataclasses import replace
    pipeline, frame = frames[0]
    ok = frame.results[0]
    def certified(value: bool, **changes):
        return replace(ok, estimate=replace(ok.estimate, certificate=replace(ok.estimate.certificate,
                                                                             certified=value)), **changes)
    results = [certified(False, track_id='7'), certified(False, index=1, track_id='8'),
               certified(False, index=2, track_id=''), certified(True, index=3, track_id='9')]
    assert [r.certified for r in results] == [False, False, False, True]
    message = through_cdr(typed.estimates_message(replace(frame, stamp_ns=5_250_000_000, results=results), stamp_ns=0,
                                                  coefficient_output=pipeline.config.coefficient_output,
                                                  track_certified_ns={'7': 4_100_000_007, '': 3_000_000_000}))
    stamps = [(e.track_certified_stamp.sec, e.track_certified_stamp.nanosec) for e in message.estimates]
    assert stamps[0] == (4, 100_000_007)            # the track's newest certified frame
    assert stamps[1] == (0, 0) and stamps[2] == (0, 0)   # a track with none yet; no track
    assert stamps[3] == (5, 250_000_000)            # certified itself: its own stamp


def test_back_to_the_estimates_the_evaluation_takes_from_a_result(frames):
    """message -> EstimatedFrame equals evaluation.estimated_frame(result), from the rclpy
    message and from rosbags' reading of the same CDR."""
    for pipeline, frame in frames:
        data = serialize_message(typed.estimates_message(frame, 0, pipeline.config.coefficient_output))
        expected = estimated_frame(frame)
        for message in (deserialize_message(data, ShapeEstimateArray),
                        typestore().deserialize_cdr(data, typed.FRAME_MSGTYPE)):
            got = typed.estimated_frame_from_message(message, latency_ms=7.0)
            assert got.stamp_ns == expected.stamp_ns and got.latency_ms == 7.0
            assert len(got.detections) == len(expected.detections)
            for a, b in zip(got.detections, expected.detections):
                assert (a.index, a.failed, a.certified, a.metric, a.inlier_count) == (
                    b.index, b.failed, b.certified, b.metric, b.inlier_count)
                # An empty reason reads as the certificates topic's status message does.
                assert a.message == (b.message or ('certified' if b.certified else 'not certified'))
                assert a.solve_ms == pytest.approx(b.solve_ms, rel=1e-12)
                for name in ('rotation', 'position', 'coefficients', 'inliers'):
                    x, y = getattr(a, name), getattr(b, name)
                    assert (x is None) == (y is None), name
                    if x is not None:
                        np.testing.assert_allclose(x, y, rtol=0, atol=1e-14, err_msg=name)
                assert (math.isnan(a.relative_gap) and math.isnan(b.relative_gap)) or a.relative_gap == b.relative_gap


def test_no_nan_anywhere_and_poses_finite_even_with_a_rejected_detection(frames):
    for pipeline, frame in frames:
        message = through_cdr(typed.estimates_message(frame, 0, pipeline.config.coefficient_output))
        values = plain(message)
        assert not any(math.isnan(v) for v in floats_of(values))
        for entry in values['estimates']:
            # Only the certificate's "no bound" values and an RMS behind the camera may be infinite.
            finite = dict(entry, certificate={k: v for k, v in entry['certificate'].items()
                                              if k not in ('lower_bound', 'relative_gap')})
            assert all(math.isfinite(v) for v in floats_of(finite))


def test_a_non_finite_estimate_becomes_an_error_entry(frames):
    _, frame = frames[0]
    broken = dataclasses.replace(frame.results[0], position=np.array([np.nan, 0.0, 1.0]))
    entry = typed.estimate_entry(broken)
    assert entry.level == ShapeEstimate.ERROR and 'non-finite position' in entry.message
    assert not any(math.isnan(v) for v in floats_of(plain(entry)))


def test_rosbags_definitions_are_the_built_ones():
    """The .msg text rosbags registers hashes (RIHS01) exactly like the rosidl build of the
    installed package, so bags written with rosbags carry the type hash ROS 2 tools expect."""
    definitions = typed.message_definitions()
    assert set(definitions) == {f'shape_estimator_msgs/msg/{n}' for n in typed.MESSAGE_NAMES}
    store = typestore()
    share = Path(sys.prefix) / 'share' / 'shape_estimator_msgs' / 'msg'
    for name in typed.MESSAGE_NAMES:
        built = json.loads((share / f'{name}.json').read_text())
        hashes = {h['type_name']: h['hash_string'] for h in built['type_hashes']}
        msgtype = f'shape_estimator_msgs/msg/{name}'
        assert store.hash_rihs01(msgtype) == hashes[msgtype]
    # The constants a consumer compares with are the diagnostic levels.
    from diagnostic_msgs.msg import DiagnosticStatus
    assert [ShapeEstimate.OK, ShapeEstimate.WARN, ShapeEstimate.ERROR] == [
        ord(DiagnosticStatus.OK), ord(DiagnosticStatus.WARN), ord(DiagnosticStatus.ERROR)]
    assert (typed.OK, typed.WARN, typed.ERROR) == (ShapeEstimate.OK, ShapeEstimate.WARN, ShapeEstimate.ERROR)
    assert ShapeEstimate.COEFFICIENTS_NORMALIZED == 'normalized' and ShapeEstimate.UNITS_METRES == 'm'


def write_typed_outputs(path, outputs):
    """A bag of the node's typed output as the node publishes it, for each (FrameResult, output
    stamp, receive time) at the time test_evaluation.write_node_outputs gives the certificates
    (t + 1 ms), and the same /diagnostics health report."""
    with BagWriter(path) as writer:
        writer.add_topic(f'{NODE}/estimates', typed.FRAME_MSGTYPE)
        for result, stamp_ns, received_ns in outputs:
            writer.write(f'{NODE}/estimates', received_ns + 1_000_000,
                         serialize_message(typed.estimates_message(result, stamp_ns)))
        health = estimate_messages.health_message(f'{NODE}: health', estimate_messages.WARN, '',
                                                  {'frames_dropped': 1, 'solver': 'altern'},
                                                  outputs[-1][2] + 500_000_000)
        writer.add_topic('/diagnostics', bag_cli.type_name(health))
        writer.write('/diagnostics', outputs[-1][2] + 500_000_000, serialize_message(health))


def report_of(directory):
    with open(directory / 'detections.csv') as stream:
        rows = list(csv.DictReader(stream))
    return json.loads((directory / 'report.json').read_text()), rows


def test_a_bag_with_the_typed_topic_evaluates_like_the_old_topics(tmp_path):
    model_file = write_small_model(tmp_path)
    synthesized = tmp_path / 'input'
    bag_cli.synthesize(synthesized, model_file=model_file, outlier_rates=(0.0, 0.3), frames_per_rate=3,
                       rate_hz=10.0, seed=5, camera='perspective', depth=15.0, noise_px=0.5)
    intrinsics = SceneConfig(camera='perspective').intrinsics
    pipeline = EstimationPipeline({'box': small_model()}, PipelineConfig(solver='shape_sharp', noise_bound=5.0,
                                                                         intrinsics=intrinsics))
    outputs = []
    for number, message in enumerate(read_messages(synthesized, ['/keypoints'])):
        if number == 2:
            continue                                   # a frame the node never answered
        frame = frame_from_message('point_cloud2', deserialize_message(message.data, message_type('point_cloud2')),
                                   ['box'], 'box')
        if number == 4:                                # a detection the node rejected
            bad = Detection.create('box', frame.detections[0].keypoints[:4], frame.detections[0].scores[:4], 0)
            frame = Frame(frame.stamp_ns, frame.frame_id, [bad])
        outputs.append((pipeline.process(frame), frame.stamp_ns, message.timestamp_ns + 5_000_000))
    old, new, old_partial = tmp_path / 'old', tmp_path / 'typed', tmp_path / 'old_partial'
    write_node_outputs(old, outputs)
    write_typed_outputs(new, outputs)
    write_node_outputs(old_partial, outputs[:-1])
    assert f'{NODE}/estimates' in bag_info(new).topics and f'{NODE}/certificates' not in bag_info(new).topics
    reports = {}
    # 'both': old topics that lack the last frame beside the complete typed topic: the typed one is read.
    for name, bags in (('old', [old]), ('typed', [new]), ('both', [old_partial, new])):
        report = tmp_path / f'{name}_report'
        assert evaluate_cli.main([str(synthesized)] + [str(b) for b in bags]
                                 + ['--report-dir', str(report), '--quiet', '--no-plots']) == 0
        summary, rows = report_of(report)
        summary['info'].pop('bag')
        reports[name] = summary, rows
    assert reports['typed'] == reports['old']
    assert reports['both'] == reports['old']
    new_rows = reports['typed'][1]
    statuses = [r['status'] for r in new_rows]
    assert statuses[2] == 'missing' and statuses[4] == 'failed'
    assert sum(s in ('certified', 'uncertified') for s in statuses) == 4
    assert all(r['inlier_precision'] != '' for r, s in zip(new_rows, statuses) if s in ('certified', 'uncertified'))


# ---------------------------------------------------------------------------- over DDS
@pytest.fixture(scope='module')
def peer():
    ros_environment(DOMAIN_RANGE)
    participant = TestPeer('test_typed_messages_peer')
    yield participant
    participant.close()


@pytest.mark.ros
def test_a_subscriber_in_another_process_receives_every_field(peer, frames, tmp_path):
    pipeline, frame = frames[0]
    sent = typed.estimates_message(frame, 0, pipeline.config.coefficient_output)
    topic = '/test_typed_messages/estimates'
    out = tmp_path / 'received.json'
    child = subprocess.Popen([sys.executable, __file__, topic, str(out)], env=node_environment(),
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        publisher = peer.publisher(ShapeEstimateArray, topic)
        peer.wait_for_subscribers(publisher, timeout_s=TIMEOUT_S)
        deadline = time.monotonic() + TIMEOUT_S
        while not out.exists() and child.poll() is None and time.monotonic() < deadline:
            publisher.publish(sent)                    # until the subscriber has one (it may match late)
            time.sleep(0.2)
        code = child.wait(TIMEOUT_S)
    finally:
        if child.poll() is None:
            child.kill()
        log = child.stdout.read().decode(errors='replace')
        child.stdout.close()
    assert code == 0, log
    received = json.loads(out.read_text())
    assert received == json.loads(json.dumps(plain(sent)))
    # Every field of every nested message is there (a field the child did not see would be missing).
    assert set(received['estimates'][0]) == set(ShapeEstimate.get_fields_and_field_types())
    assert set(received['estimates'][0]['certificate']) == set(ShapeCertificate.get_fields_and_field_types())
    assert received['estimates'][1]['level'] == ShapeEstimate.ERROR


@pytest.mark.ros
def test_the_node_publishes_estimates_and_a_recording_replays_through_shape_eval(peer, tmp_path):
    model_file = write_small_model(tmp_path)
    synthesized = tmp_path / 'input'
    frames_count = 6
    bag_cli.synthesize(synthesized, model_file=model_file, outlier_rates=(0.0,), frames_per_rate=frames_count,
                       rate_hz=5.0, seed=8, camera='weak', noise_px=0.5)
    node_name = 'typed_estimator'
    node = NodeProcess({'input_type': 'point_cloud2', 'input_qos': 'reliable', 'categories': ['box'],
                        'model_files': [model_file], 'default_category': 'box', 'solver': 'altern',
                        'queue_depth': 100, 'publish_markers': False},
                       remaps=[('__node', node_name)]).start()
    recorded = tmp_path / 'recorded'
    node_ns = f'/{node_name}'
    try:
        outputs = {f'{node_ns}/estimates': typed.FRAME_MSGTYPE,
                   f'{node_ns}/poses': 'geometry_msgs/msg/PoseArray',
                   f'{node_ns}/coefficients': 'std_msgs/msg/Float64MultiArray',
                   f'{node_ns}/certificates': 'diagnostic_msgs/msg/DiagnosticArray'}
        inputs = {topic: info.msgtype for topic, info in bag_info(synthesized).topics.items()}
        with BagWriter(recorded) as writer:
            recorder = bag_cli.Recorder(peer.node, writer, types={**inputs, **outputs}, log=False)
            player = bag_cli.Player(peer.node, synthesized)
            needed = {topic: 1 for topic in inputs}
            needed['/keypoints'] = 2
            assert player.wait_for_subscribers(needed, timeout_s=TIMEOUT_S), node.log()
            assert wait_until(lambda: all(recorder.subscriptions[t].get_publisher_count() >= 1 for t in outputs),
                              TIMEOUT_S), node.log()
            time.sleep(0.5)
            player.play()
            assert wait_until(lambda: min(recorder.counts[t] for t in outputs) >= frames_count, TIMEOUT_S), \
                (recorder.counts, node.log())
            counts = recorder.close()
    finally:
        node.close()
    assert counts[f'{node_ns}/estimates'] == frames_count
    typed_messages = [deserialize(m) for m in read_messages(recorded, [f'{node_ns}/estimates'])]
    certificates = [deserialize(m) for m in read_messages(recorded, [f'{node_ns}/certificates'])]
    for estimates, diagnostics in zip(typed_messages, certificates):
        assert typed.stamp_ns_of(estimates.header) == typed.stamp_ns_of(diagnostics.header)
        assert [e.level for e in estimates.estimates] == [ord(s.level) if isinstance(s.level, bytes) else s.level
                                                          for s in diagnostics.status]
    report = tmp_path / 'report'
    assert evaluate_cli.main([str(recorded), '--node', node_ns, '--report-dir', str(report), '--quiet',
                              '--no-plots']) == 0
    summary, rows = report_of(report)
    assert summary['frames']['estimated'] == frames_count and summary['frames']['missing'] == 0
    assert [r['status'] for r in rows] == ['uncertified'] * frames_count
    assert all(float(r['rotation_error_deg']) < 5.0 for r in rows)


# ---------------------------------------------------------------------------- the other process
def _listen(topic: str, out: str) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from shape_estimator_msgs.msg import ShapeEstimateArray as Frame_
    rclpy.init()
    node = rclpy.create_node('typed_listener')
    received = []
    node.create_subscription(Frame_, topic, received.append, 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + TIMEOUT_S
    try:
        while not received and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if not received:
        print(f'nothing on {topic} within {TIMEOUT_S} s', flush=True)
        return 1
    Path(out + '.part').write_text(json.dumps(plain(received[0])))
    Path(out + '.part').rename(out)
    return 0


if __name__ == '__main__':
    sys.exit(_listen(sys.argv[1], sys.argv[2]))
