"""Helpers for tests that use real DDS, kept on this machine.

- :func:`ros_environment` sets the loopback-only DDS environment (the Fast DDS profile
  config/fastdds_localhost.xml, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID
  picked once per pytest process from its pid) and must run before rclpy.init(); it fails
  loudly when the profile is missing, because DDS would then only log an error and listen on
  every interface.
- :class:`NodeProcess` runs the node as its own process (``python -m shape_estimator.node``
  from the source tree) and stops it with SIGINT, then SIGTERM, then SIGKILL.
- :class:`TestPeer` is the test's own ROS participant: a node in a private context spun in a
  background thread, with :class:`Collector` subscriptions and service calls.
- :class:`Estimator`: a node process with the peer's publisher on its input and subscribers on
  its outputs; :func:`toy_model` the small exemplar model the node tests use;
  :func:`descendants` and :func:`worker_pids` find the node's child processes.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from shape_estimator.cli.common import stop_process

REPO_ROOT = Path(__file__).resolve().parent.parent
DDS_PROFILE = REPO_ROOT / 'config' / 'fastdds_localhost.xml'
DEFAULT_PARAMS = REPO_ROOT / 'config' / 'params.yaml'
# The node's ROS_DOMAIN_ID range (other tools' tests pass their own range).
NODE_DOMAIN_RANGE = (40, 69)
DISCOVERY_TIMEOUT_S = 20.0

_domain_id: int | None = None


def ros_environment(domain_range: tuple[int, int] = NODE_DOMAIN_RANGE) -> dict:
    """Set the loopback DDS environment in os.environ (once per process) and return a copy for
    child processes. Call before rclpy.init()."""
    global _domain_id
    if not DDS_PROFILE.is_file():
        raise RuntimeError(f'Fast DDS loopback profile {DDS_PROFILE} is missing: refusing to start DDS, which '
                           f'would then listen on every network interface')
    if _domain_id is None:
        low, high = domain_range
        _domain_id = low + os.getpid() % (high - low + 1)
    os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(DDS_PROFILE)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(_domain_id)
    os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    return dict(os.environ)


def node_environment() -> dict:
    """Environment of a node process: the DDS settings, the source tree first on PYTHONPATH, and
    the venv prefix on AMENT_PREFIX_PATH (so ament_index finds installed packages)."""
    env = ros_environment()
    env['PYTHONPATH'] = os.pathsep.join([str(REPO_ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    prefixes = [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        prefixes.insert(0, sys.prefix)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefixes)
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    return env


def write_params_file(parameters: dict, directory, node_name: str = '/**') -> Path:
    """A --params-file YAML with the given values (floats stay floats: YAML writes 1.0, not 1)."""
    path = Path(tempfile.mkstemp(suffix='.yaml', dir=directory)[1])
    path.write_text(yaml.safe_dump({node_name: {'ros__parameters': parameters}}, default_flow_style=False))
    return path


class NodeProcess:
    """``python -m <module> --ros-args --params-file config/params.yaml --params-file <overrides>``.

    ``parameters`` override the defaults; ``remaps`` are (from, to) pairs; the combined
    stdout/stderr is kept in ``log_path`` (see :meth:`log`).
    """

    def __init__(self, parameters: dict | None = None, module: str = 'shape_estimator.node',
                 params_file: Path | None = DEFAULT_PARAMS, remaps=(), extra_args=(), directory=None,
                 command=None, unset_environment=()):
        self._directory = tempfile.TemporaryDirectory(prefix='shape_estimator_node_', dir=directory)
        self.log_path = Path(self._directory.name) / 'node.log'
        self._unset = tuple(unset_environment)
        # ``command``: e.g. [<venv>/bin/shape_estimator_node], the installed entry point.
        args = (list(command) if command else [sys.executable, '-m', module]) + ['--ros-args']
        if params_file is not None:
            args += ['--params-file', str(params_file)]
        if parameters:
            args += ['--params-file', str(write_params_file(parameters, self._directory.name))]
        for source, target in remaps:
            args += ['-r', f'{source}:={target}']
        self.args = args + list(extra_args)
        self.process: subprocess.Popen | None = None

    def start(self) -> 'NodeProcess':
        self._log_file = open(self.log_path, 'wb')
        env = node_environment()
        for name in self._unset:
            env.pop(name, None)
        self.process = subprocess.Popen(self.args, env=env, cwd=self._directory.name,
                                        stdout=self._log_file, stderr=subprocess.STDOUT)
        return self

    @property
    def pid(self) -> int:
        return self.process.pid

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors='replace') if self.log_path.exists() else ''

    def wait(self, timeout_s: float) -> int:
        """Wait for the process to exit by itself; returns its exit code."""
        code = self.process.wait(timeout_s)
        self._log_file.close()
        return code

    def stop(self, sig=signal.SIGINT, timeout_s: float = 15.0) -> int:
        """Send ``sig`` and wait; escalate to SIGTERM, then SIGKILL. Returns the exit code."""
        if self.process is None:
            return 0
        code = stop_process(self.process, sig, timeout_s)
        if not self._log_file.closed:
            self._log_file.close()
        return code

    def close(self):
        self.stop()
        self._directory.cleanup()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting to be reaped)."""
    try:
        state = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ('Z', 'X')


def children(pid: int) -> list[int]:
    found = []
    for task in Path(f'/proc/{pid}/task').glob('*'):
        try:
            found += [int(child) for child in (task / 'children').read_text().split()]
        except OSError:
            pass
    return found


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children, their children, ...)."""
    found, todo = [], [pid]
    while todo:
        for child in children(todo.pop()):
            if child not in found:
                found.append(child)
                todo.append(child)
    return found


def alive(pids) -> list[int]:
    return [pid for pid in pids if _alive(pid)]


def cmdline(pid: int) -> str:
    try:
        return Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')
    except OSError:
        return ''


def _niceness(pid: int) -> int | None:
    """The process's nice value (/proc/PID/stat field 19), None when it is gone."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return None
    return int(stat[stat.rindex(')') + 2:].split()[16])


def _spawned(pid: int) -> list[int]:
    return [child for child in children(pid) if 'spawn_main' in cmdline(child) and _alive(child)]


def worker_pids(pid: int) -> list[int]:
    """The node's solver processes (multiprocessing 'spawn' children at the node's priority; not
    the resource tracker, not the low-priority background certifier)."""
    node_nice = _niceness(pid)
    return [child for child in _spawned(pid) if _niceness(child) == node_nice]


def certifier_pids(pid: int) -> list[int]:
    """The node's background certificate process (a 'spawn' child below the node's priority)."""
    node_nice = _niceness(pid)
    return [child for child in _spawned(pid) if (_niceness(child) or 0) > (node_nice or 0)]


def rss_bytes(pid: int) -> int:
    """Resident set size of a process (Linux /proc)."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f'no VmRSS for pid {pid}')


def wait_until(predicate, timeout_s: float, interval_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


class Collector:
    """Messages received on one topic, with their monotonic arrival times."""

    def __init__(self):
        self.messages = []
        self.arrivals = []
        self._condition = threading.Condition()

    def __call__(self, message):
        with self._condition:
            self.messages.append(message)
            self.arrivals.append(time.monotonic())
            self._condition.notify_all()

    def __len__(self):
        with self._condition:
            return len(self.messages)

    def clear(self):
        with self._condition:
            self.messages.clear()
            self.arrivals.clear()

    def wait_for(self, count: int = 1, timeout_s: float = 30.0) -> list:
        """Wait until at least ``count`` messages arrived; return a copy of all of them."""
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while len(self.messages) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f'{len(self.messages)} of {count} messages within {timeout_s} s')
                self._condition.wait(remaining)
            return list(self.messages)


CLIENT_MATCH_S = 0.5
MATCH_WAIT_S = 1.5


class TestPeer:
    """The test's ROS participant, in a private context, spun by a background executor thread."""

    __test__ = False   # not a pytest class

    def __init__(self, name: str = 'shape_estimator_test_peer'):
        ros_environment()
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        self._rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self._clients = {}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        from rclpy.executors import ExternalShutdownException
        try:
            self.executor.spin()
        except (ExternalShutdownException, KeyboardInterrupt):
            pass

    def subscribe(self, message_type, topic: str, qos=10) -> Collector:
        collector = Collector()
        self.node.create_subscription(message_type, topic, collector, qos)
        return collector

    def publisher(self, message_type, topic: str, qos=10):
        return self.node.create_publisher(message_type, topic, qos)

    def wait_for_subscribers(self, publisher, count: int = 1, timeout_s: float = DISCOVERY_TIMEOUT_S):
        if not wait_until(lambda: publisher.get_subscription_count() >= count, timeout_s):
            raise TimeoutError(f'no subscriber on {publisher.topic_name} within {timeout_s} s')

    def wait_for_publishers(self, topic: str, count: int = 1, timeout_s: float = DISCOVERY_TIMEOUT_S):
        if not wait_until(lambda: self.node.count_publishers(topic) >= count, timeout_s):
            raise TimeoutError(f'no publisher on {topic} within {timeout_s} s')

    def call(self, service_type, name: str, request, timeout_s: float = 10.0):
        """Call a service with one client per (type, name), kept: a client made for each call
        raced DDS discovery (the server sees the request before it has matched the client's
        response reader, and Fast DDS drops the response: 'failed to send response (timeout)')."""
        client = self._clients.get((service_type, name))
        if client is None:
            client = self.node.create_client(service_type, name)
            if not client.wait_for_service(timeout_sec=timeout_s):
                self.node.destroy_client(client)
                raise TimeoutError(f'service {name} not available within {timeout_s} s')
            time.sleep(CLIENT_MATCH_S)     # let the server match this client's response reader too
            self._clients[(service_type, name)] = client
        future = client.call_async(request)
        if not wait_until(future.done, timeout_s):
            raise TimeoutError(f'service {name} did not answer within {timeout_s} s')
        return future.result()

    def set_parameters(self, node_name: str, atomically: bool = False, **values):
        """Set parameters of another node through its parameter service; returns the results."""
        from rcl_interfaces.srv import SetParameters, SetParametersAtomically
        from rclpy.parameter import Parameter
        parameters = [Parameter(name, value=value).to_parameter_msg() for name, value in values.items()]
        if atomically:
            response = self.call(SetParametersAtomically, f'{node_name}/set_parameters_atomically',
                                 SetParametersAtomically.Request(parameters=parameters))
            return [response.result]
        response = self.call(SetParameters, f'{node_name}/set_parameters', SetParameters.Request(parameters=parameters))
        return list(response.results)

    def get_parameters(self, node_name: str, *names) -> dict:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python
        response = self.call(GetParameters, f'{node_name}/get_parameters', GetParameters.Request(names=list(names)))
        return {name: parameter_value_to_python(value) for name, value in zip(names, response.values)}

    def close(self):
        self.executor.shutdown(timeout_sec=5.0)
        self._thread.join(5.0)
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


# ------------------------------------------------------------------ a node under test
TIMEOUT_S = 60.0


def toy_model(seed, num_shapes=3, num_points=12, name='toy'):
    """Exemplar shapes of about 2 m extent; K = 3 keeps Shape# well under a second."""
    import numpy as np

    from shape_estimator.models import BasisModel
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(num_points, 3))
    shapes = base[None] + 0.3 * rng.normal(size=(num_shapes, num_points, 3))
    return BasisModel(name=name, units='m', keypoint_names=tuple(f'k{i}' for i in range(num_points)),
                      shapes=shapes, edges=((0, 1), (1, 2), (2, 3)))


class Estimator:
    """A node process with the test's publisher on its input and subscribers on its outputs
    (and on /diagnostics with ``health=True``)."""

    def __init__(self, peer, name, input_class, parameters, health=False, camera_info_qos=10, **process_options):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray
        from sensor_msgs.msg import CameraInfo
        from std_msgs.msg import Float64MultiArray
        from visualization_msgs.msg import MarkerArray
        self.name, self.peer = name, peer
        parameters = dict(parameters)
        parameters.setdefault('input_qos', 'reliable')
        self.process = NodeProcess(parameters,
                                   remaps=[('__node', name), ('keypoints', f'/{name}/keypoints'),
                                           ('camera_info', f'/{name}/camera_info')], **process_options).start()
        self.poses = peer.subscribe(PoseArray, f'/{name}/poses')
        self.coefficients = peer.subscribe(Float64MultiArray, f'/{name}/coefficients')
        self.certificates = peer.subscribe(DiagnosticArray, f'/{name}/certificates')
        self.markers = peer.subscribe(MarkerArray, f'/{name}/markers')
        self.health = peer.subscribe(DiagnosticArray, '/diagnostics') if health else None
        self.input = peer.publisher(input_class, f'/{name}/keypoints')
        self.camera_info = peer.publisher(CameraInfo, f'/{name}/camera_info', camera_info_qos)
        try:
            peer.wait_for_subscribers(self.input, timeout_s=TIMEOUT_S)
            for topic in ('poses', 'coefficients', 'certificates', 'markers'):
                peer.wait_for_publishers(f'/{name}/{topic}', timeout_s=TIMEOUT_S)
            # Our subscriptions must be matched by the node's publishers too, and our publisher by
            # its subscription (neither is visible from here): 0.5 s lost a first answer about
            # one full-suite run in two under CI's load.
            time.sleep(MATCH_WAIT_S)
        except TimeoutError:
            self.process.close()
            raise AssertionError(f'node {name} did not come up; its log:\n{self.process.log()}')

    def send(self, message, estimated=True):
        """Publish one message and return its answer: (certificates, poses, coefficients, markers);
        the last three are None when the message was rejected as a whole (not ``estimated``)."""
        counts = [len(c) for c in (self.certificates, self.poses, self.coefficients, self.markers)]
        self.input.publish(message)
        try:
            certificates = self.certificates.wait_for(counts[0] + 1, TIMEOUT_S)[counts[0]]
            if not estimated:
                return certificates, None, None, None
            return (certificates, self.poses.wait_for(counts[1] + 1, TIMEOUT_S)[counts[1]],
                    self.coefficients.wait_for(counts[2] + 1, TIMEOUT_S)[counts[2]],
                    self.markers.wait_for(counts[3] + 1, TIMEOUT_S)[counts[3]])
        except TimeoutError as error:
            raise AssertionError(f'{error}; node log:\n{self.process.log()}') from None

    def set(self, atomically=False, **values):
        return self.peer.set_parameters(f'/{self.name}', atomically=atomically, **values)

    def get(self, *names):
        return self.peer.get_parameters(f'/{self.name}', *names)

    def health_reports(self) -> list:
        """The node's health statuses received so far on /diagnostics, oldest first."""
        return [status for message in list(self.health.messages) for status in message.status
                if status.name == f'/{self.name}: health']
