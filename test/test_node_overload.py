"""Overload: input at 50 Hz for 10 s into a node whose solver is slower than that
(``debug_solve_delay_s`` adds 0.25 s per frame to Shape#). Memory stays bounded, the newest
frames are processed (the lag behind the input does not grow), drops are counted and
reported on /diagnostics, and the counters add up."""
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PolygonStamped

from msg_adapters.estimates import status_values
from msg_adapters.keypoints import polygon_stamped_from_frame
from ros_testing import DEFAULT_PARAMS, NodeProcess, TestPeer, rss_bytes
from shape_estimator.detections import Detection, Frame
from shape_estimator.models import BasisModel, save_model
from shape_estimator.synth import SceneConfig, generate_scene

pytestmark = pytest.mark.ros
RATE_HZ = 50.0
DURATION_S = 10.0
SOLVE_DELAY_S = 0.25
NODE = 'overload_estimator'
# The shipped configuration's worker processes: each solves one frame per SOLVE_DELAY_S.
WORKERS = max(1, yaml.safe_load(DEFAULT_PARAMS.read_text())['/**']['ros__parameters'].get('solver_processes', 0))


def toy_node(tmp_path, name: str, seed: int, **parameters):
    """(model, started node) of a 12-keypoint, 3-shape toy model with PolygonStamped input
    and a debug solve delay, its input remapped to /<name>/keypoints."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(12, 3))
    model = BasisModel(name='toy', units='m', keypoint_names=tuple(f'k{i}' for i in range(12)),
                       shapes=base[None] + 0.3 * rng.normal(size=(3, 12, 3)))
    save_model(model, tmp_path / 'toy.yaml')
    node = NodeProcess(dict(input_type='polygon_stamped', input_qos='reliable', categories=['toy'],
                            model_files=[str(tmp_path / 'toy.yaml')], default_category='toy', noise_bound=3.0,
                            **parameters),
                       remaps=[('__node', name), ('keypoints', f'/{name}/keypoints')]).start()
    return model, node


def one_detection_message(model):
    scene = generate_scene(model, SceneConfig(camera='weak'), 1)
    return polygon_stamped_from_frame(Frame(0, 'cam', [Detection.create('toy', scene.keypoints, scene.weights, 0)]))


def stop(node, peer) -> tuple[int, str]:
    """Close the peer, stop the node: (exit code, log)."""
    peer.close()
    code = node.stop()
    log = node.log()
    node.close()
    return code, log


def test_overload_keeps_the_newest_frames_with_bounded_memory(tmp_path):
    model, node = toy_node(tmp_path, NODE, 0, debug_solve_delay_s=SOLVE_DELAY_S)
    peer = TestPeer('overload_peer')
    try:
        certificates = peer.subscribe(DiagnosticArray, f'/{NODE}/certificates')
        diagnostics = peer.subscribe(DiagnosticArray, '/diagnostics')
        # A deep history on both sides: the count below is exact, so no sample may be overwritten
        # in DDS while a process is starved of CPU (the whole suite on 2 cores: 499 of 500 once).
        publisher = peer.publisher(PolygonStamped, f'/{NODE}/keypoints', 100)
        peer.wait_for_subscribers(publisher, timeout_s=60.0)
        peer.wait_for_publishers(f'/{NODE}/certificates', timeout_s=60.0)
        time.sleep(0.5)
        message = one_detection_message(model)
        sent_at = []                         # monotonic send time of frame i (its stamp nanosec is i)
        rss = {}
        start = time.monotonic()
        total = int(RATE_HZ * DURATION_S)
        for i in range(total):
            target = start + i / RATE_HZ
            time.sleep(max(0.0, target - time.monotonic()))
            message.header.stamp.sec, message.header.stamp.nanosec = 1, i
            publisher.publish(message)
            sent_at.append(time.monotonic())
            if i == int(2 * RATE_HZ):
                rss['after 2 s'] = rss_bytes(node.pid)
        rss['after 10 s'] = rss_bytes(node.pid)
        elapsed = time.monotonic() - start
        time.sleep(3 * SOLVE_DELAY_S + 2.5)            # the last frame, and a health report after it
        assert node.running(), node.log()
    finally:
        code, log = stop(node, peer)
    assert code == 0 and 'Traceback' not in log, log
    assert elapsed < DURATION_S * 1.2, f'the test publisher could not keep 50 Hz ({elapsed:.1f} s)'

    answers = list(zip(certificates.messages, certificates.arrivals))
    processed = [m.header.stamp.nanosec for m, _ in answers]
    assert all(m.status[0].level == DiagnosticStatus.OK for m, _ in answers)
    # Slower than the input: most frames are dropped, a few are processed, in input order.
    assert 0.2 * WORKERS * DURATION_S / SOLVE_DELAY_S < len(processed) < WORKERS * (DURATION_S / SOLVE_DELAY_S + 2)
    assert processed == sorted(processed)
    # The newest frames are processed: when an answer leaves, the frame it answers was sent at
    # most about one solve ago; a FIFO without drops would lag by seconds at the end.
    sent_at = np.array(sent_at)
    lag_s = [arrival - sent_at[i] for i, (_, arrival) in zip(processed, answers)]
    assert max(lag_s) < 4 * SOLVE_DELAY_S + 0.5, lag_s
    assert processed[-1] >= total - 1 - RATE_HZ * (SOLVE_DELAY_S + 0.5)
    # Memory bounded: no growth with the number of frames received.
    growth_mb = (rss['after 10 s'] - rss['after 2 s']) / 2 ** 20
    assert growth_mb < 20.0, rss

    health = [s for m in diagnostics.messages for s in m.status if s.name == f'/{NODE}: health']
    assert health, 'no health report on /diagnostics'
    final = status_values(health[-1])
    assert int(final['frames_received']) == total and int(final['messages_rejected']) == 0
    assert int(final['frames_processed']) == len(processed)
    assert int(final['frames_dropped']) == total - len(processed) - int(final['queue_length'])
    busy = [status_values(s) for s in health if float(status_values(s)['input_rate_hz']) > 0.8 * RATE_HZ]
    assert busy, 'no health report saw the 50 Hz input'
    assert all(float(v['dropped_rate_hz']) > 0.5 * RATE_HZ for v in busy)
    assert all(float(v['latency_p99_ms']) < 1e3 * (2 * SOLVE_DELAY_S + 1.0) for v in busy)
    assert any(s.level == DiagnosticStatus.WARN and 'dropped' in s.message for s in health)


def test_a_burst_waits_for_the_free_solver_slots_instead_of_being_dropped(tmp_path):
    """A burst of queue_depth + 3 x solver_processes frames, published back to back (a sender
    that stalled and caught up), is answered in full with queue_depth 1: the frames wait for
    the solver slots that are free. A longer burst while every slot is busy drops the oldest."""
    from shape_estimator.node import FRAMES_IN_FLIGHT_PER_PROCESS
    node_name = 'burst_estimator'
    model, node = toy_node(tmp_path, node_name, 1, solver_processes=2, queue_depth=1, tracking=False,
                           debug_solve_delay_s=0.3)
    peer = TestPeer('burst_peer')
    room = 1 + FRAMES_IN_FLIGHT_PER_PROCESS * 2
    try:
        certificates = peer.subscribe(DiagnosticArray, f'/{node_name}/certificates')
        publisher = peer.publisher(PolygonStamped, f'/{node_name}/keypoints', 100)
        peer.wait_for_subscribers(publisher, timeout_s=60.0)
        peer.wait_for_publishers(f'/{node_name}/certificates', timeout_s=60.0)
        time.sleep(0.5)
        message = one_detection_message(model)

        def burst(first, count):
            for i in range(first, first + count):
                message.header.stamp.sec, message.header.stamp.nanosec = 1, i
                publisher.publish(message)

        burst(0, room)
        assert certificates.wait_for(room, timeout_s=30.0), [m.header.stamp.nanosec for m in certificates.messages]
        time.sleep(0.5)
        first_burst = sorted(m.header.stamp.nanosec for m in certificates.messages)
        burst(1000, room + 4)                       # 4 more than the node holds: the 4 oldest are dropped
        time.sleep(4 * 0.3 + 2.0)
        assert node.running(), node.log()
    finally:
        code, log = stop(node, peer)
    assert code == 0 and 'Traceback' not in log, log
    assert first_burst == list(range(room))
    second = sorted(m.header.stamp.nanosec for m in certificates.messages if m.header.stamp.nanosec >= 1000)
    # The worker may take the first frames of the second burst before the rest arrive, so at
    # least room and at most all of them are kept; a drop takes the oldest waiting frame, so
    # the newest is always answered.
    assert room <= len(second) < room + 4, second
    assert second[-1] == 1000 + room + 3, second
