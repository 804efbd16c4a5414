"""ROS 2 node: keypoints in; pose, shape coefficients and certificate out.

Wiring only: msg_adapters turn messages into frames and results into messages,
shape_estimator.pipeline does the estimation. The subscription callback converts and
enqueues (a bounded deque of ``queue_depth`` that keeps the newest frames and counts what it
drops); one worker thread solves, so the executor is never blocked by a solve. With
``solver_processes`` > 0 that thread hands frames to as many worker processes
(shape_estimator.parallel) and publishes their results in arrival order of the frames; a
worker that dies costs only the frame it held (answered with ERROR) and is replaced.
Parameters are validated synchronously in an on-set-parameters callback (models loaded,
settings checked); the new pipeline is then built off the executor (in the worker processes,
or a builder thread) while frames are still solved with the previous one, and applies once
built. Every frame received is processed, dropped, rejected or failed with a reason, and the
health report counts each. See README.md, "The ROS 2 node".

Two nodes share that wiring (:class:`EstimatorCore`): :class:`ShapeEstimatorNode` (entry point
``shape_estimator_node``) builds it at construction; the managed
:class:`ShapeEstimatorLifecycleNode` (``shape_estimator_lifecycle_node``) builds it at
configure, accepts frames while active and releases it at cleanup, shutdown or on error (see
docs/lifecycle.md).
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import gc
import os
import sys
import threading
import time
import traceback
from dataclasses import dataclass

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.task import Future
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from msg_adapters import estimates as estimate_messages
from msg_adapters import typed as typed_messages
from msg_adapters.camera_info import intrinsics_from_camera_info
from msg_adapters.keypoints import INPUT_TYPES, frame_from_message, message_type, stamp_to_ns
from shape_estimator.camera import Intrinsics
from shape_estimator.detections import DetectionError
from shape_estimator.parallel import PipelineBuildError, PipelineSpec, ProcessPool, WorkerDied, limit_blas_threads
from shape_estimator.pipeline import (COEFFICIENT_OUTPUTS, SCORE_TO_WEIGHT, CertifyRequest, DetectionResult,
                                      EstimationPipeline, FrameResult, PipelineConfig, fused_pose_fields,
                                      load_models)
from shape_estimator.problem import ProblemError
from shape_estimator.solvers import SOLVERS
from shape_estimator.tracking import CONFIRMED, TrackerConfig, Trackers

NODE_NAME = 'shape_estimator'
INPUT_QOS = ('best_effort', 'reliable')
LATENCY_WINDOW = 200       # frames over which the health report's percentiles are taken
# DDS history of a reliable input subscription: messages kept while the executor is busy (a
# reliable keep-last reader with a short history loses samples when the process stalls).
RELIABLE_INPUT_DEPTH = 100
STOP_JOIN_S = 0.5          # shutdown waits this long for the worker thread, never for a solve
WORKER_THREAD = 'shape_estimator_worker'
BACKGROUND_NICENESS = 10   # the background certificate process runs on the cores the solves leave
TRACK_CERTIFIED_KEPT = 1024  # tracks whose newest certified stamp is remembered
FRAMES_IN_FLIGHT_PER_PROCESS = 3   # frames handed to the solver processes at once, per process
FUSION_OVERDUE_PERIODS = 3  # while frames are solved, a track fuses only this many fusion periods behind
# Once finalized, the lifecycle entry point waits this long before it exits, so that DDS
# delivers the answer of the shutdown transition (and its transition event).
FINALIZED_LINGER_S = 0.25
# CameraInfo: the sensor-data subscription matches every publisher (best effort or reliable,
# volatile or transient local) but receives no sample published before it matched. A latched
# publisher (reliable, transient local: a CameraInfo published once) therefore gets a second
# subscription of its own QoS, made once such a publisher is seen on the graph (checked every
# CAMERA_INFO_DISCOVERY_S): made from the start, it was incompatible with the usual best-effort
# or volatile camera driver, and both sides logged an incompatible-QoS warning.
CAMERA_INFO_LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
CAMERA_INFO_DISCOVERY_S = 0.2
LEVEL_NAMES = {estimate_messages.OK: 'ok', estimate_messages.WARN: 'warn', estimate_messages.ERROR: 'error'}
# What a bad parameter or model file raises (ModelError and ResourceError included), and
# solver processes that cannot start (OSError).
CONFIGURATION_ERRORS = (ProblemError, DetectionError, OSError)
UNCONFIGURED_ONLY = 'Lifecycle node: can be changed only while unconfigured (cleanup, set, configure).'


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
    'certify_evaluations': _integer('Spectra (about 2 ms each for the car) of the dual certificate search '
                                    'before an estimate is published, which nearly collinear exemplar models '
                                    '(car, human) need to certify (about 20 for a car frame with the shape '
                                    'prior); 0 (default) publishes at once and leaves the certificates to '
                                    'background_certify_evaluations.', 0, 100000, 0),
    'shape_prior': _floating('shape_sharp: weight of the prior toward the category mean shape (1: coefficients '
                             'spread as if drawn uniformly on the simplex; 0: none). The certified problem '
                             'keeps it.', 0.0, 1e6, 1.0),
    'tracking': _plain('Follow objects across frames: each estimate carries its track id and the shape '
                       'fused over the track, the track\'s prediction is an extra start for the solver, '
                       'and an estimate far from it is published as WARN.', True),
    'background_certify_evaluations': _integer(
        'Certificates beside the estimates: with tracking, the published estimate of the newest frame of '
        'each track (the track certified longest ago first) is certified in one low-priority process with '
        'this certificate search budget (spectra), warm-started from the track\'s previous certificate, and '
        'published on ~/certified with that frame\'s stamp and track id; one job per track at most, nothing '
        'waits for it. 0 = off.', 0, 100000, 150, True),
    'track_persistent_ids': _plain('The input\'s detection ids (PointCloud2 field detection) persist '
                                   'across frames: associate by them instead of by keypoint distance.', False),
    'score_threshold': _floating('Keypoints with score <= threshold get weight 0.', 0.0, 1.0, 0.0),
    'score_to_weight': _plain(f'Score -> weight mapping: {", ".join(SCORE_TO_WEIGHT)}.', 'binary'),
    'min_visible_keypoints': _integer('Fewest weighted keypoints to attempt a solve; 0 = the least that '
                                      'determines the unknowns, max(3, ceil((K + 5) / 2)).', 0, 10000, 0),
    'coefficient_output': _plain(f'Published coefficients: {" or ".join(COEFFICIENT_OUTPUTS)}.', 'normalized'),
    'queue_depth': _integer('Frames waiting for the solver beyond its free slots (3 per solver process); when '
                            'full the oldest is dropped.', 1, 1000, 2),
    'solver_processes': _integer('Worker processes that solve frames in parallel (results are published in '
                                 'the order the frames came); 0 = solve in the node process. The solvers hold '
                                 'the GIL, so threads would not help: one process per core.', 0, 64, 2, True),
    'max_detections': _integer('Messages with more detections are rejected.', 1, 10000, 32),
    'max_pixel_coordinate': _floating('Keypoints with |u| or |v| above this (pixels) are rejected.', 1.0, 1e12, 1e5),
    'fx': _floating('Focal length x (pixels); fx, fy > 0 enable metric poses without CameraInfo.', 0.0, 1e7, 0.0),
    'fy': _floating('Focal length y (pixels).', 0.0, 1e7, 0.0),
    'cx': _floating('Principal point x (pixels).', -1e7, 1e7, 0.0),
    'cy': _floating('Principal point y (pixels).', -1e7, 1e7, 0.0),
    'use_camera_info': _plain('Subscribe to camera_info and use its intrinsics; until one is received, fx, fy, cx, '
                              'cy serve if fx, fy > 0, else frames are answered with ERROR and no pose.', False, True),
    'frame_id': _plain('Frame id of the outputs when the input has none (Float32MultiArray, or an empty header '
                       'frame id) and no CameraInfo gives one.', 'camera_optical_frame'),
    'blas_threads': _integer('BLAS/OpenMP threads of the node and of each solver process (set by the node at '
                             'start); 0 = the libraries\' default (one per core).', 0, 64, 1, True),
    'publish_markers': _plain('Publish ~/markers.', True),
    'marker_scale': _floating('Keypoint sphere diameter in pose units (metres with intrinsics, else pixels).',
                              1e-6, 1e6, 0.05),
    'diagnostics_period_s': _floating('Period of the health report on /diagnostics.', 0.1, 3600.0, 1.0, True),
    'log_throttle_s': _floating('Least time between two log lines about bad input.', 0.0, 3600.0, 5.0),
    'debug_solve_delay_s': _floating('Test aid: sleep this long before each frame (with solver processes: each '
                                     "detection's job) to emulate a slow solver.",
                                     0.0, 60.0, 0.0),
    'debug_certify_delay_s': _floating('Test aid: sleep this long before each background certificate to emulate '
                                       'a slow certifier.', 0.0, 60.0, 0.0),
}
# Parameters that shape the pipeline (a change rebuilds it, re-using what it can).
PIPELINE_PARAMETERS = ('solver', 'noise_bound', 'alpha', 'gap_tolerance', 'certify_time_limit_s', 'sdp_fallback',
                       'certify_evaluations', 'shape_prior',
                       'score_threshold', 'score_to_weight',
                       'min_visible_keypoints', 'coefficient_output', 'max_pixel_coordinate')
# Read-only in the unmanaged node: they shape the subscriptions, publishers or processes.
READ_ONLY_PARAMETERS = tuple(name for name, (_, descriptor) in PARAMETERS.items() if descriptor.read_only)


@dataclass(frozen=True)
class PendingFrame:
    frame: object            # shape_estimator.detections.Frame (its frame_id already the output's)
    stamp_ns: int            # header stamp, or the node clock at reception when there is none
    received: float          # time.monotonic() at reception
    epoch: int = 0           # EstimatorCore._epoch at reception: stale once the node was deactivated
    tracks: tuple = ()       # per detection its Track (or None), when the node tracks objects


class Health:
    """Counters and latency windows for the /diagnostics report (thread-safe).

    Every frame received is, at any time, exactly one of: rejected (unreadable message),
    dropped (queue full), queued, in flight (in a solver), processed (published), failed
    (answered with ERROR without an estimate: a solver process died with it, no CameraInfo
    yet, an error), discarded (the lifecycle node was deactivated while it waited or was in
    flight: not published). The node changes the queue and these counters together under its
    lock, so ``frames_unaccounted`` in the report is 0 unless there is a bug. Messages that come
    while the lifecycle node is inactive are not received frames: ``inactive`` counts them."""

    def __init__(self):
        self.lock = threading.Lock()
        self.received = self.rejected = self.processed = self.dropped = self.failed = self.in_flight = 0
        self.discarded = self.inactive = 0
        self.detections = collections.Counter()      # 'ok', 'warn', 'error'
        self.latency_ms = collections.deque(maxlen=LATENCY_WINDOW)
        self.process_ms = collections.deque(maxlen=LATENCY_WINDOW)
        self._last = (time.monotonic(), 0, 0, 0, 0)

    def report(self, queue_length: int) -> tuple[dict, int, int]:
        """(values, frames dropped since the last report, frames failed since the last report)."""
        now = time.monotonic()
        with self.lock:
            then, received, processed, dropped, failed = self._last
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
                'frames_failed': self.failed,
                'frames_in_flight': self.in_flight,
                'messages_rejected': self.rejected,
                'frames_unaccounted': self.received - (self.processed + self.dropped + self.failed + self.rejected
                                                       + self.discarded + self.in_flight + queue_length),
                'frames_discarded': self.discarded,
                'frames_inactive': self.inactive,
                'detections_ok': self.detections['ok'],
                'detections_warn': self.detections['warn'],
                'detections_error': self.detections['error'],
            }
            for name, window in (('latency', latency), ('process', process)):
                for q in (50, 90, 99):
                    values[f'{name}_p{q}_ms'] = float(np.percentile(window, q)) if window.size else float('nan')
            values['latency_max_ms'] = float(latency.max()) if latency.size else float('nan')
            dropped_now, failed_now = self.dropped - dropped, self.failed - failed
            self._last = (now, self.received, self.processed, self.dropped, self.failed)
        return values, dropped_now, failed_now


class EstimatorCore:
    """The node's wiring, shared by :class:`ShapeEstimatorNode` and
    :class:`ShapeEstimatorLifecycleNode`: from a full set of parameter values, the validated
    pipeline, the solver processes (or the in-process pipeline and its builder thread), the
    input queue and the worker thread, the health counters, and the node's publishers,
    subscriptions and health timer (created on ``node``, destroyed by :meth:`release`).

    Raises ProblemError, DetectionError or OSError (a bad parameter or model file, solver
    processes that do not start) having released whatever it had started. ``managed``: the
    output publishers are lifecycle publishers (they publish only while activated) and frames
    are accepted only between :meth:`activate` and :meth:`deactivate`; otherwise frames are
    accepted from the start."""

    def __init__(self, node: Node, values: dict, managed: bool = False):
        self.node = node
        self.managed = managed
        self._logger = node.get_logger()
        self._values = dict(values)
        self._entities = []                                       # (destroy, entity) of what this created
        self._lock = threading.Condition()                        # the queue, the counters, the active pipeline
        self._publish_lock = threading.RLock()                    # a frame's messages, the epoch
        self._health = Health()
        self._stop = threading.Event()
        self._fatal = ''                                          # why the worker thread gave up
        self._apply_error = ''                                    # a change whose build failed
        self._accepting = not managed                             # frames go to the queue (lifecycle: active)
        self._epoch = 0                                           # +1 at each deactivate: older frames are stale
        self._pool = None
        self._builder = None
        self._worker = None
        self._certifier = None                                    # the background certificate process
        self._certify_lock = threading.Lock()                     # the jobs below
        self._certify_jobs = {}                                   # track id -> (PendingFrame, Detection, spec)
        self._certify_running = None                              # the job in the certifier, or None
        self._certify_spec = (None, None)                         # (active spec, its certifying spec)
        self._last_certified = {}                                 # track id -> (time.monotonic(), certified)
        self._background_certified = 0
        self._track_certified_ns = {}                             # track id -> newest certified frame stamp
        try:
            self._start()
        except BaseException:
            self.release()
            raise

    def _start(self) -> None:
        values = self._values
        # BLAS thread pools: the libraries loaded so far now, those loaded later (and the
        # solver processes) through the environment.
        self._blas_node = limit_blas_threads(values['blas_threads'])
        self._input_type = values['input_type']
        message_class = message_type(self._input_type)            # DetectionError for a bad input_type
        if values['input_qos'] not in INPUT_QOS:
            raise ProblemError('input_qos', f'must be one of {INPUT_QOS}, got {values["input_qos"]!r}')
        self._use_camera_info = bool(values['use_camera_info'])
        self._camera_intrinsics = None                            # from CameraInfo, when subscribed
        self._camera_frame_id = ''
        self._active = self._validate(values)                     # PipelineSpec: what frames are solved with
        self._pipeline = None                                     # its EstimationPipeline (solver_processes 0)
        self._pending = collections.deque()                       # specs being built, oldest first
        if values['solver_processes'] > 0:
            # Worker processes start and build before the subscription exists: no input waits for them.
            self._pool = ProcessPool(values['solver_processes'], threads=values['blas_threads'])
            try:
                self._pool.warm_up()
                self._pool.prepare(self._active).result(timeout=300)
            except PipelineBuildError as error:      # valid settings whose solvers cannot be built
                raise ProblemError('solver', str(error)) from None
        else:
            self._pipeline = EstimationPipeline(self._active.models, self._active.config)
            self._builder = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix='shape_estimator_build')
        self._blas_node = limit_blas_threads(values['blas_threads'])   # and what the build loaded
        self._frames = collections.deque()                        # waiting frames, oldest first (_queue_room)
        # Frames the worker keeps in the solvers at once (FRAMES_IN_FLIGHT_PER_PROCESS per process).
        self._solve_slots = FRAMES_IN_FLIGHT_PER_PROCESS * values['solver_processes'] or 1
        self._trackers = None                                     # Trackers of the active models (tracking on)
        self._trackers_made_for = None                            # (models, TrackerConfig) they were made for
        self._name_prefix = self.node.get_fully_qualified_name()
        self._restarts_reported = 0

        output = self._create_output_publisher
        self._poses = output(PoseArray, '~/poses')
        self._coefficients = output(Float64MultiArray, '~/coefficients')
        self._certificates = output(DiagnosticArray, '~/certificates')
        self._markers = output(MarkerArray, '~/markers')
        self._estimates = output(typed_messages.message_type(), '~/estimates')
        if values['background_certify_evaluations'] > 0:
            self._certified = output(typed_messages.message_type(), '~/certified')
            self._certifier = ProcessPool(1, threads=values['blas_threads'], nice=BACKGROUND_NICENESS)
            self._certifier.warm_up()
            self._certifying(self._active)
        # The health report is no output: it is published whenever the pipeline exists (the
        # lifecycle node's report says whether it is active).
        self._diagnostics = self._own(self.node.destroy_publisher,
                                      self.node.create_publisher(DiagnosticArray, '/diagnostics', 10))
        input_qos = (qos_profile_sensor_data if values['input_qos'] == 'best_effort'
                     else QoSProfile(depth=RELIABLE_INPUT_DEPTH))
        self._subscription = self._own(self.node.destroy_subscription, self.node.create_subscription(
            message_class, 'keypoints', self._on_keypoints, input_qos))
        if self._use_camera_info:
            self._camera_subscriptions = [self._own(self.node.destroy_subscription, self.node.create_subscription(
                CameraInfo, 'camera_info', self._on_camera_info, qos_profile_sensor_data))]
            self._camera_discovery = self._own(self.node.destroy_timer, self.node.create_timer(
                CAMERA_INFO_DISCOVERY_S, self._subscribe_latched_camera_info))
        self._timer = self._own(self.node.destroy_timer,
                                self.node.create_timer(values['diagnostics_period_s'], self._publish_health))
        # SIGINT/SIGTERM shut the context down: stop publishing and solving at once.
        self.node.context.on_shutdown(self._stop.set)
        work = self._work if self._pool is None else self._work_in_processes
        self._worker = threading.Thread(target=self._guarded, args=(work,), name=WORKER_THREAD, daemon=True)
        self._worker.start()
        intrinsics = 'poses metric once a CameraInfo is received' if self._use_camera_info else \
            ('metric poses' if self._active.config.intrinsics else 'image-plane poses')
        self._logger.info(
            f'{self._input_type} on {self._subscription.topic_name}, solver {values["solver"]}, '
            f'categories {", ".join(values["categories"])}, {intrinsics}'
            + (', solver processes ready' if self._pool is not None else '')
            + ('; inactive until activated' if self.managed else ''))

    def _subscribe_latched_camera_info(self) -> None:
        """Add the transient-local CameraInfo subscription once a latched publisher is on the
        graph (see CAMERA_INFO_LATCHED_QOS); then stop looking."""
        topic = self._camera_subscriptions[0].topic_name
        latched = [info for info in self.node.get_publishers_info_by_topic(topic)
                   if info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                   and info.qos_profile.reliability == ReliabilityPolicy.RELIABLE]
        if not latched:
            return
        with self._publish_lock:             # not while release() destroys what this node made
            if self._stop.is_set():
                return
            self._camera_discovery.cancel()
            self._camera_subscriptions.append(self._own(self.node.destroy_subscription, self.node.create_subscription(
                CameraInfo, 'camera_info', self._on_camera_info, CAMERA_INFO_LATCHED_QOS)))
        self._logger.info(f'{topic} has a latched publisher ({latched[0].node_name}): subscribed transient-local too')

    def _own(self, destroy, entity):
        self._entities.append((destroy, entity))
        return entity

    def _create_output_publisher(self, message_class, topic: str):
        if self.managed:   # rclpy.lifecycle: publishes only while the node is active
            return self._own(self.node.destroy_lifecycle_publisher,
                             self.node.create_lifecycle_publisher(message_class, topic, 10))
        return self._own(self.node.destroy_publisher, self.node.create_publisher(message_class, topic, 10))

    # ------------------------------------------------------------------ activation (lifecycle)
    def activate(self) -> None:
        """Accept frames from now on (the caller has activated the output publishers)."""
        with self._lock:
            self._accepting = True

    def deactivate(self) -> None:
        """Stop accepting frames; frames waiting and frames in flight are not published (counted
        as discarded). Returns at once: the solver processes finish their solve and stay warm."""
        with self._publish_lock:             # no frame's messages are being published past this
            self._epoch += 1
        with self._lock:
            self._accepting = False
            discarded = len(self._frames)
            self._frames.clear()
            with self._health.lock:
                self._health.discarded += discarded

    # ------------------------------------------------------------------ configuration
    def _intrinsics(self, values) -> Intrinsics | None:
        if self._use_camera_info and self._camera_intrinsics is not None:
            return self._camera_intrinsics
        # Before the first CameraInfo, intrinsics given as parameters (an explicit, metric
        # choice) serve; without them the frames wait (None: answered with ERROR, no pose).
        if values['fx'] > 0 and values['fy'] > 0:
            return Intrinsics(values['fx'], values['fy'], values['cx'], values['cy'])
        return None

    def _validate(self, values, intrinsics=False) -> PipelineSpec:
        """Check a full set of parameter values (synchronously: models are loaded, settings
        validated; the solvers are built later) and return the spec they describe."""
        categories, files = list(values['categories']), list(values['model_files'])
        active = getattr(self, '_active', None)
        if active is not None and categories == list(self._values['categories']) \
                and files == list(self._values['model_files']):
            models = active.models
        else:
            models = load_models(categories, files)
        if values['default_category'] not in models:
            raise ProblemError('default_category', f'{values["default_category"]!r} is not in categories '
                               f'({", ".join(categories)})')
        config = PipelineConfig(intrinsics=self._intrinsics(values) if intrinsics is False else intrinsics,
                                **{name: values[name] for name in PIPELINE_PARAMETERS}).validate()
        if active is not None and models is active.models and config == active.config:
            return active
        return PipelineSpec(models, config)

    def _request(self, spec: PipelineSpec) -> None:
        """Build ``spec`` off the executor (in the solver processes, or the builder thread); it
        becomes the active pipeline once built, newer requests winning."""
        with self._lock:
            if spec is self._active or any(spec is pending for pending in self._pending):
                return
            self._pending.append(spec)
        if self._pool is not None:
            future = self._pool.prepare(spec)
        else:
            future = self._builder.submit(self._build_in_process, spec)
        future.add_done_callback(lambda done: self._on_built(spec, done))

    def _build_in_process(self, spec: PipelineSpec) -> EstimationPipeline:
        with self._lock:
            previous = self._pipeline
        return EstimationPipeline(spec.models, spec.config, previous)

    def _on_built(self, spec: PipelineSpec, future) -> None:
        try:
            pipeline = future.result()
        except concurrent.futures.CancelledError:
            return
        except Exception as error:   # PipelineBuildError, ProblemError: the settings were valid, the build not
            with self._lock:
                if spec in self._pending:
                    self._pending.remove(spec)
                self._apply_error = f'parameter change not applied: {error}; still solving with the previous settings'
            self._logger.error(self._apply_error)
            return
        with self._lock:
            if spec in self._pending:
                self._pending.remove(spec)
            activated = spec.generation > self._active.generation
            if activated:
                self._active = spec
                if self._pool is None:
                    self._pipeline = pipeline
                self._apply_error = ''
            self._lock.notify_all()
        if activated and self._certifier is not None:
            self._certifying(spec)

    def on_set_parameters(self, parameters) -> SetParametersResult:
        """The on-set-parameters callback: validate the new values synchronously, then have the
        pipeline they describe built off the executor."""
        start = time.perf_counter()
        values = dict(self._values)
        values.update({parameter.name: parameter.value for parameter in parameters})
        try:
            spec = self._validate(values)
        except (ProblemError, DetectionError, OSError) as error:   # ModelError and ResourceError included
            self._logger.warning(f'parameter change refused: {error}')
            return SetParametersResult(successful=False, reason=str(error))
        with self._lock:
            with self._health.lock:
                while len(self._frames) > self._queue_room(values['queue_depth'], self._health.in_flight):
                    self._frames.popleft()
                    self._health.dropped += 1
            self._values = values
        try:
            self._request(spec)
        except RuntimeError as error:   # the solver processes are stopped (shutting down, or gave up)
            return SetParametersResult(successful=False, reason=str(error))
        changed = ', '.join(f'{p.name}={p.value}' for p in parameters)
        self._logger.info(f'parameters changed ({changed}) in {1e3 * (time.perf_counter() - start):.1f} ms; '
                          'they apply once the solvers are rebuilt (at once when nothing needs rebuilding)')
        return SetParametersResult(successful=True)

    def _on_camera_info(self, message: CameraInfo):
        try:
            intrinsics = intrinsics_from_camera_info(message)
        except ProblemError as error:
            self._logger.error(f'ignoring camera_info: {error}',
                               throttle_duration_sec=self._values['log_throttle_s'])
            return
        frame_id = message.header.frame_id
        if intrinsics == self._camera_intrinsics and frame_id == self._camera_frame_id:
            return                      # the usual case: the same CameraInfo with every image
        try:
            spec = self._validate(self._values, intrinsics=intrinsics)
        except ProblemError as error:   # e.g. a solver refusing the new aspect ratio
            self._logger.error(f'ignoring camera_info: {error}', throttle_duration_sec=self._values['log_throttle_s'])
            return
        first = self._camera_intrinsics is None
        self._camera_frame_id = frame_id
        if intrinsics != self._camera_intrinsics:
            self._camera_intrinsics = intrinsics
            try:
                self._request(spec)
            except RuntimeError:
                return
            self._logger.info(f'intrinsics from camera_info{" (first)" if first else ""}: {intrinsics}, '
                              f'frame {frame_id or "(empty)"}')

    # ------------------------------------------------------------------ input
    def _frame_id(self, header_frame_id: str) -> str:
        if header_frame_id:
            return header_frame_id
        if self._use_camera_info and self._camera_frame_id:
            return self._camera_frame_id
        return self._values['frame_id']

    def _on_keypoints(self, message):
        if not self._accepting:              # lifecycle node, inactive: not a received frame
            with self._health.lock:
                self._health.inactive += 1
            self._logger.info('keypoints ignored: the node is inactive (activate it to estimate)',
                              throttle_duration_sec=self._values['log_throttle_s'])
            return
        received = time.monotonic()
        now_ns = self.node.get_clock().now().nanoseconds
        header = getattr(message, 'header', None)
        stamp_ns = stamp_to_ns(header.stamp) if header is not None else now_ns
        frame_id = self._frame_id(header.frame_id if header is not None else '')
        values = self._values
        try:
            frame = frame_from_message(self._input_type, message, values['categories'], values['default_category'],
                                       values['max_detections'])
        except Exception as error:   # DetectionError, and anything a hostile message provokes
            reason = str(error) if isinstance(error, DetectionError) else f'{type(error).__name__}: {error}'
            with self._health.lock:
                self._health.received += 1
                self._health.rejected += 1
            self._reject(reason, stamp_ns, frame_id)
            return
        pending = PendingFrame(dataclasses.replace(frame, frame_id=frame_id), stamp_ns, received, self._epoch)
        with self._lock:
            waiting = self._use_camera_info and self._active.config.intrinsics is None
            with self._health.lock:
                self._health.received += 1
                if waiting:
                    self._health.in_flight += 1      # answered below, counted as failed there
                elif len(self._frames) >= self._queue_room(values['queue_depth'], self._health.in_flight):
                    self._health.dropped += 1
                    self._frames.popleft()
            if not waiting:
                self._frames.append(pending)
                self._lock.notify()
        if waiting:
            reason = (f'no CameraInfo received yet on {self._camera_subscriptions[0].topic_name}: poses would be '
                      'in pixels, not metres' if self._camera_intrinsics is None else
                      'CameraInfo received; the solvers are being rebuilt for its intrinsics')
            self._logger.warning(f'frame not estimated: {reason}', throttle_duration_sec=values['log_throttle_s'])
            self._fail_frame(pending, reason, self._active, values)

    def _queue_room(self, queue_depth: int, in_flight: int) -> int:
        """How many frames may wait: ``queue_depth`` plus the solver slots now free. A burst
        of frames (a sender that stalled and caught up, several messages in one DDS delivery)
        that arrives while the worker thread is busy publishing or fusing waits for the free
        slots instead of being dropped; the frames held, waiting and in the solvers, stay
        within queue_depth plus the slots, so the latency bound is the same. ``in_flight``:
        the frames taken and not yet answered (Health.in_flight)."""
        return queue_depth + max(0, self._solve_slots - in_flight)

    def _reject(self, reason: str, stamp_ns: int, frame_id: str):
        self._logger.warning(f'rejected {self._input_type} message: {reason}',
                             throttle_duration_sec=self._values['log_throttle_s'])
        self._publish(self._certificates, estimate_messages.rejected_frame_message(
            reason, stamp_ns, frame_id, self._name_prefix, self._input_type))

    # ------------------------------------------------------------------ worker
    def _guarded(self, work):
        """Run the worker loop; if it ever fails, say so and end the node (exit code 1), so that
        a respawning launcher restarts it, instead of a live process that answers nothing."""
        try:
            work()
        except BaseException as error:   # noqa: B902 - a bug must not leave a silent node
            if self._stop.is_set():
                return
            self._fatal = f'worker thread failed: {type(error).__name__}: {error}'
            self._logger.fatal(self._fatal + '\n' + traceback.format_exc())
            self._stop.set()
            try:
                self.node.context.try_shutdown()
            except Exception:            # noqa: B902 - already shutting down
                pass

    def _take(self, processes: int = 1):
        """(pending, spec, pipeline, values) of the next frames, at most ``processes``; counts
        them in flight; with tracking, associates their detections with the tracks (in frame
        order) and gives each the prediction of its track as a hint. Call with self._lock held."""
        taken = []
        while self._frames and len(taken) < processes:
            pending = self._tracked(self._frames.popleft(), self._active, self._values)
            with self._health.lock:
                self._health.in_flight += 1
            taken.append((pending, self._active, self._pipeline, self._values))
        return taken

    def _tracked(self, pending: PendingFrame, spec: PipelineSpec, values) -> PendingFrame:
        if not values['tracking']:
            return pending
        config = TrackerConfig(persistent_ids=bool(values['track_persistent_ids']),
                               shape_prior=spec.config.shape_prior)
        made_for = self._trackers_made_for
        if self._trackers is None or made_for[0] is not spec.models or made_for[1] != config:
            self._trackers = Trackers(spec.models, spec.config.intrinsics, config)   # new models: new tracks
            self._trackers_made_for = (spec.models, config)
            with self._certify_lock:          # new tracks may take old track ids
                self._track_certified_ns.clear()
        self._trackers.set_intrinsics(spec.config.intrinsics)
        pairs = self._trackers.associate(pending.stamp_ns, pending.frame.detections)
        detections = []
        for detection, track in pairs:
            hint = track.prediction(pending.stamp_ns) if track is not None else None
            detections.append(dataclasses.replace(detection, hints=(hint,)) if hint is not None else detection)
        return dataclasses.replace(pending, frame=dataclasses.replace(pending.frame, detections=detections),
                                   tracks=tuple(track for _, track in pairs))

    def _with_tracks(self, result: FrameResult, pending: PendingFrame, spec: PipelineSpec) -> FrameResult:
        """The frame's results with their track ids and fused shapes; a frame estimate far from
        its track's prediction becomes suspect (WARN). In frame order, like the association."""
        if not pending.tracks or self._trackers is None:
            return result
        results = []
        for detection, track in zip(result.results, pending.tracks):
            if track is None:
                results.append(detection)
                continue
            # The last fused shape: the fusion runs while the worker is idle (Trackers.fuse_next).
            update = self._trackers.update(track, pending.stamp_ns, detection.camera if detection.ok else None,
                                           fuse=False)
            changes = {'track_id': str(update.track_id)}
            if detection.ok and update.fused_coefficients is not None:
                fused = np.asarray(update.fused_coefficients, dtype=float)
                changes['fused_coefficients'] = (fused if detection.camera is None or
                                                 spec.config.coefficient_output == 'normalized'
                                                 else fused * detection.scale)
            if detection.ok:
                changes.update(fused_pose_fields(detection, update.fused_pose, spec.models[detection.category]))
            if detection.ok and update.status and update.state == CONFIRMED:   # a tentative track vetoes nothing
                previous = detection.suspect or ''
                changes['suspect'] = (f'{previous}; ' if previous else '') + update.status
            results.append(dataclasses.replace(detection, **changes))
        return dataclasses.replace(result, results=results)

    def _fusion_lag_s(self, solving: bool) -> float | None:
        """The lag a track's fusion needs before the idle worker runs it (None: none due).
        While frames are being solved, only a fusion overdue by FUSION_OVERDUE_PERIODS: a
        fusion (10-20 ms) started just before a solve ends would delay that frame's estimate."""
        if self._trackers is None:
            return None
        lag = FUSION_OVERDUE_PERIODS * self._trackers.config.fusion_period_s if solving else 0.0
        return lag if self._trackers.fusion_due(lag) else None

    def _work(self):
        while not self._stop.is_set():
            with self._lock:
                while not self._frames and not self._stop.is_set() and self._fusion_lag_s(False) is None:
                    self._lock.wait(0.2)
                if self._stop.is_set():
                    return
                taken = self._take()
            if not taken:                     # idle: fuse the tracks' shapes (one per turn)
                self._trackers.fuse_next()
                continue
            (pending, spec, pipeline, values), = taken
            if values['debug_solve_delay_s'] > 0:
                time.sleep(values['debug_solve_delay_s'])     # emulates a solve: not interruptible
                if self._stop.is_set():
                    return
            try:
                result = pipeline.process(pending.frame)
            except Exception as error:   # keep serving; the next frame may be fine
                self._fail_frame(pending, f'frame failed: {type(error).__name__}: {error}', spec, values)
                continue
            self._publish_result(result, pending, spec, values)

    def _work_in_processes(self):
        """Keep up to FRAMES_IN_FLIGHT_PER_PROCESS x solver_processes frames in the worker
        processes; publish the oldest as soon as it is done (frames stay in order: a consumer
        sees increasing stamps)."""
        in_flight = collections.deque()      # (future, pending, spec, values), oldest first
        # More frames than processes: while the oldest frame's solve is slow (a new track: the
        # full search), the other processes go on with the next frames instead of waiting
        # with their finished ones for the oldest to be published.
        limit = FRAMES_IN_FLIGHT_PER_PROCESS * self._pool.processes

        def wake(_future):
            with self._lock:
                self._lock.notify_all()

        while True:
            with self._lock:
                fuse_lag_s = None
                while not (self._stop.is_set() or self._pool.failed or (in_flight and in_flight[0][0].done())
                           or (self._frames and len(in_flight) < limit)):
                    fuse_lag_s = self._fusion_lag_s(solving=bool(in_flight))
                    if fuse_lag_s is not None:
                        break
                    self._lock.wait(0.2)
                if self._stop.is_set():
                    break
                if self._pool.failed:
                    raise RuntimeError(f'the solver processes cannot be restarted: {self._pool.failed}')
                for pending, spec, _, values in self._take(limit - len(in_flight)):
                    future = self._pool.submit_split(spec, pending.frame, values['debug_solve_delay_s'])
                    in_flight.append((future, pending, spec, values))
                    future.add_done_callback(wake)
            while in_flight and in_flight[0][0].done():
                future, pending, spec, values = in_flight.popleft()
                try:
                    result = future.result()
                except WorkerDied as error:
                    self._logger.error(f'{error}; its frame is answered with ERROR, a new process starts')
                    self._fail_frame(pending, f'{error} while solving this frame', spec, values)
                    continue
                except Exception as error:   # keep serving; the next frame may be fine
                    self._fail_frame(pending, f'frame failed: {type(error).__name__}: {error}', spec, values)
                    continue
                self._publish_result(result, pending, spec, values)
            if fuse_lag_s is not None:        # nothing to submit or publish: fuse one track's shape
                self._trackers.fuse_next(fuse_lag_s)
        for future, *_ in in_flight:
            future.cancel()

    def _answer(self, pending: PendingFrame, publish, count) -> None:
        """Publish a frame's answer (``publish()``) and count it (``count(health)``), the frame
        leaving the in-flight count; unless the node was deactivated since the frame came: then
        nothing is published and it counts as discarded. Under the publish lock, which
        :meth:`deactivate` takes to move the epoch: no answer is published after it."""
        with self._publish_lock:
            current = pending.epoch == self._epoch
            try:
                if current:
                    publish()
            finally:
                with self._health.lock:
                    self._health.in_flight -= 1
                    if current:
                        count(self._health)
                    else:
                        self._health.discarded += 1

    def _fail_frame(self, pending: PendingFrame, reason: str, spec: PipelineSpec, values):
        """Answer a frame that has no estimate: every detection ERROR with ``reason`` (or one
        frame-level ERROR status when it has none), empty poses and coefficients."""
        frame = pending.frame
        result = FrameResult(frame.stamp_ns, frame.frame_id,
                             [DetectionResult(index=d.index, category=d.category, solver=spec.config.solver,
                                              error=reason) for d in frame.detections])

        def publish():
            self._logger.error(f'frame not estimated: {reason}', throttle_duration_sec=values['log_throttle_s'])
            self._publish_messages(result, pending, spec, values)
            if not frame.detections:
                self._publish(self._certificates, estimate_messages.failed_frame_message(
                    reason, pending.stamp_ns, frame.frame_id, self._name_prefix))

        def count(health):
            health.failed += 1
            health.detections['error'] += len(frame.detections)
        self._answer(pending, publish, count)

    def _publish_result(self, result, pending: PendingFrame, spec: PipelineSpec, values):
        result = self._with_tracks(result, pending, spec)
        if self._certifier is not None:
            self._queue_certificates(result, pending, spec)

        def publish():
            errors = [r for r in result.results if not r.ok]
            if errors:
                self._logger.warning(f'{len(errors)} of {len(result.results)} detections rejected; first: '
                                     f'detection {errors[0].index}: {errors[0].error}',
                                     throttle_duration_sec=values['log_throttle_s'])
            self._publish_messages(result, pending, spec, values)

        def count(health):
            health.processed += 1
            health.latency_ms.append((time.monotonic() - pending.received) * 1e3)
            health.process_ms.append(result.process_ms)
            for detection in result.results:
                health.detections[LEVEL_NAMES[estimate_messages.level_of(detection)]] += 1
        self._answer(pending, publish, count)

    # ------------------------------------------------------------------ background certificates
    def _queue_certificates(self, result: FrameResult, pending: PendingFrame, spec: PipelineSpec) -> None:
        """Keep, per track, the newest estimated detection as a certification job (it replaces
        the track's older one: the queue never holds more than one job per track)."""
        with self._certify_lock:
            for detection, estimated in zip(pending.frame.detections, result.results):
                if estimated.ok and estimated.track_id and estimated.camera is not None:
                    # The published estimate itself is certified (no new solve), warm-started from
                    # the dual of the track's previous certificate (CertifyRequest.key).
                    request = CertifyRequest(estimated.camera, key=str(estimated.track_id))
                    job = dataclasses.replace(detection, hints=(), certify=request)
                    self._certify_jobs[estimated.track_id] = (pending, job, spec)
        self._dispatch_certificate()

    def _dispatch_certificate(self) -> None:
        """Hand the job of the track certified longest ago (never certified first) to the
        certifier, when it is idle."""
        with self._certify_lock:
            if self._certify_running is not None or not self._certify_jobs or self._stop.is_set():
                return
            track_id = min(self._certify_jobs, key=lambda t: self._last_certified.get(t, (-1.0, False))[0])
            pending, detection, spec = self._certify_jobs.pop(track_id)
            self._certify_running = (track_id, pending)
        certifying = self._certifying(spec)
        frame = dataclasses.replace(pending.frame, detections=[detection])
        try:
            future = self._certifier.submit(certifying, frame, float(self._values['debug_certify_delay_s']))
        except RuntimeError:                  # stopped
            return
        future.add_done_callback(self._on_certificate)

    def _certifying(self, spec: PipelineSpec) -> PipelineSpec:
        """The background certifier's pipeline for ``spec`` (its search budget, no SDP fallback):
        made once per active spec and built in the certifier process at once, so that the first
        certificate of a stream does not wait for that build (about 1 s)."""
        with self._certify_lock:
            active, certifying = self._certify_spec
            if active is spec:
                return certifying
            certifying = PipelineSpec(spec.models, dataclasses.replace(
                spec.config, certify_evaluations=int(self._values['background_certify_evaluations']),
                sdp_fallback=False))
            self._certify_spec = (spec, certifying)
        try:
            self._certifier.prepare(certifying)
        except RuntimeError:                  # stopped
            pass
        return certifying

    def _on_certificate(self, future) -> None:
        with self._certify_lock:
            (track_id, pending), self._certify_running = self._certify_running, None
        try:
            result = future.result()
        except Exception as error:            # noqa: B902 - a failed certification only skips this job
            if not self._stop.is_set():       # (at shutdown the job is simply dropped)
                self._logger.warning(f'background certificate of track {track_id} failed: {error}',
                                     throttle_duration_sec=self._values['log_throttle_s'])
        else:
            results = [dataclasses.replace(r, track_id=track_id) for r in result.results]
            certified = any(r.certified for r in results)
            with self._publish_lock:
                if pending.epoch == self._epoch:
                    self._publish(self._certified, typed_messages.estimates_message(
                        dataclasses.replace(result, results=results), pending.stamp_ns,
                        self._certify_spec[1].config.coefficient_output))
            with self._certify_lock:
                self._last_certified[track_id] = (time.monotonic(), certified)
                self._background_certified += int(certified)
            if certified:
                self._note_track_certified(pending.stamp_ns, [track_id])
        self._dispatch_certificate()

    def _note_track_certified(self, stamp_ns: int, track_ids) -> None:
        """Remember the newest certified frame of these tracks (track_certified_stamp of
        ~/estimates); the tracks seen longest ago are forgotten first."""
        with self._certify_lock:
            for track_id in track_ids:
                if not track_id:
                    continue
                previous = self._track_certified_ns.pop(track_id, None)
                self._track_certified_ns[track_id] = max(stamp_ns, previous or stamp_ns)
            while len(self._track_certified_ns) > TRACK_CERTIFIED_KEPT:
                del self._track_certified_ns[next(iter(self._track_certified_ns))]

    def _publish_messages(self, result, pending: PendingFrame, spec: PipelineSpec, values):
        """The frame's outputs; each message is built only when its topic has a subscriber
        (building them all costs milliseconds of the next frame's latency)."""
        stamp_ns = pending.stamp_ns
        num_coefficients = max(model.shapes.shape[0] for model in spec.models.values())
        self._publish(self._poses, lambda: estimate_messages.poses_message(result, stamp_ns))
        self._publish(self._coefficients, lambda: estimate_messages.coefficients_message(result, num_coefficients))
        self._publish(self._certificates,
                      lambda: estimate_messages.certificates_message(result, stamp_ns, self._name_prefix))
        frame_stamp_ns = result.stamp_ns if result.stamp_ns is not None else stamp_ns
        self._note_track_certified(frame_stamp_ns, [r.track_id for r in result.results if r.certified])
        with self._certify_lock:
            track_certified_ns = dict(self._track_certified_ns)
        self._publish(self._estimates, lambda: typed_messages.estimates_message(
            result, stamp_ns, spec.config.coefficient_output, track_certified_ns))
        if values['publish_markers']:
            edges = {category: model.edges for category, model in spec.models.items()}
            self._publish(self._markers, lambda: estimate_messages.markers_message(result, stamp_ns, edges,
                                                                                   values['marker_scale']))

    def _publish(self, publisher, message):
        """Publish ``message`` (or what calling it builds, when the topic has a subscriber),
        unless the node is stopping."""
        if callable(message):
            if not self._unless_stopping(publisher.get_subscription_count):
                return                        # stopping, or nobody listens
            message = message()
        self._unless_stopping(lambda: publisher.publish(message))

    def _unless_stopping(self, action):
        """action() under the publish lock, unless the node is stopping (None then): a stopped
        node's publishers may be destroyed, and a context shut down (SIGINT) between the check
        and the call makes rcl refuse it."""
        with self._publish_lock:
            if self._stop.is_set() or not self.node.context.ok():
                return None
            try:
                return action()
            except Exception:                 # noqa: B902 - RCLError, InvalidHandle
                if self._stop.is_set() or not self.node.context.ok():
                    return None
                raise

    # ------------------------------------------------------------------ health
    def _publish_health(self):
        with self._lock:
            values, dropped_now, failed_now = self._health.report(len(self._frames))
            values['queue_length'] = len(self._frames)
            values['queue_depth'] = self._frames.maxlen
            config = self._active.config
            rebuilding, apply_error = bool(self._pending), self._apply_error
        values['solver'] = config.solver
        values['metric'] = config.intrinsics is not None
        values['parameters_pending'] = rebuilding
        if self._use_camera_info:
            values['camera_info_received'] = self._camera_intrinsics is not None
        values['blas_threads_node'] = max(self._blas_node.values(), default=0)
        if self._certifier is not None:
            with self._certify_lock:
                now = time.monotonic()
                ages = [now - seen for seen, certified in self._last_certified.values() if certified]
                values['background_certified'] = self._background_certified
                values['background_jobs_waiting'] = len(self._certify_jobs)
                values['tracks_certified'] = len(ages)
                values['oldest_track_certificate_age_s'] = max(ages) if ages else float('nan')
        if self.managed:
            values['lifecycle_state'] = 'active' if self._accepting else 'inactive'
        else:
            del values['frames_discarded'], values['frames_inactive']
        problems, level = [], estimate_messages.OK
        if self._pool is not None:
            restarts, restarts_now = self._pool.restarts, self._pool.restarts - self._restarts_reported
            self._restarts_reported = restarts
            values['solver_processes_alive'] = self._pool.alive()
            values['solver_restarts'] = restarts
            workers = [max(counts.values(), default=0) for counts in self._pool.blas_threads()]
            values['blas_threads_workers'] = max(workers, default=0)
            if restarts_now:
                problems.append(f'{restarts_now} solver process(es) died and were restarted '
                                f'(last: {self._pool.last_restart})')
                level = estimate_messages.WARN
        if dropped_now:
            level = estimate_messages.WARN
        if self._use_camera_info and config.intrinsics is None:
            problems.append('waiting for camera_info: frames are not estimated until one is received')
            level = estimate_messages.WARN
        if failed_now:
            problems.append(f'{failed_now} frame(s) failed since the last report')
            level = estimate_messages.ERROR
        if apply_error:
            problems.append(apply_error)
            level = estimate_messages.ERROR
        message = (f'{values["processed_rate_hz"]:.1f} frames/s processed of {values["input_rate_hz"]:.1f} received; '
                   f'{dropped_now} dropped since the last report')
        if self.managed and not self._accepting:
            message = 'inactive: frames are not accepted until the node is activated; ' + message
        if problems:
            message += '; ' + '; '.join(problems)
        self._publish(self._diagnostics, estimate_messages.health_message(
            f'{self._name_prefix}: health', level, message, values, self.node.get_clock().now().nanoseconds,
            hardware_id=NODE_NAME))

    # ------------------------------------------------------------------ shutdown
    def stop(self, timeout_s: float = STOP_JOIN_S) -> None:
        """Stop at once: the solver processes are killed and a solve in progress in this process
        is not waited for (the worker thread is a daemon and publishes nothing once stopped)."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        if self._pool is not None:
            self._pool.shutdown()
        if self._certifier is not None:
            self._certifier.shutdown()
        if self._builder is not None:
            self._builder.shutdown(wait=False, cancel_futures=True)
        if self._worker is not None and self._worker.is_alive():
            self._worker.join(timeout_s)

    def release(self) -> None:
        """:meth:`stop`, then destroy the publishers, subscriptions and timer this created."""
        self.stop()
        with self._publish_lock:             # no message is being published on what goes
            entities, self._entities = self._entities, []
        for destroy, entity in reversed(entities):
            destroy(entity)

    @property
    def fatal(self) -> str:
        """Why the worker thread gave up ('' when it did not)."""
        return self._fatal

    @property
    def worker_pids(self) -> list:
        return self._pool.pids() if self._pool is not None else []


def declare_parameters(node: Node, managed: bool = False) -> None:
    """Declare :data:`PARAMETERS` on ``node``. ``managed``: the read-only ones are declared
    writable and :class:`ShapeEstimatorLifecycleNode` accepts changes to them only while
    unconfigured (they are read at configure)."""
    for name, (default, descriptor) in PARAMETERS.items():
        if managed and descriptor.read_only:
            descriptor = ParameterDescriptor(
                description=f'{descriptor.description} {UNCONFIGURED_ONLY}', read_only=False,
                floating_point_range=descriptor.floating_point_range, integer_range=descriptor.integer_range)
        node.declare_parameter(name, default, descriptor)


def parameter_values(node: Node) -> dict:
    return {name: node.get_parameter(name).value for name in PARAMETERS}


class ShapeEstimatorNode(Node):
    """The unmanaged node: configured and active from construction until destroyed. Invalid
    parameters or model files raise (the entry point exits with code 1)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        declare_parameters(self)
        self._core = EstimatorCore(self, parameter_values(self))
        self.add_on_set_parameters_callback(self._core.on_set_parameters)

    def stop(self, timeout_s: float = STOP_JOIN_S) -> None:
        self._core.stop(timeout_s)

    @property
    def fatal(self) -> str:
        """Why the node gave up ('' when it did not)."""
        return self._core.fatal

    def destroy_node(self):
        self.stop()
        return super().destroy_node()


def _logged(transition):
    """A transition callback that logs an unexpected exception with its traceback and returns
    ERROR (rclpy would turn it into ERROR without a word); the node then runs on_error."""
    @functools.wraps(transition)
    def run(self, state):
        try:
            return transition(self, state)
        except Exception as error:   # noqa: B902 - any bug in a transition: ERROR, then on_error
            self.get_logger().error(f'{transition.__name__} failed: {type(error).__name__}: {error}\n'
                                    f'{traceback.format_exc()}')
            return TransitionCallbackReturn.ERROR
    return run


class ShapeEstimatorLifecycleNode(LifecycleNode):
    """The managed (lifecycle) node, with the same parameters, topics and behaviour as
    :class:`ShapeEstimatorNode` once active (see docs/lifecycle.md):

    - unconfigured: parameters declared (settable, checked only by their ranges), nothing else;
    - configure: read the parameters, load and validate the models, start and build the solver
      processes, create the publishers (lifecycle ones for the outputs), the subscriptions and
      the health timer. A bad parameter or model file: FAILURE, the reason logged, unconfigured;
    - activate: the output publishers publish and frames are accepted; frames that come while
      inactive are not solved and are counted as ``frames_inactive``, not as received;
    - deactivate: frames are no longer accepted; frames waiting or in flight are not published
      (``frames_discarded``); the solver processes stay warm;
    - cleanup (and on_error, which returns to unconfigured): stop and release everything;
    - shutdown, from any state: release everything; the node is finalized and the entry point
      exits (code 0).

    The health report (/diagnostics) is published from configure to cleanup and says the state
    (``lifecycle_state``). Parameters that the unmanaged node has read-only can be changed here
    while unconfigured; the others as in the unmanaged node while configured."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        declare_parameters(self, managed=True)
        self._core = None
        self._fatal = ''
        self.finalized = Future()            # done once the node reaches the finalized state
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info('unconfigured: configure loads the models and starts the solver processes')

    # ------------------------------------------------------------------ transitions
    @_logged
    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            core = EstimatorCore(self, parameter_values(self), managed=True)
        except CONFIGURATION_ERRORS as error:
            self.get_logger().error(f'configure failed, staying unconfigured: {error}')
            return TransitionCallbackReturn.FAILURE
        self._core = core
        return super().on_configure(state)

    @_logged
    def on_activate(self, state) -> TransitionCallbackReturn:
        result = super().on_activate(state)   # the lifecycle publishers, first: then frames
        if result == TransitionCallbackReturn.SUCCESS:
            self._core.activate()
            self.get_logger().info('active: accepting frames')
        return result

    @_logged
    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._core.deactivate()               # frames first: nothing is published past this
        self.get_logger().info('inactive: frames are not accepted; frames waiting or in flight are discarded')
        return super().on_deactivate(state)

    @_logged
    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info('unconfigured: solver processes, publishers and subscriptions released')
        return super().on_cleanup(state)

    @_logged
    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info(f'shut down from {state.label}: finalized')
        self.finalized.set_result(state.label)
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        try:
            self._release()
        except Exception as error:   # noqa: B902 - FAILURE: finalized
            self.get_logger().fatal(f'error processing could not release: {type(error).__name__}: {error}')
            self.finalized.set_result('errorprocessing')
            return TransitionCallbackReturn.FAILURE
        self.get_logger().error(f'error in a transition from {state.label}: everything released, unconfigured')
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        core, self._core = self._core, None
        if core is not None:
            self._fatal = self._fatal or core.fatal
            core.release()

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        core = self._core
        if core is None:                     # unconfigured: read and validated at configure
            return SetParametersResult(successful=True)
        fixed = [parameter.name for parameter in parameters if parameter.name in READ_ONLY_PARAMETERS]
        if fixed:
            return SetParametersResult(successful=False, reason=f'{", ".join(fixed)}: {UNCONFIGURED_ONLY}')
        return core.on_set_parameters(parameters)

    # ------------------------------------------------------------------ for the entry point and tests
    @property
    def core(self) -> EstimatorCore | None:
        """The wiring while configured (inactive or active), else None."""
        return self._core

    @property
    def fatal(self) -> str:
        """Why the node gave up ('' when it did not)."""
        core = self._core
        return self._fatal or (core.fatal if core is not None else '')

    def destroy_node(self):
        self._release()
        return super().destroy_node()


def _workers_busy() -> bool:
    """A worker thread (of this or of an earlier configuration) still in a solve."""
    return any(thread.name == WORKER_THREAD and thread.is_alive() for thread in threading.enumerate())


def _run(node_class, args) -> int:
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        node = node_class()
        # What starting made (modules, models, rclpy entities) lives as long as the process: out of
        # the collector's reach, its full collections scan only what the stream makes (measured:
        # pauses of the whole node of 45-50 ms every minute or so at 30 Hz, none over 10 ms after).
        gc.freeze()
        finalized = getattr(node, 'finalized', None)
        if finalized is None:
            rclpy.spin(node)
        else:
            rclpy.spin_until_future_complete(node, finalized)
            if finalized.done():             # let DDS deliver the shutdown transition's answer
                time.sleep(FINALIZED_LINGER_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except CONFIGURATION_ERRORS + (ParameterException,) as error:   # bad parameters or model files
        rclpy.logging.get_logger(NODE_NAME).fatal(f'cannot start: {error}')
        status = 1
    finally:
        busy = False
        if node is not None:
            status = 1 if node.fatal else status
            node.destroy_node()
            busy = _workers_busy()
            # The node's rosout publisher is gone with its context: log to the console only.
            rclpy.logging.get_logger(f'{NODE_NAME}.main').info('worker stopped, node destroyed, shutting down')
        rclpy.try_shutdown()
    if busy:   # a solve in this process is still running: do not wait for it
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def main(args=None) -> int:
    """Entry point: ``shape_estimator_node --ros-args --params-file FILE [-p name:=value ...]``.
    SIGINT and SIGTERM (rclpy's signal handlers) end the spin; the solver processes are killed
    (a solve in progress is not waited for), the node destroyed and rclpy shut down. Returns 1
    when the configuration is invalid or the node gave up (its worker thread failed)."""
    return _run(ShapeEstimatorNode, args)


def lifecycle_main(args=None) -> int:
    """Entry point of the managed node: ``shape_estimator_lifecycle_node --ros-args ...``. The
    node starts unconfigured and is driven through ``/<node>/change_state``. Returns 0 once it
    is finalized (the shutdown transition, from any state) or on SIGINT/SIGTERM (everything
    released at once, as by the unmanaged node); 1 if its worker thread failed."""
    return _run(ShapeEstimatorLifecycleNode, args)


if __name__ == '__main__':
    sys.exit(main())
