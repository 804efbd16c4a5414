"""ROS 2 node: keypoints in; pose, shape coefficients and certificate out.

Wiring only: msg_adapters turn messages into frames and results into messages,
shape_estimator.pipeline does the estimation. The subscription callback converts and
enqueues (a bounded deque of ``queue_depth`` that keeps the newest frames and counts what it
drops); one worker thread solves, so the executor is never blocked by a solve. With
``solver_processes`` > 0 that thread hands frames to as many worker processes
(shape_estimator.parallel) and publishes their results in arrival order of the frames.
Parameters are validated in an on-set-parameters callback that builds the new pipeline before
accepting; the worker picks it up at its next frame. See README.md, "The ROS 2 node".
"""
from __future__ import annotations

import collections
import concurrent.futures
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from msg_adapters import estimates as estimate_messages
from msg_adapters import typed as typed_messages
from msg_adapters.camera_info import intrinsics_from_camera_info
from msg_adapters.keypoints import INPUT_TYPES, frame_from_message, message_type, stamp_to_ns
from shape_estimator.camera import Intrinsics
from shape_estimator.detections import DetectionError
from shape_estimator.parallel import ProcessPool
from shape_estimator.pipeline import (COEFFICIENT_OUTPUTS, SCORE_TO_WEIGHT, EstimationPipeline, PipelineConfig,
                                      load_models)
from shape_estimator.problem import ProblemError
from shape_estimator.solvers import SOLVERS

NODE_NAME = 'shape_estimator'
INPUT_QOS = ('best_effort', 'reliable')
LATENCY_WINDOW = 200       # frames over which the health report's percentiles are taken
LEVEL_NAMES = {estimate_messages.OK: 'ok', estimate_messages.WARN: 'warn', estimate_messages.ERROR: 'error'}


def _floating(description, low, high, default, read_only=False):
    return default, ParameterDescriptor(description=description, read_only=read_only,
                                        floating_point_range=[FloatingPointRange(from_value=float(low),
                                                                                 to_value=float(high), step=0.0)])


def _integer(description, low, high, default, read_only=False):
    return default, ParameterDescriptor(description=description, read_only=read_only,
                                        integer_range=[IntegerRange(from_value=int(low), to_value=int(high), step=1)])


def _plain(description, default, read_only=False):
    return default, ParameterDescriptor(description=description, read_only=read_only)


# name -> (default, descriptor). The table in README.md ("The ROS 2 node") lists the same parameters.
PARAMETERS = {
    'input_type': _plain(f'Keypoint message type: {", ".join(INPUT_TYPES)}.', 'float32_multi_array', True),
    'input_qos': _plain('Keypoint subscription reliability: best_effort (sensor data, talks to any '
                        'publisher) or reliable.', 'best_effort', True),
    'categories': _plain('Object categories; PointCloud2 category field indexes this list.', ['car', 'human']),
    'model_files': _plain('One model file per category (.yaml or .npz), absolute or relative to the '
                          'package share directory.', ['config/models/car.yaml', 'config/models/human.yaml']),
    'default_category': _plain('Category of Float32MultiArray and PolygonStamped detections.', 'car'),
    'solver': _plain(f'Solver: {", ".join(SOLVERS)}.', 'shape_sharp'),
    'noise_bound': _floating('Largest inlier reprojection error in pixels (robust solvers: shape_sharp, '
                             'robust_altern, bnb_l1).', 0.01, 1e4, 10.0),
    'alpha': _floating('Lasso weight on the shape coefficients, eq. (11).', 0.0, 1e9, 0.0),
    'gap_tolerance': _floating('Largest relative duality gap, eq. (24), that counts as certified.', 1e-12, 0.5, 1e-3),
    'certify_time_limit_s': _floating('Time budget of each SDP solve of Shape* / Shape# (SCS) and of a branch '
                                      'and bound (bnb_l1, bnb_l2); an estimate whose certificate is not reached '
                                      'in time is published as WARN. 0 = none (bnb: its own 10 s).',
                                      0.0, 3600.0, 1.0),
    'sdp_fallback': _plain('Solve the SDP (SCS, within certify_time_limit_s) when the dual certificate search '
                           'does not certify the estimate. false: publish it uncertified (WARN) at once, for '
                           'bounded latency.', False),
    'certify_evaluations': _integer('Spectra (about 4 ms each for the car) of the dual certificate search '
                                    'started from the trivial certificate, which nearly collinear exemplar '
                                    'models (car, human) need to certify: 150 certifies about a third of '
                                    'car frames at about 2.6 frames/s (2 solver processes); 0 (default) '
                                    'publishes them uncertified at once (about 20 frames/s).', 0, 100000, 0),
    'score_threshold': _floating('Keypoints with score <= threshold get weight 0.', 0.0, 1.0, 0.0),
    'score_to_weight': _plain(f'Score -> weight mapping: {", ".join(SCORE_TO_WEIGHT)}.', 'binary'),
    'min_visible_keypoints': _integer('Fewest weighted keypoints to attempt a solve; 0 = the least that '
                                      'determines the unknowns, max(3, ceil((K + 5) / 2)).', 0, 10000, 0),
    'coefficient_output': _plain(f'Published coefficients: {" or ".join(COEFFICIENT_OUTPUTS)}.', 'normalized'),
    'queue_depth': _integer('Frames waiting for the solver; when full the oldest is dropped.', 1, 1000, 1),
    'solver_processes': _integer('Worker processes that solve frames in parallel (results are published in '
                                 'the order the frames came); 0 = solve in the node process. The solvers hold '
                                 'the GIL, so threads would not help: one process per core.', 0, 64, 2, True),
    'max_detections': _integer('Messages with more detections are rejected.', 1, 10000, 32),
    'max_pixel_coordinate': _floating('Keypoints with |u| or |v| above this (pixels) are rejected.', 1.0, 1e12, 1e5),
    'fx': _floating('Focal length x (pixels); fx, fy > 0 enable metric poses without CameraInfo.', 0.0, 1e7, 0.0),
    'fy': _floating('Focal length y (pixels).', 0.0, 1e7, 0.0),
    'cx': _floating('Principal point x (pixels).', -1e7, 1e7, 0.0),
    'cy': _floating('Principal point y (pixels).', -1e7, 1e7, 0.0),
    'use_camera_info': _plain('Subscribe to camera_info; its intrinsics override fx, fy, cx, cy.', False, True),
    'publish_markers': _plain('Publish ~/markers.', True),
    'marker_scale': _floating('Keypoint sphere diameter in pose units (metres with intrinsics, else pixels).',
                              1e-6, 1e6, 0.05),
    'diagnostics_period_s': _floating('Period of the health report on /diagnostics.', 0.1, 3600.0, 1.0, True),
    'log_throttle_s': _floating('Least time between two log lines about bad input.', 0.0, 3600.0, 5.0),
    'debug_solve_delay_s': _floating('Test aid: sleep this long before each frame to emulate a slow solver.',
                                     0.0, 60.0, 0.0),
}
# Parameters that shape the pipeline (a change rebuilds it, re-using what it can).
PIPELINE_PARAMETERS = ('solver', 'noise_bound', 'alpha', 'gap_tolerance', 'certify_time_limit_s', 'sdp_fallback',
                       'certify_evaluations',
                       'score_threshold', 'score_to_weight',
                       'min_visible_keypoints', 'coefficient_output', 'max_pixel_coordinate')


@dataclass(frozen=True)
class PendingFrame:
    frame: object            # shape_estimator.detections.Frame
    stamp_ns: int            # header stamp, or the node clock at reception when there is none
    received: float          # time.monotonic() at reception


class Health:
    """Counters and latency windows for the /diagnostics report (thread-safe)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.received = self.rejected = self.processed = self.dropped = 0
        self.detections = collections.Counter()      # 'ok', 'warn', 'error'
        self.latency_ms = collections.deque(maxlen=LATENCY_WINDOW)
        self.process_ms = collections.deque(maxlen=LATENCY_WINDOW)
        self._last = (time.monotonic(), 0, 0, 0)

    def report(self) -> tuple[dict, int]:
        """(values, frames dropped since the last report)."""
        now = time.monotonic()
        with self.lock:
            then, received, processed, dropped = self._last
            elapsed = max(now - then, 1e-9)
            latency = np.array(self.latency_ms)
            process = np.array(self.process_ms)
            values = {
                'input_rate_hz': (self.received - received) / elapsed,
                'processed_rate_hz': (self.processed - processed) / elapsed,
                'dropped_rate_hz': (self.dropped - dropped) / elapsed,
                'frames_received': self.received,
                'frames_processed': self.processed,
                'frames_dropped': self.dropped,
                'messages_rejected': self.rejected,
                'detections_ok': self.detections['ok'],
                'detections_warn': self.detections['warn'],
                'detections_error': self.detections['error'],
            }
            for name, window in (('latency', latency), ('process', process)):
                for q in (50, 90, 99):
                    values[f'{name}_p{q}_ms'] = float(np.percentile(window, q)) if window.size else float('nan')
            values['latency_max_ms'] = float(latency.max()) if latency.size else float('nan')
            dropped_now = self.dropped - dropped
            self._last = (now, self.received, self.processed, self.dropped)
        return values, dropped_now


class ShapeEstimatorNode(Node):
    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, descriptor) in PARAMETERS.items():
            self.declare_parameter(name, default, descriptor)
        self._values = {name: self.get_parameter(name).value for name in PARAMETERS}
        self._input_type = self._values['input_type']
        message_class = message_type(self._input_type)            # DetectionError for a bad input_type
        if self._values['input_qos'] not in INPUT_QOS:
            raise ProblemError('input_qos', f'must be one of {INPUT_QOS}, got {self._values["input_qos"]!r}')
        self._camera_intrinsics = None                            # from CameraInfo, when subscribed
        self._pipeline = self._build_pipeline(self._values, None)
        # Worker processes start before the subscription exists: no input waits for them.
        self._pool = None
        if self._values['solver_processes'] > 0:
            self._pool = ProcessPool(self._values['solver_processes'])
            self._pool.warm_up()
            concurrent.futures.wait(self._pool.prime(self._pipeline))
        self._lock = threading.Condition()                        # guards the queue and the pipeline swap
        self._frames = collections.deque(maxlen=self._values['queue_depth'])
        self._publish_lock = threading.Lock()
        self._health = Health()
        self._stop = threading.Event()
        self._name_prefix = self.get_fully_qualified_name()

        self._poses = self.create_publisher(PoseArray, '~/poses', 10)
        self._coefficients = self.create_publisher(Float64MultiArray, '~/coefficients', 10)
        self._certificates = self.create_publisher(DiagnosticArray, '~/certificates', 10)
        self._markers = self.create_publisher(MarkerArray, '~/markers', 10)
        self._estimates = self.create_publisher(typed_messages.message_type(), '~/estimates', 10)
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        input_qos = qos_profile_sensor_data if self._values['input_qos'] == 'best_effort' else QoSProfile(depth=10)
        self._subscription = self.create_subscription(message_class, 'keypoints', self._on_keypoints, input_qos)
        if self._values['use_camera_info']:
            self._camera_subscription = self.create_subscription(CameraInfo, 'camera_info', self._on_camera_info,
                                                                 qos_profile_sensor_data)
        self._timer = self.create_timer(self._values['diagnostics_period_s'], self._publish_health)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        # SIGINT/SIGTERM shut the context down: stop publishing and solving at once.
        self.context.on_shutdown(self._stop.set)
        work = self._work if self._pool is None else self._work_in_processes
        self._worker = threading.Thread(target=work, name='shape_estimator_worker', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f'{self._input_type} on {self._subscription.topic_name}, solver {self._values["solver"]}, '
            f'categories {", ".join(self._values["categories"])}, '
            f'{"metric" if self._pipeline.config.intrinsics else "image-plane"} poses')

    # ------------------------------------------------------------------ configuration
    def _intrinsics(self, values) -> Intrinsics | None:
        if self._camera_intrinsics is not None:
            return self._camera_intrinsics
        if values['fx'] > 0 and values['fy'] > 0:
            return Intrinsics(values['fx'], values['fy'], values['cx'], values['cy'])
        return None

    def _build_pipeline(self, values, previous: EstimationPipeline | None) -> EstimationPipeline:
        """Validate a full set of parameter values and build the pipeline they describe."""
        categories, files = list(values['categories']), list(values['model_files'])
        if previous is not None and categories == list(self._values['categories']) \
                and files == list(self._values['model_files']):
            models = previous.models
        else:
            models = load_models(categories, files)
        if values['default_category'] not in models:
            raise ProblemError('default_category', f'{values["default_category"]!r} is not in categories '
                               f'({", ".join(categories)})')
        config = PipelineConfig(intrinsics=self._intrinsics(values),
                                **{name: values[name] for name in PIPELINE_PARAMETERS})
        return EstimationPipeline(models, config, previous)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        values = dict(self._values)
        values.update({parameter.name: parameter.value for parameter in parameters})
        try:
            pipeline = self._build_pipeline(values, self._pipeline)
        except (ProblemError, DetectionError, OSError) as error:   # ModelError and ResourceError included
            self.get_logger().warning(f'parameter change refused: {error}')
            return SetParametersResult(successful=False, reason=str(error))
        if self._pool is not None:
            self._pool.prime(pipeline)       # the workers build it now, not on the next frames
        with self._lock:
            self._pipeline = pipeline
            if values['queue_depth'] != self._frames.maxlen:
                self._frames = collections.deque(self._frames, maxlen=values['queue_depth'])
            self._values = values
        changed = ', '.join(f'{p.name}={p.value}' for p in parameters)
        self.get_logger().info(f'parameters changed ({changed}); applies from the next frame')
        return SetParametersResult(successful=True)

    def _on_camera_info(self, message: CameraInfo):
        try:
            intrinsics = intrinsics_from_camera_info(message)
        except ProblemError as error:
            self.get_logger().error(f'ignoring camera_info: {error}',
                                    throttle_duration_sec=self._values['log_throttle_s'])
            return
        if intrinsics == self._camera_intrinsics:
            return
        try:
            pipeline = self._pipeline.reconfigured(intrinsics=intrinsics)
        except ProblemError as error:   # e.g. a solver refusing the new aspect ratio
            self.get_logger().error(f'ignoring camera_info: {error}', throttle_duration_sec=self._values['log_throttle_s'])
            return
        if self._pool is not None:
            self._pool.prime(pipeline)
        with self._lock:
            self._camera_intrinsics = intrinsics
            self._pipeline = pipeline
        self.get_logger().info(f'intrinsics from camera_info: {intrinsics}')

    # ------------------------------------------------------------------ input
    def _on_keypoints(self, message):
        received = time.monotonic()
        now_ns = self.get_clock().now().nanoseconds
        header = getattr(message, 'header', None)
        stamp_ns = stamp_to_ns(header.stamp) if header is not None else now_ns
        with self._health.lock:
            self._health.received += 1
        values = self._values
        try:
            frame = frame_from_message(self._input_type, message, values['categories'], values['default_category'],
                                       values['max_detections'])
        except Exception as error:   # DetectionError, and anything a hostile message provokes
            reason = str(error) if isinstance(error, DetectionError) else f'{type(error).__name__}: {error}'
            self._reject(reason, stamp_ns, header.frame_id if header is not None else '')
            return
        with self._lock:
            if len(self._frames) == self._frames.maxlen:
                with self._health.lock:
                    self._health.dropped += 1
            self._frames.append(PendingFrame(frame, stamp_ns, received))
            self._lock.notify()

    def _reject(self, reason: str, stamp_ns: int, frame_id: str):
        with self._health.lock:
            self._health.rejected += 1
        self.get_logger().warning(f'rejected {self._input_type} message: {reason}',
                                  throttle_duration_sec=self._values['log_throttle_s'])
        self._publish(self._certificates, estimate_messages.rejected_frame_message(
            reason, stamp_ns, frame_id, self._name_prefix, self._input_type))

    # ------------------------------------------------------------------ worker
    def _work(self):
        while not self._stop.is_set():
            with self._lock:
                while not self._frames and not self._stop.is_set():
                    self._lock.wait(0.2)
                if self._stop.is_set():
                    return
                pending = self._frames.popleft()
                pipeline = self._pipeline
                values = self._values
            if values['debug_solve_delay_s'] > 0 and self._stop.wait(values['debug_solve_delay_s']):
                return
            try:
                result = pipeline.process(pending.frame)
                self._publish_result(result, pending, pipeline, values)
            except Exception as error:   # keep serving; the next frame may be fine
                self.get_logger().error(f'frame failed: {type(error).__name__}: {error}',
                                        throttle_duration_sec=values['log_throttle_s'])

    def _work_in_processes(self):
        """Keep up to solver_processes frames in the worker processes; publish the oldest as soon
        as it is done (frames stay in order: a consumer sees increasing stamps)."""
        in_flight = collections.deque()      # (future, pending, pipeline, values), oldest first

        def wake(_future):
            with self._lock:
                self._lock.notify_all()

        while True:
            with self._lock:
                while not (self._stop.is_set() or (in_flight and in_flight[0][0].done())
                           or (self._frames and len(in_flight) < self._pool.processes)):
                    self._lock.wait(0.2)
                if self._stop.is_set():
                    break
                while self._frames and len(in_flight) < self._pool.processes:
                    pending, pipeline, values = self._frames.popleft(), self._pipeline, self._values
                    future = self._pool.submit(pipeline, pending.frame, values['debug_solve_delay_s'])
                    in_flight.append((future, pending, pipeline, values))
                    future.add_done_callback(wake)
            while in_flight and in_flight[0][0].done():
                future, pending, pipeline, values = in_flight.popleft()
                try:
                    self._publish_result(future.result(), pending, pipeline, values)
                except concurrent.futures.process.BrokenProcessPool as error:
                    self.get_logger().error(f'a solver process died ({error}); starting new ones')
                    for other in in_flight:
                        other[0].cancel()
                    in_flight.clear()
                    self._pool.restart()
                except Exception as error:   # keep serving; the next frame may be fine
                    self.get_logger().error(f'frame failed: {type(error).__name__}: {error}',
                                            throttle_duration_sec=values['log_throttle_s'])
        for future, *_ in in_flight:
            future.cancel()

    def _publish_result(self, result, pending: PendingFrame, pipeline: EstimationPipeline, values):
        stamp_ns = pending.stamp_ns
        errors = [r for r in result.results if not r.ok]
        if errors:
            self.get_logger().warning(f'{len(errors)} of {len(result.results)} detections rejected; first: '
                                      f'detection {errors[0].index}: {errors[0].error}',
                                      throttle_duration_sec=values['log_throttle_s'])
        num_coefficients = max(model.shapes.shape[0] for model in pipeline.models.values())
        self._publish(self._poses, estimate_messages.poses_message(result, stamp_ns))
        self._publish(self._coefficients, estimate_messages.coefficients_message(result, num_coefficients))
        self._publish(self._certificates, estimate_messages.certificates_message(result, stamp_ns, self._name_prefix))
        self._publish(self._estimates, typed_messages.estimates_message(result, stamp_ns,
                                                                        values['coefficient_output']))
        if values['publish_markers']:
            edges = {category: model.edges for category, model in pipeline.models.items()}
            self._publish(self._markers, estimate_messages.markers_message(result, stamp_ns, edges,
                                                                           values['marker_scale']))
        latency_ms = (time.monotonic() - pending.received) * 1e3
        with self._health.lock:
            self._health.processed += 1
            self._health.latency_ms.append(latency_ms)
            self._health.process_ms.append(result.process_ms)
            for detection in result.results:
                self._health.detections[LEVEL_NAMES[estimate_messages.level_of(detection)]] += 1

    def _publish(self, publisher, message):
        with self._publish_lock:
            if self._stop.is_set() or not self.context.ok():
                return
            publisher.publish(message)

    # ------------------------------------------------------------------ health
    def _publish_health(self):
        values, dropped_now = self._health.report()
        with self._lock:
            values['queue_length'] = len(self._frames)
            values['queue_depth'] = self._frames.maxlen
            config = self._pipeline.config
        values['solver'] = config.solver
        values['metric'] = config.intrinsics is not None
        level = estimate_messages.WARN if dropped_now else estimate_messages.OK
        message = (f'{values["processed_rate_hz"]:.1f} frames/s processed of {values["input_rate_hz"]:.1f} received; '
                   f'{dropped_now} dropped since the last report')
        self._publish(self._diagnostics, estimate_messages.health_message(
            f'{self._name_prefix}: health', level, message, values, self.get_clock().now().nanoseconds,
            hardware_id=NODE_NAME))

    # ------------------------------------------------------------------ shutdown
    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the worker (it finishes the solve in progress) and wait for it."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        if self._worker.is_alive():
            self._worker.join(timeout_s)
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def destroy_node(self):
        self.stop()
        return super().destroy_node()


def main(args=None) -> int:
    """Entry point: ``shape_estimator_node --ros-args --params-file FILE [-p name:=value ...]``.
    SIGINT and SIGTERM (rclpy's signal handlers) end the spin; the worker is joined, the node
    destroyed and rclpy shut down. Returns 1 when the configuration is invalid."""
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        node = ShapeEstimatorNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ProblemError, DetectionError, OSError, ParameterException) as error:   # bad parameters or model files
        rclpy.logging.get_logger(NODE_NAME).fatal(f'cannot start: {error}')
        status = 1
    finally:
        if node is not None:
            node.destroy_node()
            # The node's rosout publisher is gone with its context: log to the console only.
            rclpy.logging.get_logger(f'{NODE_NAME}.main').info('worker joined, node destroyed, shutting down')
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
