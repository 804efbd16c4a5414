"""Issue 8, third target: the running node. "The node sustains >= 20 frames per second with one
car detection per frame, p99 latency <= 150 ms, with certificates on its outputs."

The node is the real ShapeEstimatorNode, run as its own process (``python -m
shape_estimator.node`` from this source tree, as test/test_node.py does) with the shipped
config/params.yaml (solver shape_sharp, certify_time_limit_s and noise_bound as shipped) and
these overrides only: absolute paths of the shipped car and human models, intrinsics
fx = fy = 1000, cx = 640, cy = 360 (metric poses, as a deployment with a calibrated camera),
``input_type: polygon_stamped`` (one detection per message, with a header whose stamp the
node carries through, so every output is matched to the frame it answers) and a private
node name / input topic. Input QoS stays the shipped best effort; the benchmark publishes
with the sensor-data QoS, as a detector would.

For each input rate (20 Hz and 30 Hz; a fresh node each) a publisher sends pre-generated
synthetic car detections (shape_estimator.synth.generate_scene, perspective camera, road
poses, 1 px noise, 20 % outliers in the bounding box), one per frame, at a fixed schedule for
20 s (--quick: 8 s), after a warm-up frame has been answered. A subscriber in the same
process collects ~/poses, ~/certificates and /diagnostics; outputs are matched to sent frames
by header stamp. Reported: output rate, fraction of frames answered, frames lost ("not
received": sent but never delivered to the node, best-effort DDS; "dropped": by the node's
queue, from its health report), latency (arrival of both the poses and the certificate - send
time) p50/p90/p99/max, the per-frame solve time carried in the certificate (``solve_ms``), the
queueing part (latency - solve time), the certified fraction, the status levels and reasons,
the node's CPU use (its solver processes included) and the machine's load average.

    PYTHONPATH=. .venv/bin/python bench/bench_node_rate.py [--quick] [--rates 20 30] [--duration S]
        [--set NAME=VALUE ...]   (node parameter overrides, e.g. --set certify_evaluations=0)

(with the Makefile's RUN_ENV; DDS is kept on loopback: the Fast DDS profile
config/fastdds_localhost.xml must exist, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; ROS_DOMAIN_ID
is taken from the environment, else 40 + pid % 21). Writes bench/results/node_rate.json
(node_rate_quick.json with --quick). Exit code 0 when the benchmark ran (pass or fail), 2 on
the hard timeout, 1 when the node did not come up.
"""
from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from bench.common import RESULTS_DIR, format_table, machine_info, send_paced, source_state, write_json  # noqa: E402
from shape_estimator.cli.common import stop_process  # noqa: E402

DDS_PROFILE = REPO_ROOT / 'config' / 'fastdds_localhost.xml'
PARAMS_FILE = REPO_ROOT / 'config' / 'params.yaml'
MODELS = {'car': REPO_ROOT / 'config' / 'models' / 'car.yaml', 'human': REPO_ROOT / 'config' / 'models' / 'human.yaml'}
NODE = 'bench_node_rate_estimator'
INTRINSICS = dict(fx=1000.0, fy=1000.0, cx=640.0, cy=360.0)
SCENE = dict(camera='perspective', rotation='road', noise_px=1.0, outlier_rate=0.2, outlier_region='bbox',
             image_width=1280, image_height=720, **INTRINSICS)
NUM_SCENES = 100                      # distinct pre-generated detections, sent in turn
TARGETS = {'fps': 20.0, 'answered_fraction': 0.95, 'p99_latency_s': 0.150}
TARGET_RATE_HZ = 20.0                 # the rate at which pass/fail is judged
STARTUP_TIMEOUT_S = 60.0
WARMUP_TIMEOUT_S = 60.0
DRAIN_TIMEOUT_S = 60.0                # after the last frame, for the node to answer or drop what it holds


def ros_environment() -> dict:
    """Loopback-only DDS in os.environ (before rclpy.init()); fails when the profile is missing."""
    if not DDS_PROFILE.is_file():
        raise RuntimeError(f'Fast DDS loopback profile {DDS_PROFILE} is missing: refusing to start DDS, which '
                           f'would then listen on every network interface')
    os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(DDS_PROFILE)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', str(40 + os.getpid() % 21))
    os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(REPO_ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep)
                                                            if p and p != str(REPO_ROOT)])
    prefixes = [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        prefixes.insert(0, sys.prefix)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefixes)
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_LOGGING_BUFFERED_STREAM'] = '0'
    return env


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process and of its live descendants (the node's solver processes),
    seconds (Linux /proc; a descendant that exits meanwhile is simply not counted)."""
    total = 0.0
    pending = [pid]
    while pending:
        current = pending.pop()
        try:
            fields = Path(f'/proc/{current}/stat').read_text().rsplit(')', 1)[1].split()
            # children of every thread: the node's solver processes are started by the pool's threads
            children = [child for task in Path(f'/proc/{current}/task').iterdir()
                        for child in (task / 'children').read_text().split()]
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
        pending.extend(int(child) for child in children)
    return total


def percentiles(values) -> dict:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if not values.size:
        return {'n': 0, 'p50': None, 'p90': None, 'p99': None, 'max': None, 'mean': None}
    return {'n': int(values.size), 'p50': float(np.percentile(values, 50)), 'p90': float(np.percentile(values, 90)),
            'p99': float(np.percentile(values, 99)), 'max': float(values.max()), 'mean': float(values.mean())}


class NodeProcess:
    """The node under test: ``python -m shape_estimator.node --ros-args --params-file params.yaml
    --params-file <overrides>``; stopped with SIGINT, then SIGTERM, then SIGKILL."""

    def __init__(self, env: dict, overrides: dict, directory: str, name: str = NODE):
        self.directory = Path(directory)
        self.log_path = self.directory / 'node.log'
        overrides_path = self.directory / 'overrides.yaml'
        overrides_path.write_text(yaml.safe_dump({'/**': {'ros__parameters': overrides}}))
        self.args = [sys.executable, '-m', 'shape_estimator.node', '--ros-args',
                     '--params-file', str(PARAMS_FILE), '--params-file', str(overrides_path),
                     '-r', f'__node:={name}', '-r', f'keypoints:=/{name}/keypoints']
        self.env = env
        self.process = None
        self._log = None

    def start(self):
        self._log = open(self.log_path, 'wb')
        self.process = subprocess.Popen(self.args, env=self.env, cwd=self.directory, stdout=self._log,
                                        stderr=subprocess.STDOUT)
        return self

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors='replace') if self.log_path.exists() else ''

    def stop(self, timeout_s: float = 15.0):
        code = stop_process(self.process, timeout_s=timeout_s)
        if self._log is not None and not self._log.closed:
            self._log.close()
        return code


class Participant:
    """A benchmark's own ROS participant: a private context and node, spun by an executor in a
    background thread (:meth:`start` once the subscriptions exist), closed by :meth:`close`."""

    def __init__(self, name: str):
        import rclpy
        from rclpy.context import Context
        self._rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.lock = threading.Lock()

    def start(self):
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True, name=f'{self.node.get_name()}_executor')
        self._thread.start()

    def _spin(self):
        from rclpy.executors import ExternalShutdownException
        try:
            self.executor.spin()
        except (ExternalShutdownException, KeyboardInterrupt):
            pass

    def close(self):
        try:
            self.executor.shutdown(timeout_sec=5.0)
            self._thread.join(5.0)
            self.node.destroy_node()
        finally:
            self._rclpy.try_shutdown(context=self.context)


class Peer(Participant):
    """The benchmark's participant: the keypoint publisher and the output subscribers."""

    def __init__(self):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PolygonStamped, PoseArray
        from rclpy.qos import QoSProfile, qos_profile_sensor_data
        super().__init__('bench_node_rate_peer')
        self.poses = {}            # stamp ns -> arrival (monotonic)
        self.certificates = {}     # stamp ns -> (arrival, DiagnosticArray)
        self.other_outputs = 0     # outputs whose stamp is no frame of ours
        self.health = []           # (header stamp ns, DiagnosticStatus) of our node
        reliable = QoSProfile(depth=100)
        self.node.create_subscription(PoseArray, f'/{NODE}/poses', self._on_poses, reliable)
        self.node.create_subscription(DiagnosticArray, f'/{NODE}/certificates', self._on_certificates, reliable)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, reliable)
        self.publisher = self.node.create_publisher(PolygonStamped, f'/{NODE}/keypoints', qos_profile_sensor_data)
        self.start()

    @staticmethod
    def _stamp(message) -> int:
        return int(message.header.stamp.sec) * 1_000_000_000 + int(message.header.stamp.nanosec)

    def _on_poses(self, message):
        now = time.monotonic()
        with self.lock:
            self.poses.setdefault(self._stamp(message), now)

    def _on_certificates(self, message):
        now = time.monotonic()
        with self.lock:
            self.certificates.setdefault(self._stamp(message), (now, message))

    def _on_diagnostics(self, message):
        with self.lock:
            for status in message.status:
                if status.name == f'/{NODE}: health':
                    self.health.append((self._stamp(message), status))

    def reset(self):
        with self.lock:
            self.poses.clear()
            self.certificates.clear()
            self.health.clear()

    def wait_for_node(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (self.publisher.get_subscription_count() >= 1
                    and all(self.node.count_publishers(f'/{NODE}/{t}') >= 1 for t in ('poses', 'certificates'))
                    and self.node.count_publishers('/diagnostics') >= 1):
                time.sleep(0.5)   # our subscriptions matched by the node's publishers too
                return True
            time.sleep(0.05)
        return False


def health_values(status) -> dict:
    values = {}
    for kv in status.values:
        try:
            values[kv.key] = float(kv.value)
        except ValueError:
            values[kv.key] = kv.value
    return values


def wait_idle(peer: Peer, after_wall_ns: int, timeout_s: float):
    """Wait for a health report stamped after ``after_wall_ns`` (+ 0.2 s) in which the node has
    answered or dropped every frame it received and its queue is empty: (idle, its values)."""
    deadline = time.monotonic() + timeout_s
    values = None
    while time.monotonic() < deadline:
        with peer.lock:
            reports = [s for stamp, s in peer.health if stamp > after_wall_ns + 200_000_000]
        if reports:
            values = health_values(reports[-1])
            if values['frames_processed'] + values['frames_dropped'] + values['messages_rejected'] \
                    >= values['frames_received'] and values['queue_length'] == 0:
                return True, values
        time.sleep(0.05)
    return False, values


def make_messages(count: int, seed: int):
    """Pre-generated PolygonStamped messages of car detections (stamps set when sent)."""
    from msg_adapters.keypoints import polygon_stamped_from_frame
    from shape_estimator.detections import Detection, Frame
    from shape_estimator.models import load_model
    from shape_estimator.synth import SceneConfig, generate_scene
    model = load_model(MODELS['car'])
    config = SceneConfig(**SCENE)
    rng = np.random.default_rng(seed)
    messages = []
    for _ in range(count):
        scene = generate_scene(model, config, rng)
        keypoints = scene.keypoints.copy()
        keypoints[scene.weights == 0] = np.nan
        frame = Frame(0, 'camera', [Detection.create('car', keypoints, scene.weights.copy(), 0)])
        messages.append(polygon_stamped_from_frame(frame))
    return model, config, messages


def run_rate(peer: Peer, env: dict, messages, rate_hz: float, duration_s: float, overrides: dict,
             current: dict) -> dict:
    """One node process, a warm-up frame, then ``rate_hz`` for ``duration_s``; the measurements."""
    from msg_adapters.estimates import status_values
    with tempfile.TemporaryDirectory(prefix='bench_node_rate_') as directory:
        node = current['node'] = NodeProcess(env, overrides, directory).start()
        result = {'rate_hz': rate_hz, 'duration_s': duration_s}
        try:
            peer.reset()
            if not peer.wait_for_node(STARTUP_TIMEOUT_S) or not node.running():
                raise RuntimeError(f'node did not come up within {STARTUP_TIMEOUT_S} s; its log:\n{node.log()}')
            # Warm-up: one frame answered (solver workspaces built) before the clock starts.
            warm = messages[-1]
            warm_stamp = time.time_ns()
            warm.header.stamp.sec, warm.header.stamp.nanosec = divmod(warm_stamp, 1_000_000_000)
            warm_sent = last_publish = time.monotonic()
            peer.publisher.publish(warm)
            answered = False
            while time.monotonic() - warm_sent < WARMUP_TIMEOUT_S:
                with peer.lock:
                    answered = warm_stamp in peer.certificates
                    received = max((health_values(s).get('frames_received', 0) for _, s in peer.health), default=0)
                if answered:
                    break
                # Best effort: resend only when the node has not received it (a solve can take seconds).
                if not received and time.monotonic() - last_publish > 3.0:
                    peer.publisher.publish(warm)
                    last_publish = time.monotonic()
                time.sleep(0.01)
            if not answered:
                raise RuntimeError(f'warm-up frame not answered within {WARMUP_TIMEOUT_S} s; log:\n{node.log()}')
            with peer.lock:
                result['warmup_latency_s'] = peer.certificates[warm_stamp][0] - warm_sent
            idle, baseline = wait_idle(peer, time.time_ns(), WARMUP_TIMEOUT_S)
            if not idle:
                raise RuntimeError(f'node not idle after the warm-up within {WARMUP_TIMEOUT_S} s')
            peer.reset()

            cpu_start, load_start = cpu_seconds(node.process.pid), os.getloadavg()
            total = int(round(rate_hz * duration_s))
            sent = {}                      # stamp ns -> (frame index, monotonic send time)

            def send(i):
                message = messages[i % (len(messages) - 1)]
                stamp = time.time_ns()
                message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
                send_time = time.monotonic()
                peer.publisher.publish(message)
                sent[stamp] = (i, send_time)
            start, late = send_paced([i / rate_hz for i in range(total)], 1.0 / rate_hz, send, lead_s=0.05)
            send_end = time.monotonic()
            send_end_wall = time.time_ns()
            cpu_send_end = cpu_seconds(node.process.pid)
            load_send_end = os.getloadavg()
            result['send_elapsed_s'] = send_end - start
            result['frames_sent'] = total
            result['frames_sent_late'] = late

            # Drain: the node has answered or dropped every frame it received (its health report,
            # sent after the last frame, balances), or the drain timeout.
            drained, final_health = wait_idle(peer, send_end_wall, DRAIN_TIMEOUT_S)
            time.sleep(0.3)                # the last outputs in flight
            result['drained'] = drained
            result['drain_s'] = time.monotonic() - send_end
            result['node_cpu_s_while_sending'] = cpu_send_end - cpu_start
            result['node_cpu_utilisation_while_sending'] = (cpu_send_end - cpu_start) / (send_end - start)
            result['loadavg_start'] = list(load_start)
            result['loadavg_end_of_sending'] = list(load_send_end)
            with peer.lock:
                poses = dict(peer.poses)
                certificates = dict(peer.certificates)
                health = [(stamp, health_values(s)) for stamp, s in peer.health]
            result['node_health_baseline_after_warmup'] = baseline
        finally:
            result['node_exit_code'] = node.stop()
            log = node.log()
            result['node_log_tracebacks'] = log.count('Traceback')
            result['node_log_errors'] = sum(1 for line in log.splitlines() if '[ERROR]' in line or '[FATAL]' in line)
            if result['node_exit_code'] != 0 or result['node_log_tracebacks']:
                result['node_log_tail'] = log[-4000:]

    # ------------------------------------------------------------------ analysis
    latencies, pose_latencies, solve_ms, queueing_ms = [], [], [], []
    levels = collections.Counter()
    reasons = collections.Counter()
    certified = 0
    with_certificate = 0
    answered_frames = 0
    answered_in_window = 0
    unmatched = sum(1 for stamp in set(poses) | set(certificates) if stamp not in sent)
    level_names = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}
    for stamp, (index, send_time) in sent.items():
        if stamp not in certificates and stamp not in poses:
            continue
        answered_frames += 1
        arrivals = [t for t in (poses.get(stamp), certificates.get(stamp, (None,))[0]) if t is not None]
        if stamp in poses:
            pose_latencies.append(poses[stamp] - send_time)
        if stamp in poses and stamp in certificates:
            latency = max(arrivals) - send_time
            latencies.append(latency)
            if max(arrivals) <= send_end + 1.0 / rate_hz:
                answered_in_window += 1
        if stamp not in certificates:
            continue
        message = certificates[stamp][1]
        statuses = [s for s in message.status if s.name.endswith('detection 0')]
        if len(message.status) == 1 and statuses and 'certified' in status_values(statuses[0]):
            with_certificate += 1
        for status in message.status:
            level = level_names.get(int.from_bytes(status.level, 'little') if isinstance(status.level, bytes)
                                    else int(status.level), str(status.level))
            levels[level] += 1
            reasons[f'{level}: {status.message}'] += 1
            values = status_values(status)
            if values.get('certified') == 'true':
                certified += 1
            if 'solve_ms' in values:
                solve_ms.append(float(values['solve_ms']))
                if stamp in poses:
                    queueing_ms.append((max(arrivals) - send_time) * 1e3 - float(values['solve_ms']))
    answers = sorted(max(t for t in (poses.get(s), certificates.get(s, (None,))[0]) if t is not None)
                     for s in sent if s in poses or s in certificates)
    total = result['frames_sent']
    sending = result['send_elapsed_s']
    def counted(name):   # node totals over the timed run (the warm-up frame excluded)
        return final_health[name] - baseline[name] if final_health else None
    received = counted('frames_received')
    result.update({
        'frames_answered': answered_frames,
        'answered_fraction': answered_frames / total if total else None,
        # Output rate while the input runs: answers that arrived before the input stopped.
        'output_fps': answered_in_window / sending if sending > 0 else None,
        'output_fps_overall': (len(answers) - 1) / (answers[-1] - answers[0]) if len(answers) > 1 else None,
        'frames_received_by_node': received,
        # Sent but never delivered to the node's callback: best-effort DDS drops (the sensor-data QoS
        # keeps 5 samples), e.g. while the solver thread holds the GIL and the executor falls behind.
        'frames_not_received_by_node': (total - received) if received is not None else None,
        'frames_processed_by_node': counted('frames_processed'),
        'frames_dropped_by_node_queue': counted('frames_dropped'),
        # Node process CPU (all threads) per frame it processed while the input ran: the solve's
        # CPU cost, less inflated by the machine's load than the wall-clock solve_ms.
        'node_cpu_s_per_answered_frame': (result['node_cpu_s_while_sending'] / answered_in_window
                                          if answered_in_window else None),
        'messages_rejected': counted('messages_rejected'),
        'outputs_unmatched': unmatched,
        'latency_s': percentiles(latencies),
        'poses_latency_s': percentiles(pose_latencies),
        'solve_ms': percentiles(solve_ms),
        'queueing_and_transport_ms': percentiles(queueing_ms),
        'outputs_with_certificate': with_certificate,
        'certificates_on_every_output': answered_frames > 0 and with_certificate == answered_frames,
        'certified': certified,
        'certified_fraction': certified / answered_frames if answered_frames else None,
        'status_levels': dict(levels),
        'status_reasons': dict(reasons.most_common()),
        'node_health_final': final_health,
        'node_health_reports': len(health),
    })
    return result


def judge(run: dict) -> dict:
    checks = {
        'fps': run['output_fps'] is not None and run['output_fps'] >= TARGETS['fps'],
        'answered_fraction': run['answered_fraction'] is not None
        and run['answered_fraction'] >= TARGETS['answered_fraction'],
        'p99_latency_s': run['latency_s']['p99'] is not None and run['latency_s']['p99'] <= TARGETS['p99_latency_s'],
        'certificates_on_every_output': bool(run['certificates_on_every_output']),
    }
    return {'checks': checks, 'pass': all(checks.values())}


def _fmt(value, pattern):
    return '-' if value is None else pattern.format(value)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='8 s per rate instead of 20 s')
    parser.add_argument('--rates', type=float, nargs='+', default=[20.0, 30.0], help='input rates, Hz')
    parser.add_argument('--duration', type=float, default=None, help='seconds of input per rate')
    parser.add_argument('--timeout', type=float, default=None, help='hard timeout of the whole run, s')
    parser.add_argument('--output', type=Path, default=None, help='JSON path (default bench/results/node_rate.json)')
    parser.add_argument('--set', dest='settings', action='append', default=[], metavar='NAME=VALUE',
                        help='override a node parameter (YAML value), e.g. --set certify_evaluations=0')
    args = parser.parse_args(argv)
    duration = args.duration or (8.0 if args.quick else 20.0)
    hard_timeout = args.timeout or len(args.rates) * (duration + STARTUP_TIMEOUT_S + WARMUP_TIMEOUT_S
                                                       + DRAIN_TIMEOUT_S + 30.0)
    env = ros_environment()   # before rclpy.init()
    print(f'ROS_DOMAIN_ID={os.environ["ROS_DOMAIN_ID"]}, DDS profile {os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]}, '
          f'discovery {os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]}; hard timeout {hard_timeout:.0f} s', flush=True)

    current = {'node': None}

    def on_timeout():
        print(f'hard timeout ({hard_timeout:.0f} s): stopping the node and exiting', file=sys.stderr, flush=True)
        node = current['node']
        if node is not None and node.running():
            node.stop(timeout_s=5.0)
        os._exit(2)
    watchdog = threading.Timer(hard_timeout, on_timeout)
    watchdog.daemon = True
    watchdog.start()

    model, config, messages = make_messages(NUM_SCENES + 1, seed=2008)
    overrides = dict(model_files=[str(MODELS['car']), str(MODELS['human'])], input_type='polygon_stamped',
                     **INTRINSICS)
    for setting in args.settings:
        name, separator, value = setting.partition('=')
        if not separator or not name:
            parser.error(f'--set wants NAME=VALUE, got {setting!r}')
        overrides[name] = yaml.safe_load(value)
    shipped = yaml.safe_load(PARAMS_FILE.read_text())['/**']['ros__parameters']
    node_parameters = {**shipped, **overrides}
    report = {'machine': machine_info(), 'source': source_state(), 'quick': args.quick,
              'loadavg_at_start': list(os.getloadavg()),
              'targets': {**TARGETS, 'judged_at_rate_hz': TARGET_RATE_HZ, 'certificates_on_every_output': True},
              'node': {'command': 'python -m shape_estimator.node (source tree) --params-file config/params.yaml '
                                  '+ overrides', 'overrides': overrides,
                       'solver': node_parameters['solver'],
                       'certify_time_limit_s': node_parameters['certify_time_limit_s'],
                       'sdp_fallback': node_parameters.get('sdp_fallback', '(not a parameter)'),
                       'certify_evaluations': node_parameters.get('certify_evaluations', '(not a parameter)'),
                       'noise_bound': node_parameters['noise_bound'], 'queue_depth': node_parameters['queue_depth'],
                       'input_qos': node_parameters['input_qos']},
              'scene': {**SCENE, 'model': model.name, 'keypoints': len(model.keypoint_names),
                        'basis_shapes': int(model.shapes.shape[0]), 'distinct_scenes': NUM_SCENES},
              'runs': {}}

    import rclpy  # noqa: F401  (after the environment is set)
    peer = Peer()
    status = 0
    try:
        for rate in args.rates:
            print(f'--- {rate:g} Hz for {duration:g} s', flush=True)
            try:
                run = run_rate(peer, env, messages, rate, duration, overrides, current)
            except RuntimeError as error:
                print(f'run at {rate:g} Hz failed: {error}', file=sys.stderr, flush=True)
                report['runs'][f'{rate:g}_hz'] = {'rate_hz': rate, 'error': str(error)[-4000:]}
                status = 1
                continue
            run.update(judge(run))
            report['runs'][f'{rate:g}_hz'] = run
            print(f'    answered {run["frames_answered"]}/{run["frames_sent"]}, '
                  f'latency p50 {_fmt(run["latency_s"]["p50"], "{:.3f}")} s, '
                  f'solve p50 {_fmt(run["solve_ms"]["p50"], "{:.0f}")} ms, load {os.getloadavg()[0]:.2f}', flush=True)
    finally:
        peer.close()
        watchdog.cancel()
    report['loadavg_at_end'] = list(os.getloadavg())

    header = ['input', 'out fps', 'answered', 'not recvd', 'q-dropped', 'lat p50 s', 'p90', 'p99', 'max',
              'solve p50 ms', 'p99', 'wait p50 ms', 'node CPU', 'CPU s/frame', 'certified', 'cert on all', 'load 1m', 'result']
    rows = []
    for key, run in report['runs'].items():
        if 'error' in run:
            rows.append([key] + ['-'] * (len(header) - 2) + ['ERROR'])
            continue
        lat, solve = run['latency_s'], run['solve_ms']
        failed = [name for name, ok in run['checks'].items() if not ok]
        verdict = ('PASS' if run['pass'] else 'FAIL (' + ', '.join(failed) + ')') \
            if run['rate_hz'] == TARGET_RATE_HZ else ('meets targets' if run['pass'] else 'below targets (info)')
        rows.append([f'{run["rate_hz"]:g} Hz', _fmt(run['output_fps'], '{:.1f}'),
                     _fmt(run['answered_fraction'], '{:.1%}'), _fmt(run['frames_not_received_by_node'], '{:.0f}'),
                     _fmt(run['frames_dropped_by_node_queue'], '{:.0f}'),
                     _fmt(lat['p50'], '{:.3f}'), _fmt(lat['p90'], '{:.3f}'), _fmt(lat['p99'], '{:.3f}'),
                     _fmt(lat['max'], '{:.3f}'), _fmt(solve['p50'], '{:.0f}'), _fmt(solve['p99'], '{:.0f}'),
                     _fmt(run['queueing_and_transport_ms']['p50'], '{:.0f}'),
                     _fmt(run['node_cpu_utilisation_while_sending'], '{:.0%}'),
                     _fmt(run['node_cpu_s_per_answered_frame'], '{:.2f}'),
                     _fmt(run['certified_fraction'], '{:.0%}'), 'yes' if run['certificates_on_every_output'] else 'no',
                     f'{run["loadavg_end_of_sending"][0]:.2f}', verdict])
    print(format_table(header, rows))
    for key, run in report['runs'].items():
        if 'status_reasons' in run:
            print(f'{key} status reasons: ' + '; '.join(f'{r} x{n}' for r, n in run['status_reasons'].items()))
    judged = report['runs'].get(f'{TARGET_RATE_HZ:g}_hz')
    report['pass'] = bool(judged and judged.get('pass'))
    print(f'target (>= {TARGETS["fps"]:g} fps at {TARGET_RATE_HZ:g} Hz, >= {TARGETS["answered_fraction"]:.0%} '
          f'answered, p99 <= {TARGETS["p99_latency_s"]:.3f} s, certificates on every output): '
          f'{"PASS" if report["pass"] else "FAIL"}; load average {report["loadavg_at_end"]}')
    path = args.output or RESULTS_DIR / ('node_rate_quick.json' if args.quick else 'node_rate.json')
    print(f'wrote {write_json(path, report)}')
    return status


if __name__ == '__main__':
    sys.exit(main())
