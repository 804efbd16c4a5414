"""shape-eval: metrics against independent computations, offline evaluation of a synthesized
bag against solving the same scenes directly, and evaluation of recorded node outputs with
gaps (missing frames, failed detections), all without DDS."""
import csv
import json
from dataclasses import replace

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from msg_adapters import estimates as estimate_messages
from msg_adapters import keypoints as keypoint_messages
from shape_estimator.bag import BagWriter, deserialize, read_messages
from shape_estimator.cli import bag as bag_cli
from shape_estimator.cli import evaluate as evaluate_cli
from shape_estimator.detections import Detection, Frame
from shape_estimator.evaluation import (EstimatedDetection, EstimatedFrame, TruthDetection, TruthFrame, evaluate,
                                        inlier_precision_recall, match_frames, shape_error, write_report)
from shape_estimator.pipeline import DetectionResult, EstimationPipeline, FrameResult, PipelineConfig
from shape_estimator.rotations import exp_so3
from shape_estimator.perspective import CameraShapeSharp
from test_bag import regenerate_scenes, small_model, write_small_model

RATES = (0.0, 0.25)
FRAMES_PER_RATE = 2
SEED = 11
NOISE_BOUND = 3.0
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
NODE = '/shape_estimator'


def angle_deg(ra, rb):
    """Independent geodesic distance: the rotation angle of Ra^T Rb from its axis-angle vector."""
    from scipy.spatial.transform import Rotation
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(np.asarray(ra).T @ rb).as_rotvec())))


def rows_of(report_dir):
    with open(report_dir / 'detections.csv') as stream:
        return list(csv.DictReader(stream))


def number(text):
    return float(text) if text != '' else float('nan')


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    directory = tmp_path_factory.mktemp('evaluation')
    return directory, write_small_model(directory)


@pytest.fixture(scope='module')
def weak_bag(workspace):
    directory, model_file = workspace
    path = directory / 'weak'
    bag_cli.synthesize(path, model_file=model_file, outlier_rates=RATES, frames_per_rate=FRAMES_PER_RATE,
                       rate_hz=10.0, seed=SEED, camera='weak', noise_px=0.5)
    return path


# ---------------------------------------------------------------------------- metrics
def test_metrics_against_hand_computed_values():
    shapes = np.zeros((2, 4, 3))
    shapes[0, :, 0] = [0.0, 1.0, 2.0, 3.0]
    shapes[1] = shapes[0]
    shapes[1, :, 2] = 1.0                      # the second shape is the first lifted by 1
    # c = (3, 1) -> convex weights (0.75, 0.25): every point lifted by 0.25; truth (1, 0): not
    # lifted. Scale does not matter (coefficients absorb it under weak perspective).
    assert shape_error([3.0, 1.0], [2.0, 0.0], shapes) == pytest.approx(0.25)
    assert inlier_precision_recall([1, 1, 0, 0], [1, 0, 1, 0]) == (0.5, 0.5)
    precision, recall = inlier_precision_recall([0, 0], [1, 0])
    assert np.isnan(precision) and recall == 0.0

    rotation = exp_so3([0.0, 0.0, np.radians(30.0)])
    truth = TruthFrame(100, 0, 0.5, (TruthDetection(0, 'box', np.eye(3), np.array([1.0, 0.0]),
                                                    position=np.array([0.0, 0.0, 10.0]),
                                                    inliers=np.array([True, True, False, False]),
                                                    observed=np.array([True, True, True, False])),))
    estimate = EstimatedFrame(100, (EstimatedDetection(0, failed=False, certified=True, rotation=rotation,
                                                       position=np.array([0.3, 0.4, 10.0]), metric=True,
                                                       coefficients=np.array([3.0, 1.0]),
                                                       inliers=np.array([True, False, True, True])),), 7.0)
    evaluation = evaluate([truth], [estimate], {'box': shapes})
    record = evaluation.records[0]
    assert record.status == 'certified'
    assert record.rotation_error_deg == pytest.approx(30.0)
    assert record.translation_error_m == pytest.approx(0.5)
    assert record.shape_error == pytest.approx(0.25)
    assert record.coefficient_error == pytest.approx(np.hypot(0.25, 0.25))
    # keypoint 3 is missing: not counted as an estimated inlier; estimated {0, 2}, true {0, 1}
    assert (record.inlier_precision, record.inlier_recall, record.inliers_estimated) == (0.5, 0.5, 2.0)
    assert evaluation.summary()['overall']['latency_ms']['p50'] == 7.0


def test_matching_exact_nearest_and_duplicates():
    truths = [TruthFrame(stamp, i, 0.0) for i, stamp in enumerate((1000, 2000, 3000, 4000))]
    estimates = [EstimatedFrame(s) for s in (2000, 2000, 3004, 9000)]
    pairs, unmatched = match_frames(truths, estimates)
    assert [None if e is None else e.stamp_ns for _, e in pairs] == [None, 2000, None, None]
    assert sorted(e.stamp_ns for e in unmatched) == [2000, 3004, 9000]   # the duplicate is not used twice
    pairs, unmatched = match_frames(truths, estimates, tolerance_ns=10)
    assert [None if e is None else e.stamp_ns for _, e in pairs] == [None, 2000, 3004, None]
    assert sorted(e.stamp_ns for e in unmatched) == [2000, 9000]


# ---------------------------------------------------------------------------- offline
def test_offline_evaluation_agrees_with_solving_the_scenes_directly(workspace, weak_bag):
    directory, model_file = workspace
    report = directory / 'offline_report'
    assert evaluate_cli.main([str(weak_bag), '--offline', '--solver', 'shape_sharp', '--noise-bound',
                              str(NOISE_BOUND), '--report-dir', str(report), '--quiet']) == 0
    rows = rows_of(report)
    scenes = regenerate_scenes(small_model(), SEED, RATES, FRAMES_PER_RATE, camera='weak', noise_px=0.5)
    assert len(rows) == len(scenes)
    shapes = small_model().shapes
    # The pipeline's shape_sharp: Shape# through the camera (here weak perspective).
    solver = CameraShapeSharp(shapes, NOISE_BOUND)
    for row, (scene,) in zip(rows, scenes):
        # The bag carries float32 pixels; the direct solve sees the same values.
        keypoints = scene.keypoints.astype(np.float32).astype(float)
        found = solver.solve(keypoints, scene.weights)
        estimate = found.weak                  # its inliers and certificate; the pose is found's
        truth = scene.truth
        coefficients = found.coefficients
        expected = {
            'rotation_error_deg': angle_deg(found.rotation, truth.rotation),
            'translation_error_px': np.linalg.norm(found.translation - truth.translation),
            'shape_error': np.mean(np.linalg.norm(np.tensordot(coefficients, shapes, axes=1) - truth.shape, axis=1)),
            'coefficient_error': np.linalg.norm(coefficients - truth.metric_coefficients),
        }
        kept = np.asarray(estimate.inliers) & (scene.weights > 0)
        expected['inlier_precision'] = np.count_nonzero(kept & truth.inliers) / np.count_nonzero(kept)
        expected['inlier_recall'] = np.count_nonzero(kept & truth.inliers) / np.count_nonzero(truth.inliers)
        for name, value in expected.items():
            assert number(row[name]) == pytest.approx(value, rel=1e-6, abs=1e-6), name
        assert row['status'] == ('certified' if estimate.certificate.certified else 'uncertified')
        assert float(row['outlier_rate']) == scene.config.outlier_rate
        assert np.isnan(number(row['translation_error_m']))       # weak perspective: no metric position
    # Clean and 25 % outliers at 0.5 px: Shape# finds the pose (the check that the numbers mean something).
    assert all(number(r['rotation_error_deg']) < 2.0 for r in rows)

    summary = json.loads((report / 'report.json').read_text())
    assert summary['frames'] == {'expected': 4, 'estimated': 4, 'missing': 0, 'missing_frame_numbers': [],
                                 'dropped_by_node': 0, 'inputs_seen': 4, 'unmatched_estimates': 0}
    errors = [number(r['rotation_error_deg']) for r in rows]
    assert summary['overall']['rotation_error_deg']['median'] == pytest.approx(np.median(errors))
    assert summary['overall']['certified_rate'] == pytest.approx(np.mean([r['status'] == 'certified' for r in rows]))
    assert set(summary['by_outlier_rate']) == {'0', '0.25'}
    assert summary['info']['solver'] == 'shape_sharp' and summary['info']['metric'] is False
    for name in ('errors_by_outlier_rate.png', 'latency_histogram.png', 'certified_rate.png'):
        content = (report / name).read_bytes()
        assert content.startswith(PNG_SIGNATURE) and len(content) > 5000
    markdown = (report / 'report.md').read_text()
    assert '**Accuracy**' in markdown and '**Certified**' in markdown and '**Speed**' in markdown


# ---------------------------------------------------------------------------- recorded outputs
def write_node_outputs(path, frames):
    """A bag of node outputs as the node publishes them (msg_adapters.estimates): for each
    (FrameResult, output stamp, receive time) poses and coefficients at t, certificates at t + 1 ms."""
    with BagWriter(path) as writer:
        for result, stamp_ns, received_ns in frames:
            messages = [
                (f'{NODE}/poses', received_ns, estimate_messages.poses_message(result, stamp_ns)),
                (f'{NODE}/coefficients', received_ns, estimate_messages.coefficients_message(result, 3)),
                (f'{NODE}/certificates', received_ns + 1_000_000,
                 estimate_messages.certificates_message(result, stamp_ns, NODE)),
            ]
            for topic, timestamp, message in messages:
                writer.add_topic(topic, bag_cli.type_name(message))
                writer.write(topic, timestamp, serialize_message(message))
        health = estimate_messages.health_message(f'{NODE}: health', estimate_messages.WARN, '',
                                                  {'frames_dropped': 1, 'solver': 'altern'},
                                                  frames[-1][2] + 500_000_000)
        writer.add_topic('/diagnostics', bag_cli.type_name(health))
        writer.write('/diagnostics', frames[-1][2] + 500_000_000, serialize_message(health))


def test_missing_and_failed_estimates_are_reported_not_fatal(workspace, weak_bag):
    directory, model_file = workspace
    model = small_model()
    pipeline = EstimationPipeline({'box': model}, PipelineConfig(solver='altern'))
    scenes = regenerate_scenes(model, SEED, RATES, FRAMES_PER_RATE, camera='weak', noise_px=0.5)
    truths = [json.loads(deserialize(m).data) for m in read_messages(weak_bag, ['/ground_truth/scenes'])]
    outputs, direct = [], {}
    for number_, ((scene,), truth) in enumerate(zip(scenes, truths)):
        stamp = truth['stamp_ns']
        if number_ == 1:
            continue                                   # the node never answered frame 1
        if number_ == 3:                               # and rejected the detection of frame 3
            result = FrameResult(stamp, 'camera', [DetectionResult(index=0, category='box', solver='altern',
                                                                   error='keypoints: too few')])
        else:
            detection = Detection.create('box', scene.keypoints.astype(np.float32).astype(float), scene.weights, 0)
            result = pipeline.process(Frame(stamp, 'camera', [detection]))
            direct[number_] = angle_deg(result.results[0].rotation, scene.truth.rotation)
        outputs.append((result, stamp, stamp + 5_000_000))
    outputs_bag = directory / 'outputs'
    write_node_outputs(outputs_bag, outputs)

    report = directory / 'gaps_report'
    assert evaluate_cli.main([str(weak_bag), str(outputs_bag), '--report-dir', str(report), '--quiet']) == 0
    summary = json.loads((report / 'report.json').read_text())
    frames = summary['frames']
    assert (frames['expected'], frames['estimated'], frames['missing']) == (4, 3, 1)
    assert frames['missing_frame_numbers'] == [1] and frames['dropped_by_node'] == 1
    rows = rows_of(report)
    assert [r['status'] for r in rows][1] == 'missing' and rows[3]['status'] == 'failed'
    assert rows[3]['message'] == 'keypoints: too few'
    for number_, error in direct.items():
        assert number(rows[number_]['rotation_error_deg']) == pytest.approx(error, abs=1e-9)
        # latency: certificates received 6 ms after the input (bag timestamps)
        assert number(rows[number_]['latency_ms']) == pytest.approx(6.0)
    overall = summary['overall']
    assert (overall['missing_detections'], overall['failed_detections'], overall['estimated_detections']) == (1, 1, 2)
    assert summary['info']['mode'] == 'live' and summary['info']['solver'] == 'altern'


def test_headerless_outputs_match_within_the_tolerance(workspace):
    directory, model_file = workspace
    bag = directory / 'float32'
    bag_cli.synthesize(bag, model_file=model_file, input_type='float32_multi_array', outlier_rates=(0.0,),
                       frames_per_rate=3, rate_hz=10.0, seed=2, camera='weak')
    model = small_model()
    pipeline = EstimationPipeline({'box': model}, PipelineConfig(solver='altern'))
    scenes = regenerate_scenes(model, 2, (0.0,), 3, camera='weak')
    outputs = []
    for message, (scene,) in zip(read_messages(bag, ['/keypoints']), scenes):
        # The node stamps header-less outputs with its clock at reception: 3 ms after the bag time.
        stamp = message.timestamp_ns + 3_000_000
        result = pipeline.process(Frame(None, '', [Detection.create('box', scene.keypoints, scene.weights, 0)]))
        outputs.append((result, stamp, stamp + 4_000_000))
    outputs_bag = directory / 'float32_outputs'
    write_node_outputs(outputs_bag, outputs)
    report = directory / 'float32_report'
    assert evaluate_cli.main([str(bag), str(outputs_bag), '--report-dir', str(report), '--quiet', '--no-plots']) == 0
    rows = rows_of(report)
    assert [r['status'] for r in rows] == ['uncertified'] * 3
    # latency of a header-less frame: from the node's reception stamp to the certificates (5 ms)
    assert [number(r['latency_ms']) for r in rows] == pytest.approx([5.0] * 3)
    assert not (report / 'certified_rate.png').exists()
    # A tolerance below the 3 ms offset matches nothing: every frame is missing, nothing fails.
    assert evaluate_cli.main([str(bag), str(outputs_bag), '--report-dir', str(report), '--quiet', '--no-plots',
                              '--tolerance-ms', '1']) == 0
    assert [r['status'] for r in rows_of(report)] == ['missing'] * 3


def test_bad_inputs_are_one_line_errors(workspace, weak_bag, capsys):
    directory, _ = workspace
    assert evaluate_cli.main([str(weak_bag), '--report-dir', str(directory / 'r')]) == 2
    assert f'{NODE}/certificates: not in the bag(s)' in capsys.readouterr().err
    empty = directory / 'no_truth'
    with BagWriter(empty) as writer:
        writer.add_topic('/x', 'std_msgs/msg/String')
    assert evaluate_cli.main([str(empty), '--offline']) == 2
    error = capsys.readouterr().err
    assert '/ground_truth/scenes: no ground truth' in error and error.count('\n') == 1
    assert evaluate_cli.main([str(weak_bag), '--offline', '--model', 'box']) == 2
    assert '--model: expected CATEGORY=FILE' in capsys.readouterr().err


def test_recorded_poses_pair_with_their_statuses_after_a_rejected_detection(workspace):
    """The PoseArray and the coefficient rows hold the estimated detections only; a rejected
    detection before an estimated one must not shift the pairing (each status names its slot)."""
    directory, model_file = workspace
    bag = directory / 'two_per_frame'
    bag_cli.synthesize(bag, model_file=model_file, outlier_rates=(0.0,), frames_per_rate=2, rate_hz=10.0,
                       detections_per_frame=2, seed=4, camera='weak', noise_px=0.3)
    model = small_model()
    pipeline = EstimationPipeline({'box': model}, PipelineConfig(solver='altern'))
    truths = [json.loads(deserialize(m).data) for m in read_messages(bag, ['/ground_truth/scenes'])]
    inputs = [deserialize(m) for m in read_messages(bag, ['/keypoints'])]
    outputs, expected = [], []
    for truth, message in zip(truths, inputs):
        frame = keypoint_messages.frame_from_point_cloud2(message, ['box'])
        stamp = truth['stamp_ns']
        second = frame.detections[1]
        estimated = pipeline.process(Frame(stamp, 'camera', [second])).results[0]
        rejected = DetectionResult(index=0, category='box', solver='altern', error='keypoints: too few')
        outputs.append((FrameResult(stamp, 'camera', [rejected, estimated]), stamp, stamp + 5_000_000))
        expected.append(angle_deg(estimated.rotation, np.array(truth['detections'][1]['rotation'])))
    outputs_bag = directory / 'two_outputs'
    write_node_outputs(outputs_bag, outputs)
    report = directory / 'two_report'
    assert evaluate_cli.main([str(bag), str(outputs_bag), '--report-dir', str(report), '--quiet']) == 0
    rows = rows_of(report)
    assert [r['status'] for r in rows] == ['failed', 'uncertified'] * 2
    for row, error in zip(rows[1::2], expected):
        assert number(row['rotation_error_deg']) == pytest.approx(error, abs=1e-6)
        assert error < 2.0                                  # the pose of detection 1, not a stray one


# ---------------------------------------------------------------------------- per track (streams)
# A small stream at 2 Hz, written down by hand: car 7 (detection id 0) in frames 0-11 but
# undetected in frame 3; car 9 (id 1) in frames 2-7, on the road but undetected in frame 8. The
# node never answered frame 4 and rejected car 9 in frame 6. Car 7's track is 'a', then 'b' from
# frame 6 (an identity switch); car 9's is 'c', but 'a' in frame 7 (a switch, and 'a' is given to
# two cars). Car 7 is certified by its estimates of frames 1 and 2 and by a certificate on
# ~/certified of frame 9 (track 'b'); a certificate of frame 5 naming track 'x' is not its track's,
# car 9's certificate of frame 5 failed, and one names no frame.
TRACK_PERIOD_NS = 500_000_000
TRACK_START_NS = 1_000_000_000
CAR_7_FRAMES = [k for k in range(12) if k != 3]
CAR_9_FRAMES = list(range(2, 8))
MISSING_FRAME, FAILED_FRAME_9 = 4, 6


def lifted_shapes():
    """Two shapes, the second the first lifted by 1 m: the shape error of c against c* is then
    |c_1 / sum c - c*_1 / sum c*| (every keypoint moves by that height)."""
    shapes = np.zeros((2, 4, 3))
    shapes[0, :, 0] = [0.0, 1.0, 2.0, 3.0]
    shapes[1] = shapes[0]
    shapes[1, :, 2] = 1.0
    return shapes


def car_7_rotation_error(k):
    return 40.0 if k == 10 else float(k)


def car_7_single(k):
    return 0.1 + 0.02 * k         # its own coefficient weight of shape 1; the truth's is 0


def car_7_fused(k):
    return 0.2 / (1 + k)


def track_scenario():
    """(truth frames, estimated frames, certificate frames) of the stream above."""
    def stamp(k):
        return TRACK_START_NS + k * TRACK_PERIOD_NS

    def about_z(degrees):
        return exp_so3([0.0, 0.0, np.radians(degrees)])

    truths, estimates = [], []
    for k in range(12):
        detections, entries = [], []
        if k in CAR_7_FRAMES:
            detections.append(TruthDetection(0, 'box', np.eye(3), np.array([1.0, 0.0]), track_id=7))
            entries.append(EstimatedDetection(0, failed=False, certified=k in (1, 2),
                                              rotation=about_z(car_7_rotation_error(k)),
                                              coefficients=np.array([1 - car_7_single(k), car_7_single(k)]),
                                              track_id='a' if k < 6 else 'b',
                                              fused_coefficients=np.array([1 - car_7_fused(k), car_7_fused(k)])))
        if k in CAR_9_FRAMES:
            detections.append(TruthDetection(1, 'box', np.eye(3), np.array([0.5, 0.5]), track_id=9))
            track = 'a' if k == 7 else 'c'
            entries.append(EstimatedDetection(1, failed=True, message='keypoints: too few', track_id=track)
                           if k == FAILED_FRAME_9 else
                           EstimatedDetection(1, failed=False, rotation=about_z(2.0), coefficients=np.array([0.4, 0.6]),
                                              track_id=track))
        undetected = (7,) if k == 3 else (9,) if k == 8 else ()
        truths.append(TruthFrame(stamp(k), k, 0.2, tuple(detections), {'box': 'box.yaml'}, undetected))
        if k != MISSING_FRAME:
            estimates.append(EstimatedFrame(stamp(k), tuple(entries), 10.0))
    certificates = [
        EstimatedFrame(stamp(9), (EstimatedDetection(0, failed=False, certified=True, rotation=np.eye(3),
                                                     coefficients=np.array([0.9, 0.1]), track_id='b'),)),
        EstimatedFrame(stamp(5), (EstimatedDetection(0, failed=False, certified=True, rotation=np.eye(3),
                                                     coefficients=np.array([0.9, 0.1]), track_id='x'),)),
        EstimatedFrame(stamp(5), (EstimatedDetection(1, failed=False, certified=False, rotation=np.eye(3),
                                                     coefficients=np.array([0.5, 0.5]), track_id='c'),)),
        EstimatedFrame(stamp(40), (EstimatedDetection(0, failed=False, certified=True, rotation=np.eye(3),
                                                      coefficients=np.array([0.9, 0.1]), track_id='b'),)),
    ]
    return truths, estimates, certificates


def expected_tracks():
    """The per-track figures of track_scenario, from its description (not from the code)."""
    t = TRACK_PERIOD_NS / 1e9
    estimated_7 = [k for k in CAR_7_FRAMES if k != MISSING_FRAME]
    estimated_9 = [k for k in CAR_9_FRAMES if k not in (MISSING_FRAME, FAILED_FRAME_9)]
    rotation_7 = [car_7_rotation_error(k) for k in estimated_7]
    certified_7 = [1, 2, 9]
    # Fused shape 1 s after car 7's first detection (frame 0): frame 2; 5 s: frame 10. Its
    # single-frame errors up to then: its estimates up to that frame.
    fused = {}
    for key, frame in (('1s', 2), ('5s', 10)):
        single = float(np.median([car_7_single(k) for k in estimated_7 if k <= frame]))
        fused[key] = {'at_s': frame * t, 'fused_shape_error': car_7_fused(frame), 'single_shape_error': single,
                      'ratio': car_7_fused(frame) / single}
    car_7 = {'car': 7, 'frames_on_road': 12, 'frames_detected': 11, 'frames_estimated': len(estimated_7),
             'frames_certified': 3, 'frames_certified_by_estimate': 2, 'frames_certified_in_background': 1,
             'certified_share': 3 / 11, 'first_certificate_after_s': (certified_7[0] - 0) * t,
             'largest_certified_gap_s': (9 - 2) * t, 'since_last_certificate_s': (11 - 9) * t,
             'first_detection_s': 0.0, 'last_detection_s': 11 * t,
             'rotation_median': float(np.median(rotation_7)), 'rotation_max': 40.0, 'over_30': 1,
             'track_ids': ['a', 'b'], 'identity_switches': 1,
             'shape_median': float(np.median([car_7_single(k) for k in estimated_7])), 'fused': fused}
    car_9 = {'car': 9, 'frames_on_road': 7, 'frames_detected': 6, 'frames_estimated': len(estimated_9),
             'frames_certified': 0, 'frames_certified_by_estimate': 0, 'frames_certified_in_background': 0,
             'certified_share': 0.0, 'first_certificate_after_s': None, 'largest_certified_gap_s': None,
             'since_last_certificate_s': None, 'first_detection_s': 2 * t, 'last_detection_s': 7 * t,
             'rotation_median': 2.0, 'rotation_max': 2.0, 'over_30': 0, 'track_ids': ['c', 'a'],
             'identity_switches': 1, 'shape_median': 0.1, 'fused': None}
    totals = {'cars': 2, 'cars_certified': 1, 'frames_on_road': 19, 'frames_detected': 17,
              'frames_estimated': len(estimated_7) + len(estimated_9), 'frames_certified': 3,
              'certified_share': 3 / 17, 'largest_certified_gap_s': 7 * t, 'first_certificate_after_s_max': t,
              'rotation_errors_over_30_deg': 1, 'identity_switches': 2, 'merges': 1,
              'certificates': {'received': 4, 'matched': 2}}
    return [car_7, car_9], totals


def assert_tracks_as_expected(tracks):
    cars, totals = expected_tracks()
    assert [c['car'] for c in tracks['cars']] == [7, 9]
    for got, want in zip(tracks['cars'], cars):
        for name in ('frames_on_road', 'frames_detected', 'frames_estimated', 'frames_certified',
                     'frames_certified_by_estimate', 'frames_certified_in_background', 'track_ids',
                     'identity_switches'):
            assert got[name] == want[name], (want['car'], name)
        for name in ('certified_share', 'first_certificate_after_s', 'largest_certified_gap_s',
                     'since_last_certificate_s', 'first_detection_s', 'last_detection_s'):
            assert got[name] == (None if want[name] is None else pytest.approx(want[name])), (want['car'], name)
        assert got['rotation_error_deg']['median'] == pytest.approx(want['rotation_median'])
        assert got['rotation_error_deg']['max'] == pytest.approx(want['rotation_max'])
        assert got['rotation_errors_over_30_deg'] == want['over_30']
        assert got['shape_error']['median'] == pytest.approx(want['shape_median'])
        for key in ('1s', '5s'):
            if want['fused'] is None:
                assert got['fused'][key]['fused_shape_error'] is None
            else:
                assert got['fused'][key] == pytest.approx(want['fused'][key]), key
    got = tracks['totals']
    for name, value in totals.items():
        assert got[name] == pytest.approx(value), name
    fused_1s = expected_tracks()[0][0]['fused']['1s']
    assert got['fused']['1s']['cars'] == 1
    assert got['fused']['1s']['ratio'] == pytest.approx(fused_1s['fused_shape_error'] / fused_1s['single_shape_error'])
    assert got['fused']['1s']['ratio_per_car_median'] == pytest.approx(got['fused']['1s']['ratio'])   # one car


def test_per_track_figures_against_the_stream_written_by_hand(tmp_path):
    truths, estimates, certificates = track_scenario()
    evaluation = evaluate(truths, estimates, {'box': lifted_shapes()}, certificate_frames=certificates)
    summary = evaluation.summary()
    assert_tracks_as_expected(summary['tracks'])
    # The per-frame report is unchanged by the tracks: 17 detections, 1 missing frame.
    assert summary['frames']['missing_frame_numbers'] == [MISSING_FRAME]
    assert summary['overall']['detections'] == 17 and summary['overall']['certified_detections'] == 2
    assert summary['overall']['background_certified_detections'] == 1
    # In the end (when published or later on ~/certified): the 3 frames the per-car table counts.
    assert summary['overall']['certified_in_the_end_detections'] == 3 == sum(
        car['frames_certified'] for car in summary['tracks']['cars'])
    estimated = summary['overall']['estimated_detections']
    written = write_report(evaluation, tmp_path, plots=False)
    with open(written['tracks_csv']) as stream:
        rows = list(csv.DictReader(stream))
    assert [r['car'] for r in rows] == ['7', '9'] and rows[0]['track_ids'] == 'a;b'
    assert number(rows[0]['largest_certified_gap_s']) == pytest.approx(3.5) and rows[1]['largest_certified_gap_s'] == ''
    detections = rows_of(tmp_path)
    assert {r['truth_track_id'] for r in detections} == {'7', '9'}
    assert [r['background_certificate'] for r in detections if r['frame'] == '9' and r['truth_track_id'] == '7'] \
        == ['certified']
    markdown = written['markdown'].read_text()
    assert (f'**Certified**: 3 of {estimated} estimates ({100 * 3 / estimated:.0f} %): 2 when published, 1 by the '
            'background certifier on ~/certified (4 certificates received)') in markdown, markdown
    assert '## Per track' in markdown and '| 7 | a, b | 1 | 12 | 11 | 10 | 3 | 27 % |' in markdown
    assert '| 9 | c, a | 1 | 7 | 6 | 4 | 0 | 0 % | never | n/a |' in markdown
    # Independent views (no track ids in the truth): no per-track report.
    plain = [TruthFrame(f.stamp_ns, f.frame, f.outlier_rate, tuple(replace(d, track_id=None) for d in f.detections))
             for f in truths]
    assert 'tracks' not in evaluate(plain, estimates, {'box': lifted_shapes()}).summary()


def test_shape_eval_reads_track_ids_fused_shapes_and_the_certified_topic(tmp_path):
    """The same stream as bags: the truth as shape-bag synth writes it, the node's typed
    ~/estimates and ~/certified as it publishes them; shape-eval gives the same figures."""
    from geometry_msgs.msg import Pose
    from scipy.spatial.transform import Rotation
    from shape_estimator_msgs.msg import ShapeCertificate, ShapeEstimate, ShapeEstimateArray
    from std_msgs.msg import Header, String

    from msg_adapters.keypoints import ns_to_stamp
    from shape_estimator.models import BasisModel, save_model
    model_file = tmp_path / 'lifted.yaml'
    save_model(BasisModel('box', 'm', tuple(f'k{i}' for i in range(4)), lifted_shapes()), model_file)
    truths, estimates, certificates = track_scenario()

    def typed(frame):
        entries = []
        for d in frame.detections:
            entry = ShapeEstimate(index=d.index, track_id=d.track_id, category='box', level=2 if d.failed else 0,
                                  message=d.message, coefficient_convention='normalized')
            entry.certificate = ShapeCertificate(certified=d.certified)
            if d.failed:
                entry.pose = Pose()
                entry.pose.orientation.w = 1.0
            else:
                x, y, z, w = Rotation.from_matrix(d.rotation).as_quat()
                entry.pose.orientation.x, entry.pose.orientation.y, entry.pose.orientation.z = x, y, z
                entry.pose.orientation.w = w
                entry.coefficients = [float(c) for c in d.coefficients]
                if d.fused_coefficients is not None:
                    entry.fused_coefficients = [float(c) for c in d.fused_coefficients]
            entries.append(entry)
        return ShapeEstimateArray(header=Header(stamp=ns_to_stamp(frame.stamp_ns), frame_id='camera'),
                                  estimates=entries)

    bag = tmp_path / 'recorded'
    with BagWriter(bag) as writer:
        writer.add_topic('/ground_truth/scenes', 'std_msgs/msg/String')
        writer.add_topic(f'{NODE}/estimates', 'shape_estimator_msgs/msg/ShapeEstimateArray')
        writer.add_topic(f'{NODE}/certified', 'shape_estimator_msgs/msg/ShapeEstimateArray')
        for truth in truths:
            writer.write('/ground_truth/scenes', truth.stamp_ns,
                         serialize_message(String(data=json.dumps(truth.to_dict()))))
        for topic, frames in (('estimates', estimates), ('certified', certificates)):
            for frame in frames:
                writer.write(f'{NODE}/{topic}', frame.stamp_ns + 5_000_000, serialize_message(typed(frame)))
    report = tmp_path / 'report'
    assert evaluate_cli.main([str(bag), '--model', f'box={model_file}', '--report-dir', str(report), '--quiet',
                              '--no-plots']) == 0
    summary = json.loads((report / 'report.json').read_text())
    assert_tracks_as_expected(summary['tracks'])
    assert (report / 'tracks.csv').exists()


def test_the_pose_at_the_fused_shape_is_judged_beside_the_frames_own(tmp_path):
    # Two frames of one car 10 m ahead: the own poses 0.4 m and 3 deg off, the poses at the
    # fused shape 0.1 m and 1 deg off; a third frame without a fused pose counts in neither.
    truth_position = np.array([0.0, 0.0, 10.0])

    def about_z(degrees):
        return exp_so3([0.0, 0.0, np.radians(degrees)])
    truths, estimates = [], []
    for k in range(3):
        stamp = TRACK_START_NS + k * TRACK_PERIOD_NS
        truths.append(TruthFrame(stamp, k, 0.0, (TruthDetection(0, 'box', np.eye(3), np.array([1.0, 0.0]),
                                                                position=truth_position, track_id=3),),
                                 {'box': 'box.yaml'}))
        fused = {} if k == 0 else {'fused_rotation': about_z(1.0), 'fused_position': truth_position + [0.1, 0, 0]}
        estimates.append(EstimatedFrame(stamp, (EstimatedDetection(
            0, failed=False, rotation=about_z(3.0), position=truth_position + [0, 0.4, 0], metric=True,
            coefficients=np.array([1.0, 0.0]), track_id='t', **fused),), 10.0))
    evaluation = evaluate(truths, estimates, {'box': lifted_shapes()})
    records = evaluation.records
    assert np.isnan(records[0].fused_translation_error_m)
    assert [r.fused_translation_error_m for r in records[1:]] == pytest.approx([0.1, 0.1])
    assert [r.fused_rotation_error_deg for r in records[1:]] == pytest.approx([1.0, 1.0])
    fused_pose = evaluation.summary()['tracks']['totals']['fused_pose']
    assert fused_pose['frames'] == 2
    assert fused_pose['position_error_m']['median'] == pytest.approx(0.1)
    assert fused_pose['own_position_error_m']['median'] == pytest.approx(0.4)
    assert fused_pose['rotation_error_deg']['median'] == pytest.approx(1.0)
    assert fused_pose['own_rotation_error_deg']['median'] == pytest.approx(3.0)
    markdown = write_report(evaluation, tmp_path, plots=False)['markdown'].read_text()
    assert ('**Pose at the fused shape** (fused_pose, 2 frames): position error median 0.1 m against 0.4 m for '
            "the same frames' own pose; rotation error median 1° against 3°.") in markdown, markdown
