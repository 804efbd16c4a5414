"""The demo (``make demo``): synthesize, replay into the node, record, evaluate, report.

    python -m shape_estimator.cli.demo_pipeline [--output-dir out/demo] [--trajectory mixed] [--cars 3]
                                                [--duration 20] [--rate 10] [--outlier-rate 0.2]
                                                [--background-certify-evaluations 150]
    python -m shape_estimator.cli.demo_pipeline --sweep [--frames-per-rate 5] [--rate 0.5]
                                                [--outlier-rates 0,0.1,...,0.7] [--depth 25]

1. ``shape-bag synth``: from the shipped car model (config/models/car.yaml), a perspective camera
   1.5 m above the road, 1 px noise. By default a smooth stream (``--trajectory``): ``--cars``
   cars driving past the camera (each slot's next car enters when the last one left; keypoints
   appear and disappear with the pose), ``--duration`` seconds at ``--rate`` Hz with
   ``--outlier-rate`` outliers per car and frame. With ``--sweep``: independent views of a car
   ``--depth`` m away sweeping the outlier rates 0, 10, ..., 70 %, ``--frames-per-rate`` frames
   each, at ``--rate`` Hz (default 0.5);
2. the node (``python -m shape_estimator.node``) as its own process, PointCloud2 input,
   intrinsics from camera_info (and as parameters for the first frame), tracking on, the
   default queue (depth 1: frames arriving while the solver processes are busy replace the one
   waiting, and are counted as dropped); for a stream, certificates beside the estimates
   (``background_certify_evaluations``, recorded from ~/certified);
3. ``shape-bag play`` of the bag into it and ``shape-bag record`` of the inputs, the ground
   truth and the node's outputs (this process, over DDS on loopback only: the Fast DDS profile
   config/fastdds_localhost.xml and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST);
4. ``shape-eval`` of the recording; the summary is printed (per frame, and for a stream per
   track: each true car's frames certified, the gaps between its certificates, its track ids
   and identity switches, its fused shape), the report (Markdown, JSON, CSV, plots) written
   under the output directory.

The play rate is the recorded one: with a solver slower than the frame period the node drops
frames, and the report says so (missing frames, dropped by the node). Everything is written
under ``--output-dir`` (out/demo in the repository, ignored by git), replaced on each run.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from ..bag import bag_info
from ..problem import ProblemError
from ..resources import resolve_share_path
from ..solvers import SOLVERS
from . import bag as bag_cli
from . import evaluate as evaluate_cli
from .common import InputError, run, stop_process

NODE = '/shape_estimator'
DDS_PROFILE = 'config/fastdds_localhost.xml'
MODEL = 'config/models/car.yaml'
DEMO_DOMAIN_RANGE = (70, 99)
DISCOVERY_TIMEOUT_S = 60.0
HEALTH_WAIT_S = 1.5            # the node reports health once a second: wait for one more report
OUTPUT_TYPES = {f'{NODE}/poses': 'geometry_msgs/msg/PoseArray',
                f'{NODE}/coefficients': 'std_msgs/msg/Float64MultiArray',
                f'{NODE}/certificates': 'diagnostic_msgs/msg/DiagnosticArray',
                f'{NODE}/estimates': 'shape_estimator_msgs/msg/ShapeEstimateArray',   # what shape-eval reads first
                '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
CERTIFIED_TYPES = {f'{NODE}/certified': 'shape_estimator_msgs/msg/ShapeEstimateArray'}   # background certificates
STREAM_RATE_HZ, SWEEP_RATE_HZ = 10.0, 0.5


def loopback_environment() -> dict:
    """Keep DDS on this machine (unless the caller configured it): the loopback Fast DDS
    profile, LOCALHOST discovery and a private domain id. Set before rclpy starts."""
    profile = resolve_share_path(DDS_PROFILE)
    os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(profile))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    low, high = DEMO_DOMAIN_RANGE
    os.environ.setdefault('ROS_DOMAIN_ID', str(low + os.getpid() % (high - low + 1)))
    os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    return dict(os.environ)


class NodeLauncher:
    """The estimator node as a child process (its output in a log file), stopped by SIGINT
    (then SIGTERM, SIGKILL if it does not exit)."""

    def __init__(self, parameters: dict, log_path: Path):
        self.args = [sys.executable, '-m', 'shape_estimator.node', '--ros-args']
        for name, value in parameters.items():
            self.args += ['-p', f'{name}:={value}']
        self.log_path = log_path
        self.process = None

    def start(self) -> 'NodeLauncher':
        environment = loopback_environment()
        # The child imports the same shape_estimator as this process (source tree or installed).
        package_root = str(Path(__file__).resolve().parents[2])
        environment['PYTHONPATH'] = os.pathsep.join([package_root] + [p for p in
                                                    environment.get('PYTHONPATH', '').split(os.pathsep) if p])
        environment['PYTHONUNBUFFERED'] = '1'
        self._log = open(self.log_path, 'wb')
        self.process = subprocess.Popen(self.args, env=environment, stdout=self._log, stderr=subprocess.STDOUT)
        return self

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def log_tail(self, lines: int = 20) -> str:
        text = self.log_path.read_text(errors='replace') if self.log_path.exists() else ''
        return '\n'.join(text.splitlines()[-lines:])

    def stop(self, timeout_s: float = 15.0) -> int:
        if self.process is None:
            return 0
        code = stop_process(self.process, timeout_s=timeout_s)
        self._log.close()
        return code


def parse_args(argv):
    parser = argparse.ArgumentParser(prog='demo_pipeline', description=__doc__.split('\n\n')[0])
    parser.add_argument('--output-dir', default='out/demo', help='everything goes here (replaced each run)')
    parser.add_argument('--rate', type=float, default=None,
                        help=f'frames per second played (default {STREAM_RATE_HZ:g}; --sweep: {SWEEP_RATE_HZ:g})')
    stream = parser.add_argument_group('the stream (default)')
    stream.add_argument('--trajectory', default='mixed', choices=bag_cli.STREAM_TRAJECTORIES,
                        help='how the cars drive (default mixed: each car passes, turns or stops and goes)')
    stream.add_argument('--cars', type=int, default=3, help='cars on the road at a time (default 3)')
    stream.add_argument('--duration', type=float, default=20.0, help='seconds of stream (default 20)')
    stream.add_argument('--outlier-rate', type=float, default=0.2,
                        help='share of each detection\'s keypoints replaced by outliers (default 0.2)')
    stream.add_argument('--background-certify-evaluations', type=int, default=150,
                        help='the node\'s certificate search budget beside the estimates, recorded from '
                             '~/certified (default 150; 0: off)')
    sweep = parser.add_argument_group('--sweep: independent views sweeping the outlier rate')
    sweep.add_argument('--sweep', action='store_true', help='independent views instead of a stream')
    sweep.add_argument('--frames-per-rate', type=int, default=5, help='frames per outlier rate (default 5)')
    sweep.add_argument('--outlier-rates', default='0,0.1,0.2,0.3,0.4,0.5,0.6,0.7')
    sweep.add_argument('--depth', type=float, default=25.0, help='car distance in metres (default 25)')
    parser.add_argument('--solver', default='shape_sharp', choices=sorted(SOLVERS))
    parser.add_argument('--noise-bound', type=float, default=10.0, help='inlier bound in pixels (default 10)')
    parser.add_argument('--certify-time-limit', type=float, default=0.3,
                        help='SCS time budget per SDP solve in seconds (default 0.3); not certified in time is WARN')
    parser.add_argument('--noise-px', type=float, default=1.0)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--queue-depth', type=int, default=1, help="the node's input queue (default 1)")
    parser.add_argument('--drain-timeout', type=float, default=120.0,
                        help='after the last frame, wait at most this long for the node to finish (seconds)')
    args = parser.parse_args(argv)
    if args.rate is None:
        args.rate = SWEEP_RATE_HZ if args.sweep else STREAM_RATE_HZ
    return args


def background_evaluations(args) -> int:
    """The node's background certificate budget: the stream's option; off for the sweep's
    independent views (no track lives long enough)."""
    return 0 if args.sweep else max(int(args.background_certify_evaluations), 0)


def stage(message: str) -> float:
    print(f'==> {message}', flush=True)
    return time.monotonic()


class NodeHealth:
    """The node's own counts, from its health reports on /diagnostics."""

    def __init__(self, peer):
        from diagnostic_msgs.msg import DiagnosticArray
        self.processed = self.dropped = self.rejected = self.failed = 0
        peer.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)

    def _on_diagnostics(self, message) -> None:
        for status in message.status:
            if status.name == f'{NODE}: health':
                values = {kv.key: kv.value for kv in status.values}
                self.processed = int(values.get('frames_processed', 0))
                self.dropped = int(values.get('frames_dropped', 0))
                self.rejected = int(values.get('messages_rejected', 0))
                self.failed = int(values.get('frames_failed', 0))

    @property
    def accounted(self) -> int:
        """Frames the node has finished with: estimated, dropped, rejected or failed."""
        return self.processed + self.dropped + self.rejected + self.failed


def spin(executor) -> None:
    from rclpy.executors import ExternalShutdownException
    try:
        executor.spin()
    except (ExternalShutdownException, KeyboardInterrupt):
        pass


def replay_and_record(input_bag: Path, recorded_bag: Path, frames: int, intrinsics, args, log_path: Path) -> dict:
    """Start the node, play the bag into it while recording inputs and outputs, stop the node."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from ..bag import BagWriter

    # Intrinsics: from camera_info, and the same values as parameters for the first frame (the
    # node subscribes to camera_info best effort, as camera drivers publish it, so the very
    # first one can be lost on a new connection).
    parameters = {'input_type': 'point_cloud2', 'input_qos': 'reliable', 'use_camera_info': 'true',
                  'fx': intrinsics.fx, 'fy': intrinsics.fy, 'cx': intrinsics.cx, 'cy': intrinsics.cy,
                  'categories': '[car]', 'model_files': f'[{MODEL}]', 'default_category': 'car',
                  'solver': args.solver, 'noise_bound': float(args.noise_bound), 'queue_depth': args.queue_depth,
                  'certify_time_limit_s': float(args.certify_time_limit)}
    output_types = dict(OUTPUT_TYPES)
    if background_evaluations(args):
        parameters['background_certify_evaluations'] = background_evaluations(args)
        output_types.update(CERTIFIED_TYPES)
    node = NodeLauncher(parameters, log_path).start()
    loopback_environment()
    rclpy.init()
    peer = rclpy.create_node('shape_estimator_demo')
    executor = SingleThreadedExecutor()
    executor.add_node(peer)
    spinner = threading.Thread(target=spin, args=(executor,), daemon=True)
    spinner.start()
    certificates = f'{NODE}/certificates'
    result = {}
    try:
        input_types = {topic: info.msgtype for topic, info in bag_info(input_bag).topics.items()}
        with BagWriter(recorded_bag) as writer:
            recorder = bag_cli.Recorder(peer, writer, types={**input_types, **output_types}, log=False)
            player = bag_cli.Player(peer, input_bag)
            needed = {topic: 1 for topic in input_types}
            needed['/keypoints'] = needed['/camera_info'] = 2        # the node and the recorder
            started = time.monotonic()
            while not (player.wait_for_subscribers(needed, timeout_s=0.5)
                       and all(recorder.subscriptions[t].get_publisher_count() >= 1 for t in output_types
                               if t != '/diagnostics')):
                if not node.running():
                    raise InputError(f'the node exited (status {node.process.returncode}):\n{node.log_tail()}')
                if time.monotonic() - started > DISCOVERY_TIMEOUT_S:
                    raise InputError(f'the node did not connect within {DISCOVERY_TIMEOUT_S:.0f} s:\n{node.log_tail()}')
            print(f'    node up and connected in {time.monotonic() - started:.1f} s', flush=True)

            health = NodeHealth(peer)
            finished = {}

            def play():
                finished['counts'] = player.play()
                finished['seconds'] = time.monotonic() - play_started

            thread = threading.Thread(target=play, daemon=True)
            play_started = time.monotonic()
            thread.start()
            bar = bag_cli.Progress(frames, 'frames done (estimated or dropped)')
            done = 0
            while True:
                # Done when the node has answered or dropped every frame, by its own count
                # (so that its last health report, recorded too, covers the whole run).
                accounted = max(health.accounted, recorder.counts[certificates])
                if accounted > done:
                    certified = (f', {recorder.counts[f"{NODE}/certified"]} background certificates'
                                 if f'{NODE}/certified' in output_types else '')
                    bar.update(accounted - done, note=f'{recorder.counts[certificates]} estimated, '
                                                      f'{health.dropped} dropped{certified}')
                    done = accounted
                if health.accounted >= frames:
                    break
                if 'seconds' in finished and time.monotonic() - play_started - finished['seconds'] > args.drain_timeout:
                    print(f'    the node did not finish within --drain-timeout {args.drain_timeout:g} s after '
                          'the last frame; evaluating what it answered', flush=True)
                    break
                if not node.running():
                    raise InputError(f'the node exited (status {node.process.returncode}):\n{node.log_tail()}')
                if not peer.context.ok():
                    raise InputError('interrupted')
                time.sleep(0.2)
            thread.join()
            result['play_s'] = finished['seconds']
            result['played'] = finished['counts']
            time.sleep(HEALTH_WAIT_S)
            result['recorded'] = recorder.close()
    finally:
        executor.shutdown(timeout_sec=5.0)
        spinner.join(5.0)
        peer.destroy_node()
        rclpy.try_shutdown()
        result['node_exit'] = node.stop()
    return result


def synthesize(input_bag: Path, args) -> dict:
    """The demo's input bag: the stream, or with --sweep the independent views."""
    if args.sweep:
        rates = bag_cli.parse_rates(args.outlier_rates)
        start = stage(f'synthesizing {len(rates)} outlier rates x {args.frames_per_rate} independent views of the '
                      f'car model at {args.rate:g} Hz -> {input_bag}')
        summary = bag_cli.synthesize(input_bag, model_file=MODEL, outlier_rates=rates,
                                     frames_per_rate=args.frames_per_rate, rate_hz=args.rate, seed=args.seed,
                                     camera='perspective', rotation='road', depth=args.depth, noise_px=args.noise_px)
        print(f'    {summary["frames"]} frames, {summary["duration_s"]:.0f} s of data '
              f'({time.monotonic() - start:.1f} s)', flush=True)
        return summary
    start = stage(f'synthesizing a {args.duration:g} s stream of {args.cars} car slots ({args.trajectory}) at '
                  f'{args.rate:g} Hz, {100 * args.outlier_rate:.0f} % outliers -> {input_bag}')
    try:
        summary = bag_cli.synthesize_stream(input_bag, model_file=MODEL, seed=args.seed, trajectory=args.trajectory,
                                            duration_s=args.duration, rate_hz=args.rate, cars=args.cars,
                                            outlier_rate=args.outlier_rate, noise_px=args.noise_px)
    except ProblemError as error:
        option = bag_cli.STREAM_OPTIONS.get(error.field, '--' + error.field.replace('_', '-'))
        raise InputError(f'{option}: {error}') from None
    print(f'    {summary["frames"]} frames, {summary["detections"]} detections of {summary["cars"]} cars, '
          f'{summary["duration_s"]:.0f} s of data ({time.monotonic() - start:.1f} s)', flush=True)
    return summary


def main_unchecked(argv=None) -> int:
    args = parse_args(argv)
    if args.frames_per_rate < 1:
        raise InputError('--frames-per-rate: must be >= 1')
    output = Path(args.output_dir)
    total_start = time.monotonic()
    for name in ('input', 'recorded', 'report'):
        path = output / name
        if path.exists():
            shutil.rmtree(path)
    output.mkdir(parents=True, exist_ok=True)
    input_bag, recorded_bag, report_dir = output / 'input', output / 'recorded', output / 'report'

    summary = synthesize(input_bag, args)
    frames = summary['frames']
    background = background_evaluations(args)
    start = stage(f'starting the node ({args.solver}, noise bound {args.noise_bound:g} px'
                  + (f', background certificates with {background} evaluations' if background else '')
                  + f'), playing the bag into it and recording into {recorded_bag}')
    live = replay_and_record(input_bag, recorded_bag, frames, summary['intrinsics'], args, output / 'node.log')
    recorded = live['recorded']
    print(f'    played {sum(live["played"].values())} messages in {live["play_s"]:.0f} s; recorded '
          f'{recorded.get(f"{NODE}/certificates", 0)} outputs for {frames} frames'
          + (f', {recorded.get(f"{NODE}/certified", 0)} background certificates' if background else '')
          + f' (node exit status {live["node_exit"]}, log {output / "node.log"}) ({time.monotonic() - start:.0f} s)',
          flush=True)

    start = stage('evaluating the recording')
    eval_args = evaluate_cli.parse_args([str(recorded_bag), '--report-dir', str(report_dir), '--quiet'])
    evaluation = evaluate_cli.evaluate_bags(eval_args, show_progress=False)
    from ..evaluation import markdown_summary, write_report
    written = write_report(evaluation, report_dir)
    print(f'    ({time.monotonic() - start:.1f} s)\n', flush=True)
    print(markdown_summary(evaluation, report_dir))
    print(f'Demo finished in {time.monotonic() - total_start:.0f} s.')
    print(f'Report:  {written["markdown"]}\nJSON:    {written["json"]}\nCSV:     {written["csv"]}'
          + (f' (per detection), {written["tracks_csv"]} (per car)' if 'tracks_csv' in written else ''))
    plots = [written[name] for name in ('errors_plot', 'latency_plot', 'certified_plot', 'tracks_plot')
             if name in written]
    print('Plots:   ' + '\n         '.join(map(str, plots)))
    print(f'Bags:    {input_bag} (synthesized), {recorded_bag} (inputs, truth and node outputs)')
    return 0


def main(argv=None) -> int:
    return run(main_unchecked, argv)


if __name__ == '__main__':
    sys.exit(main())
