"""Faults of the node's own processes, driven over loopback DDS (issue 15, defects 1, 2, 3, 9):
solver processes killed with SIGKILL while idle and while solving, a parameter change right
after, SIGKILL of the node (no process may outlive it), SIGINT while a 15 s solve is in
flight, and the health report accounting for every frame received."""
import os
import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PolygonStamped

from msg_adapters.estimates import status_values
from msg_adapters.keypoints import polygon_stamped_from_frame
from ros_testing import (TIMEOUT_S, Estimator, NodeProcess, alive, certifier_pids, cmdline, descendants,
                         toy_model, wait_until, worker_pids)
from shape_estimator.detections import Detection, Frame
from shape_estimator.synth import SceneConfig, generate_scene

pytestmark = pytest.mark.ros
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
TOY = toy_model(0)
SCENES = [generate_scene(TOY, SceneConfig(camera='weak'), seed) for seed in range(5)]


def toy_parameters(toy_file, **overrides):
    return dict(input_type='polygon_stamped', categories=['toy'], model_files=[toy_file], default_category='toy',
                noise_bound=3.0, **overrides)


def frame_message(stamp_ns: int, seed: int = 0) -> PolygonStamped:
    scene = SCENES[seed % len(SCENES)]
    return polygon_stamped_from_frame(Frame(stamp_ns, 'cam', [Detection.create('toy', scene.keypoints,
                                                                                  scene.weights, 0)]))


def stamp_of(message) -> int:
    return message.header.stamp.sec * 10 ** 9 + message.header.stamp.nanosec


def answers_for(estimator, stamps) -> dict:
    """{stamp: certificates message} of the answers received so far to the given stamps."""
    wanted = set(stamps)
    return {stamp_of(m): m for m in list(estimator.certificates.messages) if stamp_of(m) in wanted}


def kill_and_wait(pid: int):
    os.kill(pid, signal.SIGKILL)
    assert wait_until(lambda: not alive([pid]), 5.0), f'worker {pid} survived SIGKILL'


def latest_health(estimator, after: float = 0.0, timeout_s: float = 10.0):
    """The first health report received after monotonic time ``after``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        arrivals = list(zip(estimator.health.messages, estimator.health.arrivals))
        for message, arrival in arrivals:
            if arrival > after:
                for status in message.status:
                    if status.name == f'/{estimator.name}: health':
                        return status
        time.sleep(0.05)
    raise AssertionError(f'no health report within {timeout_s} s; log:\n{estimator.process.log()}')


def assert_every_frame_accounted(values: dict):
    received = int(values['frames_received'])
    accounted = sum(int(values[name]) for name in ('frames_processed', 'frames_dropped', 'messages_rejected',
                                                    'frames_failed', 'queue_length', 'frames_in_flight'))
    assert int(values['frames_unaccounted']) == 0 and accounted == received, values


def test_killed_workers_are_replaced_frames_answered_and_reported(peer, toy_file):
    estimator = Estimator(peer, 'faults_kill', PolygonStamped, toy_parameters(
        toy_file, solver_processes=2, diagnostics_period_s=0.5), health=True)
    try:
        node = estimator.process
        certificates, *_ = estimator.send(frame_message(1))
        assert certificates.status[0].level == OK, certificates.status[0].message
        workers = worker_pids(node.pid)
        assert len(workers) == 2, [cmdline(p) for p in descendants(node.pid)]

        # 1. An idle worker dies (e.g. the OOM killer); 2. a parameter change right after it.
        kill_and_wait(workers[0])
        result, = estimator.set(gap_tolerance=2e-3)
        assert result.successful, result.reason
        time.sleep(0.3)
        assert node.running(), node.log()

        # Frames at 10 Hz are still answered.
        stamps = [10 ** 9 * 100 + i for i in range(30)]
        for i, stamp in enumerate(stamps):
            estimator.input.publish(frame_message(stamp, i))
            time.sleep(0.1)
        assert wait_until(lambda: len(answers_for(estimator, stamps)) >= 25, 20.0), \
            f'{len(answers_for(estimator, stamps))} of 30 frames answered after an idle worker died; log:\n{node.log()}'
        assert all(m.status[0].level == OK for m in answers_for(estimator, stamps).values())
        assert wait_until(lambda: len(worker_pids(node.pid)) == 2, 30.0), 'the dead worker was not replaced'
        reports = [status_values(s) for s in estimator.health_reports()]
        assert any(int(v.get('solver_restarts', 0)) >= 1 for v in reports), reports[-1:]
        assert any(s.level >= WARN and 'restarted' in s.message for s in estimator.health_reports())

        # A busy worker dies: its frame is answered with ERROR, the other frame in flight is not lost.
        result, = estimator.set(debug_solve_delay_s=3.0)
        assert result.successful, result.reason
        time.sleep(0.3)
        busy = [2 * 10 ** 9 * 100 + i for i in range(2)]
        for i, stamp in enumerate(busy):
            estimator.input.publish(frame_message(stamp, i))
            time.sleep(0.05)
        time.sleep(1.0)                               # both frames are in the two workers now
        kill_and_wait(worker_pids(node.pid)[0])
        assert wait_until(lambda: len(answers_for(estimator, busy)) == 2, 20.0), \
            f'{len(answers_for(estimator, busy))} of the 2 frames in flight answered; log:\n{node.log()}'
        levels = sorted(m.status[0].level for m in answers_for(estimator, busy).values())
        assert levels == [OK, ERROR], levels
        failed = [m for m in answers_for(estimator, busy).values() if m.status[0].level == ERROR][0]
        assert 'solver process' in failed.status[0].message and 'died' in failed.status[0].message, \
            failed.status[0].message
        # The health report that first counts the lost frame is an ERROR.
        assert wait_until(lambda: any(s.level == ERROR and int(status_values(s)['frames_failed']) == 1
                                      and 'failed' in s.message for s in estimator.health_reports()), 5.0), \
            [(s.level, s.message) for s in estimator.health_reports()[-3:]]

        # Afterwards: frames are answered, and every frame received is accounted for.
        result, = estimator.set(debug_solve_delay_s=0.0)
        assert result.successful, result.reason
        certificates, *_ = estimator.send(frame_message(3 * 10 ** 9 * 100))
        assert certificates.status[0].level == OK
        time.sleep(0.2)
        values = status_values(latest_health(estimator, after=time.monotonic()))
        assert int(values['frames_failed']) == 1 and int(values['frames_received']) == 34, values
        assert_every_frame_accounted(values)
        assert node.running()
    finally:
        code = estimator.process.stop()
        log = estimator.process.log()
        estimator.process.close()
    assert code == 0 and 'Traceback' not in log, log


def test_sigkill_of_the_node_leaves_no_process_behind(peer, toy_file):
    estimator = Estimator(peer, 'faults_sigkill', PolygonStamped, toy_parameters(
        toy_file, solver_processes=2, debug_solve_delay_s=15.0))
    below = []
    try:
        node = estimator.process
        estimator.input.publish(frame_message(1))          # a worker is busy with a 15 s solve
        time.sleep(1.0)
        below = descendants(node.pid)
        assert len(worker_pids(node.pid)) == 2, [cmdline(p) for p in below]
        assert len(certifier_pids(node.pid)) == 1, [cmdline(p) for p in below]   # shipped: on
        node.process.kill()
        node.process.wait(5.0)
        left = lambda: alive(below)                         # noqa: E731
        assert wait_until(lambda: not left(), 5.0), [cmdline(pid) for pid in left()]
    finally:
        for pid in alive(below):                            # leave nothing behind if it failed
            os.kill(pid, signal.SIGKILL)
        estimator.process.close()


@pytest.mark.parametrize('processes', [2, 0])
def test_sigint_with_a_15_s_solve_in_flight_exits_at_once(peer, toy_file, processes):
    estimator = Estimator(peer, f'faults_sigint_{processes}', PolygonStamped, toy_parameters(
        toy_file, solver_processes=processes, debug_solve_delay_s=15.0))
    node = estimator.process
    below = []
    try:
        estimator.input.publish(frame_message(1))
        time.sleep(1.5)                                     # the solve has started
        below = descendants(node.pid)
        start = time.monotonic()
        node.process.send_signal(signal.SIGINT)
        try:
            code = node.process.wait(10.0)
        except Exception:
            code = None
        elapsed = time.monotonic() - start
        log = node.log()
        assert code == 0 and elapsed <= 2.0, (code, f'{elapsed:.1f} s', log)
        assert 'Traceback' not in log, log
        assert wait_until(lambda: not alive(below), 5.0), [cmdline(pid) for pid in alive(below)]
    finally:
        node.close()
        for pid in alive(below):
            os.kill(pid, signal.SIGKILL)
