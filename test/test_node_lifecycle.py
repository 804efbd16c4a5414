"""The managed node (``shape_estimator_lifecycle_node``, issue 15) driven as a lifecycle
manager would: the real process over loopback DDS, its ``/<node>/change_state`` and
``/<node>/get_state`` services (lifecycle_msgs), its outputs and its health report.

- configure starts the solver processes and creates the publishers; frames that come while
  inactive are not answered (counted as ``frames_inactive``); activate: frames answered;
  deactivate: nothing more is published, a frame in flight included (``frames_discarded``),
  the solver processes stay; activate again: answered; cleanup: the solver processes are gone
  (/proc) and so are the publishers; a parameter that is read-only while configured can be
  changed while unconfigured; shutdown from active with a 15 s solve in flight exits at once
  with code 0 and leaves no process behind;
- a bad model file, then a bad solver: configure fails, the node stays unconfigured and alive,
  and configures once the parameters are fixed through set_parameters; SIGINT exits with 0;
- an exception in a transition (in this process): on_error releases everything and the node
  is unconfigured again, and can be configured and shut down.
"""
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PolygonStamped, PoseArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from msg_adapters import typed as typed_messages
from msg_adapters.estimates import status_values
from msg_adapters.keypoints import polygon_stamped_from_frame
from ros_testing import (NodeProcess, alive, cmdline, descendants, ros_environment, toy_model, wait_until,
                         worker_pids)
from shape_estimator.detections import Detection, Frame
from shape_estimator.synth import SceneConfig, generate_scene

pytestmark = pytest.mark.ros
TOY = toy_model(0)
SCENE = generate_scene(TOY, SceneConfig(camera='weak'), 0)
ENTRY_POINT = Path(sys.executable).parent / 'shape_estimator_lifecycle_node'
TRANSITION_S = 60.0      # configure starts the solver processes: seconds when the suite loads the machine
QUIET_S = 1.5            # how long "nothing is published" is watched after the node saw the frame
OUTPUTS = {'poses': PoseArray, 'coefficients': Float64MultiArray, 'certificates': DiagnosticArray,
           'markers': MarkerArray, 'estimates': typed_messages.message_type()}


def toy_parameters(toy_file, **overrides):
    return {**dict(input_type='polygon_stamped', input_qos='reliable', categories=['toy'], model_files=[toy_file],
                   default_category='toy', noise_bound=3.0, diagnostics_period_s=0.5), **overrides}


def frame_message(stamp_ns: int) -> PolygonStamped:
    return polygon_stamped_from_frame(Frame(stamp_ns, 'cam', [Detection.create('toy', SCENE.keypoints,
                                                                                  SCENE.weights, 0)]))


def stamp_of(message) -> int:
    return message.header.stamp.sec * 10 ** 9 + message.header.stamp.nanosec


class Managed:
    """The lifecycle node as its own process (the installed entry point, importing this source
    tree), with the test's publisher on its input and subscribers on its outputs and on
    /diagnostics (matched once configure has created the node's side)."""

    def __init__(self, peer, name, parameters):
        assert ENTRY_POINT.exists(), 'make setup installs the entry point'
        self.peer, self.name = peer, name
        self.process = NodeProcess(parameters, command=[str(ENTRY_POINT)],
                                   remaps=[('__node', name), ('keypoints', f'/{name}/keypoints')]).start()
        self.outputs = {topic: peer.subscribe(kind, f'/{name}/{topic}') for topic, kind in OUTPUTS.items()}
        self.health = peer.subscribe(DiagnosticArray, '/diagnostics')
        self.input = peer.publisher(PolygonStamped, f'/{name}/keypoints')

    def fail(self, what: str):
        raise AssertionError(f'{what}; node log:\n{self.process.log()}')

    def change(self, transition_id: int) -> bool:
        request = ChangeState.Request()
        request.transition.id = transition_id
        try:
            return self.peer.call(ChangeState, f'/{self.name}/change_state', request, TRANSITION_S).success
        except TimeoutError as error:
            self.fail(str(error))

    def state(self) -> str:
        return self.peer.call(GetState, f'/{self.name}/get_state', GetState.Request(), TRANSITION_S).current_state.label

    def set(self, **values) -> list:
        return self.peer.set_parameters(f'/{self.name}', **values)

    def publishers(self, topic: str) -> int:
        return self.peer.node.count_publishers(f'/{self.name}/{topic}')

    def wait_connected(self):
        """After configure: the node's publishers and input subscription are matched to ours."""
        try:
            self.peer.wait_for_subscribers(self.input, timeout_s=TRANSITION_S)
            for topic in OUTPUTS:
                self.peer.wait_for_publishers(f'/{self.name}/{topic}', timeout_s=TRANSITION_S)
        except TimeoutError as error:
            self.fail(str(error))
        time.sleep(0.5)

    def counts(self) -> dict:
        return {topic: len(collector) for topic, collector in self.outputs.items()}

    def answer(self, stamp_ns: int, timeout_s: float = 30.0) -> dict:
        """Publish a frame; {topic: message} once every output has answered it (the stamped
        ones with its stamp; coefficients, which have no header, and markers: a new message)."""
        before = self.counts()
        self.input.publish(frame_message(stamp_ns))

        def found():
            answer = {}
            for topic, collector in self.outputs.items():
                new = list(collector.messages)[before[topic]:]
                if topic in ('coefficients', 'markers'):
                    answer.update({topic: new[0]} if new else {})
                else:
                    answer.update({topic: m for m in new if stamp_of(m) == stamp_ns})
            return answer
        if not wait_until(lambda: len(found()) == len(OUTPUTS), timeout_s):
            self.fail(f'frame {stamp_ns} answered on {sorted(found())} only within {timeout_s} s')
        return found()

    def health_report(self, predicate=lambda values: True, after: float = 0.0, timeout_s: float = 15.0) -> dict:
        """The values of the newest health report received after ``after`` that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for message, arrival in reversed(list(zip(self.health.messages, self.health.arrivals))):
                if arrival <= after:
                    break
                for status in message.status:
                    if status.name == f'/{self.name}: health':
                        values = status_values(status)
                        if predicate(values):
                            return dict(values, level=status.level, message=status.message)
            time.sleep(0.05)
        self.fail(f'no health report as expected within {timeout_s} s')


def assert_quiet(node: Managed, before: dict, what: str):
    time.sleep(QUIET_S)
    assert node.counts() == before, f'{what}: published {node.counts()} against {before} before'


def test_configure_activate_deactivate_cleanup_shutdown(peer, toy_file):
    node = Managed(peer, 'lifecycle_main', toy_parameters(toy_file, solver_processes=2))
    below = []
    try:
        assert node.state() == 'unconfigured'
        assert node.publishers('poses') == 0 and worker_pids(node.process.pid) == []

        # configure: solver processes started, publishers created; inactive: not answered
        assert node.change(Transition.TRANSITION_CONFIGURE), node.process.log()
        assert node.state() == 'inactive'
        workers = worker_pids(node.process.pid)
        assert len(workers) == 2, [cmdline(pid) for pid in descendants(node.process.pid)]
        node.wait_connected()
        node.input.publish(frame_message(1))
        values = node.health_report(lambda v: v['frames_inactive'] == '1')
        assert values['lifecycle_state'] == 'inactive' and values['frames_received'] == '0', values
        assert values['level'] == DiagnosticStatus.OK and values['message'].startswith('inactive'), values
        assert_quiet(node, dict.fromkeys(OUTPUTS, 0), 'inactive after configure')

        # activate: answered on every output
        assert node.change(Transition.TRANSITION_ACTIVATE)
        assert node.state() == 'active'
        answer = node.answer(2)
        assert answer['certificates'].status[0].level in (DiagnosticStatus.OK, DiagnosticStatus.WARN)
        assert len(answer['poses'].poses) == 1 and len(answer['estimates'].estimates) == 1
        assert node.health_report(lambda v: v['frames_processed'] == '1')['lifecycle_state'] == 'active'

        # deactivate with a frame in flight: its result is discarded; nothing is published
        assert node.set(debug_solve_delay_s=3.0)[0].successful
        node.input.publish(frame_message(3))
        node.health_report(lambda v: v['frames_in_flight'] == '1', after=time.monotonic())
        assert node.change(Transition.TRANSITION_DEACTIVATE)
        before = node.counts()
        values = node.health_report(lambda v: v['frames_discarded'] == '1', timeout_s=20.0)
        assert values['frames_unaccounted'] == '0' and values['frames_in_flight'] == '0', values
        node.input.publish(frame_message(4))
        node.health_report(lambda v: v['frames_inactive'] == '2')
        assert_quiet(node, before, 'after deactivate')
        assert alive(workers) == workers and worker_pids(node.process.pid) == workers, 'workers stay warm'
        refused, = node.set(solver_processes=1)
        assert not refused.successful and 'unconfigured' in refused.reason, refused.reason

        # activate again: answered
        assert node.set(debug_solve_delay_s=0.0)[0].successful
        assert node.change(Transition.TRANSITION_ACTIVATE)
        assert len(node.answer(5)['poses'].poses) == 1

        # cleanup: solver processes gone, publishers gone; unconfigured parameters can change
        assert node.change(Transition.TRANSITION_DEACTIVATE)
        assert node.change(Transition.TRANSITION_CLEANUP)
        assert node.state() == 'unconfigured'
        assert wait_until(lambda: not alive(workers), 5.0), [cmdline(pid) for pid in alive(workers)]
        assert worker_pids(node.process.pid) == []
        assert wait_until(lambda: all(node.publishers(topic) == 0 for topic in OUTPUTS), 10.0)
        assert node.set(solver_processes=1)[0].successful

        # configure again (with the new value), activate, a 15 s solve in flight, then shutdown
        assert node.change(Transition.TRANSITION_CONFIGURE), node.process.log()
        assert len(worker_pids(node.process.pid)) == 1
        assert node.change(Transition.TRANSITION_ACTIVATE)
        node.wait_connected()
        assert len(node.answer(6)['poses'].poses) == 1
        assert node.set(debug_solve_delay_s=15.0)[0].successful
        node.input.publish(frame_message(7))
        node.health_report(lambda v: v['frames_in_flight'] == '1', after=time.monotonic())
        below = descendants(node.process.pid)
        start = time.monotonic()
        assert node.change(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        try:
            code = node.process.wait(10.0)
        except Exception:   # noqa: B902 - reported below
            code = None
        elapsed = time.monotonic() - start
        log = node.process.log()
        assert code == 0 and elapsed <= 3.0, (code, f'{elapsed:.1f} s', log)
        assert 'Traceback' not in log and 'shut down from active' in log, log
        assert wait_until(lambda: not alive(below), 5.0), [cmdline(pid) for pid in alive(below)]
        assert not any(stamp_of(m) == 7 for m in node.outputs['certificates'].messages)
    finally:
        node.process.close()
        for pid in alive(below):
            os.kill(pid, signal.SIGKILL)


def test_a_bad_configuration_fails_the_configure_and_the_node_stays_unconfigured(peer, toy_file, tmp_path):
    missing = str(tmp_path / 'no_such_model.yaml')
    node = Managed(peer, 'lifecycle_bad', toy_parameters(toy_file, model_files=[missing], solver_processes=0))
    try:
        assert not node.change(Transition.TRANSITION_CONFIGURE)
        assert node.state() == 'unconfigured' and node.process.running()
        assert wait_until(lambda: 'no_such_model.yaml' in node.process.log(), 5.0), node.process.log()
        assert node.publishers('poses') == 0

        # while unconfigured any value of the right type is taken; configure validates
        assert all(result.successful for result in node.set(model_files=[toy_file], solver='magic'))
        assert not node.change(Transition.TRANSITION_CONFIGURE)
        assert node.state() == 'unconfigured'
        assert wait_until(lambda: 'unknown solver' in node.process.log(), 5.0), node.process.log()

        assert node.set(solver='shape_sharp')[0].successful
        assert node.change(Transition.TRANSITION_CONFIGURE), node.process.log()
        assert node.change(Transition.TRANSITION_ACTIVATE)
        node.wait_connected()
        assert len(node.answer(1)['poses'].poses) == 1

        start = time.monotonic()
        code = node.process.stop(signal.SIGINT, timeout_s=10.0)
        log = node.process.log()
        assert code == 0 and time.monotonic() - start <= 3.0, (code, log)
        assert 'Traceback' not in log and 'worker stopped, node destroyed' in log, log
    finally:
        node.process.close()


def test_an_error_in_a_transition_releases_everything(toy_file, monkeypatch):
    """rclpy runs on_error when a transition raises; the node releases and is unconfigured."""
    ros_environment()
    import rclpy
    from rclpy.context import Context
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from shape_estimator.node import EstimatorCore, ShapeEstimatorLifecycleNode
    context = Context()
    rclpy.init(context=context)
    overrides = [Parameter(name, value=value) for name, value in
                 toy_parameters(toy_file, solver_processes=0).items()]
    node = ShapeEstimatorLifecycleNode(context=context, parameter_overrides=overrides)
    state = lambda: node._state_machine.current_state[1]            # noqa: E731
    topics = lambda: {publisher.topic_name for publisher in node.publishers}   # noqa: E731
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.core is not None and '/shape_estimator/poses' in topics()

        def broken(self):
            raise RuntimeError('injected')
        monkeypatch.setattr(EstimatorCore, 'activate', broken)
        assert node.trigger_activate() == TransitionCallbackReturn.ERROR
        assert state() == 'unconfigured' and node.core is None
        assert not {'/shape_estimator/poses', '/shape_estimator/estimates', '/diagnostics'} & topics(), topics()
        assert not [t for t in threading.enumerate() if t.name == 'shape_estimator_worker' and t.is_alive()]

        monkeypatch.undo()
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS and state() == 'active'
        assert node.trigger_shutdown() == TransitionCallbackReturn.SUCCESS
        assert state() == 'finalized' and node.finalized.done() and node.core is None
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
