"""shape-eval: evaluate pose and shape estimates in a bag against its ground truth.

    shape-eval BAG [BAG ...] [--report-dir DIR] [--node /shape_estimator]      (live outputs)
    shape-eval BAG --offline [--solver NAME] [--noise-bound PX] [--report-dir DIR]

Live: the bags (merged) hold the inputs, the ground truth (from ``shape-bag synth``, replayed)
and the node's outputs, as ``shape-bag record`` writes them: ``NODE/estimates`` (the typed
shape_estimator_msgs/ShapeEstimateArray, preferred when present) or ``NODE/poses``,
``NODE/coefficients`` and ``NODE/certificates``; ``NODE/certified`` (the background
certificates, when recorded); and ``/diagnostics``. Offline: the
estimator runs in this process on the bag's inputs through shape_estimator.pipeline (the
node's code, no DDS), with the intrinsics of the bag's camera_info.

Matching by stamp (see shape_estimator.evaluation):
- header-stamped inputs (PointCloud2, PolygonStamped): the node copies the input stamp into
  its outputs, and the truth's stamp_ns is that stamp: exact matching;
- Float32MultiArray (no header): a frame is timed by its bag timestamp (the truth message's
  and the input's; equal in a synthesized bag, a few ms apart in a recorded one), and the
  node stamps its outputs with its clock at reception: the nearest within --tolerance-ms
  (default 40 % of the frame period) matches.
Within the node's outputs, PoseArray and DiagnosticArray carry the stamp; the
coefficients (Float64MultiArray, no header) are paired with the poses in publication order.

Output: a Markdown summary on stdout, and in the report directory report.md, report.json,
detections.csv and the plots (errors_by_outlier_rate.png, latency_histogram.png,
certified_rate.png); for a stream (truth with track ids) the per-track report too
(shape_estimator.evaluation.track_report; tracks.csv). A truth frame without outputs is reported
as missing.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ..bag import SCENE_METADATA_KEY, BagError, bag_info, read_messages
from ..evaluation import (EstimatedDetection, EstimatedFrame, TruthFrame, estimated_frame, evaluate,
                          markdown_summary, write_report)
from ..solvers import SOLVERS
from .bag import SYNTH_TOPICS, Progress, message_class
from .common import InputError, run

DEFAULT_NODE = '/shape_estimator'
INPUT_TYPE_OF = {'sensor_msgs/msg/PointCloud2': 'point_cloud2',
                 'std_msgs/msg/Float32MultiArray': 'float32_multi_array',
                 'geometry_msgs/msg/PolygonStamped': 'polygon_stamped'}
HEADERLESS_INPUTS = ('float32_multi_array',)
TOLERANCE_FRACTION_OF_PERIOD = 0.4
DIAGNOSTIC_ERROR = 2
TYPED_TOPIC = 'estimates'          # NODE/estimates: shape_estimator_msgs/ShapeEstimateArray, preferred
CERTIFIED_TOPIC = 'certified'      # NODE/certified: background certificates, the same type


def _deserialize(message):
    from rclpy.serialization import deserialize_message
    return deserialize_message(message.data, message_class(message.msgtype))


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _level(status) -> int:
    level = status.level
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


# ---------------------------------------------------------------------------- reading a bag
class BagContents:
    """The messages shape-eval needs from one or more bags, in bag-timestamp order."""

    def __init__(self, bags, input_topic: str, truth_topic: str, camera_info_topic: str, node: str):
        self.bags = [Path(b) for b in bags]
        self.infos = [bag_info(b) for b in self.bags]
        self.input_topic, self.truth_topic, self.camera_info_topic = input_topic, truth_topic, camera_info_topic
        self.node = node.rstrip('/') or DEFAULT_NODE
        topics = {}
        for info in self.infos:
            for name, topic in info.topics.items():
                if name in topics and topics[name] != topic.msgtype:
                    raise BagError(f'{name}: type {topics[name]} in one bag, {topic.msgtype} in another')
                topics[name] = topic.msgtype
        self.topics = topics
        if truth_topic not in topics:
            raise BagError(f'{truth_topic}: no ground truth in {", ".join(map(str, self.bags))} '
                           f'(topics: {", ".join(sorted(topics))}); write the bag with shape-bag synth')
        self.scene_metadata = next((i.custom_json(SCENE_METADATA_KEY) for i in self.infos
                                    if SCENE_METADATA_KEY in i.custom_data), None)

    def output_topic(self, name: str) -> str:
        return f'{self.node}/{name}'

    @property
    def input_type(self) -> str | None:
        msgtype = self.topics.get(self.input_topic)
        if msgtype is None:
            return None
        if msgtype not in INPUT_TYPE_OF:
            raise BagError(f'{self.input_topic}: type {msgtype} is not a keypoint input '
                           f'({", ".join(INPUT_TYPE_OF)})')
        return INPUT_TYPE_OF[msgtype]

    def messages(self, topics):
        """Messages of ``topics`` from all bags, merged in bag-timestamp order."""
        streams = [list(read_messages(bag, [t for t in topics if t in info.topics]))
                   for bag, info in zip(self.bags, self.infos)]
        merged = [m for stream in streams for m in stream]
        merged.sort(key=lambda m: m.timestamp_ns)
        return merged

    def truth_frames(self, headerless: bool) -> list:
        """The truth frames; for header-less inputs keyed by their bag timestamp (see above)."""
        frames = []
        for message in self.messages([self.truth_topic]):
            try:
                data = json.loads(_deserialize(message).data)
            except json.JSONDecodeError as error:
                raise BagError(f'{self.truth_topic}: message at {message.timestamp_ns} is not JSON ({error.msg})') from None
            frame = TruthFrame.from_dict(data)
            if headerless:
                frame = TruthFrame(message.timestamp_ns, frame.frame, frame.outlier_rate, frame.detections,
                                   frame.models)
            frames.append(frame)
        return frames

    def intrinsics(self):
        """Intrinsics of the first camera_info message, or None when there is none."""
        from msg_adapters.camera_info import intrinsics_from_camera_info
        for message in self.messages([self.camera_info_topic]):
            return intrinsics_from_camera_info(_deserialize(message))
        return None


def default_tolerance_ns(truth_frames) -> int:
    stamps = np.array(sorted(f.stamp_ns for f in truth_frames), dtype=np.int64)
    if len(stamps) < 2:
        return 50_000_000
    period = float(np.median(np.diff(stamps)))
    return max(int(TOLERANCE_FRACTION_OF_PERIOD * period), 1_000_000)


def models_for(truth_frames, overrides) -> dict:
    """{category: BasisModel} from --model CATEGORY=FILE, else the files the truth names."""
    from ..pipeline import load_models
    files = {}
    for frame in truth_frames:
        files.update(frame.models)
    files.update(overrides)
    if not files:
        return {}
    return load_models(list(files), list(files.values()))


# ---------------------------------------------------------------------------- live outputs
def _estimated_detection(pose, coefficients_row, status) -> EstimatedDetection:
    from scipy.spatial.transform import Rotation
    values = {kv.key: kv.value for kv in status.values}
    failed = _level(status) >= DIAGNOSTIC_ERROR
    index = int(values.get('index', -1))
    solve_ms = float(values.get('solve_ms', 'nan'))
    if failed or pose is None:
        return EstimatedDetection(index=index, failed=True, message=status.message, solve_ms=solve_ms)
    quaternion = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    position = np.array([pose.position.x, pose.position.y, pose.position.z])
    if not (np.all(np.isfinite(quaternion)) and np.linalg.norm(quaternion) > 0):
        return EstimatedDetection(index=index, failed=True, message='no pose', solve_ms=solve_ms)
    mask = values.get('inlier_mask')
    inliers = np.array([c == '1' for c in mask]) if mask else None
    count = values.get('inliers')
    return EstimatedDetection(
        index=index, failed=False, certified=values.get('certified') == 'true', message=status.message,
        rotation=Rotation.from_quat(quaternion).as_matrix(), position=position,
        metric=values.get('metric') == 'true', coefficients=coefficients_row,
        relative_gap=float(values.get('relative_gap', 'nan')), solve_ms=solve_ms, inliers=inliers,
        inlier_count=int(count) if count not in (None, '') else None)


def live_estimates(contents: BagContents, headerless: bool) -> tuple[list, dict]:
    """EstimatedFrames from the node's recorded outputs, and what /diagnostics said: from its
    typed output NODE/estimates when the bags have it, else from poses, coefficients and
    certificates."""
    if contents.output_topic(TYPED_TOPIC) in contents.topics:
        return typed_estimates(contents, headerless)
    poses_topic, coefficients_topic, certificates_topic = (contents.output_topic(n) for n in
                                                           ('poses', 'coefficients', 'certificates'))
    present = [t for t in (poses_topic, coefficients_topic, certificates_topic) if t in contents.topics]
    if certificates_topic not in contents.topics:
        raise BagError(f'{certificates_topic}: not in the bag(s) (topics: {", ".join(sorted(contents.topics))}); '
                       'record the node outputs, pass --node, or use --offline')
    messages = contents.messages(present + [contents.input_topic, '/diagnostics'])
    poses, coefficients, certificates, inputs, health = [], [], [], [], {}
    for message in messages:
        if message.topic == poses_topic:
            poses.append((message.timestamp_ns, _deserialize(message)))
        elif message.topic == coefficients_topic:
            coefficients.append((message.timestamp_ns, _deserialize(message)))
        elif message.topic == certificates_topic:
            certificates.append((message.timestamp_ns, _deserialize(message)))
        else:
            health = _input_or_health(message, contents, headerless, inputs, health)
    rows_by_pose = _pair_coefficients(poses, coefficients)
    poses_by_stamp = {_stamp_ns(p.header): (p, rows) for (_, p), rows in zip(poses, rows_by_pose)}
    input_received = {} if headerless else {stamp: received for stamp, received in inputs}
    frames = []
    for received, array in certificates:
        stamp = _stamp_ns(array.header)
        pose_array, rows = poses_by_stamp.get(stamp, (None, None))
        detections = []
        for position, status in enumerate(array.status):
            # The PoseArray and the coefficient rows hold the estimated detections only; each
            # status names its slot ('pose_index'; bags of older nodes: one slot per status).
            values = {kv.key: kv.value for kv in status.values}
            slot = int(values['pose_index']) if 'pose_index' in values else (None if 'pose_index' in
                                                                             _slot_keys(array) else position)
            pose = (pose_array.poses[slot] if pose_array is not None and slot is not None
                    and slot < len(pose_array.poses) else None)
            row = rows[slot] if rows is not None and slot is not None and slot < len(rows) else None
            detections.append(_estimated_detection(pose, row, status))
        sent = stamp if headerless else input_received.get(stamp)
        latency = (received - sent) / 1e6 if sent is not None else float('nan')
        frames.append(EstimatedFrame(stamp, tuple(detections), latency))
    return frames, {'health': health, 'inputs_seen': len(inputs) if contents.input_topic in contents.topics else None}


def _input_or_health(message, contents: BagContents, headerless: bool, inputs: list, health: dict) -> dict:
    """What both readers of the node's outputs take from the other recorded topics: an input
    message's stamps (appended to ``inputs``: the bag time alone for header-less inputs, else
    (header stamp, bag time)); returns the node's latest health report (``health`` unchanged
    for other messages)."""
    if message.topic == contents.input_topic:
        inputs.append(message.timestamp_ns if headerless else
                      (_stamp_ns(_deserialize(message).header), message.timestamp_ns))
    elif message.topic == '/diagnostics':
        for status in _deserialize(message).status:
            if status.name == f'{contents.node}: health':
                health = {kv.key: kv.value for kv in status.values}
    return health


def _slot_keys(array) -> set:
    """The value keys any status of a certificates message carries (a node that names pose slots
    names them for every estimated detection)."""
    return {kv.key for status in array.status for kv in status.values}


def _typed_message(contents: BagContents, message):
    """A recorded shape_estimator_msgs/ShapeEstimateArray (read with rosbags from the .msg
    definitions: the generated Python package is not needed)."""
    from msg_adapters.typed import FRAME_MSGTYPE

    from ..bag import deserialize
    if contents.topics[message.topic] != FRAME_MSGTYPE:
        raise BagError(f'{message.topic}: type {contents.topics[message.topic]}, expected {FRAME_MSGTYPE}')
    try:
        return deserialize(message)
    except Exception as error:   # rosbags raises several types on a definition mismatch
        raise BagError(f'{message.topic}: message at {message.timestamp_ns} does not match the '
                       f'{FRAME_MSGTYPE} definition ({type(error).__name__}: {error})') from None


def typed_estimates(contents: BagContents, headerless: bool) -> tuple[list, dict]:
    """EstimatedFrames from NODE/estimates (shape_estimator_msgs/ShapeEstimateArray)."""
    from msg_adapters.typed import estimated_frame_from_message

    topic = contents.output_topic(TYPED_TOPIC)
    estimates, inputs, health = [], [], {}
    for message in contents.messages([topic, contents.input_topic, '/diagnostics']):
        if message.topic == topic:
            estimates.append((message.timestamp_ns, _typed_message(contents, message)))
        else:
            health = _input_or_health(message, contents, headerless, inputs, health)
    input_received = {} if headerless else {stamp: received for stamp, received in inputs}
    frames = []
    for received, array in estimates:
        stamp = _stamp_ns(array.header)
        sent = stamp if headerless else input_received.get(stamp)
        latency = (received - sent) / 1e6 if sent is not None else float('nan')
        frames.append(estimated_frame_from_message(array, latency))
    return frames, {'health': health, 'inputs_seen': len(inputs) if contents.input_topic in contents.topics else None}


def certificate_frames(contents: BagContents) -> list | None:
    """The node's background certificates (NODE/certified, the typed message: each with the
    stamp of the frame it proves and the track id), or None when the bags do not have the topic."""
    from msg_adapters.typed import estimated_frame_from_message
    topic = contents.output_topic(CERTIFIED_TOPIC)
    if topic not in contents.topics:
        return None
    return [estimated_frame_from_message(_typed_message(contents, message)) for message in contents.messages([topic])]


def _pair_coefficients(poses, coefficients) -> list:
    """Coefficient rows for each PoseArray: the node publishes one of each per frame, poses
    first, so they pair in order; if counts differ, the first coefficients received after
    the poses (within 1 s) are taken."""
    def rows(array):
        dims = array.layout.dim
        values = np.asarray(array.data, dtype=float)
        if len(dims) == 2 and dims[0].size * dims[1].size == len(values):
            return values.reshape(dims[0].size, dims[1].size)
        return None
    if len(poses) == len(coefficients):
        return [rows(c) for _, c in coefficients]
    paired, times = [], np.array([t for t, _ in coefficients], dtype=np.int64)
    for received, _ in poses:
        after = np.flatnonzero((times >= received) & (times - received < 1_000_000_000))
        paired.append(rows(coefficients[after[0]][1]) if after.size else None)
    return paired


# ---------------------------------------------------------------------------- offline
def offline_estimates(contents: BagContents, args, models: dict, show_progress: bool) -> tuple[list, dict]:
    """Run the pipeline on every input message of the bag (the node's code path, no DDS)."""
    from msg_adapters.keypoints import frame_from_message, message_type

    from ..detections import DetectionError, Frame
    from ..pipeline import EstimationPipeline, FrameResult, PipelineConfig

    input_type = contents.input_type
    if input_type is None:
        raise BagError(f'{contents.input_topic}: no inputs in the bag(s) to estimate from (--input-topic)')
    if not models:
        raise InputError('--model: no model for the estimator (the truth names none); pass --model CATEGORY=FILE')
    intrinsics = None if args.no_intrinsics else contents.intrinsics()
    options = {'solver': args.solver, 'intrinsics': intrinsics}
    for name in ('noise_bound', 'alpha', 'gap_tolerance'):
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    pipeline = EstimationPipeline(models, PipelineConfig(**options))
    categories = list(models)
    default_category = args.category or categories[0]
    messages = contents.messages([contents.input_topic])
    bar = Progress(len(messages), 'estimate', enabled=show_progress)
    cls = message_type(input_type)
    from rclpy.serialization import deserialize_message
    frames = []
    for message in messages:
        stamp_override = message.timestamp_ns if input_type in HEADERLESS_INPUTS else None
        ros_message = deserialize_message(message.data, cls)
        try:
            frame = frame_from_message(input_type, ros_message, categories, default_category)
        except DetectionError as error:
            stamp = stamp_override if stamp_override is not None else _stamp_ns(ros_message.header)
            frames.append(EstimatedFrame(stamp, (EstimatedDetection(index=0, failed=True, message=str(error)),)))
            bar.update()
            continue
        if stamp_override is not None:
            frame = Frame(stamp_override, frame.frame_id, frame.detections)
        result: FrameResult = pipeline.process(frame)
        frames.append(estimated_frame(result))
        done = sum(d.certified for d in frames[-1].detections)
        bar.update(note=f'{done}/{len(frames[-1].detections)} certified, {result.process_ms:.0f} ms')
    config = pipeline.config
    return frames, {'solver': config.solver, 'noise_bound_px': config.noise_bound, 'alpha': config.alpha,
                    'metric': intrinsics is not None, 'inputs_seen': len(messages)}


# ---------------------------------------------------------------------------- command line
def parse_args(argv):
    parser = argparse.ArgumentParser(prog='shape-eval', description=__doc__.split('\n\n')[0])
    parser.add_argument('bags', nargs='+', help='bag directories (merged)')
    parser.add_argument('--offline', action='store_true', help='run the estimator in-process on the inputs')
    parser.add_argument('--report-dir', default=None, help='where to write the report (default: BAG_report)')
    parser.add_argument('--no-plots', action='store_true')
    parser.add_argument('--node', default=DEFAULT_NODE, help=f'node whose outputs to read (default {DEFAULT_NODE})')
    parser.add_argument('--input-topic', default=SYNTH_TOPICS['keypoints'])
    parser.add_argument('--truth-topic', default=SYNTH_TOPICS['truth'])
    parser.add_argument('--camera-info-topic', default=SYNTH_TOPICS['camera_info'])
    parser.add_argument('--model', action='append', default=[], metavar='CATEGORY=FILE',
                        help='model for a category (default: the files named by the ground truth)')
    parser.add_argument('--tolerance-ms', type=float, default=None,
                        help='header-less inputs: largest stamp difference that matches (default: 40 %% of the period)')
    parser.add_argument('--solver', default='shape_sharp', choices=sorted(SOLVERS), help='--offline: solver')
    parser.add_argument('--noise-bound', type=float, default=None, help='--offline: inlier bound in pixels')
    parser.add_argument('--alpha', type=float, default=None, help='--offline: lasso weight')
    parser.add_argument('--gap-tolerance', type=float, default=None, help='--offline: certificate gap tolerance')
    parser.add_argument('--category', default='', help='--offline: category of header-less detections')
    parser.add_argument('--no-intrinsics', action='store_true', help='--offline: ignore camera_info (image-plane poses)')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    return parser.parse_args(argv)


def parse_model_overrides(items) -> dict:
    overrides = {}
    for item in items:
        if '=' not in item:
            raise InputError(f'--model: expected CATEGORY=FILE, got {item!r}')
        category, path = item.split('=', 1)
        overrides[category.strip()] = path.strip()
    return overrides


def evaluate_bags(args, show_progress: bool = True):
    """The evaluation the arguments ask for (shape_estimator.evaluation.Evaluation)."""
    contents = BagContents(args.bags, args.input_topic, args.truth_topic, args.camera_info_topic, args.node)
    input_type = contents.input_type
    if input_type is None and contents.scene_metadata:
        input_type = contents.scene_metadata.get('input_type')
    headerless = input_type in HEADERLESS_INPUTS
    truth = contents.truth_frames(headerless)
    if not truth:
        raise BagError(f'{args.truth_topic}: no ground-truth frames in the bag(s)')
    models = models_for(truth, parse_model_overrides(args.model))
    if args.offline:
        estimates, extra = offline_estimates(contents, args, models, show_progress)
        info = {'mode': 'offline', 'bag': ', '.join(map(str, contents.bags)), 'input_type': input_type, **extra}
        dropped = 0
        certificates = None
    else:
        estimates, extra = live_estimates(contents, headerless)
        certificates = certificate_frames(contents)
        health = extra['health']
        dropped = int(health['frames_dropped']) if 'frames_dropped' in health else None
        info = {'mode': 'live', 'bag': ', '.join(map(str, contents.bags)), 'input_type': input_type,
                'node': contents.node}
        if 'solver' in health:
            info['solver'] = health['solver']
        if 'metric' in health:
            info['metric'] = health['metric'] == 'true'
    tolerance = (0 if not headerless else int(args.tolerance_ms * 1e6) if args.tolerance_ms is not None
                 else default_tolerance_ns(truth))
    return evaluate(truth, estimates, {c: m.shapes for c, m in models.items()}, tolerance_ns=tolerance,
                    dropped_frames=dropped, inputs_seen=extra.get('inputs_seen'), info=info,
                    certificate_frames=certificates)


def main_unchecked(argv=None) -> int:
    args = parse_args(argv)
    if args.tolerance_ms is not None and not args.tolerance_ms >= 0:
        raise InputError(f'--tolerance-ms: must be >= 0, got {args.tolerance_ms}')
    evaluation = evaluate_bags(args, show_progress=not args.quiet)
    report_dir = Path(args.report_dir) if args.report_dir else Path(str(Path(args.bags[0])).rstrip('/') + '_report')
    write_report(evaluation, report_dir, plots=not args.no_plots)
    sys.stdout.write(markdown_summary(evaluation, report_dir, plots=not args.no_plots))
    return 0


def main(argv=None) -> int:
    return run(main_unchecked, argv)


if __name__ == '__main__':
    sys.exit(main())
