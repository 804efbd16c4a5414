"""Pipeline results <-> shape_estimator_msgs/ShapeEstimateArray, the node's typed output.

One message per frame (``~/estimates``): the input's header and, per detection in input order,
a ShapeEstimate with everything the other outputs spread over a PoseArray, a
Float64MultiArray and a DiagnosticArray (see shape_estimator_msgs/msg/*.msg for every field).
A rejected detection keeps its entry: level ERROR, its reason, the identity pose, no
coefficients. No value is NaN, every pose, coefficient and keypoint is finite (an estimate that
is not becomes an ERROR entry); the only non-finite values are certificate.lower_bound (-inf)
and certificate.relative_gap (+inf) when the solver proves nothing, as in
shape_estimator.certificate.Certificate.none, and reprojection_rms (+inf) when a keypoint of the
pose lies behind the camera.

This is the only module that knows the message type. The generated Python package
``shape_estimator_msgs`` (built by ``make setup``, or colcon) is imported only where a
message object is built; reading the type's definition for rosbags
(:func:`register_rosbags_types`) and turning a received message back into the evaluation's
estimates (:func:`estimated_frame_from_message`, which takes rclpy and rosbags message
objects alike) need only the .msg files.
"""
from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

PACKAGE = 'shape_estimator_msgs'
# Dependencies first (rosbags registers them in one go, but the order documents the nesting).
MESSAGE_NAMES = ('ShapeCertificate', 'ShapeEstimate', 'ShapeEstimateArray')
FRAME_MSGTYPE = f'{PACKAGE}/msg/ShapeEstimateArray'
TOPIC_NAME = 'estimates'          # the node publishes on ~/estimates
# ShapeEstimate's levels (the values of diagnostic_msgs/DiagnosticStatus).
OK, WARN, ERROR = 0, 1, 2
COEFFICIENT_CONVENTIONS = ('normalized', 'weak_perspective')
IDENTITY_QUATERNION = (0.0, 0.0, 0.0, 1.0)   # x, y, z, w


class DefinitionsNotFound(FileNotFoundError):
    """The .msg files of shape_estimator_msgs are in none of the places searched."""


# ---------------------------------------------------------------------------- definitions
def definition_directories() -> list[Path]:
    """Where the .msg files may be, most specific first: the ament index (colcon installs,
    and venvs with AMENT_PREFIX_PATH set), <sys.prefix>/share (make setup installs there),
    the source tree."""
    candidates = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            candidates.append(Path(get_package_share_directory(PACKAGE)) / 'msg')
        except (PackageNotFoundError, LookupError, ValueError):
            pass
    except ImportError:
        pass
    candidates.append(Path(sys.prefix) / 'share' / PACKAGE / 'msg')
    candidates.append(Path(__file__).resolve().parent.parent / PACKAGE / 'msg')
    unique = []
    for candidate in candidates:
        if candidate not in unique:
            unique.append(candidate)
    return unique


def message_definitions() -> dict:
    """{'shape_estimator_msgs/msg/Name': .msg text} from the first directory that has them all."""
    for directory in definition_directories():
        paths = [directory / f'{name}.msg' for name in MESSAGE_NAMES]
        if all(path.is_file() for path in paths):
            return {f'{PACKAGE}/msg/{path.stem}': path.read_text() for path in paths}
    raise DefinitionsNotFound(f'{PACKAGE}: .msg files not found; searched '
                              + ', '.join(str(d) for d in definition_directories()))


def register_rosbags_types(typestore) -> bool:
    """Register the messages with a rosbags type store (from their .msg text), so that bags
    with the typed topic can be written and read. False when the definitions are not found."""
    from rosbags.typesys import get_types_from_msg
    try:
        definitions = message_definitions()
    except DefinitionsNotFound:
        return False
    types = {}
    for msgtype, text in definitions.items():
        types.update(get_types_from_msg(text, msgtype))
    typestore.register(types)
    return True


def message_type():
    """The rclpy class of the per-frame message, ShapeEstimateArray (for publishers and
    subscriptions; needs the built package)."""
    from shape_estimator_msgs.msg import ShapeEstimateArray
    return ShapeEstimateArray


# ---------------------------------------------------------------------------- results -> message
def _float(value, if_nan: float = 0.0) -> float:
    value = float(value)
    return if_nan if math.isnan(value) else value


def _finite_vector(values) -> list | None:
    array = np.asarray(values, dtype=float).ravel()
    return array.tolist() if np.all(np.isfinite(array)) else None


def _rejected(result, message_types, reason: str, coefficient_output: str):
    """The entry of a detection without an estimate: level ERROR and why."""
    ShapeEstimate, ShapeCertificate = message_types
    entry = ShapeEstimate(index=int(result.index), track_id=str(result.track_id), category=str(result.category),
                          solver=str(result.solver), level=ERROR, message=reason, coefficient_convention=coefficient_output,
                          solve_time=_float(result.solve_ms) / 1e3)
    entry.pose.orientation.w = 1.0
    entry.certificate = ShapeCertificate(certified=False, objective=0.0, lower_bound=-math.inf,
                                         relative_gap=math.inf, gap_tolerance=0.0, reason=reason)
    return entry


def estimate_entry(result, coefficient_output: str = 'normalized', message_types=None):
    """One ShapeEstimate from a shape_estimator.pipeline.DetectionResult.

    ``coefficient_output``: the pipeline's convention of ``result.coefficients``
    (PipelineConfig.coefficient_output)."""
    from geometry_msgs.msg import Point

    from .estimates import level_of, status_message
    if message_types is None:
        from shape_estimator_msgs.msg import ShapeCertificate, ShapeEstimate
        message_types = (ShapeEstimate, ShapeCertificate)
    if coefficient_output not in COEFFICIENT_CONVENTIONS:
        raise ValueError(f'coefficient_output: {coefficient_output!r} is not one of '
                         f'{", ".join(COEFFICIENT_CONVENTIONS)}')
    if not result.ok:
        return _rejected(result, message_types, result.error, coefficient_output)
    position, quaternion = _finite_vector(result.position), _finite_vector(result.quaternion)
    coefficients = _finite_vector(result.coefficients)
    keypoints = (np.zeros((0, 3)) if result.keypoints_camera is None
                 else np.asarray(result.keypoints_camera, dtype=float).reshape(-1, 3))
    scale = float(result.scale)
    bad = [name for name, ok in (('position', position is not None), ('orientation', quaternion is not None),
                                 ('coefficients', coefficients is not None), ('scale', math.isfinite(scale)),
                                 ('keypoints', bool(np.all(np.isfinite(keypoints)))))
           if not ok]
    if bad:   # a consumer (RViz, tf2) rejects NaN: say so instead of publishing it
        return _rejected(result, message_types, f'{result.solver} returned a non-finite {", ".join(bad)}',
                         coefficient_output)
    ShapeEstimate, ShapeCertificate = message_types
    estimate, certificate = result.estimate, result.estimate.certificate
    entry = ShapeEstimate(index=int(result.index), track_id=str(result.track_id), category=str(result.category),
                          solver=str(result.solver), level=ord(level_of(result)),
                          message=status_message(result),
                          metric=bool(result.metric), units=str(result.units),
                          coefficient_convention=coefficient_output, coefficients=coefficients, scale=scale,
                          keypoints=[Point(x=x, y=y, z=z) for x, y, z in keypoints.tolist()],
                          visible_keypoints=int(result.visible), inlier_keypoints=int(result.inliers),
                          iterations=int(estimate.iterations), solve_time=_float(result.solve_ms) / 1e3)
    if estimate.inliers is not None:
        entry.inliers = [bool(v) for v in np.asarray(estimate.inliers, dtype=bool)]
    fused = _finite_vector(result.fused_coefficients) if result.fused_coefficients is not None else None
    if fused:
        entry.fused_coefficients = fused
    fused_position = None if result.fused_position is None else _finite_vector(result.fused_position)
    fused_quaternion = None if result.fused_quaternion is None else _finite_vector(result.fused_quaternion)
    if fused_position and fused_quaternion:
        entry.fused_pose_valid = True
        entry.fused_pose.position.x, entry.fused_pose.position.y, entry.fused_pose.position.z = fused_position
        (entry.fused_pose.orientation.x, entry.fused_pose.orientation.y, entry.fused_pose.orientation.z,
         entry.fused_pose.orientation.w) = fused_quaternion
    entry.pose.position.x, entry.pose.position.y, entry.pose.position.z = position
    (entry.pose.orientation.x, entry.pose.orientation.y, entry.pose.orientation.z,
     entry.pose.orientation.w) = quaternion
    if result.perspective is not None:
        entry.perspective_refined = bool(result.perspective.refined)
        entry.reprojection_rms = _float(result.perspective.reprojection_rms_px, math.inf)
    entry.certificate = ShapeCertificate(certified=bool(result.certified),
                                         objective=_float(estimate.objective, math.inf),
                                         lower_bound=_float(certificate.lower_bound, -math.inf),
                                         relative_gap=_float(certificate.relative_gap, math.inf),
                                         gap_tolerance=_float(certificate.gap_tolerance),
                                         reason=str(certificate.reason))
    return entry


def estimates_message(frame, stamp_ns: int, coefficient_output: str = 'normalized',
                      track_certified_ns: Mapping[str, int] | None = None):
    """The ShapeEstimateArray of a shape_estimator.pipeline.FrameResult. ``stamp_ns``: the
    stamp for a frame without one (a header-less input), as for the node's other outputs.
    ``track_certified_ns``: track id -> stamp (ns) of the track's newest certified frame, for
    ``track_certified_stamp``; an entry certified itself gives its own stamp."""
    from shape_estimator_msgs.msg import ShapeCertificate, ShapeEstimate, ShapeEstimateArray
    from std_msgs.msg import Header

    from .keypoints import ns_to_stamp
    stamp = int(frame.stamp_ns if frame.stamp_ns is not None else stamp_ns)
    types = (ShapeEstimate, ShapeCertificate)
    track_certified_ns = track_certified_ns or {}
    entries = []
    for result in frame.results:
        entry = estimate_entry(result, coefficient_output, types)
        certified_ns = stamp if result.certified else track_certified_ns.get(str(result.track_id))
        if result.track_id and certified_ns is not None:
            entry.track_certified_stamp = ns_to_stamp(int(certified_ns))
        entries.append(entry)
    return ShapeEstimateArray(header=Header(stamp=ns_to_stamp(stamp), frame_id=str(frame.frame_id)),
                              estimates=entries, process_time=_float(frame.process_ms) / 1e3)


# ---------------------------------------------------------------------------- message -> estimates
def stamp_ns_of(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def pose_of(pose) -> tuple:
    """(rotation (3, 3), position (3,)) of a geometry_msgs/Pose (rclpy or rosbags); (None,
    None) when its orientation is not a finite, non-zero quaternion."""
    from scipy.spatial.transform import Rotation
    orientation, position = pose.orientation, pose.position
    quaternion = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=float)
    if not (np.all(np.isfinite(quaternion)) and np.linalg.norm(quaternion) > 0):
        return None, None
    return Rotation.from_quat(quaternion).as_matrix(), np.array([position.x, position.y, position.z], dtype=float)


def estimated_detection(entry):
    """shape_estimator.evaluation.EstimatedDetection of one ShapeEstimate (an rclpy or a
    rosbags message object): what shape-eval needs from the node's outputs."""
    from shape_estimator.evaluation import EstimatedDetection
    index, solve_ms, track_id = int(entry.index), float(entry.solve_time) * 1e3, str(entry.track_id)
    if int(entry.level) >= ERROR:
        return EstimatedDetection(index=index, failed=True, message=str(entry.message), solve_ms=solve_ms,
                                  track_id=track_id)
    rotation, position = pose_of(entry.pose)
    if rotation is None:
        return EstimatedDetection(index=index, failed=True, message='no pose', solve_ms=solve_ms,
                                  track_id=track_id)
    inliers = np.asarray(entry.inliers, dtype=bool)
    fused = np.asarray(entry.fused_coefficients, dtype=float)
    fused_rotation = fused_position = None
    if bool(getattr(entry, 'fused_pose_valid', False)):   # bags recorded before the field have none
        fused_rotation, fused_position = pose_of(entry.fused_pose)
    return EstimatedDetection(
        index=index, failed=False, certified=bool(entry.certificate.certified), message=str(entry.message),
        rotation=rotation, position=position, metric=bool(entry.metric),
        coefficients=np.asarray(entry.coefficients, dtype=float),
        relative_gap=float(entry.certificate.relative_gap), solve_ms=solve_ms,
        inliers=inliers if inliers.size else None, inlier_count=int(entry.inlier_keypoints), track_id=track_id,
        fused_coefficients=fused if fused.size else None, fused_rotation=fused_rotation, fused_position=fused_position)


def estimated_frame_from_message(message, latency_ms: float = float('nan')):
    """shape_estimator.evaluation.EstimatedFrame of a ShapeEstimateArray (rclpy or rosbags)."""
    from shape_estimator.evaluation import EstimatedFrame
    return EstimatedFrame(stamp_ns_of(message.header), tuple(estimated_detection(e) for e in message.estimates),
                          float(latency_ms))
