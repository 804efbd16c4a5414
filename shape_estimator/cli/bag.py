"""shape-bag: synthesize, play and record rosbag2 bags (rosbags for the files, rclpy for DDS).

    shape-bag synth  -o BAG [--model FILE] [--input-type point_cloud2] [--outlier-rates 0,0.1,...]
                     [--frames-per-rate N] [--rate HZ] [--camera perspective] [--storage mcap|sqlite3]
    shape-bag synth  -o BAG --trajectory pass|turn|stop_and_go|circle|mixed [--duration S] [--rate HZ]
                     [--cars N] [--speed M/S] [--outlier-rate R] [--persistent-ids] ...
    shape-bag play   BAG [--rate FACTOR] [--loop] [--remap OLD:=NEW ...] [--start-offset S] [--topics T ...]
    shape-bag record -o BAG [--all | TOPIC ...] [--duration S] [--storage mcap|sqlite3]
    shape-bag info   BAG

A synthesized bag holds, per frame (topics of :data:`SYNTH_TOPICS`): the camera intrinsics
(sensor_msgs/CameraInfo; perspective camera only), the keypoints (sensor_msgs/PointCloud2 or std_msgs/Float32MultiArray,
the layouts of msg_adapters.keypoints), the ground-truth poses (geometry_msgs/PoseArray, in
the node's convention: metric in the camera optical frame for a perspective camera, else
(t_u, t_v, 0) pixels) and coefficients (std_msgs/Float64MultiArray [detections, K], convex
weights summing to 1: the node's 'normalized' output), and the full truth of every frame as
JSON in a std_msgs/String (shape_estimator.evaluation.TruthFrame: rotation, position,
coefficients, per-keypoint inliers, outlier rate). The scene parameters are in metadata.yaml
under custom_data 'shape_estimator.scene'.

Without --trajectory the frames are independent views (shape_estimator.synth.generate_scene),
sweeping the outlier rates; with it, a smooth stream of cars driving on a road past a fixed
camera (shape_estimator.synth.generate_stream: persistent shapes, poses from the trajectories,
visibility from the pose, detections in random order per frame), whose truth detections carry
the car's persistent 'track_id' besides 'index' (the detection's id in the message), and whose
truth frames list the cars on the road that gave no detection ('undetected').

Stamps: every message of a frame has the frame's stamp (start + i / rate); the bag timestamp
is the same, except for the camera_info, written 20 ms (at most a quarter period) earlier so
that a node replayed into has the intrinsics before the keypoints.
Float32MultiArray has no header: its frame is identified by its bag timestamp, which
equals the truth's stamp_ns in a synthesized bag; see shape-eval for the matching rules.

play publishes at the recorded timing (scaled by --rate), as ``ros2 bag play`` does, raw CDR
without re-stamping; record subscribes (raw) to the topics as they appear and writes
each message with its time of reception, as ``ros2 bag record`` does.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..bag import SCENE_METADATA_KEY, STORAGES, BagError, BagWriter, bag_info, check_msgtype, read_messages
from ..synth import TRAJECTORIES as STREAM_TRAJECTORIES
from ..synth import StreamConfig
from .common import InputError, run

DEFAULT_MODEL = 'config/models/car.yaml'
DEFAULT_OUTLIER_RATES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
CAMERA_FRAME_ID = 'camera_optical_frame'
SYNTH_TOPICS = {
    'camera_info': '/camera_info',
    'keypoints': '/keypoints',
    'poses': '/ground_truth/poses',
    'coefficients': '/ground_truth/coefficients',
    'truth': '/ground_truth/scenes',
}
SYNTH_INPUT_TYPES = ('point_cloud2', 'float32_multi_array')
SWEEP_RATE_HZ = 2.0                 # independent views: frames per second
STREAM_RATE_HZ = 10.0               # smooth streams (--trajectory): frames per second
STREAM_OUTLIER_RATE = 0.1
STREAM_DEFAULTS = StreamConfig()
# StreamConfig fields -> the synth options that set them (for error messages).
STREAM_OPTIONS = {'duration_s': '--duration', 'rate_hz': '--rate', 'speed_mps': '--speed', 'camera_height_m':
                  '--camera-height', 'camera_pitch_deg': '--camera-pitch', 'image_width': '--width',
                  'image_height': '--height', 'missing_rate': '--missing-rate'}
# camera_info is written this long (at most a quarter period) before its frame, so that a node
# has the intrinsics before the first keypoints arrive.
CAMERA_INFO_LEAD_NS = 20_000_000
DEFAULT_START_STAMP_NS = 1_700_000_000 * 1_000_000_000
PLAYER_QOS_DEPTH = 100
RECORDER_QOS_DEPTH = 1000
NON_TTY_PROGRESS_PERIOD_S = 10.0


# ---------------------------------------------------------------------------- helpers
class Progress:
    """A one-line progress bar on stderr: redrawn in place on a terminal; elsewhere (a log) a
    line every NON_TTY_PROGRESS_PERIOD_S; nothing when disabled."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total, self.label, self.enabled = max(int(total), 1), label, enabled
        self.stream = stream or sys.stderr
        self.count = 0
        self.started = time.monotonic()
        self._tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self._last_line = self.started
        self._printed = False

    def update(self, step: int = 1, note: str = '') -> None:
        self.count += step
        if not self.enabled:
            return
        fraction = min(self.count / self.total, 1.0)
        now = time.monotonic()
        elapsed = now - self.started
        eta = elapsed / fraction - elapsed if fraction > 0 else float('nan')
        if self._tty:
            bar = '#' * int(30 * fraction)
            self.stream.write(f'\r{self.label} [{bar:<30}] {self.count}/{self.total} {elapsed:5.0f}s '
                              f'eta {eta:4.0f}s {note}'[:120].ljust(100))
            if self.count >= self.total:
                self.stream.write('\n')
            self.stream.flush()
        elif now - self._last_line >= NON_TTY_PROGRESS_PERIOD_S or (self.count >= self.total and self._printed):
            # In a log, a line now and then: only long runs get any.
            self._last_line = now
            self._printed = True
            self.stream.write(f'{self.label}: {self.count}/{self.total} ({100 * fraction:.0f} %, '
                              f'{elapsed:.0f} s, eta {eta:.0f} s) {note}\n')
            self.stream.flush()


def message_class(msgtype: str):
    """The rclpy message class of 'package/msg/Name'."""
    parts = msgtype.split('/')
    if len(parts) != 3 or parts[1] != 'msg':
        raise BagError(f'message type {msgtype!r}: expected package/msg/Name')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.msg'), parts[2])
    except (ImportError, AttributeError):
        raise BagError(f'message type {msgtype!r}: its Python package is not installed') from None


def type_name(message) -> str:
    """'package/msg/Name' of an rclpy message object."""
    module = type(message).__module__.split('.')[0]
    return f'{module}/msg/{type(message).__name__}'


def absolute_topic(name: str) -> str:
    name = name.strip()
    if not name or any(c.isspace() for c in name):
        raise InputError(f'topic: invalid topic name {name!r}')
    return name if name.startswith('/') else '/' + name


def parse_remaps(items) -> dict:
    remaps = {}
    for item in items or ():
        if ':=' not in item:
            raise InputError(f'--remap: expected OLD:=NEW, got {item!r}')
        old, new = item.split(':=', 1)
        remaps[absolute_topic(old)] = absolute_topic(new)
    return remaps


def parse_rates(text: str) -> list:
    try:
        rates = [float(v) for v in text.split(',') if v.strip()]
    except ValueError:
        raise InputError(f'--outlier-rates: expected comma-separated numbers, got {text!r}') from None
    if not rates or any(not 0 <= r < 1 for r in rates):
        raise InputError(f'--outlier-rates: each rate must be in [0, 1), got {text!r}')
    return rates


# ---------------------------------------------------------------------------- synth
def _model(model_file: str):
    """The --model file (absolute or in the package share directories), or a one-line error."""
    from ..models import load_model
    from ..resources import resolve_share_path
    try:
        return load_model(resolve_share_path(model_file))
    except OSError as error:   # ResourceError: not found in the share directories
        raise InputError(f'--model: {error}') from None


def synthesize(output, model_file: str = DEFAULT_MODEL, category: str = '', input_type: str = 'point_cloud2',
               outlier_rates=DEFAULT_OUTLIER_RATES, frames_per_rate: int = 10, rate_hz: float = 2.0,
               detections_per_frame: int = 1, seed: int = 0, storage: str = 'mcap', overwrite: bool = False,
               start_stamp_ns: int = DEFAULT_START_STAMP_NS, progress: bool = False, **scene_options) -> dict:
    """Write a synthesized bag (see the module docstring); returns a summary of what was written.

    ``scene_options`` are SceneConfig fields (camera, noise_px, missing_rate, rotation, depth,
    fx, ...). Frames sweep ``outlier_rates`` in order, ``frames_per_rate`` each."""
    from rclpy.serialization import serialize_message
    from scipy.spatial.transform import Rotation

    from msg_adapters.camera_info import camera_info_from_intrinsics
    from msg_adapters.estimates import coefficients_message, poses_message
    from msg_adapters.keypoints import float32_multi_array_from_frame, ns_to_stamp, point_cloud2_from_frame
    from std_msgs.msg import String

    from ..detections import Detection, Frame
    from ..evaluation import TruthDetection, TruthFrame
    from ..pipeline import DetectionResult, FrameResult
    from ..synth import SceneConfig, generate_scene

    if input_type not in SYNTH_INPUT_TYPES:
        raise InputError(f'--input-type: expected one of {", ".join(SYNTH_INPUT_TYPES)}, got {input_type!r}')
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f'--rate: must be > 0 frames per second, got {rate_hz}')
    if frames_per_rate < 1 or detections_per_frame < 1:
        raise InputError('--frames-per-rate and --detections must be >= 1')
    model = _model(model_file)
    category = category or model.name
    base_config = SceneConfig(**scene_options)
    configs = [replace(base_config, outlier_rate=float(rate)) for rate in outlier_rates]
    intrinsics = base_config.intrinsics
    rng = np.random.default_rng(seed)
    total = len(configs) * frames_per_rate
    period_ns = int(round(1e9 / rate_hz))
    camera_info_lead_ns = min(CAMERA_INFO_LEAD_NS, period_ns // 4)
    bar = Progress(total, 'synth', enabled=progress)
    with BagWriter(output, storage=storage, overwrite=overwrite) as writer:
        writer.set_custom_data(SCENE_METADATA_KEY, {
            'model_file': model_file, 'category': category, 'input_type': input_type,
            'outlier_rates': list(outlier_rates), 'frames_per_rate': frames_per_rate, 'rate_hz': rate_hz,
            'detections_per_frame': detections_per_frame, 'seed': seed, 'scene': base_config.to_dict(),
            'topics': SYNTH_TOPICS, 'start_stamp_ns': start_stamp_ns,
        })
        frame_number = 0
        for config in configs:
            for _ in range(frames_per_rate):
                stamp_ns = start_stamp_ns + frame_number * period_ns
                scenes = [generate_scene(model, config, rng) for _ in range(detections_per_frame)]
                detections = [Detection.create(category, s.keypoints, s.weights, d) for d, s in enumerate(scenes)]
                frame = Frame(stamp_ns, CAMERA_FRAME_ID, detections)
                keypoints = (point_cloud2_from_frame(frame, [category]) if input_type == 'point_cloud2'
                             else float32_multi_array_from_frame(frame))
                camera_info = camera_info_from_intrinsics(intrinsics, config.image_width, config.image_height,
                                                          CAMERA_FRAME_ID)
                camera_info.header.stamp = ns_to_stamp(stamp_ns)
                truth = []
                results = []
                for d, scene in enumerate(scenes):
                    metric = scene.truth.position is not None
                    position = (scene.truth.position if metric
                                else np.array([*scene.truth.translation, 0.0]))
                    truth.append(TruthDetection(index=d, category=category, rotation=scene.truth.rotation,
                                                coefficients=scene.truth.metric_coefficients,
                                                position=scene.truth.position if metric else None,
                                                translation_px=scene.truth.translation,
                                                inliers=scene.truth.inliers, observed=scene.weights > 0))
                    results.append(DetectionResult(index=d, category=category, solver='ground_truth',
                                                   position=position,
                                                   quaternion=Rotation.from_matrix(scene.truth.rotation).as_quat(),
                                                   coefficients=scene.truth.metric_coefficients, metric=metric))
                truth_frame = TruthFrame(stamp_ns=stamp_ns, frame=frame_number, outlier_rate=config.outlier_rate,
                                         detections=tuple(truth), models={category: model_file})
                truth_result = FrameResult(stamp_ns, CAMERA_FRAME_ID, results)
                # A weak-perspective scene has no pinhole camera: no camera_info then.
                messages = [(SYNTH_TOPICS['camera_info'], stamp_ns - camera_info_lead_ns, camera_info)
                            ] if config.camera == 'perspective' else []
                messages += [
                    (SYNTH_TOPICS['keypoints'], stamp_ns, keypoints),
                    (SYNTH_TOPICS['poses'], stamp_ns, poses_message(truth_result, stamp_ns)),
                    (SYNTH_TOPICS['coefficients'], stamp_ns, coefficients_message(truth_result, model.num_shapes)),
                    (SYNTH_TOPICS['truth'], stamp_ns, String(data=json.dumps(truth_frame.to_dict()))),
                ]
                for topic, timestamp, message in messages:
                    writer.add_topic(topic, type_name(message))
                    writer.write(topic, timestamp, serialize_message(message))
                frame_number += 1
                bar.update()
    return {'bag': str(output), 'storage': storage, 'frames': frame_number, 'input_type': input_type,
            'duration_s': (frame_number - 1) * period_ns / 1e9 if frame_number else 0.0, 'topics': SYNTH_TOPICS,
            'scene': base_config.to_dict(), 'intrinsics': intrinsics}


def synthesize_stream(output, model_file: str = DEFAULT_MODEL, category: str = '', input_type: str = 'point_cloud2',
                      seed: int = 0, storage: str = 'mcap', overwrite: bool = False,
                      start_stamp_ns: int = DEFAULT_START_STAMP_NS, progress: bool = False, **stream_options) -> dict:
    """Write a bag of a smooth car stream (shape_estimator.synth.generate_stream; see the module
    docstring for the topics). ``stream_options`` are StreamConfig fields (trajectory,
    duration_s, rate_hz, cars, speed_mps, outlier_rate, persistent_ids, ...).

    Per frame, the detections in the message are in the stream's (random) order; the
    PointCloud2 'detection' field is the car's persistent track id with ``persistent_ids``,
    else the detection's position in the message (a Float32MultiArray has no ids: its rows
    are in that order). Each truth detection's 'index' is that id, and its 'track_id' the
    car's persistent id; a frame's 'undetected' lists the cars on the road that gave no
    detection. A frame without detections is written too (an empty message)."""
    from rclpy.serialization import serialize_message
    from scipy.spatial.transform import Rotation

    from msg_adapters.camera_info import camera_info_from_intrinsics
    from msg_adapters.estimates import coefficients_message, poses_message
    from msg_adapters.keypoints import float32_multi_array_from_frame, ns_to_stamp, point_cloud2_from_frame
    from std_msgs.msg import String

    from ..detections import Detection, Frame
    from ..evaluation import TruthDetection, TruthFrame
    from ..pipeline import DetectionResult, FrameResult
    from ..synth import StreamConfig, generate_stream

    if input_type not in SYNTH_INPUT_TYPES:
        raise InputError(f'--input-type: expected one of {", ".join(SYNTH_INPUT_TYPES)}, got {input_type!r}')
    model = _model(model_file)
    category = category or model.name
    config = StreamConfig(**stream_options)
    if config.persistent_ids and input_type != 'point_cloud2':
        raise InputError('--persistent-ids: only PointCloud2 input carries detection ids (--input-type point_cloud2)')
    stream = generate_stream(model, config, seed)
    intrinsics = config.intrinsics
    period_ns = 1e9 / config.rate_hz
    camera_info_lead_ns = min(CAMERA_INFO_LEAD_NS, int(period_ns) // 4)
    bar = Progress(len(stream.frames), 'synth', enabled=progress)
    with BagWriter(output, storage=storage, overwrite=overwrite) as writer:
        writer.set_custom_data(SCENE_METADATA_KEY, {
            'model_file': model_file, 'category': category, 'input_type': input_type, 'seed': seed,
            'rate_hz': config.rate_hz, 'stream': config.to_dict(), 'topics': SYNTH_TOPICS,
            'start_stamp_ns': start_stamp_ns,
            'cars': [{'track_id': car.track_id, 'pattern': car.pattern, 'start_s': car.start_s,
                      'end_s': car.end_s if np.isfinite(car.end_s) else None,
                      'metric_coefficients': car.metric_coefficients.tolist()} for car in stream.cars],
        })
        detected = 0
        for frame in stream.frames:
            stamp_ns = start_stamp_ns + int(round(frame.index * period_ns))
            detections = [Detection.create(category, d.keypoints, d.weights, d.detection_id) for d in frame.detections]
            message_frame = Frame(stamp_ns, CAMERA_FRAME_ID, detections)
            keypoints = (point_cloud2_from_frame(message_frame, [category]) if input_type == 'point_cloud2'
                         else float32_multi_array_from_frame(message_frame))
            truth, results = [], []
            metric = config.camera == 'perspective'
            for position_in_message, item in enumerate(frame.detections):
                index = item.detection_id if input_type == 'point_cloud2' else position_in_message
                scene = item.truth
                truth.append(TruthDetection(index=index, category=category, rotation=scene.rotation,
                                            coefficients=scene.metric_coefficients,
                                            position=scene.position if metric else None,
                                            translation_px=scene.translation, inliers=scene.inliers,
                                            observed=item.observed, track_id=int(item.track_id)))
                results.append(DetectionResult(index=index, category=category, solver='ground_truth',
                                               position=(scene.position if metric
                                                         else np.array([*scene.translation, 0.0])),
                                               quaternion=Rotation.from_matrix(scene.rotation).as_quat(),
                                               coefficients=scene.metric_coefficients, metric=metric))
            truth_data = TruthFrame(stamp_ns=stamp_ns, frame=frame.index, outlier_rate=config.outlier_rate,
                                    detections=tuple(truth), models={category: model_file},
                                    undetected=tuple(int(t) for t in frame.undetected)).to_dict()
            truth_data['time_s'] = frame.time_s
            truth_result = FrameResult(stamp_ns, CAMERA_FRAME_ID, results)
            messages = []
            if metric:
                camera_info = camera_info_from_intrinsics(intrinsics, config.image_width, config.image_height,
                                                          CAMERA_FRAME_ID)
                camera_info.header.stamp = ns_to_stamp(stamp_ns)
                messages.append((SYNTH_TOPICS['camera_info'], stamp_ns - camera_info_lead_ns, camera_info))
            messages += [
                (SYNTH_TOPICS['keypoints'], stamp_ns, keypoints),
                (SYNTH_TOPICS['poses'], stamp_ns, poses_message(truth_result, stamp_ns)),
                (SYNTH_TOPICS['coefficients'], stamp_ns, coefficients_message(truth_result, model.num_shapes)),
                (SYNTH_TOPICS['truth'], stamp_ns, String(data=json.dumps(truth_data))),
            ]
            for topic, timestamp, message in messages:
                writer.add_topic(topic, type_name(message))
                writer.write(topic, timestamp, serialize_message(message))
            detected += len(frame.detections)
            bar.update()
    frames = len(stream.frames)
    return {'bag': str(output), 'storage': storage, 'frames': frames, 'input_type': input_type,
            'duration_s': (frames - 1) * period_ns / 1e9 if frames else 0.0, 'topics': SYNTH_TOPICS,
            'stream': config.to_dict(), 'intrinsics': intrinsics, 'detections': detected, 'cars': len(stream.cars)}


# ---------------------------------------------------------------------------- play
class Player:
    """Publish a bag's messages at their recorded timing, raw CDR, on a given rclpy node.

    ``topics``: only these (None: all); ``remap``: {bag topic: published topic};
    ``start_offset_s``: skip the bag's first seconds; ``rate``: time scale (2 = twice as fast).
    """

    def __init__(self, node, bag, topics=None, remap=None, rate: float = 1.0, start_offset_s: float = 0.0,
                 loop: bool = False, qos_depth: int = PLAYER_QOS_DEPTH):
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        if not (np.isfinite(rate) and rate > 0):
            raise InputError(f'--rate: must be > 0, got {rate}')
        if not (np.isfinite(start_offset_s) and start_offset_s >= 0):
            raise InputError(f'--start-offset: must be >= 0 seconds, got {start_offset_s}')
        self.node, self.bag, self.rate, self.loop = node, Path(bag), float(rate), bool(loop)
        self.info = bag_info(self.bag)
        wanted = None if topics is None else {absolute_topic(t) for t in topics}
        if wanted is not None:
            unknown = sorted(wanted - set(self.info.topics))
            if unknown:
                raise InputError(f'--topics: {", ".join(unknown)} not in {self.bag} '
                                 f'(it has {", ".join(sorted(self.info.topics))})')
        self.topics = sorted(self.info.topics) if wanted is None else sorted(wanted)
        self.remap = dict(remap or {})
        self.start_ns = self.info.start_ns + int(round(start_offset_s * 1e9))
        qos = QoSProfile(depth=qos_depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.publishers = {}
        for topic in self.topics:
            msgtype = self.info.topics[topic].msgtype
            self.publishers[topic] = node.create_publisher(message_class(msgtype), self.remap.get(topic, topic), qos)
        self.published = {topic: 0 for topic in self.topics}

    def published_topic(self, topic: str) -> str:
        return self.remap.get(topic, topic)

    def wait_for_subscribers(self, minimum, timeout_s: float = 10.0, stop: threading.Event | None = None) -> bool:
        """Wait until every publisher has ``minimum`` subscriptions (an int, or {bag topic: int};
        topics not in the dict need none). False on timeout."""
        needed = minimum if isinstance(minimum, dict) else {topic: int(minimum) for topic in self.topics}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(self.publishers[t].get_subscription_count() >= n for t, n in needed.items() if t in self.publishers):
                return True
            if stop is not None and stop.wait(0.05):
                return False
            time.sleep(0.05)
        return False

    def play(self, stop: threading.Event | None = None, progress: bool = False) -> dict:
        """Publish until the bag ends (or forever with ``loop``, until ``stop`` is set or the
        rclpy context shuts down). Returns {topic: messages published}."""
        import rclpy
        total = sum(self.info.topics[t].message_count for t in self.topics)
        bar = Progress(total, 'play', enabled=progress and not self.loop)
        context = self.node.context
        while True:
            wall_start = time.monotonic()
            for message in read_messages(self.bag, self.topics, start_ns=self.start_ns):
                target = wall_start + (message.timestamp_ns - self.start_ns) / 1e9 / self.rate
                while True:
                    if (stop is not None and stop.is_set()) or not context.ok():
                        return dict(self.published)
                    remaining = target - time.monotonic()
                    if remaining <= 0:
                        break
                    time.sleep(min(remaining, 0.05))
                try:
                    self.publishers[message.topic].publish(message.data)
                except rclpy.exceptions.InvalidHandle:
                    return dict(self.published)
                self.published[message.topic] += 1
                bar.update()
            if not self.loop:
                return dict(self.published)

    def wait_for_delivery(self, timeout_s: float = 5.0) -> bool:
        """Wait until every reliable subscriber acknowledged all that was published (False on
        timeout). A process that exits right after its last publish otherwise takes the messages
        still unacknowledged with it."""
        from rclpy.duration import Duration
        deadline = time.monotonic() + timeout_s
        acknowledged = [publisher.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
                        for publisher in self.publishers.values()]
        return all(acknowledged)


# ---------------------------------------------------------------------------- record
class Recorder:
    """Record topics into a BagWriter with their time of reception, subscribing (raw) to each
    requested topic as soon as its type is known: given in ``types``, or discovered in the ROS
    graph (polled every 0.1 s). QoS as ``ros2 bag record``: best effort if a publisher offers
    only that, else reliable; transient local only when every publisher is."""

    def __init__(self, node, writer: BagWriter, topics=(), types=None, all_topics: bool = False, exclude=(),
                 log: bool = True):
        self.node, self.writer, self.log = node, writer, log
        self.wanted = {absolute_topic(t) for t in topics}
        self.types = {absolute_topic(t): m for t, m in (types or {}).items()}
        self.wanted |= set(self.types)
        self.all_topics = all_topics
        self.exclude = {absolute_topic(t) for t in exclude} | {'/rosout', '/parameter_events'}
        self.lock = threading.Lock()
        self.counts = {}
        self.subscriptions = {}
        self.closed = False
        for topic, msgtype in self.types.items():
            self._subscribe(topic, msgtype)
        self.timer = node.create_timer(0.1, self.discover)
        self.discover()

    def _qos(self, topic: str):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        publishers = self.node.get_publishers_info_by_topic(topic)
        reliability = ReliabilityPolicy.RELIABLE
        durability = DurabilityPolicy.VOLATILE
        if publishers:
            if any(p.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for p in publishers):
                reliability = ReliabilityPolicy.BEST_EFFORT
            if all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers):
                durability = DurabilityPolicy.TRANSIENT_LOCAL
        return QoSProfile(depth=RECORDER_QOS_DEPTH, reliability=reliability, durability=durability)

    def _subscribe(self, topic: str, msgtype: str) -> None:
        try:
            check_msgtype(msgtype, topic)
            cls = message_class(msgtype)
        except BagError as error:
            self.node.get_logger().warning(f'not recording {topic}: {error}')
            self.exclude.add(topic)
            return
        with self.lock:   # the writer is shared with the callbacks of topics already recorded
            self.writer.add_topic(topic, msgtype)
            self.counts[topic] = 0

        def store(data, topic=topic):
            stamp = self.node.get_clock().now().nanoseconds
            with self.lock:
                if not self.closed:
                    self.writer.write(topic, stamp, data)
                    self.counts[topic] += 1

        self.subscriptions[topic] = self.node.create_subscription(cls, topic, store, self._qos(topic), raw=True)
        if self.log:
            self.node.get_logger().info(f'recording {topic} ({msgtype})')

    def discover(self) -> None:
        for topic, names in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or topic in self.exclude:
                continue
            if topic in self.wanted or self.all_topics:
                self._subscribe(topic, names[0])

    @property
    def missing(self) -> list:
        """Requested topics not subscribed yet."""
        return sorted(self.wanted - set(self.subscriptions))

    def close(self) -> dict:
        """Stop writing; returns {topic: messages recorded}."""
        with self.lock:
            self.closed = True
        self.timer.cancel()
        self.node.destroy_timer(self.timer)
        for subscription in self.subscriptions.values():
            self.node.destroy_subscription(subscription)
        return dict(self.counts)


def spin_until(executor, condition, timeout_s: float | None, period_s: float = 0.05) -> bool:
    """Spin until condition() is true (True) or the timeout or shutdown (False)."""
    from rclpy.executors import ExternalShutdownException
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    try:
        while executor.context.ok():
            if condition():
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            executor.spin_once(timeout_sec=period_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return False


# ---------------------------------------------------------------------------- command line
def parse_args(argv):
    parser = argparse.ArgumentParser(prog='shape-bag', description=__doc__.split('\n\n')[0])
    commands = parser.add_subparsers(dest='command', required=True)

    synth = commands.add_parser('synth', help='write a bag of synthetic keypoints and their ground truth')
    synth.add_argument('-o', '--output', required=True, help='bag directory to create')
    synth.add_argument('--storage', default='mcap', choices=sorted(STORAGES))
    synth.add_argument('--overwrite', action='store_true', help='replace an existing bag')
    synth.add_argument('--model', default=DEFAULT_MODEL, help=f'model file (default {DEFAULT_MODEL})')
    synth.add_argument('--category', default='', help="category name (default: the model's name)")
    synth.add_argument('--input-type', default='point_cloud2', choices=SYNTH_INPUT_TYPES)
    synth.add_argument('--outlier-rates', default=None,
                       help='independent views: comma-separated outlier rates, swept in order '
                            f'(default {",".join(f"{r:g}" for r in DEFAULT_OUTLIER_RATES)})')
    synth.add_argument('--frames-per-rate', type=int, default=None,
                       help='independent views: frames per rate (default 10)')
    synth.add_argument('--rate', type=float, default=None,
                       help=f'frames per second (default {SWEEP_RATE_HZ:g}; with --trajectory {STREAM_RATE_HZ:g})')
    synth.add_argument('--detections', type=int, default=None,
                       help='independent views: detections per frame (default 1)')
    synth.add_argument('--seed', type=int, default=0)
    synth.add_argument('--camera', default='perspective', choices=('perspective', 'weak'))
    synth.add_argument('--rotation', default=None, choices=('road', 'uniform'), help='independent views (default road)')
    synth.add_argument('--noise-px', type=float, default=1.0)
    synth.add_argument('--missing-rate', type=float, default=0.0)
    synth.add_argument('--depth', type=float, default=None,
                       help='independent views: object distance in metres (default 15)')
    synth.add_argument('--outlier-region', default='image', choices=('image', 'bbox'),
                       help='outliers uniform in the image or in the bounding box of the true keypoints')
    stream = synth.add_argument_group('smooth streams (shape_estimator.synth.StreamConfig; instead of independent '
                                      'views)')
    stream.add_argument('--trajectory', default=None, choices=STREAM_TRAJECTORIES,
                        help='cars moving on the road: pass, turn, stop_and_go, circle, or mixed (one of the '
                             'first three per car); without it, independent views (the sweep of --outlier-rates)')
    stream.add_argument('--duration', type=float, default=STREAM_DEFAULTS.duration_s, help='seconds')
    stream.add_argument('--cars', type=int, default=STREAM_DEFAULTS.cars, help='concurrent car slots')
    stream.add_argument('--speed', type=float, default=STREAM_DEFAULTS.speed_mps, help='cruise speed, m/s')
    stream.add_argument('--outlier-rate', type=float, default=STREAM_OUTLIER_RATE,
                        help='fraction of each detection\'s observed keypoints replaced by outliers')
    stream.add_argument('--persistent-ids', action='store_true',
                        help="the PointCloud2 'detection' field carries each car's track id (else its position "
                             'in the message)')
    stream.add_argument('--camera-height', type=float, default=STREAM_DEFAULTS.camera_height_m, help='metres')
    stream.add_argument('--camera-pitch', type=float, default=STREAM_DEFAULTS.camera_pitch_deg,
                        help='degrees down')
    stream.add_argument('--visibility-threshold', type=float, default=STREAM_DEFAULTS.visibility_threshold,
                        help='cosine above which a keypoint faces the camera (see StreamConfig)')
    stream.add_argument('--min-visible', type=int, default=STREAM_DEFAULTS.min_visible,
                        help='fewest observed keypoints of a detection (0: the least that determines the unknowns)')
    synth.add_argument('--fx', type=float, default=1000.0)
    synth.add_argument('--fy', type=float, default=1000.0)
    synth.add_argument('--width', type=int, default=1280)
    synth.add_argument('--height', type=int, default=720)
    synth.add_argument('--start-stamp-ns', type=int, default=DEFAULT_START_STAMP_NS)

    play = commands.add_parser('play', help="publish a bag's messages at their recorded timing")
    play.add_argument('bag')
    play.add_argument('--rate', type=float, default=1.0, help='time scale (2: twice as fast)')
    play.add_argument('--loop', action='store_true')
    play.add_argument('--remap', action='append', default=[], metavar='OLD:=NEW')
    play.add_argument('--start-offset', type=float, default=0.0, help='skip the first seconds of the bag')
    play.add_argument('--topics', nargs='+', default=None, help='only these topics')
    play.add_argument('--wait-for-subscribers', type=int, default=0, metavar='N',
                      help='wait (up to --wait-timeout) until every topic has N subscribers')
    play.add_argument('--wait-timeout', type=float, default=30.0)
    play.add_argument('--progress', action='store_true')

    record = commands.add_parser('record', help='record topics into a bag')
    record.add_argument('topics', nargs='*')
    record.add_argument('-o', '--output', required=True, help='bag directory to create')
    record.add_argument('-a', '--all', action='store_true', help='every topic (except /rosout, /parameter_events)')
    record.add_argument('--exclude', nargs='+', default=[], help='with --all: topics to leave out')
    record.add_argument('--duration', type=float, default=None, help='seconds (default: until Ctrl-C)')
    record.add_argument('--storage', default='mcap', choices=sorted(STORAGES))
    record.add_argument('--overwrite', action='store_true')

    info = commands.add_parser('info', help="print a bag's topics, counts and metadata")
    info.add_argument('bag')
    return parser.parse_args(argv)


def command_synth(args) -> int:
    if args.trajectory is not None:
        return command_synth_stream(args)
    summary = synthesize(args.output, model_file=args.model, category=args.category, input_type=args.input_type,
                         outlier_rates=parse_rates(args.outlier_rates if args.outlier_rates is not None
                                                   else ','.join(f'{r:g}' for r in DEFAULT_OUTLIER_RATES)),
                         frames_per_rate=10 if args.frames_per_rate is None else args.frames_per_rate,
                         rate_hz=SWEEP_RATE_HZ if args.rate is None else args.rate,
                         detections_per_frame=1 if args.detections is None else args.detections, seed=args.seed,
                         storage=args.storage, overwrite=args.overwrite, start_stamp_ns=args.start_stamp_ns,
                         progress=True, camera=args.camera, rotation=args.rotation or 'road', noise_px=args.noise_px,
                         missing_rate=args.missing_rate, depth=15.0 if args.depth is None else args.depth,
                         fx=args.fx, fy=args.fy, image_width=args.width, image_height=args.height,
                         outlier_region=args.outlier_region)
    print(f'wrote {summary["bag"]}: {summary["frames"]} frames of {summary["input_type"]} over '
          f'{summary["duration_s"]:.1f} s ({summary["storage"]})')
    return 0


def command_synth_stream(args) -> int:
    sweep_only = [name for name, value in (('--outlier-rates', args.outlier_rates),
                                           ('--frames-per-rate', args.frames_per_rate),
                                           ('--detections', args.detections), ('--rotation', args.rotation),
                                           ('--depth', args.depth)) if value is not None]
    if sweep_only:
        raise InputError(f'{", ".join(sweep_only)}: for independent views only; a --trajectory stream takes '
                         '--outlier-rate, --cars, --duration, ...')
    from ..problem import ProblemError
    try:
        summary = synthesize_stream(
            args.output, model_file=args.model, category=args.category, input_type=args.input_type, seed=args.seed,
            storage=args.storage, overwrite=args.overwrite, start_stamp_ns=args.start_stamp_ns, progress=True,
            trajectory=args.trajectory, duration_s=args.duration,
            rate_hz=STREAM_RATE_HZ if args.rate is None else args.rate,
            cars=args.cars, speed_mps=args.speed, camera=args.camera, image_width=args.width, image_height=args.height,
            fx=args.fx, fy=args.fy, camera_height_m=args.camera_height, camera_pitch_deg=args.camera_pitch,
            noise_px=args.noise_px, outlier_rate=args.outlier_rate, outlier_region=args.outlier_region,
            missing_rate=args.missing_rate, visibility_threshold=args.visibility_threshold,
            min_visible=args.min_visible, persistent_ids=args.persistent_ids)
    except ProblemError as error:
        option = STREAM_OPTIONS.get(error.field, '--' + error.field.replace('_', '-'))
        raise InputError(f'{option}: {error}') from None
    print(f'wrote {summary["bag"]}: {summary["frames"]} frames of {summary["input_type"]} over '
          f'{summary["duration_s"]:.1f} s, {summary["cars"]} cars ({args.trajectory}), {summary["detections"]} '
          f'detections ({summary["storage"]})')
    return 0


def command_info(args) -> int:
    info = bag_info(args.bag)
    print(f'{info.path}: {info.storage}, rosbag2 version {info.version}, {info.message_count} messages, '
          f'{info.duration_s:.3f} s')
    for topic in sorted(info.topics.values(), key=lambda t: t.name):
        print(f'  {topic.name:40} {topic.msgtype:40} {topic.message_count}')
    for key, value in info.custom_data.items():
        print(f'  custom_data {key}: {value[:200]}{"..." if len(value) > 200 else ""}')
    return 0


def _with_rclpy(name: str, body) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        return body(node, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def command_play(args) -> int:
    remap = parse_remaps(args.remap)

    def body(node, executor):
        player = Player(node, args.bag, topics=args.topics, remap=remap, rate=args.rate,
                        start_offset_s=args.start_offset, loop=args.loop)
        if args.wait_for_subscribers and not player.wait_for_subscribers(args.wait_for_subscribers, args.wait_timeout):
            raise InputError(f'--wait-for-subscribers: not every topic had {args.wait_for_subscribers} subscribers '
                             f'after {args.wait_timeout:g} s')
        counts = player.play(progress=args.progress)
        if not player.wait_for_delivery():
            print('play: some subscribers did not acknowledge every message within 5 s', file=sys.stderr)
        print(f'published {sum(counts.values())} messages: '
              + ', '.join(f'{player.published_topic(t)} {n}' for t, n in counts.items()))
        return 0
    return _with_rclpy('shape_bag_player', body)


def command_record(args) -> int:
    if not args.topics and not args.all:
        raise InputError('record: give topics to record, or --all')
    if args.duration is not None and not args.duration > 0:
        raise InputError(f'--duration: must be > 0 seconds, got {args.duration}')

    def body(node, executor):
        with BagWriter(args.output, storage=args.storage, overwrite=args.overwrite) as writer:
            recorder = Recorder(node, writer, topics=args.topics, all_topics=args.all, exclude=args.exclude)
            try:
                spin_until(executor, lambda: False, args.duration)
            finally:
                counts = recorder.close()
        print(f'recorded {sum(counts.values())} messages into {args.output}: '
              + ', '.join(f'{t} {n}' for t, n in sorted(counts.items())))
        if recorder.missing:
            print(f'never seen: {", ".join(recorder.missing)}', file=sys.stderr)
        return 0
    return _with_rclpy('shape_bag_recorder', body)


COMMANDS = {'synth': command_synth, 'play': command_play, 'record': command_record, 'info': command_info}


def main_unchecked(argv=None) -> int:
    args = parse_args(argv)
    return COMMANDS[args.command](args)


def main(argv=None) -> int:
    return run(main_unchecked, argv)


if __name__ == '__main__':
    sys.exit(main())
