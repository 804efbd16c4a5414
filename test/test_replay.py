"""Live replay and record over DDS (loopback only): a synthesized bag played into the node
running as its own process, inputs and outputs recorded, nothing lost; and the shape-bag
play / record commands as processes (remapping, start offset, rate, SIGINT)."""
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ros_testing import REPO_ROOT, NodeProcess, TestPeer, node_environment, ros_environment, wait_until
from shape_estimator.bag import BagWriter, bag_info, deserialize, read_messages, typestore
from shape_estimator.cli import bag as bag_cli
from shape_estimator.cli import evaluate as evaluate_cli
from test_bag import write_small_model

pytestmark = pytest.mark.ros
DOMAIN_RANGE = (70, 99)
RATE_HZ = 20.0
DURATION_S = 3.0
FRAMES = int(RATE_HZ * DURATION_S)
NODE = '/shape_estimator'
OUTPUTS = ('poses', 'coefficients', 'certificates')
TIMEOUT_S = 60.0


@pytest.fixture(scope='module')
def peer():
    ros_environment(DOMAIN_RANGE)          # before any rclpy context: our own ROS_DOMAIN_ID range
    participant = TestPeer('test_replay_peer')
    yield participant
    participant.close()


def test_replay_through_the_node_and_record_loses_nothing(peer, tmp_path):
    model_file = write_small_model(tmp_path)
    bag = tmp_path / 'input'
    bag_cli.synthesize(bag, model_file=model_file, outlier_rates=(0.0,), frames_per_rate=FRAMES, rate_hz=RATE_HZ,
                       seed=4, camera='weak', noise_px=0.5)
    node = NodeProcess({'input_type': 'point_cloud2', 'input_qos': 'reliable', 'categories': ['box'],
                        'model_files': [model_file], 'default_category': 'box', 'solver': 'altern',
                        'queue_depth': 100, 'publish_markers': False}).start()
    recorded = tmp_path / 'recorded'
    try:
        input_types = {topic: info.msgtype for topic, info in bag_info(bag).topics.items()}
        output_types = {f'{NODE}/poses': 'geometry_msgs/msg/PoseArray',
                        f'{NODE}/coefficients': 'std_msgs/msg/Float64MultiArray',
                        f'{NODE}/certificates': 'diagnostic_msgs/msg/DiagnosticArray',
                        '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
        with BagWriter(recorded) as writer:
            recorder = bag_cli.Recorder(peer.node, writer, types={**input_types, **output_types})
            player = bag_cli.Player(peer.node, bag)
            # The keypoints go to the node and the recorder; everything else to the recorder.
            needed = {topic: 1 for topic in input_types}
            needed['/keypoints'] = 2
            assert player.wait_for_subscribers(needed, timeout_s=TIMEOUT_S), node.log()
            assert wait_until(lambda: all(recorder.subscriptions[f'{NODE}/{name}'].get_publisher_count() >= 1
                                          for name in OUTPUTS), TIMEOUT_S), node.log()
            started = time.monotonic()
            published = player.play()
            play_time = time.monotonic() - started
            assert wait_until(lambda: recorder.counts[f'{NODE}/certificates'] >= FRAMES, 30.0), \
                (recorder.counts, node.log())
            time.sleep(1.5)                    # one more health report on /diagnostics
            counts = recorder.close()
    finally:
        assert node.stop() == 0, node.log()
        node.close()

    assert published == {topic: FRAMES for topic in input_types}
    # Played at the recorded timing: 59 periods of 50 ms.
    assert (FRAMES - 1) / RATE_HZ - 0.05 < play_time < (FRAMES - 1) / RATE_HZ + 1.0
    for topic in input_types:
        assert counts[topic] == FRAMES, counts
    for name in OUTPUTS:
        assert counts[f'{NODE}/{name}'] == FRAMES, counts

    # Every input stamp came back exactly once, in order.
    input_stamps = [json.loads(deserialize(m).data)['stamp_ns'] for m in read_messages(recorded, ['/ground_truth/scenes'])]
    stamps = [deserialize(m).header.stamp for m in read_messages(recorded, [f'{NODE}/certificates'])]
    assert [s.sec * 1_000_000_000 + s.nanosec for s in stamps] == input_stamps
    arrivals = np.diff([m.timestamp_ns for m in read_messages(recorded, ['/keypoints'])]) / 1e6
    assert abs(np.median(arrivals) - 1000 / RATE_HZ) < 10.0       # the player's pacing, as received

    report = tmp_path / 'report'
    assert evaluate_cli.main([str(recorded), '--report-dir', str(report), '--quiet', '--no-plots']) == 0
    summary = json.loads((report / 'report.json').read_text())
    assert summary['frames']['missing'] == 0 and summary['frames']['estimated'] == FRAMES
    assert summary['frames']['dropped_by_node'] == 0 and summary['frames']['inputs_seen'] == FRAMES
    overall = summary['overall']
    assert overall['estimated_detections'] == FRAMES
    assert overall['rotation_error_deg']['p90'] < 5.0             # clean input, 0.5 px noise
    assert 0 < overall['latency_ms']['p50'] < 1000


def test_shape_bag_play_and_record_commands(peer, tmp_path):
    """record (a process, stopped by SIGINT) captures what play (a process) publishes, with the
    remapped name, from the start offset on, at the requested rate."""
    bag = tmp_path / 'input'
    with BagWriter(bag) as writer:
        string = typestore().types['std_msgs/msg/String']
        for i in range(20):                    # 10 Hz for 2 s
            writer.write_message('/chatter', 1_000_000_000 + i * 100_000_000, string(data=str(i)))
    recorded = tmp_path / 'recorded'
    environment = node_environment()
    command = [sys.executable, '-m', 'shape_estimator.cli.bag']
    recorder = subprocess.Popen(command + ['record', '-o', str(recorded), '/talk', '--storage', 'sqlite3'],
                                env=environment, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        started = time.monotonic()
        play = subprocess.run(command + ['play', str(bag), '--remap', '/chatter:=/talk', '--start-offset', '1.0',
                                         '--rate', '2', '--wait-for-subscribers', '1'],
                              env=environment, cwd=REPO_ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)
        assert play.returncode == 0, play.stderr
        assert 'published 10 messages: /talk 10' in play.stdout
        time.sleep(0.5)
    finally:
        recorder.send_signal(signal.SIGINT)
        out, err = recorder.communicate(timeout=30)
    assert recorder.returncode == 0, err
    messages = list(read_messages(recorded))
    # Which messages came (the first and the last are the ones a race would lose).
    assert [deserialize(m).data for m in messages] == [str(i) for i in range(10, 20)], (out, play.stderr)
    assert 'recorded 10 messages' in out.decode()
    info = bag_info(recorded)
    assert info.storage == 'sqlite3' and info.topics['/talk'].message_count == 10
    # Rate 2: 100 ms periods played in 50 ms (the median: the first message of a fresh reliable
    # connection can arrive late), 9 of them within 0.8 s.
    arrivals = np.array([m.timestamp_ns for m in messages]) / 1e6
    assert 35.0 < np.median(np.diff(arrivals)) < 65.0, np.diff(arrivals)
    assert arrivals[-1] - arrivals[0] < 800.0
    assert time.monotonic() - started < TIMEOUT_S


def test_the_demo_plays_a_stream_and_reports_per_track(tmp_path):
    """make demo's default, short: a stream of one car slot played at its rate into the node with
    background certificates, recorded, evaluated; the report has the per-track part."""
    output = tmp_path / 'demo'
    demo = subprocess.run([sys.executable, '-m', 'shape_estimator.cli.demo_pipeline', '--output-dir', str(output),
                           '--cars', '1', '--trajectory', 'pass', '--duration', '4', '--seed', '3',
                           '--background-certify-evaluations', '20'],
                          env=node_environment(), cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)
    assert demo.returncode == 0, demo.stdout[-3000:] + demo.stderr[-3000:]
    assert '## Per track' in demo.stdout and '| car | track ids |' in demo.stdout
    summary = json.loads((output / 'report' / 'report.json').read_text())
    cars, totals = summary['tracks']['cars'], summary['tracks']['totals']
    assert cars and totals['frames_detected'] == summary['overall']['detections'] > 0
    assert totals['frames_estimated'] > 0 and totals['certificates'] is not None   # ~/certified was recorded
    assert all(car['track_ids'] for car in cars if car['frames_estimated'] >= 3)  # the tracker confirmed them
    assert (output / 'report' / 'tracks.csv').exists() and (output / 'report' / 'tracks_timeline.png').exists()
