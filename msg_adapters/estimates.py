"""Pipeline results -> output messages, and node health -> /diagnostics.

Every per-frame message lists the detections in input order, so that entry i of the
PoseArray, row i of the coefficients and status i of the certificates describe the same
detection. A rejected detection (ERROR status) keeps its slot: its pose and its coefficient
row are NaN.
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
NAN = float('nan')


def level_of(result: DetectionResult) -> bytes:
    """OK: an estimate to trust (DetectionResult.trusted); WARN: estimated but suspect;
    ERROR: rejected or failed."""
    if not result.ok:
        return ERROR
    return OK if result.trusted else WARN


def _number(value) -> str:
    value = float(value)
    return repr(value) if math.isfinite(value) else str(value).lower()


def _key_values(values: Mapping) -> list:
    return [KeyValue(key=str(key), value=_number(value) if isinstance(value, (float, np.floating)) else
                     (str(value).lower() if isinstance(value, (bool, np.bool_)) else str(value)))
            for key, value in values.items()]


def certificate_values(result: DetectionResult) -> dict:
    """The KeyValues of one detection's status (strings; booleans 'true'/'false', numbers repr)."""
    values = {'index': result.index, 'category': result.category, 'solver': result.solver,
              'certified': result.certified, 'solve_ms': float(result.solve_ms)}
    if not result.ok:
        return values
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
        'depth': float(result.depth),
    })
    if estimate.inliers is not None:   # one '0'/'1' per keypoint, for inlier precision and recall
        values['inlier_mask'] = ''.join('1' if inlier else '0' for inlier in estimate.inliers)
    if result.perspective is not None:
        values['perspective_refined'] = result.perspective.refined
        values['reprojection_rms_px'] = float(result.perspective.reprojection_rms_px)
    return values


def _header(frame: FrameResult, fallback_stamp_ns: int) -> Header:
    stamp_ns = frame.stamp_ns if frame.stamp_ns is not None else fallback_stamp_ns
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame.frame_id)


def certificates_message(frame: FrameResult, stamp_ns: int, name_prefix: str) -> DiagnosticArray:
    statuses = []
    for result in frame.results:
        if result.ok:
            message = result.estimate.certificate.reason or ('certified' if result.certified else 'not certified')
        else:
            message = result.error
        statuses.append(DiagnosticStatus(level=level_of(result), name=f'{name_prefix}: detection {result.index}',
                                         message=message, hardware_id=result.category,
                                         values=_key_values(certificate_values(result))))
    return DiagnosticArray(header=_header(frame, stamp_ns), status=statuses)


def rejected_frame_message(error: str, stamp_ns: int, frame_id: str, name_prefix: str,
                           input_type: str) -> DiagnosticArray:
    """The answer to a message that could not be read at all: one ERROR status."""
    frame = FrameResult(stamp_ns, frame_id)
    status = DiagnosticStatus(level=ERROR, name=f'{name_prefix}: input', message=f'rejected message: {error}',
                              hardware_id=input_type, values=_key_values({'input_type': input_type}))
    return DiagnosticArray(header=_header(frame, stamp_ns), status=[status])


def poses_message(frame: FrameResult, stamp_ns: int) -> PoseArray:
    poses = []
    for result in frame.results:
        pose = Pose()
        if result.ok:
            pose.position.x, pose.position.y, pose.position.z = (float(v) for v in result.position)
            q = result.quaternion
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
        else:
            pose.position.x = pose.position.y = pose.position.z = NAN
            pose.orientation.x = pose.orientation.y = pose.orientation.z = pose.orientation.w = NAN
        poses.append(pose)
    return PoseArray(header=_header(frame, stamp_ns), poses=poses)


def coefficients_message(frame: FrameResult, num_coefficients: int) -> Float64MultiArray:
    """layout [detections D, coefficients K] with K = ``num_coefficients`` (the largest K of the
    loaded models, so that the layout is the same for every frame); rows of models with fewer
    shapes and rows of rejected detections are padded with NaN."""
    rows = np.full((len(frame.results), num_coefficients), np.nan)
    for row, result in enumerate(frame.results):
        if result.ok:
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
