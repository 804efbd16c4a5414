"""Pipeline results -> output messages, and node health -> /diagnostics.

The certificates (DiagnosticArray) list every detection of a frame in input order, one status
each, rejected ones included (ERROR). The PoseArray and the coefficient rows list only the
estimated detections, in the same order, so that no message carries NaN (RViz drops a whole
PoseArray that contains one): the status of an estimated detection has ``pose_index``, its
position in the PoseArray and its row in the coefficients; a rejected one has none. Each
status also carries its ``coefficients`` (space-separated), so that they can be matched to
the frame by the certificates' header (the Float64MultiArray has none).
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray
from std_msgs.msg import ColorRGBA, Float64MultiArray, Header, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from shape_estimator.pipeline import DetectionResult, FrameResult

from .keypoints import ns_to_stamp

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def level_of(result: DetectionResult) -> bytes:
    """OK: an estimate to trust (DetectionResult.trusted); WARN: estimated but suspect;
    ERROR: rejected or failed."""
    if not result.ok:
        return ERROR
    return OK if result.trusted else WARN


def status_message(result: DetectionResult) -> str:
    """The one-line text of a detection's status: the error (ERROR), else why the estimate is
    suspect (WARN) and what is proven about it."""
    if not result.ok:
        return result.error
    proof = result.estimate.certificate.reason or ('certified' if result.certified else 'not certified')
    return f'suspect: {result.suspect}; {proof}' if result.suspect else proof


def _number(value) -> str:
    value = float(value)
    return repr(value) if math.isfinite(value) else str(value).lower()


def _key_values(values: Mapping) -> list:
    return [KeyValue(key=str(key), value=_number(value) if isinstance(value, (float, np.floating)) else
                     (str(value).lower() if isinstance(value, (bool, np.bool_)) else str(value)))
            for key, value in values.items()]


def certificate_values(result: DetectionResult, pose_index: int | None = None) -> dict:
    """The KeyValues of one detection's status (strings; booleans 'true'/'false', numbers repr).
    ``pose_index``: its slot in the PoseArray and coefficient rows (estimated detections)."""
    values = {'index': result.index, 'category': result.category, 'solver': result.solver,
              'certified': result.certified, 'solve_ms': float(result.solve_ms)}
    if not result.ok:
        return values
    if pose_index is not None:
        values['pose_index'] = int(pose_index)
    estimate, certificate = result.estimate, result.estimate.certificate
    values.update({
        'relative_gap': float(certificate.relative_gap),
        'lower_bound': float(certificate.lower_bound),
        'objective': float(estimate.objective),
        'inliers': result.inliers,
        'visible': result.visible,
        'iterations': int(estimate.iterations),
        'scale': float(result.scale),
        'metric': result.metric,
    })
    if result.metric:
        values['depth'] = float(result.depth)
    if result.suspect is not None:     # the estimator's own assessment (shape_sharp)
        values['suspect'] = result.suspect
    if result.track_id:
        values['track_id'] = result.track_id
    values['coefficients'] = ' '.join(repr(float(c)) for c in result.coefficients)
    if estimate.inliers is not None:   # one '0'/'1' per keypoint, for inlier precision and recall
        values['inlier_mask'] = ''.join('1' if inlier else '0' for inlier in estimate.inliers)
    if result.perspective is not None:
        values['perspective_refined'] = result.perspective.refined
        values['reprojection_rms_px'] = float(result.perspective.reprojection_rms_px)
    return values


def _header(frame: FrameResult, fallback_stamp_ns: int) -> Header:
    stamp_ns = frame.stamp_ns if frame.stamp_ns is not None else fallback_stamp_ns
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame.frame_id)


def estimated(frame: FrameResult) -> list:
    """The estimated detections of a frame, in order: entry i is pose i and coefficient row i."""
    return [result for result in frame.results if result.ok]


def certificates_message(frame: FrameResult, stamp_ns: int, name_prefix: str) -> DiagnosticArray:
    statuses = []
    slots = {id(result): i for i, result in enumerate(estimated(frame))}
    for result in frame.results:
        statuses.append(DiagnosticStatus(level=level_of(result), name=f'{name_prefix}: detection {result.index}',
                                         message=status_message(result), hardware_id=result.category,
                                         values=_key_values(certificate_values(result, slots.get(id(result))))))
    return DiagnosticArray(header=_header(frame, stamp_ns), status=statuses)


def rejected_frame_message(error: str, stamp_ns: int, frame_id: str, name_prefix: str,
                           input_type: str) -> DiagnosticArray:
    """The answer to a message that could not be read at all: one ERROR status."""
    frame = FrameResult(stamp_ns, frame_id)
    status = DiagnosticStatus(level=ERROR, name=f'{name_prefix}: input', message=f'rejected message: {error}',
                              hardware_id=input_type, values=_key_values({'input_type': input_type}))
    return DiagnosticArray(header=_header(frame, stamp_ns), status=[status])


def failed_frame_message(error: str, stamp_ns: int, frame_id: str, name_prefix: str) -> DiagnosticArray:
    """The answer to a frame without detections that could not be estimated: one ERROR status."""
    frame = FrameResult(stamp_ns, frame_id)
    status = DiagnosticStatus(level=ERROR, name=f'{name_prefix}: frame', message=f'frame not estimated: {error}')
    return DiagnosticArray(header=_header(frame, stamp_ns), status=[status])


def poses_message(frame: FrameResult, stamp_ns: int) -> PoseArray:
    """The poses of the estimated detections (a rejected detection has none: see the module
    docstring), in order."""
    poses = []
    for result in estimated(frame):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in result.position)
        q = result.quaternion
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
        poses.append(pose)
    return PoseArray(header=_header(frame, stamp_ns), poses=poses)


def coefficients_message(frame: FrameResult, num_coefficients: int) -> Float64MultiArray:
    """layout [estimated detections D, coefficients K] with K = ``num_coefficients`` (the
    largest K of the loaded models, so that the layout is the same for every frame); row i is
    the detection of pose i; rows of models with fewer shapes are padded with 0 (a basis shape
    the model does not have has weight 0)."""
    results = estimated(frame)
    rows = np.zeros((len(results), num_coefficients))
    for row, result in enumerate(results):
        rows[row, :len(result.coefficients)] = result.coefficients
    message = Float64MultiArray()
    message.layout.dim = [
        MultiArrayDimension(label='detections', size=rows.shape[0], stride=rows.size),
        MultiArrayDimension(label='coefficients', size=num_coefficients, stride=num_coefficients),
    ]
    message.data = rows.ravel().tolist()
    return message


def markers_message(frame: FrameResult, stamp_ns: int, edges_by_category: Mapping, scale: float,
                    namespace: str = 'shape_estimator') -> MarkerArray:
    """A DELETEALL, then per estimated detection a SPHERE_LIST of the reconstructed keypoints
    (id = detection index, green when certified, orange when not) and a LINE_LIST of the
    model's edges, in the pose's frame and units (metres with intrinsics, else pixels)."""
    header = _header(frame, stamp_ns)
    markers = [Marker(header=header, ns=namespace, action=Marker.DELETEALL)]
    for result in frame.results:
        if not result.ok:
            continue
        color = ColorRGBA(r=0.1, g=0.9, b=0.2, a=1.0) if result.certified else ColorRGBA(r=1.0, g=0.6, b=0.0, a=1.0)
        points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in result.keypoints_camera]
        spheres = Marker(header=header, ns=f'{namespace}/keypoints', id=int(result.index), type=Marker.SPHERE_LIST,
                         action=Marker.ADD, points=points, color=color)
        spheres.pose.orientation.w = 1.0
        spheres.scale.x = spheres.scale.y = spheres.scale.z = float(scale)
        markers.append(spheres)
        edges = edges_by_category.get(result.category, ())
        if edges:
            lines = Marker(header=header, ns=f'{namespace}/edges', id=int(result.index), type=Marker.LINE_LIST,
                           action=Marker.ADD, points=[points[i] for edge in edges for i in edge], color=color)
            lines.pose.orientation.w = 1.0
            lines.scale.x = float(scale) / 3.0
            markers.append(lines)
    return MarkerArray(markers=markers)


def health_message(name: str, level: bytes, message: str, values: Mapping, stamp_ns: int,
                   hardware_id: str = '') -> DiagnosticArray:
    """Node health for /diagnostics: one status with the given KeyValues."""
    return DiagnosticArray(header=Header(stamp=ns_to_stamp(stamp_ns)), status=[DiagnosticStatus(level=level, name=name, message=message,
                                                                   hardware_id=hardware_id,
                                                                   values=_key_values(values))])


def status_values(status: DiagnosticStatus) -> dict:
    """KeyValues of a status as a dict of strings (for tools and tests)."""
    return {kv.key: kv.value for kv in status.values}
